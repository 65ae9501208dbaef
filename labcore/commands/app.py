"""``python -m labcore app session|review``: the documented way to start the apps.

It is ``marimo run APP --host 127.0.0.1 --token`` plus what marimo's server lacks: a request
whose ``Host`` is not the loopback name it was bound to gets 400 (another web page reaching the
app by DNS rebinding: ``evil.example`` resolved to 127.0.0.1), and a request or websocket whose
``Origin`` is another site's gets 403 (browsers apply no same-origin rule to websockets, so any
page the operator visits could otherwise open the session's kernel, and the session app can move
the arm). marimo's access token is on unless ``--no-token`` is given.

marimo 0.25 checks the ``Host`` of its host API only (``marimo._server.host``, edit mode), and its
``--allow-origins`` only sets CORS headers (it never refuses a websocket). The checks go in
through marimo's own hook for extra server middleware (``MIDDLEWARE_REGISTRY``, the
``marimo.server.asgi.middleware`` entry-point group), registered in this process before marimo's
``run`` command builds its server, so everything else ``marimo run`` does is kept: the app's own
arguments after ``--`` (``mo.cli_args()``), the URL with its token, opening the browser. Plain
``marimo.create_asgi_app()`` would drop the app's arguments (it gives its sessions none). marimo, starlette and uvicorn are
imported only when the command runs: the CLI's start-up stays light.
"""

from __future__ import annotations

import argparse
import secrets
from pathlib import Path

from . import COMMANDS
from .console import EXIT_BAD_INPUT, EXIT_FAILURE, say

APPS = {"session": "session.py", "review": "review.py"}
#: the apps' folder: the ``apps`` package beside this ``labcore`` (a source tree or an install);
#: not imported, marimo loads the notebook from its file
APPS_DIR = Path(__file__).resolve().parents[2] / "apps"
#: The address the apps listen on; anything wider is reached through an SSH tunnel (README).
BIND = "127.0.0.1"
#: The ``Host`` names (without port) that reach a server bound to ``BIND``: marimo prints its URL
#: with ``localhost``.
LOOPBACK_NAMES = ("127.0.0.1", "localhost")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "app", help=COMMANDS["app"].help,
        description="marimo run APP on 127.0.0.1 with marimo's access token, refusing requests whose Host is "
                    "not 127.0.0.1/localhost (DNS rebinding) and requests or websockets from another site's "
                    "Origin. The app's own arguments go after --, e.g. "
                    "`python -m labcore app session -- --hidden M_cube`.")
    # one sub-command per app, so that the launcher's options may come before the `--` of the app's
    # (argparse takes a `nargs="*"` positional that follows another positional too early)
    apps = p.add_subparsers(dest="name", required=True, metavar="{session,review}")
    for name, help in (("session", "the guided session"), ("review", "browse the recorded sessions")):
        a = apps.add_parser(name, help=help, description=f"{help}: {p.description}")
        a.add_argument("--port", type=int, help="port on 127.0.0.1 (default: marimo's, the first free from 2718)")
        token = a.add_mutually_exclusive_group()
        token.add_argument("--token-password-file", metavar="FILE",
                           help="read the access token from FILE (default: a new random token, printed in the URL)")
        token.add_argument("--no-token", action="store_true",
                           help="no access token: any program of any user on this machine can drive the app")
        a.add_argument("--headless", action="store_true", help="do not open a browser")
        a.add_argument("app_args", nargs="*", metavar="-- APP_ARGS",
                       help="the app's own arguments (see the README), after --")
        a.set_defaults(func=run)


def marimo_run_args(args: argparse.Namespace) -> list[str]:
    """The ``marimo run`` command line the launcher runs (without the checks it adds)."""
    cmd = ["run", str(APPS_DIR / APPS[args.name]), "--host", BIND, "--no-sandbox"]
    if args.port is not None:
        cmd += ["--port", str(args.port)]
    if args.headless:
        cmd.append("--headless")
    if args.no_token:
        cmd.append("--no-token")
    elif args.token_password_file:
        cmd += ["--token", "--token-password-file", args.token_password_file]
    else:
        # our own random token, not marimo's run-mode default: that one is hash("auth:" + the app's
        # source), unguessable only while PYTHONHASHSEED is unset, and the source is public. Given
        # here in-process, it never appears on a command line other users can read.
        cmd += ["--token", "--token-password", secrets.token_urlsafe(16)]
    return cmd + (["--", *args.app_args] if args.app_args else [])


def input_problem(args: argparse.Namespace) -> str | None:
    """What is wrong with the arguments, checked before the server starts (or None)."""
    if args.port is not None and not 1 <= args.port <= 65535:
        return f"--port {args.port}: a port is 1 to 65535"
    if args.token_password_file:
        path = Path(args.token_password_file)
        if not path.is_file():
            return f"--token-password-file {path}: no such file"
        try:
            if not path.read_text().strip():
                return f"--token-password-file {path}: the file is empty (an empty token is no token)"
        except (OSError, UnicodeDecodeError) as exc:
            return f"--token-password-file {path}: cannot be read ({exc})"
    return None


def run(args: argparse.Namespace) -> int:
    problem = input_problem(args)
    if problem:
        say(f"error: {problem}")
        return EXIT_BAD_INPUT
    if args.no_token:
        say("warning: --no-token: every program of every user of this machine can drive the app "
            "(the Host and Origin checks still refuse other web pages)")
    missing = install_loopback_guard(LOOPBACK_NAMES)
    if missing:  # marimo's registry drops names its MARIMO_SERVER_ASGI_MIDDLEWARE_ALLOW/DENYLIST exclude
        say(f"error: the Host/Origin checks {', '.join(missing)} were not installed: "
            "MARIMO_SERVER_ASGI_MIDDLEWARE_ALLOWLIST or _DENYLIST excludes them; not starting without them")
        return EXIT_FAILURE
    from marimo._cli.cli import main as marimo_cli

    try:
        marimo_cli.main(args=marimo_run_args(args), prog_name="marimo", standalone_mode=True)
    except SystemExit as exc:  # click ends every command with sys.exit
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else EXIT_BAD_INPUT)
    return 0


def install_loopback_guard(hosts: tuple[str, ...]) -> list[str]:
    """Register the Host and Origin checks in marimo's server-middleware registry (names sort in
    the order they wrap: the Host check first); returns the names the registry did not take."""
    from marimo._server.registry import MIDDLEWARE_REGISTRY
    from starlette.middleware import Middleware
    from starlette.middleware.trustedhost import TrustedHostMiddleware

    guard = {"cavitylab-1-trusted-host": Middleware(TrustedHostMiddleware, allowed_hosts=list(hosts),
                                                    www_redirect=False),
             "cavitylab-2-same-origin": Middleware(SameOriginMiddleware, hosts=hosts)}
    for name, middleware in guard.items():
        MIDDLEWARE_REGISTRY.register(name, middleware)
    return [name for name in guard if name not in MIDDLEWARE_REGISTRY.names()]


class SameOriginMiddleware:
    """Refuses (403) an HTTP request or websocket whose ``Origin`` header names another site than
    ``http://HOST:PORT`` for one of ``hosts`` and the port this server listens on. A request
    without ``Origin`` (not from a browser page, or a same-origin GET) passes: the Host check and
    the token still apply to it.

    Hand-written: starlette's CORSMiddleware only answers preflights and adds headers (it never
    refuses a websocket, which browsers open from any page), and uvicorn does not expose the
    ``websockets`` library's ``origins=`` check."""

    def __init__(self, app, hosts: tuple[str, ...]) -> None:
        self.app = app
        self.hosts = tuple(h.lower() for h in hosts)

    def allowed(self, origin: str, port: int | None) -> bool:
        from urllib.parse import urlsplit

        try:
            parts = urlsplit(origin)
            origin_port = parts.port or 80
        except ValueError:  # "null" (a sandboxed frame, a file) or a malformed header
            return False
        return parts.scheme == "http" and parts.hostname in self.hosts and origin_port == port and not parts.path

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] in ("http", "websocket"):
            origins = [v.decode("latin-1") for k, v in scope["headers"] if k == b"origin"]
            port = (scope.get("server") or (None, None))[1]
            if origins and not (len(origins) == 1 and self.allowed(origins[0], port)):
                from starlette.responses import PlainTextResponse

                # a websocket scope gets this as the handshake's HTTP answer (starlette wraps it)
                await PlainTextResponse("Origin not allowed", status_code=403)(scope, receive, send)
                return
        await self.app(scope, receive, send)

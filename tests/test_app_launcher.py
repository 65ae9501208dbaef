"""The documented way to start the apps, ``python -m labcore app session``, against another web
page (issue 22): the launcher runs on a free loopback port in its own process group (bounded
start, always stopped), and plain HTTP and websocket clients check that a request whose ``Host``
is not 127.0.0.1/localhost is refused (DNS rebinding), that a websocket or request from another
site's ``Origin`` is refused, that without the access token neither the page nor the kernel
is served and with it both are, and that the normal loopback request works. No browser needed."""

from __future__ import annotations

import http.client
import json
import socket
import subprocess
import sys
import time
import uuid

import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from labcore.commands.cli import build_parser
from labcore.commands import app as launcher
from tests import browser_support as bs

EVIL = "evil.example"


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    return tmp_path_factory.mktemp("launcher-home")


@pytest.fixture(scope="module")
def server(home):
    """The session app as the README starts it: no token option, so the launcher's own random token
    (read back from the URL it prints, as the operator would)."""
    with bs.app_server("session", home, cwd=home, token=None) as s:
        yield s


def http_get(port: int, path: str = "/", host: str | None = None, headers: dict | None = None):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        conn.request("GET", path, headers={"Host": host or f"127.0.0.1:{port}", **(headers or {})})
        resp = conn.getresponse()
        return resp.status, dict(resp.getheaders()), resp.read()
    finally:
        conn.close()


def open_session_ws(port: int, host: str | None = None, origin: str | None = None, token: str | None = None,
                    headers: dict | None = None):
    """A websocket to the app's kernel endpoint, as a page would open it: the TCP connection goes to
    127.0.0.1 while the handshake names ``host`` (what a DNS-rebound page sends). Returns
    ``(101, first message)`` when accepted, ``(status, body)`` when refused. A new session id each
    time (the same id would reconnect to the session opened before)."""
    host = host or f"127.0.0.1:{port}"
    query = f"session_id=s_{uuid.uuid4().hex[:8]}" + (f"&access_token={token}" if token else "")
    sock = socket.create_connection(("127.0.0.1", port), timeout=30)
    sock.settimeout(None)  # as websockets leaves its own sockets: open_timeout and recv(timeout) bound the waits
    try:
        with connect(f"ws://{host}/ws?{query}", sock=sock, origin=origin, open_timeout=30,
                     additional_headers=headers, close_timeout=2) as ws:
            return 101, ws.recv(timeout=90)  # the kernel's first message
    except InvalidStatus as exc:
        return exc.response.status_code, exc.response.body
    finally:
        sock.close()


def test_foreign_host_is_refused(server):
    """DNS rebinding: evil.example resolved to 127.0.0.1, so the page's requests name it as Host."""
    status, _, body = http_get(server.port, "/", host=f"{EVIL}:{server.port}")
    assert status == 400 and b"Invalid host header" in body
    # even with the token and on the endpoints marimo serves without one
    assert http_get(server.port, f"/?access_token={server.token}", host=EVIL)[0] == 400
    assert http_get(server.port, "/health", host=f"{EVIL}:{server.port}")[0] == 400
    status, _ = open_session_ws(server.port, host=f"{EVIL}:{server.port}", origin=f"http://{EVIL}:{server.port}",
                                token=server.token)
    assert status == 400


@pytest.mark.parametrize("origin", [f"http://{EVIL}", "null", "http://127.0.0.1:1", "https://localhost"])
def test_websocket_from_a_foreign_origin_is_refused(server, origin):
    """Another page the operator visits opens ws://127.0.0.1:PORT/ws: the Host is right, the Origin
    is the page's (browsers send it on every websocket); refused even with the token."""
    status, body = open_session_ws(server.port, origin=origin, token=server.token)
    assert status == 403 and b"Origin not allowed" in body


def test_request_from_a_foreign_origin_is_refused(server):
    """A foreign page's fetch or form post carries its Origin: refused before marimo sees it, even
    with the token (marimo's skew-protection check answers most POSTs first; /api/kernel/execute
    skips it)."""
    foreign = {"Origin": f"http://{EVIL}"}
    assert http_get(server.port, f"/?access_token={server.token}", headers=foreign)[0] == 403
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
    try:
        conn.request("POST", f"/api/kernel/execute?access_token={server.token}", body=b"{}",
                     headers={**foreign, "Content-Type": "text/plain"})
        resp = conn.getresponse()
        assert resp.status == 403 and b"Origin not allowed" in resp.read()
    finally:
        conn.close()


def test_without_the_token_nothing_is_served(server):
    status, headers, _ = http_get(server.port, "/")
    assert status == 303 and headers["location"].startswith("/auth/login")  # marimo's login page, not the app
    status, _ = open_session_ws(server.port, origin=f"http://127.0.0.1:{server.port}")
    assert status == 403  # no kernel
    status, _ = open_session_ws(server.port, origin=f"http://127.0.0.1:{server.port}", token="not-the-token")
    assert status == 403


def test_loopback_with_the_token_serves_the_page_and_the_kernel(server):
    output = server.output()
    assert f"http://localhost:{server.port}?access_token={server.token}" in output  # printed for the operator
    assert len(server.token) >= 20  # the launcher's secrets.token_urlsafe(16), not marimo's hash of the source
    status, headers, _ = http_get(server.port, f"/?access_token={server.token}")
    assert status == 303 and "set-cookie" in {k.lower() for k in headers}
    cookie = next(v for k, v in headers.items() if k.lower() == "set-cookie").split(";")[0]
    status, _, page = http_get(server.port, "/", host=f"localhost:{server.port}", headers={"Cookie": cookie})
    assert status == 200 and b"<html" in page
    for origin in (f"http://127.0.0.1:{server.port}", f"http://localhost:{server.port}"):
        status, first = open_session_ws(server.port, origin=origin, token=server.token)
        assert status == 101 and json.loads(first)["op"] == "kernel-ready"
    # a client that is not a browser page sends no Origin: the Host check and the token still apply
    status, first = open_session_ws(server.port, headers={"Cookie": cookie})
    assert status == 101 and json.loads(first)["op"] == "kernel-ready"


def kernel_says(port: int, token: str, text: str, timeout_s: float = 90.0) -> bool:
    """Whether the app's kernel, run through a new websocket session, sends ``text`` in a message."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=30)
    sock.settimeout(None)
    deadline = time.monotonic() + timeout_s
    with connect(f"ws://127.0.0.1:{port}/ws?session_id=s_{uuid.uuid4().hex[:8]}&access_token={token}", sock=sock,
                 open_timeout=30, close_timeout=2) as ws:
        while time.monotonic() < deadline:
            try:
                if text in ws.recv(timeout=max(0.1, deadline - time.monotonic())):
                    return True
            except TimeoutError:
                return False
    return False


def test_token_file_app_arguments_and_no_token(home):
    """--token-password-file's token is the one asked for; the app's own arguments after -- reach
    it (``mo.cli_args()``, here the review's --root); --no-token says what it gives up, and the
    Host and Origin checks stay."""
    with bs.app_server("review", home, cwd=home, token="file", args=["--root", str(home / "my-recordings")]) as s:
        assert open_session_ws(s.port, token="wrong")[0] == 403
        assert kernel_says(s.port, s.token, str(home / "my-recordings"))
    with bs.app_server("review", home, cwd=home, token="") as s:
        assert "warning: --no-token" in s.output()
        assert http_get(s.port, "/")[0] == 200
        assert open_session_ws(s.port, host=f"{EVIL}:{s.port}")[0] == 400
        assert open_session_ws(s.port, origin=f"http://{EVIL}")[0] == 403
        assert open_session_ws(s.port, origin=f"http://127.0.0.1:{s.port}")[0] == 101


def test_bad_launcher_input_exits_2_before_starting(tmp_path):
    empty = tmp_path / "empty"
    empty.write_text("\n")
    for args, message in ((["--token-password-file", str(tmp_path / "none")], "no such file"),
                          (["--token-password-file", str(empty)], "the file is empty"),
                          (["--port", "70000"], "a port is 1 to 65535")):
        out = subprocess.run([sys.executable, "-m", "labcore", "app", "session", "--headless", *args],
                             capture_output=True, text=True, timeout=60, cwd=bs.ROOT)
        out.stderr = " ".join(out.stderr.split())  # rich wraps lines at the terminal's width
        assert out.returncode == 2 and message in out.stderr and "Traceback" not in out.stderr, out.stderr


def test_no_start_without_the_checks(tmp_path):
    """marimo's registry silently drops names its denylist excludes: the launcher then refuses to start."""
    env = {**bs._env(tmp_path), "MARIMO_SERVER_ASGI_MIDDLEWARE_DENYLIST": "cavitylab-1-trusted-host"}
    out = subprocess.run([sys.executable, "-m", "labcore", "app", "session", "--headless", "--port", str(bs.free_port())],
                         capture_output=True, text=True, timeout=60, cwd=bs.ROOT, env=env)
    assert out.returncode == 1 and "cavitylab-1-trusted-host were not installed" in " ".join(out.stderr.split())
    assert "Running session.py" not in out.stdout


def test_marimo_command_line():
    """What the launcher hands to marimo: loopback, a token unless --no-token, the app's arguments."""
    def line(*argv):
        return launcher.marimo_run_args(build_parser().parse_args(["app", *argv]))

    default = line("session", "--", "--hidden", "M_cube", "--mesh-scale", "4")
    assert default[1].endswith("apps/session.py") and default[default.index("--host") + 1] == "127.0.0.1"
    assert "--token" in default and "--no-token" not in default and "--token-password" in default
    assert default[default.index("--") + 1:] == ["--hidden", "M_cube", "--mesh-scale", "4"]
    assert line("session")[line("session").index("--token-password") + 1] != default[
        default.index("--token-password") + 1]  # a new token each time
    assert "--no-token" in line("review", "--no-token") and "--token" not in line("review", "--no-token")
    assert line("review", "--token-password-file", "f")[-3:] == ["--token", "--token-password-file", "f"]


def test_the_cli_imports_no_web_server():
    code = "import sys, labcore.commands.cli; print(sorted(m for m in ('marimo', 'uvicorn', 'starlette') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=bs.ROOT)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr

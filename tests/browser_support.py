"""Real-browser support for the app tests: Debian's chromium driven by Playwright (no browser
download: ``executable_path``), a marimo app server (the documented launcher, ``python -m labcore
app``, with a token) and a Rerun web-viewer server on 127.0.0.1.

Every server is started by these helpers and stopped by its process id."""

from __future__ import annotations

import io
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ROOT = Path(__file__).resolve().parents[1]
# a test run writes its screenshots to a temporary folder of its own (the checkout stays clean;
# the browser tests set it to one of pytest's) unless CAVITYLAB_SCREENSHOTS names one (relative to
# the repository): =docs/screenshots refreshes the README's
SCREENSHOTS_NAMED = bool(os.environ.get("CAVITYLAB_SCREENSHOTS"))
SCREENSHOTS = (ROOT / os.environ["CAVITYLAB_SCREENSHOTS"] if SCREENSHOTS_NAMED
               else Path(tempfile.gettempdir()) / f"cavitylab-screenshots-{os.getpid()}")
BASE_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync"]
# the wasm viewer needs WebGL: chromium's software rasterizer
GL_ARGS = ["--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]


def skip_without_chromium() -> None:
    if not Path(CHROMIUM).exists():
        pytest.skip(f"chromium not found at {CHROMIUM} (the Debian package chromium: scripts/system-packages.sh installs it as root)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        pytest.skip("the playwright package is not installed (pip install -e '.[test]')")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_http(url: str, timeout_s: float = 60.0, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode} before {url} answered")
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            time.sleep(0.3)
    raise TimeoutError(f"{url} did not answer within {timeout_s:.0f} s")


def stop_process(proc: subprocess.Popen) -> None:
    """Stop a server we started (its own process group), by its id."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


def _env(home: Path) -> dict:
    """A server's environment: its own HOME (rerun's and marimo's settings), the FEM grasp cache
    of the test run (a grasp another test solved is not solved again; the cache is shared by
    design, under a lock)."""
    from sim.cache import default_cache_dir

    env = dict(os.environ, HOME=str(home), RERUN_ANALYTICS="0", RERUN_NOTEBOOK_ASSET="inline",
               CAVITYLAB_CACHE=str(default_cache_dir()),
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    return env


@dataclass
class AppServer:
    """A running ``python -m labcore app NAME``: its port, its access token, its output so far."""

    port: int
    token: str
    proc: subprocess.Popen
    log_path: Path

    @property
    def url(self) -> str:
        """The URL to open: with the token, as the launcher prints it (marimo then sets a cookie)."""
        return f"http://127.0.0.1:{self.port}/?access_token={self.token}"

    def output(self) -> str:
        return self.log_path.read_text(errors="replace")


@contextmanager
def app_server(name: str, home: Path, cwd: Path, args: list[str] | None = None, token: str | None = "file"):
    """The documented launcher, ``python -m labcore app NAME --headless --port <free>``, started in
    its own process group and stopped by its id. ``token="file"``: a random token given through
    ``--token-password-file``; ``None``: the launcher's own random token, read back from the URL it
    prints; ``""``: ``--no-token``. Yields an ``AppServer`` once ``/health`` answers."""
    port = free_port()
    cmd = [sys.executable, "-m", "labcore", "app", name, "--headless", "--port", str(port)]
    if token == "file":
        token = secrets.token_urlsafe(16)
        token_file = home / f"token-{name}-{port}"
        token_file.write_text(token + "\n")
        token_file.chmod(0o600)
        cmd += ["--token-password-file", str(token_file)]
    elif token == "":
        cmd.append("--no-token")
    cmd += ["--", *args] if args else []
    log_path = home / f"marimo-{name}-{port}.log"
    log = open(log_path, "w")
    proc = subprocess.Popen(cmd, cwd=cwd, env=_env(home), stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        try:
            wait_http(f"http://127.0.0.1:{port}/health", 90, proc)
        except (RuntimeError, TimeoutError) as exc:  # say why: the end of the launcher's output
            log.flush()
            raise RuntimeError(f"{exc}; its output ends: {log_path.read_text(errors='replace')[-2000:]}") from None
        if token is None:  # the launcher's own: in the URL it printed
            token = _printed_token(log_path, port)
        yield AppServer(port, token, proc, log_path)
    finally:
        stop_process(proc)
        log.close()


def _printed_token(log_path: Path, port: int, timeout_s: float = 30.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = re.search(rf"http://localhost:{port}\S*[?&]access_token=([^\s&]+)", log_path.read_text(errors="replace"))
        if m:
            return m.group(1)
        time.sleep(0.3)
    raise TimeoutError(f"no access_token in the launcher's URL within {timeout_s:.0f} s: {log_path.read_text()!r}")


@contextmanager
def marimo_server(app_path: Path, home: Path, cwd: Path, args: list[str] | None = None):
    """The app ``app_path`` (apps/session.py or apps/review.py) through the documented launcher with a
    token; yields the URL to open (token included)."""
    with app_server(app_path.stem, home, cwd, args) as server:
        yield server.url


def lowest_priority() -> None:
    """In a child started with ``start_new_session``, before it runs: nice 19 for it and for its
    session's scheduling group. With the kernel's autogroup scheduling (on by default in most
    distributions' kernels: /proc/sys/kernel/sched_autogroup_enabled) a new session is a group of
    its own that gets an equal share of the CPU against every other group whatever its processes'
    nice, so os.nice alone left rerun's polling loop a whole core of two (measured: 22 s of CPU
    while chromium drew one recording in 48 s); the group's nice (/proc/self/autogroup) is what
    yields it. Best effort: without autogroup the file is missing and nice alone is enough."""
    os.nice(19)
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write("19")
    except OSError:
        pass


@contextmanager
def rerun_web_viewer(rrd: Path, home: Path):
    """``rerun --web-viewer`` serving one recording on 127.0.0.1; yields the viewer URL."""
    web, grpc = free_port(), free_port()
    rerun = Path(sys.executable).with_name("rerun")
    cmd = [str(rerun) if rerun.exists() else "rerun", "--web-viewer", "--bind", "127.0.0.1",
           "--web-viewer-port", str(web), "--port", str(grpc), "--hide-welcome-screen", str(rrd)]
    log = open(home / f"rerun-{rrd.stem}.log", "w")
    # rerun 0.41 serving a file keeps one core busy for as long as it runs (a polling loop, idle
    # or not): at the lowest priority it takes only what the browser drawing the recording leaves
    proc = subprocess.Popen(cmd, env=_env(home), stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                            preexec_fn=lowest_priority)
    try:
        wait_http(f"http://127.0.0.1:{web}/", 60, proc)
        yield f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
    finally:
        stop_process(proc)
        log.close()


@contextmanager
def browser(home: Path, webgl: bool = False):
    """A fresh headless chromium, driven by Playwright (which gives each launch a new temporary
    profile, the --user-data-dir of app.md)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                              args=BASE_ARGS + (GL_ARGS if webgl else []))
        try:
            yield b
        finally:
            b.close()


def screenshot(page, name: str) -> Path:
    """A PNG of the window in ``SCREENSHOTS``, reduced to a 256-colour palette (about a third
    of the size; the README shows them)."""
    return save_png(page.screenshot(timeout=120_000), name)  # the viewer renders WebGL in software: slow under load


def save_png(png: bytes, name: str) -> Path:
    """``png`` (a screenshot's bytes) as ``SCREENSHOTS/name.png``, in a 256-colour palette."""
    from PIL import Image

    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    with Image.open(io.BytesIO(png)) as im:
        small = im.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    small.save(path, optimize=True)
    return path


# -- what a picture shows ------------------------------------------------------------------------
# A region is (left, top, right, bottom) as fractions of the picture; a kind of pixel is one of
# PIXELS, read in HSV (OpenCV's scale: S and V 0–255).
PIXELS = {
    "colour": lambda h, s, v: (s > 60) & (v > 60),  # a coloured mark: bars, jaws, a stress map
    "dark": lambda h, s, v: (v < 110) & (s < 60),  # black or dark grey: lines, arrows, the arm
    # labcore.recording's own colours (hue in OpenCV's 0–180)
    "red": lambda h, s, v: (s > 60) & (v > 60) & ((h <= 8) | (h >= 172)),  # CAVITY_COLOR: an estimate
    "orange": lambda h, s, v: (s > 60) & (v > 60) & (h > 8) & (h <= 25),  # SELECTED_COLOR: chosen jaws
    "green": lambda h, s, v: (s > 60) & (v > 60) & (h >= 55) & (h <= 80),  # CORRECTED_COLOR
    # a cavity: the estimate, or the corrected one that stage 3 kept drawn over it
    "red or green": lambda h, s, v: (s > 60) & (v > 60) & ((h <= 8) | (h >= 172) | ((h >= 55) & (h <= 80))),
    "viridis blue": lambda h, s, v: (s > 60) & (v > 60) & (h >= 85) & (h <= 150),  # low von Mises stress
}
VIEWER_BACKGROUND = (250, 250, 252)  # the Rerun viewer's light panels


def decode_png(png: bytes):
    """The RGB pixels (height × width × 3, uint8) of a PNG."""
    import numpy as np
    from PIL import Image

    with Image.open(io.BytesIO(png)) as im:
        return np.asarray(im.convert("RGB"))


def share(rgb, region: tuple[float, float, float, float], kind: str) -> float:
    """The fraction of ``region``'s pixels that are of ``kind``: a key of PIXELS, or "content"
    (anything that is not the viewer's background)."""
    import cv2
    import numpy as np

    h, w, _ = rgb.shape
    x0, y0, x1, y1 = region
    part = rgb[int(y0 * h):int(y1 * h), int(x0 * w):int(x1 * w)]
    if kind == "content":
        return float((np.abs(part.astype(int) - VIEWER_BACKGROUND).sum(axis=2) > 30).mean())
    hsv = cv2.cvtColor(np.ascontiguousarray(part), cv2.COLOR_RGB2HSV)
    return float(PIXELS[kind](*(hsv[..., i].astype(int) for i in range(3))).mean())


@dataclass(frozen=True)
class Expect:
    """What a region of a picture should show: between ``least`` and ``most`` of its pixels of ``kind``."""

    what: str
    region: tuple[float, float, float, float]
    kind: str
    least: float = 0.0
    most: float = 1.0

    def missing(self, rgb) -> str | None:
        """None when the picture shows it, else what it shows instead."""
        got = share(rgb, self.region, self.kind)
        if self.least <= got <= self.most:
            return None
        return f"{self.what}: {got:.4f} of {self.region} {self.kind}, want {self.least}–{self.most}"


def wait_for_picture(target, expects: list[Expect], name: str, timeout_s: float = 240.0, every_s: float = 1.5):
    """Screenshots of ``target`` (a page or a locator) until every one of ``expects`` holds on two
    shots in a row that are alike (the view has settled), saved as ``name``; an AssertionError
    that says what is missing when that is not so within ``timeout_s`` (the last shot saved as
    ``name``-missing for a look). Returns the pixels."""
    import numpy as np

    deadline = time.monotonic() + timeout_s
    last = None
    while True:
        png = target.screenshot(timeout=120_000)  # the viewer renders WebGL in software: slow under load
        rgb = decode_png(png)
        missing = [m for m in (e.missing(rgb) for e in expects) if m]
        if not missing and last is not None and last.shape == rgb.shape and (
                np.abs(last.astype(int) - rgb).sum(axis=2) > 30).mean() < 0.005:
            save_png(png, name)
            return rgb
        last = None if missing else rgb
        if time.monotonic() > deadline:
            save_png(png, f"{name}-missing")
            raise AssertionError(f"{name} within {timeout_s:.0f} s: " + ("; ".join(missing) or "the view never settled"))
        time.sleep(every_s)

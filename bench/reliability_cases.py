"""The bad inputs and cache corruptions of issue 8, run at library level: one line per case
with what happens now (refused with the message, a cache miss, or accepted); and issue 22's
other web page driving the session app, before (plain ``marimo run``) and after (the launcher).
Then issue 22's probe logs and output paths, each with what it did before (a SIGTERM case runs
a few seconds of FEM in a subprocess).

    python bench/reliability_cases.py

Each case is the smallest input that shows the problem the issue reports; the expected
outcome is in the second column, so a regression shows as a mismatch in the last one.
Nothing here touches the shared grasp cache: cache cases run in a temporary folder.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import subprocess
import sys
import tempfile
import warnings
from importlib import resources
from pathlib import Path

import pandas as pd

from labcore.core.data import (COLUMNS, DataError, MeasurementLog, check_force_at_f_max, load_measurements,
                               load_samples)
from labcore.core.geometry import Sphere
from sim.cache import GraspCache, GraspJob, GraspRecord

HEADER = ",".join(COLUMNS) + "\n"


def table(tmp: Path, body: str, name: str = "m.csv") -> Path:
    p = tmp / name
    p.write_text(HEADER + body)
    return p


def outcome(fn) -> str:
    try:
        result = fn()
    except DataError as exc:
        return f"refused: {str(exc).split(': ', 1)[1][:110]}"
    except Exception as exc:  # a traceback for the user: what the issue reports
        return f"TRACEBACK {type(exc).__name__}: {exc}"[:120]
    if isinstance(result, str) and result.startswith(("MISS", "HIT", "accepted", "refused")):  # says itself
        return result
    return f"accepted: {result}"[:120]


def table_cases(tmp: Path) -> list[tuple[str, str, object]]:
    pair = "S,G20,+X:center,1,{d},{f}\nS,G20,-X:center,1,{d},{f}\n"

    def parquet_null_sample():
        df = pd.DataFrame({"sample": [None, None], "gripper": ["G20"] * 2, "location": ["+X:center", "-X:center"],
                           "repetition": [1, 1], "depth_mm": [2.0, 2.0], "force_n": [None, None]})
        df.to_parquet(tmp / "n.parquet")
        return load_measurements(tmp / "n.parquet")["sample"].tolist()

    def samples(body):
        def run():
            (tmp / "s.csv").write_text("sample,mass_g,cavity\n" + body)
            return load_samples(tmp / "s.csv")
        return run

    return [
        ("#1 readings at 3 N (force check)", "refused",
         lambda: check_force_at_f_max(load_measurements(table(tmp, pair.format(d=2.0, f=3))))),
        ("#2 depth 1e9 mm", "refused", lambda: load_measurements(table(tmp, pair.format(d="1e9", f="")))),
        ("#2 depth 0 mm", "refused", lambda: load_measurements(table(tmp, pair.format(d=0, f="")))),
        ("#2 depth 30 mm (> half-side)", "refused", lambda: load_measurements(table(tmp, pair.format(d=30, f="")))),
        ("#3 sample listed twice", "refused", samples("A,100,\nA,90,\n")),
        ("#3 mass 200 g (negative volume)", "refused", samples("A,200,\n")),
        ("#4 Parquet sample null in every row", "refused", parquet_null_sample),
        ("#13 lowercase location", "accepted", lambda: load_measurements(
            table(tmp, "S,G20,+x:center,1,2,\nS,G20,-x:center,1,2,\n"))["location"].tolist()),
    ]


def log_cases(tmp: Path) -> list[tuple[str, str, object]]:
    def torn():
        p = tmp / "torn.csv"
        log = MeasurementLog(p)
        log.append("S", "G20", "+X:center", 1, 2.0)
        log.append("S", "G20", "-X:center", 1, 2.0)
        p.write_bytes(p.read_bytes()[:-5])
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            log = MeasurementLog(p)
        log.append("S", "G20", "-X:center", 1, 2.0)
        return f"{len(w)} warning, last line {p.read_text().splitlines()[-1]!r}, {len(load_measurements(p))} rows"

    def append(i, **change):
        args = dict(sample="S", gripper="G20", location="+X:center", repetition=1, depth_mm=2.0, force_n=None)
        args.update(change)
        return lambda: MeasurementLog(tmp / f"a{i}.csv").append(**args)

    def duplicate():
        log = MeasurementLog(tmp / "dup.csv")
        log.append("S", "G20", "+X:center", 1, 2.0)
        log.append("S", "G20", "+X:center", 1, 2.0)

    def types():
        log = MeasurementLog(tmp / "types.csv")
        log.append("S", "G20", "+X:center", 1, 2.0)
        mid = log.readings()["depth_mm"].dtype
        log.append("S", "G20", "-X:center", 1, 2.0)
        return f"depth dtype mid-pair {mid}, complete {log.readings()['depth_mm'].dtype}"

    return [
        ("#9 torn last row, then append", "accepted", torn),
        ("#10 append force NaN", "refused", append(1, force_n=float("nan"))),
        ("#10 append force 0", "refused", append(2, force_n=0.0)),
        ("#10 append repetition 1.5", "refused", append(3, repetition=1.5)),
        ("#10 append repetition 'abc'", "refused", append(4, repetition="abc")),
        ("#10 append empty sample", "refused", append(5, sample="")),
        ("#10 append duplicate reading", "refused", duplicate),
        ("#11 readings() types", "accepted", types),
    ]


def cache_cases(tmp: Path) -> list[tuple[str, str, object]]:
    def case(name, mutate):
        def run():
            c = GraspCache(tmp / name.replace(" ", "_").replace("#", ""))
            job = GraspJob(Sphere(20.0), "G20", "X:center", "force", 7.5)
            c.put(job, GraspRecord(9.767, 1.3, 1.25, 2.55, 0, "G20", "X:center", "sphere:r=20", "octant", 100, 200, 4))
            path = c.paths(job.key())[0]
            mutate(path)
            rec = c.get(job)
            return "MISS (moved aside, to be solved again)" if rec is None else f"HIT force_n={rec.force_n!r}"
        return run

    def summary(**kw):
        def mutate(p):
            d = json.loads(p.read_text())
            d["summary"].update(kw)
            p.write_text(json.dumps(d))
        return mutate

    return [(name, "MISS", case(name, m)) for name, m in [
        ("#5 one flipped digit", lambda p: p.write_text(p.read_text().replace("9.767", "9.167", 1))),
        ("#5 negative force", lambda p: p.write_text(p.read_text().replace("9.767", "-9.767", 1))),
        ("#5 force stored as a string", summary(force_n="9.767")),
        ("#6 non-UTF-8 byte", lambda p: p.write_bytes(p.read_bytes().replace(b"octant", b"oct\xffnt"))),
        ("#6 entry is []", lambda p: p.write_text("[]")),
        ("#6 entry is null", lambda p: p.write_text("null")),
        ("truncated entry", lambda p: p.write_text(p.read_text()[:40])),
    ]]


# -- issue 22, items 5 and 6: probe --out, output paths, interrupts, the calibration recorded ----------
#: what each case did before the fix (cavitylab at 86c04d8, run by hand on the CLI)
BEFORE_22 = {
    "#22.5 --out onto a one-line file, no newline": "moved to .torn, a new log in its place, exit 0",
    "#22.5 --out onto a CSV with another header": "truncated to its last complete row, then refused",
    "#22.5 --out onto a copy of the example table": "the twin's run merged in (M_sphere rep 1 its own), summary pooled",
    "#22.5 --out into a missing folder": "folder created, exit 0",
    "#22.5 resume: same run, torn last row": "resumed (kept)",
    "#22.5 resume: another --repetitions": "resumed into the other run's log",
    "#22.6 calibrate model --out under a file": "94 s of FEM, then NotADirectoryError, exit 1",
    "#22.6 SIGTERM to calibrate model": "exit -15, its 2 FEM workers left running",
    "#22.6 --record of a command that fails": "a partial .rrd left behind",
    "#22.6 estimate --model physics --calibration": "no calibration block in the results JSON",
}


def _status(fn) -> str:
    """'refused: …' (InputError, DataError, exit 2) or 'accepted: …'; the file checks are in the case."""
    from labcore.core.errors import InputError

    try:
        result = fn()
    except (InputError, DataError) as exc:
        return f"refused: {' '.join(str(exc).split())[:100]}"
    except Exception as exc:
        return f"TRACEBACK {type(exc).__name__}: {exc}"[:120]
    if isinstance(result, str) and result.startswith(("refused", "accepted")):  # a CLI case says which
        return result[:120]
    return f"accepted: {result}"[:120]


def probe_out_cases(tmp: Path) -> list[tuple[str, str, object]]:
    """``probe --out``'s check (``hardware.probe_log``) on the files of the issue; each case also
    says whether the file is byte for byte unchanged."""
    from hardware import probe_log
    from labcore.core.data import example_measurements_path

    run = probe_log.identity(source="sim", cavity="none", sample="M_sphere", gripper="G20", calibrations={},
                             locations=["X:center"], repetitions=2)

    def onto(name: str, content: bytes, this=run):
        def case():
            p = tmp / name
            p.write_bytes(content)
            try:
                return probe_log.check_out(p, this)
            finally:
                assert p.read_bytes() == content and not list(tmp.glob(name + ".*")), f"{name} was modified"
        return case

    def resume(change: dict):
        def case():
            p = tmp / f"own{len(change)}.csv"
            probe_log.start(p, run, probe_log.check_out(p, run))
            log = MeasurementLog(p)
            log.append("M_sphere", "G20", "+X:center", 1, 2.0)
            log.append("M_sphere", "G20", "-X:center", 1, 2.1)
            p.write_bytes(p.read_bytes()[:-6])  # a crash mid-row
            state = probe_log.check_out(p, {**run, **change})
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return f"{state}, {len(MeasurementLog(p).readings())} complete row kept"
        return case

    return [
        ("#22.5 --out onto a one-line file, no newline", "refused", onto("one.txt", b"hello world")),
        ("#22.5 --out onto a CSV with another header", "refused", onto("other.csv", b"a,b,c\n1,2,3\n4,5")),
        ("#22.5 --out onto a copy of the example table", "refused",
         onto("copy.csv", example_measurements_path().read_bytes())),
        ("#22.5 --out into a missing folder", "refused", lambda: probe_log.check_out(tmp / "no" / "run.csv", run)),
        ("#22.5 resume: same run, torn last row", "accepted", resume({})),
        ("#22.5 resume: another --repetitions", "refused", resume({"repetitions": 3})),
    ]


def command_output_cases(tmp: Path) -> list[tuple[str, str, object]]:
    """Output paths checked before the work, SIGTERM, recordings, the calibration in the results."""
    import contextlib
    import io
    import signal
    import time

    import psutil

    from labcore import recording
    from labcore.commands.cli import main
    from labcore.core.data import example_measurements_path

    def cli(*argv):
        err = io.StringIO()
        t0 = time.perf_counter()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            rc = main(list(argv))
        return rc, time.perf_counter() - t0, " ".join(err.getvalue().split())

    def calibrate_under_a_file():
        (tmp / "afile").write_text("x")
        rc, s, err = cli("calibrate", "model", "--mesh-scale", "2", "--no-air", "--out", str(tmp / "afile" / "c.json"))
        return f"{'refused' if rc == 2 else 'accepted'}: exit {rc} after {s:.1f} s: {err.removeprefix('error: ')}"

    def sigterm():
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
        cmd = [sys.executable, "-m", "labcore", "calibrate", "model", "--mesh-scale", "2", "--no-air", "--workers", "2",
               "--no-cache", "--out", str(tmp / "sig.json")]
        p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        kids, t0 = [], time.monotonic()
        while len(kids) < 2 and time.monotonic() - t0 < 120:
            kids = [k for k in psutil.Process(p.pid).children(recursive=True) if "spawn_main" in " ".join(k.cmdline())]
            time.sleep(0.2)
        p.send_signal(signal.SIGTERM)
        rc = p.wait(timeout=60)
        gone, alive = psutil.wait_procs(kids, timeout=10)
        for k in alive:
            k.kill()
        return (f"exit {rc}, {len(alive)} of {len(kids)} FEM workers left running, "
                f"outputs {[f.name for f in tmp.glob('*sig.json*')]}")

    def failing_record():
        path = tmp / "r.rrd"
        with contextlib.suppress(RuntimeError), recording.recording_file(path) as rec:
            recording.log_cube(rec)
            raise RuntimeError("the command failed")
        return f"files left: {[f.name for f in tmp.glob('*r.rrd*')]}"

    def calibration_recorded():
        cal = tmp / "cal.json"  # the shipped calibration, as a user's file
        cal.write_bytes(example_measurements_path().with_name("calibration_G20.json").read_bytes())
        rc, _, err = cli("estimate", "--model", "physics", "--calibration", str(cal), "--out", str(tmp / "e.json"))
        block = json.loads((tmp / "e.json").read_text()).get("calibration") if rc == 0 else None
        return f"exit {rc}, calibration " + (f"{Path(block['file']).name} sha256 {block['sha256'][:12]}…"
                                             if block else "MISSING")

    return [
        ("#22.6 calibrate model --out under a file", "refused", calibrate_under_a_file),
        ("#22.6 SIGTERM to calibrate model", "accepted: exit 143, 0 of 2", sigterm),
        ("#22.6 --record of a command that fails", "accepted: files left: []", failing_record),
        ("#22.6 estimate --model physics --calibration", "accepted: exit 0, calibration cal.json",
         calibration_recorded),
    ]


# -- issue 22 item 7: another web page driving the session app ----------------------------------
def app_cases(tmp: Path) -> list[tuple[str, str, object]]:
    """The session app started as the README said before (``marimo run apps/session.py``, here
    ``--headless`` on a free port; no token) and as it says now (``python -m labcore app session``),
    probed as a DNS-rebound page (Host and Origin ``evil.example``) and as a foreign page on the
    right Host would: the HTTP status each answers, 101 meaning the kernel started."""
    import os
    import sys

    root = Path(__file__).resolve().parents[1]
    before = [sys.executable, "-m", "marimo", "run", str(root / "apps" / "session.py"), "--headless"]
    after = [sys.executable, "-m", "labcore", "app", "session", "--headless"]

    probed: dict[str, dict] = {}  # one server per command for its three probes

    def probe(cmd, what):
        def run():
            key = " ".join(cmd)
            if key not in probed:
                with _served(cmd, root, tmp) as port:
                    probed[key] = {w: w(port) for w in (rebound_ws, rebound_get, foreign_origin_ws)}
            status, detail = probed[key][what]
            return f"{'accepted' if status in (101, 200) else 'refused'}: HTTP {status} {detail}"
        return run

    def rebound_ws(port):
        return _ws_status(port, f"evil.example:{port}", f"http://evil.example:{port}")

    def rebound_get(port):
        return _get_status(port, f"evil.example:{port}"), ""

    def foreign_origin_ws(port):
        return _ws_status(port, f"127.0.0.1:{port}", "http://evil.example")

    os.environ.setdefault("RERUN_NOTEBOOK_ASSET", "inline")  # the app's widget offline
    rows = []
    for name, what in (("ws, Host+Origin evil.example", rebound_ws), ("GET /, Host evil.example", rebound_get),
                       ("ws, Origin evil.example", foreign_origin_ws)):
        rows.append((f"#22.7 before (marimo run): {name}", "accepted", probe(before, what)))
        rows.append((f"#22.7 after (labcore app): {name}", "refused", probe(after, what)))
    return rows


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _served:
    """``cmd --port <free>`` in its own process group until /health answers (90 s at most); stopped
    by its id on exit."""

    def __init__(self, cmd, cwd, tmp):
        self.cmd, self.cwd, self.tmp = cmd, cwd, tmp

    def __enter__(self) -> int:
        import os
        import subprocess
        import sys
        import time
        import urllib.request

        self.port = _free_port()
        self.log = open(self.tmp / f"server-{self.port}.log", "w")
        self.proc = subprocess.Popen([*self.cmd, "--port", str(self.port)], cwd=self.cwd, stdout=self.log,
                                     stderr=subprocess.STDOUT, start_new_session=True, env=dict(os.environ))
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and self.proc.poll() is None:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{self.port}/health", timeout=2).close()
                return self.port
            except OSError:
                time.sleep(0.3)
        self.__exit__()
        lines = (self.tmp / f"server-{self.port}.log").read_text(errors="replace").strip().splitlines() or [""]
        sys.stderr.write("\n".join(lines[-30:]) + "\n")
        raise RuntimeError(f"{self.cmd[2:5]} did not answer (exit {self.proc.returncode}): {lines[-1]}")

    def __exit__(self, *exc) -> None:
        import os
        import signal
        import subprocess

        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        self.log.close()


def _get_status(port: int, host: str) -> int:
    import http.client

    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        conn.request("GET", "/", headers={"Host": host})
        return conn.getresponse().status
    finally:
        conn.close()


def _ws_status(port: int, host: str, origin: str) -> tuple[int, str]:
    """The handshake a page would send (TCP to 127.0.0.1, ``host`` in the request): 101 and the
    kernel's first message, or the refusal's status."""
    import socket
    import uuid

    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    sock = socket.create_connection(("127.0.0.1", port), timeout=30)
    sock.settimeout(None)  # as websockets leaves its own sockets: open_timeout and recv(timeout) bound the waits
    try:
        url = f"ws://{host}/ws?session_id=s_{uuid.uuid4().hex[:8]}"  # a new session (the same id reconnects)
        with connect(url, sock=sock, origin=origin, open_timeout=30) as ws:
            return 101, f"(kernel: {json.loads(ws.recv(timeout=90))['op']})"
    except InvalidStatus as exc:
        return exc.response.status_code, f"({exc.response.body.decode(errors='replace').strip()})"
    finally:
        sock.close()


# -- issue 22, item 4: tampered surrogate tables ---------------------------------------------------
#: what the code before the content hash (commit 86c04d8) did with each tampered copy of the
#: shipped G20 table: exit code and the first line of stderr (``estimate``: also M_sphere's
#: answer), printed by this block run against that commit
SURROGATE_BEFORE = {
    "unchanged copy": ("estimate exit 0, M_sphere sphere:r=20.0", "check exit 0"),
    "sphere depths x1.3": ("estimate exit 0, M_sphere sphere:r=18.3", "check exit 0"),
    # one run of four ended in a traceback (exit 1) instead
    "a negative depth": ("estimate exit 0, M_sphere cube:a=31.4,z=31.4", "check exit 0"),
    "a NaN depth": ("estimate exit 0, M_sphere sphere:r=20.0", "check exit 0"),
    "a reversed ladder": ("estimate exit 0, M_sphere cube:a=31.4,z=31.4", "check exit 0"),
    "a depth as a string": ("estimate exit 0, M_sphere sphere:r=20.0", "check exit 0"),
    "grid levels out of order": ("estimate exit 1: error: ValueError: `x` must be strictly increasing sequence.",
                                 "check exit 0"),
    "a rung dropped at one node": ("estimate exit 1: error: ValueError: setting an array element with a sequence. "
                                   "The requested array has an inhomogeneous shape after 3 dimensions. …",
                                   "check exit 0"),
    "no content hash": ("estimate exit 0, M_sphere sphere:r=20.0 (there was no hash)", "check exit 0"),
}


def surrogate_tampering() -> dict:
    """name -> how to tamper a copy of the shipped G20 table (a function of its JSON)."""
    def sphere(d):
        return d["families"]["sphere"]["groups"]

    def scale(d):
        for g in sphere(d).values():
            for k in ("plus", "minus"):
                g[k] = [[1.3 * v for v in node] for node in g[k]]

    def set_node(group, node, rung, value):
        def run(d):
            sphere(d)[group]["plus"][node][rung] = value
        return run

    def reverse(d):
        sphere(d)["Y:center"]["plus"][3].reverse()

    def swap_levels(d):
        lv = d["families"]["sphere"]["levels"][0]
        lv[1], lv[2] = lv[2], lv[1]

    def drop_rung(d):
        d["families"]["cuboid"]["groups"]["Z:center"]["minus"][2][3][1].pop()

    return {"unchanged copy": lambda d: None, "sphere depths x1.3": scale,
            "a negative depth": set_node("X:center", 2, 1, -0.3), "a NaN depth": set_node("X:center", 2, 1, math.nan),
            "a reversed ladder": reverse, "a depth as a string": set_node("Z:center", 3, 0, "0.6"),
            "grid levels out of order": swap_levels, "a rung dropped at one node": drop_rung,
            "no content hash": lambda d: d.pop("content_sha256", None)}


def _cli_process(*args) -> tuple[int, str]:
    """(exit code, the first line of stderr that is an error or warning, else its first line)
    of ``python -m labcore ARGS`` in a fresh process (wide, so a message is one line)."""
    p = subprocess.run([sys.executable, "-m", "labcore", *args], capture_output=True, text=True, timeout=600,
                       check=False, env={**os.environ, "COLUMNS": "1000"})
    lines = p.stderr.strip().splitlines() or [""]
    return p.returncode, next((x for x in lines if x.startswith(("error", "Traceback", "warning"))), lines[0])[:240]


def surrogate_cases(tmp: Path) -> list[tuple[str, str, str]]:
    """(case, estimate --surrogate FILE, surrogate check --table FILE) on each tampered copy."""
    shipped = resources.files("labcore").joinpath("data", "surrogate", "surrogate_G20.json").read_text()
    rows = []
    for name, tamper in surrogate_tampering().items():
        d = json.loads(shipped)
        tamper(d)
        f = tmp / f"surrogate {name}.json"
        f.write_text(json.dumps(d))  # a NaN as the NaN token, as json.dump writes it
        out = tmp / "est.json"
        code, line = _cli_process("estimate", "--model", "physics", "--surrogate", str(f), "--out", str(out))
        if code == 0:
            best = {r["sample"]: r["cavity"] for r in json.loads(out.read_text())["results"]}
            est = "estimate exit 0, M_sphere " + re.sub(r"\d+\.\d+", lambda m: f"{float(m.group()):.1f}", best["M_sphere"])
        else:
            est = f"estimate exit {code}: {line}"
        code, line = _cli_process("surrogate", "check", "--table", str(f))
        rows.append((name, est, f"check exit {code}" + (f": {line}" if code else "")))
    return rows


def print_surrogate_cases() -> None:
    with tempfile.TemporaryDirectory() as d:
        for name, est, check in surrogate_cases(Path(d)):
            before = SURROGATE_BEFORE.get(name, ("?", "?"))
            want = "exit 0" if name == "unchanged copy" else "exit 2"
            ok = "ok" if want in est and check.startswith(f"check {want}") else "MISMATCH"
            print(f"surrogate: {name} [{ok}]\n  before: {before[0]}; {before[1]}\n  after:  {est}\n          {check}")


# -- issue 22, items 1-3: calibration files, calibration fits, out-of-range readings ----------------
#: (case, what it did before the fix: measured on the base commit, else as the issue reported); the case runs the CLI in-process (exit code
#: and the first line of stderr) or the calibration fit on hand-made response curves (no FEM)
CALIBRATION_BEFORE = {
    "cal δ₀ = 50 mm": "exit 0, every reference cube 'cube a=42'",
    "cal δ₀ = -5 mm": "exit 0, M_full and M_sphere 'cube a≈41'",
    "cal E = -0.6 MPa": "exit 0, all five 'none'",
    "cal E = 1e6 MPa": "exit 0, all five 'none'",
    "cal E = NaN": "exit 1, ValueError (y not finite)",
    "cal E = 0": "exit 1, ZeroDivisionError",
    "cal E = inf": "exit 0, all five 'none'",
    "cal e_mpa \"0.6\" (a string)": "exit 1, TypeError traceback",
    "cal e_mpa missing, calibrated: true": "exit 0, E = 0.25 MPa used silently",
    "cal model error -0.1": "exit 0, accepted as given",
    "cal samples: 5": "exit 1, TypeError traceback",
    "cal samples: null": "exit 1, TypeError traceback",
    "fit: M_sphere holds a solid cube": "exit 0, E = 5.000 MPa (the bound), no warning",
    "fit: wrong cavities in the sample table": "exit 0, E at a bound, δ₀ = -8.09 mm written",
    "fit: M_sphere holds a larger cavity": "exit 0, E = 0.020 MPa (the lower bound) written",
    "fit: one reference, one force": "exit 1, OverflowError or NaN in the file",
    "calibrate model --on ,": "every sample (a full FEM calibration starts)",
    "calibrate model --gripper ,": "every gripper",
    "estimate --families sphere,,cube": "accepted as sphere,cube",
    "readings 0.5 mm on every jaw": "exit 0, sphere r = 21.0 (table's edge)",
    "readings 0.8 mm on every jaw": "exit 0, sphere r = 21.0 (table's edge)",
    "readings 0.001 mm on every jaw": "exit 0, cube a = 42 (table's edge)",
    "readings 20 mm on every jaw": "exit 0, cube a = 42 (table's edge)",
}


class _PowerResponse:
    """A hand-made FEM response (the ``measurement_model.Response`` protocol): depth ∝ (F·E0/E)^0.9,
    ``k`` mm at 7.5 N and E0 = 0.25 MPa; what a cube of that compliance would read in FEM."""

    def __init__(self, k: float):
        self.k = k

    def depths_at(self, force_n, e_mpa: float):
        d = self.k * (force_n * 0.25 / e_mpa / 7.5) ** 0.9
        return d, d, False


def _cli_in_process(argv: list[str]) -> str:
    """Exit code and the first line of stderr that says the outcome (an error, or the note that
    the readings are unexplained); empty when there is none."""
    import contextlib
    import io

    from labcore.commands.cli import main as cli_main
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = cli_main(argv)
    first = next((ln for ln in err.getvalue().splitlines() if ln.startswith(("error", "note: unexplained",
                                                                              "note: S: unexplained"))), "")
    return f"exit {code}: {' '.join(first.split())[:110]}"


def _calibration_file(tmp: Path, name: str, change) -> Path:
    from labcore.models.physics_session import builtin_calibration
    d = builtin_calibration().to_dict()
    change(d)
    p = tmp / f"{name}.json"
    p.write_text(json.dumps(d))
    return p


def _fit_case(readings: dict, cavity_k: dict, on=None) -> str:
    """The calibration fit and its checks on hand-made responses (``_PowerResponse``): sample ->
    reading (mm, on ±X), sample -> the FEM compliance k its stated cavity has."""
    from labcore.core.errors import InputError
    from labcore.core.geometry import NoCavity, Sphere
    from labcore.stages.measurement_model import CalibrationJaw, fit_all, select_variant
    from labcore.models.model_calibration import check_identifiable, refusal
    names = on or list(readings)
    df = pd.DataFrame([(s, "G20", f"{sg}X:center", 1, d, 7.5) for s, d in readings.items() for sg in "+-"],
                      columns=COLUMNS)
    cavities = {s: NoCavity() if cavity_k[s] < 0.4 else Sphere(20.0) for s in names}
    try:
        check_identifiable(df[df["sample"].isin(names)], cavities, "G20")
    except InputError as exc:
        return f"refused: {str(exc)[:100]}"
    jaws = [CalibrationJaw(s, "G20", f"{sg}X:center", 7.5, readings[s], _PowerResponse(cavity_k[s]), 1)
            for s in names for sg in "+-"]
    best = select_variant(fit_all(jaws))
    why = refusal(best, cavities, {s: "name" for s in names})
    return f"refused: {why[:100]}" if why else f"accepted: E = {best.model.e_mpa:.3f} MPa, δ₀ = {best.model.offset_mm:.2f}"


def calibration_cases(tmp: Path) -> list[tuple[str, str, object]]:
    """Issue 22's calibration and out-of-range cases (after: the outcome now)."""
    def cal(name, key, value):
        def change(d):
            if value is KeyError:
                d["models"]["G20"].pop(key)
            elif key in ("samples",):
                d[key] = value
            else:
                d["models"]["G20"][key] = value
        return lambda: _cli_in_process(["estimate", "--model", "physics", "--calibration",
                             str(_calibration_file(tmp, name.replace(" ", "_"), change))])

    def flat(depth):
        p = tmp / f"flat_{depth}.csv"
        p.write_text(HEADER + "".join(f"S,G20,{sg}{a}:center,1,{depth},\n" for a in "XYZ" for sg in "+-"))
        return lambda: _cli_in_process(["estimate", str(p), "--model", "physics"])

    solid, sphere = 0.3, 0.8  # FEM compliances (mm at 7.5 N, E0) of the solid cube and a sphere r=20
    rows = [
        ("cal δ₀ = 50 mm", "exit 2", cal("d50", "offset_mm", 50.0)),
        ("cal δ₀ = -5 mm", "exit 2", cal("dm5", "offset_mm", -5.0)),
        ("cal E = -0.6 MPa", "exit 2", cal("eneg", "e_mpa", -0.6)),
        ("cal E = 1e6 MPa", "exit 2", cal("ebig", "e_mpa", 1e6)),
        ("cal E = NaN", "exit 2", cal("enan", "e_mpa", float("nan"))),
        ("cal E = 0", "exit 2", cal("e0", "e_mpa", 0.0)),
        ("cal E = inf", "exit 2", cal("einf", "e_mpa", float("inf"))),
        ('cal e_mpa "0.6" (a string)', "exit 2", cal("estr", "e_mpa", "0.6")),
        ("cal e_mpa missing, calibrated: true", "exit 2", cal("nokey", "e_mpa", KeyError)),
        ("cal model error -0.1", "exit 2", cal("errneg", "sample_rel_error", -0.1)),
        ("cal samples: 5", "exit 2", cal("s5", "samples", 5)),
        ("cal samples: null", "exit 2", cal("snull", "samples", None)),
        ("fit: M_sphere holds a solid cube", "refused",
         lambda: _fit_case({"M_full": 1.30, "M_sphere": 1.30}, {"M_full": solid, "M_sphere": sphere})),
        ("fit: wrong cavities in the sample table", "refused",
         lambda: _fit_case({"M_full": 1.30, "M_sphere": 2.00}, {"M_full": sphere, "M_sphere": solid})),
        ("fit: M_sphere holds a larger cavity", "refused",
         lambda: _fit_case({"M_full": 1.30, "M_sphere": 6.36}, {"M_full": solid, "M_sphere": sphere})),
        ("fit: right cavities (control)", "accepted",
         lambda: _fit_case({"M_full": 1.30, "M_sphere": 2.00}, {"M_full": solid, "M_sphere": sphere})),
        ("fit: one reference, one force", "refused",
         lambda: _fit_case({"M_full": 1.30, "M_sphere": 2.00}, {"M_full": solid, "M_sphere": sphere}, ["M_full"])),
        ("calibrate model --on ,", "exit 2", lambda: _cli_in_process(["calibrate", "model", "--on", ","])),
        ("calibrate model --gripper ,", "exit 2", lambda: _cli_in_process(["calibrate", "model", "--gripper", ","])),
        ("estimate --families sphere,,cube", "exit 2", lambda: _cli_in_process(["estimate", "--families", "sphere,,cube"])),
        ("readings 0.5 mm on every jaw", "exit 0: note: unexplained", flat(0.5)),
        ("readings 0.8 mm on every jaw", "exit 0: note: unexplained", flat(0.8)),
        ("readings 0.001 mm on every jaw", "exit 0: note: unexplained", flat(0.001)),
        ("readings 20 mm on every jaw", "exit 0: note: unexplained", flat(20.0)),
    ]
    return rows


def print_calibration_cases(tmp: Path) -> None:
    rows = calibration_cases(tmp)
    width = max(len(name) for name, _, _ in rows)
    print("\nissue 22: calibrations and out-of-range readings (before: on the base commit, or as the issue reported)")
    for name, expected, fn in rows:
        said = outcome(fn)  # each case says its outcome itself (exit code, refused, accepted)
        got = said.removeprefix("accepted: ")  # a return value outcome() wrapped as accepted
        ok = "ok" if said.startswith(expected) or got.startswith(expected) else "MISMATCH"
        before = CALIBRATION_BEFORE.get(name, "–")
        print(f"{name:{width}s}  expect {expected:26s}  {ok:8s}  before: {before:48s}  now: {got}")


def main() -> None:
    logging.basicConfig(level=logging.ERROR)  # the cache's "corrupt" warnings are the expected outcome here
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rows = table_cases(tmp) + log_cases(tmp) + cache_cases(tmp) + app_cases(tmp)
        width = max(len(name) for name, _, _ in rows)
        for name, expected, fn in rows:
            got = outcome(fn)
            ok = "ok" if got.startswith(expected) else "MISMATCH"
            print(f"{name:{width}s}  expect {expected:8s}  {ok:8s}  {got}")
    print_surrogate_cases()
    print("\nissue 22 (probe --out, outputs, interrupts): before → now")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for name, expected, fn in probe_out_cases(tmp) + command_output_cases(tmp):
            got = _status(fn)
            ok = "ok" if got.startswith(expected) else "MISMATCH"
            print(f"{name}\n    before: {BEFORE_22[name]}\n    now ({ok}): {got}")
        print_calibration_cases(tmp)


if __name__ == "__main__":
    main()

"""The bad inputs and cache corruptions of issue 8, run at library level: one line per case
with what happens now (refused with the message, a cache miss, or accepted).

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

from labcore.data import COLUMNS, DataError, MeasurementLog, check_force_at_f_max, load_measurements, load_samples
from labcore.geometry import Sphere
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
    if isinstance(result, str) and result.startswith(("MISS", "HIT")):  # a cache lookup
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


def _cli(*args) -> tuple[int, str]:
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
        code, line = _cli("estimate", "--model", "physics", "--surrogate", str(f), "--out", str(out))
        if code == 0:
            best = {r["sample"]: r["cavity"] for r in json.loads(out.read_text())["results"]}
            est = "estimate exit 0, M_sphere " + re.sub(r"\d+\.\d+", lambda m: f"{float(m.group()):.1f}", best["M_sphere"])
        else:
            est = f"estimate exit {code}: {line}"
        code, line = _cli("surrogate", "check", "--table", str(f))
        rows.append((name, est, f"check exit {code}" + (f": {line}" if code else "")))
    return rows


def print_surrogate_cases() -> None:
    with tempfile.TemporaryDirectory() as d:
        for name, est, check in surrogate_cases(Path(d)):
            before = SURROGATE_BEFORE.get(name, ("?", "?"))
            want = "exit 0" if name == "unchanged copy" else "exit 2"
            ok = "ok" if want in est and check.startswith(f"check {want}") else "MISMATCH"
            print(f"surrogate: {name} [{ok}]\n  before: {before[0]}; {before[1]}\n  after:  {est}\n          {check}")


def main() -> None:
    logging.basicConfig(level=logging.ERROR)  # the cache's "corrupt" warnings are the expected outcome here
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rows = table_cases(tmp) + log_cases(tmp) + cache_cases(tmp)
        width = max(len(name) for name, _, _ in rows)
        for name, expected, fn in rows:
            got = outcome(fn)
            ok = "ok" if got.startswith(expected) else "MISMATCH"
            print(f"{name:{width}s}  expect {expected:8s}  {ok:8s}  {got}")
    print_surrogate_cases()


if __name__ == "__main__":
    main()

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
import tempfile
import warnings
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


if __name__ == "__main__":
    main()

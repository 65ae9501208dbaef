"""How long and how much memory a large measurement table takes: the whole ``estimate``
command on it, and reading and validating it alone.

    python bench/table_scale.py                  # one million readings, CSV and Parquet
    python bench/table_scale.py --rows 200000 --format csv
    python bench/table_scale.py --no-load        # the command only

The command (issue 21): a table of ``--rows`` readings of the five reference cubes (the
built-in example's six centred jaws each, repeated with 3 % noise per reading) is run through
``python -m labcore estimate TABLE`` with its default model, in a fresh interpreter per
format, and the script prints its wall time, its CPU time (user and system: other processes
on a shared machine do not inflate it) and its peak resident memory (VmHWM, read by a
stdlib-only wrapper as the command exits; the wrapper runs the CLI's ``__main__`` as ``-m``
does). Target: ≤ 10 s and ≤ 600 MB for a million readings. With the default model the table
calibrates its own bench on its M_full and M_sphere (FEM curves from the grasp cache under
HOME: a cold cache adds the FEM solves) and the physics model estimates the five cubes.

The load (issue 8): a valid table of ``--rows`` jaw readings (samples × both grippers × all
54 locations × repetitions, depths 1-10 mm, half the forces empty) is loaded with
``labcore.core.data.load_measurements`` in a fresh child process per format, which prints the wall
time of the load and the child's peak resident memory (VmHWM; it includes the interpreter,
numpy and pandas, printed separately as the "idle child" figure, measured before the load).
Target: ≤ 5 s and ≤ 500 MB for a million readings.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from labcore.core.data import COLUMNS, example_measurements_path, load_measurements
from labcore.core.locations import GRIPPERS, LOCATIONS


def make_table(rows: int, seed: int = 0) -> pd.DataFrame:
    """A valid table of about ``rows`` readings (whole samples, so every jaw has its pair)."""
    per_sample_rep = len(GRIPPERS) * len(LOCATIONS)
    reps = 10
    samples = max(1, -(-rows // (per_sample_rep * reps)))
    rng = np.random.default_rng(seed)
    n = samples * reps * per_sample_rep
    idx = np.arange(n)
    loc_names = np.array([loc.name for loc in LOCATIONS])
    grippers = np.array(list(GRIPPERS))
    df = pd.DataFrame({
        "sample": np.char.add("S", (idx // (reps * per_sample_rep)).astype(str)),
        "gripper": grippers[(idx // len(LOCATIONS)) % len(GRIPPERS)],
        "location": loc_names[idx % len(LOCATIONS)],
        "repetition": (idx // per_sample_rep) % reps + 1,
        "depth_mm": np.round(rng.uniform(1.0, 10.0, n), 3),
        "force_n": np.where(rng.random(n) < 0.5, np.nan, 7.5),
    })
    return df[COLUMNS]


def reference_table(rows: int, seed: int = 0) -> pd.DataFrame:
    """About ``rows`` readings of the five reference cubes: every jaw of the built-in example
    repeated (whole repetitions, so every jaw keeps its pair), each reading its median times
    1 + 3 % noise."""
    example = pd.read_csv(example_measurements_path())
    reps = max(1, -(-rows // len(example)))
    df = example.loc[example.index.repeat(reps)].reset_index(drop=True)
    df["repetition"] = np.tile(np.arange(1, reps + 1), len(example))
    rng = np.random.default_rng(seed)
    df["depth_mm"] = np.round(df["depth_mm"] * (1 + 0.03 * rng.standard_normal(len(df))), 4)
    return df[COLUMNS]


#: the wrapper the command runs in: stdlib only, so that what it measures is the CLI's own
#: start-up and work; it runs labcore's ``__main__`` as ``python -m labcore`` does and writes
#: the process's peak memory and CPU time to the file named by $TABLE_SCALE_STATS
COMMAND_WRAPPER = """
import json, os, runpy, sys
sys.argv = ["labcore", *sys.argv[1:]]
code = 0
try:
    runpy.run_module("labcore", run_name="__main__", alter_sys=True)
except SystemExit as exc:
    code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
hwm = next((int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:")), -1)
t = os.times()
with open(os.environ["TABLE_SCALE_STATS"], "w") as f:
    json.dump({"code": code, "peak_kb": hwm, "user_s": t.user, "system_s": t.system}, f)
sys.exit(code)
"""


def command_figures(path: Path, folder: Path) -> dict:
    """Wall, user and system time and peak memory of ``python -m labcore estimate PATH``."""
    stats = folder / "stats.json"
    env = {**os.environ, "TABLE_SCALE_STATS": str(stats)}
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", COMMAND_WRAPPER, "estimate", str(path), "--out",
                          str(folder / "estimate.json")], capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t
    if out.returncode != 0:
        raise RuntimeError(f"exit {out.returncode}:\n{out.stderr[-3000:]}")
    r = json.loads(stats.read_text())
    model = next((line for line in out.stderr.splitlines() if line.startswith("model:")), "model: ?")
    return {"wall_s": wall, "user_s": r["user_s"], "system_s": r["system_s"], "peak_mb": r["peak_kb"] / 1024,
            "model": model}


def peak_rss_kb() -> int:
    """Peak resident memory of this process (kB). Linux's VmHWM, not ``ru_maxrss``: after
    fork + exec, ``ru_maxrss`` starts from the parent's peak (here: the parent holding the
    generated table), which would hide the child's own figure."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def child(path: str) -> None:
    base_kb = peak_rss_kb()
    t0 = time.perf_counter()
    df = load_measurements(path)
    seconds = time.perf_counter() - t0
    peak_kb = peak_rss_kb()
    print(json.dumps({"rows": len(df), "seconds": seconds, "peak_mb": peak_kb / 1024, "baseline_mb": base_kb / 1024}))


def write_table(df: pd.DataFrame, path: Path) -> Path:
    """``df`` as CSV or Parquet, by the file's suffix."""
    if path.suffix == ".csv":
        df.to_csv(path, index=False, float_format="%.6g")
    else:
        df.to_parquet(path, index=False)
    return path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", type=int, default=1_000_000)
    p.add_argument("--format", choices=("csv", "parquet", "both"), default="both")
    p.add_argument("--no-load", action="store_true", help="time the estimate command only, not the load alone")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        child(args.child)
        return
    formats = ("csv", "parquet") if args.format == "both" else (args.format,)
    with tempfile.TemporaryDirectory() as d:
        ref = reference_table(args.rows)
        print(f"`python -m labcore estimate TABLE` (default model) on {len(ref)} readings of the five reference "
              f"cubes ({ref['repetition'].max()} repetitions of each jaw); load average "
              f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        for fmt in formats:
            path = write_table(ref, Path(d) / f"reference.{fmt}")
            try:
                r = command_figures(path, Path(d))
            except RuntimeError as exc:
                print(f"{fmt}: the command failed: {exc}")
                continue
            print(f"{fmt:8s} {path.stat().st_size / 1e6:7.1f} MB file   wall {r['wall_s']:6.2f} s   CPU user "
                  f"{r['user_s']:6.2f} s + system {r['system_s']:5.2f} s   peak RSS {r['peak_mb']:6.0f} MB   "
                  f"(goal ≤ 10 s, ≤ 600 MB; {r['model'][:60]}…)")
        del ref
        if args.no_load:
            return
        print("\nreading and validating alone (labcore.core.data.load_measurements):")
        df = make_table(args.rows)
        print(f"{len(df)} readings ({df['sample'].nunique()} samples × 2 grippers × 54 locations × 10 repetitions)")
        for fmt in formats:
            path = write_table(df, Path(d) / f"table.{fmt}")
            out = subprocess.run([sys.executable, __file__, "--child", str(path)], capture_output=True, text=True)
            if out.returncode != 0:
                print(f"{fmt}: the load failed:\n{out.stderr}")
                continue
            r = json.loads(out.stdout)
            print(f"{fmt:8s} {path.stat().st_size / 1e6:7.1f} MB file   load {r['seconds']:6.2f} s   "
                  f"peak RSS {r['peak_mb']:6.0f} MB (idle child {r['baseline_mb']:.0f} MB)")


if __name__ == "__main__":
    main()

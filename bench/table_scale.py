"""How long and how much memory reading and validating a large measurement table takes.

    python bench/table_scale.py                  # one million readings, CSV and Parquet
    python bench/table_scale.py --rows 200000 --format csv

Writes a valid table of ``--rows`` jaw readings (samples × both grippers × all 54 locations ×
repetitions, depths 1-10 mm, half the forces empty) to a temporary folder, then loads it with
``labcore.data.load_measurements`` in a fresh child process per format and prints the wall
time of the load and the child's peak resident memory (VmHWM; it includes the
interpreter, numpy and pandas, printed separately as the "idle child" figure, measured before the load).
Target (issue 8): ≤ 5 s and ≤ 500 MB for a million readings.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from labcore.data import COLUMNS, load_measurements
from labcore.locations import GRIPPERS, LOCATIONS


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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", type=int, default=1_000_000)
    p.add_argument("--format", choices=("csv", "parquet", "both"), default="both")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        child(args.child)
        return
    formats = ("csv", "parquet") if args.format == "both" else (args.format,)
    with tempfile.TemporaryDirectory() as d:
        df = make_table(args.rows)
        print(f"{len(df)} readings ({df['sample'].nunique()} samples × 2 grippers × 54 locations × 10 repetitions)")
        for fmt in formats:
            path = Path(d) / f"table.{fmt}"
            if fmt == "csv":
                df.to_csv(path, index=False, float_format="%.6g")
            else:
                df.to_parquet(path, index=False)
            out = subprocess.run([sys.executable, __file__, "--child", str(path)], capture_output=True, text=True)
            if out.returncode != 0:
                print(f"{fmt}: the load failed:\n{out.stderr}")
                continue
            r = json.loads(out.stdout)
            print(f"{fmt:8s} {path.stat().st_size / 1e6:7.1f} MB file   load {r['seconds']:6.2f} s   "
                  f"peak RSS {r['peak_mb']:6.0f} MB (idle child {r['baseline_mb']:.0f} MB)")


if __name__ == "__main__":
    main()

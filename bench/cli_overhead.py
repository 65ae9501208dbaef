"""What the command line costs over the same work done in-process (issue 21: ≤ 1 s a command).

    python bench/cli_overhead.py                  # help, squeeze, estimate, correct, select
    python bench/cli_overhead.py --only estimate --repeat 3

For each command, three wall times, each the best of ``--repeat`` runs:

- ``cli``: ``python -m labcore ARGS`` in a fresh process, start-up and imports included;
- ``in-process``: a fresh process first imports every module that one run of the command
  loads (listed by an untimed run in another process: lazy imports inside the command count
  as imports, not as work), then times ``labcore.commands.cli.main(ARGS)``: the same work, without
  start-up;
- ``overhead`` = cli − in-process: interpreter start, imports, argument parsing.

The FEM commands read the grasp cache (``$CAVITYLAB_CACHE``, default a folder under the
system's temporary directory, kept between runs), which one untimed run fills first, so
the figures compare like with like: the cached path the issue asks about (select, correct
"from cache"). ``squeeze`` is timed with ``--no-cache`` too (a real solve), as the issue
reported it. Prints one table; the machine's load distorts every figure alike.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: name → (the command line, the module whose import the in-process figure pre-pays)
CASES: dict[str, tuple[list[str], str]] = {
    "help": (["--help"], "labcore.commands.cli"),
    "squeeze": (["squeeze", "sphere:r=20", "--gripper", "G20", "--location", "X:center", "--depth", "1.3", "--json"],
                "labcore.commands.squeeze"),
    "squeeze --no-cache": (["squeeze", "sphere:r=20", "--gripper", "G20", "--location", "X:center", "--depth",
                            "1.3", "--json", "--no-cache"], "labcore.commands.squeeze"),
    "estimate": (["estimate"], "labcore.commands.estimate"),
    "correct": (["correct", "{one_sample}", "--model", "influence", "--samples", "{samples}", "--mesh-scale", "2"],
                "labcore.commands.correct"),
    "select": (["select", "--gripper", "G20", "--mesh-scale", "2", "--json"], "labcore.commands.select"),
}

#: one run of the command in-process; prints the modules it loaded, one JSON list
LIST_MODULES = """
import contextlib, io, json, sys
from labcore.commands.cli import main
with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
    try:
        main({argv!r})
    except SystemExit:
        pass
print(json.dumps(sorted(sys.modules)))
"""

IN_PROCESS = """
import importlib, sys, time, io, contextlib, warnings
importlib.import_module({module!r})
warnings.simplefilter("ignore")
for name in {modules!r}:
    try:  # a module's import order can matter (e.g. a package's private submodule): skip those
        importlib.import_module(name)
    except Exception:
        pass
from labcore.commands.cli import main
t0 = time.perf_counter()
with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
    try:
        main({argv!r})
    except SystemExit:
        pass
print(time.perf_counter() - t0)
"""


def _inputs(folder: Path) -> dict[str, str]:
    """A one-sample table (M_sphere of the built-in example) and the reference cubes' sample
    table, so ``correct`` replays one cavity rather than five."""
    from labcore.core.data import load_measurements
    from labcore.core.reference import REFERENCE_CUBES

    df = load_measurements()
    one = folder / "m_sphere.csv"
    df[df["sample"] == "M_sphere"].to_csv(one, index=False)
    samples = folder / "samples.csv"  # the cavity syntax holds commas: quoted by csv
    with samples.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["sample", "mass_g", "cavity"])
        w.writerows([n, c.mass_g, c.cavity] for n, c in REFERENCE_CUBES.items())
    return {"one_sample": str(one), "samples": str(samples)}


def _cli(argv: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "labcore", *argv], cwd=ROOT, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if out.returncode != 0:
        raise SystemExit(f"python -m labcore {' '.join(argv)} exited {out.returncode}:\n{out.stderr[-2000:]}")
    return seconds


def _loaded_modules(argv: list[str], env: dict) -> list[str]:
    code = LIST_MODULES.format(argv=argv)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    return [m for m in json.loads(out.stdout.strip().splitlines()[-1]) if not m.startswith("__")]


def _in_process(argv: list[str], module: str, env: dict) -> float:
    code = IN_PROCESS.format(module=module, argv=argv, modules=_loaded_modules(argv, env))
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", help="comma-separated cases (default: all): " + ", ".join(CASES))
    ap.add_argument("--repeat", type=int, default=2, help="runs per figure, the best is printed (default 2)")
    args = ap.parse_args()
    names = args.only.split(",") if args.only else list(CASES)
    env = dict(os.environ)
    env.setdefault("CAVITYLAB_CACHE", str(Path(tempfile.gettempdir()) / "cavitylab-bench-cache"))
    with tempfile.TemporaryDirectory() as tmp:
        inputs = _inputs(Path(tmp))
        print(f"{'command':<20} {'cli s':>8} {'in-process s':>13} {'overhead s':>11}")
        for name in names:
            template, module = CASES[name]
            argv = [a.format(**inputs) for a in template]
            if "--no-cache" not in argv and name != "help":
                _cli(argv, env)  # untimed: fills the grasp cache and the OS's file cache
            cli = min(_cli(argv, env) for _ in range(args.repeat))
            inproc = min(_in_process(argv, module, env) for _ in range(args.repeat))
            print(f"{name:<20} {cli:8.2f} {inproc:13.2f} {cli - inproc:11.2f}", flush=True)


if __name__ == "__main__":
    main()

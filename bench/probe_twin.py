"""Acceptance of the twin (issue 9, item 10): ``probe --sim`` on the five reference cubes with the
three centred pairs and 10 repetitions, noise on, then ``estimate`` with the cubes' masses.

Prints, per cube: the median depth per jaw and the repetitions' std, the family estimate
returns (with and without the masses), the twin's true jaw force at the stop (hidden from the
probe: how far the calibrated stop lands from F_MAX on each cube), and the wall time per
simulated grasp beyond the FEM solve (the FEM answers are cached across repetitions; a cold cache solves 15 grasps first,
about 7 min on 2 cores).

    python bench/probe_twin.py [--repetitions 10] [--workdir DIR] [--twin-seed 0]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hardware.probe import ProbeRun, ProbeSettings
from hardware.twin import FemCube, GripperTruth, TwinNoise, build_sim_bench, calibrate_twin_gripper
from labcore.cli import estimate_all
from labcore.data import example_samples_path, load_measurements, load_samples
from labcore.estimation import EstimationSettings
from labcore.geometry import parse_cavity
from labcore.locations import parse_group
from sim.scene import BenchScene
from sim.simulator import FemSimulator

CUBES = ("M_full", "M_sphere", "M_cuboid", "M_cube", "M_pyramid")
GROUPS = ("X:center", "Y:center", "Z:center")
TRUE_FAMILY = {"M_full": "none", "M_sphere": "sphere", "M_cuboid": "cuboid", "M_cube": "cube", "M_pyramid": "pyramid"}


def calibrations(scene, twin_seed: int):
    bench = build_sim_bench(None, "G20", truth=GripperTruth.drawn(twin_seed), seed=99, scene=scene)
    w = bench.world
    cals = calibrate_twin_gripper(bench)
    gap, force = cals["gripper_gap"], cals["gripper_force"]
    print(f"calibrations: gap rms {gap.rms_residual:.3f} mm; force rms {force.rms_residual:.3f} N, stop "
          f"{force.extra['stop_current_ma']:.1f} mA (true {w.truth.current_ma(7.5):.1f} mA)")
    return cals


def _watch_stop_force(bench, forces: list) -> None:
    """Record the twin's true jaw force after every close (hidden from the probe): how far the
    calibrated stop condition lands from F_MAX on each cube."""
    close, world = bench.gripper.close_until, bench.world

    def watched(*a, **kw):
        r = close(*a, **kw)
        forces.append(world.hold.force_n)
        return r
    bench.gripper.close_until = watched


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repetitions", type=int, default=10)
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--twin-seed", type=int, default=0)
    ap.add_argument("--seed", type=int, default=10, help="noise seed of the first cube (the others follow)")
    args = ap.parse_args(argv)
    work = Path(args.workdir or tempfile.mkdtemp(prefix="probe_twin_"))
    work.mkdir(parents=True, exist_ok=True)
    out = work / "run.csv"
    if out.exists():
        out.unlink()
        (work / "run.csv.raw.jsonl").unlink(missing_ok=True)
    scene = BenchScene("G20")
    cals = calibrations(scene, args.twin_seed)
    per_grasp, fem_s, stop_forces = [], 0.0, {}
    for i, name in enumerate(CUBES):
        cube = FemCube(parse_cavity(name), "G20", FemSimulator())
        t0 = time.perf_counter()
        for g in GROUPS:
            cube.answer(parse_group(g))
        fem_s += time.perf_counter() - t0
        bench = build_sim_bench(cube, "G20", truth=GripperTruth.drawn(args.twin_seed), noise=TwinNoise(), seed=args.seed + i,
                                gap_calibration=cals["gripper_gap"], scene=scene)
        bench.calibrations = cals
        _watch_stop_force(bench, stop_forces.setdefault(name, []))
        run = ProbeRun(bench, bench.tracker.cube_pose, bench.reorient_cube, name, out,
                       ProbeSettings(repetitions=args.repetitions))
        run.run(GROUPS)
        per_grasp += run.grasp_seconds
    df = load_measurements(out)
    samples = load_samples(example_samples_path())
    print(f"\n{'cube':10} {'loc':10} {'median':>7} {'std':>6}   (mm, {args.repetitions} repetitions)")
    for name in CUBES:
        for loc in sorted(set(df[df["sample"] == name]["location"])):
            d = df[(df["sample"] == name) & (df["location"] == loc)]["depth_mm"]
            print(f"{name:10} {loc:10} {d.median():7.3f} {d.std(ddof=1):6.3f}")
    ok = 0
    for label, settings in (("with masses", EstimationSettings()), ("depths only", EstimationSettings(use_mass=False))):
        res = estimate_all(df, samples, settings, use_progress=False)
        print(f"\nestimate ({label}):")
        for e in res:
            fam = e.result.best.family
            right = fam == TRUE_FAMILY[e.sample]
            ok += right and label == "with masses"
            print(f"  {e.sample:10} -> {fam:8} {'right' if right else 'WRONG (true ' + TRUE_FAMILY[e.sample] + ')'}")
    print(f"\nright family with masses: {ok} / {len(CUBES)}")
    print(f"time per simulated grasp beyond the FEM (wall, {len(per_grasp)} grasps): mean "
          f"{statistics.mean(per_grasp):.3f} s, max {max(per_grasp):.3f} s; FEM answers {fem_s:.1f} s (cache)")
    f = np.concatenate([np.asarray(v) for v in stop_forces.values()])
    print(f"true jaw force at the stop (F_MAX 7.5 N, {f.size} grasps): bias {f.mean() - 7.5:+.3f} N, "
          f"scatter (std) {f.std(ddof=1):.3f} N")
    for name, v in stop_forces.items():
        print(f"  {name:10} bias {np.mean(v) - 7.5:+.3f} N, std {np.std(v, ddof=1):.3f} N")
    print(f"table: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

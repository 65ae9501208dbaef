"""Acceptance of the twin (issue 9, item 10): ``probe --sim`` on the five reference cubes with the
three centred pairs and 10 repetitions, noise on; then ``estimate`` with the cubes' masses
(the influence model, the paper's method) and from depths alone with the physics model on a
measurement model calibrated on the twin itself.

The twin is bench-like (``hardware.twin``): its cube has a hidden modulus E and its fingers
bend by a hidden δ₀ per jaw at F_MAX (defaults 0.6 MPa and 1.0 mm). Per noise seed:

1. probe the five cubes (``hardware.probe.ProbeRun`` on the twin, as ``probe --sim`` does);
2. fit the measurement model on the twin's M_full and M_sphere runs only
   (``labcore.models.model_calibration.calibrate``, what ``calibrate model --on M_full,M_sphere
   --no-air`` runs; the twin's cube seals no air), and print it beside the hidden truth;
3. estimate all five: the influence model with the masses (against the built-in baseline, as
   ``estimate`` does by default, and against the twin's own M_full, the paper's protocol) and
   without, and the physics model (``estimate --model physics``) on depths alone through that
   calibration (M_full and M_sphere are in its calibration set; the other three are held out).

Per cube: the family, the dimensions, the mean dimension error against the truth (the mean
over the cube's dimensions of |estimate − truth| / truth, as ``bench/physics_estimate.py``),
and the physics model's family probabilities. Also: the twin's true jaw force at the stop
(hidden from the probe) and the wall time per simulated grasp beyond the FEM solve (the FEM
answers are cached across repetitions and seeds; a cold cache solves the five cubes' response
curves first, about 9 CPU-minutes).

    python bench/probe_twin.py [--seeds 10,20,30,40] [--repetitions 10] [--twin-young 0.6]
                               [--twin-offset 1.0] [--twin-seed 0] [--workdir DIR]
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
from hardware.twin import (TWIN_E_MPA, TWIN_OFFSET_MM, FemCube, GripperTruth, TwinNoise, build_sim_bench,
                           calibrate_twin_gripper)
from labcore.core.data import example_samples_path, load_measurements, load_samples
from labcore.stages.estimation import EstimationSettings
from labcore.core.locations import F_MAX, parse_group
from labcore.models.model_calibration import calibrate
from labcore.stages.physics_estimation import PhysicsSettings
from labcore.models.physics_session import dims_with_intervals, estimate_physics_samples
from labcore.core.reference import REFERENCE_CUBES
from labcore.workflow.session import estimate_samples
from physics_estimate import mean_dimension_error  # the sibling bench script's metric (one definition)
from sim.scene import BenchScene
from sim.simulator import FemSimulator

CUBES = tuple(REFERENCE_CUBES)
GROUPS = ("X:center", "Y:center", "Z:center")
CALIBRATION_SAMPLES = ["M_full", "M_sphere"]
#: (label, masses, baseline sample) of the influence model's runs: as ``estimate`` runs by default
#: (the built-in baseline: the paper's bench's M_full, 1.30 mm), and as the paper's protocol (the
#: bench's own M_full is the baseline, so M_full itself is not estimated)
INFLUENCE_RUNS = (("influence, with masses", True, None),
                  ("influence, with masses, the twin's M_full as baseline", True, "M_full"),
                  ("influence, depths only, the twin's M_full as baseline", False, "M_full"))


def gripper_calibrations(scene, twin_seed: int):
    bench = build_sim_bench(None, scene.gripper, truth=GripperTruth.drawn(twin_seed), seed=99, scene=scene)
    w = bench.world
    cals = calibrate_twin_gripper(bench)
    gap, force = cals["gripper_gap"], cals["gripper_force"]
    print(f"gripper calibrations: gap rms {gap.rms_residual:.3f} mm; force rms {force.rms_residual:.3f} N, stop "
          f"{force.extra['stop_current_ma']:.1f} mA (true {w.truth.current_ma(F_MAX):.1f} mA)")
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


def probe_all(scene, cals, truth: GripperTruth, e_mpa: float, reps: int, seed: int, out: Path, stats: dict) -> None:
    """The five cubes on the twin into ``out``; grasp times, FEM time and stop forces into ``stats``."""
    for i, name in enumerate(CUBES):
        cube = FemCube(REFERENCE_CUBES[name].cavity, scene.gripper, FemSimulator(), e_mpa=e_mpa)
        t0 = time.perf_counter()
        for g in GROUPS:
            cube.answer(parse_group(g))
        stats["fem_s"] += time.perf_counter() - t0
        bench = build_sim_bench(cube, scene.gripper, truth=truth, noise=TwinNoise(), seed=seed + i,
                                gap_calibration=cals["gripper_gap"], scene=scene)
        bench.calibrations = cals
        _watch_stop_force(bench, stats["stop_forces"].setdefault(name, []))
        run = ProbeRun(bench, bench.tracker.cube_pose, bench.reorient_cube, name, out, ProbeSettings(repetitions=reps))
        run.run(GROUPS)
        stats["grasp_s"] += run.grasp_seconds


def print_depths(df, reps: int) -> None:
    print(f"  {'cube':10} {'loc':10} {'median':>7} {'std':>6}   (mm, {reps} repetitions)")
    for name in CUBES:
        for loc in sorted(set(df[df["sample"] == name]["location"])):
            d = df[(df["sample"] == name) & (df["location"] == loc)]["depth_mm"]
            print(f"  {name:10} {loc:10} {d.median():7.3f} {d.std(ddof=1):6.3f}")


def print_model(cal, e_true: float, d0_true: float, mean_force_n: float) -> tuple[float, float]:
    gripper = next(iter(cal.models))
    fit = cal.fits[gripper][cal.selected[gripper]]
    est, ci = fit["estimate"], fit["interval95"]
    e, d0 = est["e_mpa"], est.get("offset_mm", 0.0)
    e_ci, d_ci = ci["e_mpa"], ci.get("offset_mm", (0.0, 0.0))
    print(f"  measurement model on {'+'.join(CALIBRATION_SAMPLES)} ({cal.selected[gripper]}, RMS "
          f"{100 * fit['rms_rel']:.1f} %): E = {e:.3f} [{e_ci[0]:.3f}, {e_ci[1]:.3f}] MPa (twin {e_true:g}), "
          f"δ₀ = {d0:.3f} [{d_ci[0]:.3f}, {d_ci[1]:.3f}] mm (twin {d0_true:g})")
    # the stop lands off F_MAX: the twin's readings are its E at the true force, read as at 7.5 N
    print(f"    (at the mean true stop force {mean_force_n:.3f} N the twin reads as E = "
          f"{e_true * F_MAX / mean_force_n:.3f} MPa, δ₀ = {d0_true * mean_force_n / F_MAX:.3f} mm would at 7.5 N)")
    return e, d0


def _err(est, truth) -> str:
    v = mean_dimension_error(est, truth)
    return "   –  " if v is None else f"{v:5.1f} %"


def estimates(df, samples, cal) -> dict[str, dict[str, bool]]:
    """Print every estimate; returns {estimator: {cube: family right}}."""
    right: dict[str, dict[str, bool]] = {}
    for label, use_mass, baseline in INFLUENCE_RUNS:
        print(f"  {label}:")
        right[label] = {}
        for e in estimate_samples(df, samples, EstimationSettings(use_mass=use_mass), baseline):
            truth = REFERENCE_CUBES[e.sample].cavity
            best = e.result.best
            right[label][e.sample] = best.family == truth.family
            print(f"    {e.sample:10} -> {best.family:8} {'right' if right[label][e.sample] else 'WRONG':5} "
                  f"err {_err(best.cavity, truth)}  {best.cavity}")
    label = "physics, depths only"
    print(f"  {label} (through the twin's calibration):")
    right[label] = {}
    for e in estimate_physics_samples(df, samples, cal, settings=PhysicsSettings(use_mass=False)):
        truth = REFERENCE_CUBES[e.sample].cavity
        best = e.result.best
        right[label][e.sample] = best.family == truth.family
        probs = ", ".join(f"{f} {p:.2f}" for f, p in sorted(e.result.probabilities().items(), key=lambda x: -x[1])
                          if p >= 0.005)
        print(f"    {e.sample:10} -> {best.family:8} {'right' if right[label][e.sample] else 'WRONG':5} "
              f"err {_err(best.cavity, truth)}  {dims_with_intervals(best)}  (P: {probs})")
    return right


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="10,20,30,40", help="noise seeds, comma-separated (one full run each)")
    ap.add_argument("--repetitions", type=int, default=10)
    ap.add_argument("--twin-young", type=float, default=TWIN_E_MPA, help="the twin cube's hidden E (MPa)")
    ap.add_argument("--twin-offset", type=float, default=TWIN_OFFSET_MM, help="the twin's hidden δ₀ (mm)")
    ap.add_argument("--twin-seed", type=int, default=0)
    ap.add_argument("--gripper", default="G20", help="G20 or G25 (the physics model needs its surrogate table)")
    ap.add_argument("--workdir", default=None)
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    work = Path(args.workdir or tempfile.mkdtemp(prefix="probe_twin_"))
    work.mkdir(parents=True, exist_ok=True)
    scene = BenchScene(args.gripper)
    cals = gripper_calibrations(scene, args.twin_seed)
    truth = GripperTruth.drawn(args.twin_seed).with_offset(args.twin_offset)
    samples = load_samples(example_samples_path())
    stats = {"grasp_s": [], "fem_s": 0.0, "stop_forces": {}}
    summary = []
    for seed in seeds:
        out = work / f"run_seed{seed}.csv"
        out.unlink(missing_ok=True)
        Path(f"{out}.raw.jsonl").unlink(missing_ok=True)
        print(f"\n=== noise seed {seed} (twin: E = {args.twin_young:g} MPa, δ₀ = {args.twin_offset:g} mm) ===")
        n_before = {k: len(v) for k, v in stats["stop_forces"].items()}
        probe_all(scene, cals, truth, args.twin_young, args.repetitions, seed, out, stats)
        df = load_measurements(out)
        print_depths(df, args.repetitions)
        forces = np.concatenate([v[n_before.get(k, 0):] for k, v in stats["stop_forces"].items()])
        cal = calibrate(str(out), str(example_samples_path()), CALIBRATION_SAMPLES, grippers=[args.gripper], air=False,
                        workers=1)
        e, d0 = print_model(cal, args.twin_young, args.twin_offset, float(forces.mean()))
        right = estimates(df, samples, cal)
        summary.append((seed, e, d0, {k: (sum(v.values()), len(v)) for k, v in right.items()}))
    print(f"\n=== summary over noise seeds (families right; calibrated E, δ₀; "
          f"twin {args.twin_young:g} MPa, {args.twin_offset:g} mm) ===")
    for seed, e, d0, counts in summary:
        print(f"  seed {seed}: E {e:.3f} MPa, δ₀ {d0:.3f} mm")
        for k, (n_right, n) in counts.items():
            print(f"    {k}: {n_right}/{n}")
    g = stats["grasp_s"]
    print(f"time per simulated grasp beyond the FEM (wall, {len(g)} grasps): mean {statistics.mean(g):.3f} s, "
          f"max {max(g):.3f} s; FEM answers {stats['fem_s']:.1f} s (cache)")
    f = np.concatenate([np.asarray(v) for v in stats["stop_forces"].values()])
    print(f"true jaw force at the stop (F_MAX {F_MAX:g} N, {f.size} grasps): bias {f.mean() - F_MAX:+.3f} N, "
          f"scatter (std) {f.std(ddof=1):.3f} N")
    for name, v in stats["stop_forces"].items():
        print(f"  {name:10} bias {np.mean(v) - F_MAX:+.3f} N, std {np.std(v, ddof=1):.3f} N")
    print(f"tables: {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

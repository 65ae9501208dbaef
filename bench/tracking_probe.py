"""The probe on the twin with the cube tracked on rendered frames (``probe --sim CAVITY
--tracking images``), against the twin's hidden truth: the tracked pose's error during each
squeeze (the pose the depths are computed from), how it was obtained (fitted free, fitted
standing on the table, or the last pose held), and the depth error that results, per jaw.

    PYTHONPATH=. python bench/tracking_probe.py [--sim M_cube] [--repetitions 3] [--renderer sapien|ray-cast]
        [--resolution 848]

The FEM answers come from the shared cache (a cold cache solves the three grasps first). Depth
errors are against the twin's true depths at the stop (``world.hold``) plus its fingers'
bending δ₀ (what a perfect tracker would read), so they include the gap calibration's and the
encoder's errors, not only the tracker's; noise is off.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from hardware.cube_pose import TrackedCube
from hardware.probe import ProbeRun, ProbeSettings
from hardware.render import d435_color_intrinsics
from hardware.tracking import closest_symmetric, rotation_angle_deg
from hardware.twin import FemCube, GripperTruth, SimCamera, TwinNoise, build_sim_bench, calibrate_twin_gripper
from labcore.core.geometry import parse_cavity
from sim.scene import BenchScene, render_device_status
from sim.simulator import FemSimulator

GROUPS = ("X:center", "Y:center", "Z:center")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sim", default="M_cube")
    ap.add_argument("--repetitions", type=int, default=3)
    ap.add_argument("--renderer", choices=("sapien", "ray-cast"), default="sapien")
    ap.add_argument("--resolution", type=int, default=848, help="image width (height in the D435's 16:9.6)")
    args = ap.parse_args()
    scene = BenchScene("G20")
    if args.renderer == "sapien" and not scene.render_ok:
        raise SystemExit(f"--renderer sapien: {render_device_status()[1]}")
    cals = calibrate_twin_gripper(build_sim_bench(None, "G20", truth=GripperTruth.drawn(0), seed=7, scene=scene))
    cube = FemCube(parse_cavity(args.sim), "G20", FemSimulator())
    bench = build_sim_bench(cube, "G20", truth=GripperTruth.drawn(0), noise=TwinNoise.off(), seed=1,
                            gap_calibration=cals["gripper_gap"], scene=scene)
    bench.calibrations = cals
    w = bench.world
    k = d435_color_intrinsics(args.resolution, round(args.resolution * 480 / 848))
    camera = SimCamera(w, k, use_sapien=args.renderer == "sapien")
    tracked = TrackedCube(camera, bench.arm, bench.gripper, bench.T_base_cam, 20.0)
    tracked.expect(w.T_base_cube[:3, :3])
    squeezes = []

    def track() -> np.ndarray:
        T = tracked()
        if w.hold is not None:  # mid-squeeze: the pose the depths come from
            truth = w.T_base_cube
            R = closest_symmetric(truth[:3, :3], T[:3, :3])
            err = truth[:3, :3].T @ (T[:3, 3] - truth[:3, 3]) * 1e3  # in the cube's frame, mm
            squeezes.append({"err_mm": err, "deg": rotation_angle_deg(R, T[:3, :3]), "how": dict(tracked.signals),
                             # what a perfect tracker reads: the cube's depths plus the fingers' bending δ₀
                             "true": tuple(d + w.truth.offset_mm(w.hold.force_n) for d in
                                           (w.hold.answer.depth_plus_mm, w.hold.answer.depth_minus_mm)),
                             "axis": w.hold.group.axis})
        return T

    def reorient(axis: int) -> None:
        bench.reorient_cube(axis)
        tracked.expect(w.T_base_cube[:3, :3])

    out = Path(tempfile.mkdtemp(prefix="tracking_probe_")) / "run.csv"
    t0 = time.perf_counter()
    records = ProbeRun(bench, track, reorient, args.sim, out, ProbeSettings(repetitions=args.repetitions)).run(GROUPS)
    wall = time.perf_counter() - t0
    print(f"probe --sim {args.sim} --tracking images on {args.renderer} frames {k.width}x{k.height}, noise off, "
          f"{len(records)} grasps in {wall:.0f} s")
    print(f"  {'grasp':12} {'pose':9} {'fit':9} {'err x/y/z (cube frame) mm':>28} {'deg':>5}  depth err +/- mm  "
          "faces fitted / masked")
    for rec, s in zip(records, squeezes):
        how = s["how"]
        fit = how.get("fit", "-") if how["pose"] == "fitted" else "-"
        e = s["err_mm"]
        dp, dm = rec["depth_plus_mm"] - s["true"][0], rec["depth_minus_mm"] - s["true"][1]
        print(f"  {rec['group'] + ' #' + str(rec['repetition']):12} {how['pose']:9} {fit:9} "
              f"{e[0]:+8.2f} {e[1]:+8.2f} {e[2]:+8.2f}       {s['deg']:5.2f}  {dp:+.3f} / {dm:+.3f}   "
              f"{','.join(how.get('faces_fitted', []))} / {','.join(how.get('faces_masked', []))}")
    errs = np.array([np.linalg.norm(s["err_mm"]) for s in squeezes])
    along = np.array([abs(s["err_mm"][s["axis"]]) for s in squeezes])
    print(f"  squeezed pose error: mean {errs.mean():.2f} mm, max {errs.max():.2f} mm; along the squeeze "
          f"(what splits the depths) mean {along.mean():.2f} mm, max {along.max():.2f} mm; "
          f"held {sum(s['how']['pose'] == 'held' for s in squeezes)} of {len(squeezes)}")


if __name__ == "__main__":
    main()

"""Hand-eye calibration (eye-to-hand, ChArUco board on the tool) on rendered views with a
known truth: how well the camera pose is recovered under the arm's read-back error.

    PYTHONPATH=. python bench/handeye.py [--poses 15] [--trials 3] [--width 848 --height 480]

Each trial draws new arm noise (RMS 0.1° and 0.5 mm per pose, as the m750's forward kinematics
of its encoders), chooses the poses from a rough camera guess (2°, 20 mm off), renders each view
(anti-aliased, 2 x 2 rays per pixel), detects the board, calibrates, and compares T_base_cam
with the truth. Target (issue 9): ≤ 0.2° and ≤ 1 mm.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from hardware import handeye as he
from hardware import render
from hardware.interfaces import ArmLimits
from hardware.simrig import BoardCamera, CartesianArm, perturb

T_BASE_CAM = render.look_at([0.75, -0.35, 0.45], [0.30, 0.0, 0.20])  # 0.55 m from the workspace
LIMITS = ArmLimits(np.full(6, -3.0), np.full(6, 3.0), np.array([0.05, -0.4, 0.05]), np.array([0.6, 0.4, 0.6]))


def board_mount(spec: he.BoardSpec) -> np.ndarray:
    """The board centred 30 mm beyond the tool centre, facing along the tool's z."""
    T = np.eye(4)
    T[:3, 3] = [-spec.size_m[0] / 2, -spec.size_m[1] / 2, 0.03]
    return T


def reachable(T_base_tool: np.ndarray) -> bool:
    """A stand-in for inverse kinematics: the m750's reach and the workspace box."""
    p = T_base_tool[:3, 3]
    return bool(0.15 < np.linalg.norm(p) < 0.55 and np.all(p > LIMITS.workspace_min_m)
                and np.all(p < LIMITS.workspace_max_m))


def trial(seed: int, n_poses: int, intrinsics, spec, supersample: int = 2):
    rng = np.random.default_rng(seed)
    mount = board_mount(spec)
    arm = CartesianArm(LIMITS, rng=rng)
    camera = BoardCamera(arm, T_BASE_CAM, intrinsics, lambda T: [spec.scene_object(T @ mount)],
                         supersample=supersample, rng=rng)
    guess = perturb(T_BASE_CAM, rng, 2.0, 20.0)
    poses = he.choose_poses(guess, mount, intrinsics, reachable, spec=spec, n=n_poses, seed=seed)
    samples = he.collect_samples(arm, camera, poses, intrinsics, spec, settle_s=0.0)
    t = time.perf_counter()
    result = he.calibrate(samples, intrinsics, spec)
    solve_s = time.perf_counter() - t
    return result, samples, solve_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--poses", type=int, default=15)
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--width", type=int, default=848)
    ap.add_argument("--height", type=int, default=480)
    args = ap.parse_args()
    spec = he.BoardSpec()
    intrinsics = render.d435_color_intrinsics(args.width, args.height)
    print(f"hand-eye on rendered {args.width}x{args.height} views, {args.poses} poses, arm noise 0.1° / 0.5 mm RMS")
    rot, trans = [], []
    for seed in range(args.trials):
        result, samples, solve_s = trial(seed, args.poses, intrinsics, spec)
        r = he.rotation_deg(result.T_base_cam, T_BASE_CAM)
        t = float(np.linalg.norm(result.T_base_cam[:3, 3] - T_BASE_CAM[:3, 3]) * 1e3)
        rot.append(r)
        trans.append(t)
        closed = result.closed_form[result.method]
        print(f"  trial {seed}: {len(samples)} views; camera pose error {r:.3f}° {t:.2f} mm "
              f"(closed form {result.method}: {he.rotation_deg(closed, T_BASE_CAM):.3f}° "
              f"{np.linalg.norm(closed[:3, 3] - T_BASE_CAM[:3, 3]) * 1e3:.2f} mm); solve {solve_s:.2f} s")
        print(f"           residuals: {result.summary()}")
        if seed == 0:
            out = he.write_calibration(Path(tempfile.gettempdir()) / "handeye-bench.json", result, samples, intrinsics, spec)
            print(f"           calibration file: {out}")
    print(f"  worst of {args.trials}: {max(rot):.3f}° and {max(trans):.2f} mm (target ≤ 0.2° and ≤ 1 mm)")


if __name__ == "__main__":
    main()

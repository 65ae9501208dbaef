"""Cube tracking on rendered D435-like frames: accuracy against the known truth and frames per
second of the tracker alone (rendering excluded), at 848 x 480.

    PYTHONPATH=. python bench/tracking.py [--frames 30] [--squeezed 10]

The cube drifts and turns a little from frame to frame (as when the arm nudges it); the last
frames are squeezed between the jaws, which are masked from their boxes (given here with a
1 mm / 0.5° error, as forward kinematics and hand-eye give them).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial.transform import Rotation

from hardware import render
from hardware.tracking import CubeTracker, JawBox, closest_symmetric, rotation_angle_deg

T_WORLD_CAM = render.look_at([0.35, -0.25, 0.35], [0.0, 0.0, 0.02])  # 0.54 m from the cube
T_CAM_WORLD = np.linalg.inv(T_WORLD_CAM)


def cube_path(n: int, rng: np.random.Generator) -> list[np.ndarray]:
    poses, xy, yaw = [], np.array([0.02, 0.01]), 20.0
    for _ in range(n):
        xy = xy + rng.normal(0, 0.002, 2)
        yaw += rng.normal(0, 2.0)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", yaw, degrees=True).as_matrix()
        T[:3, 3] = [*xy, 0.025]
        poses.append(T)
    return poses


def perturbed(T: np.ndarray, rng: np.random.Generator, mm: float, deg: float) -> np.ndarray:
    dT = np.eye(4)
    dT[:3, :3] = Rotation.from_rotvec(np.radians(deg) * _unit(rng)).as_matrix()
    dT[:3, 3] = mm * 1e-3 * _unit(rng)
    return T @ dT


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def scene(T_cube: np.ndarray, squeezed: bool, rng):
    objects = [render.table(), render.cube(T_cube)]
    boxes = []
    if squeezed:
        T_tool = T_cube @ np.diag([1.0, -1.0, -1.0, 1.0])  # approach from above
        jaws = render.jaw_pair(T_tool, gap_m=0.048)
        objects += jaws
        boxes = [JawBox(T_CAM_WORLD @ perturbed(j.T_world_obj, rng, 1.0, 0.5), tuple(j.mesh.extents / 2))
                 for j in jaws]
    return objects, boxes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=30, help="free frames")
    ap.add_argument("--squeezed", type=int, default=10, help="squeezed frames after them")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    intrinsics = render.d435_color_intrinsics(848, 480)
    path = cube_path(args.frames + args.squeezed, rng)
    frames = []
    for k, T in enumerate(path):
        objects, boxes = scene(T, k >= args.frames, rng)
        frames.append((render.Renderer(objects).render(intrinsics, T_WORLD_CAM, noise=render.DepthNoise(),
                                                        rng=rng).frame, boxes, T))
    tracker = CubeTracker()
    tracker.track(frames[0][0])  # initialisation (RANSAC, blob, minAreaRect) is not timed
    rows = []
    t0, cpu0 = time.perf_counter(), time.process_time()
    for frame, boxes, T in frames:
        t = time.perf_counter()
        pose = tracker.track(frame, jaws=boxes)
        dt = time.perf_counter() - t
        truth = T_CAM_WORLD @ T
        R_true = closest_symmetric(truth[:3, :3], pose.T_cam_cube[:3, :3])
        rows.append((np.linalg.norm(pose.T_cam_cube[:3, 3] - truth[:3, 3]) * 1e3,
                     rotation_angle_deg(R_true, pose.T_cam_cube[:3, :3]), dt, bool(boxes)))
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    err = np.array([r[:3] for r in rows])
    sq = np.array([r[3] for r in rows])
    print(f"tracking at {intrinsics.width}x{intrinsics.height}, D435-like noise, cube 0.54 m away")
    for name, sel in (("free", ~sq), ("squeezed", sq)):
        if sel.any():
            e = err[sel]
            print(f"  {name:9s} {sel.sum():3d} frames: position error mean {e[:, 0].mean():.2f} max {e[:, 0].max():.2f} mm, "
                  f"rotation error mean {e[:, 1].mean():.2f} max {e[:, 1].max():.2f} deg")
    print(f"  speed: {len(rows) / wall:.1f} frames/s (median {np.median(err[:, 2]) * 1e3:.1f} ms per frame, "
          f"max {err[:, 2].max() * 1e3:.1f} ms); CPU time {cpu / len(rows) * 1e3:.1f} ms per frame "
          f"(wall-clock figures drop when other jobs share the cores)")


if __name__ == "__main__":
    main()

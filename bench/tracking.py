"""Cube tracking on rendered D435-like frames of the bench, the whole arm in view: accuracy
against the known truth and frames per second of the tracker (its arm mask included, rendering
excluded), at 848 x 480.

    PYTHONPATH=. python bench/tracking.py [--frames 30] [--squeezed 10]

The bench is the twin's layout (``sim.scene.Layout``: the camera 0.45 m from the cube, the arm's
base beside it) drawn by the ray-caster with every URDF link of the m750. The cube drifts and
turns a little from frame to frame (as when the arm nudges it), with the arm at home; in the last
frames the hand comes down on it and the jaws squeeze it (X:center and Y:center in turn, 1 mm
into each face). The arm is masked where the tracker believes it is: forward kinematics of joint
readings with 0.1° of noise each, through a hand-eye pose 1 mm / 0.2° off (the calibration's
tolerance). The squeezed frames are tracked a second time with only the jaws masked, as the
tracker did before it knew the arm.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial.transform import Rotation

from hardware import render
from hardware.arm_geometry import ArmGeometry
from hardware.probe import plan_grasp
from hardware.tracking import ArmMask, CubeTracker, TrackingLost, closest_symmetric, rotation_angle_deg
from hardware.twin import HOME_Q_DEG
from labcore.core.locations import parse_group
from sim.scene import Layout

LAYOUT = Layout()
T_BASE_CAM = LAYOUT.camera_pose()
GEOMETRY = ArmGeometry("G20")
SQUEEZE_GAP_M = 0.048
GROUPS = [parse_group("X:center"), parse_group("Y:center")]


def cube_path(n: int, rng: np.random.Generator) -> list[np.ndarray]:
    poses, xy, yaw = [], np.array(LAYOUT.cube_xy_m) + [0.0, 0.01], 20.0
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


def arm_state(T_cube: np.ndarray, squeezed: int | None, q_home: np.ndarray) -> tuple[np.ndarray, float]:
    """Joints and jaw gap: home with the jaws open, or squeezing the cube at GROUPS[squeezed]."""
    if squeezed is None:
        return q_home, GEOMETRY.open_gap_m
    plan = plan_grasp(T_cube, GROUPS[squeezed % len(GROUPS)], "G20", table_z_m=0.0, open_gap_mm=85.0)
    return GEOMETRY.kinematics.ik(plan.T_base_grasp, q_home), SQUEEZE_GAP_M


def render_frames(path, n_free: int, intrinsics, rng):
    """(frame, mask with the arm, mask with the jaws only, truth T_cam_cube, squeezed) per pose."""
    q_home = np.radians(HOME_Q_DEG)
    out = []
    for k, T in enumerate(path):
        squeezed = None if k < n_free else k - n_free
        q, gap = arm_state(T, squeezed, q_home)
        links = GEOMETRY.link_poses(q, gap)
        objects = [render.table(), render.cube(T), *GEOMETRY.scene_objects(links)]
        frame = render.Renderer(objects).render(intrinsics, T_BASE_CAM, noise=render.DepthNoise(), rng=rng).frame
        q_read = q + np.radians(0.1) * rng.standard_normal(len(q))
        T_cam_base_believed = np.linalg.inv(perturbed(T_BASE_CAM, rng, 1.0, 0.2))
        out.append((frame, q_read, gap, T_cam_base_believed, np.linalg.inv(T_BASE_CAM) @ T, squeezed is not None))
    return out


MASK_CPU_S = [0.0]  # CPU time spent in the arm mask's point test (ArmMask.on_arm), summed


def _timed_on_arm(on_arm):
    def timed(self, points):
        c = time.process_time()
        try:
            return on_arm(self, points)
        finally:
            MASK_CPU_S[0] += time.process_time() - c
    return timed


ArmMask.on_arm = _timed_on_arm(ArmMask.on_arm)


def track_all(frames, jaws_only_when_squeezed: bool):
    """Errors (mm, deg), wall and CPU seconds per frame (mask built + tracked) and squeezed flag
    per frame; NaN errors where the fit was refused."""
    tracker = CubeTracker()
    first = frames[0]
    tracker.track(first[0], arm=GEOMETRY.mask(first[3], GEOMETRY.link_poses(first[1], first[2])))  # not timed
    rows = []
    for frame, q_read, gap, T_cam_base, truth, squeezed in frames:
        t, c = time.perf_counter(), time.process_time()
        mask = GEOMETRY.mask(T_cam_base, GEOMETRY.link_poses(q_read, gap))
        if squeezed and jaws_only_when_squeezed:
            mask = ArmMask.from_jaws(mask.jaws, GEOMETRY.margin_m)
        try:
            pose = tracker.track(frame, arm=mask)
        except TrackingLost:
            rows.append((np.nan, np.nan, time.perf_counter() - t, time.process_time() - c, squeezed))
            continue
        dt, dc = time.perf_counter() - t, time.process_time() - c
        R_true = closest_symmetric(truth[:3, :3], pose.T_cam_cube[:3, :3])
        rows.append((np.linalg.norm(pose.T_cam_cube[:3, 3] - truth[:3, 3]) * 1e3,
                     rotation_angle_deg(R_true, pose.T_cam_cube[:3, :3]), dt, dc, squeezed))
    return np.array(rows, dtype=float)


def report(name: str, rows: np.ndarray) -> None:
    ok = np.isfinite(rows[:, 0])
    if not ok.any():
        print(f"  {name:24s} {len(rows):3d} frames: every fit refused")
        return
    e = rows[ok]
    refused = f", {int((~ok).sum())} refused" if (~ok).any() else ""
    print(f"  {name:24s} {len(rows):3d} frames{refused}: position error mean {e[:, 0].mean():.2f} max "
          f"{e[:, 0].max():.2f} mm, rotation error mean {e[:, 1].mean():.2f} max {e[:, 1].max():.2f} deg")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=30, help="free frames")
    ap.add_argument("--squeezed", type=int, default=10, help="squeezed frames after them")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    intrinsics = render.d435_color_intrinsics(848, 480)
    frames = render_frames(cube_path(args.frames + args.squeezed, rng), args.frames, intrinsics, rng)
    rows = track_all(frames, jaws_only_when_squeezed=False)
    mask_ms = MASK_CPU_S[0] / len(rows) * 1e3
    sq = rows[:, 4] > 0
    print(f"tracking at {intrinsics.width}x{intrinsics.height}, D435-like noise, cube 0.45 m away, whole arm in view")
    report("free (arm at home)", rows[~sq])
    report("squeezed, arm masked", rows[sq])
    if sq.any():
        report("squeezed, jaws only", track_all(frames, jaws_only_when_squeezed=True)[sq])
    print(f"  speed: {1 / rows[:, 2].mean():.1f} frames/s (median {np.median(rows[:, 2]) * 1e3:.1f} ms per frame, "
          f"max {rows[:, 2].max() * 1e3:.1f} ms, arm mask included); CPU time {rows[:, 3].mean() * 1e3:.1f} ms per "
          f"frame, of which the arm mask's point test {mask_ms:.1f} ms (wall-clock figures drop when other jobs "
          f"share the cores)")


if __name__ == "__main__":
    main()

"""Eye-to-hand calibration: exact on ideal data, within the target on rendered views with the
arm's read-back error, pose choice, and the calibration file."""

import datetime as dt
import json

import cv2
import numpy as np
import pytest

from hardware import handeye as he
from hardware import render
from hardware.interfaces import ArmLimits, CalibrationError
from hardware.simrig import BoardCamera, CartesianArm, perturb

SPEC = he.BoardSpec()
T_BASE_CAM = render.look_at([0.75, -0.35, 0.45], [0.30, 0.0, 0.20])
LIMITS = ArmLimits(np.full(6, -3.0), np.full(6, 3.0), np.array([0.05, -0.4, 0.05]), np.array([0.6, 0.4, 0.6]))
MOUNT = np.eye(4)
MOUNT[:3, 3] = [-SPEC.size_m[0] / 2, -SPEC.size_m[1] / 2, 0.03]


def reachable(T):
    p = T[:3, 3]
    return bool(0.15 < np.linalg.norm(p) < 0.55 and np.all(p > LIMITS.workspace_min_m) and np.all(p < LIMITS.workspace_max_m))


def ideal_samples(K, poses):
    """Corners projected exactly through the true chain: no image or arm error."""
    obj = SPEC.board().getChessboardCorners()
    samples = []
    for T_base_tool in poses:
        T_cam_board = np.linalg.inv(T_BASE_CAM) @ T_base_tool @ MOUNT
        px, _ = cv2.projectPoints(obj, cv2.Rodrigues(T_cam_board[:3, :3])[0], T_cam_board[:3, 3], K.matrix(), None)
        view = he.BoardView(px.reshape(-1, 2), np.arange(len(obj)), obj, T_cam_board, 0.0)
        samples.append(he.HandEyeSample(T_base_tool, view, None))
    return samples


def test_pose_choice_is_reachable_in_view_and_well_conditioned():
    K = render.d435_color_intrinsics(640, 360)
    poses = he.choose_poses(T_BASE_CAM, MOUNT, K, reachable, spec=SPEC, n=12)
    assert len(poses) == 12 and all(reachable(T) for T in poses)
    assert all(he.board_in_view(np.linalg.inv(T_BASE_CAM) @ T @ MOUNT, K, SPEC) for T in poses)
    assert he.motion_conditioning(poses) > 0.25
    # Poses that all turn about one axis are what the choice avoids.
    one_axis = [T_BASE_CAM @ render.look_at([0, 0, 0], [np.sin(a), 0, np.cos(a)], up=(0, -1, 0)) for a in np.linspace(-0.5, 0.5, 12)]
    assert he.motion_conditioning(one_axis) < 0.01
    with pytest.raises(CalibrationError, match="reachable"):
        he.choose_poses(T_BASE_CAM, MOUNT, K, lambda T: False, spec=SPEC, n=12)
    with pytest.raises(ValueError, match="≥ 10 poses"):
        he.choose_poses(T_BASE_CAM, MOUNT, K, reachable, spec=SPEC, n=5)


def test_exact_on_ideal_views():
    K = render.d435_color_intrinsics(640, 360)
    samples = ideal_samples(K, he.choose_poses(T_BASE_CAM, MOUNT, K, reachable, spec=SPEC, n=10))
    result = he.calibrate(samples, K, SPEC)
    assert he.rotation_deg(result.T_base_cam, T_BASE_CAM) < 1e-4
    assert np.linalg.norm(result.T_base_cam[:3, 3] - T_BASE_CAM[:3, 3]) < 1e-6
    assert np.allclose(result.T_tool_board, MOUNT, atol=1e-6)
    assert result.reprojection_rms_px < 1e-3 and max(result.per_pose_translation_mm) < 1e-3
    with pytest.raises(CalibrationError, match="≥ 10 poses"):
        he.calibrate(samples[:9], K, SPEC)


def test_rendered_views_with_arm_noise_recover_the_camera(tmp_path):
    K = render.d435_color_intrinsics(848, 480)
    rng = np.random.default_rng(0)
    arm = CartesianArm(LIMITS, rotation_noise_deg=0.1, translation_noise_mm=0.5, rng=rng)
    camera = BoardCamera(arm, T_BASE_CAM, K, lambda T: [SPEC.scene_object(T @ MOUNT)], static=[],
                         supersample=2, rng=rng)
    guess = perturb(T_BASE_CAM, rng, 2.0, 20.0)  # the rough guess the poses are chosen from
    shown = []
    result = he.run_calibration(arm, camera, K, guess, MOUNT, reachable, tmp_path / "handeye.json", spec=SPEC, n=15,
                                settle_s=0.0, on_view=lambda k, frame, view: shown.append(view is not None))
    assert len(shown) == 15 and sum(shown) >= 13
    assert he.rotation_deg(result.T_base_cam, T_BASE_CAM) <= 0.2
    assert np.linalg.norm(result.T_base_cam[:3, 3] - T_BASE_CAM[:3, 3]) * 1e3 <= 1.0
    assert result.reprojection_rms_px < 1.5 and max(result.per_pose_rotation_deg) < 2.0

    T, doc = he.load_calibration(tmp_path / "handeye.json", max_age_days=1)
    assert np.allclose(T, result.T_base_cam)
    assert doc["version"] == he.CALIBRATION_VERSION and len(doc["poses"]) == sum(shown)
    assert doc["residuals"]["reprojection_rms_px"] == pytest.approx(result.reprojection_rms_px)


def test_detection_is_drawn_and_a_missing_board_is_none():
    K = render.d435_color_intrinsics(640, 360)
    T_cam_board = np.eye(4)
    T_cam_board[:3, 3] = [-0.07, -0.05, 0.45]
    image = render.Renderer([SPEC.scene_object(T_cam_board)]).render(K, np.eye(4), supersample=2).frame.color_bgr
    view = he.detect_board(image, K, SPEC)
    assert view is not None and len(view.ids) == 24 and view.reprojection_rms_px < 0.5
    assert np.allclose(view.T_cam_board[:3, 3], T_cam_board[:3, 3], atol=2e-3)  # frontal PnP is weakest in depth
    drawn = he.draw_detection(image, view, K, SPEC)
    assert drawn.shape == image.shape and np.any(drawn != image)
    assert he.detect_board(np.full_like(image, 128), K, SPEC) is None


def test_calibration_file_age_and_kind(tmp_path):
    K = render.d435_color_intrinsics(640, 360)
    samples = ideal_samples(K, he.choose_poses(T_BASE_CAM, MOUNT, K, reachable, spec=SPEC, n=10))
    result = he.calibrate(samples, K, SPEC)
    old = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)
    path = he.write_calibration(tmp_path / "he.json", result, samples, K, SPEC, now=old)
    with pytest.raises(CalibrationError, match="days old"):
        he.load_calibration(path, max_age_days=30, now=old + dt.timedelta(days=31))
    doc = json.loads(path.read_text())
    doc["kind"] = "gripper-gap"
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match="expected 'hand-eye'"):
        he.load_calibration(path)
    with pytest.raises(CalibrationError, match="no hand-eye calibration"):
        he.load_calibration(tmp_path / "missing.json")

"""Cube tracking on rendered D435-like frames with known truth."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hardware import render
from hardware.tracking import (CubeTracker, JawBox, TrackingLost, box_distance, box_sdf, closest_symmetric,
                               fit_plane_ransac, ray_box_residual, rotation_angle_deg)

K = render.d435_color_intrinsics(848, 480)
T_WORLD_CAM = render.look_at([0.35, -0.25, 0.35], [0.0, 0.0, 0.02])
T_CAM_WORLD = np.linalg.inv(T_WORLD_CAM)


def cube_pose(x_m, y_m, yaw_deg):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = [x_m, y_m, 0.025]
    return T


def errors(pose, T_world_cube):
    truth = T_CAM_WORLD @ T_world_cube
    R_true = closest_symmetric(truth[:3, :3], pose.T_cam_cube[:3, :3])
    return (np.linalg.norm(pose.T_cam_cube[:3, 3] - truth[:3, 3]) * 1e3,
            rotation_angle_deg(R_true, pose.T_cam_cube[:3, :3]))


def rendered(objects, seed):
    return render.Renderer(objects).render(K, T_WORLD_CAM, noise=render.DepthNoise(),
                                           rng=np.random.default_rng(seed)).frame


def test_box_sdf_and_its_gradient():
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.04, 0.04, (200, 3))
    sdf, grad = box_sdf(p, 0.025)
    assert np.isclose(box_sdf(np.array([[0.0, 0.0, 0.03]]), 0.025)[0][0], 0.005)
    assert np.isclose(box_sdf(np.array([[0.0, 0.0, 0.02]]), 0.025)[0][0], -0.005)
    h = 1e-7
    for k in range(3):
        step = np.zeros(3)
        step[k] = h
        numeric = (box_sdf(p + step, 0.025)[0] - box_sdf(p - step, 0.025)[0]) / (2 * h)
        assert np.allclose(numeric, grad[:, k], atol=1e-5)


def test_the_ray_residual_is_the_range_error():
    """A depth camera errs along its rays: a point 2 mm beyond the front face, on a ray that
    meets it 1 mm from the side edge, is 2 mm off; its distance to the nearest face (the side)
    is under 1 mm. A ray that misses the cube keeps the distance to the surface."""
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 0.5]  # front face at z = 0.475, side faces at x = ±0.025
    ray = np.array([0.024, 0.0, 0.475]) / np.linalg.norm([0.024, 0.0, 0.475])
    behind = ray * (np.linalg.norm([0.024, 0.0, 0.475]) + 0.002)
    missing = np.array([0.040, 0.0, 0.480])
    r = ray_box_residual(np.stack([behind, missing]), T, 0.025)
    assert np.isclose(r[0], 0.002, atol=1e-9)
    assert box_distance((behind - T[:3, 3])[None], 0.025)[0] > -0.001
    assert np.isclose(r[1], box_distance((missing - T[:3, 3])[None], 0.025)[0])


def test_plane_ransac_ignores_clutter():
    rng = np.random.default_rng(1)
    xy = rng.uniform(-0.3, 0.3, (3000, 2))
    table = np.column_stack([xy, 0.6 + 0.2 * xy[:, 0] + rng.normal(0, 0.0008, 3000)])
    clutter = rng.uniform([-0.1, -0.1, 0.4], [0.1, 0.1, 0.55], (1500, 3))
    plane, inliers = fit_plane_ransac(np.vstack([table, clutter]), rng)
    true_n = np.array([-0.2, 0.0, 1.0]) / np.linalg.norm([-0.2, 0.0, 1.0])
    assert abs(abs(plane.normal @ true_n) - 1) < 1e-4
    assert plane.normal[2] < 0  # towards the camera at the origin
    assert inliers[:3000].mean() > 0.95 and inliers[3000:].mean() < 0.05


def test_tracks_a_free_cube_from_frame_to_frame():
    tracker = CubeTracker()
    for step, (x, y, yaw) in enumerate([(0.02, 0.01, 20.0), (0.024, 0.012, 23.0), (0.028, 0.010, 27.0)]):
        T = cube_pose(x, y, yaw)
        pose = tracker.track(rendered([render.table(), render.cube(T)], step))
        dt_mm, dr_deg = errors(pose, T)
        assert dt_mm <= 1.0 and dr_deg <= 1.0, (step, dt_mm, dr_deg)
        assert pose.inlier_fraction > 0.9 and pose.masked_faces == ()
        assert pose.fit == "free" and len({f[1] for f in pose.faces_fitted}) >= 2


def test_squeezed_cube_fits_the_faces_the_jaws_leave_free():
    T_cube = cube_pose(0.02, 0.01, 20.0)
    T_tool = T_cube.copy()
    T_tool[:3, :3] = T_cube[:3, :3] @ Rotation.from_euler("x", 180, degrees=True).as_matrix()
    jaws = render.jaw_pair(T_tool, gap_m=0.048)  # 1 mm into each face, as when squeezed
    frame = rendered([render.table(), render.cube(T_cube), *jaws], 7)
    boxes = [JawBox(T_CAM_WORLD @ j.T_world_obj, tuple(j.mesh.extents / 2)) for j in jaws]

    tracker = CubeTracker()
    tracker.track(rendered([render.table(), render.cube(T_cube)], 8))  # before the squeeze
    pose = tracker.track(frame, jaws=boxes)
    dt_mm, dr_deg = errors(pose, T_cube)
    assert dt_mm <= 1.0 and dr_deg <= 1.0, (dt_mm, dr_deg)
    assert sorted(pose.masked_faces) == ["+x", "-x"] or sorted(pose.masked_faces) == ["+y", "-y"]


def test_an_empty_table_is_reported():
    with pytest.raises(TrackingLost, match="nothing stands on the table"):
        CubeTracker().track(rendered([render.table()], 3))


def test_face_labels_stay_on_their_faces_as_the_cube_turns():
    """The cube's 24 symmetric poses are resolved towards the previous one: turning 36° in
    steps of 12° keeps the symmetry found at initialisation (a jump to the nearest equivalent
    would change it past 45°)."""
    tracker = CubeTracker()
    symmetry = None
    for step, yaw in enumerate([10.0, 22.0, 34.0, 46.0, 58.0]):
        T = cube_pose(0.02, 0.01, yaw)
        pose = tracker.track(rendered([render.table(), render.cube(T)], 20 + step))
        S = (T_CAM_WORLD @ T)[:3, :3].T @ pose.T_cam_cube[:3, :3]
        S_rounded = np.round(S)
        assert np.allclose(S, S_rounded, atol=0.03)  # a symmetry of the cube, up to the fit error
        symmetry = S_rounded if symmetry is None else symmetry
        assert np.array_equal(S_rounded, symmetry), step

"""The arm mask of the cube tracker: the URDF's link shapes placed by our forward kinematics,
tested against trimesh's inside test, and on a ray-cast twin frame with the hand over a
squeezed cube (the ray-caster draws the arm's links, so this runs without a Vulkan device)."""

import numpy as np
import pytest
import trimesh

from hardware.arm_geometry import ArmGeometry, shape_mesh, urdf_shapes
from hardware.cube_pose import TrackedCube
from hardware.interfaces import GripperReading
from hardware.probe import plan_grasp
from hardware.render import d435_color_intrinsics
from hardware.tracking import ArmMask, CubeTracker, TrackingLost, closest_symmetric, rotation_angle_deg
from hardware.twin import HOME_Q_DEG, SimCamera, TwinNoise, build_sim_bench
from labcore.core.locations import parse_group
from sim.scene import BenchScene


def test_mask_shapes_agree_with_trimesh_inside_test():
    geometry = ArmGeometry("G20")
    rng = np.random.default_rng(0)
    q = rng.uniform(geometry.kinematics.lower_rad, geometry.kinematics.upper_rad) * 0.5
    links = geometry.link_poses(q, 0.040)
    T_cam_base = np.linalg.inv(trimesh.transformations.random_rotation_matrix(rng.random(3)))
    T_cam_base[:3, 3] = [0.1, -0.2, 0.5]
    mask = geometry.mask(T_cam_base, links, margin_m=0.0)
    meshes = [o.mesh.copy().apply_transform(T_cam_base @ o.T_world_obj) for o in geometry.scene_objects(links)]
    lo, hi = np.min([m.bounds[0] for m in meshes], axis=0), np.max([m.bounds[1] for m in meshes], axis=0)
    points = lo + rng.random((20000, 3)) * (hi - lo)
    inside = np.any([m.contains(points) for m in meshes], axis=0)  # the links overlap at their joints
    # away from the surfaces (the meshes' cylinders are 32-gons, within 0.2 mm of the true ones)
    clear = geometry.mask(T_cam_base, links, 0.001).on_arm(points) == geometry.mask(T_cam_base, links, -0.001).on_arm(points)
    assert inside.sum() > 200
    assert np.array_equal(mask.on_arm(points)[clear], inside[clear])
    inflated = geometry.mask(T_cam_base, links, margin_m=0.004).on_arm(points)
    assert inflated[inside].all() and inflated.sum() > mask.on_arm(points).sum()
    assert geometry.finger_links == {"gripper_left", "gripper_right"} and len(mask.jaws) == 4


def test_mesh_geometry_is_refused_with_the_link_name(tmp_path):
    urdf = tmp_path / "arm.urdf"
    urdf.write_text('<robot name="r"><link name="wrist"><collision><geometry><mesh filename="w.stl"/>'
                    "</geometry></collision></link></robot>")
    with pytest.raises(ValueError, match="'wrist' has a mesh geometry"):
        urdf_shapes(urdf)
    urdf.write_text('<robot name="r"><link name="ball"><visual><origin xyz="0 0 0.1"/><geometry>'
                    '<sphere radius="0.02"/></geometry></visual></link></robot>')
    (shape,) = urdf_shapes(urdf)
    assert shape.kind == "sphere" and shape.T_link_shape[2, 3] == pytest.approx(0.1)
    m = ArmMask.from_shapes([("sphere", shape.size, shape.T_link_shape)], 0.005)
    assert m.on_arm(np.array([[0.0, 0.0, 0.124], [0.0, 0.0, 0.126]])).tolist() == [True, False]
    assert shape_mesh(shape).volume == pytest.approx(4 / 3 * np.pi * 0.02 ** 3, rel=0.05)


class _Gripper:
    """A gripper whose read-back is set by the test."""

    jaw_side_mm = 20.0

    def __init__(self):
        self.gap_mm = float("nan")  # open past the calibration

    def read(self):
        return GripperReading(0.0, 0.0, self.gap_mm, 0.0)


@pytest.fixture(scope="module")
def squeeze():
    """A twin with its jaws closed 1 mm into the ±Y faces of the cube (Y:center), the hand and
    wrist over it; frames ray-cast at half the D435's resolution."""
    scene = BenchScene("G20", render=False)
    bench = build_sim_bench(None, "G20", noise=TwinNoise.off(), scene=scene)
    world = bench.world
    camera = SimCamera(world, d435_color_intrinsics(424, 240), use_sapien=False)
    free = camera.frame()
    plan = plan_grasp(world.T_base_cube, parse_group("Y:center"), "G20", table_z_m=0.0, open_gap_mm=85.0)
    q = scene.inverse_kinematics(plan.T_base_grasp, world.q)
    world.q, world.gap_mm = q, 48.0
    scene.set_state(q, 0.048)
    squeezed = camera.frame()
    return bench, camera, free, squeezed


def _tracked(squeeze, **kw):
    bench, camera, free, squeezed = squeeze
    frames = iter([free, squeezed])
    camera = type("Frames", (), {"frame": lambda self: next(frames)})()
    gripper = _Gripper()
    tracked = TrackedCube(camera, bench.arm, gripper, bench.T_base_cam, 20.0, **kw)
    tracked.expect(bench.world.T_base_cube[:3, :3])
    home_q = np.radians(HOME_Q_DEG)
    q_squeeze = bench.world.q.copy()
    bench.world.q = home_q  # the free frame was taken with the arm at home
    tracked()
    bench.world.q, gripper.gap_mm = q_squeeze, 48.0
    return tracked


def _error(T_base_cube, truth):
    R = closest_symmetric(truth[:3, :3], T_base_cube[:3, :3])
    return np.linalg.norm(T_base_cube[:3, 3] - truth[:3, 3]) * 1e3, rotation_angle_deg(R, T_base_cube[:3, :3])


def test_the_arm_over_a_squeezed_cube_is_masked(squeeze):
    truth = squeeze[0].world.T_base_cube
    tracked = _tracked(squeeze)
    mm, deg = _error(tracked(), truth)
    assert mm < 1.0 and deg < 1.0, (mm, deg)
    assert tracked.signals["pose"] == "fitted" and sorted(tracked.signals["faces_masked"]) == ["+y", "-y"]
    # the gripper body hides the top and the jaws press on ±y: one free face (+x) is left, so
    # the cube is fitted standing on the table
    assert tracked.signals["fit"] == "on_table" and tracked.signals["faces_fitted"] == ["+x"]


def test_without_the_arm_mask_the_squeezed_fit_fails(squeeze):
    """The same frames with only the jaws masked (the tracker before it knew the arm): the
    wrist's points above the cube are taken as cube's, and the fit is refused, wrong, or left
    with them unexplained (the masked fit explains all its points): at best the tracker, which
    no longer trusts a six-degree-of-freedom fit whose tilt the points pin down loosely, saves
    the pose by fitting the cube standing on the table, with a fifth of its points outliers."""
    truth = squeeze[0].world.T_base_cube
    tracked = _tracked(squeeze)  # the free cube found with the arm masked (its base stands on the table too)
    tracked.mask_arm = False
    try:
        mm, deg = _error(tracked(), truth)
    except TrackingLost:
        return
    assert mm > 1.0 or deg > 1.0 or tracked.signals["inlier_fraction"] < 0.9, (mm, deg, tracked.signals)


def test_a_hidden_squeezed_cube_keeps_its_last_pose_and_says_so(squeeze):
    """Too little visible to fit (here: a face needs more points than the frame has) while the
    jaws hold the cube: the last good pose stands in, flagged "held"; with the jaws open it is
    an error."""
    tracked = _tracked(squeeze, tracker=CubeTracker())
    before = tracked.last.T_cam_cube.copy()
    tracked.tracker.min_face_points = 10 ** 6
    T = tracked()
    assert tracked.signals["pose"] == "held" and "too little of the cube is visible" in tracked.signals["reason"]
    assert sorted(tracked.signals["faces_touched"]) == ["+y", "-y"]
    assert np.allclose(T, tracked.T_base_cam @ before)
    open_tracked = _tracked(squeeze)
    open_tracked.tracker.min_face_points = 10 ** 6
    open_tracked.gripper.gap_mm = 80.0  # jaws open: nothing holds the cube still
    with pytest.raises(TrackingLost, match="do not hold the cube"):
        open_tracked()

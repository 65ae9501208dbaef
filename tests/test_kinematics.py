"""Our URDF and kinematics against an independent route: SAPIEN's articulation and its
Pinocchio model loaded from the same shipped file."""

import math

import numpy as np
import pytest

from hardware.kinematics import Unreachable, m750, pose_error
from sim import m750 as m750_urdf

sapien = pytest.importorskip("sapien")


def test_shipped_urdfs_match_the_generator():
    for g in m750_urdf.GRIPPERS_MM:
        assert m750_urdf.urdf_path(g).read_text() == m750_urdf.urdf_text(g), (
            "sim/assets is stale: run python -m sim.m750")


def test_limits_are_the_tighter_of_firmware_and_maker_urdf():
    k = m750("G20")
    fw = np.radians(np.array(m750_urdf.FIRMWARE_LIMITS_DEG))
    maker = np.array(m750_urdf.MAKER_URDF_LIMITS_RAD)
    assert np.all(k.lower_rad >= fw[:, 0] - 1e-8) and np.all(k.lower_rad >= maker[:, 0] - 1e-8)
    assert np.all(k.upper_rad <= fw[:, 1] + 1e-8) and np.all(k.upper_rad <= maker[:, 1] + 1e-8)
    assert k.upper_rad[1] == pytest.approx(1.6232)  # joint 2: the makers' URDF is tighter above
    assert k.lower_rad[1] == pytest.approx(math.radians(-60))  # and the firmware below


@pytest.fixture(scope="module", params=["G20", "G25"])
def loaded(request):
    scene = sapien.Scene([sapien.physx.PhysxCpuSystem()])  # no render system: CPU only
    loader = scene.create_urdf_loader()
    loader.fix_root_link = True
    robot = loader.load(str(m750_urdf.urdf_path(request.param)))
    yield request.param, robot, robot.create_pinocchio_model()
    del scene  # the scene must outlive the articulation (SAPIEN segfaults otherwise)


def test_fk_matches_sapien_link_poses_and_pinocchio(loaded):
    gripper, robot, pinocchio = loaded
    k = m750(gripper)
    assert [j.name for j in robot.get_active_joints()][:6] == list(k.joint_names)
    rng = np.random.default_rng(7)
    tcp_index = [l.name for l in robot.get_links()].index("tcp")
    for _ in range(20):
        q = rng.uniform(k.lower_rad, k.upper_rad)
        finger = rng.uniform(0.0, m750_urdf.FINGER_TRAVEL_M)
        q_full = np.concatenate([q, [finger, finger]])
        robot.set_qpos(q_full)
        ours = k.link_poses(q, {"gripper": finger})
        for link in robot.get_links():
            np.testing.assert_allclose(link.entity_pose.to_transformation_matrix(), ours[link.name],
                                       atol=2e-6, err_msg=link.name)
        pinocchio.compute_forward_kinematics(q_full)
        T_pin = pinocchio.get_link_pose(tcp_index).to_transformation_matrix()
        np.testing.assert_allclose(T_pin, k.fk(q), atol=2e-6)


def test_tool_centre_sits_between_the_jaw_faces(loaded):
    gripper, _, _ = loaded
    k = m750(gripper)
    side_m = m750_urdf.GRIPPERS_MM[gripper] / 1000
    finger = 0.02
    poses = k.link_poses(np.zeros(6), {"gripper": finger})
    T_tool = poses["tcp"]
    # the inner jaw faces are the finger frames' z = 0 planes; the face centres lie side/2 + stem
    # along each finger's y
    offset = np.array([0.0, m750_urdf.FINGER_STEM_M + side_m / 2, 0.0, 1.0])
    left, right = (poses[n] @ offset for n in ("gripper_left", "gripper_right"))
    np.testing.assert_allclose((left[:3] + right[:3]) / 2, T_tool[:3, 3], atol=1e-9)
    assert np.linalg.norm(left[:3] - right[:3]) == pytest.approx(m750_urdf.jaw_gap_m(finger))
    # the closing axis is the tool's x, pointing at the left jaw
    np.testing.assert_allclose((left[:3] - right[:3]) / m750_urdf.jaw_gap_m(finger), T_tool[:3, 0],
                               atol=1e-9)


def test_ik_round_trips_and_agrees_with_pinocchio_fk(loaded):
    gripper, robot, pinocchio = loaded
    k = m750(gripper)
    rng = np.random.default_rng(3)
    tcp_index = [l.name for l in robot.get_links()].index("tcp")
    for _ in range(15):
        q_true = rng.uniform(k.lower_rad + 0.05, k.upper_rad - 0.05)
        T = k.fk(q_true)
        seed = np.clip(q_true + rng.normal(0.0, 0.4, 6), k.lower_rad, k.upper_rad)
        q = k.ik(T, seed)
        assert k.within_limits(q)
        pinocchio.compute_forward_kinematics(np.concatenate([q, [0.0, 0.0]]))
        e = pose_error(pinocchio.get_link_pose(tcp_index).to_transformation_matrix(), T)
        assert np.linalg.norm(e[:3]) < 2e-4 and np.linalg.norm(e[3:]) < 2e-3


def test_ik_refuses_an_unreachable_target():
    k = m750("G20")
    T = np.eye(4)
    T[:3, 3] = [1.5, 0.0, 0.2]  # beyond the arm's ~0.8 m reach
    with pytest.raises(Unreachable, match="no joint vector"):
        k.ik(T, np.zeros(6), restarts=2)

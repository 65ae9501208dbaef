"""The m750 driver through pymycobot's own code, against the byte-level fake serial port."""

import math
import struct
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hardware import fake_myarm, safety
from hardware.fake_myarm import FakeMyArm, GripObject
from hardware.interfaces import (Arm, DeviceMissing, GapCalibration, Gripper, HardwareError, LimitError,
                                 MoveTimeout, StopCondition)
from hardware.myarm import MyArmConfig, _Link, connect, dry_run_config

pymycobot = pytest.importorskip("pymycobot")
# pymycobot decodes every servo-status reply through locale.getdefaultlocale (deprecated)
pytestmark = pytest.mark.filterwarnings("ignore:'locale.getdefaultlocale':DeprecationWarning")

TARGET_DEG = np.array([0.0, 20.0, -30.0, 0.0, 40.0, 0.0])  # tool ~ (0.37, 0, 0.06) m
OTHER_DEG = np.array([10.0, 15.0, -25.0, 5.0, 35.0, -10.0])


def _bench(firmware="stock", **config):
    fake = FakeMyArm(firmware=firmware, top_speed_deg_s=1500.0, gripper_top_speed_per_s=1500.0)
    cfg = dry_run_config(firmware=firmware, poll_s=0.002, gripper_settle_s=0.01, gripper_ramp_per_s=600.0,
                         **config)
    arm, gripper = connect(cfg, fake=fake)
    fake.clear()
    return fake, arm, gripper


def _sent(fake):
    """Frames that command motion (anything but queries)."""
    motion = {fake_myarm.SEND_ANGLE, fake_myarm.SEND_ANGLES, fake_myarm.SET_GRIPPER_VALUE}
    return [f for f in fake.received if f[3] in motion]


def test_set_joint_angle_writes_the_documented_frame():
    fake = FakeMyArm()
    with fake_myarm.install(fake):
        robot = pymycobot.MyArmM("/dev/ttyACM0")
    robot.set_joint_angle(1, 40, 20)
    assert fake.received[-1] == bytes.fromhex("fe fe 06 21 01 0f a0 14 fa")
    assert fake.port.written.endswith(bytes.fromhex("fe fe 06 21 01 0f a0 14 fa"))


@pytest.mark.parametrize("firmware", ["stock", "coordinate"])
def test_a_move_round_trips_through_bytes(firmware):
    fake, arm, _ = _bench(firmware)
    arm.move_joints(np.radians(TARGET_DEG), speed_fraction=0.3, timeout_s=2.0)
    (send,) = [f for f in _sent(fake) if f[3] == fake_myarm.SEND_ANGLES]
    n = 7 if firmware == "stock" else 6
    values = struct.unpack(f">{n}h", send[4:4 + 2 * n])
    np.testing.assert_array_equal(values[:6], np.round(TARGET_DEG * 100))
    assert send[4 + 2 * n] == 30  # speed 0.3 of top -> 30 on the wire
    np.testing.assert_allclose(fake.angles, TARGET_DEG, atol=arm.config.tolerance_deg)  # it got there
    time.sleep(0.02)  # and settles on the target
    np.testing.assert_allclose(np.degrees(arm.joint_positions_rad()), TARGET_DEG, atol=0.01)


def test_move_tool_reaches_the_pose_through_our_ik():
    fake, arm, _ = _bench()
    T = arm.kinematics.fk(np.radians(OTHER_DEG))
    arm.move_tool(T, speed_fraction=0.5, timeout_s=2.0)
    T_now = arm.tool_pose()
    assert np.linalg.norm(T_now[:3, 3] - T[:3, 3]) < 1e-3  # 0.01° joint quantisation on the wire
    assert fake.frames_of(fake_myarm.SEND_ANGLES)


def test_out_of_limit_command_never_reaches_the_wire():
    fake, arm, _ = _bench()
    q = np.radians(TARGET_DEG.copy())
    q[1] = math.radians(100.0)  # joint 2: firmware max 95°, URDF max 93°
    with pytest.raises(LimitError, match=r"joint 2 \(joint2\): target 100.00° outside"):
        arm.move_joints(q, speed_fraction=0.3, timeout_s=2.0)
    assert fake.received == [] and fake.port.written == b""
    with pytest.raises(LimitError, match="speed 0.90 of top speed outside"):
        arm.move_joints(np.radians(TARGET_DEG), speed_fraction=0.9, timeout_s=2.0)  # cap 0.5
    with pytest.raises(LimitError, match="timeout"):
        arm.move_joints(np.radians(TARGET_DEG), speed_fraction=0.3, timeout_s=math.inf)
    assert fake.received == []


def test_out_of_workspace_cartesian_target_never_reaches_the_wire():
    fake, arm, _ = _bench()
    T = arm.kinematics.fk(np.radians(TARGET_DEG))
    T[2, 3] = -0.02  # below the table
    with pytest.raises(LimitError, match=r"tool-centre target z = -20.0 mm outside the workspace"):
        arm.move_tool(T, speed_fraction=0.3, timeout_s=2.0)
    assert fake.received == [] and fake.port.written == b""


def test_a_joint_target_whose_path_leaves_the_workspace_is_refused_before_sending():
    fake, arm, _ = _bench()
    low = np.radians([0.0, 60.0, -20.0, 0.0, 40.0, 0.0])  # reachable joints, tool under the table
    assert arm.kinematics.fk(low)[2, 3] < 0
    with pytest.raises(LimitError, match="workspace"):
        arm.move_joints(low, speed_fraction=0.3, timeout_s=2.0)
    assert _sent(fake) == []


def test_a_timeout_stops_the_arm_and_names_the_joint():
    fake, arm, _ = _bench()
    fake.jam(3)
    with pytest.raises(MoveTimeout, match=r"joint 3 \(joint3\) did not reach -30.00° within 0.2 s.*arm stopped"):
        arm.move_joints(np.radians(TARGET_DEG), speed_fraction=0.5, timeout_s=0.2)
    genres = [f[3] for f in fake.received]
    assert fake_myarm.STOP in genres and genres.index(fake_myarm.STOP) > genres.index(fake_myarm.SEND_ANGLES)
    assert fake.frames_of(fake_myarm.STOP)[0] == bytes.fromhex("fe fe 02 29 fa")
    np.testing.assert_allclose(fake.targets, fake.angles)  # the arm holds where it stopped


@pytest.mark.parametrize("fault, message", [
    (lambda f: f.set_servo_status(4, 0x08), r"joint 3 \(servo 4\): over-current; arm stopped"),
    (lambda f: f.set_servo_status(2, 0x04), r"joint 2 \(servo 2\): over-temperature; arm stopped"),
    (lambda f: f.set_current(6, 2800), r"joint 5 \(servo 6\): over-current 2800 mA > 2500 mA; arm stopped"),
    (lambda f: f.lose_joint(4), r"joint 4 \(joint4\): the firmware reports no communication"),
])
def test_a_fault_stops_the_arm(fault, message):
    fake, arm, _ = _bench()
    fault(fake)
    with pytest.raises(HardwareError, match=message):
        arm.move_joints(np.radians(TARGET_DEG), speed_fraction=0.5, timeout_s=2.0)
    assert fake.frames_of(fake_myarm.STOP)


def test_a_silent_arm_is_a_fault_naming_the_call():
    fake, arm, _ = _bench()
    fake.silent = True
    with pytest.raises(HardwareError, match="no reply from the arm to get_joints_angle.*arm stopped"):
        arm.joint_positions_rad()
    assert fake.frames_of(fake_myarm.STOP)  # the stop is still sent (the arm may yet hear it)


@pytest.mark.parametrize("firmware", ["stock", "coordinate"])
def test_gripper_closes_until_the_current_threshold_and_reads_back(firmware):
    fake, _, gripper = _bench(firmware)
    gripper.open(timeout_s=1.0)
    open_gap = gripper.read().gap_mm
    assert open_gap == pytest.approx(85.0, abs=1.0)
    contact = -40.0 if firmware == "stock" else 40.0  # 36..38 mm between the jaws
    fake.grip_object = GripObject(contact_reading=contact, compliance=0.3, current_ma_per_unit=40.0)
    r = gripper.close_until(StopCondition(current_ma=400.0, min_gap_mm=20.0), speed_fraction=0.3, timeout_s=2.0)
    assert r.stopped_by == "current" and r.current_ma >= 400.0 - 60.0
    # past the contact, short of the minimum gap; the gap is the read-back's, not the command's
    assert 20.0 < r.gap_mm < gripper.gap.gap_mm(contact)
    assert r.joint_reading == pytest.approx(fake.gripper, abs=1.0)


def test_gripper_without_an_object_stops_at_the_minimum_gap():
    fake, _, gripper = _bench()
    r = gripper.close_until(StopCondition(current_ma=5000.0, min_gap_mm=30.0), speed_fraction=0.3, timeout_s=2.0)
    assert r.stopped_by == "min_gap"
    assert r.gap_mm == pytest.approx(30.0, abs=0.6) and r.gap_mm >= 30.0 - 0.6
    with pytest.raises(LimitError, match="gripper reading 50.0 outside"):
        gripper.move_to_reading(50.0, speed_fraction=0.3, timeout_s=1.0)


def test_a_stuck_gripper_times_out_and_stops():
    fake, _, gripper = _bench()
    fake.gripper_top_speed_per_s = 0.0
    with pytest.raises(MoveTimeout, match="gripper closing: neither"):
        gripper.close_until(StopCondition(current_ma=5000.0, min_gap_mm=30.0), speed_fraction=0.3, timeout_s=0.1)
    assert fake.frames_of(fake_myarm.STOP)


def test_a_missing_port_is_device_missing():
    with pytest.raises(DeviceMissing, match="no arm at /dev/ttyNO-SUCH-ARM"):
        connect(MyArmConfig(port="/dev/ttyNO-SUCH-ARM"))


def test_firmware_limits_match_the_installed_pymycobot():
    table = pymycobot.robot_info.RobotLimit.robot_limit
    for firmware, cls in (("stock", "MyArmM"), ("coordinate", "MyArmMControl")):
        lo, hi = safety.FIRMWARE_LIMITS_DEG[firmware]
        assert list(lo) == table[cls]["angles_min"][:6]
        assert list(hi) == table[cls]["angles_max"][:6]


def test_config_from_dict_rejects_unknown_keys():
    cfg = MyArmConfig.from_dict({"port": "/dev/ttyACM0", "firmware": "coordinate",
                                 "joint_map": {"sign": [1, -1, 1, 1, 1, 1], "offset_deg": [0] * 6}})
    assert cfg.joint_map.sign[1] == -1
    with pytest.raises(ValueError, match="unknown arm configuration keys"):
        MyArmConfig.from_dict({"port": "x", "speed": 3})
    with pytest.raises(ValueError, match="firmware"):
        MyArmConfig(port="x", firmware="ros")


def test_the_driver_implements_the_interfaces():
    _, arm, gripper = _bench()
    assert isinstance(arm, Arm) and isinstance(gripper, Gripper)
    assert isinstance(gripper.gap, GapCalibration)
    assert gripper.jaw_side_mm == 20.0


def test_a_target_with_the_tool_in_the_box_but_the_wrist_in_the_table_is_refused():
    fake, arm, _ = _bench()
    q = np.radians([14.0, 59.0, 0.0, -33.0, -85.0, -49.0])  # tool centre inside the box
    safety.check_tool_position(arm.limits, arm.kinematics.fk(q)[:3, 3])
    with pytest.raises(LimitError, match=r"link5 .* below the 10.0 mm clearance above the table"):
        arm.move_joints(q, speed_fraction=0.3, timeout_s=2.0)
    assert fake.received == []


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6), st.integers(1, 100))
def test_joint_targets_survive_the_wire_encoding(fractions, speed):
    """Any target inside the stock firmware's range reaches the fake as int16 × 100, to the
    nearest 0.01° (pymycobot alone truncates), with its speed."""
    lo, hi = (np.array(v, float) for v in safety.FIRMWARE_LIMITS_DEG["stock"])
    deg = lo + (np.array(fractions) + 1.0) / 2.0 * (hi - lo)
    fake = FakeMyArm()
    with fake_myarm.install(fake):
        robot = pymycobot.MyArmM("/dev/ttyACM0")
    link = _Link(robot, "stock")
    link.gripper_hold = -50.0
    link.send_joints(deg, speed)
    np.testing.assert_allclose(fake.targets, deg, atol=0.005 + 1e-9)  # the nearest 0.01°
    assert fake.gripper_target == pytest.approx(-50.0)
    assert fake.received[-1][-2] == speed and fake.received[-1][2] == 17


def test_ctrl_c_during_a_move_stops_the_arm(monkeypatch):
    fake, arm, gripper = _bench()
    fake.top_speed_deg_s = 10.0  # still on its way at the first poll

    def interrupt(_s):
        raise KeyboardInterrupt

    monkeypatch.setattr("hardware.myarm.time.sleep", interrupt)
    with pytest.raises(KeyboardInterrupt):
        arm.move_joints(np.radians(TARGET_DEG), speed_fraction=0.5, timeout_s=2.0)
    assert fake.frames_of(fake_myarm.STOP)
    fake.clear()
    with pytest.raises(KeyboardInterrupt):
        gripper.close_until(StopCondition(current_ma=5000.0, min_gap_mm=30.0), speed_fraction=0.3, timeout_s=2.0)
    assert fake.frames_of(fake_myarm.STOP)

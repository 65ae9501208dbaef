"""The checks every arm command passes before it reaches the wire, and the limits they use.

Rules (README, "The arm"):
- joint targets inside the tighter of the URDF's limits, the firmware's limits and the bench
  configuration's, less a small margin;
- the tool centre (between the jaw faces) inside a workspace box in the base frame, and the
  joint origins past the shoulder above the table, at the target and along the joint-space
  path to it (sampled: the servos move all joints together, so the straight joint-space line
  is the nominal path);
- speeds above zero and at most the configured cap (a fraction of the arm's top speed);
- every move has a timeout (``hardware.myarm``): the joints are polled until they are within
  tolerance; on a timeout or a fault the arm is stopped and the error names the joint.

Everything here is pure numpy on the interfaces' types, so the twin applies the same rules.
"""

from __future__ import annotations

import math

import numpy as np

from hardware.interfaces import ArmLimits, LimitError
from hardware.kinematics import Kinematics
from sim import m750
from sim.m750 import ARM_JOINTS

# Stock firmware (MyArmM) and coordinate firmware (MyArmMControl) joint limits, degrees,
# joints 1..6 as pymycobot 4.0.7 checks them (pymycobot.robot_info.RobotLimit; a test compares).
FIRMWARE_LIMITS_DEG = {
    "stock": tuple(zip(*m750.FIRMWARE_LIMITS_DEG)),  # the URDF's limits are built from these
    "coordinate": ((-165, -80, -100, -160, -90, -180), (165, 100, 80, 160, 120, 180)),
}
JOINT_MARGIN_RAD = math.radians(1.0)  # keep off the hard stops
DEFAULT_WORKSPACE_MIN_M = (0.10, -0.35, 0.012)  # in front of the arm, above the table
DEFAULT_WORKSPACE_MAX_M = (0.60, 0.35, 0.55)
DEFAULT_MAX_SPEED_FRACTION = 0.5


def joint_label(i: int) -> str:
    return f"joint {i + 1} ({ARM_JOINTS[i]})" if i < len(ARM_JOINTS) else f"joint {i + 1}"


def make_limits(kin: Kinematics, firmware_min_rad=None, firmware_max_rad=None, *,
                workspace_min_m=DEFAULT_WORKSPACE_MIN_M, workspace_max_m=DEFAULT_WORKSPACE_MAX_M,
                max_speed_fraction: float = DEFAULT_MAX_SPEED_FRACTION,
                link_min_z_m: float = 0.01, margin_rad: float = JOINT_MARGIN_RAD) -> ArmLimits:
    """ArmLimits from the URDF's joint limits, narrowed by the firmware's (already mapped to
    URDF radians) and a margin; refuses an empty range or box with a clear error."""
    lo = kin.lower_rad.copy()
    hi = kin.upper_rad.copy()
    if firmware_min_rad is not None:
        lo = np.maximum(lo, np.asarray(firmware_min_rad, float))
    if firmware_max_rad is not None:
        hi = np.minimum(hi, np.asarray(firmware_max_rad, float))
    lo, hi = lo + margin_rad, hi - margin_rad
    for i in np.flatnonzero(lo >= hi):
        raise ValueError(f"{joint_label(i)}: empty joint range after the limits and margin "
                         f"({math.degrees(lo[i]):.1f}° … {math.degrees(hi[i]):.1f}°)")
    wmin, wmax = np.asarray(workspace_min_m, float), np.asarray(workspace_max_m, float)
    if wmin.shape != (3,) or wmax.shape != (3,) or np.any(wmin >= wmax):
        raise ValueError(f"workspace box must be 3 min < 3 max values, got {wmin} … {wmax}")
    if not 0.0 < max_speed_fraction <= 1.0:
        raise ValueError(f"max_speed_fraction must be in (0, 1], got {max_speed_fraction}")
    return ArmLimits(lo, hi, wmin, wmax, float(max_speed_fraction), float(link_min_z_m))


def check_joints(limits: ArmLimits, q_rad) -> np.ndarray:
    """The joint target as an array; LimitError naming the first joint out of its range."""
    q = np.asarray(q_rad, dtype=float)
    if q.shape != limits.joint_min_rad.shape:
        raise LimitError(f"expected {limits.joint_min_rad.size} joint values, got {q.shape}")
    for i, v in enumerate(q):
        if not math.isfinite(v):
            raise LimitError(f"{joint_label(i)}: target is not a number ({v})")
        if not limits.joint_min_rad[i] <= v <= limits.joint_max_rad[i]:
            raise LimitError(f"{joint_label(i)}: target {math.degrees(v):.2f}° outside its limits "
                             f"{math.degrees(limits.joint_min_rad[i]):.2f}° … "
                             f"{math.degrees(limits.joint_max_rad[i]):.2f}°")
    return q


def check_tool_position(limits: ArmLimits, p_m, what: str = "tool centre") -> None:
    p = np.asarray(p_m, dtype=float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise LimitError(f"{what}: not a finite 3-vector ({p_m!r})")
    for axis, v, lo, hi in zip("xyz", p, limits.workspace_min_m, limits.workspace_max_m):
        if not lo <= v <= hi:
            raise LimitError(f"{what} {axis} = {v * 1000:.1f} mm outside the workspace box "
                             f"{lo * 1000:.1f} … {hi * 1000:.1f} mm (base frame)")


def check_clearance(limits: ArmLimits, kin: Kinematics, q_rad, where: str = "at the target") -> None:
    """The elbow, wrist and gripper (joint origins after joint 2) above the table plane: the
    tool box alone would let the elbow swing through the table."""
    frames = kin.chain_frames(q_rad)
    for joint, T in zip(kin.chain[2:], frames[2:]):
        if T[2, 3] < limits.link_min_z_m:
            raise LimitError(f"{joint.child} {where} would be at z = {T[2, 3] * 1000:.1f} mm, below the "
                             f"{limits.link_min_z_m * 1000:.1f} mm clearance above the table")


def check_path(limits: ArmLimits, kin: Kinematics, q_from_rad, q_to_rad, samples: int = 16) -> None:
    """Target joints within limits, the tool centre inside the box and the links above the
    table, at the target and along the joint line to it."""
    q_to = check_joints(limits, q_to_rad)
    q_from = np.asarray(q_from_rad, dtype=float)
    for s in np.linspace(0.0, 1.0, samples + 1)[1:]:
        q = q_from + s * (q_to - q_from)
        where = "at the target" if s == 1.0 else f"{s:.0%} along the path"
        check_tool_position(limits, kin.fk(q)[:3, 3], f"tool centre {where}")
        check_clearance(limits, kin, q, where)


def check_speed(limits: ArmLimits, speed_fraction: float) -> float:
    if not (isinstance(speed_fraction, (int, float)) and math.isfinite(speed_fraction)):
        raise LimitError(f"speed_fraction must be a number, got {speed_fraction!r}")
    if not 0.0 < speed_fraction <= limits.max_speed_fraction:
        raise LimitError(f"speed {speed_fraction:.2f} of top speed outside (0, "
                         f"{limits.max_speed_fraction:.2f}] (the configured cap)")
    return float(speed_fraction)


def check_timeout(timeout_s: float) -> float:
    if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0):
        raise LimitError(f"every move needs a finite positive timeout, got {timeout_s!r}")
    return float(timeout_s)

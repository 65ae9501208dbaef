"""The small interfaces the bench is built from: an arm, a gripper, a camera, and the bench that
composes them. Each has a real implementation (pymycobot, pyrealsense2) and a simulated twin;
the probe routine, the calibrations and the apps depend on these interfaces only.

Units are in the names: metres and radians for the robot and the camera (as URDF, SAPIEN and
the RealSense SDK use them), millimetres and newtons for the jaws and the cube (as labcore
does). A pose is a 4 × 4 homogeneous matrix ``T_a_b`` that maps points from frame b to frame a.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import cv2
import numpy as np


# -- errors -------------------------------------------------------------------------------
class HardwareError(RuntimeError):
    """A fault on the bench. Whoever raises it has already stopped the arm."""


class LimitError(HardwareError):
    """A command outside the joint limits, the workspace box or the speed cap. Raised before
    anything reaches the wire."""


class MoveTimeout(HardwareError):
    """A move did not finish within its timeout; the arm was stopped."""


class DeviceMissing(HardwareError):
    """A device (arm, camera) or a driver package is not there; the message says what is needed."""


class CalibrationError(HardwareError):
    """A calibration is missing, too old, or does not fit the bench it is used on."""


# -- the arm ------------------------------------------------------------------------------
@dataclass(frozen=True)
class ArmLimits:
    """What the arm may be asked to do. Checked before any command is sent."""

    joint_min_rad: np.ndarray  # (6,)
    joint_max_rad: np.ndarray  # (6,)
    workspace_min_m: np.ndarray  # (3,) tool-centre box in the base frame
    workspace_max_m: np.ndarray  # (3,)
    max_speed_fraction: float = 0.5  # of the arm's top speed
    link_min_z_m: float = 0.01  # every joint origin past the shoulder stays this far above z = 0


@runtime_checkable
class Arm(Protocol):
    limits: ArmLimits

    def joint_positions_rad(self) -> np.ndarray:
        """The six arm joints as read back from the servos."""

    def move_joints(self, q_rad: np.ndarray, *, speed_fraction: float, timeout_s: float) -> None:
        """Move to a joint target and wait until it is reached; LimitError before sending,
        MoveTimeout (arm stopped) when it is not reached in time."""

    def move_tool(self, T_base_tool: np.ndarray, *, speed_fraction: float, timeout_s: float) -> None:
        """Move the tool centre (between the jaw faces) to a Cartesian target."""

    def tool_pose(self) -> np.ndarray:
        """T_base_tool from the joints read back (forward kinematics)."""

    def stop(self) -> None:
        """Stop at once. Safe to call at any time, also after a fault."""


# -- the gripper --------------------------------------------------------------------------
@dataclass(frozen=True)
class StopCondition:
    """When closing stops: the first of a servo current threshold (from the force calibration,
    for F_MAX; judged by ``hardware.stop_detector.StopDetector``, not by one sample) or a
    minimum jaw gap (never squeeze through the cube)."""

    current_ma: float
    min_gap_mm: float


@dataclass(frozen=True)
class GripperReading:
    """One read-back of the gripper: the raw joint reading and current, and the jaw gap from the
    gap calibration."""

    joint_reading: float  # the servo's own unit (degrees or 0..100)
    current_ma: float
    gap_mm: float  # NaN when the reading is outside the gap calibration's range
    timestamp_s: float
    stopped_by: str = ""  # close_until: "current" or "min_gap"; "" otherwise


@runtime_checkable
class GapCalibration(Protocol):
    """What a gripper needs of its gap calibration (``hardware.gripper_calibration`` provides
    it): the jaw gap for a joint reading read back, NaN outside the calibrated range. Monotone
    in the reading."""

    def gap_mm(self, joint_reading: float) -> float:
        ...


@runtime_checkable
class Gripper(Protocol):
    jaw_side_mm: float  # 20 (G20) or 25 (G25)

    def open(self, *, timeout_s: float) -> GripperReading:
        ...

    def close_until(self, stop: StopCondition, *, speed_fraction: float, timeout_s: float) -> GripperReading:
        """Close until the stop condition holds, then hold; returns the settled read-back."""

    def read(self) -> GripperReading:
        ...


# -- the camera ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    coeffs: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)  # k1 k2 p1 p2 k3
    # "brown_conrady": OpenCV's model; RealSense colour streams report "inverse_brown_conrady",
    # which OpenCV does not have (``normalised`` follows the SDK for both).
    model: str = "brown_conrady"

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.ppx], [0.0, self.fy, self.ppy], [0.0, 0.0, 1.0]])

    def normalised(self, pixels_uv: np.ndarray) -> np.ndarray:
        """Ideal (undistorted) normalised coordinates x/z, y/z of pixels (n, 2), as
        ``rs2_deproject_pixel_to_point`` computes them for either model."""
        uv = np.asarray(pixels_uv, dtype=np.float64).reshape(-1, 2)
        xy = (uv - [self.ppx, self.ppy]) / [self.fx, self.fy]
        if not any(self.coeffs):
            return xy
        k1, k2, p1, p2, k3 = self.coeffs
        if self.model == "inverse_brown_conrady":
            # librealsense's own fixed-point iteration (rsutil.h), so that deprojection here
            # agrees with rs2_deproject_pixel_to_point; OpenCV has no such model.
            x0, y0 = xy[:, 0], xy[:, 1]
            x, y = x0.copy(), y0.copy()
            for _ in range(10):
                r2 = x * x + y * y
                icdist = 1.0 / (1 + ((k3 * r2 + k2) * r2 + k1) * r2)
                xq, yq = x / icdist, y / icdist
                x = (x0 - (2 * p1 * xq * yq + p2 * (r2 + 2 * xq * xq))) * icdist
                y = (y0 - (2 * p2 * xq * yq + p1 * (r2 + 2 * yq * yq))) * icdist
            return np.stack([x, y], axis=1)
        if self.model != "brown_conrady":
            raise ValueError(f"unsupported distortion model {self.model!r}")
        return cv2.undistortPoints(uv[:, None, :], self.matrix(), np.asarray(self.coeffs))[:, 0, :]


@dataclass(frozen=True)
class RGBDFrame:
    """Depth aligned to colour: ``depth_m[v, u]`` is the depth of colour pixel (u, v), 0 where
    there is none."""

    color_bgr: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32
    intrinsics: Intrinsics
    timestamp_s: float


@runtime_checkable
class Camera(Protocol):
    def frame(self, *, timeout_s: float = 2.0) -> RGBDFrame:
        ...

    def close(self) -> None:
        ...


# -- the bench ----------------------------------------------------------------------------
@dataclass
class Bench:
    """What the probe routine and the calibrations work on. ``T_base_cam`` is the hand-eye
    result (None until calibrated)."""

    arm: Arm
    gripper: Gripper
    camera: Camera
    gripper_name: str  # "G20" or "G25"
    T_base_cam: np.ndarray | None = None
    calibrations: dict = field(default_factory=dict)  # kind -> loaded calibration

    def stop(self) -> None:
        """Stop everything that moves."""
        self.arm.stop()

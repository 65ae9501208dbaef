"""A stand-in for the arm and the camera in calibration and tracking studies: a Cartesian
"arm" whose tool goes exactly where it is told and whose read-back carries the arm's error
(forward kinematics of encoder readings: by default 0.1° and 0.5 mm), and a camera that
ray-casts the scene (``hardware.render``) with the board held by the tool.

It has no joints: the simulated twin (SAPIEN, the m750 URDF) is the full bench; this is the
small, fast rig the hand-eye bench and tests run on, with a known truth to compare against.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from hardware.interfaces import ArmLimits, HardwareError, Intrinsics, LimitError, RGBDFrame
from hardware.render import DepthNoise, Renderer, SceneObject, table


def perturb(T: np.ndarray, rng: np.random.Generator, rotation_deg: float, translation_mm: float) -> np.ndarray:
    """T with a random rotation and translation, Gaussian with RMS magnitudes ``rotation_deg``
    and ``translation_mm`` (σ per axis = RMS / √3), applied in T's own frame."""
    dT = np.eye(4)
    dT[:3, :3] = Rotation.from_rotvec(np.radians(rotation_deg) / np.sqrt(3) * rng.standard_normal(3)).as_matrix()
    dT[:3, 3] = translation_mm * 1e-3 / np.sqrt(3) * rng.standard_normal(3)
    return T @ dT


@dataclass
class CartesianArm:
    """Moves the tool to Cartesian targets inside a workspace box; reads back with noise."""

    limits: ArmLimits
    rotation_noise_deg: float = 0.1
    translation_noise_mm: float = 0.5
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    T_base_tool_true: np.ndarray = field(default_factory=lambda: np.eye(4))

    def joint_positions_rad(self) -> np.ndarray:
        return np.empty(0)  # no joints are modelled (the calibration file records none)

    def move_joints(self, q_rad, *, speed_fraction, timeout_s) -> None:
        raise HardwareError("the Cartesian stand-in has no joints; the twin models them")

    def move_tool(self, T_base_tool: np.ndarray, *, speed_fraction: float, timeout_s: float) -> None:
        p = T_base_tool[:3, 3]
        if np.any(p < self.limits.workspace_min_m) or np.any(p > self.limits.workspace_max_m):
            raise LimitError(f"tool target {np.round(p, 3)} m is outside the workspace box")
        if not 0 < speed_fraction <= self.limits.max_speed_fraction:
            raise LimitError(f"speed {speed_fraction} outside (0, {self.limits.max_speed_fraction}]")
        self.T_base_tool_true = np.array(T_base_tool, dtype=float)

    def tool_pose(self) -> np.ndarray:
        return perturb(self.T_base_tool_true, self.rng, self.rotation_noise_deg, self.translation_noise_mm)

    def stop(self) -> None:
        pass  # it never moves on its own


@dataclass
class BoardCamera:
    """Renders the table and an object carried by the tool (the ChArUco board) from a fixed
    camera pose in the base frame."""

    arm: CartesianArm
    T_base_cam: np.ndarray
    intrinsics: Intrinsics
    carried: callable  # T_base_tool -> list[SceneObject]
    noise: DepthNoise | None = None
    supersample: int = 2
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(1))
    static: list[SceneObject] = field(default_factory=lambda: [table()])
    clock_s: float = 0.0

    def frame(self, *, timeout_s: float = 2.0) -> RGBDFrame:
        objects = self.static + list(self.carried(self.arm.T_base_tool_true))
        self.clock_s += 1 / 30
        return Renderer(objects).render(self.intrinsics, self.T_base_cam, noise=self.noise, rng=self.rng,
                                        supersample=self.supersample, timestamp_s=self.clock_s).frame

    def close(self) -> None:
        pass

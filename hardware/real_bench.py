"""The real bench from its configuration file: the m750 and its gripper (``hardware.myarm``,
pymycobot), the D435i (``hardware.realsense``) and the markerless cube tracker
(``hardware.tracking``) with the hand-eye result. Each piece says what it needs when it is
missing (``DeviceMissing``); nothing here runs on the twin.
"""

from __future__ import annotations

import importlib
import json

import numpy as np

from .bench_config import BenchConfig
from .cube_pose import TrackedCube
from .gripper_calibration import load_calibration
from .interfaces import Bench, CalibrationError, DeviceMissing
from .probe import quarter_turn

AXES = "XYZ"


def _module(name: str, what: str):
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise DeviceMissing(f"the real bench needs {name} ({what}), which failed to import: {exc}") from exc


def load_calibrations(cfg: BenchConfig) -> dict:
    """Both gripper calibrations of the real gripper (a twin's calibration is refused)."""
    cals = {k: load_calibration(p, k, gripper=cfg.gripper, max_age_days=cfg.max_calibration_age_days)
            for k, p in cfg.calibration_paths().items()}
    for kind, cal in cals.items():
        if cal.source != "bench":
            raise CalibrationError(f"{cfg.calibration_paths()[kind]} was made on the {cal.source}, not on this "
                                   f"gripper: run `python -m labcore calibrate gripper --bench {cfg.path}`")
    return cals


def _arm_config(cfg: BenchConfig):
    myarm = _module("hardware.myarm", "the arm driver")
    return myarm, myarm.MyArmConfig.from_dict({**cfg.arm_table, "gripper": cfg.gripper})


def open_real_gripper(cfg: BenchConfig):
    """The gripper alone (for its calibration): with the nominal gap until calibrated."""
    myarm, arm_cfg = _arm_config(cfg)
    return myarm.connect(arm_cfg)[1]


def open_real_arm_and_camera(cfg: BenchConfig):
    """(arm, camera, reachable) for the hand-eye calibration: reachable = our IK within the
    limits (``hardware.kinematics``)."""
    myarm, arm_cfg = _arm_config(cfg)
    arm, _ = myarm.connect(arm_cfg)
    realsense = _module("hardware.realsense", "the RealSense camera")
    camera = realsense.RealSenseCamera(serial=cfg.camera_serial or None)
    kinematics = _module("hardware.kinematics", "the arm's kinematics")

    def reachable(T) -> bool:
        try:
            arm.kinematics.ik(T, arm.joint_positions_rad())
        except kinematics.Unreachable:
            return False
        return True
    return arm, camera, reachable


def _hand_eye(cfg: BenchConfig) -> np.ndarray:
    if cfg.hand_eye_calibration is None:
        raise CalibrationError(f"{cfg.path}: no hand-eye calibration ([calibration] hand_eye): run "
                               "`python -m labcore calibrate hand-eye --bench CONFIG` first")
    handeye = _module("hardware.handeye", "the hand-eye calibration")
    return handeye.load_calibration(cfg.hand_eye_calibration, max_age_days=cfg.max_calibration_age_days)[0]


def open_real_bench(cfg: BenchConfig, args):
    """(bench, track_cube, reorient, sample) for ``probe --bench``."""
    cals = load_calibrations(cfg)
    myarm, arm_cfg = _arm_config(cfg)
    arm, gripper = myarm.connect(arm_cfg, gap=cals["gripper_gap"])
    realsense = _module("hardware.realsense", "the RealSense camera")
    camera = realsense.RealSenseCamera(serial=cfg.camera_serial or None)
    T_base_cam = _hand_eye(cfg)
    bench = Bench(arm=arm, gripper=gripper, camera=camera, gripper_name=cfg.gripper, T_base_cam=T_base_cam,
                  calibrations=cals)
    tracked = TrackedCube(camera, arm, gripper, T_base_cam, gripper.jaw_side_mm)
    # the cube starts with its +Z face up and its +X face toward the camera's right (the tracker's
    # default labelling); after each turn the operator is told which face goes where
    state = {"R": None}

    def track() -> np.ndarray:
        T = tracked()
        state["R"] = T[:3, :3]
        return T

    def reorient(axis: int) -> None:
        R = quarter_turn(state["R"], axis)
        up = int(np.argmax(np.abs(R[2])))
        sign = "+" if R[2, up] > 0 else "-"
        input(f"turn the cube a quarter turn so that its {sign}{AXES[up]} face is up (its ±{AXES[axis]} faces "
              "then point sideways), on the same spot; then press Enter ")
        tracked.expect(R)

    return bench, track, reorient, args.sample or "sample"

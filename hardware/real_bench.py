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
from .gripper_calibration import load_calibration
from .interfaces import Bench, CalibrationError, DeviceMissing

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


def _hand_eye(cfg: BenchConfig) -> np.ndarray:
    if cfg.hand_eye_calibration is None or not cfg.hand_eye_calibration.exists():
        raise CalibrationError(f"{cfg.path}: no hand-eye calibration ([calibration] hand_eye): run "
                               "`python -m labcore calibrate hand-eye --bench CONFIG` first")
    d = json.loads(cfg.hand_eye_calibration.read_text())
    try:
        return np.asarray(d["T_base_cam"], float).reshape(4, 4)
    except (KeyError, ValueError) as exc:
        raise CalibrationError(f"{cfg.hand_eye_calibration}: no 4 × 4 T_base_cam in it ({exc})") from None


def open_real_bench(cfg: BenchConfig, args):
    """(bench, track_cube, reorient, sample) for ``probe --bench``."""
    cals = load_calibrations(cfg)
    myarm, arm_cfg = _arm_config(cfg)
    arm, gripper = myarm.connect(arm_cfg, gap=cals["gripper_gap"])
    realsense = _module("hardware.realsense", "the RealSense camera")
    tracking = _module("hardware.tracking", "the cube tracker")
    camera = realsense.RealSenseCamera(serial=cfg.camera_serial or None)
    T_base_cam = _hand_eye(cfg)
    tracker = tracking.CubeTracker()
    bench = Bench(arm=arm, gripper=gripper, camera=camera, gripper_name=cfg.gripper, T_base_cam=T_base_cam,
                  calibrations=cals)

    def track() -> np.ndarray:
        pose = tracker.track(camera.frame())
        return T_base_cam @ pose.T_cam_cube

    def reorient(axis: int) -> None:
        input(f"turn the cube so that its ±{AXES[axis]} faces point sideways (not up/down), keep its labels, "
              "then press Enter ")
        tracker.reset()

    return bench, track, reorient, args.sample or "sample"

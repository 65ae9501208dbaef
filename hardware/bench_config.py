"""The bench configuration file (TOML): which arm, camera, gripper and calibration files.

    [arm]                       # passed to hardware.myarm.MyArmConfig (its keys: joint_map, …)
    port = "/dev/ttyACM0"
    firmware = "stock"          # "stock" (pymycobot MyArmM) or "coordinate" (MyArmMControl)
    baudrate = 1000000          # optional: stock 1000000, coordinate 115200

    [gripper]
    name = "G20"                # G20 or G25

    [camera]
    serial = "123456789012"     # the D435i's serial; "" = the only one connected

    [calibration]               # paths relative to this file
    gap = "calibrations/gripper_gap_G20.json"
    force = "calibrations/gripper_force_G20.json"
    hand_eye = "calibrations/hand_eye.json"
    max_age_days = 30

    [table]
    z_m = 0.0                   # the table top in the arm's base frame

Unknown sections or keys are errors (a typo must not silently fall back to a default).
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

from labcore.core.locations import GRIPPERS

from .gripper_calibration import DEFAULT_MAX_AGE_DAYS

FIRMWARES = {"stock": 1_000_000, "coordinate": 115_200}
_KEYS = {"arm": None, "gripper": {"name"}, "camera": {"serial"},
         "calibration": {"gap", "force", "hand_eye", "max_age_days"}, "table": {"z_m"}}


class ConfigError(ValueError):
    """The bench configuration file is wrong; the message names the file and the key."""


@dataclass(frozen=True)
class BenchConfig:
    path: Path
    port: str
    firmware: str
    baudrate: int
    arm_table: dict  # the [arm] table as written (MyArmConfig checks its other keys)
    gripper: str
    camera_serial: str
    gap_calibration: Path
    force_calibration: Path
    hand_eye_calibration: Path | None
    max_calibration_age_days: float
    table_z_m: float

    def calibration_paths(self) -> dict:
        return {"gripper_gap": self.gap_calibration, "gripper_force": self.force_calibration}


def load_bench_config(path: str | os.PathLike) -> BenchConfig:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"bench configuration {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    for section, body in data.items():
        if section not in _KEYS or not isinstance(body, dict):
            raise ConfigError(f"{path}: unknown section [{section}] (expected {', '.join(_KEYS)})")
        extra = set(body) - _KEYS[section] if _KEYS[section] is not None else set()
        if extra:
            raise ConfigError(f"{path}: [{section}] has unknown key(s) {', '.join(sorted(extra))}")

    def get(section, key, default=None, required=False):
        v = data.get(section, {}).get(key, default)
        if required and v is None:
            raise ConfigError(f"{path}: [{section}] {key} is required")
        return v

    firmware = str(get("arm", "firmware", "stock"))
    if firmware not in FIRMWARES:
        raise ConfigError(f"{path}: [arm] firmware must be one of {', '.join(FIRMWARES)}, got {firmware!r}")
    gripper = str(get("gripper", "name", "G20")).upper()
    if gripper not in GRIPPERS:
        raise ConfigError(f"{path}: [gripper] name must be one of {', '.join(GRIPPERS)}, got {gripper!r}")
    age = float(get("calibration", "max_age_days", DEFAULT_MAX_AGE_DAYS))
    if not (math.isfinite(age) and age > 0):
        raise ConfigError(f"{path}: [calibration] max_age_days must be positive, got {age}")
    here = path.resolve().parent

    def rel(p):
        return None if p is None else (here / p if not Path(p).is_absolute() else Path(p))

    baud = int(get("arm", "baudrate", FIRMWARES[firmware]))
    return BenchConfig(path, str(get("arm", "port", required=True)), firmware, baud, dict(data.get("arm", {})), gripper,
                       str(get("camera", "serial", "")),
                       rel(get("calibration", "gap", f"calibrations/gripper_gap_{gripper}.json")),
                       rel(get("calibration", "force", f"calibrations/gripper_force_{gripper}.json")),
                       rel(get("calibration", "hand_eye")), age, float(get("table", "z_m", 0.0)))

"""The real myArm m750 and its gripper through pymycobot: ``MyArmM`` (stock firmware) or
``MyArmMControl`` (coordinate firmware), chosen by ``MyArmConfig.firmware``.

Safety before speed (``hardware.safety``): joint limits, the workspace box and the speed cap are
checked before a command is written; every move polls the joints until they are within
tolerance, watching servo status and currents on the way; on a timeout or a fault the arm is
stopped and the error names the joint and what happened.

Cartesian targets are solved by our own IK (``hardware.kinematics``) and sent as joint angles,
on both firmwares: the coordinate firmware's base and tool frames and its Euler convention are
not documented, and our workspace check and tool centre (between the jaw faces) are defined in
our URDF's frame.

pymycobot is imported lazily (it is only needed at the real bench); a missing package or port
raises ``DeviceMissing`` saying what to do. ``connect(config, fake=FakeMyArm())`` runs the same
code against the byte-level fake (``hardware.fake_myarm``) for tests and dry runs.
"""

from __future__ import annotations

import functools
import importlib
import math
import os
import sys
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from hardware import fake_myarm, safety
from hardware.interfaces import (ArmLimits, DeviceMissing, GapCalibration, GripperReading, HardwareError,
                                 LimitError, MoveTimeout, StopCondition)
from hardware.kinematics import Kinematics, m750
from hardware.stop_detector import StopDetector
from sim.m750 import FINGER_TRAVEL_M, GRIPPERS_MM, JAW_GAP_AT_ZERO_M

FIRMWARES = {"stock": ("MyArmM", 1000000), "coordinate": ("MyArmMControl", 115200)}
# servo (1..8) -> what it drives; servos 2 and 3 are the mirrored pair of joint 2
SERVO_JOINT = {1: "joint 1", 2: "joint 2", 3: "joint 2 (mirror servo)", 4: "joint 3", 5: "joint 4",
               6: "joint 5", 7: "joint 6", 8: "gripper"}
# status bits as pymycobot.robot_info.Robot320Info lists them ("servo_error")
SERVO_STATUS_BITS = {0: "under/over-voltage", 1: "magnetic encoder fault", 2: "over-temperature",
                     3: "over-current", 5: "overload"}
GRIPPER_ENDS = {"stock": (-115.0, 0.0), "coordinate": (100.0, 0.0)}  # (open, closed) readings


@dataclass(frozen=True)
class NominalGapCalibration:
    """Gap linear in the reading between the two ends, from the URDF's finger travel. NOT a
    calibration: only for dry runs on the fake (the probe routine refuses it)."""

    open_reading: float
    closed_reading: float
    nominal = True

    def gap_mm(self, joint_reading: float) -> float:
        s = (joint_reading - self.closed_reading) / (self.open_reading - self.closed_reading)
        if not -1e-9 <= s <= 1 + 1e-9:
            return math.nan
        return 1000.0 * (JAW_GAP_AT_ZERO_M + 2 * FINGER_TRAVEL_M * s)


@dataclass(frozen=True)
class JointMap:
    """Firmware degrees to URDF radians, joint by joint: q = radians(sign * deg + offset_deg).
    The identity by default (the makers' URDF zero is the firmware's zero); check it on a new
    arm by moving one joint at a time and comparing with the twin."""

    sign: tuple[float, ...] = (1.0,) * 6
    offset_deg: tuple[float, ...] = (0.0,) * 6

    def __post_init__(self):
        if len(self.sign) != 6 or len(self.offset_deg) != 6 or any(s not in (1.0, -1.0) for s in self.sign):
            raise ValueError("JointMap needs 6 signs (+1 or -1) and 6 offsets")

    def to_rad(self, deg) -> np.ndarray:
        return np.radians(np.asarray(self.sign) * np.asarray(deg, float) + np.asarray(self.offset_deg))

    def to_deg(self, q_rad) -> np.ndarray:
        return (np.degrees(np.asarray(q_rad, float)) - np.asarray(self.offset_deg)) * np.asarray(self.sign)

    def limits_rad(self, lo_deg, hi_deg) -> tuple[np.ndarray, np.ndarray]:
        a, b = self.to_rad(lo_deg), self.to_rad(hi_deg)
        return np.minimum(a, b), np.maximum(a, b)


@dataclass(frozen=True)
class MyArmConfig:
    port: str
    firmware: str = "stock"  # "stock" (MyArmM) or "coordinate" (MyArmMControl)
    gripper: str = "G20"
    baudrate: int | None = None  # default: 1 000 000 (stock), 115 200 (coordinate)
    joint_map: JointMap = field(default_factory=JointMap)
    workspace_min_m: tuple[float, float, float] = safety.DEFAULT_WORKSPACE_MIN_M
    workspace_max_m: tuple[float, float, float] = safety.DEFAULT_WORKSPACE_MAX_M
    max_speed_fraction: float = safety.DEFAULT_MAX_SPEED_FRACTION
    link_min_z_m: float = 0.01  # elbow, wrist and gripper origins above the table
    tolerance_deg: float = 0.5  # a move is done when every joint is this close to its target
    settle_deg: float = 0.2  # ... and moved less than this since the last poll (encoder: 0.088°)
    gripper_tolerance: float = 1.0  # gripper units (degrees or 0..100)
    poll_s: float = 0.02
    max_current_ma: float | None = None  # over-current trip per servo; default: its protect current
    gripper_open_reading: float | None = None  # default GRIPPER_ENDS
    gripper_closed_reading: float | None = None
    gripper_settle_s: float = 0.3  # the servo yields under load: read back after this
    gripper_ramp_per_s: float = 60.0  # closing command rate at speed 1.0 (reading units / s)

    def __post_init__(self):
        if self.firmware not in FIRMWARES:
            raise ValueError(f"firmware must be one of {sorted(FIRMWARES)}, got {self.firmware!r}")
        if self.gripper not in GRIPPERS_MM:
            raise ValueError(f"gripper must be one of {sorted(GRIPPERS_MM)}, got {self.gripper!r}")
        for name in ("tolerance_deg", "settle_deg", "gripper_tolerance", "poll_s", "gripper_ramp_per_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")

    @property
    def gripper_ends(self) -> tuple[float, float]:
        open_r, closed_r = GRIPPER_ENDS[self.firmware]
        return (self.gripper_open_reading if self.gripper_open_reading is not None else open_r,
                self.gripper_closed_reading if self.gripper_closed_reading is not None else closed_r)

    @classmethod
    def from_dict(cls, d: dict) -> "MyArmConfig":
        """From a bench configuration's ``arm`` table; unknown keys are an error."""
        d = dict(d)
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown arm configuration keys {sorted(unknown)}; known: {sorted(known)}")
        if "joint_map" in d:
            d["joint_map"] = JointMap(**{k: tuple(v) for k, v in d["joint_map"].items()})
        for k in ("workspace_min_m", "workspace_max_m"):
            if k in d:
                d[k] = tuple(float(v) for v in d[k])
        return cls(**d)


# -- the link: one small surface over both pymycobot classes ------------------------------
class _Link:
    """The calls the driver makes, the same for both firmwares; every reply is checked (a
    missing reply is a HardwareError naming the call)."""

    def __init__(self, robot, firmware: str):
        self.robot = robot
        self.firmware = firmware
        self.gripper_hold: float | None = None  # last gripper command (stock sends 7 angles)

    def _call(self, what: str, *args):
        try:
            value = getattr(self.robot, what)(*args)
        except Exception as exc:  # the driver's own errors, serial errors: a fault
            raise HardwareError(f"{what} failed: {type(exc).__name__}: {exc}") from exc
        return value

    def _reply(self, what: str, *args):
        value = self._call(what, *args)
        if value is None or value == -1:
            raise HardwareError(f"no reply from the arm to {what} (cable, power, firmware or baud rate?)")
        return value

    def joints_deg(self) -> np.ndarray:
        what = "get_joints_angle" if self.firmware == "stock" else "get_angles"
        values = self._reply(what)
        if len(values) < 6:
            raise HardwareError(f"{what} returned {len(values)} values, expected at least 6")
        return np.asarray(values[:6], float)

    def gripper_reading(self) -> float:
        if self.firmware == "stock":
            return float(self._reply("get_joint_angle", 7))
        return float(self._reply("get_gripper_value"))

    def send_joints(self, deg, speed: int) -> None:
        deg = [_wire_deg(v) for v in deg]
        if self.firmware == "stock":
            hold = self.gripper_hold if self.gripper_hold is not None else self.gripper_reading()
            self._call("set_joints_angle", deg + [_wire_deg(hold)], speed)
        else:
            self._call("write_angles", deg, speed)

    def send_gripper(self, reading: float, speed: int) -> None:
        if self.firmware == "stock":
            self._call("set_joint_angle", 7, _wire_deg(reading), speed)
        else:
            self._call("set_gripper_value", int(round(reading)), speed)
        self.gripper_hold = float(reading)

    def stop(self) -> None:
        self._call("stop_robot" if self.firmware == "stock" else "stop")

    def servo_status(self) -> list:
        return list(self._reply("get_servos_status" if self.firmware == "stock" else "get_servo_status"))

    def servo_currents_ma(self) -> np.ndarray:
        what = "get_servos_current" if self.firmware == "stock" else "get_servo_currents"
        return np.asarray(self._reply(what), float)

    def protect_currents_ma(self) -> np.ndarray | None:
        if self.firmware != "stock":
            return None  # MyArmMControl has no protect-current query
        return np.asarray(self._reply("get_servos_protect_current"), float)

    def powered(self) -> bool:
        what = "get_robot_power_status" if self.firmware == "stock" else "is_powered_on"
        return self._reply(what) == 1


def _stops_on_escape(method):
    """Anything but our own errors (whose raiser stopped the arm, or sent nothing) escaping a
    move, a Ctrl-C during its wait above all, stops the arm before it propagates: the servos
    would otherwise carry on to the target."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except HardwareError:
            raise
        except BaseException:
            self._stop_note()
            raise

    return wrapper


def _wire_deg(deg: float) -> float:
    """pymycobot encodes int(angle * 100), truncating towards zero (so 65.99 can go out as
    65.98); the float nearest the 0.01° count, nudged by an ulp or two away from zero where
    needed, makes the truncation land on that count (and never past a firmware limit)."""
    counts = round(float(deg) * 100)
    value = counts / 100
    away = math.copysign(math.inf, counts)
    while int(value * 100) != counts:  # one or two ulps away from zero; exact values stay exact
        value = math.nextafter(value, away)
    return value


def _status_bits(value) -> list[int]:
    """pymycobot gives 0 or the list of set bits (or a raw byte); the set bits either way."""
    if isinstance(value, list):
        return [int(b) for b in value]
    return [b for b in range(8) if int(value) >> b & 1]


class _Watchdog:
    """Fault checks shared by the arm and the gripper: servo status and over-current."""

    def __init__(self, link: _Link, trip_ma: np.ndarray):
        self.link = link
        self.trip_ma = trip_ma

    def check(self, stop: Callable[[], str]) -> np.ndarray:
        """Raise HardwareError (after ``stop``) on a servo fault; return the currents."""
        try:
            statuses = self.link.servo_status()
            currents = self.link.servo_currents_ma()
        except HardwareError as exc:
            raise HardwareError(f"{exc}; {stop()}") from exc
        for servo, value in enumerate(statuses, start=1):
            bits = _status_bits(value)
            if bits:
                names = ", ".join(SERVO_STATUS_BITS.get(b, f"status bit {b}") for b in bits)
                raise HardwareError(f"{SERVO_JOINT.get(servo, f'servo {servo}')} (servo {servo}): "
                                    f"{names}; {stop()}")
        for servo, (c, trip) in enumerate(zip(currents, self.trip_ma), start=1):
            if c > trip:
                raise HardwareError(f"{SERVO_JOINT.get(servo, f'servo {servo}')} (servo {servo}): "
                                    f"over-current {c:.0f} mA > {trip:.0f} mA; {stop()}")
        return currents


class MyArm:
    """``hardware.interfaces.Arm`` over pymycobot."""

    def __init__(self, link: _Link, config: MyArmConfig, kinematics: Kinematics, watchdog: _Watchdog):
        self.link = link
        self.config = config
        self.kinematics = kinematics
        self.watchdog = watchdog
        fw_lo, fw_hi = config.joint_map.limits_rad(*safety.FIRMWARE_LIMITS_DEG[config.firmware])
        self.limits: ArmLimits = safety.make_limits(
            kinematics, fw_lo, fw_hi, workspace_min_m=config.workspace_min_m,
            workspace_max_m=config.workspace_max_m, max_speed_fraction=config.max_speed_fraction,
            link_min_z_m=config.link_min_z_m)

    def joint_positions_rad(self) -> np.ndarray:
        deg = self._guarded(self.link.joints_deg)
        for i, v in enumerate(deg):
            if abs(v - fake_myarm.NO_COMMUNICATION_DEG) < 1e-6:
                raise HardwareError(f"{safety.joint_label(i)}: the firmware reports no communication "
                                    f"with its servo (200°); {self._stop_note()}")
        return self.config.joint_map.to_rad(deg)

    def tool_pose(self) -> np.ndarray:
        return self.kinematics.fk(self.joint_positions_rad())

    @_stops_on_escape
    def move_joints(self, q_rad, *, speed_fraction: float, timeout_s: float) -> None:
        speed = safety.check_speed(self.limits, speed_fraction)
        timeout_s = safety.check_timeout(timeout_s)
        q = safety.check_joints(self.limits, q_rad)  # before any byte goes out
        safety.check_tool_position(self.limits, self.kinematics.fk(q)[:3, 3], "tool centre at the target")
        safety.check_clearance(self.limits, self.kinematics, q)
        safety.check_path(self.limits, self.kinematics, self.joint_positions_rad(), q)
        target_deg = self.config.joint_map.to_deg(q)
        self._guarded(self.link.send_joints, target_deg, _speed_percent(speed))
        self._wait(target_deg, timeout_s)

    @_stops_on_escape
    def move_tool(self, T_base_tool, *, speed_fraction: float, timeout_s: float) -> None:
        T = np.asarray(T_base_tool, float)
        if T.shape != (4, 4):
            raise LimitError(f"T_base_tool must be a 4 × 4 pose, got shape {T.shape}")
        safety.check_tool_position(self.limits, T[:3, 3], "tool-centre target")
        safety.check_speed(self.limits, speed_fraction)
        q = self.kinematics.ik(T, self.joint_positions_rad(), lower_rad=self.limits.joint_min_rad,
                               upper_rad=self.limits.joint_max_rad)
        self.move_joints(q, speed_fraction=speed_fraction, timeout_s=timeout_s)

    def stop(self) -> None:
        self.link.stop()

    def servo_currents_ma(self) -> np.ndarray:
        return self._guarded(self.link.servo_currents_ma)

    # -- internals ------------------------------------------------------------------------
    def _stop_note(self) -> str:
        """Stop the arm; the note for the error message says whether that worked."""
        try:
            self.link.stop()
            return "arm stopped"
        except Exception as exc:  # the original fault is what the user must see first
            return f"the stop command ALSO FAILED ({exc}): switch the arm off"

    def _guarded(self, fn, *args):
        try:
            return fn(*args)
        except HardwareError as exc:
            raise HardwareError(f"{exc}; {self._stop_note()}") from exc

    def _wait(self, target_deg: np.ndarray, timeout_s: float) -> None:
        """Poll until every joint is within tolerance and settled; faults and the timeout stop
        the arm."""
        t0 = time.monotonic()
        previous = None
        while True:
            self.watchdog.check(self._stop_note)
            deg = self.config.joint_map.to_deg(self.joint_positions_rad())
            err = deg - target_deg
            settled = previous is not None and np.all(np.abs(deg - previous) <= self.config.settle_deg)
            if settled and np.all(np.abs(err) <= self.config.tolerance_deg):
                return
            previous = deg
            if time.monotonic() - t0 > timeout_s:
                i = int(np.argmax(np.abs(err)))
                raise MoveTimeout(f"{safety.joint_label(i)} did not reach {target_deg[i]:.2f}° within "
                                  f"{timeout_s:.1f} s: it is at {deg[i]:.2f}° (error {err[i]:+.2f}°); "
                                  f"{self._stop_note()}")
            time.sleep(self.config.poll_s)


class MyGripper:
    """``hardware.interfaces.Gripper`` (and the calibrations' ``move_to_reading``) over the
    same link. Closing is position-controlled: the target is the reading of the minimum gap,
    and closing stops (the servo is told to hold where it is) at the first of the current
    threshold and the minimum gap; the servo yields under load, so the result is the read-back
    after ``gripper_settle_s``, never the command."""

    def __init__(self, link: _Link, config: MyArmConfig, gap: GapCalibration, watchdog: _Watchdog,
                 stop_arm: Callable[[], str]):
        if not isinstance(gap, GapCalibration):
            raise TypeError("gap calibration must provide gap_mm(joint_reading)")
        self.link = link
        self.config = config
        self.gap = gap
        self.watchdog = watchdog
        self._stop_note = stop_arm
        self.jaw_side_mm = GRIPPERS_MM[config.gripper]
        self.open_reading, self.closed_reading = config.gripper_ends

    def read(self, stopped_by: str = "") -> GripperReading:
        reading = self._guarded(self.link.gripper_reading)
        current = float(self._guarded(self.link.servo_currents_ma)[7])
        return GripperReading(reading, current, float(self.gap.gap_mm(reading)), time.time(), stopped_by)

    def open(self, *, timeout_s: float) -> GripperReading:
        return self.move_to_reading(self.open_reading, speed_fraction=self.config.max_speed_fraction,
                                    timeout_s=timeout_s)

    @_stops_on_escape
    def move_to_reading(self, reading: float, *, speed_fraction: float, timeout_s: float) -> GripperReading:
        lo, hi = sorted((self.open_reading, self.closed_reading))
        if not (math.isfinite(reading) and lo <= reading <= hi):
            raise LimitError(f"gripper reading {reading} outside {lo} … {hi} (configured ends)")
        speed = self._speed(speed_fraction)
        timeout_s = safety.check_timeout(timeout_s)
        self._guarded(self.link.send_gripper, reading, speed)
        t0 = time.monotonic()
        while True:
            self.watchdog.check(self._stop_note)
            r = self.read()
            if abs(r.joint_reading - reading) <= self.config.gripper_tolerance:
                return r
            if time.monotonic() - t0 > timeout_s:
                raise MoveTimeout(f"gripper did not reach {reading:.2f} within {timeout_s:.1f} s: it is at "
                                  f"{r.joint_reading:.2f} (current {r.current_ma:.0f} mA); {self._stop_note()}")
            time.sleep(self.config.poll_s)

    @_stops_on_escape
    def close_until(self, stop: StopCondition, *, speed_fraction: float, timeout_s: float) -> GripperReading:
        """Ramp the commanded reading towards the minimum gap at the speed; at the first poll
        where the current, judged by ``StopDetector`` (a line through the last samples, not
        one noisy sample), reaches the threshold (or the gap the minimum) stop ramping, so the
        servo holds its last command: a position servo's force follows its command, and
        holding the read-back instead would let the squeeze relax."""
        if not (stop.current_ma > 0 and stop.min_gap_mm > 0):
            raise LimitError(f"stop condition needs a positive current and minimum gap, got {stop}")
        end = self.reading_for_gap(stop.min_gap_mm)
        speed = self._speed(speed_fraction)
        timeout_s = safety.check_timeout(timeout_s)
        rate = self.config.gripper_ramp_per_s * speed_fraction  # reading units per second
        command = self.read().joint_reading
        direction = 1.0 if end > command else -1.0
        detector = StopDetector(stop.current_ma)
        t0 = t_last = time.monotonic()
        while True:
            self.watchdog.check(self._stop_note)
            r = self.read()
            over = detector.update(time.monotonic() - t0, r.current_ma)
            at_end = command == end and abs(r.joint_reading - end) <= self.config.gripper_tolerance
            reason = ("current" if over else
                      "min_gap" if r.gap_mm <= stop.min_gap_mm or at_end else "")
            if reason:
                time.sleep(self.config.gripper_settle_s)
                return self.read(stopped_by=reason)
            now = time.monotonic()
            if now - t0 > timeout_s:
                raise MoveTimeout(f"gripper closing: neither {stop.current_ma:.0f} mA nor {stop.min_gap_mm:.1f} mm "
                                  f"within {timeout_s:.1f} s (at {r.joint_reading:.2f}, {r.current_ma:.0f} mA, "
                                  f"gap {r.gap_mm:.1f} mm); {self._stop_note()}")
            if command != end:
                step = rate * (now - t_last)
                command = end if abs(end - command) <= step else command + direction * step
                self._guarded(self.link.send_gripper, command, speed)
            t_last = now
            time.sleep(self.config.poll_s)

    def reading_for_gap(self, gap_mm: float) -> float:
        """The reading (between the configured ends) at which the calibrated gap is ``gap_mm``,
        by bisection on the monotone calibration; the closed end when the gap is below it."""
        a, b = self.closed_reading, self.open_reading  # gap grows from a to b
        g = lambda r: self.gap.gap_mm(r)  # noqa: E731
        ga, gb = g(a), g(b)
        if not (math.isfinite(ga) and math.isfinite(gb)):
            raise LimitError("the gap calibration does not cover the gripper's configured ends "
                             f"({a}, {b}); recalibrate or narrow gripper_open/closed_reading")
        if gap_mm <= ga:
            return a
        if gap_mm >= gb:
            raise LimitError(f"minimum gap {gap_mm:.1f} mm is wider than the open gripper ({gb:.1f} mm)")
        for _ in range(60):
            m = 0.5 * (a + b)
            a, b = (m, b) if g(m) < gap_mm else (a, m)
        return b  # the side of the bracket with gap >= gap_mm: never closer than asked

    def _speed(self, speed_fraction: float) -> int:
        cap = self.config.max_speed_fraction
        if not (isinstance(speed_fraction, (int, float)) and 0 < speed_fraction <= cap):
            raise LimitError(f"gripper speed {speed_fraction!r} outside (0, {cap}] (the configured cap)")
        return _speed_percent(speed_fraction)

    def _guarded(self, fn, *args):
        try:
            return fn(*args)
        except HardwareError as exc:
            raise HardwareError(f"gripper: {exc}; {self._stop_note()}") from exc


def _speed_percent(fraction: float) -> int:
    return max(1, min(100, int(round(100 * fraction))))


# -- connecting ---------------------------------------------------------------------------
def _pymycobot():
    """pymycobot, imported only when a real or fake arm is connected (the twin never needs it)."""
    try:
        return importlib.import_module("pymycobot")
    except ImportError as exc:
        raise DeviceMissing("the arm driver needs pymycobot: pip install 'pymycobot>=4.0.7,<4.1'") from exc


def _open(config: MyArmConfig, fake: "fake_myarm.FakeMyArm | None"):
    cls_name, default_baud = FIRMWARES[config.firmware]
    cls = getattr(_pymycobot(), cls_name)
    baud = config.baudrate or default_baud
    if fake is not None:
        with fake_myarm.install(fake):
            return cls(config.port, baud)
    if sys.platform != "win32" and not os.path.exists(config.port):
        raise DeviceMissing(f"no arm at {config.port}: connect the m750's USB cable and power, then look for "
                            "its port (ls /dev/ttyACM* /dev/ttyUSB*); set arm.port in the bench configuration")
    try:
        return cls(config.port, baud)
    except (OSError, ValueError) as exc:  # serial.SerialException is an OSError
        raise DeviceMissing(f"cannot open {config.port} at {baud} baud: {exc} (is your user in the "
                            "'dialout' group? is another program holding the port?)") from exc


def connect(config: MyArmConfig, *, gap: GapCalibration | None = None,
            fake: "fake_myarm.FakeMyArm | None" = None) -> tuple[MyArm, MyGripper]:
    """Open the arm, check it answers and is powered, and return the arm and its gripper.
    Without a gap calibration the gripper uses the nominal (uncalibrated) one."""
    robot = _open(config, fake)
    link = _Link(robot, config.firmware)
    try:
        link.joints_deg()
    except HardwareError as exc:
        raise DeviceMissing(f"{config.port} opened but the arm does not answer ({exc}); firmware "
                            f"{config.firmware!r} expects {FIRMWARES[config.firmware][0]} at "
                            f"{config.baudrate or FIRMWARES[config.firmware][1]} baud") from exc
    if not link.powered():
        raise HardwareError("the arm reports its servos are not powered: switch it on (power button / "
                            "set_robot_power_on) and connect again")
    protect = link.protect_currents_ma()
    default_trip = np.full(8, 3000.0) if protect is None else protect
    trip = default_trip if config.max_current_ma is None else np.minimum(default_trip, config.max_current_ma)
    watchdog = _Watchdog(link, trip)
    arm = MyArm(link, config, m750(config.gripper), watchdog)
    open_r, closed_r = config.gripper_ends
    gripper = MyGripper(link, config, gap or NominalGapCalibration(open_r, closed_r), watchdog, arm._stop_note)
    return arm, gripper


def dry_run_config(**overrides) -> MyArmConfig:
    """A configuration for the fake arm (``connect(dry_run_config(), fake=FakeMyArm())``)."""
    return replace(MyArmConfig(port="/dev/fake-myarm"), **overrides)

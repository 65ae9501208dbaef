"""The probe routine: squeeze the cube at chosen locations, N times each, and log every reading.

For each location group (``X:center`` …) and repetition: track the cube, plan the grasp (jaws
centred on the location, closing along the face normal, the hand coming down from above, clear
of the table and the cube), approach, close until the stop condition of the force calibration,
read the gripper back, compute depth₊ and depth₋ in the cube's frame from the *read-back* gap
and the *tracked* cube pose (never from the command), open, retreat.

Durability: each grasp first appends one JSON line with its raw signals (joint readings, tool
pose, current, gap, tracked pose, depths) to ``<log>.raw.jsonl``, then its two jaw readings to
the measurement table (``labcore.core.data.MeasurementLog``, fsynced per row). A crash loses at most
the grasp in flight; a run started again on the same files resumes where it stopped (a grasp
whose second row did not make it is completed from its raw line). Any fault stops the arm and
ends the run with ``ProbeAborted``, whose message says what happened and how to resume.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from labcore.core.data import MeasurementLog
from labcore.core.geometry import HALF_SIDE
from labcore.core.locations import GRIPPERS, LocationGroup, parse_group

from .gripper_calibration import DEFAULT_MAX_AGE_DAYS, MonotoneFit
from .interfaces import Bench, CalibrationError, HardwareError, LimitError, StopCondition

AXES = "XYZ"


class PlanningError(HardwareError):
    """No safe grasp for this location with the cube where it is."""


class ProbeAborted(HardwareError):
    """The run stopped on a fault; the arm was stopped. Readings logged so far are kept."""


@dataclass(frozen=True)
class ProbeSettings:
    repetitions: int = 10
    approach_clearance_mm: float = 15.0  # jaws above the cube top before descending
    table_clearance_mm: float = 3.0  # jaw bottom above the table at the grasp
    side_clearance_mm: float = 5.0  # each open jaw outside its face
    max_squeeze_mm: float = 30.0  # never close below L − this (min gap of the stop condition)
    arm_speed: float = 0.4
    close_speed: float = 0.1
    move_timeout_s: float = 20.0
    close_timeout_s: float = 60.0
    max_calibration_age_days: float = DEFAULT_MAX_AGE_DAYS


@dataclass(frozen=True)
class GraspPlan:
    group: LocationGroup
    T_base_grasp: np.ndarray  # tool at the grasp (metres)
    T_base_above: np.ndarray  # tool above it (the approach and the retreat)

    def flipped(self) -> "GraspPlan":
        """The same grasp turned 180° about the approach axis (the jaws swap faces)."""
        turn = np.diag([-1.0, -1.0, 1.0, 1.0])
        return GraspPlan(self.group, self.T_base_grasp @ turn, self.T_base_above @ turn)


def _top_down(x_axis: np.ndarray, origin_m: np.ndarray) -> np.ndarray:
    """Tool pose with the approach (tool z) straight down and the closing axis (tool x) given."""
    z = np.array([0.0, 0.0, -1.0])
    x = x_axis - z * (x_axis @ z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = origin_m
    return T


def plan_grasp(T_base_cube: np.ndarray, group: LocationGroup, gripper_name: str, *, table_z_m: float,
               open_gap_mm: float, current_tool_x: np.ndarray | None = None,
               settings: ProbeSettings = ProbeSettings()) -> GraspPlan:
    """The grasp of ``group`` on the cube at ``T_base_cube``; PlanningError when it is unsafe."""
    gripper = GRIPPERS[gripper_name]
    R = T_base_cube[:3, :3]
    a = R[:, group.axis]
    if abs(a[2]) > math.sin(math.radians(10)):
        raise PlanningError(f"{group.name}: the cube's {AXES[group.axis]} axis is not horizontal (its ±{AXES[group.axis]} "
                            "faces are up/down), so the jaws cannot close on them: turn the cube")
    centre_m = T_base_cube[:3, :3] @ (group.offset(gripper) / 1000.0) + T_base_cube[:3, 3]
    if open_gap_mm < 2 * HALF_SIDE + 2 * settings.side_clearance_mm:
        raise PlanningError(f"the open jaws ({open_gap_mm:.1f} mm) do not clear the 50 mm cube by "
                            f"{settings.side_clearance_mm:g} mm a side")
    jaw_bottom_mm = (centre_m[2] - table_z_m) * 1000 - gripper.jaw_mm / 2
    if jaw_bottom_mm < settings.table_clearance_mm:
        raise PlanningError(f"{group.name}: the jaws would reach {jaw_bottom_mm:.1f} mm above the table "
                            f"(need {settings.table_clearance_mm:g} mm): turn the cube so this location is higher")
    x = a if current_tool_x is None or a @ current_tool_x >= 0 else -a  # the smaller wrist turn
    T_grasp = _top_down(x, centre_m)
    cube_top_m = T_base_cube[2, 3] + np.abs(R[2]).sum() * HALF_SIDE / 1000
    lift = cube_top_m - centre_m[2] + (gripper.jaw_mm / 2 + settings.approach_clearance_mm) / 1000
    T_above = T_grasp.copy()
    T_above[2, 3] += lift
    return GraspPlan(group, T_grasp, T_above)


def quarter_turn(R_base_cube: np.ndarray, axis: int) -> np.ndarray:
    """The cube's orientation after a quarter turn about one of its horizontal axes that
    makes ``axis`` horizontal (+90° about the first such axis): what the operator is asked to do."""
    about = next(a for a in range(3) if a != axis and abs(R_base_cube[2, a]) < 0.5)
    k = R_base_cube[:, about] / np.linalg.norm(R_base_cube[:, about])
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return (np.eye(3) + K + K @ K) @ R_base_cube  # Rodrigues at 90°


def jaw_depths(gap_mm: float, T_base_tool: np.ndarray, T_base_cube: np.ndarray, axis: int) -> tuple[float, float]:
    """(depth₊, depth₋) in mm in the cube's frame: the jaw faces at ±gap/2 along the tool's
    closing axis (x), expressed along the cube's axis ``axis``."""
    T = np.linalg.inv(T_base_cube) @ T_base_tool
    p = T[axis, 3] * 1000.0
    half = 0.5 * gap_mm * T[axis, 0]
    hi, lo = max(p + half, p - half), min(p + half, p - half)
    return HALF_SIDE - hi, HALF_SIDE + lo


# -- the raw signals log ------------------------------------------------------------------
class RawLog:
    """One JSON line per grasp, fsynced: the raw signals beside the measurement table."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def append(self, record: dict) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def records(self) -> list[dict]:
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a line cut by a crash: that grasp is redone
        return out


def raw_path_for(log_path: str | os.PathLike) -> Path:
    p = Path(log_path)
    return p.with_name(p.name + ".raw.jsonl")


# -- the run ------------------------------------------------------------------------------
Progress = Callable[[int, int, str], None]


@dataclass
class ProbeRun:
    bench: Bench
    track_cube: Callable[[], np.ndarray]  # T_base_cube (m), from the tracker
    reorient: Callable[[int], None]  # the operator turns the cube so an axis is horizontal
    sample: str
    log_path: Path
    settings: ProbeSettings = ProbeSettings()
    table_z_m: float = 0.0
    progress: Progress | None = None
    recorder: object | None = None  # hardware.probe_record.ProbeRecorder

    def __post_init__(self):
        self.log = MeasurementLog(self.log_path)
        self.raw = RawLog(raw_path_for(self.log_path))
        self.grasp_seconds: list[float] = []

    # one grasp ------------------------------------------------------------------------
    def _stop_condition(self) -> StopCondition:
        cal = self.bench.calibrations["gripper_force"]
        return cal.stop_condition(min_gap_mm=2 * HALF_SIDE - self.settings.max_squeeze_mm)

    def _plan(self, group: LocationGroup) -> tuple[GraspPlan, np.ndarray]:
        T_cube = self.track_cube()
        if abs(T_cube[2, group.axis]) > math.sin(math.radians(10)):
            self.reorient(group.axis)
            T_cube = self.track_cube()
        opened = self.bench.gripper.read()
        plan = plan_grasp(T_cube, group, self.bench.gripper_name, table_z_m=self.table_z_m,
                          open_gap_mm=opened.gap_mm, current_tool_x=self.bench.arm.tool_pose()[:3, 0],
                          settings=self.settings)
        return plan, T_cube

    def grasp(self, group: LocationGroup, repetition: int) -> dict:
        s, arm, grip = self.settings, self.bench.arm, self.bench.gripper
        t0 = time.perf_counter()
        grip.open(timeout_s=s.close_timeout_s)
        plan, _ = self._plan(group)
        self._note("approach", group, repetition)
        try:
            arm.move_tool(plan.T_base_above, speed_fraction=s.arm_speed, timeout_s=s.move_timeout_s)
        except LimitError:  # the wrist cannot turn that way: the same grasp with the jaws swapped
            plan = plan.flipped()
            arm.move_tool(plan.T_base_above, speed_fraction=s.arm_speed, timeout_s=s.move_timeout_s)
        arm.move_tool(plan.T_base_grasp, speed_fraction=s.arm_speed * 0.5, timeout_s=s.move_timeout_s)
        held = grip.close_until(self._stop_condition(), speed_fraction=s.close_speed, timeout_s=s.close_timeout_s)
        q = arm.joint_positions_rad()
        T_tool = arm.tool_pose()
        T_cube = self.track_cube()  # the squeezed cube, where the jaws hold it
        if not math.isfinite(held.gap_mm):
            raise CalibrationError("the gripper returned no gap: its gap calibration is not loaded")
        d_plus, d_minus = jaw_depths(held.gap_mm, T_tool, T_cube, group.axis)
        if held.stopped_by == "min_gap" or held.gap_mm <= self._stop_condition().min_gap_mm + 1e-9:
            raise HardwareError(f"{group.name}: the jaws closed to the minimum gap ({held.gap_mm:.1f} mm) without "
                                f"reaching the stop current: is the cube there?")
        record = {"sample": self.sample, "gripper": self.bench.gripper_name, "group": group.name,
                  "repetition": repetition, "time_s": held.timestamp_s, "wall_time": time.time(),
                  "joint_rad": list(map(float, q)), "T_base_tool": T_tool.tolist(), "T_base_cube": T_cube.tolist(),
                  "joint_reading": held.joint_reading, "current_ma": held.current_ma, "gap_mm": held.gap_mm,
                  "stop_current_ma": self._stop_condition().current_ma,
                  "stopped_by": held.stopped_by,
                  "force_n_est": self._force_estimate(held.current_ma),
                  "depth_plus_mm": d_plus,
                  "depth_minus_mm": d_minus}
        tracking = getattr(self.track_cube, "signals", None)  # how the image tracker got the pose, if it says
        if tracking:
            record["tracking"] = dict(tracking)
        if self.recorder is not None:
            self.recorder.grasp(record, self.bench)
        self._note("open", group, repetition)
        grip.open(timeout_s=s.close_timeout_s)
        arm.move_tool(plan.T_base_above, speed_fraction=s.arm_speed, timeout_s=s.move_timeout_s)
        self.grasp_seconds.append(time.perf_counter() - t0)
        return record

    def _force_estimate(self, current_ma: float) -> float:
        """The jaw force from the read-back current (the force calibration's diagnostic fit)."""
        cal = self.bench.calibrations["gripper_force"]
        fit = cal.extra.get("readback_fit")
        return float(MonotoneFit.from_dict(fit)(current_ma)) if fit else math.nan

    def _note(self, what: str, group: LocationGroup, repetition: int) -> None:
        if self.recorder is not None:
            self.recorder.phase(what, group.name, repetition)

    def _write(self, record: dict) -> None:
        self.raw.append(record)
        self._rows(record, done=set())

    def _rows(self, record: dict, done: set) -> None:
        g = record["group"]
        for sign, key in (("+", "depth_plus_mm"), ("-", "depth_minus_mm")):
            loc = sign + g
            if (self.sample, record["gripper"], loc, record["repetition"]) not in done:
                self.log.append(self.sample, record["gripper"], loc, record["repetition"], max(record[key], 0.0))

    # the loop -------------------------------------------------------------------------
    def _resume(self, groups, repetitions) -> set:
        """Complete half-written grasps from the raw log; returns the (group, rep) done."""
        done = self.log.done()
        raw = {(r["sample"], r["gripper"], r["group"], r["repetition"]): r for r in self.raw.records()}
        finished = set()
        gname = self.bench.gripper_name
        for g in groups:
            for rep in repetitions:
                have = [(self.sample, gname, s + g.name, rep) in done for s in "+-"]
                if all(have):
                    finished.add((g.name, rep))
                elif any(have):
                    rec = raw.get((self.sample, gname, g.name, rep))
                    if rec is None:
                        raise ProbeAborted(f"{self.log_path}: {g.name} repetition {rep} has one jaw's row but no raw "
                                           f"record in {self.raw.path}; fix the table by hand before resuming")
                    self._rows(rec, done)
                    finished.add((g.name, rep))
        return finished

    def run(self, groups, repetitions=None) -> list[dict]:
        """Each group × each repetition number of ``repetitions`` (default 1 … the settings'
        repetitions; the adaptive probe's k-th grasp of a group takes its k-th block of them),
        those already logged skipped."""
        groups = [parse_group(g) if isinstance(g, str) else g for g in groups]
        reps = list(range(1, self.settings.repetitions + 1) if repetitions is None else repetitions)
        check_calibrations(self.bench, self.settings)  # before anything moves
        finished = self._resume(groups, reps)
        todo = [(g, r) for g in groups for r in reps if (g.name, r) not in finished]
        total, n_done = len(groups) * len(reps), len(finished)
        if self.progress:
            self.progress(n_done, total, f"{n_done} grasps already logged" if n_done else "starting")
        out = []
        for g, rep in todo:
            try:
                rec = self.grasp(g, rep)
                self._write(rec)
            except (Exception, KeyboardInterrupt) as exc:  # Ctrl-C too: the arm must stop
                self._stop_all()
                kind = ("fault" if isinstance(exc, HardwareError) else "interrupted" if isinstance(exc, KeyboardInterrupt)
                        else f"error ({type(exc).__name__})")
                raise ProbeAborted(f"{g.name} repetition {rep}: {kind}: {exc}. The arm was stopped; {n_done} of {total} "
                                   f"grasps are logged in {self.log_path}. Run the same command again to resume."
                                   ) from exc
            n_done += 1
            out.append(rec)
            if self.progress:
                self.progress(n_done, total, f"{g.name} #{rep}: {rec['depth_plus_mm']:.2f} / {rec['depth_minus_mm']:.2f} mm")
        return out

    def _stop_all(self) -> None:
        try:
            self.bench.stop()
        except Exception:  # stopping must never hide the fault that caused it
            pass


def check_calibrations(bench: Bench, settings: ProbeSettings) -> None:
    """Refuse to probe without both gripper calibrations, or with a stale one."""
    for kind in ("gripper_gap", "gripper_force"):
        cal = bench.calibrations.get(kind)
        if cal is None:
            raise CalibrationError(f"no {kind} calibration loaded: run `python -m labcore calibrate gripper` first")
        age = cal.age_days()
        if age > settings.max_calibration_age_days:
            raise CalibrationError(f"the {kind} calibration is {age:.1f} days old (limit "
                                   f"{settings.max_calibration_age_days:g}): calibrate again")
        if cal.gripper != bench.gripper_name:
            raise CalibrationError(f"the {kind} calibration is for {cal.gripper}, the bench has {bench.gripper_name}")

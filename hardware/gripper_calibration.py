"""Gripper calibrations: jaw gap against the joint reading, and servo current against jaw force.

The m750's gripper has no force sensor and its servo yields under load, so the bench never
trusts a command (hardware.md):

- **gap**: the jaw gap (mm, measured with calipers) against the gripper joint reading read back
  from the servo, at a series of positions. Fitted with a *monotone* regression spline.
- **force**: the jaw force (N, from a load cell between the jaws) against the current
  threshold the gripper closed until, for a series of thresholds. The fit inverted at F_MAX
  gives the stop condition of every grasp (``StopCondition.current_ma``). The fit is against
  the *threshold*, not the current read back afterwards: the stop is judged by the drivers'
  ``StopDetector`` (a line fitted through the last samples, ``hardware.stop_detector``) and the
  jaw moves on for up to a control period, and whatever bias that leaves is part of what the
  stop condition does, so the calibration includes it by closing with the very same rule. The
  rule is written into the file (``stop_rule``) and ``stop_condition`` refuses a calibration
  made with another one. The remaining bias depends a little on how fast the force ramps, so
  calibrate at the probe's closing speed on a load cell padded to a cube-like stiffness (a
  silicone block on the cell). The read-back current is kept in the points (and its fit
  reported) for diagnosis.

Why a monotone regression spline (cubic B-spline, coefficients constrained non-decreasing by
``scipy.optimize.lsq_linear``) and not isotonic regression or an interpolating PCHIP: the
linkage and the servo's current are smooth and monotone, caliper and load-cell points are
noisy. Isotonic regression is monotone but piecewise constant, so it cannot interpolate between
points; PCHIP is smooth and monotone but passes through every noisy point (zero residuals, no
averaging). A B-spline whose coefficients increase is monotone (a known property of the
B-spline basis) and, with few knots, a least-squares fit that averages the noise, with honest
residuals. SciPy has no monotone smoothing spline, hence the small constrained fit here.

Each procedure writes a versioned JSON file (schema, date, gripper, source, points, fit,
residuals). ``load_calibration`` refuses, with a ``CalibrationError`` that says what to do, a
missing file, a file of another kind or gripper, or one older than the allowed age.

Both procedures drive the gripper through ``CalibratableGripper`` (a raw position command and
the read-back) and read the reference instrument through a callback: the twin's simulated
caliper / load cell, or a prompt to the operator at the real bench.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import numpy as np
from scipy.interpolate import BSpline
from scipy.optimize import brentq, lsq_linear

from labcore.core import atomic

from .interfaces import CalibrationError, GripperReading, StopCondition
from .stop_detector import RULE as STOP_RULE

#: The procedures' default points: caliper positions over the gripper's travel, and the current
#: thresholds closed until on the load cell (they bracket F_MAX on the m750's gripper).
GAP_POSITIONS = 14
FORCE_CURRENTS_MA = np.linspace(100.0, 700.0, 13)

SCHEMA_VERSION = 1
KINDS = ("gripper_gap", "gripper_force")
DEFAULT_MAX_AGE_DAYS = 30.0


@runtime_checkable
class CalibratableGripper(Protocol):
    """What a calibration needs of a gripper beyond ``interfaces.Gripper``: a raw position
    command in the servo's own unit, and the close-until-current stop."""

    jaw_side_mm: float

    def move_to_reading(self, reading: float, *, speed_fraction: float, timeout_s: float) -> GripperReading:
        """Command the gripper joint to ``reading`` and return the settled read-back."""

    def close_until(self, stop: StopCondition, *, speed_fraction: float, timeout_s: float) -> GripperReading:
        ...

    def open(self, *, timeout_s: float) -> GripperReading:
        ...


# -- the monotone fit ---------------------------------------------------------------------
@dataclass(frozen=True)
class MonotoneFit:
    """y(x) as a cubic B-spline with monotone coefficients on [x_min, x_max]."""

    knots: tuple[float, ...]
    coefficients: tuple[float, ...]
    degree: int
    increasing: bool

    @property
    def domain(self) -> tuple[float, float]:
        return self.knots[self.degree], self.knots[-self.degree - 1]

    @cached_property
    def _spline(self) -> BSpline:
        return BSpline(np.asarray(self.knots), np.asarray(self.coefficients), self.degree, extrapolate=False)

    def __call__(self, x) -> np.ndarray:
        """Evaluate; NaN outside the calibrated range (never extrapolate a calibration)."""
        x = np.asarray(x, dtype=float)
        lo, hi = self.domain
        tol = 1e-9 * max(1.0, abs(hi - lo))
        y = self._spline(np.clip(x, lo, hi))
        return np.where((x < lo - tol) | (x > hi + tol), np.nan, y)

    def inverse(self, y: float) -> float:
        """The x where the fit equals y (NaN when y is outside the fitted range)."""
        lo, hi = self.domain
        f_lo, f_hi = float(self(lo)), float(self(hi))
        if not (min(f_lo, f_hi) <= y <= max(f_lo, f_hi)):
            return math.nan
        if f_lo == f_hi:
            return lo
        return float(brentq(lambda x: float(self(x)) - y, lo, hi, xtol=1e-10 * max(1.0, hi - lo)))

    def to_dict(self) -> dict:
        return {"type": "monotone_bspline", "degree": self.degree, "increasing": self.increasing,
                "knots": list(self.knots), "coefficients": list(self.coefficients), "domain": list(self.domain)}

    @classmethod
    def from_dict(cls, d: dict) -> "MonotoneFit":
        if d.get("type") != "monotone_bspline":
            raise CalibrationError(f"unknown fit type {d.get('type')!r} (expected monotone_bspline)")
        return cls(tuple(map(float, d["knots"])), tuple(map(float, d["coefficients"])), int(d["degree"]),
                   bool(d["increasing"]))


def fit_monotone(x, y, *, interior_knots: int | None = None, degree: int = 3) -> MonotoneFit:
    """Least-squares monotone cubic B-spline through (x, y); the direction (increasing or
    decreasing) is taken from the data's least-squares slope."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError("x and y must be 1-D arrays of the same length")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("calibration points must be finite numbers")
    if len(np.unique(x)) < degree + 2:
        raise ValueError(f"a monotone fit needs at least {degree + 2} distinct points, got {len(np.unique(x))}")
    order = np.argsort(x)
    x, y = x[order], y[order]
    n_int = interior_knots if interior_knots is not None else max(0, min(4, (len(np.unique(x)) - degree - 1) // 3))
    inner = np.quantile(x, np.linspace(0, 1, n_int + 2)[1:-1]) if n_int else np.array([])
    knots = np.r_[[x[0]] * (degree + 1), inner, [x[-1]] * (degree + 1)]
    basis = BSpline.design_matrix(x, knots, degree).toarray()
    increasing = bool(np.polyfit(x, y, 1)[0] >= 0)
    sign = 1.0 if increasing else -1.0
    # c = c0 + sign * cumsum(delta), delta >= 0: monotone coefficients, hence a monotone spline
    n = basis.shape[1]
    lower_tri = np.tril(np.ones((n, n)))
    lower_tri[:, 1:] *= sign
    lb = np.r_[-np.inf, np.zeros(n - 1)]
    sol = lsq_linear(basis @ lower_tri, y, bounds=(lb, np.full(n, np.inf)))
    coef = lower_tri @ sol.x
    return MonotoneFit(tuple(map(float, knots)), tuple(map(float, coef)), degree, increasing)


# -- calibration files --------------------------------------------------------------------
@dataclass
class Calibration:
    kind: str  # 'gripper_gap' | 'gripper_force'
    gripper: str
    date: _dt.datetime
    source: str  # 'twin' or 'bench'
    points: list[dict]
    fit: MonotoneFit
    residuals: list[float]
    extra: dict

    @property
    def rms_residual(self) -> float:
        return float(np.sqrt(np.mean(np.square(self.residuals)))) if self.residuals else math.nan

    def age_days(self, now: _dt.datetime | None = None) -> float:
        now = now or _dt.datetime.now(_dt.timezone.utc)
        return (now - self.date).total_seconds() / 86400.0

    def to_dict(self) -> dict:
        unit = "mm" if self.kind == "gripper_gap" else "n"
        return {"schema": f"cavitylab.{self.kind}", "version": SCHEMA_VERSION, "kind": self.kind,
                "gripper": self.gripper, "date": self.date.isoformat(), "source": self.source,
                "points": self.points, "fit": self.fit.to_dict(), f"residuals_{unit}": self.residuals,
                f"rms_residual_{unit}": self.rms_residual, **self.extra}

    def write(self, path: str | os.PathLike) -> Path:
        """Write atomically (temp file + rename), so a crash never leaves half a calibration."""
        path = Path(path)
        atomic.write_text(path, json.dumps(self.to_dict(), indent=1))
        return path

    # the two calibrations' uses ------------------------------------------------------
    def gap_mm(self, joint_reading: float) -> float:
        if self.kind != "gripper_gap":
            raise CalibrationError(f"{self.kind} calibration has no gap")
        return float(self.fit(joint_reading))

    def stop_condition(self, min_gap_mm: float) -> StopCondition:
        if self.kind != "gripper_force":
            raise CalibrationError(f"{self.kind} calibration gives no stop condition")
        rule = self.extra.get("stop_rule")
        if rule != STOP_RULE:
            raise CalibrationError(f"this force calibration was made with the stop rule {rule or 'first sample over'} "
                                   f"but the gripper stops by {STOP_RULE}: the stop would not be at F_MAX; run "
                                   "`python -m labcore calibrate gripper --force` again")
        return StopCondition(current_ma=float(self.extra["stop_current_ma"]), min_gap_mm=min_gap_mm)


def load_calibration(path: str | os.PathLike | None, kind: str, *, gripper: str | None = None,
                     max_age_days: float = DEFAULT_MAX_AGE_DAYS, now: _dt.datetime | None = None) -> Calibration:
    """Read a calibration file; CalibrationError (saying what to run) when it is missing,
    unreadable, of another kind or gripper, or older than ``max_age_days``."""
    how = f"run `python -m labcore calibrate gripper --{'gap' if kind == 'gripper_gap' else 'force'}`"
    if kind not in KINDS:
        raise ValueError(f"calibration kind must be one of {KINDS}, got {kind!r}")
    if path is None or not Path(path).exists():
        raise CalibrationError(f"no {kind} calibration{'' if path is None else f' at {path}'}: {how} first")
    try:
        d = json.loads(Path(path).read_text())
        if d.get("kind") != kind:
            raise CalibrationError(f"{path} is a {d.get('kind')!r} calibration, not {kind}")
        if int(d.get("version", 0)) != SCHEMA_VERSION:
            raise CalibrationError(f"{path}: calibration format version {d.get('version')} "
                                   f"(this software reads {SCHEMA_VERSION}): {how} again")
        date = _dt.datetime.fromisoformat(d["date"])
        unit = "mm" if kind == "gripper_gap" else "n"
        known = {"schema", "version", "kind", "gripper", "date", "source", "points", "fit",
                 f"residuals_{unit}", f"rms_residual_{unit}"}
        cal = Calibration(kind, d["gripper"], date, d.get("source", "?"), d["points"],
                          MonotoneFit.from_dict(d["fit"]), list(d[f"residuals_{unit}"]),
                          {k: v for k, v in d.items() if k not in known})
    except (KeyError, ValueError, TypeError) as exc:
        raise CalibrationError(f"{path}: not a readable {kind} calibration ({exc}): {how} again") from None
    if gripper is not None and cal.gripper != gripper:
        raise CalibrationError(f"{path} calibrates gripper {cal.gripper}, not {gripper}: {how} for {gripper}")
    age = cal.age_days(now)
    if age > max_age_days:
        raise CalibrationError(f"{path}: the {kind} calibration is {age:.1f} days old (limit {max_age_days:g} "
                               f"days, dated {cal.date:%Y-%m-%d}): {how} again")
    return cal


def _now() -> _dt.datetime:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0)


# -- the procedures -----------------------------------------------------------------------
Progress = Callable[[int, int, str], None]


def calibrate_gap(gripper: CalibratableGripper, readings, measure_gap_mm: Callable[[GripperReading], float], *,
                  gripper_name: str, source: str, speed_fraction: float = 0.3, timeout_s: float = 10.0,
                  progress: Progress | None = None) -> Calibration:
    """Gap calibration: for each commanded reading, move there, read the joint back, ask
    ``measure_gap_mm`` (caliper) for the gap. The fit is against the *read-back* reading."""
    readings = list(readings)
    if len(readings) < 6:
        raise ValueError("the gap calibration needs at least 6 gripper positions")
    points = []
    for i, r in enumerate(readings):
        back = gripper.move_to_reading(float(r), speed_fraction=speed_fraction, timeout_s=timeout_s)
        gap = float(measure_gap_mm(back))
        if not (math.isfinite(gap) and gap >= 0):
            raise ValueError(f"caliper value {gap!r} is not a gap in mm")
        points.append({"commanded": float(r), "joint_reading": float(back.joint_reading), "gap_mm": gap})
        if progress:
            progress(i + 1, len(readings), f"reading {back.joint_reading:.2f} -> {gap:.2f} mm")
    gripper.open(timeout_s=timeout_s)
    x = np.array([p["joint_reading"] for p in points])
    y = np.array([p["gap_mm"] for p in points])
    fit = fit_monotone(x, y)
    res = (y - fit(x)).tolist()
    return Calibration("gripper_gap", gripper_name, _now(), source, points, fit, res,
                       {"jaw_side_mm": float(gripper.jaw_side_mm)})


def calibrate_force(gripper: CalibratableGripper, currents_ma, measure_force_n: Callable[[GripperReading], float], *,
                    gripper_name: str, source: str, f_max_n: float, min_gap_mm: float = 10.0,
                    speed_fraction: float = 0.1, timeout_s: float = 60.0,
                    progress: Progress | None = None) -> Calibration:
    """Force calibration with a load cell between the jaws: for each current threshold, close
    until it, hold, read the current back and the load cell (``measure_force_n``), open. The
    fit F(I) inverted at ``f_max_n`` is the stop current of every grasp."""
    currents_ma = list(currents_ma)
    if len(currents_ma) < 6:
        raise ValueError("the force calibration needs at least 6 current thresholds")
    points = []
    for i, c in enumerate(currents_ma):
        held = gripper.close_until(StopCondition(current_ma=float(c), min_gap_mm=min_gap_mm),
                                   speed_fraction=speed_fraction, timeout_s=timeout_s)
        force = float(measure_force_n(held))
        gripper.open(timeout_s=timeout_s)
        if not (math.isfinite(force) and force >= 0):
            raise ValueError(f"load-cell value {force!r} is not a force in N")
        points.append({"threshold_ma": float(c), "current_ma": float(held.current_ma),
                       "joint_reading": float(held.joint_reading), "force_n": force})
        if progress:
            progress(i + 1, len(currents_ma), f"{held.current_ma:.0f} mA -> {force:.2f} N")
    x = np.array([p["threshold_ma"] for p in points])
    y = np.array([p["force_n"] for p in points])
    fit = fit_monotone(x, y)
    readback = fit_monotone(np.array([p["current_ma"] for p in points]), y)
    if not fit.increasing:
        raise CalibrationError("the load-cell force falls as the current rises: check the load cell's wiring/sign")
    stop = fit.inverse(f_max_n)
    if not math.isfinite(stop):
        lo, hi = fit.domain
        raise CalibrationError(f"F_MAX = {f_max_n:g} N lies outside the calibrated forces "
                               f"({float(fit(lo)):.2f}-{float(fit(hi)):.2f} N over {lo:.0f}-{hi:.0f} mA): "
                               "extend the current thresholds")
    res = (y - fit(x)).tolist()
    return Calibration("gripper_force", gripper_name, _now(), source, points, fit, res,
                       {"f_max_n": float(f_max_n), "stop_current_ma": float(stop), "fit_x": "threshold_ma",
                        "readback_fit": readback.to_dict(), "stop_rule": dict(STOP_RULE)})


def prompt_number(prompt: Callable[[str], str], question: str, unit: str) -> float:
    """Ask the operator for a non-negative number until one is given (the interactive bench
    path); an empty answer or 'q' aborts the calibration."""
    ask = f"{question} [{unit}]: "
    while True:
        text = prompt(ask).strip()
        if text.lower() in ("", "q", "quit"):
            raise CalibrationError("calibration aborted by the operator (nothing written)")
        try:
            v = float(text)
        except ValueError:
            v = math.nan
        if math.isfinite(v) and v >= 0:
            return v
        ask = f"{text!r} is not a non-negative number. {question} [{unit}]: "

"""The measurement model: what a bench reads when the FEM cube is squeezed (issue 11).

    depth_meas = depth_FEM(θ; E, at the applied force F) + δ₀ + c·F

- E (MPa): fitted, not assumed. With ν fixed the FEM force at a given squeeze is ∝ E, so
  the FEM depth at force F for modulus E is the E0-curve read at F·E0/E (``sim.response``).
- δ₀ (mm): a depth that is the same on every cube — servo yield, finger bending, the
  joint-to-gap mapping, the first-contact error (the paper computes depth from joint states).
- c (mm/N): a series compliance, identifiable only when the data hold several forces.
- sealed air: on or off, chosen by the data (BIC over the variants), since the cast cubes'
  cavities may or may not be sealed.

The fit is a robust (Huber) least squares on relative residuals r = (pred − meas)/meas, the
same loss as stage 2; a jaw the model cannot explain is down-weighted and reported, never
dropped by a rule. Intervals are from the Jacobian at the solution (Huber-weighted Gauss–
Newton covariance, residual variance from the fit). This module is pure numpy/scipy: the FEM
responses come in through the ``Response`` protocol (``sim.response.ResponseCurve`` meets it).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from ..core import atomic
from ..core.calibration_file import E_RANGE, check_calibration
from ..core.errors import InputError
from ..core.outputs import finite_json
from ..core.robust_fit import bic, huber_weights
from ..core.ties import bic_key

CALIBRATION_FORMAT = "cavitylab-calibration"
CALIBRATION_VERSION = 1
HUBER_SCALE = 0.15  # relative depth error where the loss turns linear (method.md §5's δ_e)
#: [choice] floor of the relative residual scale behind the intervals: the noise of a median
#: of ten readings (≈ 0.08 mm / √10 on 1.3 mm, method.md §9). Without it a model that fits
#: two samples exactly (two parameters, two distinct depths) would claim zero-width intervals.
NOISE_FLOOR = 0.025
E_BOUNDS_MPA = (E_RANGE.lo, E_RANGE.hi)  # the fit's search range: the file's physical range
Z95 = 1.959964


class Response(Protocol):
    """FEM depths of one grasp at a jaw force, for a modulus E."""

    def depths_at(self, force_n, e_mpa: float):
        """(depth₊, depth₋, extrapolated) in mm."""
        ...


@dataclass(frozen=True)
class MeasurementModel:
    """Calibrated bench: E, offset δ₀, series compliance c, sealed air on/off."""

    e_mpa: float = 0.25
    offset_mm: float = 0.0
    compliance_mm_per_n: float = 0.0
    sealed_air: bool = False
    calibrated: bool = False  # False: nominal values, nothing fitted
    #: relative spread of readings about the model (the calibration's residual scale): the
    #: noise the estimates' intervals assume at least. 0.10 when uncalibrated [choice]
    rel_sigma: float = 0.10
    #: the model's own error (FEM vs bench) as the calibration measured it on held-out samples
    #: of known cavity (``validate``), what an in-sample fit cannot see; 0: not measured.
    #: ``sample_rel_error``: common to all jaws of a sample (a relative scale of its readings:
    #: on G20 the held-out cubes read 2-23 % off, each cube nearly uniformly, as a casting's
    #: own modulus would make them); ``model_rel_error``: independent per jaw, beyond rel_sigma
    sample_rel_error: float = 0.0
    model_rel_error: float = 0.0

    def jaw_rel_sigma(self, surrogate_rel_error: float = 0.0) -> float:
        """Relative std of one reading about the model's prediction, the part independent
        from jaw to jaw: repetition noise, per-jaw model error and (when the prediction comes
        from the surrogate table) its interpolation error, as independent variances."""
        return math.sqrt(self.rel_sigma**2 + self.model_rel_error**2 + surrogate_rel_error**2)

    def measured_depth(self, fem_depth_mm, force_n):
        """What the bench reads for an FEM depth at force ``force_n``."""
        return np.asarray(fem_depth_mm) + self.offset_mm + self.compliance_mm_per_n * np.asarray(force_n)

    def fem_depth(self, measured_depth_mm, force_n):
        """The inverse: the FEM-side depth that a reading stands for."""
        return np.asarray(measured_depth_mm) - self.offset_mm - self.compliance_mm_per_n * np.asarray(force_n)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "MeasurementModel":
        keys = {"e_mpa", "offset_mm", "compliance_mm_per_n", "sealed_air", "calibrated", "rel_sigma",
                "sample_rel_error", "model_rel_error"}
        unknown = set(d) - keys
        if unknown:
            raise ValueError(f"unknown measurement-model keys {sorted(unknown)}")
        return cls(**d)


NOMINAL = MeasurementModel()


@dataclass(frozen=True)
class CalibrationJaw:
    """One measured jaw of a sample of known cavity, and the FEM response of its grasp."""

    sample: str
    gripper: str
    location: str  # e.g. '+X:center'
    force_n: float
    depth_mm: float
    response: Response  # of the whole grasp (both jaws)
    sign: int  # +1: the response's depth₊, −1: depth₋
    air_response: Response | None = None  # the same grasp with sealed air (None: no cavity)

    def fem_depth(self, e_mpa: float, sealed_air: bool) -> tuple[float, bool]:
        r = self.air_response if (sealed_air and self.air_response is not None) else self.response
        dp, dm, flag = r.depths_at(self.force_n, e_mpa)
        return float(dp if self.sign > 0 else dm), bool(np.any(flag))


#: the model variants of the validation protocol: (sealed air, offset fitted)
VARIANTS = {"plain": (False, False), "+air": (True, False), "+offset": (False, True), "+both": (True, True)}


@dataclass
class CalibrationFit:
    """One fitted variant: the model, intervals, per-jaw residuals and the selection figures."""

    variant: str
    model: MeasurementModel
    free: list[str]  # names of the fitted parameters
    estimate: dict[str, float]
    interval95: dict[str, tuple[float, float]]
    std: dict[str, float]
    residuals: list[dict]  # per jaw: sample, location, measured, predicted, rel_error, huber_weight
    rms_rel: float
    robust_cost: float
    bic: float
    n: int
    success: bool = True
    message: str = ""

    def summary(self) -> dict:
        return {"variant": self.variant, "model": self.model.to_dict(), "free": self.free,
                "estimate": self.estimate, "interval95": {k: list(v) for k, v in self.interval95.items()},
                "std": self.std, "rms_rel": self.rms_rel, "robust_cost": self.robust_cost, "bic": self.bic,
                "n": self.n, "success": self.success, "message": self.message, "residuals": self.residuals}


def predict(jaws: list[CalibrationJaw], model: MeasurementModel) -> tuple[np.ndarray, np.ndarray]:
    """Predicted readings (mm) and extrapolation flags of ``jaws`` under ``model``."""
    out, flags = [], []
    for j in jaws:
        d, flag = j.fem_depth(model.e_mpa, model.sealed_air)
        out.append(float(model.measured_depth(d, j.force_n)))
        flags.append(flag)
    return np.array(out), np.array(flags)


def _model_from(x: np.ndarray, free: list[str], base: MeasurementModel, rel_sigma: float | None = None) -> MeasurementModel:
    vals = dict(zip(free, x))
    return MeasurementModel(
        e_mpa=float(math.exp(vals["log_e"])) if "log_e" in vals else base.e_mpa,
        offset_mm=float(vals.get("offset_mm", base.offset_mm)),
        compliance_mm_per_n=float(vals.get("compliance_mm_per_n", base.compliance_mm_per_n)),
        sealed_air=base.sealed_air, calibrated=True,
        rel_sigma=base.rel_sigma if rel_sigma is None else float(rel_sigma))


def several_forces(jaws: list[CalibrationJaw]) -> bool:
    """True when some jaw location was read at two or more forces (c is identifiable)."""
    seen: dict[tuple, set] = {}
    for j in jaws:
        seen.setdefault((j.sample, j.gripper, j.location), set()).add(round(j.force_n, 6))
    return any(len(v) > 1 for v in seen.values())


def fit_variant(jaws: list[CalibrationJaw], variant: str = "+offset", huber_scale: float = HUBER_SCALE,
                e_start_mpa: float = 0.5) -> CalibrationFit:
    """Robust fit of one variant (``VARIANTS``) to ``jaws``; c is fitted when the data hold
    several forces per location."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}: one of {', '.join(VARIANTS)}")
    if not jaws:
        raise ValueError("no calibration jaws")
    air, with_offset = VARIANTS[variant]
    if air and not any(j.air_response is not None for j in jaws):
        raise ValueError("variant +air needs sealed-air responses for the cavity samples")
    free = ["log_e"] + (["offset_mm"] if with_offset else []) + (["compliance_mm_per_n"] if several_forces(jaws) else [])
    base = MeasurementModel(sealed_air=air)
    meas = np.array([j.depth_mm for j in jaws])

    def resid(x):
        pred, _ = predict(jaws, _model_from(x, free, base))
        return (pred - meas) / meas

    x0 = np.array([math.log(e_start_mpa)] + [0.0] * (len(free) - 1))
    lo = np.array([math.log(E_BOUNDS_MPA[0])] + [-np.inf] * (len(free) - 1))
    hi = np.array([math.log(E_BOUNDS_MPA[1])] + [np.inf] * (len(free) - 1))
    from scipy.optimize import least_squares  # lazy: 0.5 s of imports; only a calibration fits

    sol = least_squares(resid, x0, bounds=(lo, hi), loss="huber", f_scale=huber_scale, diff_step=1e-4)
    r = resid(sol.x)
    w = huber_weights(r, huber_scale)
    est, std, ci = _intervals(sol, r, w, free)
    # the residual scale the estimates will assume: Huber-weighted, per degree of freedom
    sigma = math.sqrt(float(np.sum(w * r**2)) / max(len(jaws) - len(free), 1))
    model = _model_from(sol.x, free, base, rel_sigma=max(sigma, NOISE_FLOOR))
    pred, flags = predict(jaws, model)
    rows = [{"sample": j.sample, "gripper": j.gripper, "location": j.location, "force_n": j.force_n,
             "measured_mm": float(m), "predicted_mm": float(p), "rel_error": float(e), "huber_weight": float(h),
             "extrapolated": bool(f)} for j, m, p, e, h, f in zip(jaws, meas, pred, r, w, flags)]
    n = len(jaws)
    rss = float(np.sum(r**2))
    criterion = bic(rss, n, len(free), NOISE_FLOOR)  # floored at the noise: the log(0) guard
    return CalibrationFit(variant, model, free, est, ci, std, rows, float(np.sqrt(np.mean(r**2))), float(sol.cost),
                          criterion, n, bool(sol.success), str(sol.message))


def _intervals(sol, r, w, free):
    """Estimates, standard deviations and 95 % intervals (E back-transformed from log E)."""
    J = sol.jac
    n, p = J.shape
    dof = max(n - p, 1)
    s2 = max(float(np.sum(w * r**2) / dof), NOISE_FLOOR**2)
    try:
        cov = s2 * np.linalg.inv(J.T @ (w[:, None] * J))
    except np.linalg.LinAlgError:
        cov = np.full((p, p), np.nan)
    est, std, ci = {}, {}, {}
    for k, name in enumerate(free):
        sd = float(math.sqrt(cov[k, k])) if cov[k, k] >= 0 else math.nan
        x = float(sol.x[k])
        if name == "log_e":  # an unidentified log E (sd huge or NaN) gives an unbounded interval, not an overflow
            est["e_mpa"] = math.exp(x)
            std["e_mpa"] = math.exp(x) * sd
            ci["e_mpa"] = (_exp(x - Z95 * sd), _exp(x + Z95 * sd))
        else:
            est[name], std[name], ci[name] = x, sd, (x - Z95 * sd, x + Z95 * sd)
    return est, std, ci


def _exp(v: float) -> float:
    """exp without OverflowError: inf beyond the float range (NaN stays NaN)."""
    return math.inf if v > 700 else math.exp(v)


def validate(jaws: list[CalibrationJaw], model: MeasurementModel) -> dict:
    """The calibrated model against jaws it was not fitted to (held-out samples of known
    cavity): per-jaw residuals, their RMS, and the model error split into a part common to
    a sample's jaws and a part independent per jaw.

    Common: the RMS over samples of each sample's median relative residual. Per jaw: the
    robust spread (1.4826 · MAD) of the residuals about their sample's median, less the
    in-sample scale ``rel_sigma`` (in quadrature). Medians, so a jaw that fits no model (the
    G20 pyramid's ±Y pair) neither sets a sample's scale nor inflates every jaw's spread; it
    stays in the rows and the RMS."""
    if not jaws:
        raise ValueError("no held-out jaws to validate on")
    pred, flags = predict(jaws, model)
    meas = np.array([j.depth_mm for j in jaws])
    r = (pred - meas) / meas
    samples = list(dict.fromkeys(j.sample for j in jaws))
    med = {s: float(np.median([e for j, e in zip(jaws, r) if j.sample == s])) for s in samples}
    dev = np.array([e - med[j.sample] for j, e in zip(jaws, r)])
    spread = 1.4826 * float(np.median(np.abs(dev)))
    rows = [{"sample": j.sample, "location": j.location, "measured_mm": float(m), "predicted_mm": float(p),
             "rel_error": float(e), "extrapolated": bool(f)} for j, m, p, e, f in zip(jaws, meas, pred, r, flags)]
    return {"samples": samples, "n": len(jaws), "rms_rel": float(np.sqrt(np.mean(r**2))),
            "sample_median_rel": med, "jaw_spread_rel": spread,
            "sample_rel_error": float(np.sqrt(np.mean(np.square(list(med.values()))))),
            "model_rel_error": math.sqrt(max(spread**2 - model.rel_sigma**2, 0.0)), "residuals": rows}


def fit_all(jaws: list[CalibrationJaw], variants=None, huber_scale: float = HUBER_SCALE) -> dict[str, CalibrationFit]:
    """Every variant that the data allow (no sealed-air responses: the air variants are skipped)."""
    has_air = any(j.air_response is not None for j in jaws)
    names = [v for v in (variants or VARIANTS) if has_air or not VARIANTS[v][0]]
    return {v: fit_variant(jaws, v, huber_scale) for v in names}


def select_variant(fits: dict[str, CalibrationFit], without_air: bool = False) -> CalibrationFit:
    """The variant with the lowest BIC: sealed air and δ₀ are on when the data pay for them.
    On a tie (e.g. two calibration cubes that +offset and +both both fit exactly) the simpler
    model wins: fewer parameters, then no sealed air. ``without_air``: among the variants
    without sealed air only (what the surrogate and stage-1 tables model)."""
    pool = [f for f in fits.values() if not (without_air and f.model.sealed_air)]
    if not pool:
        raise ValueError("no calibration variant without sealed air was fitted")
    return min(pool, key=lambda f: (*bic_key(f.bic, len(f.free)), f.model.sealed_air))  # labcore.core.ties


# -- the calibration file -------------------------------------------------------------------
@dataclass
class Calibration:
    """What ``calibrate model`` writes: one model per gripper, with how it was obtained."""

    models: dict[str, MeasurementModel]  # gripper -> model
    fits: dict[str, dict] = field(default_factory=dict)  # gripper -> {variant: summary}
    selected: dict[str, str] = field(default_factory=dict)  # gripper -> variant
    samples: list[str] = field(default_factory=list)
    engine: str = ""  # FEM engine digest the responses came from
    mesh: dict = field(default_factory=dict)
    source: str = ""
    #: gripper -> (variant, model): the best variant without sealed air, kept when the one
    #: selected seals air, for the forward models that have no air (``model_without_air``)
    air_free: dict[str, tuple[str, MeasurementModel]] = field(default_factory=dict)
    #: what the run that fitted it must say (cavities taken from sample names); not in the file,
    #: whose ``source`` keeps the same sentence
    notes: list[str] = field(default_factory=list, compare=False)

    def model_for(self, gripper: str) -> MeasurementModel:
        if gripper not in self.models:
            raise KeyError(f"the calibration has no model for gripper {gripper} (it has {', '.join(self.models)}); "
                           f"run `python -m labcore calibrate model DATA` on readings taken with {gripper}")
        return self.models[gripper]

    def model_without_air(self, gripper: str) -> tuple[MeasurementModel, str | None]:
        """The gripper's model for a forward model without sealed air (the surrogate table,
        the stage-1 table): the selected one, or, when that seals air, the best variant
        without it, with a note that says so. Read through the selected sealed-air model,
        an air-free table would be read with an E and δ₀ fitted to other FEM depths."""
        model = self.model_for(gripper)
        if not model.sealed_air:
            return model, None
        if gripper not in self.air_free:
            raise InputError(f"the calibration's {gripper} model ({self.selected.get(gripper, 'selected')}) seals air "
                             "in the cavity, which the surrogate and stage-1 tables do not model, and the file holds "
                             "no variant without air: recalibrate with `python -m labcore calibrate model DATA --no-air`")
        variant, alt = self.air_free[gripper]
        return alt, (f"{gripper}: the calibration selected {self.selected.get(gripper, 'a variant')} (air sealed in the "
                     f"cavity), which the surrogate and stage-1 tables do not model; this uses its best variant "
                     "without air, "
                     f"{variant}: E = {alt.e_mpa:.3f} MPa, δ₀ = {alt.offset_mm:.3f} mm")

    def to_dict(self) -> dict:
        return {"format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION, "engine": self.engine,
                "mesh": self.mesh, "source": self.source, "samples": self.samples,
                "models": {g: m.to_dict() for g, m in self.models.items()}, "selected": self.selected,
                "air_free": {g: {"variant": v, "model": m.to_dict()} for g, (v, m) in self.air_free.items()},
                "fits": finite_json(self.fits)}

    @classmethod
    def from_dict(cls, d: dict, where: str = "calibration") -> "Calibration":
        """The calibration of the file's object ``d``, every value checked first
        (``labcore.core.calibration_file``): bad input names the key and its range."""
        check_calibration(d, where, CALIBRATION_FORMAT, CALIBRATION_VERSION, VARIANTS)
        models = {g: MeasurementModel.from_dict(m) for g, m in d["models"].items()}
        air_free = {g: (str(a["variant"]), MeasurementModel.from_dict(a["model"]))
                    for g, a in d.get("air_free", {}).items()}
        return cls(models, d.get("fits", {}), d.get("selected", {}), list(d.get("samples", [])),
                   d.get("engine", ""), d.get("mesh", {}), d.get("source", ""), air_free)

    def save(self, path: str | os.PathLike) -> None:
        """Durably and atomically (labcore.core.atomic: a temporary file renamed over ``path``): an
        interrupted write leaves the old file or the new one."""
        atomic.write_text(path, json.dumps(self.to_dict(), indent=1, allow_nan=False))


def load_calibration(path: str | os.PathLike) -> Calibration:
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"calibration file {p} not found") from None
    except IsADirectoryError:
        raise InputError(f"--calibration {p}: is a folder, not a calibration file") from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{p}: not a cavitylab calibration file (not UTF-8 text: {exc.reason})") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{p}: not valid JSON ({exc})") from exc
    return Calibration.from_dict(d, str(p))

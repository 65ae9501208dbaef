"""Fitting the families (batched or scipy), BIC selection and the pyramid's orientation tie."""

from __future__ import annotations

import math

import numpy as np

from ...core.cavities import Cavity, NoCavity
from ...core.locations import Gripper
from ...core.robust_fit import bic, huber_weights, lm_batch
from ...core.ties import bic_key, orientation_rank
from ...core.weighing import rules_out_none
from .problem import _bounds, _FitProblem, _starts, _templates, volume_sigma
from .settings import EstimationResult, EstimationSettings, FamilyFit, Observation, mass_volume

#: robust costs of two starts this close are a tie: the first start's fit stays (_fit_group)
COST_TIE_RTOL = 1e-12


#: families whose stage-2 distance model computes a row of a batch differently depending on
#: what else the batch holds: the ellipsoid's Newton iteration runs until every point of the
#: batch has converged, so its last digits depend on the batch. ``estimate_many`` fits their
#: samples one by one. (Named here, not on the classes: labcore.core.cavities is part of the FEM
#: engine's digest, sim.cache.RECORD_MODULES, and a change there invalidates the grasp cache.)
ROW_DEPENDENT_FAMILIES = frozenset({"ellipsoid"})


# -- fitting a family ------------------------------------------------------------------------
def _fit_result(problem: _FitProblem, x: np.ndarray, history: list[float], obs, res, at_x=None,
                base: _FitProblem | None = None) -> FamilyFit:
    """The fit of ``problem``'s template at ``x``. ``at_x``: (residuals, prediction) at x when
    the caller evaluated them already (``_fit_group``: one batched call for many samples);
    ``base``: the sample's own problem when ``problem`` spans several (``for_samples``)."""
    settings = problem.settings
    base = problem if base is None else base
    cavity = problem.cavity(x)
    # the fast model (agrees with the Cavity class to 1e-12) instead of Cavity.sdf: cheaper
    if at_x is None:
        r, _ = problem.evaluate_batch(x[None])
        pred = problem.predict_batch(x[None])[0][0]
    else:
        r, pred = at_x
    r_ratio = base.rho - pred
    r_vol = base.volume_residual(cavity)
    rss = float(r_ratio @ r_ratio + r_vol @ r_vol)
    n = len(obs) + len(r_vol)
    q = len(x)
    penalty = cavity.penalty(settings.beta, settings.w_min)
    phi = huber_weights(math.sqrt(settings.omega_point) * r_ratio, settings.delta_e)
    return FamilyFit(
        family=cavity.family, cavity=cavity, psi=float(x[-1]), energy=float(r[0] @ r[0]),
        energy_history=history, rss=rss, bic=bic(rss, n, q, settings.ratio_noise, penalty), n=n, q=q,
        penalty=penalty,
        huber_weights={o.location.name: float(w) for o, w in zip(obs, phi)},
        predicted={o.location.name: float(p) for o, p in zip(obs, pred)},
        volume_mm3=cavity.volume(), success=bool(res.success), message=str(res.message),
    )


def _initial_points(problem: _FitProblem, template: Cavity, variant: int = 0) -> np.ndarray:
    """The starts of ``template`` (variant ``variant`` of ``problem``, which may be stacked)
    as rows [θ₀, ψ₀]; ψ₀ matches the largest ratio excess with the starting geometry."""
    theta0 = np.array(_starts(template))
    X = np.column_stack([theta0, np.ones(len(theta0))])
    excess = problem.predict_batch(X, np.full(len(X), variant))[0] - 1.0
    X[:, -1] = np.maximum(0.0, float(np.max(problem.rho - 1.0)) / np.maximum(excess.max(axis=1), 1e-6))
    return X


def _fit_scipy(problem: _FitProblem, obs, settings) -> FamilyFit:
    """The reference path: scipy's least_squares (TRF, loss="huber") from each start in turn."""
    from scipy.optimize import least_squares  # lazy: 0.5 s of imports the default batched path never uses

    template = problem.template
    lo, hi = _bounds(template)
    best = None
    for x0 in _initial_points(problem, template):
        history: list[float] = [problem.energy(x0)]
        res = least_squares(
            problem.residuals, np.clip(x0, lo, hi), jac=problem.jacobian, bounds=(lo, hi), loss="huber",
            f_scale=settings.delta_e, max_nfev=settings.max_nfev, x_scale="jac",
            callback=lambda intermediate_result: history.append(problem.energy(intermediate_result.x)),
        )
        if best is None or res.cost < best[0].cost:
            best = (res, history)
    res, history = best
    return _fit_result(problem, res.x, history, obs, res)


def _fit_families(families: list[str], base: _FitProblem, obs, settings) -> list[list[FamilyFit]]:
    """One fit per variant (``_templates``) of each of ``families``, with the solver of
    ``settings.solver``: the batched one is ``_fit_group`` on this one sample."""
    if settings.solver == "scipy":
        return [[_fit_scipy(base.for_template(t), obs, settings) for t in _templates(f)] for f in families]
    if settings.solver == "batched":
        fits, _ = _fit_group([(obs, settings, base.target_volume, base)], settings, families)[0]
        return [fits[f] for f in families]
    raise ValueError(f"unknown solver {settings.solver!r}: use 'batched' or 'scipy'")


def _fit_none(obs, gripper, settings, target_volume, base: _FitProblem | None = None, at_x=None) -> FamilyFit:
    """The homogeneous hypothesis has nothing to fit: ρ̂ = 1 (x holds only an unused ψ).
    ``at_x``: its residuals and prediction, when evaluated already (``_fit_result``)."""
    problem = base if base is not None else _FitProblem(NoCavity(), obs, gripper, settings, target_volume)
    fit = _fit_result(problem, np.zeros(1), [], obs, _Converged(), at_x)
    fit.q = 0
    fit.bic = bic(fit.rss, fit.n, 0, settings.ratio_noise)
    fit.energy_history = [fit.energy]
    return fit


class _Converged:
    success, message = True, "nothing to fit"


def estimate(obs: list[Observation], gripper: Gripper, settings: EstimationSettings | None = None,
             mass_g: float | None = None) -> EstimationResult:
    """Fit every family of ``settings.families`` and select by BIC (method.md §5)."""
    return estimate_many([(obs, gripper, settings, mass_g)])[0]


def estimate_many(cases) -> list[EstimationResult]:
    """``estimate`` for each (obs, gripper, settings, mass_g) of ``cases``, in their order.
    Samples measured at the same jaws with the same settings and alike in having a mass or
    not are fitted in one batch of the robust solver (``_fit_group``): at six jaws a sample
    costs numpy's per-call overhead more than arithmetic, and a batch pays it once per
    iteration. Each sample's fit is the one ``estimate`` alone gives (rows are independent)."""
    prepared = []  # (obs, settings, target, base) per case
    groups: dict[tuple, list[int]] = {}
    for k, (obs, gripper, settings, mass_g) in enumerate(cases):
        settings = settings or EstimationSettings()
        target = mass_volume(mass_g, settings.density_g_mm3) if (mass_g is not None and settings.use_mass) else None
        base = _FitProblem(NoCavity(), obs, gripper, settings, target)  # the observation arrays, once
        prepared.append((obs, settings, target, base))
        key = (gripper, tuple(o.location for o in obs), settings, target is None)
        together = settings.solver == "batched" and not ROW_DEPENDENT_FAMILIES.intersection(settings.families)
        groups.setdefault(key if together else ("alone", k), []).append(k)
    fitted_all: list = [None] * len(cases)
    for members in groups.values():
        settings = prepared[members[0]][1]
        if settings.solver != "batched":  # scipy per start (or the error for an unknown solver)
            obs, _, _, base = prepared[members[0]]
            fitted = [f for f in settings.families if f != "none"]
            variants = _fit_families(fitted, base, obs, settings)
            fitted_all[members[0]] = (dict(zip(fitted, variants)), _fit_none(obs, None, settings, None, base))
            continue
        for k, out in zip(members, _fit_group([prepared[k] for k in members], settings)):
            fitted_all[k] = out
    results = []
    for (obs, settings, target, _), (all_variants, none_fit) in zip(prepared, fitted_all):
        fits: dict[str, FamilyFit] = {}
        pyramid_fits: dict[str, FamilyFit] = {}
        for family in settings.families:
            if family == "none":
                fits[family] = none_fit
                continue
            variants = all_variants[family]
            if family == "pyramid":
                pyramid_fits = {v.cavity.orientation: v for v in variants}
                fits[family], tie = _orientation(variants, obs, settings)
            else:
                fits[family] = min(variants, key=lambda f: bic_key(f.bic))
        ruled_out = target is not None and rules_out_none(target, volume_sigma(target, settings))
        results.append(EstimationResult(obs, fits, pyramid_fits, target,
                                        orientation_tie=tie if "pyramid" in fits else [], none_ruled_out=ruled_out))
    return results


def _fit_group(members, settings, families: list[str] | None = None
               ) -> list[tuple[dict[str, list[FamilyFit]], FamilyFit]]:
    """(family -> its variants' fits, the 'none' fit) of every sample of ``members``
    ((obs, settings, target, base) alike in jaws, settings and mass presence), with one
    batched solver call for all their families (``families``, default those of ``settings``
    but 'none'), variants and starts.

    The rows of different families have different parameter counts and residual counts, so
    each row is padded to the largest: pad parameters are fixed (lo = hi = 0) and pad
    residuals are 0, which changes neither the cost nor the steps. One loop for every family
    and sample pays the solver's per-iteration overhead once, which is most of the time at
    six locations."""
    bases = [m[3] for m in members]
    first = bases[0]
    fitted = [f for f in settings.families if f != "none"] if families is None else list(families)
    blocks = []  # (problems, stacked over samples, first row, rows per sample, parameter count, residual count)
    starts, variant, sample, lo_rows, hi_rows = [], [], [], [], []
    S = len(members)
    for family in fitted:
        problems = [first.for_template(t) for t in _templates(family)]
        stacked = (_FitProblem.stack(problems) if len(problems) > 1 else problems[0]).for_samples(bases)
        # the starting geometry's prediction is the sample's only through ψ₀ (_initial_points)
        theta0 = [np.column_stack([np.array(_starts(p.template)), np.ones(len(_starts(p.template)))]) for p in problems]
        excess = [stacked.predict_batch(X, np.full(len(X), k))[0] - 1.0 for k, X in enumerate(theta0)]
        lo, hi = _bounds(problems[0].template)
        per_sample = sum(len(x) for x in theta0)
        n_res = stacked.evaluate_batch(theta0[0][:1], np.zeros(1, int), np.zeros(1, int))[0].shape[1]
        blocks.append((problems, stacked, sum(len(x) for x in starts), per_sample, len(lo), n_res))
        for s, base in enumerate(bases):
            for k, (X0, ex) in enumerate(zip(theta0, excess)):
                X = X0.copy()
                X[:, -1] = np.maximum(0.0, float(np.max(base.rho - 1.0)) / np.maximum(ex.max(axis=1), 1e-6))
                starts.append(X)
                variant.append(np.full(len(X), k))
                sample.append(np.full(len(X), s))
        lo_rows.append(np.tile(lo, (S * per_sample, 1)))
        hi_rows.append(np.tile(hi, (S * per_sample, 1)))
    P = max(b[4] for b in blocks)
    M = max(b[5] for b in blocks)

    def pad(arrays):  # stacked, zero-padded to P columns (one np.pad per sample's block was slow)
        out, row = np.zeros((sum(len(a) for a in arrays), P)), 0
        for a in arrays:
            out[row:row + len(a), :a.shape[1]] = a
            row += len(a)
        return out

    x0, lo, hi = pad(starts), pad(lo_rows), pad(hi_rows)
    variant, sample = np.concatenate(variant), np.concatenate(sample)
    family_of_row = np.concatenate([np.full(S * b[3], f) for f, b in enumerate(blocks)])

    def evaluate(X, rows):
        r, J = np.zeros((len(rows), M)), np.zeros((len(rows), M, P))
        fam = family_of_row[rows]
        for f, (_, stacked, _, _, n_params, n_res) in enumerate(blocks):
            sel = np.flatnonzero(fam == f)
            if len(sel):
                r[sel, :n_res], J[sel, :n_res, :n_params] = stacked.evaluate_batch(
                    X[sel, :n_params], variant[rows[sel]], sample[rows[sel]])
        return r, J

    # the default rule: least_squares' method, so the fits end where the scipy path's do
    results = lm_batch(evaluate, x0, lo, hi, settings.delta_e, settings.max_nfev, record_history=True).rows()
    out = [({}, None) for _ in members]
    for family, (problems, stacked, first_row, per_sample, n_params, _) in zip(fitted, blocks):
        chosen = []  # (sample, variant, result): each sample's variant's start of lowest robust cost
        for s in range(S):
            rows = range(first_row + s * per_sample, first_row + (s + 1) * per_sample)
            for k in range(len(problems)):
                best = None
                for row in rows:
                    res = results[row]
                    # A later start replaces an earlier one only if it is lower by more than
                    # rounding: where the minimisers form a valley of equal cost (Huber's linear
                    # arms can make one), the first start's stays, as with the scipy path's "<".
                    if variant[row] == k and (best is None or res.cost < best.cost - COST_TIE_RTOL * abs(best.cost)):
                        best = res
                best.x = best.x[:n_params]
                chosen.append((s, k, best))
        X = np.array([c[2].x for c in chosen])
        v, smp = np.array([c[1] for c in chosen]), np.array([c[0] for c in chosen])
        r, _ = stacked.evaluate_batch(X, v, smp)
        pred = stacked.predict_batch(X, v)[0]
        for i, (s, k, best) in enumerate(chosen):
            obs = members[s][0]
            fit = _fit_result(problems[k], best.x, best.history, obs, best, (r[i:i + 1], pred[i]), bases[s])
            out[s][0].setdefault(family, []).append(fit)
    none = first.for_samples(bases)
    X = np.zeros((S, 1))
    r, _ = none.evaluate_batch(X, np.zeros(S, int), np.arange(S))
    pred = none.predict_batch(X)[0]
    return [(fits, _fit_none(m[0], None, settings, m[2], m[3], (r[s:s + 1], pred[s])))
            for s, (m, (fits, _)) in enumerate(zip(members, out))]


def _orientation(variants: list[FamilyFit], obs: list[Observation], settings: EstimationSettings):
    """The pyramid orientation of lowest BIC and the orientations tied with it (within
    ``settings.orientation_tie_bic``), best first; the tie is reported, not broken, unless
    ``settings.orientation_rule`` asks for the softer-jaw rule."""
    if settings.orientation_rule:
        return _break_orientation_tie(variants, obs, settings.orientation_tie_bic)
    ranked = sorted(variants, key=_orientation_key)  # labcore.core.ties: the stated rule on equal BICs
    tied = [v.cavity.orientation for v in ranked if v.bic - ranked[0].bic <= settings.orientation_tie_bic]
    return ranked[0], tied if len(tied) > 1 else []


def _orientation_key(fit: FamilyFit) -> tuple[float, int]:
    return bic_key(fit.bic, orientation_rank(fit.cavity.orientation))


def _break_orientation_tie(variants: list[FamilyFit], obs: list[Observation], margin: float):
    """Choose among pyramid orientations whose BIC ties within ``margin``.

    With λ_b = 3 mm the influence model sees only the distance to the nearest cavity point,
    so a flat base and a pointed apex at the same wall thickness predict the same softening,
    and ±A fits of the same data tie. Physically a flat wall under a jaw yields far more than
    the tip of a pyramid (the measured M_pyramid: 5 mm over the base gives ratio 1.32, 5 mm
    over the apex 0.82), so among tied orientations we put the base toward the softer jaw:
    the apex points to the face with the smaller ratio along the pyramid's axis. Ties that
    rule cannot settle keep the BIC order. The tie is reported, never hidden.
    """
    best = min(variants, key=_orientation_key)
    tied = [v for v in variants if v.bic - best.bic <= margin]
    if len(tied) == 1:
        return best, []
    rho = {(o.location.axis, o.location.sign): [] for o in obs}
    for o in obs:
        rho[(o.location.axis, o.location.sign)].append(o.ratio)

    def apex_side_softness(fit: FamilyFit) -> float:
        p = fit.cavity
        apex, base = rho.get((p.axis, p.sign), [np.nan]), rho.get((p.axis, -p.sign), [np.nan])
        return float(np.mean(apex) - np.mean(base))  # < 0: apex toward the stiffer face

    ranked = sorted(tied, key=lambda f: (np.nan_to_num(apex_side_softness(f), nan=0.0), *_orientation_key(f)))
    return ranked[0], [v.cavity.orientation for v in tied]

"""Robust fitting, once for every fit of the project: the Huber loss (ρ, its IRLS weights, the
cost as least_squares reports it), the BIC and its weights, a forward-difference Jacobian of a
batched residual function, and one batched Levenberg–Marquardt solver on the Huber cost with
box bounds.

Its users: the influence model's stage 2 (``labcore.stages.estimation``: analytic Jacobian, the
least_squares-like rule ``LMRule()``), the physics model's stage 2 and 3
(``labcore.stages.physics_estimation``, ``labcore.stages.physics_correction``: surrogate residuals,
forward differences, its own rule ``physics_estimation.SURROGATE_LM``) and the
measurement-model calibration (``labcore.stages.measurement_model``: Huber weights and BIC around
scipy's least_squares). Tie rules between BICs are ``labcore.core.ties``'.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


# -- the Huber loss ---------------------------------------------------------------------------
def huber_rho(r, delta: float) -> np.ndarray:
    """ρ(r) per element: ½ r² for |r| ≤ δ, δ(|r| − ½δ) beyond."""
    a = np.abs(r)
    return np.where(a <= delta, 0.5 * r**2, delta * (a - 0.5 * delta))


def huber_weights(r, delta: float) -> np.ndarray:
    """The IRLS weights φ = ρ'(r)/r = min(1, δ/|r|) per element (NaN stays NaN)."""
    a = np.abs(r)
    return np.where(a <= delta, 1.0, delta / np.maximum(a, 1e-300))


def huber_cost(r, delta: float) -> np.ndarray:
    """Σρ over the last axis in scipy least_squares' own arithmetic, ½ δ² Σ ρ_s((r/δ)²) with
    ρ_s(z) = z (z ≤ 1), 2√z − 1 otherwise: the same sum as ``huber_rho(r, δ).sum(-1)`` up to
    rounding, kept in this form for the fits that compare their costs with least_squares'
    (the influence model's, whose pinned results were computed with it)."""
    a = np.abs(r) / delta
    return 0.5 * delta**2 * np.where(a <= 1.0, a * a, 2.0 * a - 1.0).sum(axis=-1)


def gaussian_under_huber(g, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """A residual g that must stay Gaussian inside a Huber fit (the weighed mass: a stated
    uncertainty, not an outlier to down-weight), as the row m(g) whose Huber loss is ½g²:
    m = g for |g| ≤ δ, sign(g)·(g²/(2δ) + δ/2) beyond, and dm/dg = max(1, |g|/δ). The
    change of variable keeps every solver and loss of this module unchanged (one δ for all
    rows) while ρ_δ(m(g)) = ½g² exactly and its gradient is g·∂g (m is C¹ at |g| = δ).
    Returns (m, dm/dg)."""
    g = np.asarray(g, float)
    a = np.abs(g)
    beyond = a > delta
    m = np.where(beyond, np.sign(g) * (a * a / (2.0 * delta) + 0.5 * delta), g)
    return m, np.where(beyond, a / delta, 1.0)


# -- model selection --------------------------------------------------------------------------
def bic(rss: float, n: int, q: int, noise: float, penalty: float = 0.0) -> float:
    """BIC = n·log(RSS/n) + q·log n + penalty, RSS/n floored at noise² (the log(0) guard: a
    fit cannot claim to beat the noise). RSS may be any sum of squares, e.g. 2Σρ of a Huber fit."""
    return n * math.log(max(rss / n, noise**2)) + q * math.log(n) + penalty


def robust_bic(rho_sum: float, n: int, q: int, sigma: float) -> float:
    """Machado's (1993) robust BIC at a stated scale σ: 2·Σρ(rᵢ)/σ² + q·log n."""
    return 2.0 * rho_sum / sigma**2 + q * math.log(n)


def bic_weights(bics: dict) -> dict:
    """BIC weights exp(−BIC/2), normalised to sum 1 (relative to the lowest BIC, so no
    underflow); {} for no models."""
    if not bics:
        return {}
    b0 = min(bics.values())
    z = {k: math.exp(-0.5 * (b - b0)) for k, b in bics.items()}
    s = sum(z.values())
    return {k: v / s for k, v in z.items()}


# -- forward differences ------------------------------------------------------------------------
def forward_difference(residuals, X: np.ndarray, step: float, hi) -> tuple[np.ndarray, np.ndarray]:
    """r (S, m) and the forward-difference Jacobian ∂r/∂x (S, m, q) at the rows of X (S, q),
    from ONE call ``residuals(points, row)``: ``points`` (S·(q+1), q) are every row of X
    followed by its q copies shifted by ``step`` along one coordinate, ``row`` the row of X
    each point belongs to; it returns the residuals (S·(q+1), m). A shift that would leave
    the box (above ``hi``) is taken backwards."""
    S, q = X.shape
    h = np.where(X + step <= hi, step, -step)  # (S, q): stay inside the bounds
    pts = np.repeat(X[:, None, :], q + 1, axis=1)
    pts[:, 1:, :] += h[:, :, None] * np.eye(q)[None]
    r = residuals(pts.reshape(-1, q), np.repeat(np.arange(S), q + 1))
    r = r.reshape(S, q + 1, -1)
    J = ((r[:, 1:, :] - r[:, :1, :]) / h[:, :, None]).transpose(0, 2, 1)
    return r[:, 0, :], J


# -- the batched solver ---------------------------------------------------------------------------
_EPS = np.finfo(float).eps  # least_squares' floor of the robust curvature scale


@dataclass(frozen=True)
class LMRule:
    """How ``lm_batch`` steps and when a row stops. The defaults are the influence model's
    rule, least_squares' method (its cost, curvature and Marquardt scaling) with tighter
    tolerances than its ftol = xtol = 1e-8: there the batched solver must reach least_squares'
    cost or a lower one (tests/test_estimation_solver.py). The physics model's rule
    (``physics_estimation.SURROGATE_LM``) differs in almost every field: each field exists so
    that both fits keep the results they had with their own solvers.

    A stopping test whose tolerance is 0 (or None) is off."""

    #: the robust cost: "least_squares" — ``huber_cost``, least_squares' arithmetic (the
    #: influence fits compare their costs with scipy's); "sum_rho" — Σ ``huber_rho``, the sum
    #: the physics model's coarse search and BIC take of the same loss
    cost: str = "least_squares"
    #: the curvature of the step's quadratic model: "exact" — JᵀJ over the residuals inside
    #: the Huber threshold only (least_squares' exact robust scaling: ρ'' cancels ρ' on the
    #: linear arms), with the gradient Jᵀ(φr); where the arms leave a valley of equal cost
    #: (M_cuboid's cube fit) it stops where least_squares does. "irls" — JᵀΦJ, the
    #: reweighted Gauss–Newton matrix, with the gradient (JᵀΦ)r (the physics fit's)
    curvature: str = "exact"
    #: the damping matrix λ·D: "running" — D the running maximum of diag(JᵀΦJ), floored
    #: (Marquardt's scaling, least_squares' x_scale="jac"; the IRLS diagonal, since the exact
    #: curvature is ~0 for a parameter only outliers see); "current" — D = diag(curvature) +
    #: 1e-9 of this iteration (the physics fit's)
    damping: str = "running"
    #: the λ update: None — Nielsen's rule (shrink by how well the quadratic predicted the
    #: decrease, grow geometrically over consecutive rejections); (down, up) — λ/down after an
    #: accepted step, λ·up after a rejected one (the physics fit's fixed (3, 4))
    schedule: tuple[float, float] | None = None
    lam0: float = 1e-3  # the starting damping
    #: active set: a variable within this distance of a bound whose descent direction points
    #: out of the box is held for the step (0: exactly at the bound; the physics fit's 1e-9
    #: also holds a variable a rounding error inside it)
    bound_tol: float = 0.0
    #: the predicted decrease (gain ratio, ``ftol_predicted``) of the step after projection
    #: onto the box (True: a projection that spoils the step is rejected like any poor step)
    #: or of the solved step before it (False, the physics fit's)
    predict_projected: bool = True
    #: the gradient vanishes: the largest cosine between the weighted residual and a free
    #: Jacobian column (scaled by D) at most this (least_squares' gtol test) ...
    gtol: float = 1e-10
    #: ... or the largest free gradient component below this (the physics fit's 1e-7 per mm)
    gtol_abs: float = 0.0
    #: a row whose gradient vanishes still takes the step computed at its point and stops after
    #: it (True, the physics fit's), or stops where it is without a further evaluation (False)
    last_step: bool = False
    #: an accepted step decreased the robust cost by at most ftol of it ...
    ftol: float = 1e-10
    #: ... with a gain ratio (actual / predicted decrease) above this (None: any gain): a
    #: small decrease from a poorly predicted step is no convergence
    ftol_min_gain: float | None = 0.25
    #: also stop when the predicted decrease is at most ftol of the cost (MINPACK's test on
    #: the model's promise, accepted step or not: the physics fit's)
    ftol_predicted: bool = False
    xtol: float = 1e-10  # the step's length at most xtol·(xtol + |x|) (relative, 2-norm)
    xtol_abs: float = 0.0  # no coordinate moved by this much (absolute; the physics fit's 1e-3 mm)
    cost_floor: float = 0.0  # the cost after the step below this: a perfect fit (the physics fit's 1e-10)
    lam_max: float = 1e16  # λ beyond this: no decreasing step left to try


@dataclass
class LMRow:
    """One row of an ``LMResult`` (the fields of scipy's OptimizeResult the fits keep)."""

    x: np.ndarray
    cost: float
    history: list[float] | None
    success: bool
    message: str
    nfev: int


@dataclass
class LMResult:
    """Every row's end point x (B, P), robust cost (B,), residual Jacobian there (B, M, P),
    whether it converged and why it stopped, evaluations, and with ``record_history`` the
    energy Σr² at the start and after each accepted step (as least_squares' callback sees)."""

    x: np.ndarray
    cost: np.ndarray
    jac: np.ndarray
    success: np.ndarray
    message: list[str]
    nfev: np.ndarray
    history: list[list[float]] | None = None

    def rows(self) -> list[LMRow]:
        return [LMRow(self.x[b].copy(), float(self.cost[b]), None if self.history is None else self.history[b],
                      bool(self.success[b]), self.message[b], int(self.nfev[b])) for b in range(len(self.x))]


def _robust_cost(r: np.ndarray, delta: float, rule: LMRule) -> np.ndarray:
    if rule.cost == "least_squares":
        return huber_cost(r, delta)
    if rule.cost == "sum_rho":
        return huber_rho(r, delta).sum(axis=1)
    raise ValueError(f"unknown cost {rule.cost!r}: 'least_squares' or 'sum_rho'")


def lm_batch(evaluate, x0: np.ndarray, lo, hi, delta: float, max_nfev: int, rule: LMRule = LMRule(),
             record_history: bool = False) -> LMResult:
    """Minimise the Huber cost of every row of x0 (B, P) at once, each row an independent
    problem, with Levenberg–Marquardt inside the box [lo, hi].

    ``evaluate(X, rows)`` returns r (b, M) and ∂r/∂x (b, M, P) for the rows ``rows`` of the
    batch at the points X (b, P). ``lo`` and ``hi`` are bounds (P,) for all rows or (B, P)
    per row; lo = hi fixes a variable. ``max_nfev``: evaluations per row, the first included
    (a row that reaches it stops unconverged). ``rule``: how it steps and stops (``LMRule``).

    Each iteration: the gradient g of the robust cost (Huber weights φ = min(1, δ/|r|)) and
    the curvature H (``rule.curvature``); the active set (a variable at a bound whose descent
    direction points outward is held); the damped step (H + λD)·s = −g on the free
    variables, projected onto the box; the step is accepted when the cost decreases, and λ
    follows ``rule.schedule``. All rows share one loop of numpy calls; a row leaves the loop
    when it stops, so the batch costs about as many iterations as its slowest row.

    (Longer than our ~60 lines: one iteration updates a dozen per-row arrays in place — x, r,
    J, cost, λ, ν, the scale, the history and the stop flags — and reads as one algorithm;
    split into helpers it would pass all of them back and forth.)
    """
    x0 = np.asarray(x0, float)
    B, P = x0.shape
    lo, hi = np.broadcast_to(lo, (B, P)), np.broadcast_to(hi, (B, P))  # per row, or one for all
    x = np.clip(x0, lo, hi)
    r, J = evaluate(x, np.arange(B))
    cost = _robust_cost(r, delta, rule)
    history = [[float(e)] for e in (r * r).sum(axis=1)] if record_history else None
    lam, nu = np.full(B, rule.lam0), np.full(B, 2.0)
    scale = np.zeros((B, P))
    nfev = np.ones(B, dtype=int)
    message = [""] * B
    success = np.zeros(B, dtype=bool)
    running = np.ones(B, dtype=bool)
    eye = np.eye(P, dtype=bool)

    def stop(rows, why, ok):
        for b in rows:
            running[b], success[b], message[b] = False, ok, why

    while running.any():
        a = np.flatnonzero(running)
        xa, ra, Ja, la, ha = x[a], r[a], J[a], lo[a], hi[a]
        phi = huber_weights(ra, delta)
        Jt = Ja.transpose(0, 2, 1)
        if rule.curvature == "exact":
            g = (Jt @ (phi * ra)[..., None])[..., 0]  # the exact gradient of the Huber cost
            H = Jt @ (Ja * np.where(np.abs(ra) <= delta, 1.0, _EPS)[..., None])
        elif rule.curvature == "irls":
            JtW = Jt * phi[:, None, :]
            H = JtW @ Ja
            g = (JtW @ ra[..., None])[..., 0]
        else:
            raise ValueError(f"unknown curvature {rule.curvature!r}: 'exact' or 'irls'")
        # active set: at a bound, with −g pointing out of the box (or fixed: lo = hi)
        tol = rule.bound_tol
        free = ~(((xa <= la + tol) & (g > 0)) | ((xa >= ha - tol) & (g < 0))) & (la < ha)
        if rule.damping == "running":
            diag = np.maximum(scale[a], np.einsum("bmp,bm,bmp->bp", Ja, phi, Ja))
            scale[a] = diag
            diag = np.maximum(diag, 1e-12 * diag.max(axis=1, keepdims=True) + 1e-300)
        elif rule.damping == "current":
            diag = np.diagonal(H, axis1=1, axis2=2) + 1e-9
        else:
            raise ValueError(f"unknown damping {rule.damping!r}: 'running' or 'current'")

        # the gradient vanishes at this point (or the fit is exact)
        g_free = np.where(free, g, 0.0)
        flat = cost[a] == 0.0
        if rule.gtol:  # no free Jacobian column correlates with the weighted residuals
            res_norm = np.sqrt((phi * ra * ra).sum(axis=1))
            cosine = np.abs(g_free) / np.sqrt(diag) / np.maximum(res_norm, 1e-300)[:, None]
            flat |= cosine.max(axis=1) <= rule.gtol
        if rule.gtol_abs:
            flat |= np.abs(g_free).max(axis=1) < rule.gtol_abs
        if flat.any() and not rule.last_step:
            stop(a[flat], "the gradient vanishes (gtol)", True)
            continue  # the others again, without these rows

        # the damped step on the free variables (identity rows for the held ones)
        system = np.where(free[:, :, None] & free[:, None, :], H, 0.0)
        system[:, eye] += np.where(free, lam[a, None] * diag, 1.0)
        solved = np.linalg.solve(system, np.where(free, -g, 0.0)[..., None])[..., 0]
        x_try = np.clip(xa + solved, la, ha)
        step = x_try - xa
        s = step if rule.predict_projected else solved
        predicted = -(g * s).sum(axis=1) - 0.5 * (s * (H @ s[..., None])[..., 0]).sum(axis=1)

        r_try, J_try = evaluate(x_try, a)
        nfev[a] += 1
        cost_try = _robust_cost(r_try, delta, rule)
        cost_before = cost[a]
        actual = cost_before - cost_try
        gain = actual / np.where(predicted > 0, predicted, np.inf)
        accept = actual > 0

        if rule.schedule is None:
            # Nielsen's damping update: shrink λ by how well the quadratic predicted the
            # decrease, and grow it geometrically over consecutive rejections.
            lam[a] = np.where(accept, lam[a] * np.maximum(1 / 3, 1 - (2 * gain - 1) ** 3), lam[a] * nu[a])
            nu[a] = np.where(accept, 2.0, 2.0 * nu[a])
        else:
            down, up = rule.schedule
            lam[a] = np.where(accept, lam[a] / down, lam[a] * up)

        acc = a[accept]
        x[acc], r[acc], J[acc], cost[acc] = x_try[accept], r_try[accept], J_try[accept], cost_try[accept]
        if history is not None:
            for b, e in zip(acc, (r_try[accept] ** 2).sum(axis=1)):
                history[b].append(float(e))  # the energy per iteration, as least_squares' callback

        none = np.zeros(len(a), dtype=bool)
        converged = accept & (actual <= rule.ftol * cost_before)
        if rule.ftol_min_gain is not None:
            converged &= gain > rule.ftol_min_gain
        for mask, why, ok in (
            (converged, "the robust cost stopped decreasing (ftol)", True),
            (predicted <= rule.ftol * cost_before if rule.ftol_predicted else none,
             "the predicted decrease became negligible (ftol)", True),
            (np.sqrt((step * step).sum(axis=1)) <= rule.xtol * (rule.xtol + np.sqrt((xa * xa).sum(axis=1)))
             if rule.xtol else none, "the step became negligible (xtol)", True),
            (np.abs(step).max(axis=1) < rule.xtol_abs if rule.xtol_abs else none,
             "the step became negligible (xtol)", True),
            (np.minimum(cost_before, cost_try) < rule.cost_floor if rule.cost_floor else none,
             "the fit is exact (cost floor)", True),
            (flat, "the gradient vanishes (gtol)", True),  # with rule.last_step, after its step
            (lam[a] > rule.lam_max, "no decreasing step left (damping limit)", True),
            (nfev[a] >= max_nfev, "the evaluation limit was reached", False),
        ):
            if mask.any():
                stop(a[mask & running[a]], why, ok)

    return LMResult(x, cost, J, success, message, nfev, history)

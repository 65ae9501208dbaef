"""The batched robust solver: Levenberg–Marquardt on the Huber cost of least_squares, run on
every start of every family variant at once in numpy."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .problem import _huber_cost, _huber_weights


# -- the batched robust solver ---------------------------------------------------------------
# Termination, in the spirit of least_squares (ftol = xtol = 1e-8 there), but tighter: the
# batched solver must reach scipy's cost or a lower one (tests/test_estimation_solver.py).
_FTOL = 1e-10  # relative decrease of the robust cost in an accepted, well-predicted step
_XTOL = 1e-10  # relative step length
_GTOL = 1e-10  # cosine between the weighted residual and any free Jacobian column
_EPS = np.finfo(float).eps  # least_squares' floor of the robust curvature scale
_LAMBDA_MAX = 1e16  # damping beyond which no step is left to try
_TIE_RTOL = 1e-12  # robust costs this close are a tie between starts


@dataclass
class _SolverResult:
    """What the fits keep of one start (the fields of scipy's OptimizeResult that we use)."""

    x: np.ndarray
    cost: float
    history: list[float]
    success: bool
    message: str
    nfev: int


def _solve_huber_batch(evaluate, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray, delta: float,
                       max_nfev: int) -> list[_SolverResult]:
    """Minimise scipy's Huber cost ½ δ² Σ ρ((r/δ)²) from every row of x0 (B, P) at once.

    ``evaluate(X, rows)`` returns r (b, M) and ∂r/∂x (b, M, P) for the rows ``rows`` of the
    batch at the points X (b, P); every row is an independent least-squares problem. ``lo``
    and ``hi`` are bounds (P,) for all rows or (B, P) per row; lo = hi fixes a variable.

    Levenberg–Marquardt on the robust cost:
    - gradient: exactly g = Jᵀ φ r with the Huber weights φ = min(1, δ/|r|);
    - curvature: JᵀJ over the residuals inside the Huber threshold only, which is
      least_squares' exact robust scaling (for Huber, ρ'' cancels ρ' on the linear arms).
      The IRLS matrix JᵀΦJ works as well in general, but where the Huber arms leave a valley
      of equal cost (M_cuboid's cube fit: two residual pairs on the linear arms trade off
      exactly) the two stop at different points of it, with different unweighted RSS and so
      different BIC; with scipy's curvature we stop where least_squares does there (BIC of
      the example data within 1e-4 of the scipy path's);
    - damping: λ·diag(JᵀΦJ) with the running maximum of that diagonal (Marquardt's scaling,
      the analogue of x_scale="jac"; the IRLS diagonal, because the exact curvature is ~0 for
      a parameter that only outlying residuals see), λ by Nielsen's rule from the gain ratio.

    Bounds: a variable at a bound whose descent direction points outward is held for the step
    (active set), the others take the damped step, and the result is projected onto the box.
    The step actually taken enters the gain ratio, so a projection that spoils the step is
    rejected like any other poor step.

    All rows share one loop of numpy calls; a row leaves the loop when it has converged, so
    the batch costs about as many iterations as its slowest row.

    (Longer than our ~60 lines: one iteration updates a dozen per-row arrays in place — x, r,
    J, cost, λ, ν, the scale, the history and the stop flags — and reads as one algorithm;
    split into helpers it would pass all of them back and forth.)
    """
    B, P = x0.shape
    lo, hi = np.broadcast_to(lo, (B, P)), np.broadcast_to(hi, (B, P))  # per row, or one for all
    x = np.clip(x0, lo, hi)
    r, J = evaluate(x, np.arange(B))
    cost = _huber_cost(r, delta)
    history = [[float(e)] for e in (r * r).sum(axis=1)]
    lam, nu = np.full(B, 1e-3), np.full(B, 2.0)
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
        inlier = np.abs(ra) <= delta
        phi = _huber_weights(ra, delta)
        Jt = Ja.transpose(0, 2, 1)
        g = (Jt @ (phi * ra)[..., None])[..., 0]  # the exact gradient of the Huber cost
        # the curvature with scipy's exact robust scaling: ρ'' cancels ρ' on Huber's linear arms
        H = Jt @ (Ja * np.where(inlier, 1.0, _EPS)[..., None])
        # active set: at a bound, with −g pointing out of the box (or fixed: lo = hi)
        free = ~(((xa <= la) & (g > 0)) | ((xa >= ha) & (g < 0))) & (la < ha)
        diag = np.maximum(scale[a], np.einsum("bmp,bm,bmp->bp", Ja, phi, Ja))
        scale[a] = diag
        diag = np.maximum(diag, 1e-12 * diag.max(axis=1, keepdims=True) + 1e-300)

        # converged: no free Jacobian column correlates with the weighted residuals
        res_norm = np.sqrt((phi * ra * ra).sum(axis=1))
        cosine = np.abs(np.where(free, g, 0.0)) / np.sqrt(diag) / np.maximum(res_norm, 1e-300)[:, None]
        flat = (cosine.max(axis=1) <= _GTOL) | (cost[a] == 0.0)
        if flat.any():
            stop(a[flat], "the gradient vanishes (gtol)", True)
            continue  # the others again, without these rows

        # the damped step on the free variables (identity rows for the held ones)
        system = np.where(free[:, :, None] & free[:, None, :], H, 0.0)
        system[:, eye] += np.where(free, lam[a, None] * diag, 1.0)
        step = np.linalg.solve(system, np.where(free, -g, 0.0)[..., None])[..., 0]
        x_try = np.clip(xa + step, la, ha)
        step = x_try - xa
        predicted = -(g * step).sum(axis=1) - 0.5 * (step * (H @ step[..., None])[..., 0]).sum(axis=1)

        r_try, J_try = evaluate(x_try, a)
        nfev[a] += 1
        cost_try = _huber_cost(r_try, delta)
        actual = cost[a] - cost_try
        gain = actual / np.where(predicted > 0, predicted, np.inf)
        accept = actual > 0

        # Nielsen's damping update: shrink λ by how well the quadratic predicted the decrease,
        # and grow it geometrically over consecutive rejections.
        lam[a] = np.where(accept, lam[a] * np.maximum(1 / 3, 1 - (2 * gain - 1) ** 3), lam[a] * nu[a])
        nu[a] = np.where(accept, 2.0, 2.0 * nu[a])

        acc = a[accept]
        x[acc], r[acc], J[acc], cost[acc] = x_try[accept], r_try[accept], J_try[accept], cost_try[accept]
        for b, e in zip(acc, (r_try[accept] ** 2).sum(axis=1)):
            history[b].append(float(e))  # the energy per iteration, as least_squares' callback

        small_step = np.sqrt((step * step).sum(axis=1)) <= _XTOL * (_XTOL + np.sqrt((xa * xa).sum(axis=1)))
        for mask, why, ok in (
            (accept & (actual <= _FTOL * (cost_try + actual)) & (gain > 0.25), "the robust cost stopped decreasing (ftol)", True),
            (small_step, "the step became negligible (xtol)", True),
            (lam[a] > _LAMBDA_MAX, "no decreasing step left (damping limit)", True),
            (nfev[a] >= max_nfev, "the evaluation limit was reached", False),
        ):
            if mask.any():
                stop(a[mask & running[a]], why, ok)

    return [_SolverResult(x[b].copy(), float(cost[b]), history[b], bool(success[b]), message[b], int(nfev[b]))
            for b in range(B)]

"""labcore.core.robust_fit against independent references: the Huber loss against its formula and
scipy's, the BIC and its weights against their definitions, forward differences against an
analytic Jacobian, and the batched Levenberg–Marquardt (both rules the project uses) against
scipy's least_squares(loss="huber") and analytic minima, with and without bounds."""

import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from labcore.core import robust_fit as rf
from labcore.stages.physics_estimation import SURROGATE_LM
from labcore.core.robust_fit import LMRule, huber_cost, huber_rho, huber_weights, lm_batch

DELTA = 0.15
RULES = {"least_squares": LMRule(), "surrogate": SURROGATE_LM}


# -- the Huber loss ---------------------------------------------------------------------------
def _rho(r, d):
    return 0.5 * r * r if abs(r) <= d else d * abs(r) - 0.5 * d * d


def test_huber_rho_and_weights_match_their_formulas():
    r = np.array([-3.0, -0.2, -0.15, -0.01, 0.0, 0.07, 0.15, 0.1500001, 2.5])
    np.testing.assert_allclose(huber_rho(r, DELTA), [_rho(v, DELTA) for v in r], rtol=1e-15)
    np.testing.assert_allclose(huber_weights(r, DELTA), [min(1.0, DELTA / abs(v)) if v else 1.0 for v in r],
                               rtol=1e-15)
    # φ·r is ρ' (the IRLS weights are the loss's): central differences of ρ
    h = 1e-7
    d_rho = (huber_rho(r + h, DELTA) - huber_rho(r - h, DELTA)) / (2 * h)
    np.testing.assert_allclose(huber_weights(r, DELTA) * r, d_rho, atol=1e-6)
    assert huber_rho(np.array([DELTA]), DELTA)[0] == pytest.approx(0.5 * DELTA**2)  # continuous at δ


def test_huber_cost_is_the_row_sum_of_rho_and_least_squares_cost():
    rng = np.random.default_rng(0)
    r = rng.normal(0, 0.3, (4, 9))
    np.testing.assert_allclose(huber_cost(r, DELTA), huber_rho(r, DELTA).sum(axis=1), rtol=1e-13)
    for row in r:  # least_squares' own cost of residuals that do not depend on x: it stops at x0
        sol = least_squares(lambda x, row=row: row + 0.0 * x[0], [0.0], loss="huber", f_scale=DELTA, max_nfev=1)
        assert huber_cost(row, DELTA) == pytest.approx(sol.cost, rel=1e-13)


# -- model selection --------------------------------------------------------------------------
def test_bic_and_robust_bic_match_their_definitions():
    assert rf.bic(2.0, 10, 3, 0.01) == pytest.approx(10 * math.log(0.2) + 3 * math.log(10), rel=1e-15)
    assert rf.bic(2.0, 10, 3, 0.01, penalty=1.5) == pytest.approx(rf.bic(2.0, 10, 3, 0.01) + 1.5, rel=1e-15)
    # RSS/n below the noise floor counts as the floor: a perfect fit claims no more than the noise
    assert rf.bic(0.0, 6, 2, 0.05) == rf.bic(6 * 0.05**2, 6, 2, 0.05) == pytest.approx(6 * math.log(0.0025) + 2 * math.log(6))
    assert rf.robust_bic(0.3, 7, 2, 0.05) == pytest.approx(2 * 0.3 / 0.0025 + 2 * math.log(7), rel=1e-15)


def test_bic_weights_sum_to_one_and_are_exp_of_minus_half_delta_bic():
    bics = {"none": 12.0, "sphere": 10.5, "cube": 14.25, "pyramid": 30.0}
    w = rf.bic_weights(bics)
    assert set(w) == set(bics) and sum(w.values()) == pytest.approx(1.0, rel=1e-15)
    z = {k: math.exp(-b / 2) for k, b in bics.items()}
    for k, b in bics.items():
        assert w[k] == pytest.approx(z[k] / sum(z.values()), rel=1e-12)
        assert w[k] / w["sphere"] == pytest.approx(math.exp(-(b - bics["sphere"]) / 2), rel=1e-12)
    # shifted far beyond exp's range, the weights stay the same (relative to the best BIC)
    far = rf.bic_weights({k: b + 5000.0 for k, b in bics.items()})
    assert far == pytest.approx(w, rel=1e-9)
    assert rf.bic_weights({}) == {} and rf.bic_weights({"a": 3.0}) == {"a": 1.0}


# -- forward differences ------------------------------------------------------------------------
def test_forward_difference_matches_the_analytic_jacobian_in_one_call():
    calls = []

    def f(P):  # r = [x0·x1, sin x0, x1²]
        return np.stack([P[:, 0] * P[:, 1], np.sin(P[:, 0]), P[:, 1] ** 2], axis=1)

    def residuals(points, row):
        calls.append(row)
        return f(points)

    X = np.array([[0.3, 2.0], [1.0, -0.5], [2.0, 1.0]])
    hi = np.array([5.0, 1.0])  # row 2's x1 sits at its bound: its shift is taken backwards
    r, J = rf.forward_difference(residuals, X, 1e-6, hi)
    assert len(calls) == 1 and list(calls[0]) == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    np.testing.assert_array_equal(r, f(X))
    exact = np.stack([[[x1, x0], [np.cos(x0), 0.0], [0.0, 2 * x1]] for x0, x1 in X])
    np.testing.assert_allclose(J, exact, atol=1e-5)


# -- the batched solver -------------------------------------------------------------------------
T = np.linspace(0.0, 4.0, 12)


def _decay_data(seed):
    """y = 2·exp(−0.7 t) with noise and two outliers (the Huber loss should shrug them off)."""
    rng = np.random.default_rng(seed)
    y = 2.0 * np.exp(-0.7 * T) + rng.normal(0, 0.01, len(T))
    y[[3, 8]] += [0.8, -0.6]
    return y


def _decay(Y):
    """evaluate(X, rows) for r = a·exp(−b t) − y of every row's data Y[row], analytic Jacobian."""
    def evaluate(X, rows):
        e = np.exp(-X[:, 1:2] * T)
        r = X[:, :1] * e - Y[rows]
        J = np.stack([e, -X[:, :1] * T * e], axis=-1)
        return r, J
    return evaluate


def _one(evaluate, b):
    """Row b of a batched ``evaluate`` as one problem: x -> (r, J)."""
    def one(x):
        r, J = evaluate(x[None], np.array([b]))
        return r[0], J[0]
    return one


def _scipy(evaluate_one, x0, lo, hi):
    return least_squares(lambda x: evaluate_one(x)[0], x0, jac=lambda x: evaluate_one(x)[1], bounds=(lo, hi),
                         loss="huber", f_scale=DELTA, x_scale="jac", xtol=1e-14, ftol=1e-14, gtol=1e-14)


@pytest.mark.parametrize("rule", list(RULES))
@pytest.mark.parametrize("bounded", [False, True])
def test_batch_of_nonlinear_problems_reaches_least_squares(rule, bounded):
    """Four data sets × two starts at once; bounded: b ≤ 0.5 cuts off the optimum (b ≈ 0.7)."""
    Y = np.stack([_decay_data(s) for s in range(4)])
    Y = np.repeat(Y, 2, axis=0)
    x0 = np.tile([[1.0, 0.2], [3.0, 1.5]], (4, 1))
    lo, hi = np.array([0.0, 0.0]), np.array([10.0, 0.5 if bounded else 10.0])
    evaluate = _decay(Y)
    res = lm_batch(evaluate, x0, lo, hi, DELTA, 200, RULES[rule])
    assert np.all(res.x >= lo) and np.all(res.x <= hi)
    for b in range(len(x0)):
        ref = _scipy(_one(evaluate, b), np.clip(x0[b], lo, hi), lo, hi)
        rtol = 1e-9 if rule == "least_squares" else 1e-4  # the surrogate rule stops at 1e-3 mm moves
        assert res.cost[b] <= ref.cost * (1 + rtol) + 1e-15, (b, res.cost[b], ref.cost)
        np.testing.assert_allclose(res.x[b], ref.x, atol=1e-6 if rule == "least_squares" else 1e-2)
        if bounded:
            assert res.x[b, 1] == 0.5  # on the bound, held there
    assert res.success.all() and all(res.message)
    np.testing.assert_allclose(res.cost, [huber_cost(r, DELTA) for r in evaluate(res.x, np.arange(len(x0)))[0]],
                               rtol=1e-12)
    # the Jacobian returned is the one at the end point
    np.testing.assert_allclose(res.jac, evaluate(res.x, np.arange(len(x0)))[1], rtol=1e-12)


@pytest.mark.parametrize("rule", list(RULES))
def test_rosenbrock_rows_reach_the_analytic_minimum(rule):
    """r = [10(x₂ − x₁²), 1 − x₁]: the minimum (1, 1) at cost 0, from three starts at once."""
    def evaluate(X, rows):
        x1, x2 = X[:, 0], X[:, 1]
        r = np.stack([10 * (x2 - x1**2), 1 - x1], axis=1)
        J = np.stack([np.stack([-20 * x1, 10 * np.ones_like(x1)], axis=1),
                      np.stack([-np.ones_like(x1), np.zeros_like(x1)], axis=1)], axis=1)
        return r, J

    x0 = np.array([[-1.2, 1.0], [2.0, -1.0], [0.5, 0.5]])
    res = lm_batch(evaluate, x0, -np.inf, np.inf, DELTA, 500, RULES[rule])
    np.testing.assert_allclose(res.x, 1.0, atol=1e-4)
    assert np.all(res.cost < 1e-9)


def test_huber_location_inside_the_threshold_is_the_mean():
    """min Σρ(x − yᵢ) with every |x − yᵢ| ≤ δ at the optimum: the least-squares optimum, the mean."""
    y = np.array([[0.01, 0.05, -0.03, 0.08], [1.0, 1.1, 0.95, 1.02]])

    def evaluate(X, rows):
        return X - y[rows], np.ones((len(rows), y.shape[1], 1))

    for name, rule in RULES.items():
        res = lm_batch(evaluate, np.zeros((2, 1)), -np.inf, np.inf, DELTA, 100, rule)
        # the surrogate rule stops once the model promises less than 1e-7 of the cost
        np.testing.assert_allclose(res.x[:, 0], y.mean(axis=1), atol=1e-12 if name == "least_squares" else 1e-6)


def test_bounded_linear_problem_and_a_fixed_variable():
    """Rows are independent problems: min Huber(A x − y) with x ≥ 0, one optimum pinned at the
    bound; lo = hi fixes a variable."""
    A = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    y = np.array([[1.0, -2.0, -1.0], [0.05, 0.02, 0.07], [0.05, 0.02, 0.07]])

    def evaluate(X, rows):
        return X @ A.T - y[rows], np.broadcast_to(A, (len(rows),) + A.shape).copy()

    lo = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.3]])
    hi = np.array([[np.inf, np.inf], [np.inf, np.inf], [np.inf, 0.3]])
    res = lm_batch(evaluate, np.ones((3, 2)), lo, hi, DELTA, 100, record_history=True)
    assert res.x[0, 1] == 0.0  # held at its bound, where the gradient points out of the box
    np.testing.assert_allclose(res.x[1], [0.05, 0.02], atol=1e-9)  # inside: the exact solution
    assert res.x[2, 1] == 0.3  # fixed
    ref = least_squares(lambda x: A @ [x[0], 0.3] - y[2], [1.0], bounds=([0.0], [np.inf]), loss="huber",
                        f_scale=DELTA)
    np.testing.assert_allclose(res.x[2, 0], ref.x[0], atol=1e-7)
    assert res.cost[2] == pytest.approx(ref.cost, rel=1e-9)
    rows = res.rows()
    assert all(r.success for r in rows)
    assert rows[0].history[-1] <= rows[0].history[0] and rows[0].nfev == res.nfev[0]


@pytest.mark.parametrize("rule", list(RULES))
def test_rows_fitted_together_are_the_fits_of_each_alone(rule):
    Y = np.stack([_decay_data(s) for s in range(3)])
    x0 = np.array([[1.0, 0.2], [3.0, 1.5], [0.5, 3.0]])
    lo, hi = np.zeros(2), np.array([10.0, 0.9])
    together = lm_batch(_decay(Y), x0, lo, hi, DELTA, 200, RULES[rule])
    for b in range(3):
        alone = lm_batch(_decay(Y[b:b + 1]), x0[b:b + 1], lo, hi, DELTA, 200, RULES[rule])
        np.testing.assert_array_equal(together.x[b], alone.x[0])
        assert together.cost[b] == alone.cost[0] and together.nfev[b] == alone.nfev[0]


def test_the_evaluation_limit_stops_a_row_unconverged():
    Y = _decay_data(1)[None]
    res = lm_batch(_decay(Y), np.array([[3.0, 3.0]]), np.zeros(2), np.full(2, 10.0), DELTA, 3)
    assert res.nfev[0] == 3 and not res.success[0] and "evaluation limit" in res.message[0]


def test_unknown_rule_settings_are_refused():
    Y = _decay_data(0)[None]
    for bad in (LMRule(cost="l1"), LMRule(curvature="newton"), LMRule(damping="none")):
        with pytest.raises(ValueError, match="unknown"):
            lm_batch(_decay(Y), np.ones((1, 2)), -np.inf, np.inf, DELTA, 10, bad)

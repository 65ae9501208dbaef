"""Stage 1, the minimal informative set (method.md §4): labcore.stages.selection."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from labcore.core.locations import GRIPPERS, GROUPS, GROUPS_BY_NAME, LOCATIONS
from labcore.stages.selection import (SelectionError, compute_error_matrix, generalized_error, location_weights,
                                      margin, region_weights, select_minimal_set, validate_table)

G20 = GRIPPERS["G20"]
F_MAX = G20.f_max_n
H_FLAT = G20.h_flat()
ALL_LOCATIONS = [loc.name for loc in LOCATIONS]
PROPERTY = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def make_table(spec: dict, locations=ALL_LOCATIONS) -> pd.DataFrame:
    """spec: {hypothesis name: (family, {location: (force_n, depth_mm)})}. Locations not listed
    get the homogeneous values (F_MAX, h_flat), i.e. E = 0 there."""
    rows = []
    for name, (family, values) in spec.items():
        for loc in locations:
            f, h = values.get(loc, (F_MAX, H_FLAT))
            rows.append({"hypothesis": name, "family": family, "location": loc, "force_n": f, "depth_mm": h})
    return pd.DataFrame(rows)


def group_locations(group_names) -> list[str]:
    return [loc.name for name in group_names for loc in GROUPS_BY_NAME[name].locations()]


FAMILY_CYCLE = ["none", "sphere", "cube", "cuboid", "pyramid"]


def random_table(seed: int, n_hyp: int = 12, groups=None) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    locations = ALL_LOCATIONS if groups is None else group_locations(groups)
    spec = {}
    for i in range(n_hyp):
        family = FAMILY_CYCLE[i % len(FAMILY_CYCLE)]
        values = {loc: (rng.uniform(3.0, 7.5), rng.uniform(1.2, 2.5)) for loc in locations}
        spec[f"{family}:v{i}"] = (family, values)
    return make_table(spec, locations)


# A table where the hypotheses differ only at the two Y:center jaws.
Y_ONLY = make_table(
    {
        "none": ("none", {}),
        "sphere:r=20": ("sphere", {"+Y:center": (5.0, 2.0), "-Y:center": (5.0, 2.0)}),
        "cube:a=40": ("cube", {"+Y:center": (3.0, 4.0), "-Y:center": (3.0, 4.0)}),
    }
)


# -- the known answers ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def y_only_result():
    return select_minimal_set(Y_ONLY, G20)


def test_only_y_center_discriminates_without_the_rule(y_only_result):
    res = y_only_result.without_identifiability
    assert res.selected == ("Y:center",)
    assert res.reached_threshold
    assert res.best_margin_by_size[1] == pytest.approx(res.margin)


def test_identifiability_adds_one_x_and_one_z_group(y_only_result):
    result = y_only_result
    selected = result.selected
    assert "Y:center" in selected and len(selected) == 3
    assert sorted(GROUPS_BY_NAME[g].axis for g in selected) == [0, 1, 2]
    # every X and Z group adds nothing here, so the tie goes to GROUPS order
    assert selected == ("X:center", "Y:center", "Z:center")
    assert result.best_margin_by_size[1] is None and result.best_margin_by_size[2] is None
    # the extra groups add zero distance but four locations to |S|: margin / √3
    m_free = result.without_identifiability.margin
    assert result.margin == pytest.approx(m_free / math.sqrt(3))


def test_weights_of_the_full_table():
    E, _, _, locations = compute_error_matrix(Y_ONLY, G20)
    w = location_weights(E, locations)
    w_by = dict(zip(locations, w))
    # w_reg: 3 at the 6 centers, 0.75 at the 48 edge/off locations; w_diff 2 at ±Y:center
    # (median s = 0, so every s > 0 clips to 2) and 0.5 elsewhere; mean of w_reg·w_diff = 2/3
    assert w_by["+Y:center"] == pytest.approx(9.0)
    assert w_by["-X:center"] == pytest.approx(2.25)
    assert w_by["+Z:edge:+X"] == pytest.approx(0.5625)
    assert w.mean() == pytest.approx(1.0)
    np.testing.assert_allclose(region_weights(ALL_LOCATIONS)[:2], [3.0, 3.0])


def test_hand_computed_error_matrix_and_weights():
    locations = group_locations(["X:center", "Y:center"])  # +X, -X, +Y, -Y centers
    table = make_table(
        {
            "none": ("none", {}),
            "sphere:r=20": (
                "sphere",
                {"+X:center": (5.0, 2.0), "-X:center": (0.05, H_FLAT), "+Y:center": (F_MAX, 1e-5)},
            ),
        },
        locations,
    )
    E, hyps, fams, locs = compute_error_matrix(table, G20, lambda_h=0.5)
    assert hyps == ["none", "sphere:r=20"] and fams == ["none", "sphere"]
    assert locs == ["+X:center", "-X:center", "+Y:center", "-Y:center"]
    e1 = (2.5 / 5.0) ** 2 + 0.25 * ((H_FLAT - 2.0) / 2.0) ** 2
    e2 = (7.45 / 0.1) ** 2  # F_ref floors at 0.1 N
    e3 = 0.25 * ((H_FLAT - 1e-5) / 1e-4) ** 2  # h_ref floors at 1e-4 mm
    np.testing.assert_allclose(E, [[0, 0, 0, 0], [e1, e2, e3, 0]], rtol=1e-12, atol=1e-12)
    assert e2 == pytest.approx(5550.25)

    # s = population std of two values = half their gap; all four are centers, so w_reg = 1
    s = np.array([e1, e2, e3, 0.0]) / 2
    median = (s[0] + s[1]) / 2  # sorted: 0, s1, s2, s3
    w_diff = np.array([0.5, s[1] / median, 2.0, 0.5])  # s1/median ≈ 1e-4 → 0.5; s3 ≫ → 2
    np.testing.assert_allclose(location_weights(E, locs), w_diff / w_diff.mean(), rtol=1e-9)


def test_generalized_error_is_zero_for_the_homogeneous_baseline():
    assert generalized_error(F_MAX, H_FLAT, F_MAX, H_FLAT) == 0.0


def test_margin_halves_when_sigma_doubles():
    table = random_table(1, n_hyp=5, groups=["X:center", "Y:center", "Z:center", "X:off:+Y", "Z:edge:-X"])
    a = select_minimal_set(table, G20, sigma=0.02)
    b = select_minimal_set(table, G20, sigma=0.04)
    for rule in ("with_identifiability", "without_identifiability"):
        ma, mb = getattr(a, rule).best_margin_by_size, getattr(b, rule).best_margin_by_size
        for k in ma:
            if ma[k] is not None:
                assert mb[k] == pytest.approx(ma[k] / 2)
    E, _, fams, locs = compute_error_matrix(table, G20)
    w = location_weights(E, locs)
    assert margin(E, w, fams, [0, 1, 4], sigma=0.04) == pytest.approx(margin(E, w, fams, [0, 1, 4]) / 2)


def test_no_set_reaches_gamma_returns_the_best_set():
    # a cavity so small its depths differ from the homogeneous ones by 1e-4 mm
    tiny = {loc: (F_MAX, H_FLAT + 1e-4) for loc in ALL_LOCATIONS}
    table = make_table({"none": ("none", {}), "sphere:r=1": ("sphere", tiny)})
    result = select_minimal_set(table, G20)
    for res in (result.with_identifiability, result.without_identifiability):
        assert not res.reached_threshold
        assert res.selected is not None and res.margin < 3.0
        assert res.margin == pytest.approx(max(m for m in res.best_margin_by_size.values() if m is not None))
        assert "gamma" in res.note
    # every location says the same, so all sizes tie (up to rounding): the smallest set wins
    assert result.without_identifiability.selected == ("X:center",)
    assert result.selected == ("X:center", "Y:center", "Z:center")
    assert result.to_dict()["reached_threshold"] is False


# -- validation -------------------------------------------------------------------------------
SMALL = make_table(
    {"none": ("none", {}), "sphere:r=20": ("sphere", {"+X:center": (5.0, 2.0)})},
    group_locations(["X:center", "Y:center", "Z:center"]),
)


def _with(df: pd.DataFrame, row: int, **values) -> pd.DataFrame:
    df = df.copy()
    for col, v in values.items():
        df.loc[row, col] = v
    return df


@pytest.mark.parametrize(
    "broken, message",
    [
        (SMALL.drop(columns="depth_mm"), r"missing column\(s\): depth_mm"),
        (_with(SMALL, 2, location="+X:middle"), r"unknown location\(s\) '\+X:middle'"),
        (SMALL.assign(family=SMALL.family.where(SMALL.hypothesis != "none", "torus")), r"unknown family.*'torus'"),
        (_with(SMALL, 0, family="cube"), r"'none' appear with more than one family"),
        (_with(SMALL, 8, force_n=np.nan), r"'force_n' has NaN.*\(sphere:r=20, \+Y:center\)"),
        (_with(SMALL, 3, hypothesis=np.nan), r"'hypothesis' has 1 missing"),
        (pd.concat([SMALL, SMALL.iloc[[6]]]),
         r"duplicate \(hypothesis, location\) row\(s\): \(sphere:r=20, \+X:center\)"),
        (SMALL.drop(index=11), r"missing \(hypothesis, location\) row\(s\): \(sphere:r=20, -Z:center\)"),
        (SMALL[SMALL.location != "-Y:center"], r"Y:center covers only \+Y:center.*-Y:center is missing"),
        (SMALL.iloc[:0], r"no rows"),
    ],
    ids=["column", "location", "family", "two-families", "nan", "nan-label",
         "duplicate", "missing-row", "pair-jaw", "empty"],
)
def test_validation_names_the_problem(broken, message):
    with pytest.raises(ValueError, match=message):
        validate_table(broken)
    with pytest.raises(SelectionError, match=message):
        select_minimal_set(broken, G20)


def test_one_family_cannot_be_separated():
    table = SMALL.assign(family="sphere")
    with pytest.raises(SelectionError, match="two families"):
        select_minimal_set(table, G20)
    select_minimal_set(table, G20, distinct="hypothesis")  # variants of one family: fine


@pytest.mark.parametrize(
    "kwargs", [{"sigma": 0}, {"distinct": "pair"}, {"beam_width": 0}, {"lambda_h": -1}, {"eps_diff": 0}]
)
def test_bad_parameters_are_rejected(kwargs):
    with pytest.raises(SelectionError):
        select_minimal_set(SMALL, G20, **kwargs)


def test_location_names_are_canonicalised():
    df = validate_table(SMALL.assign(location=SMALL.location.str.replace("center", "CENTER")))
    assert set(df.location) == set(SMALL.location)


# -- subsets of the groups -----------------------------------------------------------------------
def test_subset_table_searches_only_its_groups():
    groups = ["X:center", "Y:center", "Z:center", "X:off:+Y"]
    result = select_minimal_set(random_table(3, n_hyp=6, groups=groups), G20)
    assert sorted(result.best_margin_by_size) == [1, 2, 3, 4]
    for res in (result.with_identifiability, result.without_identifiability):
        assert set(res.exact_sizes) == {1, 2, 3, 4}
        for ranked in res.ranked_by_size.values():
            assert all(set(r.groups) <= set(groups) for r in ranked)
    assert result.weights.mean() == pytest.approx(1.0)


def test_table_missing_an_axis_has_no_admissible_set():
    result = select_minimal_set(random_table(4, n_hyp=4, groups=["X:center", "Y:center", "X:edge:+Y"]), G20)
    assert result.selected is None and not result.reached_threshold
    assert "every axis" in result.with_identifiability.note
    assert result.without_identifiability.selected is not None
    json.dumps(result.to_dict())


# -- search: exactness, beam, consistency ---------------------------------------------------------------
FULL = random_table(0)


@pytest.fixture(scope="module")
def full_result():
    return select_minimal_set(FULL, G20)


def test_full_table_exact_sizes_and_ranking(full_result):
    result = full_result
    for res in (result.with_identifiability, result.without_identifiability):
        assert res.exact_sizes == (1, 2, 3, 4, 23, 24, 25, 26, 27)
        assert sorted(res.best_margin_by_size) == list(range(1, 28))
        margins = [r.margin for r in res.ranked]
        assert margins == sorted(margins, reverse=True) and len(margins) == 10
        assert res.ranked[0].groups == res.selected


def test_beam_agrees_with_exhaustive_on_the_small_sizes(full_result):
    exhaustive = full_result  # sizes 1–4 enumerated
    beam = select_minimal_set(FULL, G20, max_exhaustive=0)  # every size grown by the beam
    for rule in ("with_identifiability", "without_identifiability"):
        ex, bm = getattr(exhaustive, rule), getattr(beam, rule)
        for k in (1, 2, 3, 4):
            assert bm.best_set_by_size[k] == ex.best_set_by_size[k]
            if ex.best_margin_by_size[k] is None:  # sizes 1–2 under the rule
                assert bm.best_margin_by_size[k] is None
            else:
                assert bm.best_margin_by_size[k] == pytest.approx(ex.best_margin_by_size[k], rel=1e-12)
        for k, m in bm.best_margin_by_size.items():  # a beam can only miss sets, never beat
            if m is not None:
                assert m <= ex.best_margin_by_size[k] * (1 + 1e-12)


def test_a_wide_beam_is_exact():
    groups = [g.name for g in GROUPS[::3]]  # 9 groups, all three axes
    table = random_table(5, n_hyp=6, groups=groups)
    exhaustive = select_minimal_set(table, G20, max_exhaustive=10**6)
    beam = select_minimal_set(table, G20, max_exhaustive=0, beam_width=200)  # ≥ C(9, k) for all k
    for rule in ("with_identifiability", "without_identifiability"):
        ex, bm = getattr(exhaustive, rule), getattr(beam, rule)
        assert bm.exact_sizes == ex.exact_sizes == tuple(range(1, 10))
        assert bm.to_dict() == ex.to_dict()


def test_search_margins_match_the_direct_definition(full_result):
    E, _, fams, locs = compute_error_matrix(FULL, G20)
    w = location_weights(E, locs)
    column = {name: c for c, name in enumerate(locs)}
    result = full_result
    for res in (result.with_identifiability, result.without_identifiability):
        for k in (1, 3, 6, 27):
            for r in res.ranked_by_size[k][:3]:
                cols = [column[n] for n in group_locations(r.groups)]
                assert r.margin == pytest.approx(margin(E, w, fams, cols), rel=1e-10)


def test_to_dict_is_json_ready(full_result):
    result = full_result
    d = json.loads(json.dumps(result.to_dict()))
    for key in ("selected", "margin", "best_margin_by_size", "ranked", "reached_threshold", "exact_sizes"):
        assert key in d and key in d["without_identifiability"]
    assert d["selected"] == list(result.selected)
    assert d["params"]["ddof"] == 0 and d["params"]["distinct"] == "family"
    small = random_table(6, n_hyp=4, groups=["X:center", "Y:center", "Z:center", "Y:off:-Z"])
    on, off = select_minimal_set(small, G20), select_minimal_set(small, G20, identifiability=False)
    assert off.selected == on.without_identifiability.selected
    assert off.to_dict()["with_identifiability"] == on.with_identifiability.to_dict()
    assert off.to_dict()["identifiability"] is False


# -- properties ------------------------------------------------------------------------------------
@st.composite
def small_tables(draw):
    """2–5 hypotheses of at least two families on 3–6 groups, random forces and depths."""
    n_hyp = draw(st.integers(2, 5))
    family_lists = st.lists(st.sampled_from(FAMILY_CYCLE), min_size=n_hyp, max_size=n_hyp)
    families = draw(family_lists.filter(lambda f: len(set(f)) > 1))
    groups = draw(st.lists(st.sampled_from([g.name for g in GROUPS]), min_size=3, max_size=6, unique=True))
    locations = group_locations(groups)
    value = st.tuples(st.floats(0.0, 8.0), st.floats(0.0, 5.0))
    spec = {f"{fam}:{i}": (fam, {loc: draw(value) for loc in locations}) for i, fam in enumerate(families)}
    return make_table(spec, locations)


@PROPERTY
@given(small_tables(), st.randoms(use_true_random=False))
def test_row_order_does_not_matter(table, rnd):
    order = list(range(len(table)))
    rnd.shuffle(order)
    shuffled = table.iloc[order].reset_index(drop=True)
    assert select_minimal_set(shuffled, G20).to_dict() == select_minimal_set(table, G20).to_dict()


@PROPERTY
@given(small_tables())
def test_margins_are_nonnegative_and_the_rule_only_restricts(table):
    result = select_minimal_set(table, G20)
    on, off = result.with_identifiability.best_margin_by_size, result.without_identifiability.best_margin_by_size
    for k, m in off.items():
        assert m >= 0
        if on[k] is not None:  # every size is exact on ≤ 6 groups
            assert on[k] <= m * (1 + 1e-12)


@PROPERTY
@given(small_tables(), st.data())
def test_direct_margin_properties(table, data):
    E, _, fams, locs = compute_error_matrix(table, G20)
    w = location_weights(E, locs)
    n_groups = len(locs) // 2
    subset = data.draw(st.lists(st.integers(0, n_groups - 1), min_size=1, unique=True))
    extra = data.draw(st.lists(st.integers(0, n_groups - 1), unique=True))
    cols = [c for g in subset for c in (2 * g, 2 * g + 1)]
    more = sorted(set(cols) | {c for g in extra for c in (2 * g, 2 * g + 1)})
    m = margin(E, w, fams, cols)
    assert m >= 0
    # separating every hypothesis is at least as hard as separating families
    assert margin(E, w, fams, cols, distinct="hypothesis") <= m
    # the margin itself is not monotone (√|S| grows), but the raw pair distance is
    assert math.sqrt(len(more)) * margin(E, w, fams, more) >= math.sqrt(len(cols)) * m * (1 - 1e-12)
    # relabelling the location columns changes nothing
    perm = np.array(data.draw(st.permutations(range(len(locs)))))
    inverse = np.argsort(perm)
    assert margin(E[:, perm], w[perm], fams, inverse[cols]) == pytest.approx(m, rel=1e-12)

"""Stage 1: the minimal informative set of indentation locations (method.md §4).

Before any real probing, FEM baselines of every hypothesis m at every candidate location ℓ
(a *baseline table*) tell which grasps separate the cavity families best. The pipeline:

1. ``validate_table``        — the table is complete, consistent and finite;
2. ``compute_error_matrix``  — the generalized error E[m, ℓ] of §4;
3. ``location_weights``      — w_loc = w_reg · w_diff, rescaled to mean 1;
4. ``margin``                — margin(S) = min over pairs ‖v_mi − v_mj‖₂ / (√|S| · σ);
5. ``select_minimal_set``    — the smallest union of location groups with margin ≥ γ, searched
   with and without our identifiability rule (every axis X, Y, Z probed).

The baseline table has one row per (hypothesis, location) with columns ``hypothesis``
(unique name incl. the placement variant), ``family`` (none, sphere, cube, cuboid, pyramid),
``location`` (one of the 54 names, e.g. ``+X:center``), ``force_n`` (F_B: jaw force at the
analytic depth h_flat per jaw) and ``depth_mm`` (h_B: jaw depth at F_MAX).

Choices made here (method.md leaves them open):
- s(ℓ) is the *population* standard deviation over hypotheses (ddof = 0).
- N_reg and the mean-1 normalisations run over the locations present in the table, so a table
  covering a subset of the 27 groups is weighed on its own terms.
- |S| in the margin counts locations (two per group), as in §4.
- Search: sizes with at most ``max_exhaustive`` candidate sets (C(27, k) ≤ 20 000: k ≤ 4 and
  k ≥ 23 for the full table) are enumerated exhaustively; the other sizes use a beam search
  seeded by the previous size's best ``beam_width`` sets. A size is reported *exact* when every
  admissible set of that size was scored (always true for exhaustive sizes; true for a beam
  size when the beam never had to drop a set).
- Ties (margins equal to ~12 significant digits) go to the set whose groups come first in
  ``GROUPS`` order (lexicographic on the sorted group indices), so results are deterministic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from itertools import combinations

import numpy as np
import pandas as pd

from ..core.geometry import FAMILIES
from ..core.locations import GROUPS, KINDS, LOCATIONS, Gripper, LocationError, as_gripper, parse_location

REQUIRED_COLUMNS = ("hypothesis", "family", "location", "force_n", "depth_mm")
DISTINCT_MODES = ("family", "hypothesis")

LAMBDA_H = 1.0  # weight of the depth term in E [choice, method.md §4]
EPS_F = 0.1  # N, floor of F_ref
EPS_H = 1e-4  # mm, floor of h_ref
EPS_DIFF = 1e-12  # keeps s/median(s) finite when most locations do not discriminate
W_DIFF_RANGE = (0.5, 2.0)
DDOF = 0  # population std over hypotheses for s(ℓ)
SIGMA = 0.02
GAMMA = 3.0
BEAM_WIDTH = 500
MAX_EXHAUSTIVE = 20_000
TOP = 10
_CHUNK = 4_000  # sets scored at once, bounds memory at n_pairs · _CHUNK floats
_TIE_BITS = 40  # margins are compared on a 40-bit mantissa (~1e-12 relative) for tie-breaking


class SelectionError(ValueError):
    """The baseline table or the selection parameters are not usable."""


# -- validation ---------------------------------------------------------------------------
def _examples(items, limit: int = 5) -> str:
    items = list(items)
    text = ", ".join(str(i) for i in items[:limit])
    return text + (f", … ({len(items)} in all)" if len(items) > limit else "")


def _canonical_locations(values: pd.Series) -> pd.Series:
    """Map location names to their canonical spelling; reject unknown names."""
    mapping, bad = {}, []
    for v in pd.unique(values):
        try:
            mapping[v] = parse_location(str(v)).name
        except LocationError:
            bad.append(repr(v))
    if bad:
        raise SelectionError(f"unknown location(s) {_examples(bad)}; expected names like +X:center or -Z:off:+Y")
    return values.map(mapping)


def _check_labels(df: pd.DataFrame) -> None:
    for col in ("hypothesis", "family", "location"):
        n = int(df[col].isna().sum())
        if n:
            raise SelectionError(f"column {col!r} has {n} missing (NaN) value(s)")


def _check_families(df: pd.DataFrame) -> None:
    bad = sorted(set(df["family"]) - set(FAMILIES))
    if bad:
        raise SelectionError(
            f"unknown family/families {_examples(map(repr, bad))}; expected one of {', '.join(FAMILIES)}"
        )
    per_hyp = df.groupby("hypothesis")["family"].nunique()
    mixed = per_hyp[per_hyp > 1].index
    if len(mixed):
        raise SelectionError(f"hypothesis/hypotheses {_examples(map(repr, mixed))} appear with more than one family")


def _check_numbers(df: pd.DataFrame) -> None:
    for col in ("force_n", "depth_mm"):
        values = pd.to_numeric(df[col], errors="coerce")
        bad = ~np.isfinite(values.to_numpy(dtype=float))
        if bad.any():
            where = [f"({h}, {loc})" for h, loc in df.loc[bad, ["hypothesis", "location"]].itertuples(index=False)]
            raise SelectionError(f"column {col!r} has NaN or non-finite value(s) at {_examples(where)}")
        df[col] = values.astype(float)


def _check_duplicates(df: pd.DataFrame) -> None:
    dup = df.duplicated(["hypothesis", "location"], keep="first")
    if dup.any():
        where = [f"({h}, {loc})" for h, loc in df.loc[dup, ["hypothesis", "location"]].itertuples(index=False)]
        raise SelectionError(f"duplicate (hypothesis, location) row(s): {_examples(where)}")


def _check_complete(df: pd.DataFrame) -> None:
    """Every hypothesis needs every location the table covers: E must be a full matrix."""
    full = pd.MultiIndex.from_product([pd.unique(df["hypothesis"]), pd.unique(df["location"])])
    have = pd.MultiIndex.from_frame(df[["hypothesis", "location"]])
    missing = full.difference(have)
    if len(missing):
        where = [f"({h}, {loc})" for h, loc in missing]
        raise SelectionError(f"missing (hypothesis, location) row(s): {_examples(where)}")


def _check_pairs(df: pd.DataFrame) -> None:
    """A grasp squeezes both jaws at once (method.md §1): a covered group needs both locations."""
    present = set(df["location"])
    for g in GROUPS:
        names = [loc.name for loc in g.locations()]
        have = [n for n in names if n in present]
        if len(have) == 1:
            other = next(n for n in names if n not in present)
            raise SelectionError(
                f"location group {g.name} covers only {have[0]}; a grasp squeezes both jaws, so {other} is missing"
            )


def validate_table(table: pd.DataFrame) -> pd.DataFrame:
    """Check a baseline table (see the module docstring) and return a clean copy.

    Raises ``SelectionError`` (a ``ValueError``) naming the problem: a missing column, NaN,
    an unknown location or family, a hypothesis with two families, a duplicate
    (hypothesis, location), a missing (hypothesis, location), or a group with one jaw only.
    """
    if not isinstance(table, pd.DataFrame):
        raise SelectionError(f"the baseline table must be a pandas DataFrame, got {type(table).__name__}")
    missing = [c for c in REQUIRED_COLUMNS if c not in table.columns]
    if missing:
        raise SelectionError(f"baseline table is missing column(s): {', '.join(missing)}")
    if table.empty:
        raise SelectionError("the baseline table has no rows")
    df = table.loc[:, list(REQUIRED_COLUMNS)].copy()
    _check_labels(df)
    df["hypothesis"] = df["hypothesis"].astype(str)
    df["family"] = df["family"].astype(str).str.strip().str.lower()
    df["location"] = _canonical_locations(df["location"])
    _check_families(df)
    _check_numbers(df)
    _check_duplicates(df)
    _check_complete(df)
    _check_pairs(df)
    return df.reset_index(drop=True)


# -- the generalized error and the weights ---------------------------------------------------
def generalized_error(force_n, depth_mm, f_max_n: float, h_flat_mm: float, lambda_h: float = LAMBDA_H) -> np.ndarray:
    """E = ((F_MAX − F_B)/F_ref)² + λ_h² ((h_flat − h_B)/h_ref)², method.md §4.

    The floors F_ref ≥ 0.1 N and h_ref ≥ 1e-4 mm keep E finite for a hypothesis that barely
    resists (F_B ≈ 0) or barely moves (h_B ≈ 0).
    """
    f = np.asarray(force_n, dtype=float)
    h = np.asarray(depth_mm, dtype=float)
    f_ref = np.maximum(np.abs(f), EPS_F)
    h_ref = np.maximum(np.abs(h), EPS_H)
    return ((f_max_n - f) / f_ref) ** 2 + lambda_h**2 * ((h_flat_mm - h) / h_ref) ** 2


def compute_error_matrix(
    table: pd.DataFrame, gripper: Gripper | str, lambda_h: float = LAMBDA_H, *, h_flat_mm: float | None = None
) -> tuple[np.ndarray, list[str], list[str], list[str]]:
    """E[m, ℓ] for every hypothesis and covered location (method.md §4).

    Returns ``(E, hypotheses, families, locations)``: E has shape [n_hyp, n_loc]; hypotheses
    are sorted by name, locations follow ``LOCATIONS`` order (a canonical order makes every
    result independent of the table's row order). F_MAX is the gripper's, h_flat its analytic
    depth unless ``h_flat_mm`` overrides it.
    """
    if not lambda_h >= 0:
        raise SelectionError(f"lambda_h must be ≥ 0, got {lambda_h}")
    g = as_gripper(gripper)
    h_flat = g.h_flat() if h_flat_mm is None else float(h_flat_mm)
    df = validate_table(table)
    hypotheses = sorted(pd.unique(df["hypothesis"]))
    present = set(df["location"])
    locations = [loc.name for loc in LOCATIONS if loc.name in present]
    force = df.pivot(index="hypothesis", columns="location", values="force_n").loc[hypotheses, locations]
    depth = df.pivot(index="hypothesis", columns="location", values="depth_mm").loc[hypotheses, locations]
    family_of = df.drop_duplicates("hypothesis").set_index("hypothesis")["family"]
    E = generalized_error(force.to_numpy(), depth.to_numpy(), g.f_max_n, h_flat, lambda_h)
    return E, hypotheses, [family_of[h] for h in hypotheses], locations


def region_weights(locations) -> np.ndarray:
    """w_reg(ℓ) = C / N_reg(ℓ) with C such that the mean over the given locations is 1.

    N_reg counts the given locations of ℓ's region (center / edge / off): the 6 centers of the
    full set weigh 3, the 48 edge/off locations 0.75, so each region has the same total say.
    """
    kinds = [parse_location(n).kind for n in locations]
    counts = {k: kinds.count(k) for k in KINDS}
    inv = np.array([1.0 / counts[k] for k in kinds])
    return inv / inv.mean()


def location_weights(E: np.ndarray, locations, eps_diff: float = EPS_DIFF) -> np.ndarray:
    """w_loc = w_reg · w_diff rescaled to mean 1 (method.md §4).

    w_diff(ℓ) = clip(s(ℓ) / (median s + ε_diff), 0.5, 2), s(ℓ) the population std (ddof = 0)
    of E[:, ℓ] over hypotheses: locations where the hypotheses disagree count more.
    """
    E = np.asarray(E, dtype=float)
    if E.ndim != 2 or E.shape[1] != len(locations):
        raise SelectionError(f"E has shape {E.shape} but there are {len(locations)} locations")
    if not eps_diff > 0:
        raise SelectionError(f"eps_diff must be > 0 (it guards a zero median), got {eps_diff}")
    s = E.std(axis=0, ddof=DDOF)
    w_diff = np.clip(s / (np.median(s) + eps_diff), *W_DIFF_RANGE)
    w = region_weights(locations) * w_diff
    return w / w.mean()


# -- signatures and the margin ------------------------------------------------------------------
def hypothesis_pairs(families, distinct: str = "family") -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i < j) the margin must separate: different families (default, our
    [choice] in §4) or all distinct hypotheses (the paper's literal "m_i ≠ m_j")."""
    if distinct not in DISTINCT_MODES:
        raise SelectionError(f"distinct must be one of {DISTINCT_MODES}, got {distinct!r}")
    fam = list(families)
    pairs = [(i, j) for i, j in combinations(range(len(fam)), 2) if distinct == "hypothesis" or fam[i] != fam[j]]
    if not pairs:
        what = "two families" if distinct == "family" else "two hypotheses"
        raise SelectionError(f"the margin needs at least {what} to separate, got families {sorted(set(fam))}")
    i, j = np.array(pairs).T
    return i, j


def signatures(E: np.ndarray, weights: np.ndarray, columns) -> np.ndarray:
    """v_m(S) = (w_loc(ℓ) · E[m, ℓ]) for ℓ ∈ S: one row per hypothesis."""
    cols = np.asarray(columns, dtype=int)
    return np.asarray(E, dtype=float)[:, cols] * np.asarray(weights, dtype=float)[cols]


def margin(E, weights, families, columns, *, sigma: float = SIGMA, distinct: str = "family") -> float:
    """margin(S) = min over pairs ‖v_mi(S) − v_mj(S)‖₂ / (√|S| · σ), method.md §4.

    ``columns`` are the location indices of S (|S| counts locations). This is the direct,
    one-set definition; the search scores many sets at once with the same arithmetic.
    """
    cols = np.asarray(columns, dtype=int)
    if cols.size == 0:
        raise SelectionError("the margin of an empty set is undefined")
    i, j = hypothesis_pairs(families, distinct)
    v = signatures(E, weights, cols)
    d = np.linalg.norm(v[i] - v[j], axis=1)
    return float(d.min() / (math.sqrt(cols.size) * sigma))


def group_pair_distances(E, weights, pairs, group_columns) -> np.ndarray:
    """D[p, g] = Σ_{ℓ ∈ g} (w(ℓ)(E[i_p, ℓ] − E[j_p, ℓ]))²: squared distances add over the
    groups of a set, so a set's squared pair distances are one matrix product away."""
    i, j = pairs
    diff = (np.asarray(E)[i] - np.asarray(E)[j]) * np.asarray(weights)
    sq = diff**2
    return np.stack([sq[:, cols].sum(axis=1) for cols in group_columns], axis=1)


# -- scoring many sets at once ----------------------------------------------------------------------
# A set of groups is an int64 bit mask. Group g (in GROUPS order) owns bit n−1−g, so among sets
# of equal size the larger mask is the one whose sorted group indices are lexicographically
# first: tie-breaking by GROUPS order is "larger mask first".
def _bits(n: int) -> np.ndarray:
    return np.left_shift(np.int64(1), np.arange(n - 1, -1, -1, dtype=np.int64))


def _incidence(masks: np.ndarray, bits: np.ndarray) -> np.ndarray:
    return ((masks[:, None] & bits[None, :]) != 0).astype(float)


def _set_margins(masks: np.ndarray, D: np.ndarray, bits: np.ndarray, sigma: float) -> np.ndarray:
    """margin of every set in ``masks`` (vectorised; chunks bound the memory)."""
    out = np.empty(masks.size)
    for start in range(0, masks.size, _CHUNK):
        inc = _incidence(masks[start : start + _CHUNK], bits)
        worst = _squared_distances(inc, D).min(axis=1)  # smallest squared pair distance per set
        n_loc = 2 * inc.sum(axis=1)  # two jaws per group
        out[start : start + _CHUNK] = np.sqrt(np.maximum(worst, 0.0)) / (np.sqrt(n_loc) * sigma)
    return out


def _squared_distances(inc: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Σ_g inc[s, g] · D[p, g], added group by group in GROUPS order. Not ``inc @ D.T``: a BLAS
    product sums in an order that depends on the matrix shape and the CPU, so the same set
    scored in the beam and in the exhaustive search (or on two machines) could differ in the
    last bit, and tied sets swap places. Element-wise IEEE additions in a fixed order give
    every set the same bits wherever it is scored."""
    acc = np.zeros((inc.shape[0], D.shape[0]))
    for g in range(D.shape[1]):
        acc += inc[:, g, None] * D[None, :, g]
    return acc


def _tie_key(m: np.ndarray) -> np.ndarray:
    """Margins rounded to ~12 significant digits, so float noise does not break ties."""
    mant, exp = np.frexp(m)
    return np.ldexp(np.round(mant * 2.0**_TIE_BITS), exp - _TIE_BITS)


def _rank(masks: np.ndarray, margins: np.ndarray) -> np.ndarray:
    """Order: largest margin first, ties to the set earliest in GROUPS order."""
    return np.lexsort((-masks, -_tie_key(margins)))


@lru_cache(maxsize=64)
def _all_masks(n: int, k: int) -> np.ndarray:
    """Every set of k of n groups (cached: both searches and repeated calls reuse it)."""
    combos = np.array(list(combinations(range(n), k)), dtype=np.int64).reshape(-1, k)
    masks = _bits(n)[combos].sum(axis=1)
    masks.flags.writeable = False
    return masks


def _extend(beam: np.ndarray, bits: np.ndarray) -> np.ndarray:
    """Every set of the beam plus one group it lacks, without duplicates."""
    grown = beam[:, None] | bits[None, :]
    fresh = (beam[:, None] & bits[None, :]) == 0
    return np.unique(grown[fresh])


def _axes_probed(masks: np.ndarray, axis_masks: list[int]) -> np.ndarray:
    return sum(((masks & np.int64(a)) != 0).astype(int) for a in axis_masks)


def _count_on_track(k: int, axis_sizes: list[int], identifiability: bool) -> int:
    """How many sets of k groups the search should score at size k (to tell exactness).

    Without the rule: C(n, k). With it, sets that probe min(k, 3) distinct axes: for k < 3 one
    group from each of k axes; for k ≥ 3 sets covering all axes (inclusion–exclusion).
    """
    n = sum(axis_sizes)
    if not identifiability:
        return math.comb(n, k)
    if k < 3:
        return sum(math.prod(c) for c in combinations(axis_sizes, k))
    total = 0
    for r in range(4):
        for lacking in combinations(axis_sizes, r):
            total += (-1) ** r * math.comb(n - sum(lacking), k)
    return total


@dataclass(frozen=True)
class _Level:
    masks: np.ndarray  # the top sets of this size, ranked
    margins: np.ndarray
    exact: bool
    admissible: bool  # with the rule, sets of < 3 groups are only stepping stones


def _scored_all(n, k, D, bits, sigma, scored: dict) -> tuple[np.ndarray, np.ndarray]:
    """All sets of size k with their margins, memoised in ``scored`` so the searches with and
    without the rule score each exhaustive size once."""
    if k not in scored:
        masks = _all_masks(n, k)
        scored[k] = (masks, _set_margins(masks, D, bits, sigma))
    return scored[k]


def _search_levels(D, group_axes, *, sigma, identifiability, max_exhaustive, beam_width, top,
                   scored: dict | None = None) -> dict[int, _Level]:
    """Best sets for every size 1..n (method.md §4 "grow from the empty set").

    A size is enumerated when it has ≤ ``max_exhaustive`` sets; otherwise the previous size's
    ``beam_width`` best sets are grown by one group. With the identifiability rule only sets
    probing min(k, 3) distinct axes are kept: every admissible set (all 3 axes) can be grown
    through such sets (one group per axis first), so the rule loses no reachable set.
    """
    n = len(group_axes)
    bits = _bits(n)
    scored = {} if scored is None else scored
    axis_masks = [int(bits[np.asarray(group_axes) == a].sum()) for a in range(3)]
    axis_sizes = [int(np.sum(np.asarray(group_axes) == a)) for a in range(3)]
    beam = np.zeros(1, dtype=np.int64)  # the empty set
    levels = {}
    for k in range(1, n + 1):
        exhaustive = math.comb(n, k) <= max_exhaustive
        if exhaustive:
            cand, margins = _scored_all(n, k, D, bits, sigma, scored)
        else:
            cand = _extend(beam, bits)
            margins = _set_margins(cand, D, bits, sigma)
        if identifiability:
            keep = _axes_probed(cand, axis_masks) == min(k, 3)
            cand, margins = cand[keep], margins[keep]
        order = _rank(cand, margins)
        cand, margins = cand[order], margins[order]
        exact = exhaustive or cand.size == _count_on_track(k, axis_sizes, identifiability)
        admissible = not identifiability or k >= 3
        levels[k] = _Level(cand[:top], margins[:top], exact, admissible)
        beam = cand[:beam_width]
    return levels


# -- results --------------------------------------------------------------------------------
@dataclass(frozen=True)
class RankedSet:
    groups: tuple[str, ...]
    margin: float

    def to_dict(self) -> dict:
        return {"groups": list(self.groups), "margin": float(self.margin)}


@dataclass(frozen=True)
class SearchResult:
    """One search (with or without the identifiability rule).

    ``selected`` is the smallest admissible set with margin ≥ γ (the largest margin among
    sets of that size) or, if none reaches γ, the best admissible set of any size
    (``reached_threshold`` False). ``selected`` is None only when no admissible set exists
    (with the rule: the table does not probe all three axes).
    """

    identifiability: bool
    selected: tuple[str, ...] | None
    margin: float | None
    reached_threshold: bool
    best_margin_by_size: dict[int, float | None]
    best_set_by_size: dict[int, tuple[str, ...] | None]
    ranked: tuple[RankedSet, ...]  # top sets at the selected size
    ranked_by_size: dict[int, tuple[RankedSet, ...]]
    exact_sizes: tuple[int, ...]
    limiting_pair: tuple[str, str] | None  # the hypotheses closest on the selected set
    note: str = ""

    @property
    def size(self) -> int:
        return len(self.selected) if self.selected else 0

    def to_dict(self) -> dict:
        return {
            "identifiability": self.identifiability,
            "selected": list(self.selected) if self.selected is not None else None,
            "margin": self.margin,
            "size": self.size,
            "n_locations": 2 * self.size,
            "reached_threshold": self.reached_threshold,
            "best_margin_by_size": dict(self.best_margin_by_size),
            "best_set_by_size": {k: list(v) if v is not None else None for k, v in self.best_set_by_size.items()},
            "ranked": [r.to_dict() for r in self.ranked],
            "ranked_by_size": {k: [r.to_dict() for r in v] for k, v in self.ranked_by_size.items()},
            "exact_sizes": list(self.exact_sizes),
            "limiting_pair": list(self.limiting_pair) if self.limiting_pair else None,
            "note": self.note,
        }


@dataclass(frozen=True)
class SelectionResult:
    """Stage 1 outcome: both searches plus the inputs they were scored on.

    The attributes ``selected``, ``margin``, ``best_margin_by_size``, ``ranked`` and
    ``reached_threshold`` read the primary search (with the identifiability rule unless
    ``identifiability=False`` was asked); ``with_identifiability`` and
    ``without_identifiability`` hold each search explicitly.
    """

    with_identifiability: SearchResult
    without_identifiability: SearchResult
    identifiability: bool
    hypotheses: tuple[str, ...]
    families: tuple[str, ...]
    locations: tuple[str, ...]
    error_matrix: np.ndarray = field(repr=False)
    weights: np.ndarray = field(repr=False)
    params: dict = field(default_factory=dict)

    @property
    def primary(self) -> SearchResult:
        return self.with_identifiability if self.identifiability else self.without_identifiability

    @property
    def secondary(self) -> SearchResult:
        return self.without_identifiability if self.identifiability else self.with_identifiability

    selected = property(lambda self: self.primary.selected)
    margin = property(lambda self: self.primary.margin)
    best_margin_by_size = property(lambda self: self.primary.best_margin_by_size)
    ranked = property(lambda self: self.primary.ranked)
    reached_threshold = property(lambda self: self.primary.reached_threshold)

    def to_dict(self) -> dict:
        """JSON-ready: the primary search at top level, the other one under
        ``without_identifiability`` (or ``with_identifiability`` if the rule was off)."""
        other = "without_identifiability" if self.identifiability else "with_identifiability"
        out = self.primary.to_dict()
        out[other] = self.secondary.to_dict()
        out["params"] = dict(self.params)
        out["hypotheses"] = [{"hypothesis": h, "family": f} for h, f in zip(self.hypotheses, self.families)]
        out["location_weights"] = {loc: float(w) for loc, w in zip(self.locations, self.weights)}
        out["error_matrix"] = {
            h: dict(zip(self.locations, map(float, row))) for h, row in zip(self.hypotheses, self.error_matrix)
        }
        return out


def _names(mask: int, names: list[str], bits: np.ndarray) -> tuple[str, ...]:
    return tuple(n for n, b in zip(names, bits.tolist()) if mask & b)


def _choose(levels: dict[int, _Level], gamma: float) -> tuple[int | None, bool]:
    """Smallest admissible size whose best set reaches γ; else the size of the best set."""
    sizes = [k for k, lv in levels.items() if lv.admissible and lv.margins.size]
    for k in sizes:
        if levels[k].margins[0] >= gamma:
            return k, True
    if not sizes:
        return None, False
    keys = _tie_key(np.array([levels[k].margins[0] for k in sizes]))
    return sizes[int(np.argmax(keys))], False  # argmax takes the first (smallest) size on ties


def _limiting_pair(D, pairs, hypotheses, mask, bits) -> tuple[str, str]:
    p = int(np.argmin(D @ _incidence(np.array([mask], dtype=np.int64), bits)[0]))
    return hypotheses[pairs[0][p]], hypotheses[pairs[1][p]]


def _summarise(levels, gamma, group_names, bits, D, pairs, hypotheses, identifiability) -> SearchResult:
    def ranked(lv: _Level) -> tuple[RankedSet, ...]:
        return tuple(RankedSet(_names(int(m), group_names, bits), float(v)) for m, v in zip(lv.masks, lv.margins))

    usable = {k: lv.admissible and lv.masks.size > 0 for k, lv in levels.items()}
    best_margin = {k: float(lv.margins[0]) if usable[k] else None for k, lv in levels.items()}
    best_set = {k: _names(int(lv.masks[0]), group_names, bits) if usable[k] else None for k, lv in levels.items()}
    by_size = {k: ranked(lv) if usable[k] else () for k, lv in levels.items()}
    exact = tuple(k for k, lv in levels.items() if lv.exact)
    k, reached = _choose(levels, gamma)
    if k is None:
        lacking = "every axis X, Y, Z" if identifiability else "any group"
        return SearchResult(identifiability, None, None, False, best_margin, best_set, (), by_size, exact, None,
                            note=f"no admissible set: the table does not probe {lacking}")
    mask = int(levels[k].masks[0])
    note = "" if reached else f"no set reaches gamma = {gamma}; selected the best set of any size"
    return SearchResult(identifiability, best_set[k], best_margin[k], reached, best_margin, best_set, by_size[k],
                        by_size, exact, _limiting_pair(D, pairs, hypotheses, mask, bits), note)


def _check_search_params(sigma, gamma, beam_width, max_exhaustive, top) -> None:
    if not sigma > 0:
        raise SelectionError(f"sigma must be > 0, got {sigma}")
    if not np.isfinite(gamma):
        raise SelectionError(f"gamma must be finite, got {gamma}")
    for name, v in (("beam_width", beam_width), ("top", top)):
        if int(v) < 1:
            raise SelectionError(f"{name} must be ≥ 1, got {v}")
    if int(max_exhaustive) < 0:
        raise SelectionError(f"max_exhaustive must be ≥ 0, got {max_exhaustive}")


def select_minimal_set(
    table: pd.DataFrame,
    gripper: Gripper | str,
    *,
    lambda_h: float = LAMBDA_H,
    sigma: float = SIGMA,
    gamma: float = GAMMA,
    distinct: str = "family",
    identifiability: bool = True,
    eps_diff: float = EPS_DIFF,
    h_flat_mm: float | None = None,
    beam_width: int = BEAM_WIDTH,
    max_exhaustive: int = MAX_EXHAUSTIVE,
    top: int = TOP,
) -> SelectionResult:
    """Stage 1 of method.md §4: the minimal informative set of location groups.

    Sets are unions of the location groups the table covers. Both searches (with and without
    the identifiability rule "every axis probed") always run; ``identifiability`` only picks
    which one the result's top-level attributes report.
    """
    _check_search_params(sigma, gamma, beam_width, max_exhaustive, top)
    E, hypotheses, families, locations = compute_error_matrix(table, gripper, lambda_h, h_flat_mm=h_flat_mm)
    w = location_weights(E, locations, eps_diff)
    pairs = hypothesis_pairs(families, distinct)
    column = {name: c for c, name in enumerate(locations)}
    groups = [g for g in GROUPS if g.locations()[0].name in column]
    group_names = [g.name for g in groups]
    D = group_pair_distances(E, w, pairs, [[column[loc.name] for loc in g.locations()] for g in groups])
    bits = _bits(len(groups))
    searches, scored = {}, {}
    for rule in (True, False):
        levels = _search_levels(D, [g.axis for g in groups], sigma=sigma, identifiability=rule,
                                max_exhaustive=int(max_exhaustive), beam_width=int(beam_width), top=int(top),
                                scored=scored)
        searches[rule] = _summarise(levels, gamma, group_names, bits, D, pairs, hypotheses, rule)
    g = as_gripper(gripper)
    params = {
        "gripper": g.name, "f_max_n": g.f_max_n, "h_flat_mm": g.h_flat() if h_flat_mm is None else float(h_flat_mm),
        "lambda_h": lambda_h, "sigma": sigma, "gamma": gamma, "distinct": distinct,
        "eps_diff": eps_diff, "ddof": DDOF, "w_diff_range": list(W_DIFF_RANGE), "eps_f_n": EPS_F, "eps_h_mm": EPS_H,
        "beam_width": int(beam_width), "max_exhaustive": int(max_exhaustive),
    }
    return SelectionResult(searches[True], searches[False], bool(identifiability), tuple(hypotheses), tuple(families),
                           tuple(locations), E, w, params)

"""The next grasp (issue 20 item 4): which location group to squeeze next, ranked by what one
more grasp of it is expected to tell about the cavity's family and size.

After stage 2 (physics) the posterior over cavities is represented by particles: N draws of a
family by its probability (the pyramid's by its orientation's), and of θ from a normal about
that family's fit with its standard deviations and correlation (an unidentified size,
infinite std: uniform over its feasible range), kept inside the feasible range. A candidate grasp's two readings
are predicted for every particle through the surrogate table and the calibrated measurement
model, and the expected information gain — the mutual information between the readings and
the hypothesis — is estimated by nested Monte Carlo over the same particles:

    I(θ; y) = E_i[ log p(y_i | θ_i) − log mean_j p(y_i | θ_j) ],     y_i ~ p(y | θ_i)
    I(F; y) = E_i[ log mean_{j ∈ F_i} p(y_i | θ_j) − log mean_j p(y_i | θ_j) ]

(F_i: particle i's family, the pyramid's six orientations one family). By the chain rule
I(θ; y) = I(F; y) + I(θ; y | F): the gain about the family plus the gain about the size
within it (the pyramid's orientation counts as size). Groups are ranked by the total,
I(θ; y), in bits; ties by the family's share, then the table's group order.

The stopping rule: a sample is settled when the named family's probability is at least 0.95
and every dimension's 95 % half-width is at most 10 % of the dimension.

Pure numpy over the stage-2 result: the workflow (which calibration, which table) is the
physics model's (``labcore.models.physics_session``), the front end ``labcore.commands.next``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.special import logsumexp, ndtr, ndtri

from .estimation import Observation
from ..core.geometry import MIN_HALF
from ..core.locations import F_MAX, LOCATIONS_BY_NAME, Gripper
from .measurement_model import MeasurementModel
from .physics_estimation import (PhysicsFit, PhysicsResult, PhysicsSettings, family_specs, profiled_scale_offset,
                                 scale_prior, spec_readings, table_error)
from .surrogate import SurrogateTable

DEFAULT_DRAWS = 400
#: [choice] at most this many particles: the nested estimate is N² per group, computed in row
#: chunks (``ROW_CHUNK``), so memory stays ~ ROW_CHUNK·N·2 floats; 5000 is ~2 s a group
MAX_DRAWS = 5000
ROW_CHUNK = 512
#: [the brief's rule] settled: the named family at least this probable ...
STOP_PROBABILITY = 0.95
#: ... and every dimension's 95 % half-width at most this fraction of it
STOP_HALF_WIDTH = 0.10
LN2 = math.log(2.0)
#: gains are compared rounded to this many decimals (bits): Monte Carlo noise far below it
#: must not reorder equal gains from one machine to the next (as ``labcore.core.ties`` for BICs)
GAIN_DECIMALS = 6
#: [choice] two gains closer than this many standard errors of their paired difference are
#: reported as a tie with the first (about a 95 % two-sided level)
TIE_SE = 2.0


@dataclass
class Block:
    """Particles of one family read through one batch of specs (the pyramid: its six
    orientations, ``which`` naming each particle's)."""

    family: str
    specs: tuple
    theta: np.ndarray  # (n, q)
    which: np.ndarray  # (n,) index into specs
    scale: np.ndarray | None = None  # (n,) each particle's profiled common scale s (1: none)


@dataclass
class GroupGain:
    group: str
    gain_family: float  # bits
    gain_size: float  # bits
    #: the Monte Carlo standard error of the gain (bits, the outer mean's): gains closer than
    #: about twice it are not told apart by these particles (more --draws narrow it as 1/√N)
    gain_se: float = 0.0
    #: the first group's gain and this one's differ by less than TIE_SE standard errors of
    #: their (paired) difference: the Monte Carlo estimate does not order them
    tied: bool = False

    @property
    def gain(self) -> float:
        return self.gain_family + self.gain_size

    def to_dict(self) -> dict:
        return {"group": self.group, "gain": self.gain, "gain_family": self.gain_family, "gain_size": self.gain_size,
                "gain_se": self.gain_se, "tied": self.tied}


@dataclass
class NextGrasp:
    """One sample's ranking of the candidate groups and its stopping rule."""

    ranking: list[GroupGain]
    settled: bool
    stop: str  # why settled or not, for a reader
    draws: int
    seed: int
    notes: list[str] = field(default_factory=list)


# -- the stopping rule -----------------------------------------------------------------------
def stopping_rule(result: PhysicsResult) -> tuple[bool, str]:
    """(settled, why): the named family at least ``STOP_PROBABILITY`` probable and every
    reported dimension's 95 % half-width at most ``STOP_HALF_WIDTH`` of it. An unexplained
    sample names no family: never settled."""
    if result.unexplained is not None:
        return False, f"not settled: the readings are unexplained (closest {result.best.family})"
    best = result.best
    why = []
    if best.probability < STOP_PROBABILITY:
        why.append(f"{best.family} p {best.probability:.2f} < {STOP_PROBABILITY:g}")
    for name, rel in _half_widths(best).items():
        if not rel <= STOP_HALF_WIDTH:  # an infinite or NaN width is not settled either
            why.append(f"{name} ±{100 * rel:.1f} %" if math.isfinite(rel) else f"{name} unbounded")
    if why:
        return False, "not settled: " + ", ".join(why)
    return True, (f"settled: {best.family} p {best.probability:.2f}, every dimension within "
                  f"±{100 * STOP_HALF_WIDTH:.0f} %")


def _half_widths(fit: PhysicsFit) -> dict[str, float]:
    """Reported dimension -> 95 % half-width / |value| (half-lengths and full lengths alike)."""
    if fit.spec is None or not fit.spec.params:
        return {}
    names, A = fit.spec.report()
    out = {}
    for name, v in zip(names, A @ fit.theta):
        lo, hi = fit.interval95.get(name, (-math.inf, math.inf))
        out[name] = 0.5 * (hi - lo) / abs(v) if v != 0 else math.inf
    return out


# -- particles ---------------------------------------------------------------------------------
def draw_particles(result: PhysicsResult, table: SurrogateTable, n: int, rng: np.random.Generator) -> list[Block]:
    """N particles of the stage-2 posterior, by family (``_family_weights``) and θ (``_draw_theta``)."""
    weights = _family_weights(result)
    names = list(weights)
    counts = rng.multinomial(n, np.array([weights[k] for k in names]))
    blocks = []
    for fam, count in zip(names, counts):
        if count == 0:
            continue
        if fam == "pyramid":
            blocks.append(_pyramid_block(result, count, rng))
            continue
        fit = result.fits[fam]
        spec = fit.spec or family_specs((fam,), table)[0]
        blocks.append(Block(fam, (spec,), _draw_theta(fit, spec, count, rng), np.zeros(count, int)))
    return blocks


def _family_weights(result: PhysicsResult) -> dict[str, float]:
    """The families' stage-2 probabilities, normalised (a mass that rules out 'none' gave it 0)."""
    p = {k: max(float(v), 0.0) for k, v in result.probabilities().items()}
    total = sum(p.values())
    if total <= 0:  # no weights at all: the named fit alone
        return {result.best.family: 1.0}
    return {k: v / total for k, v in p.items() if v > 0}


def _pyramid_block(result: PhysicsResult, count: int, rng: np.random.Generator) -> Block:
    """The pyramid's particles, each orientation by its BIC probability among the six."""
    probs = result.orientation_probabilities()
    fits = [result.pyramid_fits[k] for k in probs] or [result.fits["pyramid"]]
    p = np.array([probs[k] for k in probs]) if probs else np.ones(1)
    per = rng.multinomial(count, p / p.sum())
    specs = tuple(f.spec for f in fits)
    thetas = [_draw_theta(f, f.spec, c, rng) for f, c in zip(fits, per)]
    which = np.concatenate([np.full(c, k) for k, c in enumerate(per)])
    return Block("pyramid", specs, np.vstack(thetas), which)


def _draw_theta(fit: PhysicsFit, spec, count: int, rng: np.random.Generator) -> np.ndarray:
    """θ (count, q) about ``fit``: each reported dimension (the pyramid's b, c, h) from a
    normal of the fit's std truncated to its feasible range — [choice] truncated, not
    clipped: clipping piles particles on the bounds (M_full's sphere, r = 5.6 ± 12.6 mm, would
    put a third of them at exactly 0.5 mm); an unidentified one (infinite std) uniform over
    the range. The dimensions keep the fit's correlation (a Gaussian copula: correlated
    normals mapped to uniforms, then through each truncated marginal): drawn independently, a
    cube's a and z after one pair fill a square where the data allow only a thin ridge, and a
    repeat of the same grasp then looks informative. Mapped back to θ and held inside the box."""
    q = len(spec.params)
    if q == 0:
        return np.zeros((count, 0))
    names, A = spec.report()
    mean = A @ np.asarray(fit.theta, float)
    lo, hi = (np.asarray(b, float) for b in spec.report_bounds())
    std = np.array([fit.std.get(nm, math.inf) for nm in names], float)
    u = _correlated_uniforms(fit.report_corr, count, q, rng)
    report = np.empty((count, q))
    for k in range(q):
        report[:, k] = _truncated_normal(u[:, k], mean[k], std[k], lo[k], hi[k])
    theta = report @ np.linalg.inv(A).T
    theta = np.clip(theta, spec.lo, spec.hi)
    if spec.family == "pyramid":  # the apex beyond the base, as the fit keeps it
        theta[:, 2] = np.clip(np.maximum(theta[:, 2], theta[:, 1] + MIN_HALF), spec.lo[2], spec.hi[2])
    return theta


def _correlated_uniforms(corr, count: int, q: int, rng: np.random.Generator) -> np.ndarray:
    """(count, q) uniforms whose normal scores have correlation ``corr`` (independent when
    the fit has none); a correlation that is not positive definite (rounding at ±1) is
    clipped to its nearest one by its eigenvalues."""
    z = rng.standard_normal((count, q))
    if corr is None or np.shape(corr) != (q, q) or np.allclose(corr, np.eye(q)):
        return ndtr(z)
    lam, V = np.linalg.eigh(np.asarray(corr, float))
    root = V * np.sqrt(np.clip(lam, 0.0, None))
    z = z @ root.T
    return np.clip(ndtr(z / np.sqrt(np.clip(np.sum(root**2, axis=1), 1e-12, None))), 1e-12, 1 - 1e-12)


def _truncated_normal(u: np.ndarray, mean: float, std: float, lo: float, hi: float) -> np.ndarray:
    """Inverse-CDF draws (uniform ``u``) of N(mean, std²) truncated to [lo, hi]; uniform on
    [lo, hi] when the std is infinite, NaN or wider than the range tells apart."""
    if not (math.isfinite(std) and std > 0):
        return lo + (hi - lo) * u if not math.isfinite(std) else np.full_like(u, min(max(mean, lo), hi))
    a, b = ndtr((lo - mean) / std), ndtr((hi - mean) / std)
    if b - a < 1e-12:  # the fit's value far outside the range (cannot happen inside the box)
        return np.full_like(u, min(max(mean, lo), hi))
    return np.clip(mean + std * ndtri(a + (b - a) * u), lo, hi)


# -- predicted readings ------------------------------------------------------------------------
def jaws_of(group: str) -> tuple[str, str]:
    """The two locations of a group's grasp, + face first ('+X:center', '-X:center')."""
    return f"+{group}", f"-{group}"


def set_scales(blocks: list[Block], result: PhysicsResult, table: SurrogateTable, settings: PhysicsSettings,
               forces=None) -> None:
    """Each particle's common stiffness scale s, profiled on the readings already taken as the
    fit profiles it (``profiled_scale_offset``, the calibrated per-sample error as its prior):
    the sample's own s multiplies the FEM part of every jaw, the next one's too. Without it a
    hypothesis that explains the readings only with s ≠ 1 would predict a repeat far from them."""
    model, obs = result.model, result.observations
    forces = [F_MAX] * len(obs) if forces is None else list(forces)
    meas = np.array([o.depth_mm for o in obs])
    read = {o.location.group.name for o in obs}
    for b in blocks:
        kappa = scale_prior(model, settings, table_error(table, b.family, settings, read))
        if kappa is None or not obs:
            b.scale = np.ones(len(b.theta))
            continue
        reading, _, zero = spec_readings(b.specs, obs, table, model, forces, b.theta, b.which)
        u = profiled_scale_offset((reading - meas) / meas, (reading - zero) / meas, kappa)
        b.scale = 1.0 + u[:, 0]


def predict_group(blocks: list[Block], group: str, result: PhysicsResult, table: SurrogateTable, gripper: Gripper,
                  settings: PhysicsSettings, force_n: float = F_MAX) -> tuple[np.ndarray, np.ndarray]:
    """(mean, sd) (N, 2) of the two readings of one more grasp of ``group`` under each particle.

    Noise per jaw: the calibrated repetition noise σ_r (``rel_sigma``), relative to the reading.
    [choice] The per-jaw model error and the table's interpolation error (σ_sys, in quadrature)
    are systematic: the same cavity squeezed at the same jaw is off by the same amount each
    time. So they are not fresh noise for a jaw already read: under a hypothesis, the new
    reading is Gaussian conditioned on that jaw's old reading y₀ (one shared error e, each
    reading its own σ_r): mean m + k·(y₀ − m), k = σ_sys²/(σ_sys² + σ_r²), variance
    m²σ_r²·(σ_r² + 2σ_sys²)/(σ_r² + σ_sys²); a jaw not yet read gets its own error, m²(σ_r² +
    σ_sys²). Counting it as independent would make a repeat look as informative as a new jaw."""
    model = result.model
    old = {o.location.name: o.depth_mm for o in result.observations}
    jaws = [LOCATIONS_BY_NAME[name] for name in jaws_of(group)]
    obs = [Observation(loc, old.get(loc.name, 1.0), gripper.h_flat()) for loc in jaws]
    means, sds = [], []
    for b in blocks:
        reading, _, zero = spec_readings(b.specs, obs, table, model, [force_n] * 2, b.theta, b.which)
        m = zero + b.scale[:, None] * (reading - zero)  # the particle's own common scale on the FEM part
        mean, sd = _conditioned(m, [old.get(loc.name) for loc in jaws], model,
                                table_error(table, b.family, settings, [group]))
        means.append(mean)
        sds.append(sd)
    return np.vstack(means), np.vstack(sds)


def _conditioned(m: np.ndarray, old: list, model: MeasurementModel, surrogate_error: float):
    """Mean and sd of each jaw's next reading (``predict_group``'s rule), m (N, 2) the model's."""
    r2 = model.rel_sigma**2
    s2 = model.model_rel_error**2 + surrogate_error**2
    mean, sd = m.copy(), m * math.sqrt(r2 + s2)
    k = s2 / (s2 + r2) if s2 + r2 > 0 else 0.0
    for j, y0 in enumerate(old):
        if y0 is not None:
            mean[:, j] = m[:, j] + k * (y0 - m[:, j])
            sd[:, j] = m[:, j] * math.sqrt(r2 * (r2 + 2 * s2) / (r2 + s2)) if r2 + s2 > 0 else 0.0
    return mean, np.maximum(sd, 1e-9)


# -- mutual information ------------------------------------------------------------------------
@dataclass
class Information:
    """A nested Monte Carlo estimate (nats): I(F; y), I(θ; y), and the outer mean's terms of
    I(θ; y), one per particle (their spread is the estimate's standard error)."""

    family: float
    total: float
    terms: np.ndarray

    @property
    def se(self) -> float:
        return float(np.std(self.terms) / math.sqrt(len(self.terms)))


def mutual_information(mean: np.ndarray, sd: np.ndarray, labels: np.ndarray, z: np.ndarray) -> Information:
    """I(F; y) and I(θ; y) by nested Monte Carlo over the particles: y_i = mean_i + sd_i·z_i
    (N, m jaws), log p(y_i | θ_j) Gaussian, independent jaws; ``labels`` (N,) each particle's
    family. The inner means run over every particle, i included (the usual consistent
    estimator; biased upward at small N, by Jensen, alike for every group read on the same
    particles). Vectorised over (i, j) in row chunks: no loop over pairs."""
    n = len(mean)
    labels = np.asarray(labels)
    y = mean + sd * z
    fam_ids = {f: np.flatnonzero(labels == f) for f in dict.fromkeys(labels.tolist())}
    log_n = math.log(n)
    terms, family = np.empty(n), 0.0
    for start in range(0, n, ROW_CHUNK):
        rows = slice(start, min(start + ROW_CHUNK, n))
        L = _log_likelihoods(y[rows], mean, sd)  # (rows, N)
        lse_all = logsumexp(L, axis=1) - log_n
        own = L[np.arange(L.shape[0]), np.arange(rows.start, rows.stop)]
        lse_fam = np.empty(L.shape[0])
        for f, cols in fam_ids.items():  # a loop over the (≤ 5) families, not over particle pairs
            mine = labels[rows] == f
            if mine.any():
                lse_fam[mine] = logsumexp(L[mine][:, cols], axis=1) - math.log(len(cols))
        terms[rows] = own - lse_all
        family += float(np.sum(lse_fam - lse_all))
    return Information(family / n, float(np.mean(terms)), terms)


def _log_likelihoods(y: np.ndarray, mean: np.ndarray, sd: np.ndarray) -> np.ndarray:
    """log p(y_i | θ_j) (rows, N), Gaussian per jaw (the 2π constant dropped: it cancels)."""
    d = (y[:, None, :] - mean[None, :, :]) / sd[None, :, :]
    return -0.5 * np.sum(d * d, axis=2) - np.sum(np.log(sd), axis=1)[None, :]


# -- the ranking -------------------------------------------------------------------------------
def candidate_groups(blocks: list[Block], table: SurrogateTable) -> tuple[list[str], list[str]]:
    """(the table's groups every particle's family can be read at, notes on the others: a
    table whose family lacks a group)."""
    ok, skipped = [], []
    for g in table.groups:
        readable = all(table.supports(sp.family, sp.view(g, 1)[0]) for b in blocks for sp in b.specs)
        (ok if readable else skipped).append(g)
    notes = [f"not ranked: {', '.join(skipped)} (the surrogate cannot read every family of the posterior there)"] \
        if skipped else []
    return ok, notes


def rank_next_grasp(result: PhysicsResult, table: SurrogateTable, gripper: Gripper,
                    settings: PhysicsSettings | None = None, draws: int = DEFAULT_DRAWS, seed: int = 0) -> NextGrasp:
    """The candidate groups of ``table`` ranked by the expected information gain of one more
    grasp (bits, family + size), with the stopping rule's status. Deterministic for a seed:
    every group is scored on the same particles and the same noise draws (common random
    numbers), so their differences are not Monte Carlo noise between groups."""
    if not 0 < draws <= MAX_DRAWS:
        raise ValueError(f"draws must be between 1 and {MAX_DRAWS}, got {draws}")
    settings = settings or PhysicsSettings()
    rng = np.random.default_rng(seed)
    blocks = draw_particles(result, table, draws, rng)
    set_scales(blocks, result, table, settings)
    labels = np.concatenate([[b.family] * len(b.theta) for b in blocks])
    z = rng.standard_normal((len(labels), 2))
    groups, notes = candidate_groups(blocks, table)
    ranking, terms = [], {}
    for g in groups:
        mean, sd = predict_group(blocks, g, result, table, gripper, settings)
        info = mutual_information(mean, sd, labels, z)
        terms[g] = info.terms
        ranking.append(GroupGain(g, max(info.family, 0.0) / LN2, max(info.total - info.family, 0.0) / LN2,
                                 info.se / LN2))
    order = {g: k for k, g in enumerate(groups)}
    ranking.sort(key=lambda r: (-round(r.gain, GAIN_DECIMALS), -round(r.gain_family, GAIN_DECIMALS), order[r.group]))
    notes += _mark_ties(ranking, terms)
    settled, stop = stopping_rule(result)
    if result.unexplained is not None:
        notes.insert(0, f"the readings are unexplained (closest {result.best.family}, p "
                        f"{result.best.probability:.2f}): the gains are over the closest hypotheses' posterior, "
                        "which does not explain them")
    return NextGrasp(ranking, settled, stop, draws, seed, notes)


def _mark_ties(ranking: list[GroupGain], terms: dict[str, np.ndarray]) -> list[str]:
    """Mark the groups whose gain the particles cannot tell from the first's: within
    ``TIE_SE`` standard errors of their difference (paired: the same particles and noise,
    so the error of a difference is far below either gain's own); a note when any is."""
    if not ranking:
        return []
    top = ranking[0]
    for r in ranking[1:]:
        d = (terms[top.group] - terms[r.group]) / LN2
        r.tied = bool(top.gain - r.gain <= TIE_SE * float(np.std(d)) / math.sqrt(len(d)))
    tied = [r.group for r in ranking[1:] if r.tied]
    if not tied:
        return []
    top.tied = True
    return [f"{top.group} and {', '.join(tied)} are within {TIE_SE:g} Monte Carlo standard errors of each other "
            "(paired): these particles do not tell them apart (more --draws, or take either)"]


# -- the adaptive probe's decision (issue 20 item 4) -------------------------------------------
#: [the brief's default] the adaptive probe's budget: at most this many grasps (each with its repetitions)
DEFAULT_MAX_GRASPS = 6


@dataclass
class Decision:
    """One decision of the adaptive probe (``decide``): before grasp ``step``, the ranking of
    the candidate groups, the group chosen (None: the run stops here) and why."""

    step: int  # the grasp this decides, 1 = the first
    ranking: list[GroupGain]
    chosen: str | None
    why: str  # why this group, or why the run stops
    status: str  # the stopping rule's sentence on the readings so far
    settled: bool = False
    family: str | None = None  # stage 2's answer on the readings so far (None before any)
    probability: float | None = None
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0  # stage 2 and the ranking, wall time

    @property
    def stops(self) -> bool:
        return self.chosen is None

    @property
    def answer(self) -> str:
        """Stage 2 on the readings before this grasp, in a few words (for tables)."""
        return "no reading yet" if self.family is None else f"{self.family} p {self.probability:.2f}"

    def to_dict(self) -> dict:
        return {"step": self.step, "chosen": self.chosen, "why": self.why, "status": self.status,
                "settled": self.settled, "family": self.family, "probability": self.probability,
                "ranking": [r.to_dict() for r in self.ranking], "notes": list(self.notes), "seconds": self.seconds}

    @classmethod
    def from_dict(cls, d: dict) -> "Decision":
        ranking = [GroupGain(r["group"], r["gain_family"], r["gain_size"], r.get("gain_se", 0.0), r.get("tied", False))
                   for r in d.get("ranking", [])]
        return cls(int(d["step"]), ranking, d.get("chosen"), d.get("why", ""), d.get("status", ""),
                   bool(d.get("settled")), d.get("family"), d.get("probability"), list(d.get("notes", [])),
                   float(d.get("seconds", 0.0)))


def first_decision(table: SurrogateTable) -> Decision:
    """The first grasp, before any reading: [stated rule] the table's first group. Stage 2
    needs a reading to make a posterior, so there is nothing to rank yet; on a prior symmetric
    in the cube's three axes (every family's sizes exchangeable between axes, the pyramid's six
    apex directions alike) the three centred groups would rank exactly equal, and the table's
    order breaks that tie as ``rank_next_grasp`` does."""
    first = table.groups[0]
    return Decision(1, [], first, f"first grasp: no reading yet, no posterior to rank; {first} is the surrogate "
                                  "table's first group (the centred groups are alike under a prior symmetric in "
                                  "the axes)", "not settled: no reading yet")


def choose(ranking: list[GroupGain], squeezed: dict[str, int]) -> tuple[str, str]:
    """(group, why): the first of the ranking; [choice] but among the groups tied with it
    (within ``TIE_SE`` Monte Carlo standard errors: the particles cannot order them) the one
    squeezed fewest times so far, so a group is repeated only when the design ranks the
    repeat above every new jaw, never on Monte Carlo noise."""
    top = ranking[0]
    pool = [top] + [r for r in ranking[1:] if r.tied]
    pick = min(pool, key=lambda r: squeezed.get(r.group, 0))  # min keeps the ranking's order among equals
    gain = f"{pick.gain:.2f} bits (family {pick.gain_family:.2f}, size {pick.gain_size:.2f})"
    if pick is not top:
        why = (f"{pick.group}: tied with the first, {top.group} (within {TIE_SE:g} Monte Carlo standard errors), "
               f"and squeezed fewer times ({squeezed.get(pick.group, 0)} against {squeezed.get(top.group, 0)}): "
               f"expected gain {gain}")
    else:
        why = f"{pick.group}: the largest expected gain, {gain}"
    n = squeezed.get(pick.group, 0)
    if n:
        rank = "ranked first" if pick is top else "tied with the first"
        why += f"; a repeat (squeezed {n}× already): {rank}, and no group tied with it was squeezed fewer times"
    return pick.group, why


def decide(result: PhysicsResult, table: SurrogateTable, gripper: Gripper, squeezed: dict[str, int],
           max_grasps: int = DEFAULT_MAX_GRASPS, settings: PhysicsSettings | None = None, draws: int = DEFAULT_DRAWS,
           seed: int = 0) -> Decision:
    """The adaptive probe's decision after the grasps ``squeezed`` (group -> times, each with
    its repetitions) whose stage 2 is ``result``: stop when the stopping rule holds, when
    ``max_grasps`` grasps are spent, or when no candidate group is left; else the group
    ``choose`` picks from ``rank_next_grasp``'s ranking (computed in every case: the record
    says what would have come next)."""
    step = sum(squeezed.values()) + 1
    ng = rank_next_grasp(result, table, gripper, settings, draws=draws, seed=seed)
    best = result.best
    family = "unexplained" if result.unexplained is not None else best.family
    out = Decision(step, ng.ranking, None, "", ng.stop, ng.settled, family, best.probability, ng.notes)
    if ng.settled:
        out.why = f"stop: {ng.stop}"
    elif step > max_grasps:
        out.why = f"stop: the budget of {max_grasps} grasp{'s' if max_grasps != 1 else ''} is spent ({ng.stop})"
    elif not ng.ranking:
        out.why = f"stop: no candidate group is left ({ng.stop})"
    else:
        out.chosen, out.why = choose(ng.ranking, squeezed)
    return out

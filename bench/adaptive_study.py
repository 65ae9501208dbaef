"""What adaptive probing buys (issue 20 item 5): three policies on simulated benches, side by side.

Draws ``--n`` cavities across the five families and their ranges (the boxes a third each
ordinary, flat plates and tall columns; the pyramids square-based in six orientations) and
``--outside`` cavities outside the families (ellipsoids, spheres off the centre). Each cavity
gets one simulated bench: E and δ₀ drawn around the calibrated values, the calibrated noise
(as ``bench/estimation_study.py``). A grasp's readings come from the FEM on a FINER mesh than
the surrogate's (``--mesh-scale``, default 0.8 of the default sizes), solved on demand for the
grasps a policy visits and cached (one solve serves every grasp the cube's symmetries make
equivalent); the noise of a jaw's k-th reading is drawn from (seed, cavity, jaw, k), so two
policies that squeeze the same jaw read the same value.

The policies, each estimated by the physics model (calibrated E and δ₀; the estimator does
not know the draws; no masses: what the jaws tell):

- ``fixed``: the three centred grasps (stage 1's six jaws);
- ``adaptive``: ``labcore.stages.next_grasp.decide`` after each grasp, from the stated first
  grasp until the stopping rule holds, no group is left or ``--budget`` grasps are spent;
- ``every``: every group of the surrogate table (all 27 with the shipped tables), on the first
  ``--every`` cavities (the FEM cost).

Printed per policy: the confusion matrix (``unexplained`` a column), families right, median
and 90th percentile of the mean dimension error (family and orientation right), grasps used,
the coverage of the 95 % intervals (sphere/cube/cuboid half-lengths, family right), the
calibration of the named family's probability, and how often the result read unexplained on
the family cavities and on the outside ones, with the test's power on each outside cavity (how
often it can fire there at all: ``fit_test_power``). Families right is also split by how well the
jaws the policy read tell each cavity from the solid cube (``Bench.signal``: the largest
noise-free difference, in per-jaw σ; ``SIGNAL_SIGMA``): below it the cavity reads like the
solid at those jaws, so its misses are what the jaws cannot tell, not what the estimator gets
wrong. Then the FEM cost.

    nice -n 5 python bench/adaptive_study.py [--n 100] [--outside 20] [--every 20] [--budget 6]
                                             [--seed 0] [--workers 2] [--mesh-scale 0.8] [--draws 400]

Cavities run in ``--workers`` processes, one cavity's policies in one process, its FEM solves
serial there (the grasp cache is shared, safe for concurrent writers).
"""

from __future__ import annotations

import argparse
import sys
import time
import zlib
from collections import Counter
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from scipy.stats import chi2, ncx2

from labcore.core.geometry import Cuboid, NoCavity
from labcore.core.locations import F_MAX, GRIPPERS, parse_group, parse_location
from labcore.models.physics_session import builtin_calibration
from labcore.stages import next_grasp
from labcore.stages.estimation import Observation
from labcore.stages.physics_estimation import PhysicsSettings, estimate_physics
from labcore.stages.surrogate import builtin_table
from sim.baseline import Hypothesis, plan_baseline
from sim.mesh import MeshSettings
from sim.response import response_curves
from sim.surrogate_build import SURROGATE_LADDER_N

# the sibling's draws and coverage (one definition)
from estimation_study import UPPER, draw_bench, draw_cavity, draw_outside, interval_coverage
from physics_estimate import mean_dimension_error, print_reliability

FAMILIES = ("none", "sphere", "cube", "cuboid", "pyramid")
FIXED = ("X:center", "Y:center", "Z:center")
GRIPPER = "G20"
POLICIES = ("fixed", "adaptive", "every")
#: [choice] a cavity counts as told from the solid cube by the jaws a policy read when one of
#: their noise-free readings differs from the solid's by at least this many per-jaw σ (noise
#: and model error, as calibrated): below it, no estimator can be expected to name its family
#: from those jaws
SIGNAL_SIGMA = 3.0


# -- the cavities -------------------------------------------------------------------------------
def draw_box(rng) -> Cuboid:
    """[choice] a box a third of the time ordinary (three half-lengths uniform over [4, UPPER −
    1] mm), a third a flat plate (one half-length 3–6 mm, two 12 mm to the bound), a third a
    tall column (two 3–8 mm, one 15 mm to the bound): the shapes six centred jaws confuse."""
    kind = int(rng.integers(3))
    if kind == 0:
        h = rng.uniform(4.0, UPPER - 1.0, 3)
    elif kind == 1:
        h = np.array([rng.uniform(3.0, 6.0), *rng.uniform(12.0, UPPER - 1.0, 2)])
    else:
        h = np.array([*rng.uniform(3.0, 8.0, 2), rng.uniform(15.0, UPPER - 1.0)])
    return Cuboid(*rng.permutation(h).tolist())


def draw_truths(n: int, outside: int, rng) -> list:
    """n cavities cycling through the families (a cuboid from ``draw_box``), then the outside ones."""
    out = []
    for k in range(n):
        fam = FAMILIES[k % len(FAMILIES)]
        out.append(draw_box(rng) if fam == "cuboid" else draw_cavity(fam, rng))
    return out + [draw_outside(k, rng) for k in range(outside)]


# -- one simulated bench ------------------------------------------------------------------------
class Bench:
    """The readings of one cavity on one simulated bench, solved on demand."""

    def __init__(self, truth, index: int, model, seed: int, settings: MeshSettings):
        rng = np.random.default_rng([seed, index])
        self.truth, self.index, self.model, self.seed, self.settings = truth, index, model, seed, settings
        self.e_mpa, self.offset = draw_bench(model, rng)
        self.curves: dict[str, tuple] = {}
        self.fem_seconds = 0.0
        self.solves = 0

    def depths(self, group: str, cavity=None) -> tuple[float, float]:
        """FEM (depth₊, depth₋) at 7.5 N on this bench's E, through the canonical grasp, of
        the bench's cavity (or of ``cavity``)."""
        cavity = self.truth if cavity is None else cavity
        key = (str(cavity), group)
        if key not in self.curves:
            plan = plan_baseline([Hypothesis("c", cavity.family, cavity)], [parse_group(group)])
            (cav, g), entry = plan.solves[0], plan.entries[0]
            t0 = time.perf_counter()
            (curve,) = response_curves([(cav, GRIPPER, g.name)], self.settings, ladder=SURROGATE_LADDER_N, workers=1)
            self.fem_seconds += time.perf_counter() - t0
            self.solves += 1
            self.curves[key] = (curve, entry.swapped)
        curve, swapped = self.curves[key]
        dp, dm, _ = curve.depths_at(F_MAX, self.e_mpa)
        return (float(dm), float(dp)) if swapped else (float(dp), float(dm))

    def signal(self, groups) -> float:
        """How far the cavity's noise-free readings at the jaws of ``groups`` lie from the
        solid cube's on this bench: the largest difference, in per-jaw σ (``jaw_rel_sigma``)."""
        sigma = self.model.jaw_rel_sigma()
        return max(abs(d - d0) / ((d0 + self.offset) * sigma)
                   for g in groups for d, d0 in zip(self.depths(g), self.depths(g, NoCavity())))

    def reading(self, location: str, k: int, depth: float, noise: bool = True) -> float:
        """The k-th reading of a jaw (k = 0, 1, …): its noise fixed by (seed, cavity, jaw, k)."""
        z = np.random.default_rng([self.seed, self.index, zlib.crc32(location.encode()), k]).standard_normal()
        return (depth + self.offset) * (1 + self.model.rel_sigma * float(z) * noise)

    def observations(self, squeezed: list[str], noise: bool = True) -> list[Observation]:
        """One observation per jaw: the median of its readings (``squeezed``: groups in order,
        repeats kept); ``noise=False``: the bench's noise-free readings."""
        values: dict[str, list[float]] = {}
        for g in squeezed:
            dp, dm = self.depths(g)
            for sign, d in (("+", dp), ("-", dm)):
                loc = f"{sign}{g}"
                values.setdefault(loc, []).append(self.reading(loc, len(values.get(loc, [])), d, noise))
        h = GRIPPERS[GRIPPER].h_flat()
        return [Observation(parse_location(loc), float(np.median(v)), h) for loc, v in sorted(values.items())]


# -- the policies -------------------------------------------------------------------------------
def run_cavity(job) -> dict:
    """Every policy on one cavity: {policy: row}, plus the FEM it cost."""
    index, truth, args = job
    table, model = builtin_table(GRIPPER), builtin_calibration().model_for(GRIPPER)
    settings = PhysicsSettings(use_mass=False)
    bench = Bench(truth, index, model, args.seed, MeshSettings().scaled(args.mesh_scale))
    gripper = GRIPPERS[GRIPPER]

    out = {"index": index, "truth": truth, "outside": index >= args.n}

    def estimated(squeezed, noise=True):
        return estimate_physics(bench.observations(squeezed, noise), gripper, table, model, settings)

    def counted(res, squeezed):
        row = summary(res, truth, len(squeezed), bench.signal(squeezed))
        if out["outside"]:
            row["power"] = fit_test_power(estimated(squeezed, noise=False), model.rel_sigma, settings)
        return row

    out["fixed"] = counted(estimated(list(FIXED)), list(FIXED))
    squeezed, decisions = [], []
    decision = next_grasp.first_decision(table)
    while not decision.stops:
        squeezed.append(decision.chosen)
        bench.observations(squeezed)  # the FEM of the grasp first: a decision's time is its own
        t0 = time.perf_counter()
        res = estimated(squeezed)
        decision = next_grasp.decide(res, table, gripper, dict(Counter(squeezed)), args.budget, settings,
                                     draws=args.draws, seed=args.seed)
        decisions.append(time.perf_counter() - t0)
    out["adaptive"] = {**counted(res, squeezed), "groups": squeezed, "decision_s": decisions,
                       "why": decision.why}
    if index < args.every or (out["outside"] and index - args.n < args.every_outside):
        out["every"] = counted(estimated(list(table.groups)), list(table.groups))
    out["fem_s"], out["solves"] = bench.fem_seconds, bench.solves
    return out


def summary(res, truth, grasps: int, signal: float) -> dict:
    """What the study counts of one estimate (``signal``: ``Bench.signal`` of the jaws it read)."""
    best = res.best
    covered, total = interval_coverage(best, truth)
    err = mean_dimension_error(best.cavity, truth) if truth.family in FAMILIES else None
    return {"said": res.family, "closest": best.family, "p": best.probability, "probs": res.probabilities(),
            "error": err if res.unexplained is None else None, "grasps": grasps, "covered": covered,
            "intervals": total, "unexplained": res.unexplained is not None, "signal": signal}


def fit_test_power(noise_free, noise_rel: float, settings: PhysicsSettings) -> float:
    """The chance that the test of fit fires on this cavity at these jaws. The named family's χ²
    on the bench's noise-free readings, λ, is the non-centrality of its χ² under the noise; the
    bench's noise (``noise_rel`` per reading) is a share k = noise²/σ² of the test's σ (noise,
    model and table error), so χ² ≈ k·χ²(ν, λ/k) and the power is P(that > the critical value).
    Near zero when a family member reproduces the readings: no test of fit can tell the cavity
    is outside the families there. (The fit adapting to the noise is counted by ν only.)"""
    test = noise_free.fit_test
    if test is None:
        return float("nan")
    k = min(1.0, (noise_rel / test.sigma_rel) ** 2)
    critical = chi2.isf(settings.fit_level, test.dof)
    return float(ncx2.sf(critical / k, test.dof, max(test.chi2, 1e-12) / k))


# -- the report ---------------------------------------------------------------------------------
def print_policy(name: str, rows: list[dict]) -> None:
    fam_rows = [r for r in rows if not r["outside"] and name in r]
    out_rows = [r for r in rows if r["outside"] and name in r]
    if not fam_rows:
        return
    print(f"\n== {name}: {len(fam_rows)} cavities of the families, {len(out_rows)} outside")
    cols = FAMILIES + ("unexplained",)
    print(f"{'truth':9}" + "".join(f"{f:>12}" for f in cols))
    conf = Counter((r["truth"].family, r[name]["said"]) for r in fam_rows)
    for f in FAMILIES:
        print(f"{f:9}" + "".join(f"{conf[(f, g)]:12d}" for g in cols))
    right = sum(r[name]["said"] == r["truth"].family for r in fam_rows)
    errs = np.array([r[name]["error"] for r in fam_rows if r[name]["said"] == r["truth"].family
                     and r[name]["error"] is not None and r["truth"].family != "none"])
    grasps = np.array([r[name]["grasps"] for r in fam_rows])
    cov = sum(r[name]["covered"] for r in fam_rows), sum(r[name]["intervals"] for r in fam_rows)
    print(f"families right: {right}/{len(fam_rows)} = {100 * right / len(fam_rows):.0f} %")
    cavities = [r for r in fam_rows if r["truth"].family != "none"]
    for told, rs in ((True, [r for r in cavities if r[name]["signal"] >= SIGNAL_SIGMA]),
                     (False, [r for r in cavities if r[name]["signal"] < SIGNAL_SIGMA])):
        if rs:
            k = sum(r[name]["said"] == r["truth"].family for r in rs)
            none = sum(r[name]["said"] == "none" for r in rs)
            print(f"  cavities its jaws tell from the solid by {'≥' if told else '<'} {SIGNAL_SIGMA:g} σ: "
                  f"{k}/{len(rs)} right, {none} read none")
    if len(errs):
        print(f"mean dimension error (family right, n={len(errs)}): median {np.median(errs):.1f} %, "
              f"90th percentile {np.percentile(errs, 90):.1f} %")
    print(f"grasps used: mean {grasps.mean():.2f}, max {grasps.max()}")
    if cov[1]:
        print(f"95 % interval coverage: {cov[0]}/{cov[1]} = {100 * cov[0] / cov[1]:.0f} %")
    un_f = sum(r[name]["unexplained"] for r in fam_rows)
    un_o = sum(r[name]["unexplained"] for r in out_rows)
    print(f"read unexplained: families {un_f}/{len(fam_rows)}"
          + (f", outside {un_o}/{len(out_rows)}" if out_rows else ""))
    if out_rows:
        power = np.array([r[name]["power"] for r in out_rows])
        print(f"  outside: the test's power at the jaws read (noise-free χ² of the named family as the non-centrality)"
              f": mean {np.nanmean(power):.2f}, ≥ 0.5 on {int(np.sum(power >= 0.5))}/{len(out_rows)}; "
              f"below 0.5 a family member reproduces the readings within the noise")
    print_reliability([(r[name]["said"] == r["truth"].family, r[name]["p"], r[name]["probs"], r["truth"].family)
                       for r in fam_rows if not r[name]["unexplained"]], FAMILIES)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=100, help="cavities of the families")
    ap.add_argument("--outside", type=int, default=20, help="cavities outside the families")
    ap.add_argument("--every", type=int, default=20, help="family cavities the every-group policy runs on")
    ap.add_argument("--every-outside", type=int, default=0, help="outside cavities it runs on")
    ap.add_argument("--budget", type=int, default=next_grasp.DEFAULT_MAX_GRASPS)
    ap.add_argument("--draws", type=int, default=next_grasp.DEFAULT_DRAWS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--mesh-scale", type=float, default=0.8)
    args = ap.parse_args(argv)
    truths = draw_truths(args.n, args.outside, np.random.default_rng(args.seed))
    jobs = [(k, t, args) for k, t in enumerate(truths)]
    t0, rows = time.perf_counter(), []
    with ProcessPoolExecutor(args.workers) as pool:
        for r in pool.map(run_cavity, jobs):
            rows.append(r)
            a = r["adaptive"]
            print(f"[{len(rows)}/{len(jobs)}] {str(r['truth'])[:58]:58} fixed {r['fixed']['said']:11} "
                  f"adaptive {a['said']:11} ({a['grasps']}: {', '.join(a['groups'])})", flush=True)
    wall = time.perf_counter() - t0
    for name in POLICIES:
        print_policy(name, rows)
    dec = np.concatenate([r["adaptive"]["decision_s"] for r in rows])
    print(f"\none decision (stage 2 on the readings so far, the ranking and the rule), {len(dec)} of them: median "
          f"{np.median(dec):.2f} s, max {dec.max():.2f} s")
    fem = sum(r["fem_s"] for r in rows)
    print(f"FEM: {sum(r['solves'] for r in rows)} grasps read ({fem:.0f} s in the workers, cached ones included), "
          f"{wall:.0f} s wall on {args.workers} processes, mesh scale {args.mesh_scale:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

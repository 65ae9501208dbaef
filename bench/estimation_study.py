"""Estimation study beyond five cubes (issue 11): physics vs influence on simulated benches.

Draws ``--n`` cavities across the five families and their feasible ranges (the pyramid:
square bases, six orientations), simulates the centred grasps with the FEM on a FINER mesh
than the surrogate's (``--mesh-scale``, default 0.8 of the default sizes), and turns the FEM
depths into bench readings with E, δ₀ and noise drawn around the calibrated values:

    reading = depth_FEM(θ; E_k, 7.5 N) + δ₀,k,   × (1 + σ·N(0, 1)) per jaw

E_k ~ E_cal·exp(0.05·N), δ₀,k ~ δ₀,cal + 0.05 mm·N, σ = the calibrated relative noise.
Each simulated bench is estimated by the physics model (calibrated E, δ₀: the estimator
does not know the draws) and by the influence model without masses. Printed: confusion
matrices, mean dimension errors per family, and the coverage of the 95 % intervals.

``--outside K`` adds K cavities outside the families (issue 20 item 1): ellipsoids with three
distinct semi-axes and spheres off the centre, drawn feasible. For the family cavities and for
those, the study prints how often the physics model's absolute test of fit
(``physics_estimation.misfit_test``) fails at the levels 0.01, 0.05 and 0.1 (read off each
fit's p-value: one run serves every level), and how often the result read ``unexplained``
at the default level: on the families it should fire at about the level, outside them on most.

``--mass`` gives the physics model each cavity's weighed mass as well (the tool's default when a
sample table has one): the silicone's volume L³ − V at a density drawn ±2 % about the nominal
1.05 g/cm³, rounded to the gram, as the weighing's stated uncertainty says.

    python bench/estimation_study.py [--n 50] [--outside 20] [--mass] [--seed 0] [--workers 2] [--mesh-scale 0.8] [--correct]

``--correct`` runs stage 3 (``labcore.stages.physics_correction``: Gauss–Newton on θ with FEM
residuals on the default mesh, the better fit kept) on every physics estimate of the right
family and prints its dimension errors beside stage 2's: stage 3 validated on cavities with
the truth known, read through another mesh than its own.

Cost: one response curve per unique grasp (2–3 per cavity) on the finer mesh, cached; with
``--correct``, 1–3 default-mesh grasps per Gauss–Newton step (about 15 minutes for n = 50 on
2 cores, the first time).
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter

import numpy as np

from labcore.stages.estimation import EstimationSettings, Observation, estimate
from labcore.core.geometry import HALF_SIDE, W_MIN, CubeCavity, Cuboid, Ellipsoid, NoCavity, Pyramid, Sphere
from labcore.core.locations import DENSITY_G_PER_MM3, GRIPPERS, parse_group, parse_location
from labcore.core.weighing import DENSITY_RTOL
from labcore.models.physics_session import builtin_calibration, fit_report
from labcore.stages.physics_estimation import PhysicsSettings, estimate_physics
from labcore.stages.surrogate import builtin_table
from sim.baseline import Hypothesis, plan_baseline
from sim.mesh import MeshSettings
from sim.response import response_curves
from sim.surrogate_build import SURROGATE_LADDER_N

from labcore.stages.physics_correction import correct_physics
from physics_estimate import correction_simulator, mean_dimension_error, print_reliability  # the sibling's (one definition)

FAMILIES = ("none", "sphere", "cube", "cuboid", "pyramid")
GROUPS = ("X:center", "Y:center", "Z:center")
UPPER = HALF_SIDE - W_MIN
FIT_LEVELS = (0.01, 0.05, 0.1)



def report(done: int, total: int, label: str) -> None:
    """FEM progress on stderr, one line per finished grasp."""
    print(f"  [{done}/{total}] {label}", file=sys.stderr, flush=True)

def draw_cavity(family: str, rng) -> object:
    """A feasible cavity of ``family``, half-lengths uniform over [4, UPPER − 1] mm."""
    def u():
        return float(rng.uniform(4.0, UPPER - 1.0))

    if family == "none":
        return NoCavity()
    if family == "sphere":
        return Sphere(u())
    if family == "cube":
        return CubeCavity(u(), u())
    if family == "cuboid":
        return Cuboid(u(), u(), u())
    b = u()
    t_base = float(rng.uniform(-UPPER, UPPER - 10.0))
    t_apex = float(rng.uniform(t_base + 8.0, UPPER))
    axis, sign = int(rng.integers(3)), int(rng.choice((-1, 1)))
    return Pyramid(c=sign * t_base, b1=b, b2=b, h=t_apex - t_base, axis=axis, sign=sign)


def draw_outside(k: int, rng) -> object:
    """A feasible cavity outside the families: even k an ellipsoid whose three semi-axes differ
    by at least 25 % pairwise (no sphere), odd k a sphere whose centre is 5 mm or more off on
    one or two axes (the centred grasps see it asymmetrically)."""
    while True:
        if k % 2 == 0:
            a = np.sort(rng.uniform(5.0, UPPER - 1.0, 3))
            if a[1] < 1.25 * a[0] or a[2] < 1.25 * a[1]:
                continue
            cav = Ellipsoid(*rng.permutation(a).tolist())
        else:
            r = float(rng.uniform(5.0, 14.0))
            shift = np.zeros(3)
            axes = rng.choice(3, size=int(rng.integers(1, 3)), replace=False)
            shift[axes] = rng.choice((-1, 1), size=len(axes)) * rng.uniform(5.0, UPPER - 1.0 - r, size=len(axes))
            cav = Sphere(r, tuple(float(v) for v in shift))
        if (cav.constraints() <= 0).all():
            return cav


def simulate(cavities, settings, workers) -> list[dict]:
    """FEM depths (E0 curves) of every cavity's centred grasps: group -> curve, jaws swapped."""
    hyps = [Hypothesis(f"c{k}", c.family, c) for k, c in enumerate(cavities)]
    plan = plan_baseline(hyps, [parse_group(g) for g in GROUPS])
    curves = response_curves([(c, "G20", g.name) for c, g in plan.solves], settings, ladder=SURROGATE_LADDER_N,
                             workers=workers, progress=report)
    out = [dict() for _ in cavities]
    for e in plan.entries:
        out[int(e.hypothesis[1:])][e.group] = (curves[e.solve], e.swapped)
    return out


def draw_bench(model, rng) -> tuple[float, float]:
    """(E, δ₀) of one simulated bench, drawn around the calibrated values: E·exp(0.05·N),
    δ₀ + 0.05 mm·N."""
    e_k = model.e_mpa * float(np.exp(0.05 * rng.standard_normal()))
    return e_k, model.offset_mm + 0.05 * float(rng.standard_normal())


def bench_readings(sim: dict, model, rng) -> list[Observation]:
    """One simulated bench: E and δ₀ drawn around the calibrated values, the calibrated noise."""
    e_k, d_k = draw_bench(model, rng)
    return readings(sim, e_k, d_k, model.rel_sigma, rng)


def weighed(truth, use: bool, rng) -> float | None:
    """The cube's weighed mass, g (None unless ``use``): the silicone's volume at a density
    drawn within the weighing's stated ±2 %, to the whole gram."""
    if not use:
        return None
    density = DENSITY_G_PER_MM3 * (1 + DENSITY_RTOL * float(rng.standard_normal()))
    return float(round(density * ((2 * HALF_SIDE) ** 3 - truth.volume())))


def _test_row(res) -> tuple[float, bool, str | None]:
    """(p-value of the named fit's absolute test, read unexplained, the unexplained kind)."""
    p = res.fit_test.p_value if res.fit_test is not None else float("nan")
    return p, res.unexplained is not None, res.unexplained.kind if res.unexplained is not None else None


def print_fit_tests(tests: dict, level: float) -> None:
    """How often the absolute test of fit fails, per set of cavities and level."""
    print("\nphysics, absolute test of the named family's fit (issue 20 item 1): how often it fails")
    for name, rows in tests.items():
        if not rows:
            continue
        p = np.array([r[0] for r in rows])
        rates = ", ".join(f"level {a:g}: {int((p < a).sum())}/{len(p)} = {100 * np.mean(p < a):.0f} %"
                          for a in FIT_LEVELS)
        kinds = Counter(r[2] for r in rows if r[1])
        print(f"  {name:9} {rates}; read unexplained at the default level {level:g}: "
              f"{sum(kinds.values())}/{len(rows)} ({dict(kinds) or 'none'})")


def interval_coverage(fit, truth) -> tuple[int, int]:
    """(covered, intervals): how many of the fit's 95 % intervals of the sphere/cube/cuboid
    half-lengths hold the truth, when the family is right (none and the pyramid: none counted)."""
    if fit.family != truth.family or truth.family in ("none", "pyramid"):
        return 0, 0
    names, _ = fit_report(fit)
    true_vals = dict(zip(truth.PARAMS, truth.params()))
    inside = [fit.interval95[nm][0] <= true_vals[nm] <= fit.interval95[nm][1]
              for nm in names if nm in true_vals and nm in fit.interval95]
    return sum(inside), len(inside)


def readings(sim: dict, e_mpa: float, offset: float, sigma: float, rng) -> list[Observation]:
    obs = []
    for g in GROUPS:
        curve, swapped = sim[g]
        dp, dm, _ = curve.depths_at(7.5, e_mpa)
        if swapped:
            dp, dm = dm, dp
        for s, d in (("+", dp), ("-", dm)):
            v = (float(d) + offset) * (1 + sigma * rng.standard_normal())
            obs.append(Observation(parse_location(f"{s}{g[0]}:center"), v, GRIPPERS["G20"].h_flat()))
    return obs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--outside", type=int, default=0, help="cavities outside the families (ellipsoids, off-centre spheres)")
    ap.add_argument("--mass", action="store_true", help="physics: each cavity's weighed mass too (drawn, ±2 %% density)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--mesh-scale", type=float, default=0.8)
    ap.add_argument("--selection", choices=("robust", "gaussian", "huber"), default=PhysicsSettings.selection,
                    help="the physics model's family selection (PhysicsSettings.selection)")
    ap.add_argument("--no-common-scale", action="store_true", help="physics: no profiled common stiffness scale")
    ap.add_argument("--correct", action="store_true",
                    help="stage 3 on the physics estimates of the right family (FEM, default mesh)")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    settings = PhysicsSettings(selection=args.selection, common_scale=not args.no_common_scale)
    model = builtin_calibration().model_for("G20")
    table = builtin_table("G20")
    fams = [FAMILIES[k % len(FAMILIES)] for k in range(args.n)]
    truths = [draw_cavity(f, rng) for f in fams]
    outside = [draw_outside(k, rng) for k in range(args.outside)]
    sims = simulate(truths + outside, MeshSettings().scaled(args.mesh_scale), args.workers)
    sims, outside_sims = sims[: len(truths)], sims[len(truths):]
    conf = {m: Counter() for m in ("physics", "influence")}
    errs = {m: {f: [] for f in FAMILIES} for m in conf}
    covered, total, to_correct, orient, orient_p, named, missed = 0, 0, [], [], [], [], []
    tests = {"families": [], "outside": []}  # (p of the named fit's test, read unexplained, kind)
    for truth, sim in zip(truths, sims):
        obs = bench_readings(sim, model, rng)
        res = estimate_physics(obs, GRIPPERS["G20"], table, model, settings, mass_g=weighed(truth, args.mass, rng))
        tests["families"].append(_test_row(res))
        phys = res.best
        named.append((phys.family == truth.family, phys.probability, res.probabilities(), truth.family))
        if phys.family == "none" and truth.family != "none":
            missed.append((truth, res.sphere_limit_mm))
        if truth.family == "pyramid" and phys.family == "pyramid":
            orient.append((phys.cavity.axis, phys.cavity.sign) == (truth.axis, truth.sign))
            orient_p.append(res.orientation_probabilities().get(truth.orientation, 0.0))
        infl = estimate(obs, GRIPPERS["G20"], EstimationSettings(use_mass=False)).best
        # the physics column is what the result names ('unexplained' included); errors: the closest fit
        for name, est, said in (("physics", phys.cavity, res.family), ("influence", infl.cavity, infl.cavity.family)):
            conf[name][(truth.family, said)] += 1
            err = mean_dimension_error(est, truth) if truth.family != "none" else None
            if err is not None:
                errs[name][truth.family].append(err)
        if phys.q and mean_dimension_error(phys.cavity, truth) is not None:  # right family (and orientation)
            to_correct.append((truth, phys, obs))
        c, n = interval_coverage(phys, truth)
        covered, total = covered + c, total + n
    for truth, sim in zip(outside, outside_sims):
        res = estimate_physics(bench_readings(sim, model, rng), GRIPPERS["G20"], table, model, settings,
                               mass_g=weighed(truth, args.mass, rng))
        tests["outside"].append(_test_row(res))
        print(f"  outside: {str(truth)[:60]:60} -> {res.family} (closest {res.best.family}, "
              f"test p {tests['outside'][-1][0]:.2g})", flush=True)
    for name in conf:
        print(f"\n{name}: confusion (rows truth, columns estimate)")
        cols = FAMILIES + ("unexplained",)
        print(f"{'':9}" + "".join(f"{f:>12}" for f in cols))
        for f in FAMILIES:
            print(f"{f:9}" + "".join(f"{conf[name][(f, g)]:12d}" for g in cols))
        right = sum(conf[name][(f, f)] for f in FAMILIES)
        print(f"families right: {right}/{args.n}; mean dimension error per family (family right): "
              + ", ".join(f"{f} {np.mean(v):.1f} % (n={len(v)})" for f, v in errs[name].items() if v))
    print("\nphysics, ", end="")
    print_reliability(named, FAMILIES)
    print_fit_tests(tests, settings.fit_level)
    if missed:
        print("physics, cavities read as none, their volume against the sphere the estimate said it cannot exclude:")
        for truth, limit in missed:
            sphere = "no limit (the smallest sphere is ruled out)" if limit is None else \
                f"r ≤ {limit:.1f} mm, {4 / 3 * np.pi * limit ** 3:7.0f} mm³"
            print(f"  {str(truth)[:70]:70} {truth.volume():7.0f} mm³  vs  {sphere}")
    if orient:
        print(f"\nphysics, pyramids named: orientation right {sum(orient)}/{len(orient)}; the probability it gave the "
              f"true orientation: {', '.join(f'{p:.2f}' for p in orient_p)} (a pyramid's dimension error counts only "
              "with its orientation right)")
    if total:
        print(f"\nphysics 95 % interval coverage (sphere/cube/cuboid half-lengths): {covered}/{total} "
              f"= {100 * covered / total:.0f} %")
    if args.correct:
        print_corrections(to_correct, table, model, args.workers)
    return 0


def print_corrections(cases, table, model, workers: int) -> None:
    """Stage 3 on each (truth, physics fit, readings): the mean dimension error before and
    after per family, how often the correction was kept, and its steps refused."""
    sim, _ = correction_simulator(model, workers, report)
    rows = {}
    for truth, fit, obs in cases:
        corr = correct_physics(fit, obs, GRIPPERS["G20"], table, model, sim)
        before, after = mean_dimension_error(fit.cavity, truth), mean_dimension_error(corr.cavity, truth)
        print(f"  {str(truth)[:60]:60} {fit.family}: {before if before is None else round(before, 2)} → "
              f"{after if after is None else round(after, 2)} % ({corr.kept}, FEM misfit {corr.misfit_text()}, "
              f"{len(corr.steps)} steps, {corr.refused} refused)", flush=True)
        if before is not None:
            rows.setdefault(truth.family, []).append((before, after, corr.kept == "corrected"))
    print("\nstage 3 (physics correction, FEM default mesh) on the estimates of the right family: "
          "mean dimension error stage 2 → corrected, per family (kept corrected / n)")
    for fam, v in rows.items():
        b, a, k = (np.array(x) for x in zip(*v))
        print(f"  {fam:8} {b.mean():6.1f} → {a.mean():6.1f} %  (median {np.median(b):.1f} → {np.median(a):.1f}; "
              f"better {int((a < b - 1e-9).sum())}, worse {int((a > b + 1e-9).sum())}; kept {int(k.sum())}/{len(v)})")
    print(f"FEM curves read {sim.curves_solved} (cached or solved)")


if __name__ == "__main__":
    sys.exit(main())

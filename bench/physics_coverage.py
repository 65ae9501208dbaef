"""Coverage of the physics model's 95 % intervals on simulated held-out cavities (issue 11).

No FEM: each case draws a cavity inside the table's FEM support, takes the surrogate's
readings of it under the calibrated measurement model as the noise-free truth, and perturbs
every reading by independent relative errors of the sizes the calibration and the table
measured: the model error common to a sample's jaws (FEM vs bench, ``sample_rel_error``:
one relative scale per cube) and, independently per jaw, the per-jaw model error, the table's
interpolation error and the repetition noise (``rel_sigma``). Stage 2 then fits the true family (the
pyramid: its true orientation) and the script counts how often each reported dimension's
95 % interval holds the truth; also the family named by BIC. Run twice: with the model and
table error terms in the intervals (the estimator as shipped) and without them (repetition
noise only: what the intervals were before), on the same draws. Then the three family-selection criteria (huber, robust and gaussian BIC) on
clean readings and with one inconsistent jaw per case. Last, the family probabilities
against how often the family they name is right (the solid cube among the benches).

What this cannot check: model errors of another shape than these (a jaw-specific FEM bias,
the pyramid's ±Y pair) or the FEM's own bias; the FEM study (bench/estimation_study.py) does.

    python bench/physics_coverage.py [--n 30] [--seed 1] [--selection huber|robust|gaussian]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import numpy as np

from labcore.stages.estimation import Observation
from labcore.core.geometry import CubeCavity, Cuboid, NoCavity, Pyramid, Sphere
from labcore.core.locations import F_MAX, GRIPPERS, parse_location
from labcore.stages.physics_estimation import PhysicsSettings, estimate_physics, surrogate_rel_error
from labcore.models.physics_session import builtin_calibration, fit_report
from labcore.stages.surrogate import builtin_table
from physics_estimate import print_reliability  # the sibling bench script's (one definition)

G20 = GRIPPERS["G20"]
FAMILIES = ("sphere", "cube", "cuboid", "pyramid")


def table_tops(table) -> dict:
    """Each table family's top node (mm) of its first parameter: what ``draw`` stays under."""
    return {f: table.families[f]["levels"][0][-1] for f in table.families}


def draw(family: str, top: dict, rng):
    """A cavity with half-lengths in [4 mm, the table's top node − 0.5 mm]."""
    def u(fam):
        return float(rng.uniform(4.0, top[fam] - 0.5))

    if family == "sphere":
        return Sphere(u("sphere"))
    if family == "cube":
        return CubeCavity(u("cuboid"), u("cuboid"))
    if family == "cuboid":
        return Cuboid(u("cuboid"), u("cuboid"), u("cuboid"))
    b = u("pyramid")
    t_base = float(rng.uniform(-20.0, 10.0))
    t_apex = float(rng.uniform(t_base + 8.0, 22.0))
    axis, sign = int(rng.integers(3)), int(rng.choice((-1, 1)))
    return Pyramid(c=sign * t_base, b1=b, b2=b, h=t_apex - t_base, axis=axis, sign=sign)


def readings(cavity, table, model, sigma_rel, sample_rel, rng):
    obs = []
    common = sample_rel * rng.standard_normal()
    for a in "XYZ":
        dp, dm, _ = table.depths(cavity, f"{a}:center", F_MAX, model.e_mpa)
        for s, d in (("+", dp), ("-", dm)):
            v = float(model.measured_depth(d, F_MAX)) * (1 + common + sigma_rel * rng.standard_normal())
            obs.append(Observation(parse_location(f"{s}{a}:center"), v, G20.h_flat()))
    return obs


def truth_dims(cavity) -> dict:
    """The reported dimensions (half-lengths; the pyramid b, c, h) of a true cavity."""
    if cavity.family == "pyramid":
        return {"b": cavity.b1, "c": cavity.c, "h": cavity.h}
    if cavity.family == "cube":
        return {"s": cavity.s, "z": cavity.z}
    return dict(zip({"sphere": ("r",), "cuboid": ("ax", "ay", "az")}[cavity.family], cavity.params()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=30, help="cavities per family")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--selection", choices=("huber", "robust", "gaussian"), default=PhysicsSettings.selection,
                    help="family selection criterion (default: the estimator's)")
    args = ap.parse_args(argv)
    table, model = builtin_table("G20"), builtin_calibration().model_for("G20")
    surr = surrogate_rel_error(table)
    sigma = model.jaw_rel_sigma(surr)
    top = table_tops(table)
    print(f"G20 table, calibrated model: common to a sample {100 * model.sample_rel_error:.1f} %; per jaw: "
          f"repetition {100 * model.rel_sigma:.1f} %, model {100 * model.model_rel_error:.1f} %, table "
          f"{100 * surr:.1f} % -> {100 * sigma:.1f} %; "
          f"{args.n} cavities per family; load {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    before = dataclasses.replace(model, model_rel_error=0.0, sample_rel_error=0.0)
    variants = {"noise only (before)": (before, PhysicsSettings(surrogate_error=0.0, selection=args.selection)),
                "noise + model + table": (model, PhysicsSettings(selection=args.selection))}
    rng = np.random.default_rng(args.seed)
    cases = [(f, draw(f, top, rng)) for f in FAMILIES for _ in range(args.n)]
    data = [readings(c, table, model, sigma, model.sample_rel_error, rng) for _, c in cases]
    t0 = time.perf_counter()
    for label, (m, settings) in variants.items():
        hit, tot, right = {f: 0 for f in FAMILIES}, {f: 0 for f in FAMILIES}, {f: 0 for f in FAMILIES}
        widths = {f: [] for f in FAMILIES}
        for (fam, cav), obs in zip(cases, data):
            res = estimate_physics(obs, G20, table, m, settings)
            right[fam] += res.best.family == fam
            fit = res.pyramid_fits[cav.orientation] if fam == "pyramid" else res.fits[fam]
            names = fit_report(fit)[0]
            truth = truth_dims(cav)
            for k in names:
                lo, hi = fit.interval95[k]
                hit[fam] += lo <= truth[k] <= hi
                tot[fam] += 1
                widths[fam].append(hi - lo)
        print(f"\n{label}:")
        for f in FAMILIES:
            print(f"  {f:8} coverage {hit[f]:3d}/{tot[f]:3d} = {100 * hit[f] / tot[f]:5.1f} % (goal 95 %), "
                  f"median 95 % width {np.median(widths[f]):5.2f} mm, family right {right[f]}/{args.n}")
        h, n = sum(hit.values()), sum(tot.values())
        print(f"  all      coverage {h}/{n} = {100 * h / n:.1f} %")
    selection_check(table, model, surr, args.n, np.random.default_rng(args.seed + 1))
    probability_check(table, model, surr, args.n, np.random.default_rng(args.seed + 2))
    print(f"\n{time.perf_counter() - t0:.1f} s")
    return 0


def selection_check(table, model, surr, n, rng) -> None:
    """Families (and pyramid orientations) right under each selection criterion, on clean
    readings (per-jaw noise only) and with one jaw per case made inconsistent (× 0.6–0.75 or
    × 1.35–1.6, a pair like the G20 pyramid's ±Y that no model fits)."""
    top = table_tops(table)
    sigma = model.jaw_rel_sigma(surr)
    print("\nselection criteria, families right (pyramid orientation right of pyramids named):")
    for outlier in (False, True):
        cases = []
        for fam in FAMILIES:
            for _ in range(n):
                cav = draw(fam, top, rng)
                obs = readings(cav, table, model, sigma, 0.0, rng)
                if outlier:
                    k = int(rng.integers(len(obs)))
                    f = float(rng.uniform(0.6, 0.75) if rng.random() < 0.5 else rng.uniform(1.35, 1.6))
                    obs[k] = Observation(obs[k].location, obs[k].depth_mm * f, obs[k].baseline_mm)
                cases.append((fam, cav, obs))
        for sel in ("huber", "robust", "gaussian"):
            right = {f: 0 for f in FAMILIES}
            named = oriented = 0
            for fam, cav, obs in cases:
                best = estimate_physics(obs, G20, table, model, PhysicsSettings(selection=sel)).best
                right[fam] += best.family == fam
                if fam == "pyramid" and best.family == "pyramid":
                    named += 1
                    oriented += best.cavity.orientation == cav.orientation
            print(f"  {'one inconsistent jaw' if outlier else 'clean':20} {sel:8} "
                  + ", ".join(f"{f} {v}/{n}" for f, v in right.items())
                  + f"; total {sum(right.values())}/{len(cases)}; orientation {oriented}/{named}")


def probability_check(table, model, surr, n, rng) -> None:
    """Whether the family probabilities can be taken at their word: ``n`` benches per family,
    the solid cube among them, readings with every error term above (a sample's common
    model error included), the named family's probability against how often it was right."""
    top = table_tops(table)
    sigma = model.jaw_rel_sigma(surr)
    rows = []
    for fam in ("none",) + FAMILIES:
        for _ in range(n):
            cav = NoCavity() if fam == "none" else draw(fam, top, rng)
            res = estimate_physics(readings(cav, table, model, sigma, model.sample_rel_error, rng), G20, table, model)
            rows.append((res.best.family == fam, res.best.probability, res.probabilities(), fam))
    print("\nfamily probabilities (BIC weights, degenerate fits weighed):")
    print_reliability(rows, ("none",) + FAMILIES)


if __name__ == "__main__":
    sys.exit(main())

"""Acceptance of the physics-based stage 2 on the built-in G20 example, depths only (issue 11).

For each reference cube: the family the physics model names (with its BIC probability), the
dimensions with 95 % intervals, and the mean dimension error per cube — the mean over its
dimensions of |estimate − truth| / truth (sphere r; cube a, z; cuboid x, y, z; pyramid
base, height, offset) — beside the paper's corrected minimal-set values (sphere 9.6 %,
cuboid 10.1 %, cube 0.25 %, pyramid 26.6 %) and beside the influence model without masses.

The measurement model is the built-in calibration, fitted on M_full and M_sphere only; the
other three cubes are held out. Also printed: wall time per sample (median of repeats); where
the pyramid is chosen, its six orientations (robust BIC, probability, θ, each jaw's residual
and Huber weight) and the result's warnings; and a parametric bootstrap of the intervals
(readings perturbed per jaw by the σ the intervals assume and, in the second table, by the
model error common to a sample; refitted) beside the Jacobian standard deviations, once with
the repetition noise alone (the intervals before the model-error terms) and once with all.

    python bench/physics_estimate.py [--calibration FILE] [--surrogate FILE] [--bootstrap 40]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time

import numpy as np

from labcore.core.data import depths_by_location, load_measurements, load_samples, median_depths
from labcore.stages.estimation import EstimationSettings, Observation, analytic_baseline, estimate
from labcore.core.locations import F_MAX, GRIPPERS
from labcore.stages.measurement_model import load_calibration
from labcore.models.physics_session import builtin_calibration, fit_report
from labcore.stages.physics_estimation import PhysicsSettings, estimate_physics
from labcore.stages.surrogate import SurrogateTable, builtin_table
from sim.mesh import MeshSettings
from sim.response import E0_MPA, FemResponseSimulator

PAPER_CORRECTED_PCT = {"M_sphere": 9.6, "M_cuboid": 10.1, "M_cube": 0.25, "M_pyramid": 26.6}
G20 = GRIPPERS["G20"]


def mean_dimension_error(est, truth) -> float | None:
    """Mean |est − truth|/truth over the cube's dimensions (%); None when the family (or the
    pyramid's orientation) is wrong. A true value under 1 mm (a pyramid's offset near the
    centre) is divided by 1 mm instead, so a near-zero offset does not blow the mean up."""
    if est.family != truth.family:
        return None
    if truth.family == "none":
        return 0.0
    if truth.family == "pyramid":
        if (est.axis, est.sign) != (truth.axis, truth.sign):
            return None
        pairs = [(2 * est.b1, 2 * truth.b1), (est.h, truth.h), (est.c, truth.c)]
    else:
        e, t = est.dimensions_mm(), truth.dimensions_mm()
        pairs = [(e[k], t[k]) for k in t]
    return float(100 * np.mean([abs(a - b) / max(abs(b), 1.0) for a, b in pairs]))


def print_reliability(rows, families) -> None:
    """How far the named family's probability can be taken at its word: ``rows`` of
    (named right, p of the named family, {family: p}, true family). Per band of p, how
    often the named family was right; the log score of the true family (mean log p; 0 is a
    sure right answer) and the multi-class Brier score (0 is perfect, 2 the worst)."""
    if not rows:
        print("named family's probability vs right: no benches")
        return
    ok = np.array([r[0] for r in rows], bool)
    p_named = np.array([r[1] for r in rows])
    p_true = np.array([r[2].get(r[3], 0.0) for r in rows])
    brier = np.mean([sum((r[2].get(f, 0.0) - (f == r[3])) ** 2 for f in families) for r in rows])
    print(f"named family's probability vs right ({len(rows)} benches; log score "
          f"{np.mean(np.log(np.maximum(p_true, 1e-6))):.3f}, Brier {brier:.3f}, "
          f"right {int(ok.sum())}, expected from p {p_named.sum():.1f}):")
    for lo, hi in ((0.0, 0.5), (0.5, 0.7), (0.7, 0.9), (0.9, 1.01)):
        m = (p_named >= lo) & (p_named < hi)
        if m.any():
            print(f"  p {lo:.1f}–{min(hi, 1.0):.1f}: {int(m.sum()):3d} named, {100 * ok[m].mean():3.0f} % right "
                  f"(mean p {p_named[m].mean():.2f})")


def correction_simulator(model, workers: int = 1, progress=None):
    """The FEM that stage 3 reads (default mesh): per grasp the rung at the calibrated
    equivalent force F·E0/E, the only force the correction reads, and two thirds of it
    (a curve needs two rungs), solved on the way up and cached."""
    rung = round(F_MAX * E0_MPA / model.e_mpa, 6)
    return FemResponseSimulator(MeshSettings(), ladder=(round(0.67 * rung, 3), rung), workers=workers,
                                progress=progress), rung


def observations(med, name):
    depths = depths_by_location(med, name, "G20")
    return [Observation(loc, d, analytic_baseline([loc], G20)[loc]) for loc, d in sorted(depths.items())]


def bootstrap(obs, table, model, fit, n, rng, sigma, common) -> dict:
    """Std of the refitted reported dimensions over n perturbed copies of the readings:
    each reading × (1 + ε + σ·N(0,1)), ε ~ N(0, common²) shared by the sample's jaws."""
    draws = []
    for _ in range(n):
        eps = common * rng.standard_normal()
        noisy = [Observation(o.location, o.depth_mm * (1 + eps + sigma * rng.standard_normal()), o.baseline_mm)
                 for o in obs]
        res = estimate_physics(noisy, G20, table, model)
        f = res.fits[fit.family]
        if fit.family == "pyramid":
            f = res.pyramid_fits.get(fit.cavity.orientation, f)
        draws.append(fit_report(f)[1])
    d = np.array(draws, float)
    return dict(zip(fit_report(fit)[0], d.std(axis=0, ddof=1)))


def print_orientations(rows) -> None:
    """The pyramid's six orientations where it was chosen: robust BIC, probability, θ, and
    per jaw the relative residual and Huber weight; then the result's warnings."""
    for name, (res, best, _) in rows.items():
        if best.family != "pyramid":
            continue
        probs = res.orientation_probabilities()
        print(f"\n{name}: pyramid orientations (robust BIC, probability, θ = b, t_base, t_apex; residual % / weight):")
        for k, f in sorted(res.pyramid_fits.items(), key=lambda kv: kv[1].bic):
            jaws = ", ".join(f"{loc.split(':')[0]} {100 * r:+.0f}/{f.huber_weights[loc]:.2f}" for loc, r in f.residuals.items())
            print(f"  apex {k}: {f.bic:7.2f}  p {probs.get(k, 0.0):.3f}  θ {' '.join(f'{v:6.2f}' for v in f.theta)}"
                  f"{'  degenerate' if f.degenerate else ''}  {jaws}")
        for w in res.warnings:
            print(f"  ! {w}")


def print_bootstrap(rows, med, table, model, draws, rng) -> None:
    """Jacobian vs bootstrap std, with the repetition noise alone (the intervals before the
    model-error terms) and with the model's full error (repetition + table per jaw, the
    model error common to a sample's jaws). The readings are perturbed per jaw by the σ the
    intervals assume (the larger of the stated noise and the fit's own residual scale)."""
    noise_only = dataclasses.replace(model, sample_rel_error=0.0, model_rel_error=0.0)
    cases = {"repetition noise only": (noise_only, PhysicsSettings(surrogate_error=0.0), 0.0),
             "noise + table + model error": (model, PhysicsSettings(), model.sample_rel_error)}
    for label, (m, settings, common) in cases.items():
        print(f"\nbootstrap ({draws} draws) vs Jacobian std, {label}, half-lengths (mm):")
        for name, (_, best, _) in rows.items():
            if best.q == 0:
                continue
            obs = observations(med, name)
            res = estimate_physics(obs, G20, table, m, settings)
            fit = res.fits[best.family]
            if best.family == "pyramid":
                fit = res.pyramid_fits[best.cavity.orientation]
            sig = fit.sigma_rel  # per jaw, as the intervals assume it (≥ the fit's own residual scale)
            bs = bootstrap(obs, table, m, fit, draws, rng, sig, common)
            print(f"  {name:10} σ/jaw {100 * sig:.1f} %, common {100 * common:.1f} %: " + ", ".join(
                f"{k}: {fit.std[k]:.2f} (J) / {v:.2f} (boot)" + (f" = {fit.std[k] / v:.2f}" if v > 1e-9 else "")
                for k, v in bs.items()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--calibration")
    ap.add_argument("--surrogate")
    ap.add_argument("--bootstrap", type=int, default=40, help="bootstrap draws per cube (0: skip)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    cal = load_calibration(args.calibration) if args.calibration else builtin_calibration()
    model = cal.model_for("G20")
    table = SurrogateTable.load(args.surrogate) if args.surrogate else builtin_table("G20")
    med, samples = median_depths(load_measurements()), load_samples()
    rng = np.random.default_rng(0)
    print(f"measurement model: E = {model.e_mpa:.3f} MPa, δ₀ = {model.offset_mm:.3f} mm, sealed air "
          f"{'on' if model.sealed_air else 'off'}, calibrated on {', '.join(cal.samples)}; table {table.source}")
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}\n")
    print(f"{'cube':10} {'physics family (p)':22} {'dimensions':44} {'err %':>6} {'paper %':>8} "
          f"{'influence':>10} {'ms':>6}")
    times, rows = [], {}
    infl_settings = EstimationSettings(use_mass=False)
    for name, info in samples.items():
        obs = observations(med, name)
        estimate_physics(obs, G20, table, model)  # warm the evaluators of this (E, F)
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = estimate_physics(obs, G20, table, model)
            ts.append(time.perf_counter() - t0)
        times.append(statistics.median(ts))
        best = res.best
        err = mean_dimension_error(best.cavity, info.cavity)
        infl = estimate(obs, G20, infl_settings).best
        ierr = mean_dimension_error(infl.cavity, info.cavity)
        rows[name] = (res, best, err)
        p = res.probabilities()[best.family]
        paper = PAPER_CORRECTED_PCT.get(name)
        print(f"{name:10} {best.family + f' ({p:.2f})':22} {str(best.cavity):44} "
              f"{'wrong' if err is None else f'{err:.1f}':>6} {'' if paper is None else f'{paper:g}':>8} "
              f"{infl.family + ('' if ierr is None else f' {ierr:.0f}%'):>10} {1000 * times[-1]:6.1f}")
    right = sum(1 for n, (_, b, _) in rows.items() if b.family == samples[n].cavity.family)
    beat = [n for n, (_, _, e) in rows.items() if n in PAPER_CORRECTED_PCT and e is not None
            and e <= PAPER_CORRECTED_PCT[n]]
    print(f"\nfamilies right: {right} of {len(rows)}; no worse than the paper's corrected error: "
          f"{', '.join(beat) or 'none'}")
    print(f"time per sample (median over cubes of the median of {args.repeats}): "
          f"{1000 * statistics.median(times):.1f} ms (goal ≤ 50 ms)")
    print("\nprobabilities per family and 95 % intervals (full lengths):")
    for name, (res, best, _) in rows.items():
        probs = ", ".join(f"{k} {v:.3f}" for k, v in res.probabilities().items())
        ci = ", ".join(f"{k} [{2 * lo:.1f}, {2 * hi:.1f}]" if k not in ("c", "h") else f"{k} [{lo:.1f}, {hi:.1f}]"
                       for k, (lo, hi) in best.interval95.items())
        print(f"  {name:10} {probs}\n  {'':10} {ci or '–'}")
    print_orientations(rows)
    if args.bootstrap:
        print_bootstrap(rows, med, table, model, args.bootstrap, rng)
    return 0


if __name__ == "__main__":
    sys.exit(main())

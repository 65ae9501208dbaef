"""Behaviour pinned on the built-in example (issue 7 §7): what ``estimate`` and ``correct``
print today must not drift under a refactor. The numbers in ``pinned/`` were captured from
the commands before the layered refactor (``python -m labcore estimate [--no-mass] --out``).

A change that moves them on purpose (a better optimiser, a fixed model) must update the
files in the same commit and say why."""

import json
import math
from pathlib import Path

import pytest

from labcore.commands.cli import main
from labcore.stages.correction import InfluenceSimulator
from labcore.workflow.session import correct_samples, estimate_samples, load_inputs

ROOT = Path(__file__).resolve().parents[1]
PINNED = Path(__file__).parent / "pinned"
REL = 1e-6


def _close(a, b, rel=REL, abs_=1e-9) -> bool:
    if isinstance(a, dict):
        return set(a) == set(b) and all(_close(a[k], b[k], rel, abs_) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_close(x, y, rel, abs_) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        return math.isclose(float(a), float(b), rel_tol=rel, abs_tol=abs_)
    return a == b


def _run_estimate(tmp_path, *flags) -> dict:
    out = tmp_path / "est.json"
    assert main(["estimate", "--model", "influence", "--out", str(out), *flags]) == 0
    return {r["sample"]: r for r in json.loads(out.read_text())["results"]}


@pytest.mark.parametrize("variant,flags", [("mass", ()), ("no_mass", ("--no-mass",))])
def test_estimate_on_the_example_is_pinned(tmp_path, variant, flags):
    pinned = json.loads((PINNED / "estimate_example.json").read_text())[variant]
    got = _run_estimate(tmp_path, *flags)
    assert sorted(got) == sorted(p["sample"] for p in pinned)
    for p in pinned:
        g = got[p["sample"]]
        assert g["family"] == p["family"], p["sample"]
        assert g["orientation_tie"] == p["orientation_tie"], p["sample"]
        for key in ("params", "dimensions_mm", "bic", "bic_by_family"):
            assert _close(g[key], p[key]), (p["sample"], key, g[key], p[key])


def _correct_influence(iterations: int) -> list[dict]:
    df, samples = load_inputs(None)
    rows = []
    for c in correct_samples(estimate_samples(df, samples, model="influence"), InfluenceSimulator(),
                             iterations=iterations):
        assert c.error is None, c.error
        cav = c.cavity
        steps = c.result.steps
        rows.append({"sample": c.estimate.sample, "family": cav.family, "kept": c.fit.kept if c.fit else None,
                     "params": {n: float(v) for n, v in zip(cav.PARAMS, cav.params())},
                     "steps": [{"scales": s.scales, "pinned": s.pinned, "redistributed": s.redistributed,
                                "force_ratios": {r.group: r.ratio for r in s.replays}} for s in steps]})
    return rows


@pytest.mark.parametrize("iterations", [1, 3])
def test_correct_with_the_influence_simulator_is_pinned(iterations):
    """Stage 2 → 3 on the example with the analytic stand-in (FEM-free, so CI runs it cold)."""
    pinned = {r["sample"]: r for r in json.loads((PINNED / "correct_influence_example.json").read_text())
              [f"iterations_{iterations}"]}
    got = {r["sample"]: r for r in _correct_influence(iterations)}
    assert sorted(got) == sorted(pinned)
    for name, p in pinned.items():
        g = got[name]
        assert g["family"] == p["family"] and g["kept"] == p["kept"], name
        assert _close(g["params"], p["params"]), (name, g["params"], p["params"])
        assert len(g["steps"]) == len(p["steps"]), name
        for gs, ps in zip(g["steps"], p["steps"]):
            assert gs["pinned"] == ps["pinned"] and gs["redistributed"] == ps["redistributed"], name
            assert _close(gs["scales"], ps["scales"]) and _close(gs["force_ratios"], ps["force_ratios"]), name


def _check_fem_pin(results: list[dict], pinned: list[dict], rel: float) -> None:
    got = {r["sample"]: r for r in results}
    assert sorted(got) == sorted(p["sample"] for p in pinned)
    for p in pinned:
        g, c = got[p["sample"]], got[p["sample"]]["correction"]
        assert g["family"] == p["family"] and c["error"] is None and c["iterations"] == p["iterations"], p["sample"]
        assert c["kept"] == p["kept"], p["sample"]
        assert c.get("pinned_axes", []) == p["pinned_axes"], p["sample"]
        for key, value in (("params", g["params"]), ("scales", c.get("scales", {})),
                           ("force_ratios", c.get("force_ratios", {})), ("bic", g["bic"])):
            assert _close(value, p[key], rel=rel), (p["sample"], key, value, p[key])


def test_correct_one_sample_with_fem_is_pinned(tmp_path, monkeypatch):
    """``correct`` with the FEM engine on the example's M_sphere (coarse mesh: ~15 s cold).
    FEM solves agree to ~1e-9 between runs; 1e-6 leaves room for BLAS summation order."""
    monkeypatch.setenv("CAVITYLAB_CACHE", str(tmp_path / "cache"))
    lines = (ROOT / "labcore/data/g20_centre_medians.csv").read_text().splitlines()
    data = tmp_path / "sphere.csv"
    data.write_text("\n".join([lines[0], *[ln for ln in lines if ln.startswith("M_sphere,")]]) + "\n")
    out = tmp_path / "correct.json"
    assert main(["correct", str(data), "--samples", str(ROOT / "labcore/data/reference_samples.csv"),
                 "--model", "influence", "--mesh-scale", "2", "--workers", "1", "--out", str(out)]) == 0
    pinned = json.loads((PINNED / "correct_fem_example.json").read_text())["sphere_mesh_scale_2"]
    _check_fem_pin(json.loads(out.read_text())["results"], pinned, rel=1e-6)


@pytest.mark.slow
def test_correct_on_the_example_with_fem_is_pinned(tmp_path):
    """``correct`` on the whole example with the default mesh: ~5 min on 2 cores cold, seconds
    from the grasp cache (the default one, shared). Run with ``pytest --runslow``."""
    out = tmp_path / "correct.json"
    assert main(["correct", "--model", "influence", "--out", str(out)]) == 0
    pinned = json.loads((PINNED / "correct_fem_example.json").read_text())["default_mesh"]
    _check_fem_pin(json.loads(out.read_text())["results"], pinned, rel=1e-6)


@pytest.mark.parametrize("variant,flags", [("depths_only", ("--no-mass",)), ("with_mass", ())])
def test_estimate_with_the_physics_model_is_pinned(tmp_path, variant, flags):
    """``estimate --model physics`` on the example through the shipped surrogate table and
    calibration (regenerate this pin when either, or the physics fit, changes on purpose)."""
    pinned = json.loads((PINNED / "estimate_physics_example.json").read_text())[variant]
    got = _run_physics(tmp_path, *flags)
    assert sorted(got) == sorted(p["sample"] for p in pinned)
    for p in pinned:
        g = got[p["sample"]]
        assert g["family"] == p["family"] and g["cavity"].split(",apex")[1:] == p["cavity"].split(",apex")[1:]
        for key in ("params", "bic_by_family", "family_probabilities", "pyramid_orientations",
                    "sphere_detection_limit_mm"):
            assert _close(g[key], p[key], rel=1e-4, abs_=1e-6), (p["sample"], key, g[key], p[key])


def _run_physics(tmp_path, *flags) -> dict:
    out = tmp_path / "phys.json"
    assert main(["estimate", "--model", "physics", "--out", str(out), *flags]) == 0
    return {r["sample"]: r for r in json.loads(out.read_text())["results"]}

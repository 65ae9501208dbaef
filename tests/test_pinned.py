"""Behaviour pinned on the built-in example (issue 7 §7): what ``estimate`` and ``correct``
print today must not drift under a refactor. The numbers in ``pinned/`` were captured from
the commands before the layered refactor (``python -m labcore estimate [--no-mass] --out``).

A change that moves them on purpose (a better optimiser, a fixed model) must update the
files in the same commit and say why."""

import json
import math
from pathlib import Path

import pytest

from labcore.cli import main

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
    assert main(["estimate", "--out", str(out), *flags]) == 0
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
    from labcore.cli import estimate_all, load_inputs
    from labcore.correction import InfluenceSimulator, correct
    from labcore.estimation import EstimationSettings
    from labcore.locations import GRIPPERS

    df, samples = load_inputs(None, None)
    rows = []
    for e in estimate_all(df, samples, EstimationSettings()):
        res = correct(e.result.best.cavity, e.result.observations, GRIPPERS[e.gripper], InfluenceSimulator(),
                      iterations=iterations)
        rows.append({"sample": e.sample, "family": res.cavity.family,
                     "params": {n: float(v) for n, v in zip(res.cavity.PARAMS, res.cavity.params())},
                     "steps": [{"scales": s.scales, "pinned": s.pinned, "redistributed": s.redistributed,
                                "force_ratios": {r.group: r.ratio for r in s.replays}} for s in res.steps]})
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
        assert g["family"] == p["family"], name
        assert _close(g["params"], p["params"]), (name, g["params"], p["params"])
        assert len(g["steps"]) == len(p["steps"]), name
        for gs, ps in zip(g["steps"], p["steps"]):
            assert gs["pinned"] == ps["pinned"] and gs["redistributed"] == ps["redistributed"], name
            assert _close(gs["scales"], ps["scales"]) and _close(gs["force_ratios"], ps["force_ratios"]), name

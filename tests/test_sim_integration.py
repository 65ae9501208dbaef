"""FEM-backed integration: cache, batch (local processes and Dask), FemSimulator in stage 3,
the symmetry mapping against a direct solve, and the CLI commands. Coarse meshes
(``MeshSettings().scaled(2)``) keep every solve around a second."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from labcore.commands import cli
from labcore.stages.correction import correction_step
from labcore.stages.estimation import make_observations
from labcore.core.geometry import REFERENCE_CUBES, Cuboid, NoCavity, Sphere
from labcore.core.locations import GRIPPERS, LOCATIONS_BY_NAME
from sim.baseline import baseline_hypotheses, build_baseline_table
from sim.batch import GraspTask, run_batch
from sim.cache import GraspCache
from sim.mesh import MeshSettings
from sim.simulator import FemSimulator

COARSE = MeshSettings().scaled(2.0)
G20 = GRIPPERS["G20"]
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def cache(tmp_path):
    return GraspCache(tmp_path / "cache")


def test_cache_hit_is_identical_and_solves_nothing(cache):
    """What the cache saves is timed by bench/cli_overhead.py (squeeze from the cache and not)."""
    sim = FemSimulator(COARSE, cache=cache)
    f1 = sim.force_at_squeeze(Sphere(20.0), G20, "X:center", 2.6)
    assert sim.solves == 1 and 3.0 < f1 < 5.0
    again = FemSimulator(COARSE, cache=GraspCache(cache.root))  # a fresh process would see the same
    f2 = again.force_at_squeeze(Sphere(20.0), "G20", "X:center", 2.6)
    assert f2 == f1 and again.solves == 0 and again.hits == 1
    # a different load is a different entry
    dp, dm = again.depth_at_force(Sphere(20.0), G20, "X:center", 7.5)
    assert again.solves == 1 and dp == pytest.approx(dm, rel=1e-9) and dp > 1.3


def test_corrupt_entry_is_recomputed(cache):
    sim = FemSimulator(COARSE, cache=cache)
    f1 = sim.force_at_squeeze(NoCavity(), G20, "Y:center", 2.0)
    files = list(cache.root.rglob("*.json"))
    assert len(files) == 1
    files[0].write_text("{garbage")
    sim2 = FemSimulator(COARSE, cache=GraspCache(cache.root))
    f2 = sim2.force_at_squeeze(NoCavity(), G20, "Y:center", 2.0)
    assert sim2.solves == 1 and f2 == pytest.approx(f1, rel=1e-9)
    assert json.loads(files[0].read_text())["summary"]["force_n"] == f2  # rewritten


def test_no_cache_writes_nothing(tmp_path):
    sim = FemSimulator(COARSE, cache=GraspCache(tmp_path / "c", enabled=False))
    sim.force_at_squeeze(NoCavity(), G20, "Z:center", 1.0)
    assert not (tmp_path / "c").exists()


TASKS = [GraspTask(NoCavity(), "G20", "X:center", (("squeeze", 2.58), ("force", 7.5)), COARSE),
         GraspTask(REFERENCE_CUBES["M_sphere"].cavity, "G20", "Y:off:+Z", (("squeeze", 2.58),), COARSE)]


def _numbers(res):
    return [(r.force_n, r.depth_plus_mm, r.depth_minus_mm) for o in res.outcomes for r in o.records]


def test_batch_over_dask_equals_local_processes(cache):
    distributed = pytest.importorskip("distributed")
    local = run_batch(TASKS, cache=cache, workers=2)
    assert local.backend == "processes(2)" and local.solved_tasks == 2 and not local.errors
    for t in TASKS:  # cached as they arrived
        assert all(cache.has(j) for j in t.jobs())
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as lc:
        seen = []
        dask = run_batch(TASKS, cache=False, scheduler=lc.scheduler_address, progress=lambda d, n, s: seen.append(d))
    assert dask.backend.startswith("dask(") and seen == [1, 2]
    np.testing.assert_allclose(_numbers(dask), _numbers(local), rtol=1e-9)
    warm = run_batch(TASKS, cache=cache)
    assert warm.backend == "cache" and warm.cached_tasks == 2
    assert _numbers(warm) == _numbers(local)


def test_progress_is_plain_lines_when_stderr_is_not_a_terminal(cache, capsys):
    """The engine prints nothing; the CLI's reporter turns its callbacks into log lines."""
    from labcore.commands.console import progress_reporter

    run_batch(TASKS[:1], cache=cache, workers=1)
    assert capsys.readouterr().err == ""
    with progress_reporter("demo") as progress:
        run_batch(TASKS[:1], cache=cache, workers=1, progress=progress)
    with progress_reporter("again") as progress:
        run_batch(TASKS[:1], cache=cache, workers=1, progress=progress)
    err = capsys.readouterr().err
    assert "demo [1/1] " in err  # a line per finished grasp, for logs of headless runs
    assert "again [1/1] 1 cached" in err


def test_fem_simulator_runs_one_correction_step(cache):
    """FemSimulator satisfies labcore's Simulator protocol: one stage-3 step on a coarse mesh."""
    depths = {LOCATIONS_BY_NAME[f"{s}{a}:center"]: 2.0 for a in "XYZ" for s in "+-"}
    obs = make_observations(depths, {loc: G20.h_flat() for loc in depths})
    sim = FemSimulator(COARSE, cache=cache)
    step = correction_step(Sphere(15.0), obs, G20, sim)
    assert sim.solves == 6  # three grasps with the estimate, three homogeneous references
    assert set(step.scales) == {"X", "Y", "Z"} and all(np.isfinite(list(step.scales.values())))
    ratios = [r.ratio for r in step.replays]
    assert all(0 < r < 10 for r in ratios)
    # the symmetric sphere gives the same ratio on every axis (within the mesh)
    assert max(ratios) / min(ratios) < 1.03
    step2 = correction_step(Sphere(15.0), obs, G20, FemSimulator(COARSE, cache=GraspCache(cache.root)))
    assert step2.scales == step.scales


def test_symmetry_mapping_matches_a_direct_solve(cache):
    """The cuboid with its short axis along X, squeezed along X, is solved as the reference
    cuboid (short axis Y) squeezed along Y; a direct solve of the rotated cavity agrees
    within the discretisation error (a rotated cavity is meshed differently)."""
    hyps = [h for h in baseline_hypotheses() if h.name in ("cuboid:short=Y", "cuboid:short=X")]
    from labcore.core.locations import parse_group

    res = build_baseline_table("G20", COARSE, cache=cache, hypotheses=hyps,
                               groups=[parse_group("Y:center"), parse_group("X:center")], workers=1)
    assert res.n_unique == 2  # Y:center and X:center of short=Y; both groups of short=X map onto them
    t = res.table.set_index(["hypothesis", "location"])
    mapped = t.loc[("cuboid:short=X", "+X:center")]
    assert mapped["solve"] == t.loc[("cuboid:short=Y", "+Y:center")]["solve"]
    direct = run_batch([GraspTask(Cuboid(15.0, 20.0, 20.0), "G20", "X:center",
                                  (("squeeze", 2 * res.h_flat_mm), ("force", 7.5)), COARSE)], cache=cache, workers=1)
    f, h = direct.outcomes[0].records
    assert mapped["force_n"] == pytest.approx(f.force_n, rel=0.02)
    assert mapped["depth_mm"] == pytest.approx(h.depth_plus_mm, rel=0.02)


# -- CLI ------------------------------------------------------------------------------------------
def _env(tmp_path):
    env = dict(os.environ, CAVITYLAB_CACHE=str(tmp_path / "cache"), HOME=str(tmp_path))
    return env


def test_cli_squeeze_json(tmp_path):
    cmd = [sys.executable, "-m", "labcore", "squeeze", "M_full", "--gripper", "G20", "--location", "X:center",
           "--depth", "1.3", "--json", "--mesh-scale", "2"]
    p = subprocess.run(cmd, capture_output=True, text=True, env=_env(tmp_path), cwd=ROOT, timeout=120)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    for k in ("force_n", "depth_plus_mm", "depth_minus_mm", "elements", "newton_iterations", "squeeze_mm",
              "model", "nodes", "seconds", "cached"):
        assert k in out
    assert out["squeeze_mm"] == pytest.approx(2.6) and 11.5 < out["force_n"] < 14.5 and not out["cached"]
    assert out["depth_plus_mm"] == pytest.approx(1.3, abs=1e-6)  # the homogeneous cube does not translate
    assert out["extrapolated"] is False and out["note"] == ""


def test_cli_squeeze_warns_when_the_depth_is_extrapolated(tmp_path, capsys, monkeypatch):
    """A force beyond the stable range comes back extrapolated: said on stderr and in the JSON."""
    import sim.simulator
    from sim.cache import GraspRecord

    note = "7.5 N lies beyond the stable range (6.5 mm; unstable at 7.1 mm): depths extrapolated"
    rec = GraspRecord(7.5, 5.06, 5.06, 10.12, 0, "G20", "X:edge:+Y", "cube:a=40", "quarter", 10, 20, 26,
                      extrapolated=True, note=note)
    monkeypatch.setattr(sim.simulator.FemSimulator, "grasp", lambda self, *a, **k: rec)
    monkeypatch.setenv("CAVITYLAB_CACHE", str(tmp_path))
    code, out, err = _main(["squeeze", "M_cube", "--location", "X:edge:+Y", "--force", "7.5", "--json"], capsys)
    assert code == 0, err
    assert json.loads(out)["extrapolated"] is True and json.loads(out)["note"] == note
    assert "warning:" in err and "stable range" in err


def _main(argv, capsys):
    code = cli.main(argv)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


@pytest.mark.parametrize("argv, message", [
    (["squeeze", "M_nothing", "--depth", "1"], "unknown cavity family"),
    (["squeeze", "sphere:r=30", "--depth", "1"], "does not fit"),
    (["squeeze", "M_full", "--depth", "1", "--force", "7.5"], "not both"),
    (["squeeze", "M_full"], "exactly one of --depth"),
    (["squeeze", "M_full", "--depth", "-1"], "--depth"),
    (["squeeze", "M_full", "--force", "0"], "--force"),
    (["squeeze", "M_full", "--depth", "1", "--location", "X:middle"], "--location"),
    (["squeeze", "M_full", "--depth", "1", "--gripper", "G30"], "unknown gripper"),
    (["squeeze", "M_full", "--depth", "1", "--mesh-scale", "0"], "--mesh-scale"),
    (["correct", "--iterations", "0"], "--iterations"),
])
def test_cli_bad_input_exits_2(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("CAVITYLAB_CACHE", str(tmp_path))
    code, out, err = _main(argv, capsys)
    assert code == cli.EXIT_BAD_INPUT
    assert message in err and "error:" in err


def test_cli_squeeze_record_and_location_alias(tmp_path, capsys, monkeypatch):
    from rerun.chunk import RrdReader

    monkeypatch.setenv("CAVITYLAB_CACHE", str(tmp_path / "cache"))
    rrd = tmp_path / "grasp.rrd"
    code, out, err = _main(["squeeze", "M_sphere", "--location", "+Y:off:+Z", "--force", "7.5", "--mesh-scale", "2",
                            "--record", str(rrd)], capsys)
    assert code == 0, err
    assert "Y:off:+Z" in out and "jaw force" in out
    schema = RrdReader(str(rrd)).store().schema()
    paths = set(schema.entity_paths())
    assert {"/world/grasp/deformed", "/world/grasp/jaws", "/world/grasp/forces",
            "/world/grasp/cavity_undeformed"} <= paths
    arch = set(schema.archetypes())
    assert {"rerun.archetypes.Mesh3D", "rerun.archetypes.Boxes3D", "rerun.archetypes.Arrows3D"} <= arch
    # the second call (with its fields cached) is served from the cache
    code, out, err = _main(["squeeze", "M_sphere", "--location", "Y:off:+Z", "--force", "7.5", "--mesh-scale", "2",
                            "--json", "--record", str(tmp_path / "again.rrd")], capsys)
    assert code == 0 and json.loads(out)["cached"] is True


def test_cli_select_with_a_fake_solver(tmp_path, capsys, monkeypatch):
    """The select command end to end, with the analytic stand-in for the FEM batch."""
    import sim.baseline

    from tests.test_cache_batch import fake_runner

    monkeypatch.setattr(sim.baseline, "run_batch", lambda tasks, **kw: fake_runner(tasks))
    code, out, err = _main(["select", "--gripper", "G20", "--json"], capsys)
    assert code == 0, err
    d = json.loads(out)
    assert d["selected"] and d["margin"] is not None and d["best_margin_by_size"]
    assert d["baseline"]["unique_solves"] == 27 and d["baseline"]["rows"] == 648
    assert "without_identifiability" in d
    code, out, err = _main(["select", "--gripper", "G20", "--no-identifiability"], capsys)
    flat = " ".join(out.split())  # rich wraps at the captured width
    assert code == 0 and "best margin per set size" in flat and "27 unique grasps" in flat


def test_cli_correct_one_sample(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("CAVITYLAB_CACHE", str(tmp_path / "cache"))
    data = tmp_path / "sphere.csv"
    rows = ["sample,gripper,location,repetition,depth_mm,force_n"]
    rows += [f"M_sphere,G20,{s}{a}:center,1,2.0," for a in "XYZ" for s in "-+"]
    data.write_text("\n".join(rows) + "\n")
    out_json = tmp_path / "results.json"
    code, out, err = _main(["correct", str(data), "--samples", str(ROOT / "labcore/data/reference_samples.csv"),
                            "--model", "influence", "--mesh-scale", "2", "--out", str(out_json), "--workers", "1"],
                           capsys)
    assert code == 0, err
    d = json.loads(out_json.read_text())
    (r,) = d["results"]
    assert r["sample"] == "M_sphere" and r["family"] == "sphere"
    c = r["correction"]
    assert c["iterations"] == 1 and set(c["scales"]) == {"X", "Y", "Z"} and len(c["force_ratios"]) == 3
    assert "pinned_axes" in c and c["kept"] in ("corrected", "estimate")
    assert r["cavity"] == (c["steps"][0]["cavity_after"] if c["kept"] == "corrected" else c["estimate"])
    assert c["fit_before"] >= 0 and c["fit_after"] >= 0
    assert d["fem"]["solves"] == 9  # 3 grasps of the estimate, 3 homogeneous, 3 of the corrected cavity (fit after)


def test_a_grasp_that_failed_in_the_prefetch_is_not_solved_again(tmp_path, monkeypatch):
    import sim.simulator
    from sim.batch import BatchResult, TaskOutcome
    from sim.fem import ConvergenceError

    def failing_batch(tasks, **kw):
        return BatchResult([TaskOutcome(t, [None], "ConvergenceError: walls collapse") for t in tasks],
                           0.0, len(tasks), 0, "fake")

    def no_solve(*a, **k):
        raise AssertionError("solved again")

    monkeypatch.setattr(sim.simulator, "run_batch", failing_batch)
    monkeypatch.setattr(sim.simulator, "run_task", no_solve)
    fs = FemSimulator(cache=GraspCache(tmp_path))
    fs.prefetch([(Sphere(20.0), "G20", "X:center", "squeeze", 2.6)])
    with pytest.raises(ConvergenceError, match="walls collapse"):
        fs.force_at_squeeze(Sphere(20.0), "G20", "X:center", 2.6)

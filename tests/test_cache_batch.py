"""Cache keys and storage, the symmetry planning of the baseline table, the force secant —
all without FEM solves (fast)."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from labcore.core.geometry import REFERENCE_CUBES, CubeCavity, Cuboid, NoCavity, Pyramid, Sphere
from labcore.core.locations import GRIPPERS, GROUPS, parse_group
from labcore.stages.selection import select_minimal_set
from sim.baseline import (Transform, baseline_hypotheses, build_baseline_table, cube_symmetries, geometry_key,
                          plan_baseline)
from sim.batch import BatchResult, GraspTask, TaskOutcome
from sim.grasp import solve_to_force
from sim.cache import GraspCache, GraspJob, GraspRecord
from sim.fem import ConvergenceError, Material, SolverSettings
from sim.mesh import MeshSettings

G20 = GRIPPERS["G20"]


# -- cache keys --------------------------------------------------------------------------------
def _job(**kw):
    base = dict(cavity=Sphere(20.0), gripper="G20", group="X:center", kind="squeeze", value=2.6,
                settings=MeshSettings(), material=Material(), solver=SolverSettings())
    base.update(kw)
    return GraspJob(**base)


def test_key_is_stable_for_equal_inputs():
    a = _job()
    b = GraspJob(Sphere(20.0, (0.0, -0.0, 0.0)), "g20", "x:center", "squeeze", 2.6)  # defaults, other spelling
    assert a.key() == b.key()
    assert len(a.key()) == 64


@pytest.mark.parametrize("change", [
    dict(cavity=Sphere(20.5)), dict(cavity=Sphere(20.0, (1.0, 0.0, 0.0))), dict(cavity=NoCavity()),
    dict(cavity=Cuboid(20.0, 20.0, 20.0)),  # same box as a cube cavity, different family: own key
    dict(gripper="G25"), dict(group="Y:center"), dict(group="X:edge:+Y"),
    dict(kind="force"), dict(value=2.61),
    dict(settings=MeshSettings().scaled(2)), dict(settings=replace(MeshSettings(), use_symmetry=False)),
    dict(material=Material(E=0.3)), dict(material=Material(sealed_air=True)),
    dict(solver=replace(SolverSettings(), rtol=SolverSettings().rtol / 10)),
])
def test_key_changes_with_every_input(change):
    assert _job(**change).key() != _job().key()


def test_same_box_in_another_family_has_its_own_key():
    cube, cuboid = CubeCavity(20.0, 20.0), Cuboid(20.0, 20.0, 20.0)
    p = np.random.default_rng(1).uniform(-25, 25, (100, 3))
    np.testing.assert_allclose(cube.sdf(p), cuboid.sdf(p))  # the same geometry …
    assert _job(cavity=cube).key() != _job(cavity=cuboid).key()  # … cached apart


def test_key_changes_with_the_code_version(monkeypatch):
    import sim.cache as c

    k = _job().key()
    monkeypatch.setattr(c, "CODE_VERSION", "other")
    assert _job().key() != k


def test_bad_jobs_are_rejected():
    with pytest.raises(ValueError):
        _job(kind="depth")
    with pytest.raises(ValueError):
        _job(value=math.nan)
    with pytest.raises(ValueError):
        _job(group="X:middle")


# -- cache storage -----------------------------------------------------------------------------
def _record(force=3.5, fields=True):
    rec = GraspRecord(force, 1.3, 1.25, 2.55, 0, "G20", "X:center", "sphere:r=20", "octant", 100, 200, 4)
    if fields:
        rec.fields = {"points": np.random.rand(5, 3), "undeformed_points": np.random.rand(5, 3),
                      "cells": np.arange(20).reshape(2, 10), "surface": np.arange(6).reshape(2, 3),
                      "von_mises": np.random.rand(2)}
    return rec


def test_roundtrip_with_and_without_fields(tmp_path):
    cache = GraspCache(tmp_path)
    job = _job()
    assert cache.get(job) is None
    rec = _record()
    cache.put(job, rec)
    got = cache.get(job)
    assert got.cached and got.force_n == rec.force_n and got.depths == (1.3, 1.25) and got.fields is None
    full = cache.get(job, need_fields=True)
    np.testing.assert_array_equal(full.fields["cells"], rec.fields["cells"])
    # a summary-only entry is a miss for whoever needs the fields
    job2 = _job(value=3.0)
    cache.put(job2, _record(fields=False))
    assert cache.get(job2) is not None and cache.get(job2, need_fields=True) is None
    assert not list(tmp_path.rglob("*.tmp"))  # atomic writes leave no temp files


def test_corrupt_entries_are_misses(tmp_path):
    cache = GraspCache(tmp_path)
    job = _job()
    cache.put(job, _record())
    jpath, npath = cache.paths(job.key())
    jpath.write_text('{"key": "' + job.key() + '", "summ')  # truncated
    assert cache.get(job) is None and cache.corrupt == 1
    cache.put(job, _record(force=4.0))  # recomputed and overwritten
    assert cache.get(job).force_n == 4.0
    npath.write_bytes(b"not a zip file")
    assert cache.get(job, need_fields=True) is None
    # an entry stored under another key (e.g. copied by hand) is not trusted
    d = json.loads(jpath.read_text())
    d["key"] = "0" * 64
    jpath.write_text(json.dumps(d))
    assert cache.get(job) is None


def test_disabled_cache_never_reads_or_writes(tmp_path):
    cache = GraspCache(tmp_path, enabled=False)
    cache.put(_job(), _record())
    assert cache.get(_job()) is None and not any(tmp_path.iterdir())


def test_default_folder_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("CAVITYLAB_CACHE", str(tmp_path / "c"))
    assert GraspCache().root == tmp_path / "c"


# -- symmetry ------------------------------------------------------------------------------------
CAVITIES = [h.cavity for h in baseline_hypotheses()] + [
    Sphere(10.0, (3.0, -2.0, 1.0)), Cuboid(5.0, 8.0, 11.0, (1.0, 2.0, -3.0)), CubeCavity(9.0, 12.0),
    Pyramid(c=4.0, b1=7.0, b2=11.0, h=9.0, axis=2, sign=-1)]


def test_transforms_form_the_48_element_group():
    ts = cube_symmetries()
    assert len(ts) == 48 and len({(t.perm, t.signs) for t in ts}) == 48 and ts[0].is_identity
    for t in ts:
        assert np.isclose(abs(np.linalg.det(t.matrix())), 1.0)


@pytest.mark.parametrize("cavity", CAVITIES, ids=str)
def test_transformed_cavity_is_the_image_of_the_cavity(cavity):
    """sdf(T(C), T p) = sdf(C, p): the transformed cavity really is the rotated/mirrored one."""
    rng = np.random.default_rng(0)
    p = rng.uniform(-25, 25, (200, 3))
    for t in cube_symmetries():
        tc = t.cavity(cavity)
        tp = p @ t.matrix().T
        np.testing.assert_allclose(tc.sdf(tp), cavity.sdf(p), atol=1e-9, err_msg=t.name())


def test_transformed_group_moves_the_jaws_with_it():
    for t in cube_symmetries():
        m = t.matrix()
        for g in GROUPS:
            g2, swapped = t.group(g)
            for sign in (1, -1):
                image = m @ g.jaw_center(G20, sign)
                sign2 = -sign if swapped else sign
                np.testing.assert_allclose(image, g2.jaw_center(G20, sign2), atol=1e-12)


def test_plan_solves_27_unique_grasps_for_324_entries():
    plan = plan_baseline()
    assert len(plan.entries) == 12 * 27
    assert plan.n_unique == 27
    assert plan_baseline(use_symmetry=False).n_unique == 324
    # every hypothesis and group once
    assert len({(e.hypothesis, e.group) for e in plan.entries}) == 324
    # the cuboid variants with the short axis along X and Z are solved as the Y variant
    solved = {str(c) for c, _ in plan.solves}
    assert solved == {"none", "sphere:r=20", "cube:a=40", "cuboid:x=40,y=30,z=40",
                      "pyramid:base=40,h=40,offset=-20,apex=+Y"}


def test_geometry_keys_identify_rotated_copies():
    cub = [h.cavity for h in baseline_hypotheses() if h.family == "cuboid"]
    keys = {geometry_key(c) for c in cub}
    assert len(keys) == 3
    t = Transform((1, 0, 2), (1, 1, 1))  # swap X and Y
    assert geometry_key(t.cavity(cub[0])) in keys


# -- the table with an analytic stand-in for FEM --------------------------------------------------
def _fake_physics(cavity, gripper, group):
    """Depths and force from the cavity's distance to footprint points: invariant under the
    cube's symmetries by construction, asymmetric between the jaws when the cavity is."""
    g = parse_group(group)
    gr = GRIPPERS[gripper]
    depths = []
    for sign in (1, -1):
        c = g.jaw_center(gr, sign)
        pts = [c]
        for a in range(3):
            if a != g.axis:
                for s in (-4.0, 4.0):
                    q = c.copy()
                    q[a] += s
                    pts.append(q)
        d = np.minimum(cavity.sdf(np.array(pts)), 60.0) if not isinstance(cavity, NoCavity) else np.full(5, 60.0)
        w = np.array([3.0, 1.0, 1.3, 0.7, 1.1])[: len(d)]  # not symmetric between the in-plane axes
        # order the in-plane weights by axis index so the fake itself is *not* rotation invariant
        depths.append(1.0 + float(np.exp(-np.sort(d) / 6.0) @ np.sort(w)))
    force = 20.0 / (depths[0] + depths[1]) + 0.01 * (abs(g.offset(gr)).sum())
    return force, depths[0], depths[1]


def fake_runner(tasks):
    outs = []
    for t in tasks:
        f, dp, dm = _fake_physics(t.cavity, t.gripper, t.group)
        recs = []
        for kind, value in t.loads:
            force = f * value if kind == "squeeze" else value
            recs.append(GraspRecord(force, dp, dm, dp + dm, 0, t.gripper, t.group, str(t.cavity), "fake", 1, 1, 1))
        outs.append(TaskOutcome(t, recs))
    return BatchResult(outs, 0.0, len(tasks), 0, "fake")


def test_mapped_table_equals_direct_table():
    sym = build_baseline_table("G20", runner=fake_runner)
    direct = build_baseline_table("G20", runner=fake_runner, use_symmetry=False)
    assert sym.n_unique == 27 and direct.n_unique == 324
    key = ["hypothesis", "location"]
    a = sym.table.set_index(key).sort_index()
    b = direct.table.set_index(key).sort_index()
    np.testing.assert_allclose(a["force_n"], b["force_n"], rtol=1e-12)
    np.testing.assert_allclose(a["depth_mm"], b["depth_mm"], rtol=1e-12)
    # the pyramid's two jaws differ along its axis, and the mapping keeps them apart
    py = a.loc["pyramid:apex=-Z"]
    assert abs(py.loc["+Z:center", "depth_mm"] - py.loc["-Z:center", "depth_mm"]) > 1e-3
    # and the result feeds stage 1
    sel = select_minimal_set(sym.table, "G20", h_flat_mm=sym.h_flat_mm)
    assert sel.selected


def test_failed_grasps_are_reported():
    def failing(tasks):
        res = fake_runner(tasks)
        res.outcomes[3] = TaskOutcome(tasks[3], [None, None], "ConvergenceError: nope")
        return res

    with pytest.raises(RuntimeError, match="1 of 27 grasp"):
        build_baseline_table("G20", runner=failing)


# -- the safeguarded force secant ------------------------------------------------------------------
class _FakeProblem:
    def __init__(self, f):
        self.f, self.squeeze, self.calls = f, 0.0, 0

    def jaw_force(self):
        return self.f(self.squeeze)

    def solve(self, s, bisect_unstable=True):
        self.squeeze = s
        self.calls += 1


class _FakeModel:
    def __init__(self, f):
        self.problem = _FakeProblem(f)

    def squeeze(self, s):
        self.problem.solve(s)

    def result(self):
        return self.problem.squeeze


@pytest.mark.parametrize("f", [lambda s: 4.9 * s, lambda s: 4.9 * s + 2 * s**2, lambda s: 0.3 * s + 0.02 * s**3,
                               lambda s: 10 * math.tanh(s)])
@pytest.mark.parametrize("start", [0.0, 0.5, 6.0])
def test_force_secant_converges_from_below_and_above(f, start):
    m = _FakeModel(f)
    if start:
        m.squeeze(start)
    s = solve_to_force(m, 7.5, rtol=1e-4)
    assert abs(f(s) - 7.5) <= 7.5e-4
    assert m.problem.calls < 20


def test_force_secant_gives_up_beyond_the_cube():
    m = _FakeModel(lambda s: 0.01 * s)
    with pytest.raises(ConvergenceError):
        solve_to_force(m, 7.5)


def test_task_canonicalises_and_lists_jobs():
    t = GraspTask(REFERENCE_CUBES["M_sphere"].cavity, "g20", "+x:center"[1:], (("squeeze", 2.6), ("force", 7.5)))
    assert t.group == "X:center" and t.gripper == "G20"
    assert [j.kind for j in t.jobs()] == ["squeeze", "force"]
    assert t.jobs()[0].key() != t.jobs()[1].key()


def test_force_secant_stops_at_the_squeeze_limit():
    from sim.grasp import ForceNotReached

    m = _FakeModel(lambda s: 0.3 * s)
    with pytest.raises(ForceNotReached) as e:
        solve_to_force(m, 7.5, max_squeeze_mm=10.0)
    assert m.problem.squeeze == pytest.approx(10.0)  # left at the limit, never beyond
    assert e.value.extrapolated_squeeze() == pytest.approx(25.0)
    # within the limit the limit changes nothing
    m = _FakeModel(lambda s: 4.9 * s)
    assert solve_to_force(m, 7.5, max_squeeze_mm=10.0) == pytest.approx(7.5 / 4.9, rel=1e-3)


def test_squeeze_limit_is_part_of_the_key():
    a = GraspTask(NoCavity(), "G20", "X:center", (("squeeze", 2.6), ("force", 7.5)))
    b = GraspTask(NoCavity(), "G20", "X:center", (("squeeze", 2.6), ("force", 7.5)), max_squeeze_mm=25.0)
    assert a.jobs()[0].key() == b.jobs()[0].key()  # the squeeze load does not depend on it
    assert a.jobs()[1].key() != b.jobs()[1].key()


class _BucklingProblem(_FakeProblem):
    """F = 0.5 s, but no converged state beyond s = 5 mm (the solve fails as Unstable)."""

    def solve(self, s, bisect_unstable=True):
        from sim.fem import Unstable

        self.calls += 1
        if s > 5.0:
            raise Unstable(f"indefinite tangent at {s} mm")
        self.squeeze = s


def test_force_search_stops_at_an_instability_and_extrapolates():
    from sim.grasp import ForceNotReached

    m = _FakeModel(lambda s: 0.5 * s)
    m.problem = _BucklingProblem(lambda s: 0.5 * s)
    with pytest.raises(ForceNotReached) as e:
        solve_to_force(m, 7.5, max_squeeze_mm=25.0)
    far = e.value
    assert far.unstable_mm is not None and 5.0 < far.unstable_mm <= 5.0 + max(0.25, 0.1 * far.limit_mm)
    assert 4.5 <= far.limit_mm <= 5.0
    assert m.problem.squeeze == far.limit_mm  # left at the deepest stable state
    assert far.extrapolated_squeeze() == pytest.approx(15.0)  # 7.5 N on the (linear) secant
    assert "stable range" in str(far)
    assert m.problem.calls < 20


class _LongStepsFailProblem(_FakeProblem):
    """Stable everywhere, but a solve more than 3 mm from the current state fails as Unstable
    (as Newton can on a long step past a wall's softening)."""

    def solve(self, s, bisect_unstable=True):
        from sim.fem import Unstable

        self.calls += 1
        if s - self.squeeze > 3.0:
            raise Unstable(f"step {self.squeeze} -> {s} mm")
        self.squeeze = s


def test_a_failed_long_step_does_not_end_the_force_search():
    m = _FakeModel(lambda s: 0.5 * s)
    m.problem = _LongStepsFailProblem(lambda s: 0.5 * s)
    s = solve_to_force(m, 7.5, max_squeeze_mm=25.0)
    assert s == pytest.approx(15.0, rel=1e-3)
    assert m.problem.calls < 20

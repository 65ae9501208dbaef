"""The grasp cache never serves a poisoned entry (issue 8: #5-#8): checksums, type and range
checks, quarantine of failed entries, a key over every module that shapes a record, and one
solver per key across real processes. No FEM solves (fast)."""

from __future__ import annotations

import ast
import importlib.util
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import sim.cache as cache_mod
from labcore.core.geometry import Sphere
from sim.cache import NOT_RECORD_MODULES, RECORD_MODULES, GraspCache, GraspJob, GraspRecord, module_source

ROOT = Path(__file__).resolve().parents[1]


def _job(value=7.5):
    return GraspJob(Sphere(20.0), "G20", "X:center", "force", value)


def _record(fields=True):
    rec = GraspRecord(9.767, 1.3, 1.25, 2.55, 0, "G20", "X:center", "sphere:r=20", "octant", 100, 200, 4,
                      cavity_volume_mm3=33510.3)
    if fields:
        rng = np.random.default_rng(0)
        rec.fields = {"points": rng.random((5, 3)), "undeformed_points": rng.random((5, 3)),
                      "cells": np.arange(20).reshape(2, 10), "surface": np.arange(6).reshape(2, 3),
                      "von_mises": rng.random(2)}
    return rec


def _edit_summary(**changes):
    def mutate(path: Path):
        d = json.loads(path.read_text())
        d["summary"].update(changes)
        path.write_text(json.dumps(d))
    return mutate


def _edit_text(old: str, new: str):
    def mutate(path: Path):
        text = path.read_text()
        assert old in text
        path.write_text(text.replace(old, new, 1))
    return mutate


def _rechecksum(**changes):
    """A hand edit that also recomputes the checksum: caught by the type/range checks."""
    def mutate(path: Path):
        d = json.loads(path.read_text())
        d["summary"].update(changes)
        d["checksum"] = cache_mod._entry_digest(d["summary"], d["fields_sha256"])
        path.write_text(json.dumps(d))
    return mutate


CORRUPTIONS = {
    "one flipped digit": _edit_text("9.767", "9.167"),
    "negative force": _edit_text("9.767", "-9.767"),
    "force as a string": _edit_summary(force_n="9.767"),
    "elements as a string": _edit_summary(elements="100"),
    "depth as null": _edit_summary(depth_plus_mm=None),
    "truncated": lambda p: p.write_bytes(p.read_bytes()[:57]),
    "empty file": lambda p: p.write_bytes(b""),
    "non-UTF-8 byte": lambda p: p.write_bytes(p.read_bytes().replace(b"octant", b"oct\xffnt")),
    "JSON array": lambda p: p.write_text("[]"),
    "JSON null": lambda p: p.write_text("null"),
    "JSON number": lambda p: p.write_text("7.5"),
    "summary not an object": lambda p: p.write_text(json.dumps({**json.loads(p.read_text()), "summary": []})),
    "checksum removed": lambda p: p.write_text(json.dumps({k: v for k, v in json.loads(p.read_text()).items()
                                                           if k != "checksum"})),
    "other key": lambda p: p.write_text(json.dumps({**json.loads(p.read_text()), "key": "0" * 64})),
    "resealed negative force": _rechecksum(force_n=-9.767),
    "resealed string force": _rechecksum(force_n="9.767"),
    "resealed NaN depth": _rechecksum(depth_minus_mm=float("nan")),
    "resealed depth beyond the cube": _rechecksum(depth_plus_mm=1e9),
    "resealed boolean count": _rechecksum(newton_iterations=True),
    "resealed axis 3": _rechecksum(axis=3),
    "resealed other group": _rechecksum(group="Y:center"),
}


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_a_corrupt_summary_is_a_logged_miss_moved_aside(tmp_path, name, caplog):
    cache = GraspCache(tmp_path)
    job = _job()
    cache.put(job, _record())
    jpath, npath = cache.paths(job.key())
    original = jpath.read_bytes()
    CORRUPTIONS[name](jpath)
    assert jpath.read_bytes() != original
    with caplog.at_level(logging.WARNING, logger="sim.cache"):
        assert cache.get(job) is None
    assert cache.corrupt == 1 and cache.misses == 1 and cache.hits == 0
    assert not jpath.exists()  # moved aside, kept for inspection
    aside = list((tmp_path / "corrupt").iterdir())
    assert any(p.name.endswith(jpath.name) for p in aside)
    assert any("is corrupt" in r.getMessage() and "solving it again" in r.getMessage() for r in caplog.records)
    # recomputed and stored again: a clean hit
    cache.put(job, _record())
    got = cache.get(job, need_fields=True)
    assert got is not None and got.force_n == 9.767 and got.fields is not None


ARRAY_CORRUPTIONS = {
    "not a zip file": lambda p: p.write_bytes(b"not a zip file"),
    "truncated": lambda p: p.write_bytes(p.read_bytes()[:100]),
    "one array changed": lambda p: np.savez_compressed(p, **{**dict(np.load(p)), "von_mises": np.array([0.5, 0.25])}),
    "one array missing": lambda p: np.savez_compressed(p, **{k: v for k, v in np.load(p).items() if k != "cells"}),
}


@pytest.mark.parametrize("name", list(ARRAY_CORRUPTIONS))
def test_corrupt_fields_are_a_miss_for_whoever_needs_them(tmp_path, name, caplog):
    cache = GraspCache(tmp_path)
    job = _job()
    cache.put(job, _record())
    jpath, npath = cache.paths(job.key())
    ARRAY_CORRUPTIONS[name](npath)
    with caplog.at_level(logging.WARNING, logger="sim.cache"):
        assert cache.get(job, need_fields=True) is None
    assert cache.corrupt == 1 and not npath.exists()
    assert "is corrupt" in caplog.text
    assert cache.get(job) is not None  # the summary itself is intact


def test_a_record_that_would_fail_the_checks_is_not_stored(tmp_path, caplog):
    cache = GraspCache(tmp_path)
    bad = _record()
    bad.force_n = float("nan")
    with caplog.at_level(logging.WARNING, logger="sim.cache"):
        cache.put(_job(), bad)
    assert cache.stores == 0 and "not storing" in caplog.text
    assert not cache.paths(_job().key())[0].exists()


def test_the_stored_checksums_cover_summary_and_arrays(tmp_path):
    cache = GraspCache(tmp_path)
    job = _job()
    cache.put(job, _record())
    d = json.loads(cache.paths(job.key())[0].read_text())
    assert set(d["fields_sha256"]) == set(cache_mod.FIELD_NAMES)
    assert d["checksum"] == cache_mod._entry_digest(d["summary"], d["fields_sha256"])
    assert len(d["checksum"]) == 64


# -- the key covers every module that shapes a record (#7) ---------------------------------------------
def test_every_record_module_resolves_and_enters_the_key(monkeypatch):
    for name in RECORD_MODULES:
        assert module_source(name)
    base = _job().key()
    for name in RECORD_MODULES:
        real = module_source

        def changed(n, _name=name):
            src = real(n)
            return src + b"\n# changed\n" if n == _name else src

        monkeypatch.setattr(cache_mod, "module_source", changed)
        cache_mod.engine_digest.cache_clear()
        assert _job().key() != base, name
    monkeypatch.undo()
    cache_mod.engine_digest.cache_clear()
    assert _job().key() == base
    with pytest.raises(ImportError, match="update RECORD_MODULES"):
        module_source("sim.no_such_module")


def _imported_modules(name: str) -> set[str]:
    """labcore/sim modules imported anywhere in module ``name`` (function-local imports too;
    ``from labcore import cavities`` counts ``labcore.core.cavities`` when that is a module)."""
    tree = ast.parse(module_source(name))
    package = name.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            mod = f"{package}.{node.module}" if node.level == 1 and node.module else (node.module or package)
            if mod.split(".")[0] not in ("labcore", "sim"):
                continue
            out.add(mod)
            if _is_package(mod):  # names imported from a package may be modules themselves
                out |= {f"{mod}.{a.name}" for a in node.names if importlib.util.find_spec(f"{mod}.{a.name}")}
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] in ("labcore", "sim")}
    return out - {"labcore", "sim"}


def _is_package(mod: str) -> bool:
    spec = importlib.util.find_spec(mod)
    return spec is not None and bool(spec.submodule_search_locations)


def _covered(mod: str) -> bool:
    listed = set(RECORD_MODULES) | set(NOT_RECORD_MODULES)
    parts = mod.split(".")
    return any(".".join(parts[:k]) in listed for k in range(1, len(parts) + 1))


def test_the_record_modules_import_only_listed_modules():
    """A module split off one of the record modules (a refactor) must join RECORD_MODULES
    (or NOT_RECORD_MODULES, saying why): otherwise its changes would not reach the key."""
    for name in RECORD_MODULES:
        if _is_package(name):
            continue  # a package is covered whole
        unlisted = {m for m in _imported_modules(name) if not _covered(m)}
        assert not unlisted, f"{name} imports {sorted(unlisted)}: add them to sim.cache.RECORD_MODULES"


# -- one solver per key, across real processes (#8) ---------------------------------------------------------
SOLVER = r"""
import logging, os, sys, time
import sim.simulator, sim.batch
from sim.batch import GraspTask, TaskOutcome, run_batch
from sim.cache import GraspCache, GraspRecord
from sim.simulator import FemSimulator
from labcore.core.geometry import Sphere

root, marks, mode, hold = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4] == "hold"
logging.basicConfig(stream=sys.stdout, level=logging.INFO, format="log %(message)s")  # "… waiting for it"

def fake_run_task(task, rtol=None):
    with open(marks, "a") as f:
        f.write(f"solve {os.getpid()}\n")
    print("solving", flush=True)
    t0 = time.monotonic()
    while hold and not os.path.exists(marks + ".release") and time.monotonic() - t0 < 120:
        time.sleep(0.05)  # the solve lasts until the test releases it
    recs = [GraspRecord(9.767, 1.3, 1.25, 2.55, 0, task.gripper, task.group, str(task.cavity), "fake", 1, 4, 1)
            for _ in task.loads]
    return TaskOutcome(task, recs)

sim.simulator.run_task = fake_run_task
sim.batch.run_task = fake_run_task
cache = GraspCache(root)
if mode == "simulator":
    rec = FemSimulator(cache=cache).grasp(Sphere(20.0), "G20", "X:center", "force", 7.5)
    print("result", rec.force_n, rec.cached, cache.waits, flush=True)
else:
    task = GraspTask(Sphere(20.0), "G20", "X:center", (("force", 7.5),))
    res = run_batch([task], cache=cache, workers=1)
    o = res.outcomes[0]
    print("result", o.records[0].force_n, o.cached, cache.waits, flush=True)
"""


def _start(tmp_path, mode, hold: bool):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    return subprocess.Popen([sys.executable, "-c", SOLVER, str(tmp_path / "cache"), str(tmp_path / "marks"), mode,
                             "hold" if hold else "go"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)


def _wait_for(proc, text, timeout_s=120):
    t0 = time.monotonic()
    for line in proc.stdout:
        if text in line:
            return line
        assert time.monotonic() - t0 < timeout_s
    raise AssertionError(f"no {text!r}: {proc.stderr.read()}")


WAITING = "another process is solving"


def _solves(tmp_path) -> list[str]:
    p = tmp_path / "marks"
    return p.read_text().splitlines() if p.exists() else []


@pytest.mark.skipif(cache_mod.fcntl is None, reason="needs POSIX flock")
@pytest.mark.parametrize("first, second", [("simulator", "simulator"), ("batch", "batch"), ("batch", "simulator")])
def test_a_second_process_waits_for_the_first_solver(tmp_path, first, second):
    a = _start(tmp_path, first, hold=True)
    _wait_for(a, "solving")  # a holds the claim now, and keeps solving until released
    b = _start(tmp_path, second, hold=False)
    _wait_for(b, WAITING)
    (tmp_path / "marks.release").touch()
    out_b = _wait_for(b, "result").split()
    out_a = _wait_for(a, "result").split()
    a.wait(30), b.wait(30)
    assert len(_solves(tmp_path)) == 1  # solved once
    assert out_a[1] == out_b[1] == "9.767"
    assert out_a[2] == "False" and out_b[2] == "True"  # b's came from the cache …
    assert out_b[3] == "1"  # … after waiting for a's claim


@pytest.mark.skipif(cache_mod.fcntl is None, reason="needs POSIX flock")
def test_a_killed_solver_blocks_nobody(tmp_path):
    a = _start(tmp_path, "simulator", hold=True)
    _wait_for(a, "solving")
    b = _start(tmp_path, "simulator", hold=False)
    _wait_for(b, WAITING)
    a.send_signal(signal.SIGKILL)
    a.wait(30)
    out_b = _wait_for(b, "result").split()
    b.wait(30)
    assert out_b[1] == "9.767" and out_b[2] == "False"  # b solved it itself, after the wait
    assert out_b[3] == "1"
    assert len(_solves(tmp_path)) == 2


def test_claims_in_one_process_do_not_wait_on_themselves(tmp_path):
    cache = GraspCache(tmp_path)
    with cache.claim(_job()):
        inner = cache.acquire(_job(), wait=False)
        assert inner is not None  # re-entrant
        inner.release()
        assert GraspCache(tmp_path).acquire(_job(), wait=False) is not None  # same process, other object
    assert cache.waits == 0


def test_a_package_in_the_key_covers_all_its_modules(tmp_path, monkeypatch):
    pkg = tmp_path / "famtest"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("A = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    before = module_source("famtest")
    (pkg / "sub" / "b.py").write_text("B = 2\n")  # a family added in a subfolder
    assert module_source("famtest") != before and b"B = 2" in module_source("famtest")

import os

import pytest

# rerun's CLI writes an analytics config under HOME on first use; keep tests hermetic
# (set before anything imports rerun).
os.environ.setdefault("RERUN_ANALYTICS", "0")

from labcore.workflow.session import estimate_samples, load_inputs  # noqa: E402
from sim.cache import GraspCache  # noqa: E402
from sim.mesh import MeshSettings  # noqa: E402


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", help="also run the tests marked slow (full FEM runs)")


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: minutes of FEM when the grasp cache is cold; run with --runslow")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow (minutes of FEM cold): run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


# -- fixtures shared by the layers' tests ------------------------------------------------------
@pytest.fixture(scope="session")
def example_inputs():
    """The built-in G20 example: (measurements, samples)."""
    return load_inputs(None)


@pytest.fixture(scope="session")
def example_estimates(example_inputs):
    """Stage 2 on the built-in example with the influence model's default settings."""
    return estimate_samples(*example_inputs, model="influence")


@pytest.fixture
def grasp_cache(tmp_path):
    """An empty grasp cache of this test's own."""
    return GraspCache(tmp_path / "grasps")


@pytest.fixture(scope="session")
def coarse_mesh():
    """Element sizes doubled: about a second per grasp."""
    return MeshSettings().scaled(2.0)


# -- the twin's test modules (test_twin_probe, test_twin_model) ----------------------------------
@pytest.fixture(scope="module")
def scene():
    """One SAPIEN bench scene per module."""
    from sim.scene import BenchScene  # lazy: SAPIEN's import costs seconds; only the twin's tests need it

    return BenchScene("G20")


@pytest.fixture(scope="module")
def calibrations(scene):
    """The twin gripper's calibrations (gap and force), once per module."""
    from hardware.twin import GripperTruth, build_sim_bench, calibrate_twin_gripper  # lazy: as above

    bench = build_sim_bench(None, "G20", truth=GripperTruth.drawn(0), seed=7, scene=scene)
    return calibrate_twin_gripper(bench)


@pytest.fixture
def centred_tables_only(monkeypatch):
    """The built-in surrogate as a gripper with only its centred table would have it: the
    off-centre and edge files left out (what a table lacking a group does, with the shipped
    tables covering every group)."""
    from labcore.stages import surrogate

    monkeypatch.setattr(surrogate, "BUILTIN_FILES", {"center": surrogate.BUILTIN_FILES["center"]})
    surrogate._builtin_union.cache_clear()
    yield
    surrogate._builtin_union.cache_clear()

import os

import pytest

# rerun's CLI writes an analytics config under HOME on first use; keep tests hermetic.
os.environ.setdefault("RERUN_ANALYTICS", "0")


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

"""Start-up: ``python -m labcore --help`` and ``import labcore`` load no heavy library (issue 21).

The set of modules is guarded, not the time (timings belong to bench/cli_overhead.py): each
library named here costs 0.1–1 s to import, and a command pays only for the ones it uses."""

import subprocess
import sys

import pytest

from labcore.commands import COMMANDS

#: what neither the help nor ``import labcore``/``import sim`` may load
HEAVY = ("numpy", "scipy", "pandas", "pyarrow", "trimesh", "manifold3d", "rerun", "rich", "felupe", "gmsh",
         "sapien", "cv2", "marimo", "dask", "pymycobot", "pyrealsense2", "sim.fem", "hardware.twin")


def _loaded(code: str) -> set[str]:
    probe = f"import sys\n{code}\nprint('--modules--', *sorted(sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return set(out.stdout.split("--modules--")[-1].split())  # after the help text the code printed


def _heavy(modules: set[str]) -> list[str]:
    return sorted(m for m in modules if m.split(".")[0] in HEAVY or m in HEAVY)


@pytest.mark.parametrize("code", [
    "from labcore.commands.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass",
    "import labcore",
    "import sim",
    "import labcore, sim",
])
def test_help_and_the_packages_import_nothing_heavy(code):
    assert _heavy(_loaded(code)) == []


def test_the_help_lists_every_command():
    out = subprocess.run([sys.executable, "-m", "labcore", "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for name, command in COMMANDS.items():
        assert name in out.stdout
        assert command.help.split()[0] in out.stdout


def test_a_command_loads_its_own_module_only():
    """``squeeze`` registers its parser without the estimation's or the bench's modules."""
    mods = _loaded("from labcore.commands.cli import main\ntry:\n    main(['squeeze', '--help'])\nexcept SystemExit:\n    pass")
    assert "labcore.commands.squeeze" in mods
    assert not {"labcore.commands.estimate", "labcore.commands.select", "hardware.commands"} & mods


def test_the_lazy_names_are_the_same_objects():
    import labcore
    import sim
    from labcore.workflow.api import estimate
    from labcore.stages.estimation import estimate as estimate_one
    from sim.grasp import squeeze

    assert labcore.estimate is estimate and labcore.estimate_influence is estimate_one and sim.squeeze is squeeze
    assert set(labcore.__all__) <= set(dir(labcore))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        labcore.nope  # noqa: B018

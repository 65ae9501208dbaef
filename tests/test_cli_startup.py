"""Start-up: ``python -m labcore --help`` and ``import labcore`` load no heavy library, and a
command loads only the libraries its path uses (issue 21).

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


#: what a run of ``estimate`` on the built-in example (physics, no --out) may not load: the
#: meshes of the metrics (trimesh, manifold3d, networkx: only a results file has them), the
#: recording (rerun: --record), the terminal's progress bar (rich.progress: a pipe gets lines),
#: the FEM engine's solvers (felupe, gmsh: the surrogate table answers) and the drivers
ESTIMATE_NEVER = ("trimesh", "manifold3d", "networkx", "rerun", "rich.progress", "felupe", "gmsh", "matplotlib",
                  "sapien", "cv2", "marimo", "dask", "pymycobot", "pyrealsense2", "hardware.twin")


def _run(argv: list[str]) -> str:
    return ("from labcore.commands.cli import main\nimport contextlib, io\n"
            f"with contextlib.redirect_stdout(io.StringIO()):\n    assert main({argv!r}) == 0")


def _among(modules: set[str], names) -> list[str]:
    return sorted(m for m in modules if any(m == n or m.startswith(n + ".") for n in names))


def test_estimate_on_the_example_loads_only_what_it_uses():
    """The default path of ``estimate`` (the physics model on the example): no meshes, no
    recording, no progress bar, no FEM solver. The set of modules is guarded, not the time."""
    mods = _loaded(_run(["estimate"]))
    assert "labcore.stages.physics_estimation" in mods  # it did run the physics model
    assert _among(mods, ESTIMATE_NEVER) == []


def test_estimate_with_a_results_file_makes_its_metrics():
    """--out writes the metrics made on meshes, so that run loads trimesh: the guard above is
    about the path without a file, not a lost metric."""
    import json
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "est.json"
        mods = _loaded(_run(["estimate", "--out", str(out)]))
        assert "trimesh" in mods
        known = [r for r in json.loads(out.read_text())["results"] if "truth" in r]
        assert known and all("iou" in r["metrics"] and "surface_distance_mm" in r["metrics"] for r in known)


@pytest.mark.parametrize("command", ["select", "correct", "squeeze"])
def test_the_commands_without_the_physics_model_import_no_scipy(command):
    """``select``, ``correct --model influence`` and a cached ``squeeze`` use neither scipy nor
    the meshes at start-up: the physics model (scipy's interpolators) is loaded by name where it
    runs (``labcore.models``), the mesh metrics only for a results file. Guarded on the modules
    the command's module and the workflow load, which a run on a cold cache would not change."""
    mods = _loaded(f"import labcore.commands.{command}, labcore.workflow.session, labcore.commands.views")
    assert _among(mods, ("scipy", "trimesh", "manifold3d", "networkx", "rerun", "rich.progress",
                         "labcore.stages.physics_estimation", "labcore.models.physics_session")) == []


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

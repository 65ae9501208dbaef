"""Layers import downward only (issue 7 §1), checked on the source with ``ast``:

    core     geometry, cavities, locations, data, metrics, errors, weighing, atomic   (no sim, rich, argparse, rerun)
    stages   selection, estimation, correction (the Simulator protocol); the physics model's
             measurement model, surrogate table, estimator and correction; robust_fit (the
             Huber loss, BIC and batched solver they share)
    sim      the FEM engine, cache and batch runner: core only         (never prints: no rich)
    session  labcore.session (the workflow), labcore.recording (Rerun), the physics model's
             workflow (labcore.physics_session) and calibration (labcore.model_calibration)
    front    labcore.cli, labcore.commands, apps/, hardware/, bench/

A module imports only from its own layer or the ones above it in this list. Project imports
sit at the top of a module, never inside a function (no import dodging a cycle); the one
exception is a deliberate lazy import (start-up cost, an optional driver), marked on its line
with ``# lazy: <why>``. A new module
gets its layer here; ``test_every_module_has_a_layer`` says so when one is missing.
"""

from __future__ import annotations

import ast
import fnmatch
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("labcore", "sim", "hardware", "apps")

LAYERS: list[tuple[str, list[str]]] = [
    ("core", ["labcore.geometry", "labcore.cavities", "labcore.cavities.*", "labcore.cavity_syntax", "labcore.reference",
              "labcore.locations", "labcore.data", "labcore.metrics", "labcore.errors", "labcore.weighing",
              "labcore.ties", "labcore.lazy", "labcore.outputs", "labcore.atomic"]),
    ("stages", ["labcore", "labcore.selection", "labcore.estimation", "labcore.estimation.*", "labcore.correction",
                "labcore.calibration_file", "labcore.measurement_model", "labcore.surrogate", "labcore.surrogate_file",
                "labcore.unexplained", "labcore.physics_estimation", "labcore.physics_correction",
                "labcore.robust_fit", "labcore.next_grasp"]),
    ("sim", ["sim", "sim.*"]),
    ("session", ["labcore.session", "labcore.api", "labcore.models", "labcore.models.*", "labcore.recording", "labcore.blueprints", "labcore.guided_session",
                 "labcore.physics_session", "labcore.model_calibration", "labcore.calibrated_baseline"]),
    ("front", ["labcore.cli", "labcore.__main__", "labcore.commands", "labcore.commands.*",
               "apps", "apps.*", "hardware", "hardware.*"]),
]
#: Third-party front-end libraries a layer below the front ends must not use.
FORBIDDEN = {"core": ("rich", "argparse", "rerun", "sim", "hardware", "apps"),
             "stages": ("rich", "argparse", "rerun", "sim", "hardware", "apps"),
             "sim": ("rich", "argparse", "rerun", "hardware", "apps"),
             "session": ("rich", "argparse", "hardware", "apps")}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PROJECT:
        for path in (ROOT / pkg).rglob("*.py") if (ROOT / pkg).is_dir() else []:
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def layer_of(module: str) -> int | None:
    for i, (_, patterns) in enumerate(LAYERS):
        if any(fnmatch.fnmatchcase(module, p) for p in patterns):
            return i
    return None


def _imports(module: str, path: Path) -> list[tuple[str, int, bool]]:
    """(imported module, line, inside a function) for every import of ``path``."""
    source = path.read_text()
    lines = source.splitlines()
    tree = ast.parse(source, str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []

    def visit(node, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            # a deliberate lazy import (start-up cost, an optional driver) says so on its line
            lazy = hasattr(child, "lineno") and "# lazy:" in lines[child.lineno - 1]
            in_function_here = in_function and not lazy
            if isinstance(child, ast.Import):
                found.extend((a.name, child.lineno, in_function_here) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    anchor = package.split(".")[: len(package.split(".")) - child.level + 1]
                    base = ".".join([*anchor, base] if base else anchor)
                # `from . import recording` imports the submodule labcore.recording
                for a in child.names:
                    full = f"{base}.{a.name}"
                    found.append((full if full in MODULES else base, child.lineno, in_function_here))
            visit(child, inner)

    visit(tree, False)
    return found


def test_every_module_has_a_layer():
    missing = [m for m in MODULES if layer_of(m) is None]
    assert not missing, f"give these modules a layer in tests/test_layers.py: {missing}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_go_downward_only(module):
    mine = layer_of(module)
    if mine is None:
        pytest.skip("no layer (see test_every_module_has_a_layer)")
    name = LAYERS[mine][0]
    bad = []
    for target, line, in_function in _imports(module, MODULES[module]):
        top = target.split(".")[0]
        if top in FORBIDDEN.get(name, ()):
            bad.append(f"line {line}: {name} module imports {target}")
        if top in PROJECT:
            theirs = layer_of(target)
            if theirs is not None and theirs > mine:
                bad.append(f"line {line}: {name} imports {target} ({LAYERS[theirs][0]}, a higher layer)")
            if in_function:
                bad.append(f"line {line}: function-local import of {target} (import project modules at the top)")
    assert not bad, f"{module}:\n" + "\n".join(bad)


def test_the_checker_sees_an_upward_import(tmp_path):
    """The AST walk resolves relative imports and finds function-local ones."""
    src = tmp_path / "geometry.py"
    src.write_text("from .session import x\n\ndef f():\n    from . import cli\n")
    found = _imports("labcore.geometry", src)
    assert ("labcore.session", 1, False) in found and ("labcore.cli", 4, True) in found
    assert layer_of("labcore.session") > layer_of("labcore.geometry")

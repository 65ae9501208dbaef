"""Layers import downward only (issue 7 §1, by folder since issue 19 §3), checked on the source
with ``ast``. Each folder is one layer, and the layers stack in this order:

    core      labcore/core, labcore/core/cavities: geometry, cavity families, syntax, locations,
              data, weighing, metrics, errors, the file formats, the robust fit   (no sim, rich, argparse, rerun)
    stages    labcore/stages, labcore/stages/estimation: selection, both models' stage 2 and 3
    sim       sim: the FEM engine, cache, batch runner and the twin's scene: core only   (never prints)
    recording labcore/recording: Rerun recordings and blueprints
    models    labcore/models: the models behind one interface, their registry and calibration
    workflow  labcore/workflow: estimate_samples / correct_samples, the API, the session store
    front     labcore (the package and ``python -m labcore``), labcore/commands, hardware, apps

A module imports only from its own layer or the ones above it in this list, and no folder
imports a folder that imports it back. Project imports sit at the top of a module, never
inside a function (no import dodging a cycle); the one exception is a deliberate lazy import
(start-up cost, an optional driver), marked on its line with ``# lazy: <why>``. A new folder
gets its layer here; ``test_every_module_has_a_layer`` says so when one is missing.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("labcore", "sim", "hardware", "apps")

LAYERS: list[tuple[str, list[str]]] = [
    ("core", ["labcore/core", "labcore/core/cavities"]),
    ("stages", ["labcore/stages", "labcore/stages/estimation"]),
    ("sim", ["sim"]),
    ("recording", ["labcore/recording"]),
    ("models", ["labcore/models"]),
    ("workflow", ["labcore/workflow"]),
    ("front", ["labcore", "labcore/commands", "hardware", "apps"]),
]
#: Third-party front-end libraries a layer below the front ends must not use.
FORBIDDEN = {"core": ("rich", "argparse", "rerun", "sim", "hardware", "apps"),
             "stages": ("rich", "argparse", "rerun", "sim", "hardware", "apps"),
             "sim": ("rich", "argparse", "rerun", "hardware", "apps"),
             "recording": ("rich", "argparse", "sim", "hardware", "apps"),
             "models": ("rich", "argparse", "hardware", "apps"),
             "workflow": ("rich", "argparse", "hardware", "apps")}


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


def folder_of(module: str) -> str:
    """The folder a module's file is in, relative to the root (``labcore/core``)."""
    return MODULES[module].parent.relative_to(ROOT).as_posix()


def layer_of(module: str) -> int | None:
    """The layer of the folder of ``module`` (an imported name resolves to its longest module)."""
    parts = module.split(".")
    while parts and ".".join(parts) not in MODULES:
        parts.pop()
    if not parts:
        return None
    folder = folder_of(".".join(parts))
    return next((i for i, (_, folders) in enumerate(LAYERS) if folder in folders), None)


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


def _folder_edges() -> dict[str, set[str]]:
    """folder -> the project folders its modules import (lazy imports included)."""
    edges: dict[str, set[str]] = {}
    for module, path in MODULES.items():
        mine = edges.setdefault(folder_of(module), set())
        for target, _, _ in _imports(module, path):
            parts = target.split(".")
            while parts and ".".join(parts) not in MODULES:
                parts.pop()
            if parts and folder_of(".".join(parts)) != folder_of(module):
                mine.add(folder_of(".".join(parts)))
    return edges


def _circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The folders that reach themselves again, as cycles (a depth-first search)."""
    found, state = [], {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = "open"
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == "open":
                found.append(path[path.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, [*path, nxt])
        state[node] = "done"

    for node in sorted(edges):
        if node not in state:
            visit(node, [node])
    return found


def test_no_folder_imports_a_folder_that_imports_it_back():
    circles = _circles(_folder_edges())
    assert not circles, "folder import circles:\n" + "\n".join(" -> ".join(c) for c in circles)


def test_the_circle_check_finds_a_circle():
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
    assert _circles({"a": {"b"}, "b": set()}) == []


def test_the_checker_sees_an_upward_import(tmp_path):
    """The AST walk resolves relative imports and finds function-local ones."""
    src = tmp_path / "geometry.py"
    src.write_text("from ..workflow.session import x\n\ndef f():\n    from ..commands import cli\n")
    found = _imports("labcore.core.geometry", src)
    assert ("labcore.workflow.session", 1, False) in found and ("labcore.commands.cli", 4, True) in found
    assert layer_of("labcore.workflow.session") > layer_of("labcore.core.geometry")

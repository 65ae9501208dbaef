"""Names a package exports but loads on first use (PEP 562).

``labcore`` and ``sim`` export the stages and the FEM engine, which pull in scipy, pandas,
trimesh, gmsh and felupe (seconds of imports). A package that imports them eagerly makes
every command, and the CLI's help, pay for all of them; with these hooks ``import labcore``
costs nothing and ``labcore.estimate`` imports what it needs when first touched."""

from __future__ import annotations

import importlib
from collections.abc import Callable


def lazy_exports(package: str, namespace: dict, exports: dict[str, tuple[str, ...]]
                 ) -> tuple[list[str], Callable[[str], object], Callable[[], list[str]]]:
    """``(__all__, __getattr__, __dir__)`` for ``package``, whose ``exports`` map a submodule
    (``".estimation"``) to the names it provides; ``namespace`` is the package's globals(),
    where a loaded name is kept so the next look-up is a plain attribute."""
    module_of = {name: module for module, names in exports.items() for name in names}

    def __getattr__(name: str):
        if name not in module_of:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module_of[name], package), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted({*namespace, *module_of})

    return sorted(module_of), __getattr__, __dir__

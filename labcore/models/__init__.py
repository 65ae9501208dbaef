"""The stage-2/3 models, registered by name (issue 19).

A model is one object (``labcore.models.base.Model``): its stage 2 over a measurement table,
its stage 3 on one estimate, and the JSON record of each. The workflow (``labcore.workflow.session``),
the CLI and the recordings ask this registry for the model by name (or, for an estimate,
by the name it carries) and never test a model's name themselves.

    from labcore import models
    models.get("physics").estimate(measurements, samples, models.EstimateRequest())
    models.names()          # ('influence', 'physics'): the registered models, in order
    models.CHOICES          # what --model accepts: 'auto' and every registered model

A third model is one module with a ``MODEL`` object and one entry in ``REGISTRY`` (or, from
a script or a test, ``register(model)``). The registry names a module, not the object, so
that asking which models exist loads none of them: the physics model pulls in scipy's
interpolators and the surrogate tables.
"""

from __future__ import annotations

import importlib

from .base import AUTO, CorrectionEvent, EstimateRequest, Model, ModelChoice

__all__ = ["AUTO", "CHOICES", "CorrectionEvent", "DEFAULT_MODEL", "EstimateRequest", "Model", "ModelChoice",
           "REGISTRY", "get", "names", "of", "register"]

#: name -> the module holding its ``MODEL``; the order is the order ``--model auto`` tries them
#: (``labcore.models.choice``): the first that can run on the data, the last one always can
REGISTRY: dict[str, str] = {
    "physics": "labcore.models.physics",
    "influence": "labcore.models.influence",
}
#: models registered from a script or a test (``register``): name -> the object itself
_REGISTERED: dict[str, Model] = {}
DEFAULT_MODEL = AUTO


def names() -> tuple[str, ...]:
    """The registered models, in the order ``auto`` tries them."""
    return tuple(dict.fromkeys([*REGISTRY, *_REGISTERED]))


def _choices() -> tuple[str, ...]:
    return (AUTO, *sorted(names()))


def get(name: str) -> Model:
    """The model registered as ``name``; ``ValueError`` naming the known ones otherwise."""
    if name in _REGISTERED:
        return _REGISTERED[name]
    if name not in REGISTRY:
        raise ValueError(f"unknown model {name!r} (known: {', '.join(_choices())})")
    return importlib.import_module(REGISTRY[name]).MODEL


def of(estimate) -> Model:
    """The model that made ``estimate`` (its ``model`` attribute names it)."""
    return get(estimate.model)


def register(model: Model) -> None:
    """Add ``model`` under ``model.name`` (a script's or a test's own model); it is tried by
    ``auto`` after the built-in ones."""
    _REGISTERED[model.name] = model


def unregister(name: str) -> None:
    _REGISTERED.pop(name, None)


def __getattr__(name: str):
    if name == "CHOICES":  # computed: a registered model is a choice too
        return _choices()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

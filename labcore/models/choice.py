"""``--model``: the one place a run's stage-2 model is chosen, for every front end.

A model asked for by name is taken as asked. ``auto`` asks each registered model in the
registry's order (``labcore.models.REGISTRY``) whether it can run on the data as asked
(``Model.offer``) and takes the first that can; its reason says why the ones before it
could not, so the output names what would have to change for them.
"""

from __future__ import annotations

from ..core.errors import InputError
from . import AUTO, get, names
from .base import EstimateRequest, ModelChoice


def choose_model(requested: str, measurements, request: EstimateRequest | None = None,
                 coverage=None) -> ModelChoice:
    """The model for ``measurements`` as ``requested`` ('auto' or a registered name)."""
    known = (AUTO, *sorted(names()))
    if requested not in known:
        raise InputError(f"--model: unknown model {requested!r} (known: {', '.join(known)})")
    if requested != AUTO:
        return ModelChoice(requested, f"--model {requested} was asked for")
    request = request or EstimateRequest()
    refusals = []
    for name in names():
        offer = get(name).offer(measurements, request, coverage)
        if isinstance(offer, ModelChoice):
            reason = "; ".join(refusals) if refusals else offer.reason
            return ModelChoice(offer.model, f"auto: {reason}", offer.calibration)
        refusals.append(offer)
    raise InputError(f"--model auto: no model can run on these data ({'; '.join(refusals)})")

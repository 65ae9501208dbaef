"""Output files of the commands: checking a path before any work, and writing results JSON.

Light on purpose (stdlib only): every command checks its output paths first, and a command
that does nothing else with the workflow (``squeeze``) must not import it to do so."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from . import atomic
from .errors import InputError


def check_output_path(path: str | Path | None, option: str) -> None:
    """Refuse an output path that cannot be written, before any computing: a folder, a parent
    that is a file or does not exist (a typo must not create folders), a folder without write
    permission (InputError naming the option)."""
    if path is None:
        return
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{option} {p}: is a folder; give a file name")
    parent = p.parent
    if not parent.exists():
        above = parent
        while not above.exists() and above != above.parent:
            above = above.parent
        if above.is_dir():
            raise InputError(f"{option} {p}: the folder {parent} does not exist (make it first, or check the path)")
        parent = above
    if not parent.is_dir():
        raise InputError(f"{option} {p}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{option} {p}: cannot write in {parent}")


def finite_json(obj):
    """JSON-ready with every non-finite float as null (strict JSON: NaN is not JSON), through
    dicts, lists and tuples; the results files, the calibration file and the surrogate tables."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    return obj


def write_json(path: str | Path | None, payload: dict) -> None:
    """Write ``payload`` as strict JSON (NaN as null), durably and atomically
    (``labcore.core.atomic``): a crash leaves the old file or the new one, never half of one."""
    if path is None:
        return
    atomic.write_text(path, json.dumps(finite_json(payload), indent=2, allow_nan=False, default=_json_default))


def _json_default(obj):
    """numpy scalars and arrays (which the payloads may carry) as plain JSON values."""
    if hasattr(obj, "tolist"):
        return finite_json(obj.tolist())
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")

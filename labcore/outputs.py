"""Output files of the commands: checking a path before any work, and writing results JSON.

Light on purpose (stdlib only): every command checks its output paths first, and a command
that does nothing else with the workflow (``squeeze``) must not import it to do so."""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

from .errors import InputError


def check_output_path(path: str | Path | None, option: str) -> None:
    """Refuse an output path that cannot be written, before any computing: a folder, a parent
    that is a file, a folder without write permission (InputError naming the option)."""
    if path is None:
        return
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{option} {p}: is a folder; give a file name")
    parent = p.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"{option} {p}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{option} {p}: cannot write in {parent}")


def _strict(obj):
    """JSON-ready with non-finite floats as null (strict JSON: NaN is not JSON)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict(v) for v in obj]
    return obj


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: the mode a plain open() would give a new file under this process's umask
_FILE_MODE = 0o666 & ~_umask()


def write_json(path: str | Path | None, payload: dict) -> None:
    """Write ``payload`` as strict JSON (NaN as null), durably and atomically: a temporary file
    beside it, fsynced, renamed over the target, the folder fsynced. A crash leaves the old
    file or the new one, never half of one, and no temporary file."""
    if path is None:
        return
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(_strict(payload), indent=2, allow_nan=False, default=_json_default)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, _FILE_MODE)  # mkstemp makes it 0600: a result file reads like any other
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    try:
        dfd = os.open(p.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:  # not possible everywhere (Windows): the rename is still atomic
        pass


def _json_default(obj):
    """numpy scalars and arrays (which the payloads may carry) as plain JSON values."""
    if hasattr(obj, "tolist"):
        return _strict(obj.tolist())
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")

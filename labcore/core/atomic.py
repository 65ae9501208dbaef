"""Durable, atomic output files: written to a temporary file beside the target, fsynced, then
renamed over it (``os.replace``, atomic on POSIX), the folder fsynced. A crash or an
interrupt leaves the old file or the new one, never half of one, and no temporary file.

``write_text`` for text; ``replacing(path)`` for writers that want a path of their own
(pandas' ``to_csv``, Rerun's ``save``): it yields the temporary path and renames it only when
the block ends without an exception (else the temporary file is removed).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: the mode a plain open() would give a new file under this process's umask
FILE_MODE = 0o666 & ~_umask()


def fsync_folder(folder: Path) -> None:
    """Make a rename durable (POSIX: fsync the folder; not possible everywhere, e.g. Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _temp_beside(p: Path) -> str:
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    os.fchmod(fd, FILE_MODE)  # mkstemp makes it 0600: an output reads like any other file
    os.close(fd)
    return tmp


def _commit(tmp: str, p: Path) -> None:
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, p)
    fsync_folder(p.parent)


@contextmanager
def replacing(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path beside ``path``; renamed over ``path`` when the block succeeds."""
    p = Path(path)
    tmp = _temp_beside(p)
    try:
        yield Path(tmp)
        _commit(tmp, p)
    except BaseException:  # an interrupt too: no partial output, no temporary file
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically and durably."""
    with replacing(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write(text)


def content_sha256(obj) -> str:
    """sha256 (hex) of an object's canonical JSON (sorted keys, no spaces): the same content
    gives the same hash whatever the file's layout, so a results file can name what it used."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()

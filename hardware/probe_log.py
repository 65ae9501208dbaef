"""Which run a probe log belongs to, and the check of ``probe --out`` before anything runs.

``probe --out run.csv`` writes three files: the measurement table ``run.csv``, the raw signals
``run.csv.raw.jsonl`` and, first of all, the run's identity ``run.csv.run.json`` (what was
probed: the twin's cavity and settings or the bench configuration's hash, the sample, the
gripper, the gripper calibrations' hashes, the locations and the repetitions; for ``--adaptive``
the design's budget, particles, seed, surrogate table and measurement model), written by
temp-file-and-rename. ``--adaptive`` adds its decisions, ``run.csv.adaptive.jsonl``. The table itself keeps the plain header that ``estimate`` reads.

``check_out`` decides, reading only, whether the run may start (``"new"``) or resume on
files it wrote (``"resume"``); anything else is a ``ProbeOutError`` naming the file and the
difference, raised before a byte is written: probe never appends to, repairs or truncates a
file that is not a probe log of the same run. The torn last row of its own log (a crash) is
still repaired by ``labcore.core.data.MeasurementLog`` on resume, as before.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
from pathlib import Path

from labcore.core import atomic
from labcore.core.data import COLUMNS
from labcore.core.errors import InputError
from labcore.core.outputs import check_output_path, write_json

from .adaptive import decisions_path
from .probe import raw_path_for

SCHEMA = "cavitylab.probe_run"
VERSION = 1
#: the keys whose values must agree for a log to be resumed, in the order differences are named
IDENTITY_KEYS = ("source", "cavity", "twin", "bench_config", "sample", "gripper", "calibrations", "locations",
                 "repetitions", "adaptive")


class ProbeOutError(InputError):
    """``--out`` names a file that this run may not write (exit 2)."""


raw_path = raw_path_for  # the raw signals beside the table (hardware.probe)


def max_repetition(run: dict) -> int:
    """The largest repetition number a reading of ``run`` may carry: its repetitions, or, for an
    adaptive run (``hardware.adaptive``: a group's k-th grasp takes the k-th block of them),
    that many for each grasp of its budget."""
    adaptive = run.get("adaptive")
    return run["repetitions"] * (int(adaptive["max_grasps"]) if adaptive else 1)


def run_path(out: Path) -> Path:
    return out.with_name(out.name + ".run.json")


def content_hash(obj) -> str:
    """The first 16 hex digits of the sha256 of an object's canonical JSON: equal content, equal hash."""
    return atomic.content_sha256(obj)[:16]


def file_hash(path: Path) -> str:
    """The first 16 hex digits of the sha256 of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def calibration_identity(calibrations: dict) -> dict:
    """Per kind: the calibration's date and the hash of its content (``Calibration.to_dict``)."""
    return {kind: {"date": str(cal.to_dict().get("date")), "sha256": content_hash(cal.to_dict())}
            for kind, cal in sorted(calibrations.items())}


def identity(**fields) -> dict:
    """The run identity written to ``<out>.run.json``; ``fields`` are ``IDENTITY_KEYS`` (None ones left out)."""
    unknown = set(fields) - set(IDENTITY_KEYS)
    if unknown:
        raise TypeError(f"not identity keys: {sorted(unknown)}")
    d = {"schema": SCHEMA, "version": VERSION, **{k: v for k, v in fields.items() if v is not None}}
    return json.loads(json.dumps(d))  # as it reads back from the file (tuples as lists), to compare like with like


def _shown(value) -> str:
    if isinstance(value, dict):
        return json.dumps(value, sort_keys=True)
    if isinstance(value, list):
        return ",".join(map(str, value))
    return str(value)


def differences(logged: dict, this: dict) -> list[str]:
    """What differs between the logged run and this one, one phrase per key."""
    out = []
    for k in IDENTITY_KEYS:
        a, b = logged.get(k), this.get(k)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            for sub in sorted(set(a) | set(b)):
                if a.get(sub) != b.get(sub):
                    out.append(f"{k}.{sub}: the log's {_shown(a.get(sub))}, this run's {_shown(b.get(sub))}")
        else:
            out.append(f"{k}: the log's {_shown(a)}, this run's {_shown(b)}")
    return out


def _read_run(side: Path) -> dict:
    try:
        d = json.loads(side.read_text())
    except (OSError, ValueError) as exc:
        raise ProbeOutError(f"{side}: not a probe run file ({exc}); probe will not write beside it: "
                            "give another --out") from None
    if not isinstance(d, dict) or d.get("schema") != SCHEMA:
        raise ProbeOutError(f"{side}: not a probe run file (no schema {SCHEMA!r}); probe will not write beside it: "
                            "give another --out")
    if d.get("version") != VERSION:
        raise ProbeOutError(f"{side}: probe run format version {d.get('version')!r}, this cavitylab writes "
                            f"{VERSION}: give another --out")
    return d


def _check_rows(out: Path, run: dict) -> None:
    """Every complete row of the table is a reading of this run (a torn last row is the
    log's own business, repaired on open); the header is the table's, or a cut prefix of it."""
    data = out.read_bytes()
    header = (",".join(COLUMNS) + "\r\n").encode()
    end = data.rfind(b"\n") + 1
    if end == 0:  # no complete line: empty, or the header cut by a crash
        if not header.startswith(data):
            raise ProbeOutError(f"{out}: not a probe log (its only line, {data[:60]!r}, is not the header "
                                f"{','.join(COLUMNS)}): probe leaves it as it is; give another --out")
        return
    try:
        rows = list(csv.reader(io.StringIO(data[:end].decode("utf-8"), newline="")))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ProbeOutError(f"{out}: not a probe log ({exc}): probe leaves it as it is; give another --out") from None
    if not rows or rows[0] != COLUMNS:
        raise ProbeOutError(f"{out}: not a probe log (header {','.join(rows[0]) if rows else ''!r}, expected "
                            f"{','.join(COLUMNS)}): probe leaves it as it is; give another --out")
    jaws = {s + g for g in run["locations"] for s in "+-"}
    for n, row in enumerate(rows[1:], start=2):
        sample, gripper, location, rep = (row + [""] * 4)[:4]
        ok = (sample == run["sample"] and gripper == run["gripper"] and location in jaws
              and rep.isdigit() and 1 <= int(rep) <= max_repetition(run))
        if not ok:
            raise ProbeOutError(f"{out}: line {n} ({','.join(row[:4])}) is not a reading of the run in "
                                f"{run_path(out).name} ({run['sample']}/{run['gripper']}, "
                                f"{','.join(run['locations'])} × {run['repetitions']}): the table was changed by "
                                "hand; probe leaves it as it is; give another --out")


def check_out(out: str | os.PathLike, this: dict) -> str:
    """``"new"`` or ``"resume"``, reading only; ``ProbeOutError`` when the run may not write ``out``."""
    out = Path(out)
    check_output_path(out, "--out")  # a folder, a missing folder, no write permission
    side = run_path(out)
    present = [p for p in (out, raw_path(out), decisions_path(out)) if p.exists()]
    if not side.exists():
        if present:
            raise ProbeOutError(f"{present[0]}: exists and is not a probe log of this command (no {side.name} "
                                "beside it records its run): probe never writes into a file it did not create; "
                                "give another --out")
        return "new"
    logged = _read_run(side)
    if not present:
        return "new"  # a run file without data (a run refused before its first grasp): replaced
    diff = differences(logged, this)
    if diff:
        raise ProbeOutError(f"{out}: a probe log of another run ({side.name}: {'; '.join(diff)}): resuming needs "
                            "the same run; give another --out")
    if out.exists():
        _check_rows(out, logged)
    return "resume"


def start(out: str | os.PathLike, this: dict, state: str) -> None:
    """Record the run beside the table (atomically) before its first byte: a new run only."""
    if state == "new":
        write_json(run_path(Path(out)), this)

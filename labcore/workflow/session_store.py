"""The session store: one guided session's folder, ``recordings/<session-id>/``.

What a script needs to read or continue a session the apps ran, without the apps: the
folder's ``session.json`` (gripper, bench, the twin's hidden cavity for the review), its
measurement log (``measurements.csv``, written durably reading by reading, so a session that
crashed resumes from it) and the JSON files of its steps, each written atomically and fsynced.
The steps themselves (calibration, selection, probing, estimation, correction) are the apps'
glue, ``apps/guided.py``.
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass, field
from pathlib import Path

from ..core.data import MeasurementLog
from ..core.geometry import Cavity, parse_cavity
from ..core.locations import GRIPPERS, Gripper
from ..core.outputs import write_json

SAMPLE = "hidden"  # the sample name of the cube under test in the measurement log
BASELINE_SAMPLE = "homogeneous"  # the solid cube the calibration squeezes


class WorkflowError(RuntimeError):
    """A step cannot run: the message says what it needs."""


@dataclass
class Session:
    """One guided session: everything it produces lives in ``folder``."""

    folder: Path
    gripper: Gripper
    hidden: Cavity | None = None  # the simulated bench's cavity (None on the real bench)
    info: dict = field(default_factory=dict)

    @property
    def id(self) -> str:
        return self.folder.name

    @property
    def log(self) -> MeasurementLog:
        return MeasurementLog(self.folder / "measurements.csv")

    def path(self, name: str) -> Path:
        return self.folder / name

    def save_json(self, name: str, payload: dict) -> Path:
        """Write ``name`` durably and atomically (fsynced, renamed over the old one: a crash
        leaves the old file or the new one, never half of one); non-finite numbers as null,
        anything else not JSON as its text."""
        p = self.path(name)
        write_json(p, json.loads(json.dumps(payload, allow_nan=True, default=str)))
        return p

    def load_json(self, name: str) -> dict | None:
        p = self.path(name)
        return json.loads(p.read_text()) if p.exists() else None


def new_session(root: str | Path, gripper: str = "G20", hidden: Cavity | None = None,
                session_id: str | None = None) -> Session:
    """Create ``root/<session-id>/`` with its ``session.json`` (the hidden cavity is stored
    there for the review, never shown by the session app before the estimate)."""
    sid = session_id or dt.datetime.now(dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    folder = Path(root) / sid
    if (folder / "session.json").exists():
        return open_session(folder)
    folder.mkdir(parents=True, exist_ok=True)
    s = Session(folder, GRIPPERS[gripper], hidden,
                {"id": sid, "gripper": gripper, "bench": "simulated" if hidden is not None else "real",
                 "hidden": None if hidden is None else str(hidden),
                 "started_utc": dt.datetime.now(dt.timezone.utc).isoformat()})
    s.save_json("session.json", s.info)
    return s


def open_session(folder: str | Path) -> Session:
    """Resume a session from its folder (after a crash or a closed tab)."""
    folder = Path(folder)
    info = json.loads((folder / "session.json").read_text())
    hidden = parse_cavity(info["hidden"]) if info.get("hidden") else None
    return Session(folder, GRIPPERS[info["gripper"]], hidden, info)


def list_sessions(root: str | Path) -> list[Path]:
    """Session folders under ``root``, newest first."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted((p.parent for p in root.glob("*/session.json")), key=lambda p: p.name, reverse=True)

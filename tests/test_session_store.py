"""The session store (issue 19 §3): a script reads and continues a guided session's folder with
the library alone, without the apps or their viewer."""

from __future__ import annotations

import json
import subprocess
import sys

from labcore.core.geometry import parse_cavity
from labcore.workflow.session_store import list_sessions, new_session, open_session


def test_a_session_folder_round_trips(tmp_path):
    s = new_session(tmp_path, "G25", parse_cavity("sphere:r=12"), session_id="s1")
    s.save_json("estimate.json", {"family": "sphere", "r": float("nan")})
    again = open_session(tmp_path / "s1")
    assert (again.id, again.gripper.name, str(again.hidden)) == ("s1", "G25", str(parse_cavity("sphere:r=12")))
    assert again.load_json("estimate.json") == {"family": "sphere", "r": None}  # non-finite as null
    assert again.load_json("correction.json") is None
    assert json.loads((tmp_path / "s1" / "session.json").read_text())["bench"] == "simulated"
    assert new_session(tmp_path, session_id="s1").info == again.info  # an existing id resumes, never overwrites
    new_session(tmp_path, session_id="s2")
    assert [p.name for p in list_sessions(tmp_path)] == ["s2", "s1"]
    assert list_sessions(tmp_path / "missing") == []


def test_the_store_needs_neither_the_apps_nor_rerun():
    code = ("import sys, labcore.workflow.session_store; "
            "print(sorted(m for m in ('apps', 'marimo', 'rerun', 'sim', 'hardware') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"

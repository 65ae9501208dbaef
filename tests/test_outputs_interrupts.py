"""Every output path is checked before the work and written by temp-file-and-rename; an
interrupted command (SIGTERM, SIGINT) stops its FEM workers and leaves no partial output; the
physics results JSON records the calibration used (issue 22, item 6)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import psutil
import pytest

from labcore.core import atomic
from labcore import recording
from labcore.commands.cli import main
from labcore.core.data import example_measurements_path
from labcore.stages.measurement_model import load_calibration

CALIBRATE = ["calibrate", "model", "--mesh-scale", "2", "--no-air", "--workers", "2", "--no-cache"]


def _fem_workers(proc: psutil.Process) -> list[psutil.Process]:
    try:
        return [k for k in proc.children(recursive=True) if "spawn_main" in " ".join(k.cmdline())]
    except psutil.Error:
        return []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="POSIX signals and process listing")
@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_an_interrupted_calibration_stops_its_fem_workers_and_writes_nothing(tmp_path, signum, code):
    # before: SIGTERM ended the command on the spot and its two FEM workers went on solving
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    out = tmp_path / "cal.json"
    # the command as a terminal starts it: a shell without job control starts background jobs
    # with SIGINT ignored, Python then installs no Ctrl-C handler, and the children inherit that
    # (a CI run launched with '&' saw the calibration finish and exit 2 instead of 130)
    p = subprocess.Popen([sys.executable, "-m", "labcore", *CALIBRATE, "--out", str(out)], env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    workers: list[psutil.Process] = []
    try:
        deadline = time.monotonic() + 120
        while len(workers) < 2 and time.monotonic() < deadline and p.poll() is None:
            workers = _fem_workers(psutil.Process(p.pid))
            time.sleep(0.1)
        assert len(workers) == 2, "the FEM workers did not start"
        p.send_signal(signum)
        rc = p.wait(timeout=60)
        err = p.stderr.read()
        assert rc == code, err  # what the command said, when it exits otherwise
        gone, alive = psutil.wait_procs(workers, timeout=15)
        assert alive == [], f"FEM workers left running: {[w.pid for w in alive]}"
        assert "interrupted" in err and "Traceback" not in err, err
        assert sorted(f.name for f in tmp_path.iterdir()) == []  # no output, no temporary file
    finally:
        for w in workers:
            if w.is_running():
                w.kill()
        if p.poll() is None:
            p.kill()
        p.wait(timeout=10)


@pytest.mark.parametrize("where", ["afile/cal.json", "missing/cal.json", "."])
def test_calibrate_model_checks_its_out_before_the_fem_work(tmp_path, monkeypatch, capsys, where):
    # before: 94 s of FEM, then NotADirectoryError (exit 1); a missing folder was created
    from labcore.commands import calibrate_model

    (tmp_path / "afile").write_text("x")
    monkeypatch.setattr(calibrate_model, "calibrate", lambda *a, **k: pytest.fail("the FEM work started"))
    assert main(["calibrate", "model", "--out", str(tmp_path / where)]) == 2
    assert "--out" in capsys.readouterr().err
    assert (tmp_path / "afile").read_text() == "x" and not (tmp_path / "missing").exists()


def test_surrogate_build_and_extend_check_their_out_first(tmp_path, monkeypatch, capsys):
    from labcore.commands import surrogate

    monkeypatch.setattr(surrogate, "build_table", lambda *a, **k: pytest.fail("the FEM work started"))
    monkeypatch.setattr(surrogate, "extend_table", lambda *a, **k: pytest.fail("the FEM work started"))
    bad = str(tmp_path / "missing" / "t.json")
    assert main(["surrogate", "build", "--gripper", "G20", "--out", bad]) == 2
    assert main(["surrogate", "extend", "--gripper", "G20", "--family", "sphere", "--add", "r=21", "--out", bad]) == 2
    assert capsys.readouterr().err.count("does not exist") == 2


@pytest.mark.parametrize("argv", [["estimate", "--model", "influence", "--out", "{tmp}/missing/r.json"],
                                  ["estimate", "--model", "influence", "--record", "{tmp}/missing/r.rrd"],
                                  ["calibrate", "gripper", "--out-dir", "{tmp}/afile"],
                                  ["calibrate", "gripper", "--out-dir", "{tmp}/missing/deeper"]])
def test_output_paths_in_a_missing_folder_or_under_a_file_are_refused(tmp_path, capsys, argv):
    (tmp_path / "afile").write_text("x")
    assert main([a.format(tmp=tmp_path) for a in argv]) == 2
    assert not (tmp_path / "missing").exists() and (tmp_path / "afile").read_text() == "x"
    assert "Traceback" not in capsys.readouterr().err


def test_the_physics_results_record_the_calibration_used(tmp_path):
    # before: with --calibration FILE the results JSON had no calibration block
    cal = tmp_path / "mine.json"
    cal.write_bytes(example_measurements_path().with_name("calibration_G20.json").read_bytes())
    out = tmp_path / "r.json"
    assert main(["estimate", "--model", "physics", "--calibration", str(cal), "--out", str(out)]) == 0
    block = json.loads(out.read_text())["calibration"]
    assert block["file"] == str(cal) and block["models"]["G20"]
    # the hash is over the calibration's content as read (canonical JSON), not its file's layout or path
    assert block["sha256"] == atomic.content_sha256(load_calibration(cal).to_dict())
    assert main(["estimate", "--model", "physics", "--out", str(tmp_path / "b.json")]) == 0
    builtin = json.loads((tmp_path / "b.json").read_text())["calibration"]
    assert builtin["sha256"] == block["sha256"] and builtin["file"].endswith("calibration_G20.json")
    assert main(["estimate", "--model", "physics", "--uncalibrated", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["calibration"] is None  # said, not left out


def test_an_interrupted_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "r.json"
    path.write_text("old")

    def interrupted(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(atomic.os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        atomic.write_text(path, "new")
    assert path.read_text() == "old" and [f.name for f in tmp_path.iterdir()] == ["r.json"]


def test_a_one_shot_recording_is_renamed_only_when_complete(tmp_path):
    path = tmp_path / "r.rrd"
    with pytest.raises(RuntimeError), recording.recording_file(path) as rec:
        recording.log_cube(rec)
        raise RuntimeError("the command failed")
    assert list(tmp_path.iterdir()) == []  # before: a partial .rrd
    with recording.recording_file(path) as rec:
        recording.log_cube(rec)
    assert [f.name for f in tmp_path.iterdir()] == ["r.rrd"] and path.stat().st_size > 0


def _sleep(seconds: float) -> float:
    time.sleep(seconds)
    return seconds


def test_stopped_workers_leave_nothing_for_the_exit_hook_to_wake():
    # before: the manager thread was looked up after shutdown() had dropped it, so it stayed in
    # Python 3.11's exit hook, whose write to its closed pipe printed a traceback (1 run in 4)
    import concurrent.futures.process as cfp
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from sim.batch import _stop_workers

    ex = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"))
    future = ex.submit(_sleep, 60.0)
    deadline = time.monotonic() + 60
    while not future.running() and time.monotonic() < deadline:
        time.sleep(0.05)
    manager = ex._executor_manager_thread
    _stop_workers(ex)
    assert not manager.is_alive()
    assert manager not in cfp._threads_wakeups

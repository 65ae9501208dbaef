"""``probe --out`` never modifies a file it did not create as a probe log of the same run
(issue 22, item 5): every refusal is exit 2, names the file and the difference, and leaves the
file byte for byte as it was with nothing written beside it; a log of the same run resumes,
its torn last row (a crash) included; the summary is per sample."""

from __future__ import annotations

import json
import warnings

import pytest

from hardware import probe_log
from labcore.commands.cli import main
from labcore.core.data import COLUMNS, example_measurements_path, load_measurements

RUN = ["probe", "--sim", "none", "--locations", "X:center", "--repetitions", "2", "--mesh-scale", "2", "--no-noise"]


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """The twin gripper's calibration files and a grasp cache, once per module."""
    root = tmp_path_factory.mktemp("probe_out")
    assert main(["calibrate", "gripper", "--out-dir", str(root / "calibrations")]) == 0
    return root


@pytest.fixture
def probe(calibrated, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("CAVITYLAB_CACHE", str(calibrated / "cache"))

    def run(*extra: str) -> int:
        return main([*RUN, "--calibrations", str(calibrated / "calibrations"), *extra])
    return run


def _side_files(path):
    return [p.name for p in path.parent.iterdir() if p.name.startswith(path.name) and p != path]


def _refused(probe, capsys, path, fragment, *extra):
    before = path.read_bytes()
    side_before = _side_files(path)
    capsys.readouterr()
    assert probe("--out", str(path), *extra) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert fragment in err and str(path.name) in err, err
    assert "Traceback" not in err
    assert path.read_bytes() == before  # byte for byte
    assert _side_files(path) == side_before  # no .torn, .raw.jsonl or .run.json written beside it
    return err


@pytest.mark.parametrize("content", [b"hello world", b"a,b,c\n1,2,3\n4,5", b"a,b,c\r\n", b"\xff\xfe\x00junk"])
def test_a_file_that_is_not_a_probe_log_is_refused_untouched(probe, capsys, tmp_path, content):
    # before: a one-line file without a newline was moved to .torn and replaced (exit 0); a CSV
    # with another header was truncated to its last complete row, then refused
    path = tmp_path / "f.csv"
    path.write_bytes(content)
    _refused(probe, capsys, path, "is not a probe log of this command")


def test_a_copy_of_another_table_is_not_merged_into(probe, capsys, tmp_path):
    # before: the twin's run was merged into the copy (the paper's M_sphere repetition 1 counted
    # as the twin's own) and the summary pooled every sample
    path = tmp_path / "copy.csv"
    path.write_bytes(example_measurements_path().read_bytes())
    _refused(probe, capsys, path, "is not a probe log of this command", "--sample", "M_sphere")


def test_a_missing_folder_is_refused(probe, capsys, tmp_path):
    capsys.readouterr()
    assert probe("--out", str(tmp_path / "nofolder" / "run.csv")) == 2
    assert "the folder" in capsys.readouterr().err and not (tmp_path / "nofolder").exists()


def test_a_log_of_the_same_run_resumes_a_torn_row_included_and_another_run_is_refused(probe, capsys, tmp_path):
    path = tmp_path / "run.csv"
    assert probe("--out", str(path)) == 0
    run = json.loads(probe_log.run_path(path).read_text())
    assert run["schema"] == probe_log.SCHEMA and run["sample"] == "none" and run["repetitions"] == 2
    assert set(run["calibrations"]) == {"gripper_gap", "gripper_force"}
    out = capsys.readouterr().err
    assert "none/G20 +X:center: median" in out and "over 2" in out  # the summary names its sample
    full = path.read_bytes()
    rows = full.split(b"\r\n")
    # another run on the same file: each difference named, nothing written
    _refused(probe, capsys, path, "repetitions: the log's 2, this run's 3", "--repetitions", "3")
    _refused(probe, capsys, path, "sample: the log's none, this run's other", "--sample", "other")
    _refused(probe, capsys, path, "twin.seed: the log's 1, this run's 5", "--seed", "5")
    # the crash of the last grasp: its second row torn mid-way; the same command resumes it
    torn = b"\r\n".join(rows[:-2]) + b"\r\n" + rows[-2][:9]
    path.write_bytes(torn)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert probe("--out", str(path)) == 0
    df = load_measurements(path)
    assert len(df) == 4 and set(df["sample"]) == {"none"}  # nothing measured lost
    assert path.with_name("run.csv.torn").read_bytes() == rows[-2][:9] + b"\n"


def test_rows_added_by_hand_to_a_probe_log_are_refused(probe, capsys, tmp_path):
    path = tmp_path / "run.csv"
    assert probe("--out", str(path)) == 0
    with open(path, "ab") as f:
        f.write(b"M_sphere,G20,+X:center,1,2.0,\r\n")
    _refused(probe, capsys, path, "line 6 (M_sphere,G20,+X:center,1) is not a reading of the run")


def test_a_run_file_that_is_not_ours_is_refused(probe, capsys, tmp_path):
    path = tmp_path / "run.csv"
    probe_log.run_path(path).write_text('{"schema": "something.else"}')
    before = probe_log.run_path(path).read_bytes()
    capsys.readouterr()
    assert probe("--out", str(path)) == 2
    assert "not a probe run file" in capsys.readouterr().err
    assert probe_log.run_path(path).read_bytes() == before and not path.exists()


def test_check_out_reads_only(tmp_path):
    """The check itself, without the twin: new, resume, and what differs."""
    this = probe_log.identity(source="sim", cavity="none", sample="S", gripper="G20", calibrations={},
                              locations=["X:center"], repetitions=2)
    path = tmp_path / "r.csv"
    assert probe_log.check_out(path, this) == "new"
    probe_log.start(path, this, "new")
    path.write_text(",".join(COLUMNS) + "\r\n")
    assert probe_log.check_out(path, this) == "resume"
    other = {**this, "gripper": "G25", "locations": ["X:center", "Y:center"]}
    with pytest.raises(probe_log.ProbeOutError) as e:
        probe_log.check_out(path, other)
    assert "gripper: the log's G20, this run's G25" in str(e.value)
    assert "locations: the log's X:center, this run's X:center,Y:center" in str(e.value)

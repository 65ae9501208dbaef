import json
import subprocess
import sys

import pytest

from rerun.chunk import RrdReader

from labcore.commands.cli import main


def test_estimate_on_the_built_in_example(tmp_path, capsys):
    out, rrd = tmp_path / "results.json", tmp_path / "run.rrd"
    assert main(["estimate", "--model", "influence", "--out", str(out), "--record", str(rrd)]) == 0
    results = json.loads(out.read_text())["results"]
    got = {r["sample"]: (r["family"], r["cavity"]) for r in results}
    assert {k: v[0] for k, v in got.items()} == {
        "M_full": "none", "M_sphere": "sphere", "M_cuboid": "cuboid", "M_cube": "cube", "M_pyramid": "pyramid"}
    pyramid = next(r for r in results if r["sample"] == "M_pyramid")
    assert set(pyramid["orientation_tie"]) == {"+Y", "-Y"}  # a tie, reported (stderr and JSON), not broken
    assert got["M_pyramid"][1].endswith(f"apex={pyramid['orientation_tie'][0]}")
    for r in results:
        assert set(r) >= {"sample", "gripper", "family", "cavity", "params", "dimensions_mm", "bic", "huber_weights"}
    cube = next(r for r in results if r["sample"] == "M_cube")
    assert set(cube["dimensions_mm"]) == {"a", "z"}
    captured = capsys.readouterr()
    assert "M_pyramid" in captured.out and "pyramid's orientation is not determined" in captured.err

    schema = RrdReader(str(rrd)).store().schema()
    paths = set(schema.entity_paths())
    assert {"/world/cube", "/world/M_cube/G20/estimate", "/plots/M_cube/G20/energy/cube", "/plots/M_cube/G20/bic",
            "/world/M_cube/G20/jaws"} <= paths
    assert {"rerun.archetypes.Mesh3D", "rerun.archetypes.Scalars", "rerun.archetypes.Arrows3D"} <= set(schema.archetypes())


def test_bad_input_exits_2_with_the_reason_on_stderr(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("sample,gripper,location,repetition,depth_mm,force_n\nS,G20,+X:center,1,-2,\n")
    p = subprocess.run([sys.executable, "-m", "labcore", "estimate", str(bad)], capture_output=True, text=True)
    assert p.returncode == 2
    assert "depth -2.0 is negative" in p.stderr and str(bad) in p.stderr


def test_edge_locations_without_a_baseline_are_refused(tmp_path, capsys):
    d = tmp_path / "edge.csv"
    d.write_text("sample,gripper,location,repetition,depth_mm,force_n\n"
                 "S,G20,+X:edge:+Y,1,2,\nS,G20,-X:edge:+Y,1,2,\n")
    assert main(["estimate", str(d)]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "error: S/G20:" in err and "X:edge:+Y is not a face centre" in err and "calibration" in err


def test_a_failure_while_computing_exits_1_not_2(monkeypatch, capsys):
    """Only bad input is exit 2; a ValueError from inside a computation is a failure (1)."""
    import labcore.models.influence

    def broken(*args, **kwargs):
        raise ValueError("the fit diverged")

    monkeypatch.setattr(labcore.models.influence, "estimate_many", broken)
    assert main(["estimate", "--model", "influence"]) == 1
    assert "error: ValueError: the fit diverged" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["estimate", "--footprint", "0"], "--footprint must be between 1 and 9, got 0"),
    (["estimate", "--baseline-sample", "M_nothing"], "--baseline-sample 'M_nothing' is not a sample"),
    (["estimate", "no/such/file.csv"], "no/such/file.csv: no such file"),
])
def test_bad_arguments_exit_2_naming_the_argument(argv, message, capsys):
    assert main(argv) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert f"error: {message}" in err

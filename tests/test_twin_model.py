"""The twin's bench-like measurement model: the hidden cube modulus E (the FEM at F_MAX·E0/E)
and the fingers' bending δ₀ (the read-back gap short under load), seen as a real bench would
see them: through the probe routine, and recovered by ``calibrate model`` on the twin's own
M_full and M_sphere readings. Coarse mesh, private cache: a few seconds of FEM."""

import pytest

from hardware.probe import ProbeRun, ProbeSettings
from hardware.twin import (
    TWIN_E_MPA,
    TWIN_OFFSET_MM,
    FemCube,
    GripperTruth,
    TwinNoise,
    build_sim_bench,
)
from labcore.core.data import example_samples_path, load_measurements
from labcore.core.locations import parse_group
from labcore.models.model_calibration import calibrate
from labcore.core.reference import REFERENCE_CUBES
from sim.mesh import MeshSettings
from sim.simulator import FemSimulator

COARSE = MeshSettings().scaled(2.0)


@pytest.fixture(scope="module")
def fem(tmp_path_factory):
    return FemSimulator(settings=COARSE, cache=tmp_path_factory.mktemp("cache"))


def _probe(scene, calibrations, cube, path, sample, groups=("X:center",), reps=1, noise=None, seed=1):
    bench = build_sim_bench(cube, "G20", truth=GripperTruth.drawn(0), noise=noise or TwinNoise.off(), seed=seed,
                            gap_calibration=calibrations["gripper_gap"], scene=scene)
    bench.calibrations = calibrations
    ProbeRun(bench, bench.tracker.cube_pose, bench.reorient_cube, sample, path,
             ProbeSettings(repetitions=reps)).run(list(groups))
    return bench


def test_the_defaults_are_bench_like():
    assert TWIN_E_MPA == 0.6 and TWIN_OFFSET_MM == 1.0
    assert GripperTruth.drawn(5).offset_mm() == pytest.approx(TWIN_OFFSET_MM)
    assert GripperTruth().with_offset(0.0).shaft_gap_mm(48.0, 7.5) == 48.0
    assert GripperTruth().shaft_gap_mm(48.0, 7.5) == pytest.approx(48.0 - 2 * TWIN_OFFSET_MM)
    with pytest.raises(ValueError, match="offset"):
        GripperTruth().with_offset(-0.5)
    with pytest.raises(ValueError, match="modulus"):
        FemCube(REFERENCE_CUBES["M_full"].cavity, "G20", e_mpa=0.0)


def test_m_full_reads_the_fem_at_f_e0_over_e_plus_the_offset(scene, calibrations, fem, tmp_path):
    e0 = fem.material.E
    cube = FemCube(REFERENCE_CUBES["M_full"].cavity, "G20", fem, with_fields=True)  # E = 0.6 MPa
    answer = cube.answer(parse_group("X:center"))
    # an independent force-controlled solve: the same squeeze in the E0 silicone
    direct = fem.grasp(REFERENCE_CUBES["M_full"].cavity, "G20", "X:center", "force", 7.5 * e0 / TWIN_E_MPA,
                       with_fields=True)
    assert answer.depth_plus_mm == pytest.approx(direct.depth_plus_mm, rel=0.01)
    assert answer.fields["von_mises"] == pytest.approx(direct.fields["von_mises"] * TWIN_E_MPA / e0)
    plain = FemCube(REFERENCE_CUBES["M_full"].cavity, "G20", fem, e_mpa=e0).answer(parse_group("X:center"))
    at_fmax = fem.grasp(REFERENCE_CUBES["M_full"].cavity, "G20", "X:center", "force", 7.5)
    assert plain.depth_plus_mm == at_fmax.depth_plus_mm > 2 * answer.depth_plus_mm  # the old, softer twin

    _probe(scene, calibrations, cube, tmp_path / "full.csv", "M_full")
    d = load_measurements(tmp_path / "full.csv").set_index("location")["depth_mm"]
    for loc in ("+X:center", "-X:center"):  # noise off: the stop lands within ~3 % of F_MAX
        assert d[loc] == pytest.approx(direct.depth_plus_mm + TWIN_OFFSET_MM, rel=0.03)


def test_calibrate_model_on_the_twin_recovers_its_hidden_e_and_offset(scene, calibrations, fem, tmp_path):
    path = tmp_path / "cal.csv"
    for i, name in enumerate(("M_full", "M_sphere")):
        cube = FemCube(REFERENCE_CUBES[name].cavity, "G20", fem)
        _probe(scene, calibrations, cube, path, name, reps=3, noise=TwinNoise(), seed=10 + i)
    cal = calibrate(str(path), str(example_samples_path()), ["M_full", "M_sphere"], air=False, settings=COARSE,
                    workers=1, cache=fem.cache)
    assert cal.selected["G20"] == "+offset"
    fit = cal.fits["G20"]["+offset"]
    (e_lo, e_hi), (d_lo, d_hi) = fit["interval95"]["e_mpa"], fit["interval95"]["offset_mm"]
    assert e_lo < TWIN_E_MPA < e_hi and d_lo < TWIN_OFFSET_MM < d_hi, fit["interval95"]
    assert fit["estimate"]["e_mpa"] == pytest.approx(TWIN_E_MPA, rel=0.15)
    assert fit["estimate"]["offset_mm"] == pytest.approx(TWIN_OFFSET_MM, abs=0.15)
    # the plain FEM (no δ₀) cannot read this bench: it needs a much softer E and fits worse
    assert cal.fits["G20"]["plain"]["rms_rel"] > 3 * fit["rms_rel"]


def test_with_sealed_air_the_twin_solves_at_its_own_e(fem):
    """Air (p0 absolute) breaks F ∝ E: the sealed-air twin's grasp is solved at E itself."""
    from sim.fem import Material

    air = FemSimulator(settings=COARSE, material=Material(sealed_air=True), cache=fem.cache)
    answer = FemCube(REFERENCE_CUBES["M_sphere"].cavity, "G20", air).answer(parse_group("X:center"))
    at_e = FemSimulator(settings=COARSE, material=Material(E=TWIN_E_MPA, sealed_air=True), cache=fem.cache)
    rec = at_e.grasp(REFERENCE_CUBES["M_sphere"].cavity, "G20", "X:center", "force", 7.5)
    assert rec.cached and answer.depth_plus_mm == rec.depth_plus_mm


def test_the_probe_help_states_the_twin_defaults(capsys):
    import re

    from labcore.commands.cli import main

    with pytest.raises(SystemExit):
        main(["probe", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert re.search(rf"--twin-young .*default {TWIN_E_MPA:g};", out)
    assert re.search(rf"--twin-offset .*default {TWIN_OFFSET_MM:.1f}\)", out)

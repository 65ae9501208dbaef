"""The adaptive probe (issue 20 item 4, ``hardware.adaptive``, ``probe --adaptive``): the
decision loop on a fake probe (no FEM, no scene), then on the twin through the probe routine,
then the command's bad input and one run.

The design's candidates are the surrogate table's groups (G20's shipped tables: all 27). The
loop's tests use the fake table of ``tests/test_next_grasp`` (no FEM behind it) with one more
group than the centred three, X:off:+Y, which tells a sphere from a box: a sphere r = 20 read
without noise settles there in a few grasps; the command's test runs on the shipped tables."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace

import pytest

from hardware.adaptive import AdaptiveProbe, Decider, decisions_path, grasps_done
from hardware.probe import ProbeAborted, ProbeRun, ProbeSettings
from labcore.core.data import MeasurementLog, load_measurements
from labcore.core.geometry import parse_cavity
from labcore.core.locations import F_MAX
from labcore.stages import next_grasp
from labcore.stages.measurement_model import Calibration
from labcore.stages.next_grasp import GroupGain
from labcore.stages.physics_estimation import PhysicsSettings
from labcore.stages.surrogate import builtin_table
from tests.test_next_grasp import BOX_FAMILIES, OFF, _table_with_an_off_centre_group
from tests.test_physics import MODEL

SETTLES = "sphere:r=20"  # settled after X:off:+Y (the fake table's sphere-or-box group)
REPS = 2


@pytest.fixture(scope="module")
def fake_table(tmp_path_factory):
    """(the table, its file): stage 2 reads the table from a file, as ``next --surrogate``."""
    table = _table_with_an_off_centre_group()
    path = tmp_path_factory.mktemp("table") / "fake_table.json"
    path.write_text(json.dumps(table.data))
    return table, path


def _decider(fake_table, model=MODEL, **kw) -> Decider:
    return Decider(Calibration({"G20": model}), "G20", table_path=str(fake_table[1]), draws=200,
                   settings=PhysicsSettings(families=BOX_FAMILIES, use_mass=False), **kw)


@dataclass
class _Settings:
    repetitions: int


class FakeProbe:
    """The probe routine's interface for the loop: each squeeze logs the fake table's depths of
    ``cavity`` through ``MODEL``, noise-free; ``crash_after`` readings it raises, as a fault would."""

    def __init__(self, path, cavity, table, crash_after: int | None = None):
        self.log, self.sample, self.settings = MeasurementLog(path), "S", _Settings(REPS)
        self.cavity, self.table, self.crash_after = parse_cavity(cavity), table, crash_after
        self.progress, self.squeezes = None, []

    def run(self, groups, repetitions):
        done = self.log.done()
        for g in groups:
            self.squeezes.append((g, list(repetitions)))
            dp, dm, _ = self.table.depths(self.cavity, g, F_MAX, MODEL.e_mpa)
            for r in repetitions:
                for sign, d in (("+", dp), ("-", dm)):
                    if ("S", "G20", sign + g, r) in done:
                        continue
                    if self.crash_after is not None and len(self.log.done()) >= self.crash_after:
                        raise ProbeAborted(f"{g} repetition {r}: fault: injected")
                    self.log.append("S", "G20", sign + g, r, float(MODEL.measured_depth(d, F_MAX)))


def _adaptive(fake_table, path, cavity=SETTLES, crash_after=None, **kw):
    probe = FakeProbe(path, cavity, fake_table[0], crash_after)
    shown = []
    loop = AdaptiveProbe(probe, _decider(fake_table, **kw), "G20", on_decision=lambda d, old: shown.append((d, old)))
    return loop, probe, shown


def _chosen(decisions) -> list:
    return [d.chosen for d in decisions]


# -- the loop on a fake probe -------------------------------------------------------------------
def test_the_loop_stops_by_the_rule_and_logs_every_reading(fake_table, tmp_path):
    loop, probe, shown = _adaptive(fake_table, tmp_path / "run.csv")
    decisions = loop.run()
    last = decisions[-1]
    assert last.stops and last.settled and last.why.startswith("stop: settled: sphere p")
    assert decisions[0].chosen == fake_table[0].groups[0] and not decisions[0].ranking  # the stated first grasp
    assert OFF in _chosen(decisions) and len(decisions) <= 5  # the group that tells a sphere from a box
    for d in decisions[1:]:  # every later decision ranked every candidate, best first
        assert {r.group for r in d.ranking} == set(fake_table[0].groups)
        assert [r.gain for r in d.ranking] == sorted((r.gain for r in d.ranking), reverse=True)
    # every reading logged: each grasp's repetitions, both jaws, the k-th grasp of a group its k-th block
    df = load_measurements(tmp_path / "run.csv")
    squeezed, cut = grasps_done(df, REPS)
    assert cut is None and sum(squeezed.values()) == len(decisions) - 1 == len(probe.squeezes)
    assert len(df) == 2 * REPS * (len(decisions) - 1)
    logged = [json.loads(line) for line in decisions_path(tmp_path / "run.csv").read_text().splitlines()]
    assert [r["decision"]["chosen"] for r in logged] == _chosen(decisions)
    assert [d for d, _ in shown] == decisions and not any(old for _, old in shown)


def test_the_loop_honours_the_budget(fake_table, tmp_path):
    loop, probe, _ = _adaptive(fake_table, tmp_path / "run.csv", max_grasps=2)
    decisions = loop.run()
    assert len(probe.squeezes) == 2 and decisions[-1].stops and not decisions[-1].settled
    assert decisions[-1].why.startswith("stop: the budget of 2 grasps is spent (not settled")
    assert decisions[-1].ranking  # what would have come next is said


def test_a_group_is_repeated_only_when_the_design_ranks_it_first(fake_table, tmp_path):
    loop, probe, _ = _adaptive(fake_table, tmp_path / "run.csv", cavity="sphere:r=15", max_grasps=6)
    decisions = loop.run()
    times: dict[str, int] = {}
    repeats = 0
    for d in decisions[:-1]:
        if times.get(d.chosen):
            repeats += 1
            pool = [d.ranking[0], *(r for r in d.ranking[1:] if r.tied)]  # the first and those tied with it
            assert d.chosen in [r.group for r in pool] and "a repeat" in d.why
            assert all(times.get(r.group, 0) >= times[d.chosen] for r in pool)  # no fresher group as good
        times[d.chosen] = times.get(d.chosen, 0) + 1
    assert repeats >= 1  # this cavity does not settle: the budget is spent on repeats the design asks for
    # the squeezes follow the decisions, each repeat in its own block of repetitions
    assert [g for g, _ in probe.squeezes] == _chosen(decisions[:-1])
    assert len({(g, tuple(r)) for g, r in probe.squeezes}) == len(probe.squeezes)


def test_choose_prefers_a_new_group_among_those_tied_with_the_first():
    ranking = [GroupGain("X:center", 0.5, 0.5, 0.05, tied=True), GroupGain("Y:center", 0.5, 0.45, 0.05, tied=True),
               GroupGain("Z:center", 0.1, 0.1, 0.05)]
    assert next_grasp.choose(ranking, {"X:center": 1})[0] == "Y:center"  # tied: the jaw not read yet
    assert next_grasp.choose(ranking, {"X:center": 1, "Y:center": 1})[0] == "X:center"  # both read: the first
    ranking[0].tied = ranking[1].tied = False
    group, why = next_grasp.choose(ranking, {"X:center": 2})
    assert group == "X:center" and "a repeat (squeezed 2× already)" in why  # ranked first by more than the noise


def test_no_candidate_left_stops(fake_table, tmp_path, monkeypatch):
    monkeypatch.setattr(next_grasp, "candidate_groups", lambda blocks, table: ([], ["none readable"]))
    loop, probe, _ = _adaptive(fake_table, tmp_path / "run.csv")
    decisions = loop.run()
    assert len(probe.squeezes) == 1 and decisions[-1].why.startswith("stop: no candidate group is left")


def test_an_interrupted_run_resumes_from_its_log(fake_table, tmp_path):
    whole = _adaptive(fake_table, tmp_path / "whole.csv")[0].run()
    path = tmp_path / "run.csv"
    loop, probe, _ = _adaptive(fake_table, path, crash_after=2 * REPS + 3)  # in the second grasp, mid-repetition
    with pytest.raises(ProbeAborted, match="injected"):
        loop.run()
    cut_group = probe.squeezes[-1][0]
    assert grasps_done(load_measurements(path), REPS)[1] == (cut_group, 1)
    again, probe2, shown = _adaptive(fake_table, path)
    decisions = again.run()
    assert probe2.squeezes[0] == (cut_group, [1, 2])  # the cut grasp finished first, as decided
    assert [(d.chosen, d.why) for d in decisions] == [(d.chosen, d.why) for d in whole]  # the same run
    assert [old for _, old in shown][:2] == [True, True]  # the two decisions acted on before the crash
    df = load_measurements(path)
    assert len(df) == len(load_measurements(tmp_path / "whole.csv"))  # nothing lost, nothing twice
    logged = [json.loads(line)["decision"]["step"] for line in decisions_path(path).read_text().splitlines()]
    assert logged == sorted(set(logged))  # no decision made twice


# -- on the twin, through the probe routine -----------------------------------------------------
def _twin(scene, calibrations, table, cavity=SETTLES):
    from hardware.twin import GripperTruth, TableCube, TwinNoise, build_sim_bench

    answers = {g: table.depths(parse_cavity(cavity), g, F_MAX, MODEL.e_mpa)[:2] for g in table.groups}
    truth = GripperTruth.drawn(0)  # the bench-like twin: its fingers bend by δ₀ at F_MAX
    bench = build_sim_bench(TableCube(answers), "G20", truth=truth, noise=TwinNoise.off(), seed=1,
                            gap_calibration=calibrations["gripper_gap"], scene=scene)
    bench.calibrations = calibrations
    return bench, replace(MODEL, offset_mm=truth.offset_mm())


def _twin_loop(bench, model, fake_table, path):
    run = ProbeRun(bench, bench.tracker.cube_pose, bench.reorient_cube, "S", path, ProbeSettings(repetitions=REPS))
    return AdaptiveProbe(run, _decider(fake_table, model=model), "G20")


def test_adaptive_probe_on_the_twin_settles_and_resumes_after_a_fault(scene, calibrations, fake_table, tmp_path):
    bench, model = _twin(scene, calibrations, fake_table[0])
    whole = _twin_loop(bench, model, fake_table, tmp_path / "whole.csv").run()
    assert whole[-1].settled and OFF in _chosen(whole)
    raw = [json.loads(x) for x in (tmp_path / "whole.csv.raw.jsonl").read_text().splitlines()]
    assert len(raw) == REPS * (len(whole) - 1) and all(r["stopped_by"] == "current" for r in raw)
    assert len(load_measurements(tmp_path / "whole.csv")) == 2 * len(raw)
    # a fault in the second grasp: the arm stopped, the readings so far kept, the same command resumes
    bench, _ = _twin(scene, calibrations, fake_table[0])
    bench.world.faults["move"] = 3 * REPS + 2
    path = tmp_path / "run.csv"
    with pytest.raises(ProbeAborted, match="fault"):
        _twin_loop(bench, model, fake_table, path).run()
    assert bench.arm.stopped
    assert 0 < len(load_measurements(path)) < 2 * len(raw)
    bench, _ = _twin(scene, calibrations, fake_table[0])
    resumed = _twin_loop(bench, model, fake_table, path).run()
    assert _chosen(resumed) == _chosen(whole) and resumed[-1].settled
    assert len(load_measurements(path)) == 2 * len(raw)


# -- the command ----------------------------------------------------------------------------------
@pytest.mark.parametrize("extra, message", [
    (["--adaptive", "--locations", "X:center"], "--adaptive picks the location groups itself"),
    (["--adaptive", "--max-grasps", "0"], "--max-grasps must be ≥ 1"),
    (["--max-grasps", "3"], "--max-grasps only with --adaptive"),
    (["--adaptive", "--draws", "0"], "--draws must be between 1 and"),
    (["--adaptive", "--model-calibration", "no/such.json"], "--model-calibration no/such.json"),
])
def test_bad_adaptive_input_exits_2(tmp_path, capsys, monkeypatch, extra, message):
    from labcore.commands.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["probe", "--sim", "none", "--out", "run.csv", *extra]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert message in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # refused before anything was written


def test_probe_adaptive_on_the_twin_from_the_command_line(calibrations, tmp_path, capsys, monkeypatch):
    """The command end to end on the coarsest FEM twin of the solid cube (the shipped G20
    tables' 27 groups): decisions on stdout, in ``run.csv.adaptive.jsonl`` and the run
    identity; started again it resumes from the log and squeezes nothing; another budget is
    another run."""
    import copy

    from labcore.commands.cli import main

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("CAVITYLAB_CACHE", str(tmp_path / "cache"))
    for kind, cal in calibrations.items():  # the module's twin calibrations, as `calibrate gripper` writes them
        cal = copy.deepcopy(cal)
        cal.extra["twin_seed"] = 0
        cal.write(tmp_path / "calibrations" / f"{kind}_G20.json")
    cmd = ["probe", "--sim", "none", "--adaptive", "--max-grasps", "2", "--repetitions", "1", "--mesh-scale", "4",
           "--no-noise", "--out", "run.csv"]
    assert main([*cmd, "--record", "run.rrd"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "grasp 1: no reading yet → first grasp" in out and "grasp 2: none p" in out
    assert "adaptive probe: the decisions" in out and "■ stop: the budget of 2 grasps is spent" in out
    logged = [json.loads(x)["decision"] for x in (tmp_path / "run.csv.adaptive.jsonl").read_text().splitlines()]
    assert [d["step"] for d in logged] == [1, 2, 3] and logged[-1]["chosen"] is None
    shipped = builtin_table("G20").groups  # the centred, off-centre and edge groups
    assert len(shipped) == 27 and all(len(d["ranking"]) == 27 for d in logged[1:])
    run = json.loads((tmp_path / "run.csv.run.json").read_text())
    assert run["adaptive"]["max_grasps"] == 2 and run["locations"] == shipped
    assert len(load_measurements(tmp_path / "run.csv")) == 4 and (tmp_path / "run.rrd").stat().st_size > 0
    assert main(cmd) == 0  # resumed: every decision from the log, nothing squeezed again
    assert "(decided before the restart, from the log)" in capsys.readouterr().out
    assert len(load_measurements(tmp_path / "run.csv")) == 4
    assert main([*cmd[:5], "3", *cmd[6:]]) == 2
    assert "adaptive.max_grasps: the log's 2, this run's 3" in " ".join(capsys.readouterr().err.split())

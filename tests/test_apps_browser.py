"""The apps and the recordings in a real browser: Debian's chromium driven by Playwright.

- the session app (``python -m labcore app session``, the documented launcher, with a token): click
  through all five steps on the simulated twin with a hidden M_cuboid (the gripper and hand-eye
  calibrations on the twin, the baseline and the probing by the probe routine; coarsest FEM mesh,
  centre and off-centre grasps, two repetitions), check that
  the estimation says it used the physics model (the default, --model auto) and why, through the
  twin's hidden measurement model, that the correction shows its fit before/after and what it
  kept, and that the final table shows the hidden cavity's family, a screenshot per step;
- the review app on the same folder, with the session's recording in the embedded viewer;
- one recording of each kind in the Rerun web viewer (``rerun --web-viewer`` on 127.0.0.1).

Screenshots go to a temporary folder, or to the one CAVITYLAB_SCREENSHOTS names:
``CAVITYLAB_SCREENSHOTS=docs/screenshots`` refreshes the README's. Skips when chromium is missing."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pytest

from tests import browser_support as bs
from apps import guided as wf
from labcore.core.geometry import parse_cavity
from labcore.stages.selection import select_minimal_set
from labcore.recording import record_selection

pytestmark = pytest.mark.browser
HIDDEN = "M_cuboid"
STEP_TIMEOUT_MS = 240_000  # a cold FEM cache on 2 cores
VIEWER_TIMEOUT_S = 240  # the wasm viewer on the software rasterizer (app.md: 30–40 s; more under load)

# What the Rerun viewer shows once a recording is drawn, as parts of its canvas (left, top, right,
# bottom): the blueprints put the 3D view on the left and the plots on the right. The 3D views
# are told by labcore.recording's own colours (the estimate red, the corrected cavity green, the
# chosen jaws orange, the von Mises map), the plots by coloured bars (the viewer picks their
# colours). An empty or unloaded viewer shows none of it (about 1 % of either side coloured: its
# selection highlight).
LEFT, RIGHT = (0.0, 0.09, 0.59, 0.77), (0.61, 0.09, 1.0, 0.95)
RECORDING_SHOWS = {
    "estimate": [bs.Expect("the BIC and depth-ratio bars", RIGHT, "colour", least=0.15),
                 bs.Expect("the first tab, M_full: jaws and no cavity", LEFT, "colour", most=0.01)],
    "correct": [bs.Expect("the corrected cavity", LEFT, "green", least=0.02),
                bs.Expect("the force, BIC and depth-ratio plots", RIGHT, "colour", least=0.10)],
    "squeeze": [bs.Expect("the deformed cube coloured by von Mises stress", LEFT, "viridis blue", least=0.08)],
    "select": [bs.Expect("the chosen grasps' jaws", LEFT, "orange", least=0.03),
               bs.Expect("the best-margin bars", RIGHT, "colour", least=0.10)],
    "probe": [bs.Expect("the bench (table, arm, cube)", LEFT, "content", least=0.10),
              bs.Expect("the arm", LEFT, "dark", least=0.01),
              bs.Expect("no cavity or jaws coloured: the bench at the start", LEFT, "colour", most=0.03)],
    # the kept cavity is drawn green over the estimate (when stage 3 keeps the estimate, the red shows)
    "session": [bs.Expect("the stage-2 estimate or the corrected cavity over it", LEFT, "red or green", least=0.02),
                bs.Expect("the chosen grasps' jaws", LEFT, "orange", least=0.01)],
}
# the session's viewer embedded in the apps (its canvas): the cube's outline at the start; the
# estimate and the chosen jaws once the session has them
EMBEDDED_3D = (0.0, 0.12, 0.58, 0.9)
OUTLINE = [bs.Expect("the cube's outline", EMBEDDED_3D, "content", least=0.005),
           bs.Expect("nothing coloured yet", EMBEDDED_3D, "colour", most=0.005)]
SESSION_3D = [bs.Expect("the stage-2 estimate, or the corrected cavity drawn over it", EMBEDDED_3D, "red or green",
                        least=0.01),
              bs.Expect("the chosen grasps' jaws", EMBEDDED_3D, "orange", least=0.01)]


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    bs.skip_without_chromium()
    if not bs.SCREENSHOTS_NAMED:
        bs.SCREENSHOTS = tmp_path_factory.mktemp("screenshots")
    return tmp_path_factory.mktemp("browser-home")


@pytest.fixture(scope="module")
def chromium(home):
    """One headless chromium for the module; each test opens its own page (a fresh context:
    cookies and storage of its own)."""
    with bs.browser(home, webgl=True) as b:
        yield b


@pytest.fixture
def new_page(chromium):
    pages = []

    def make(**viewport):
        pages.append(chromium.new_page(viewport=viewport))
        return pages[-1]

    yield make
    for page in pages:
        page.close()


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    return tmp_path_factory.mktemp("recordings")


def _shoot_step(page, heading: str, name: str) -> None:
    """A screenshot with ``heading`` at the top of the window."""
    page.get_by_role("heading", name=heading).first.evaluate("e => e.scrollIntoView({block: 'start'})")
    _painted(page)
    bs.screenshot(page, name)


def _painted(page) -> None:
    """Wait until the browser has painted what is on the page now (two animation frames)."""
    page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")


def _viewer(page, heading: str):
    """The embedded Rerun viewer's canvas, its heading ``heading`` scrolled to the top of the window."""
    page.get_by_role("heading", name=heading).first.evaluate("e => e.scrollIntoView({block: 'start'})")
    canvas = page.locator(".rerun_notebook canvas").first  # rerun-notebook's widget (altair draws canvases too)
    canvas.wait_for(timeout=120_000)
    return canvas


def _click(page, label: str, attempts: int = 4) -> None:
    """Click the button ``label``, as a user would: marimo may re-render it between finding
    and clicking (the previous step's outputs arriving), and a detached button is found again."""
    for attempt in range(attempts):
        button = page.get_by_role("button", name=label).first
        try:
            button.scroll_into_view_if_needed()
            button.click()
            return
        except Exception as exc:  # playwright's Error (imported lazily by browser_support)
            if "not attached to the DOM" not in str(exc) or attempt == attempts - 1:
                raise
            page.wait_for_timeout(1000)


@pytest.fixture(scope="module")
def browser_session(home, recordings, chromium, cli_recordings):
    """Drive the session app through its five steps; returns the session folder and what the page
    showed at the end (the correction's verdict, the final table's rows). The CLI's recordings
    that need no session are being made meanwhile (``cli_recordings``)."""
    args = ["--hidden", HIDDEN, "--mesh-scale", "4", "--repetitions", "2", "--root", str(recordings),
            "--table", "build", "--kinds", "center,off"]
    with bs.marimo_server(bs.ROOT / "apps" / "session.py", home, cwd=home, args=args) as url:
        page = chromium.new_page(viewport={"width": 1280, "height": 860})
        page.goto(url)
        page.get_by_role("button", name="start / resume session").first.wait_for(timeout=120_000)
        _click(page, "start / resume session")
        page.get_by_role("heading", name="Live 3D (Rerun)").first.wait_for(timeout=STEP_TIMEOUT_MS)
        bs.wait_for_picture(_viewer(page, "Live 3D (Rerun)"), OUTLINE, "session-0-viewer", VIEWER_TIMEOUT_S)
        _shoot_step(page, "Guided palpation session", "session-0-start")

        _click(page, "calibrate the gripper")
        page.get_by_text("stop current for").first.wait_for(timeout=STEP_TIMEOUT_MS)
        _click(page, "calibrate camera + hand-eye")
        page.get_by_text("poses, reprojection").first.wait_for(timeout=STEP_TIMEOUT_MS)
        _click(page, "squeeze the homogeneous cube (baseline)")
        page.get_by_text("written calibration/baseline.json").first.wait_for(timeout=STEP_TIMEOUT_MS)
        _shoot_step(page, "1 · Calibration", "session-1-calibration")
        _shoot_step(page, "Camera and hand-eye (eye-to-hand, ChArUco board in the jaws)", "session-1-hand-eye")

        _click(page, "run selection")
        page.get_by_text("Chosen:").first.wait_for(timeout=STEP_TIMEOUT_MS)
        _shoot_step(page, "2 · Selection", "session-2-selection")

        _click(page, "start probing")
        page.get_by_text("✓ probing complete").first.wait_for(timeout=STEP_TIMEOUT_MS)
        _shoot_step(page, "3 · Probing", "session-3-probing")

        _click(page, "run estimation")
        page.get_by_text("Estimated:").first.wait_for(timeout=STEP_TIMEOUT_MS)
        # the default model is the CLI's auto, and the operator is told which one ran and why
        assert page.get_by_text("Model: physics").first.is_visible()
        assert page.get_by_text("auto: a surrogate table").first.is_visible()
        assert page.get_by_text("Measurement model: the twin's truth (not calibrated)").first.is_visible()
        assert page.get_by_role("heading", name="Physics model: family probabilities and 95 % intervals").first.is_visible()
        _shoot_step(page, "4 · Estimation", "session-4-estimation")

        _click(page, "run correction")
        final = page.get_by_text("hidden (revealed)").first
        final.wait_for(timeout=STEP_TIMEOUT_MS)
        verdict = page.get_by_text("Stage 3 (physics):").first
        assert verdict.is_visible()
        shown = {"verdict": verdict.locator("..").inner_text()}
        assert page.get_by_text("warning: the measurement model is not calibrated").first.is_visible()
        _shoot_step(page, "5 · Correction", "session-5-correction")
        _shoot_step(page, "Final", "session-6-final")
        rows = page.locator("tr").filter(has_text=re.compile("stage 2 estimate|stage 3 corrected|hidden \\(revealed\\)"))
        shown["final rows"] = [rows.nth(i).inner_text() for i in range(rows.count())]
        bs.wait_for_picture(_viewer(page, "Live 3D (Rerun)"), SESSION_3D, "session-7-viewer", VIEWER_TIMEOUT_S)
        _shoot_step(page, "Live 3D (Rerun)", "session-7-live-3d")
        page.close()
    folders = wf.list_sessions(recordings)
    assert len(folders) == 1
    return folders[0], shown


def _plain(text: str) -> str:
    return " ".join(text.replace("`", " ").split())


def test_session_app_five_steps_in_browser(browser_session):
    folder, shown = browser_session
    results = json.loads((folder / "results.json").read_text())
    correction = json.loads((folder / "correction.json").read_text())
    assert results["final"]["family"] == parse_cavity(HIDDEN).family
    # the physics model by default (no silent fall-back to influence), its correction kept the better fit
    estimate = results["estimate"]
    assert estimate["model"] == "physics" and estimate["model_reason"].startswith("auto: a surrogate table")
    assert correction["model"] == "physics" and results["final"]["cavity"] == correction["cavity"]
    assert correction["kept"] == ("corrected" if correction["fit_after"] < correction["fit_before"] else "estimate")
    # the page said what was saved: the verdict (fit before and after, what was kept), and the final
    # table's rows: stage 2, stage 3 (and what it kept), the hidden cavity, all of the hidden family
    assert _plain(f"Stage 3 (physics): {correction['verdict']}") in _plain(shown["verdict"])
    assert f"kept the {correction['kept']}" in shown["verdict"]
    stage2, stage3, hidden = shown["final rows"]
    family = parse_cavity(HIDDEN).family
    assert "stage 2 estimate" in stage2 and correction["estimate"] in stage2 and family in stage2
    assert f"stage 3 corrected (kept: the {correction['kept']})" in stage3 and correction["cavity"] in stage3
    assert "hidden (revealed)" in hidden and str(parse_cavity(HIDDEN)) in hidden and family in hidden
    for name in ("session-1.rrd", "probe-1.rrd", "calibration/hand_eye.json", "calibration/gripper_force_G20.json",
                 "measurements.csv.raw.jsonl"):
        assert (folder / name).exists(), name


def test_review_app_in_browser(home, recordings, browser_session, new_page):
    folder, _ = browser_session
    results = json.loads((folder / "results.json").read_text())
    with bs.marimo_server(bs.ROOT / "apps" / "review.py", home, cwd=home, args=["--root", str(recordings)]) as url:
        page = new_page(width=1280, height=860)
        page.goto(url)
        page.get_by_role("heading", name="Results side by side").first.wait_for(timeout=120_000)
        assert page.get_by_text(folder.name).first.is_visible()
        # the results side by side: the session's estimate and its corrected cavity, each of the
        # hidden family and said to be so
        rows = page.locator("tr").filter(has_text=folder.name).filter(has_text=re.compile("estimate|corrected"))
        texts = [rows.nth(i).inner_text() for i in range(rows.count())]
        stage = {t.split()[1]: t for t in texts if len(t.split()) > 1 and t.split()[1] in ("estimate", "corrected")}
        assert set(stage) == {"estimate", "corrected"}, texts
        assert all(parse_cavity(HIDDEN).family in t and "True" in t for t in stage.values()), texts
        page.get_by_text("session-1.rrd").first.wait_for(timeout=60_000)
        bs.screenshot(page, "review-0-results")
        # the chosen recording drawn in the embedded viewer
        bs.wait_for_picture(_viewer(page, "session-1.rrd"), SESSION_3D, "review-1-viewer", VIEWER_TIMEOUT_S)
        _shoot_step(page, "session-1.rrd", "review-1-recording")
    assert results["final"]["family"] == parse_cavity(HIDDEN).family


CLI_KINDS = ("estimate", "squeeze", "correct")  # the recordings a user makes with the CLI


def _cli_command(kind: str, folder: Path, session: Path | None) -> tuple[list[str], Path]:
    """The CLI command that makes the recording ``kind`` in ``folder``, and its output file."""
    out = folder / f"{kind}.rrd"
    cli = [sys.executable, "-m", "labcore"]
    if kind == "estimate":
        return cli + ["estimate", "--model", "influence", "--record", str(out)], out
    if kind == "squeeze":
        return cli + ["squeeze", "M_cuboid", "--gripper", "G20", "--location", "Y:center", "--force", "7.5",
                      "--mesh-scale", "4", "--record", str(out)], out
    data = folder / "m_cuboid.csv"  # correct: the hidden sample's readings from the session
    s = wf.open_session(session)
    readings = s.log.readings()
    readings[readings["sample"] == wf.SAMPLE].assign(sample="M_cuboid").to_csv(data, index=False)
    return cli + ["correct", str(data), "--model", "influence", "--no-mass", "--mesh-scale", "4", "--record",
                  str(out)], out


@dataclass
class CliRecording:
    """A CLI command making one recording, started in the background (its own process group)."""

    proc: subprocess.Popen
    out: Path
    log: Path

    def result(self) -> Path:
        """The recording, once the command has exited 0 (an AssertionError with its output if not)."""
        code = self.proc.wait(timeout=600)
        assert code == 0, f"{self.proc.args} exited {code}: {self.log.read_text(errors='replace')[-3000:]}"
        return self.out


@pytest.fixture(scope="module")
def cli_recordings(home, tmp_path_factory):
    """The CLI's recordings, each made by its command in the background so that it runs while the
    browser waits on something else (the app's FEM, a viewer starting) instead of before the test
    that shows it: estimate and squeeze are started before the browser session (they do not need
    it), correct once the session has its readings (``start_correct``). Commands that are still
    running at the end of the module are stopped by their id."""
    folder = tmp_path_factory.mktemp("cli-recordings")
    jobs: dict[str, CliRecording] = {}

    def start(kind: str, session: Path | None = None) -> None:
        cmd, out = _cli_command(kind, folder, session)
        log = folder / f"{kind}.log"
        with open(log, "w") as f:
            proc = subprocess.Popen(cmd, cwd=folder, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
        jobs[kind] = CliRecording(proc, out, log)

    start("estimate")
    start("squeeze")
    yield jobs, start
    for job in jobs.values():
        bs.stop_process(job.proc)


@pytest.fixture(scope="module")
def start_correct(cli_recordings, browser_session):
    jobs, start = cli_recordings
    start("correct", browser_session[0])
    return jobs


def _make_recording(kind: str, jobs: dict, session: Path, folder: Path) -> Path:
    """One recording of ``kind``, made the way a user makes it (the CLI's, started by
    ``cli_recordings``) or from the session."""
    if kind in CLI_KINDS:
        return jobs[kind].result()
    if kind == "select":
        out = folder / "select.rrd"
        s = wf.open_session(session)
        table = pd.read_csv(session / "stage1_table.csv")
        record_selection(str(out), select_minimal_set(table, s.gripper), s.gripper)
        return out
    if kind == "probe":
        return session / "probe-1.rrd"  # the probe routine's own recording (hardware.probe_record)
    return session / "session-1.rrd"


@pytest.mark.parametrize("kind", ["estimate", "correct", "squeeze", "select", "probe", "session"])
def test_recording_in_web_viewer(kind, home, browser_session, start_correct, tmp_path, new_page):
    """Each kind of recording in ``rerun --web-viewer``: drawn, with what its blueprint shows."""
    rrd = _make_recording(kind, start_correct, browser_session[0], tmp_path)
    with bs.rerun_web_viewer(rrd, home) as url:
        page = new_page(width=1280, height=760)
        page.goto(url)
        page.locator("canvas").first.wait_for(timeout=60_000)
        bs.wait_for_picture(page, RECORDING_SHOWS[kind], f"recording-{kind}", VIEWER_TIMEOUT_S)

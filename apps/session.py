import marimo

__generated_with = "0.25.2"
app = marimo.App(width="full", app_title="cavitylab — guided session")


with app.setup:
    import os
    from pathlib import Path

    os.environ.setdefault("RERUN_NOTEBOOK_ASSET", "inline")  # the viewer works offline

    import altair as alt
    import marimo as mo
    import pandas as pd
    import rerun as rr
    import rerun.notebook

    import cv2

    from apps import session_bench as hb
    from hardware.interfaces import HardwareError
    from apps import guided as wf


@app.cell
def _():
    mo.md("""
    # Guided palpation session

    Five steps, each unlocked by the one before: **calibration → selection → probing →
    estimation → correction**. Every step can be redone. Everything the session produces
    (the measurement log, the calibration used, the results and the `.rrd` recording) goes to
    `recordings/<session-id>/`; an interrupted session resumes from its log.
    """)
    return


@app.cell
def _():
    # defaults from the command line: python -m labcore app session -- --hidden M_cube --mesh-scale 4
    args = mo.cli_args()
    return (args,)


@app.cell
def _(args):
    _scales = {"1 (default mesh)": 1.0, "2 (coarse)": 2.0, "4 (coarsest, fast trials)": 4.0}
    _scale = next((k for k, v in _scales.items() if v == float(args.get("mesh-scale") or 1)), "1 (default mesh)")
    bench = mo.ui.radio({"simulated bench (FEM)": "simulated", "real bench (myArm m750 + RealSense)": "real"},
                        value="simulated bench (FEM)", label="bench")
    hidden_choice = mo.ui.dropdown(["random", "M_full", "M_sphere", "M_cube", "M_cuboid", "M_pyramid"],
                                   value=args.get("hidden") or "random", label="hidden cavity (pick one to practise)")
    root = mo.ui.text(value=args.get("root") or "recordings", label="recordings folder")
    resume_id = mo.ui.text(value="", label="resume session id (empty: a new session)")
    mesh_scale = mo.ui.dropdown(_scales, value=_scale, label="FEM mesh")
    sealed_air = mo.ui.checkbox(value=False, label="air sealed in the cavity (FEM)")
    repetitions = mo.ui.slider(1, 10, value=int(args.get("repetitions") or 3), label="repetitions per grasp",
                               show_value=True)
    bench_config = mo.ui.text(value=args.get("bench-config") or "bench.toml", full_width=False,
                              label="bench configuration (TOML: serial port, camera serial, calibration files)")
    arm_enabled = mo.ui.checkbox(value=False, label="enable arm motion (real bench)")
    return (arm_enabled, bench, bench_config, hidden_choice, mesh_scale, repetitions, resume_id, root, sealed_air)


@app.cell
def _():
    stop = mo.ui.button(label="■ STOP", kind="danger", value=0, on_click=lambda n: (hb.stop_all(), n + 1)[1],
                        tooltip="stops the arm at once and ends the run (the readings so far are in the log)")
    return (stop,)


@app.cell
def _(arm_enabled, bench):
    # the real bench's switch, read by the gate before every arm or gripper command; unticking
    # it stops the arm at once
    hb.set_motion_enabled(bench.value == "real" and arm_enabled.value)
    motion_state = ("simulated twin" if bench.value != "real" else
                    "arm motion **enabled**" if arm_enabled.value else "arm motion **disabled**")
    return (motion_state,)


@app.cell
def _(motion_state, stop):
    mo.sidebar([mo.md("### cavitylab"), stop, mo.md(motion_state),
                mo.md(f"stop pressed {stop.value}×" if stop.value else "nothing stopped")])
    return


@app.cell
def _():
    start = mo.ui.run_button(label="start / resume session", kind="success")
    return (start,)


@app.cell
def _(arm_enabled, bench, bench_config, hidden_choice, mesh_scale, repetitions, resume_id, root, sealed_air, start):
    _real = [bench_config, arm_enabled] if bench.value == "real" else [hidden_choice]
    mo.vstack([mo.hstack([bench, root, resume_id], justify="start"),
               mo.hstack(_real + [mesh_scale, sealed_air, repetitions], justify="start"), start])
    return


@app.cell
def _(bench, bench_config, hidden_choice, resume_id, root, start):
    mo.stop(not start.value, mo.md("*Set the bench up, then **start / resume session**.*"))
    if bench.value == "real":
        _problems = hb.real_bench_problems(bench_config.value)
        mo.stop(bool(_problems), mo.callout(mo.md("**The real bench is not ready:**\n\n"
                                                   + "\n".join(f"- {p}" for p in _problems)), kind="danger"))
    _folder = Path(root.value) / resume_id.value.strip() if resume_id.value.strip() else None
    if _folder is not None and (_folder / "session.json").exists():
        session = wf.open_session(_folder)
    elif _folder is not None:
        mo.stop(True, mo.callout(f"no session {resume_id.value!r} under {root.value}", kind="warn"))
    else:
        session = wf.new_session(root.value, hidden=wf.pick_hidden(hidden_choice.value))
    live = wf.SessionRecording(session)
    mo.md(f"Session **{session.id}** in `{session.folder}` ({session.info['bench']} bench); "
          f"recording `{live.path.name}`")
    return live, session


@app.cell
def _(live):
    viewer = rr.notebook.Viewer(recording=live.viewer_stream(), width="auto", height=520)
    mo.vstack([mo.md("## Live 3D (Rerun)"), viewer])
    return


@app.cell
def _(bench_config, mesh_scale, sealed_air, session):
    simulator = wf.fem_simulator(mesh_scale.value, sealed_air.value)
    on_twin = session.hidden is not None
    # on the real bench every command asks the operator's switch (hb.motion_enabled)
    allow_motion = (lambda: True) if on_twin else hb.motion_enabled

    def make_bench(cavity):
        """A fresh bench for one run: the twin around ``cavity`` (the FEM cube), or the real one."""
        if on_twin:
            return hb.twin_bench(session, simulator, cavity, seed=len(list(session.folder.glob("*.rrd"))))
        return hb.real_bench(bench_config.value)
    return allow_motion, make_bench, on_twin, simulator


@app.cell
def _(on_twin):
    _sources = {"run the procedure on the twin (caliper + load cell)": "twin", "load calibration files": "files"}
    gripper_source = mo.ui.dropdown(_sources, value=next(iter(_sources)) if on_twin else "load calibration files",
                                    label="gripper calibration")
    gap_file = mo.ui.text(value="calibrations/gripper_gap_G20.json", label="gap file", full_width=False)
    force_file = mo.ui.text(value="calibrations/gripper_force_G20.json", label="force file", full_width=False)
    run_gripper = mo.ui.run_button(label="calibrate the gripper")
    hand_eye_file = mo.ui.text(value="calibrations/hand_eye.json", label="hand-eye file (real bench)", full_width=False)
    run_hand_eye = mo.ui.run_button(label="calibrate camera + hand-eye" if on_twin else "load the hand-eye file")
    run_calibration = mo.ui.run_button(label="squeeze the homogeneous cube (baseline)")
    return force_file, gap_file, gripper_source, hand_eye_file, run_calibration, run_gripper, run_hand_eye


@app.cell
def _():
    mo.md("""
    ## 1 · Calibration
    Three parts, each written into `calibration/` of the session: the **gripper** (jaw gap against
    the joint reading, and jaw force against the servo current: the stop condition for F_MAX),
    the **camera and hand-eye** (the ChArUco board held by the arm), and the **baseline** (the
    homogeneous cube squeezed by the probe routine).
    """)
    return


@app.cell
def _(force_file, gap_file, gripper_source, on_twin, run_gripper, session):
    _head = mo.vstack([mo.md("### Gripper gap and force"),
                       mo.hstack([gripper_source, gap_file, force_file, run_gripper], justify="start")])
    if run_gripper.value and gripper_source.value == "twin" and on_twin:
        with mo.status.progress_bar(total=1, title="gripper calibration on the twin") as _bar:
            hb.calibrate_twin_gripper(session, progress=lambda i, n, t: _bar.update(increment=0, subtitle=f"{i}/{n} {t}"))
    elif run_gripper.value:
        try:
            hb.import_calibration(session, gap_file.value, "gripper_gap")
            hb.import_calibration(session, force_file.value, "gripper_force")
        except (HardwareError, ValueError, OSError) as _exc:
            mo.stop(True, mo.vstack([_head, mo.callout(str(_exc), kind="danger")]))
    try:
        gripper_cals = hb.load_gripper_calibrations(session, twin=on_twin)
    except (HardwareError, ValueError, OSError) as _exc:
        mo.stop(True, mo.vstack([_head, mo.md(f"*needs: a started session · produces: "
                                              f"`calibration/gripper_gap_*.json`, `gripper_force_*.json`* ({_exc})")]))
    _charts = []
    for _cal, _x, _y in ((gripper_cals["gripper_gap"], "joint_reading", "gap_mm"),
                         (gripper_cals["gripper_force"], "threshold_ma", "force_n")):
        _d = pd.DataFrame(hb.calibration_table(_cal))
        _base = alt.Chart(_d).encode(x=alt.X(f"{_x}:Q", scale=alt.Scale(zero=False)))
        _fit = _base.mark_line(color="#d95f3b").encode(y=alt.Y("fit:Q", title=_y)) + _base.mark_point().encode(y=f"{_y}:Q")
        _res = _base.mark_bar().encode(y=alt.Y("residual:Q"))
        _charts.append(mo.vstack([(_fit.properties(height=160, width=300, title=f"{_cal.kind}: points and fit")),
                                  _res.properties(height=80, width=300, title=f"residuals (rms {_cal.rms_residual:.3f})")]))
    _stop = gripper_cals["gripper_force"].extra.get("stop_current_ma")
    mo.vstack([_head, mo.hstack(_charts, justify="start"),
               mo.md(f"✓ {gripper_cals['gripper_gap'].source} calibration of {session.gripper.name}; stop current for "
                     f"F_MAX = {session.gripper.f_max_n} N: **{_stop:.1f} mA**")])
    return (gripper_cals,)


@app.cell
def _(hand_eye_file, on_twin, run_hand_eye, session):
    _head = mo.vstack([mo.md("### Camera and hand-eye (eye-to-hand, ChArUco board in the jaws)"),
                       mo.hstack([run_hand_eye] if on_twin else [hand_eye_file, run_hand_eye], justify="start")])
    _file = hb.calibration_files(session)["hand_eye"]
    _shown, _text = [], ""
    try:
        if run_hand_eye.value and on_twin:
            with mo.status.progress_bar(total=1, title="hand-eye on the twin (rendered views)") as _bar:
                _res, _image, _err = hb.twin_hand_eye(session, progress=lambda i, n, t: _bar.update(
                    increment=0, subtitle=f"pose {i}/{n}: {t}"))
            _shown = [mo.image(cv2.imencode(".png", cv2.cvtColor(_image, cv2.COLOR_RGB2BGR))[1].tobytes(), width=480)]
            _text = (f"{_res.summary()}; against the twin's true camera pose: {_err['rotation_deg']:.3f}° and "
                     f"{_err['translation_mm']:.2f} mm")
        elif run_hand_eye.value:
            hb.import_calibration(session, hand_eye_file.value, "hand_eye")
        hand_eye_rows, _summary = hb.hand_eye_residuals(_file) if _file.exists() else (None, None)
    except (HardwareError, ValueError, OSError) as _exc:
        mo.stop(True, mo.vstack([_head, mo.callout(str(_exc), kind="danger")]))
    mo.stop(hand_eye_rows is None, mo.vstack([_head, mo.md("*needs: a started session · produces: "
                                                           "`calibration/hand_eye.json`*")]))
    mo.vstack([_head, mo.hstack(_shown + [mo.ui.table(hand_eye_rows, selection=None, label="residuals per pose")],
                                justify="start"), mo.md(_text),
               mo.md(f"✓ `calibration/hand_eye.json`: {_summary['poses']} poses, reprojection "
                     f"{_summary['reprojection_rms_px']:.2f} px RMS, conditioning {_summary['conditioning']:.2f}")])
    return (hand_eye_rows,)


@app.cell
def _(allow_motion, gripper_cals, hand_eye_rows, live, make_bench, repetitions, run_calibration, session):
    _head = mo.vstack([mo.md("### Baseline\nThe homogeneous cube squeezed at F_MAX by the probe routine, one grasp "
                             "of each location kind (centre, off-centre, edge)."), run_calibration])
    mo.stop(gripper_cals is None or hand_eye_rows is None, _head)
    if run_calibration.value:
        with mo.status.progress_bar(total=1, title="squeezing the homogeneous cube") as _bar:
            try:
                calibration = hb.calibrate_baseline(session, make_bench(hb.NoCavity()), repetitions.value, live=live,
                                                    allow_motion=allow_motion,
                                                    progress=lambda i, n, t: _bar.update(increment=0,
                                                                                         subtitle=f"{i}/{n} {t}"))
            except (HardwareError, ValueError, OSError) as _exc:
                mo.stop(True, mo.vstack([_head, mo.callout(str(_exc), kind="danger")]))
    else:
        calibration = session.load_json("calibration/baseline.json")
    mo.stop(calibration is None, mo.vstack([_head, mo.md("*needs: the gripper calibration · produces: "
                                                         "`calibration/baseline.json`*")]))
    mo.vstack([_head, mo.md(f"Baseline depth at {calibration['f_max_n']} N (mm), h_flat = "
                            f"{calibration['h_flat_mm']:.3f} mm:"),
               mo.ui.table([{"location kind": k, "depth (mm)": round(v, 4)}
                            for k, v in calibration["depth_mm_by_kind"].items()], selection=None),
               mo.md("✓ written `calibration/baseline.json`")])
    return (calibration,)


@app.cell
def _(args):
    run_selection = mo.ui.run_button(label="run selection")
    _sources = {"the FEM table shipped with cavitylab (default mesh)": "shipped",
                "build it now with the FEM mesh above (cached grasps reused)": "build"}
    table_source = mo.ui.dropdown(_sources, value=next(k for k, v in _sources.items() if v == (args.get("table") or "shipped")),
                                  label="stage-1 table")
    kinds = mo.ui.multiselect(["center", "off", "edge"], value=(args.get("kinds") or "center,off,edge").split(","),
                              label="candidate grasps (location kinds)")
    return kinds, run_selection, table_source


@app.cell
def _(calibration, kinds, live, mesh_scale, run_selection, session, table_source):
    _head = mo.vstack([mo.md("## 2 · Selection (stage 1)\nThe minimal set of grasps that tells the "
                             "families apart, from a stage-1 FEM table."),
                       mo.hstack([table_source, kinds, run_selection], justify="start")])
    mo.stop(not run_selection.value and session.load_json("selection.json") is None,
            mo.vstack([_head, mo.md("*needs: the baseline · produces: `selection.json`*")]))
    if session.path("stage1_table.csv").exists() and not run_selection.value:
        _table = wf.pd.read_csv(session.path("stage1_table.csv"))  # the table this session used
    elif table_source.value == "shipped":
        _table = wf.shipped_table(session.gripper.name)
        mo.stop(_table is None, mo.vstack([_head, mo.callout(f"no shipped stage-1 table for {session.gripper.name}: "
                                                            "build it now (choose above)", kind="warn")]))
        _table = _table[_table["group"].map(lambda g: wf.parse_group(g).kind in kinds.value)]
        _table.to_csv(session.path("stage1_table.csv"), index=False)
    else:
        with mo.status.progress_bar(total=1, title="stage-1 FEM table") as _bar:
            try:
                _table = wf.build_table(session, mesh_scale.value, kinds.value,
                                        progress=lambda i, n, label: _bar.update(increment=0, subtitle=f"{i}/{n} {label}"))
            except wf.WorkflowError as _exc:
                mo.stop(True, mo.vstack([_head, mo.callout(str(_exc), kind="danger")]))
    selection = wf.select(session, _table, live)
    _head
    return (selection,)


@app.cell
def _(selection):
    _m = wf.margins_by_size(selection)
    _chart = alt.Chart(_m).mark_line(point=True).encode(
        x=alt.X("set size (grasps):O"), y=alt.Y("best margin:Q"), tooltip=["set"]).properties(
        height=220, width=360, title="margin against set size")
    _rule = alt.Chart(pd.DataFrame({"γ": [selection.params["gamma"]]})).mark_rule(strokeDash=[4, 4]).encode(y="γ")
    override = mo.ui.multiselect(sorted({g for r in selection.ranked for g in r.groups} | set(selection.selected or [])),
                                 value=list(selection.selected or []), label="grasps to probe (override the choice)")
    mo.hstack([_chart + _rule,
               mo.vstack([mo.md(f"Chosen: **{', '.join(selection.selected or [])}** (margin "
                                f"{selection.margin:.2f}, γ = {selection.params['gamma']})"),
                          mo.ui.table([{"rank": i + 1, "grasps": ", ".join(r.groups), "margin": round(r.margin, 3)}
                                       for i, r in enumerate(selection.ranked)], selection=None), override])])
    return (override,)


@app.cell
def _():
    run_probing = mo.ui.run_button(label="start probing")
    pause = mo.ui.button(label="pause / resume", value=0, on_click=lambda n: n + 1)
    return pause, run_probing


@app.cell
def _():
    # the fixed set (the selection's grasps) or adaptive: after each grasp stage 2 on the readings
    # so far picks the next group (the expected information gain), until settled or the budget is spent
    probe_mode = mo.ui.radio({"fixed set (the grasps chosen above)": "fixed",
                              "adaptive (the next grasp by expected information gain)": "adaptive"},
                             value="fixed set (the grasps chosen above)", label="probing")
    max_grasps = mo.ui.slider(1, 10, value=6, show_value=True, label="adaptive: at most this many grasps")
    return max_grasps, probe_mode


@app.cell
def _():
    probe_wait = False  # the headless tests set True: the cell waits for the probe run
    return (probe_wait,)


@app.cell
def _(allow_motion, calibration, live, make_bench, max_grasps, override, probe_mode, probe_wait, repetitions,
      run_probing, sealed_air, session):
    _head = mo.vstack([mo.md("## 3 · Probing\nThe probe routine (`hardware.probe`): for each grasp the arm "
                             "approaches along the face normal, the gripper closes until the calibrated stop "
                             "current (F_MAX), the jaw depths are read from the gap and the tracked cube pose, "
                             "then it opens and retreats; on the simulated twin the cube answers with the FEM "
                             "engine for the hidden cavity. Every reading goes to `measurements.csv` (raw signals "
                             "beside it) first; a closed tab or a crash resumes from there. **Adaptive**: one "
                             "group at a time, the one stage 2 on the readings so far expects to tell most "
                             "(`python -m labcore probe --adaptive`), until the sample is settled or the budget "
                             "is spent."), mo.hstack([probe_mode, max_grasps, run_probing], justify="start")])
    _adaptive = probe_mode.value == "adaptive"
    mo.stop(not _adaptive and not override.value,
            mo.vstack([_head, mo.md("*needs: at least one grasp from the selection*")]))
    mo.stop(not run_probing.value, mo.vstack([_head, mo.md("*produces: `measurements.csv`, `probe-N.rrd`*")]))
    try:
        _parts = make_bench(session.hidden)
        _design = hb.adaptive_decider(session, max_grasps.value, sealed_air.value) if _adaptive else None
    except (HardwareError, ValueError, OSError, wf.WorkflowError) as _exc:
        mo.stop(True, mo.vstack([_head, mo.callout(str(_exc), kind="danger")]))
    probe_run = hb.BenchProbe(session, _parts, override.value, repetitions.value, live=live,
                              rrd_name=hb.next_rrd(session, "probe"), allow_motion=allow_motion,
                              adaptive=_design).start()
    if probe_wait:
        probe_run.join()
    _head
    return (probe_run,)


@app.cell
def _(probe_run):
    refresh = mo.ui.refresh(default_interval="1s", label="") if probe_run.alive else None
    return (refresh,)


@app.cell
def _(pause, probe_run, refresh, session):
    _ = refresh.value if refresh is not None else None
    if pause.value % 2 == 1 and not probe_run.paused:
        probe_run.pause()
    elif pause.value % 2 == 0 and probe_run.paused:
        probe_run.resume()
    _i, _n, _text = probe_run.progress
    _readings = session.log.readings()
    _readings = _readings[_readings["sample"] == wf.SAMPLE]
    _state = ("paused" if probe_run.paused else "running") if probe_run.alive else (
        "stopped" if probe_run.stopped else "finished")
    _done = probe_run.complete
    _chart = alt.Chart(_readings.astype({"depth_mm": float, "repetition": int})).mark_line(point=True).encode(
        x="repetition:O", y=alt.Y("depth_mm:Q", title="depth (mm)"), color="location:N").properties(
        height=220, width=480, title="depth per repetition") if len(_readings) else mo.md("*no reading yet*")
    mo.vstack([mo.hstack([mo.md(f"<progress value='{_i}' max='{_n}' style='width:20em'></progress> "
                                f"{_i}/{_n} squeezes · **{_state}** · {_text}"), pause, refresh or ""],
                         justify="start"),
               mo.callout(probe_run.error, kind="danger") if probe_run.error else "",
               *adaptive_view(probe_run), _chart, mo.md("✓ probing complete" if _done else "")])
    return


@app.function
def adaptive_view(probe_run):
    """An adaptive run's decisions: per grasp why it was chosen (the ranked groups with their
    expected gains) and, once it stops, why."""
    if probe_run.adaptive is None:
        return []
    _rows = hb.decision_rows(probe_run.decisions)
    _last = probe_run.decisions[-1][0] if probe_run.decisions else None
    return [mo.ui.table(_rows, selection=None, label="adaptive probing: the decisions") if _rows
            else mo.md("*adaptive: the first decision comes with the first grasp*"),
            mo.callout(mo.md(f"**Stopped:** {_last.why}"), kind="success" if _last.settled else "info")
            if _last is not None and _last.stops else ""]


@app.cell
def _():
    run_estimation = mo.ui.run_button(label="run estimation")
    _mass = {"as the CLI (influence: with it; physics: depths alone)": "default",
             "use the weighed mass": "with", "depths only": "without"}
    use_mass = mo.ui.dropdown(_mass, value=next(iter(_mass)), label="weighed mass")
    _models = {"auto (as the CLI: physics where it can run, else influence)": "auto",
               "physics (calibrated FEM surrogate)": "physics", "influence (the paper's method)": "influence"}
    estimation_model = mo.ui.dropdown(_models, value=next(iter(_models)), label="model")
    return estimation_model, run_estimation, use_mass


@app.cell
def _(calibration, estimation_model, live, override, probe_run, run_estimation, sealed_air, session, use_mass):
    _head = mo.vstack([mo.md("## 4 · Estimation (stage 2)"),
                       mo.hstack([estimation_model, use_mass, run_estimation], justify="start")])
    mo.stop(not run_estimation.value, mo.vstack([_head, mo.md("*needs: every reading of the chosen grasps · "
                                                             "produces: `estimate.json`*")]))
    mo.stop(not probe_run.complete,
            mo.vstack([_head, mo.callout("probing is not complete: finish (or resume) step 3 first", kind="warn")]))
    _groups = override.value if probe_run.adaptive is None else probe_run.probed_groups()
    try:
        estimation, estimation_choice, mass_g = wf.estimate_step(
            session, estimation_model.value, use_mass.value, live, groups=_groups, sealed_air=sealed_air.value,
            twin_truth=hb.twin_measurement_model() if session.hidden else None)
    except wf.WorkflowError as _exc:
        mo.stop(True, mo.vstack([_head, mo.callout(str(_exc), kind="danger")]))
    _m = estimation_choice.measurement
    mo.vstack([_head, mo.callout(mo.md(f"**Model: {estimation_choice.model}** — {estimation_choice.reason}."
                                       + (f"\n\n**Measurement model:** {_m.source}: {_m.why}." if _m else "")
                                       + ("" if mass_g is None else f"\n\nWith the weighed mass ({mass_g} g).")),
                                 kind="info")])
    return estimation, estimation_choice, mass_g


@app.cell
def _(estimation):
    # the physics model: family probabilities (BIC weights) and the 95 % intervals of the chosen fit
    mo.stop(not isinstance(estimation, wf.PhysicsSessionEstimate))
    _fam = wf.physics_family_table(estimation)
    _iv = wf.physics_intervals(estimation)
    _p = alt.Chart(_fam).mark_bar().encode(
        x=alt.X("family:N", sort=None), y=alt.Y("probability:Q", scale=alt.Scale(domain=[0, 1])),
        color=alt.condition("datum.chosen == '✓'", alt.value("#d95f3b"), alt.value("#8a9bb5"))).properties(
        height=200, width=300, title="family probability (BIC weights)")
    mo.vstack([mo.md("### Physics model: family probabilities and 95 % intervals"),
               mo.hstack([_p, mo.ui.table(_fam.round(4), selection=None, label="families (probability, BIC)"),
                          mo.ui.table(_iv.round(2), selection=None, label="95 % intervals (chosen fit)")],
                         justify="start"),
               *([mo.ui.table(wf.physics_orientation_table(estimation).round(4), selection=None,
                              label="pyramid: apex orientation (probability among the six)")]
                 if estimation.best.family == "pyramid" else []),
               *[mo.callout(f"note: {_n}", kind="warn") for _n in estimation.notes]])
    return


@app.cell
def _(estimation, mass_g):
    _bic = wf.bic_table(estimation)
    _w = pd.DataFrame([{"location": k, "Huber weight": v} for k, v in estimation.best.huber_weights.items()])
    _bars = alt.Chart(_bic).mark_bar().encode(x=alt.X("family:N", sort=None), y="BIC:Q",
                                               color=alt.condition("datum.chosen == '✓'", alt.value("#d95f3b"),
                                                                   alt.value("#8a9bb5"))).properties(
        height=200, width=300, title="BIC per family (lower is better)")
    _wbars = alt.Chart(_w).mark_bar().encode(x="location:N", y=alt.Y("Huber weight:Q", scale=alt.Scale(domain=[0, 1]))
                                             ).properties(height=200, width=300, title="Huber weight per location")
    _notes = [] if isinstance(estimation, wf.PhysicsSessionEstimate) else wf.influence_notes(estimation)
    mo.vstack([mo.md(f"Estimated: **{estimation.best.family}** `{estimation.best.cavity}`"
                     + (f" (weighed mass {mass_g} g)" if mass_g is not None else "")),
               mo.hstack([_bars, _wbars], justify="start"),
               mo.ui.table(_bic.round(3), selection=None, label="families"),
               *[mo.callout(f"note: {_n}", kind="warn") for _n in _notes]])
    return


@app.cell
def _(estimation):
    run_correction = mo.ui.run_button(label="run correction")
    # starts at the model's own default, as the CLI's --iterations: 1 pass for influence, 4 steps for physics
    iterations = mo.ui.slider(1, 4, value=wf.default_iterations(estimation), show_value=True,
                              label="correction steps (influence: FEM-in-the-loop passes; physics: Gauss–Newton "
                                    "steps, fewer once the FEM matches)")
    return iterations, run_correction


@app.cell
def _(estimation, iterations, live, mass_g, run_correction, session, simulator):
    _head = mo.vstack([mo.md("## 5 · Correction (stage 3)\nBy the model of the estimate, as `python -m labcore "
                             "correct`: a **physics** estimate takes Gauss–Newton steps on θ with the FEM read "
                             "through the measurement model; an **influence** estimate gets the paper's stage 3 "
                             "(every grasp replayed with FEM, the cavity scaled per axis by the robust mean of the "
                             "force ratios). Either way the fit of the data before and after is shown and the "
                             "better one is kept."),
                       mo.hstack([iterations, run_correction], justify="start")])
    mo.stop(not run_correction.value, mo.vstack([_head, mo.md("*needs: the estimate · produces: `correction.json`, "
                                                             "`results.json`*")]))
    with mo.status.progress_bar(total=1, title="stage 3 (FEM)", subtitle="starting") as _bar:
        correction = wf.run_correct(session, estimation, simulator, iterations.value, live, mass_g=mass_g,
                                    progress=lambda text: _bar.update(increment=0, subtitle=text))
        if correction.cavity.family != "none":
            _bar.update(increment=0, subtitle="the deformed cube (von Mises)")
            wf.deformed_grasp(session, correction.cavity, estimation.observations[0].location.group.name, simulator,
                              live)
    results = wf.finish(session, live)
    live.close()
    _head
    return correction, results


@app.cell
def _(correction, estimation, results):
    _final = results["final"]
    _rows = [{"": "stage 2 estimate", "family": estimation.best.family, "cavity": str(estimation.best.cavity)},
             {"": f"stage 3 corrected (kept: the {correction.kept})", "family": correction.cavity.family,
              "cavity": str(correction.cavity)}]
    if _final["truth"]:
        _rows.append({"": "hidden (revealed)", "family": _final["truth"].split(":")[0], "cavity": _final["truth"]})
    _label = correction.steps_label
    mo.vstack([mo.callout(mo.md(f"**Stage 3 ({correction.model}):** {correction.verdict()}"),
                          kind="success" if correction.kept == "corrected" else "neutral"),
               *[mo.callout(f"warning: {_w}", kind="warn") for _w in correction.warnings],
               mo.ui.table(correction.steps.round(4), selection=None, label=_label) if len(correction.steps)
               else mo.md("*no correction step*"),
               mo.md("### Final"), mo.ui.table(_rows, selection=None, label="final")])
    return


if __name__ == "__main__":
    app.run()

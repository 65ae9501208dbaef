import marimo

__generated_with = "0.25.2"
app = marimo.App(width="full", app_title="cavitylab — review sessions")


with app.setup:
    import os

    os.environ.setdefault("RERUN_NOTEBOOK_ASSET", "inline")  # the viewer works offline

    import altair as alt
    import marimo as mo
    import pandas as pd
    import rerun as rr
    import rerun.notebook

    from apps import guided as wf


@app.cell
def _():
    mo.md("""
    # Review sessions

    The sessions under a recordings folder, their results side by side, and any of their
    `.rrd` recordings in the embedded Rerun viewer. Start it on another folder with
    `python -m labcore app review -- --root FOLDER`.
    """)
    return


@app.cell
def _():
    root = mo.ui.text(value=mo.cli_args().get("root") or "recordings", label="recordings folder", full_width=False)
    root
    return (root,)


@app.cell
def _(root):
    summaries = pd.DataFrame([wf.session_summary(p) for p in wf.list_sessions(root.value)])
    mo.stop(summaries.empty, mo.callout(f"no sessions under {root.value!r} yet: run `python -m labcore app session`",
                                        kind="warn"))
    sessions = mo.ui.table(summaries, selection="multi", initial_selection=list(range(min(len(summaries), 4))),
                           label="sessions (select to compare)")
    sessions
    return (sessions,)


@app.cell
def _(sessions):
    chosen = [wf.open_session(p) for p in sessions.value["folder"]] if len(sessions.value) else []
    mo.stop(not chosen, mo.md("*select one or more sessions*"))
    return (chosen,)


@app.cell
def _(chosen):
    _ratios = pd.DataFrame(wf.ratio_rows(chosen))
    _bic = pd.DataFrame(wf.bic_rows(chosen))
    _err = pd.DataFrame(wf.error_rows(chosen))
    _charts = []
    if len(_ratios):
        _charts.append(alt.Chart(_ratios).mark_bar().encode(
            x=alt.X("location:N"), xOffset="session:N", y=alt.Y("ratio:Q", title="depth ratio"),
            color="session:N").properties(width=380, height=220, title="depth ratio per location"))
    if len(_bic):
        _charts.append(alt.Chart(_bic).mark_bar().encode(
            x=alt.X("family:N", sort=list(wf.FAMILY_ORDER)), xOffset="session:N", y="BIC:Q",
            color="session:N").properties(width=320, height=220, title="BIC per family"))
    if len(_err):
        _charts.append(alt.Chart(_err).mark_bar().encode(
            x=alt.X("stage:N", sort=["estimate", "corrected"]), xOffset="session:N",
            y=alt.Y("volume error (%):Q"), color="session:N", tooltip=["IoU", "family correct"]).properties(
            width=260, height=220, title="error against truth"))
    mo.vstack([mo.md("## Results side by side"), mo.ui.table(pd.DataFrame(wf.result_rows(chosen)), selection=None),
               mo.hstack(_charts, justify="start", wrap=True) if _charts else mo.md("*no results yet*")])
    return


@app.cell
def _(chosen):
    _files = {f"{s.id}/{p.name}": p for s in chosen for p in sorted(s.folder.glob("*.rrd"))}
    mo.stop(not _files, mo.md("*the chosen sessions have no recording yet*"))
    # the session's own recording first (the probe and baseline runs' recordings are listed too)
    _first = next((k for k, p in _files.items() if p.name.startswith("session-")), next(iter(_files)))
    rrd = mo.ui.dropdown(_files, value=_first, label="recording")
    rrd
    return (rrd,)


@app.cell
def _(rrd):
    _stream = wf.replay_recording(rrd.value)
    viewer = rr.notebook.Viewer(recording=_stream, width="auto", height=560)
    _stream.log_file_from_path(rrd.value)
    mo.vstack([mo.md(f"## `{rrd.value.name}`"), viewer])
    return


if __name__ == "__main__":
    app.run()

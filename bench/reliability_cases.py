"""The bad inputs and cache corruptions of issue 8, run at library level: one line per case
with what happens now (refused with the message, a cache miss, or accepted).

    python bench/reliability_cases.py

Each case is the smallest input that shows the problem the issue reports; the expected
outcome is in the second column, so a regression shows as a mismatch in the last one.
Nothing here touches the shared grasp cache: cache cases run in a temporary folder.
"""

from __future__ import annotations

import json
import logging
import tempfile
import warnings
from pathlib import Path

import pandas as pd

from labcore.data import COLUMNS, DataError, MeasurementLog, check_force_at_f_max, load_measurements, load_samples
from labcore.geometry import Sphere
from sim.cache import GraspCache, GraspJob, GraspRecord

HEADER = ",".join(COLUMNS) + "\n"


def table(tmp: Path, body: str, name: str = "m.csv") -> Path:
    p = tmp / name
    p.write_text(HEADER + body)
    return p


def outcome(fn) -> str:
    try:
        result = fn()
    except DataError as exc:
        return f"refused: {str(exc).split(': ', 1)[1][:110]}"
    except Exception as exc:  # a traceback for the user: what the issue reports
        return f"TRACEBACK {type(exc).__name__}: {exc}"[:120]
    if isinstance(result, str) and result.startswith(("MISS", "HIT")):  # a cache lookup
        return result
    return f"accepted: {result}"[:120]


def table_cases(tmp: Path) -> list[tuple[str, str, object]]:
    pair = "S,G20,+X:center,1,{d},{f}\nS,G20,-X:center,1,{d},{f}\n"

    def parquet_null_sample():
        df = pd.DataFrame({"sample": [None, None], "gripper": ["G20"] * 2, "location": ["+X:center", "-X:center"],
                           "repetition": [1, 1], "depth_mm": [2.0, 2.0], "force_n": [None, None]})
        df.to_parquet(tmp / "n.parquet")
        return load_measurements(tmp / "n.parquet")["sample"].tolist()

    def samples(body):
        def run():
            (tmp / "s.csv").write_text("sample,mass_g,cavity\n" + body)
            return load_samples(tmp / "s.csv")
        return run

    return [
        ("#1 readings at 3 N (force check)", "refused",
         lambda: check_force_at_f_max(load_measurements(table(tmp, pair.format(d=2.0, f=3))))),
        ("#2 depth 1e9 mm", "refused", lambda: load_measurements(table(tmp, pair.format(d="1e9", f="")))),
        ("#2 depth 0 mm", "refused", lambda: load_measurements(table(tmp, pair.format(d=0, f="")))),
        ("#2 depth 30 mm (> half-side)", "refused", lambda: load_measurements(table(tmp, pair.format(d=30, f="")))),
        ("#3 sample listed twice", "refused", samples("A,100,\nA,90,\n")),
        ("#3 mass 200 g (negative volume)", "refused", samples("A,200,\n")),
        ("#4 Parquet sample null in every row", "refused", parquet_null_sample),
        ("#13 lowercase location", "accepted", lambda: load_measurements(
            table(tmp, "S,G20,+x:center,1,2,\nS,G20,-x:center,1,2,\n"))["location"].tolist()),
    ]


def log_cases(tmp: Path) -> list[tuple[str, str, object]]:
    def torn():
        p = tmp / "torn.csv"
        log = MeasurementLog(p)
        log.append("S", "G20", "+X:center", 1, 2.0)
        log.append("S", "G20", "-X:center", 1, 2.0)
        p.write_bytes(p.read_bytes()[:-5])
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            log = MeasurementLog(p)
        log.append("S", "G20", "-X:center", 1, 2.0)
        return f"{len(w)} warning, last line {p.read_text().splitlines()[-1]!r}, {len(load_measurements(p))} rows"

    def append(i, **change):
        args = dict(sample="S", gripper="G20", location="+X:center", repetition=1, depth_mm=2.0, force_n=None)
        args.update(change)
        return lambda: MeasurementLog(tmp / f"a{i}.csv").append(**args)

    def duplicate():
        log = MeasurementLog(tmp / "dup.csv")
        log.append("S", "G20", "+X:center", 1, 2.0)
        log.append("S", "G20", "+X:center", 1, 2.0)

    def types():
        log = MeasurementLog(tmp / "types.csv")
        log.append("S", "G20", "+X:center", 1, 2.0)
        mid = log.readings()["depth_mm"].dtype
        log.append("S", "G20", "-X:center", 1, 2.0)
        return f"depth dtype mid-pair {mid}, complete {log.readings()['depth_mm'].dtype}"

    return [
        ("#9 torn last row, then append", "accepted", torn),
        ("#10 append force NaN", "refused", append(1, force_n=float("nan"))),
        ("#10 append force 0", "refused", append(2, force_n=0.0)),
        ("#10 append repetition 1.5", "refused", append(3, repetition=1.5)),
        ("#10 append repetition 'abc'", "refused", append(4, repetition="abc")),
        ("#10 append empty sample", "refused", append(5, sample="")),
        ("#10 append duplicate reading", "refused", duplicate),
        ("#11 readings() types", "accepted", types),
    ]


def cache_cases(tmp: Path) -> list[tuple[str, str, object]]:
    def case(name, mutate):
        def run():
            c = GraspCache(tmp / name.replace(" ", "_").replace("#", ""))
            job = GraspJob(Sphere(20.0), "G20", "X:center", "force", 7.5)
            c.put(job, GraspRecord(9.767, 1.3, 1.25, 2.55, 0, "G20", "X:center", "sphere:r=20", "octant", 100, 200, 4))
            path = c.paths(job.key())[0]
            mutate(path)
            rec = c.get(job)
            return "MISS (moved aside, to be solved again)" if rec is None else f"HIT force_n={rec.force_n!r}"
        return run

    def summary(**kw):
        def mutate(p):
            d = json.loads(p.read_text())
            d["summary"].update(kw)
            p.write_text(json.dumps(d))
        return mutate

    return [(name, "MISS", case(name, m)) for name, m in [
        ("#5 one flipped digit", lambda p: p.write_text(p.read_text().replace("9.767", "9.167", 1))),
        ("#5 negative force", lambda p: p.write_text(p.read_text().replace("9.767", "-9.767", 1))),
        ("#5 force stored as a string", summary(force_n="9.767")),
        ("#6 non-UTF-8 byte", lambda p: p.write_bytes(p.read_bytes().replace(b"octant", b"oct\xffnt"))),
        ("#6 entry is []", lambda p: p.write_text("[]")),
        ("#6 entry is null", lambda p: p.write_text("null")),
        ("truncated entry", lambda p: p.write_text(p.read_text()[:40])),
    ]]


# -- issue 22, items 1-3: calibration files, calibration fits, out-of-range readings ----------------
#: (case, what it did before the fix: measured on the base commit, else as the issue reported); the case runs the CLI in-process (exit code
#: and the first line of stderr) or the calibration fit on hand-made response curves (no FEM)
CALIBRATION_BEFORE = {
    "cal δ₀ = 50 mm": "exit 0, every reference cube 'cube a=42'",
    "cal δ₀ = -5 mm": "exit 0, M_full and M_sphere 'cube a≈41'",
    "cal E = -0.6 MPa": "exit 0, all five 'none'",
    "cal E = 1e6 MPa": "exit 0, all five 'none'",
    "cal E = NaN": "exit 1, ValueError (y not finite)",
    "cal E = 0": "exit 1, ZeroDivisionError",
    "cal E = inf": "exit 0, all five 'none'",
    "cal e_mpa \"0.6\" (a string)": "exit 1, TypeError traceback",
    "cal e_mpa missing, calibrated: true": "exit 0, E = 0.25 MPa used silently",
    "cal model error -0.1": "exit 0, accepted as given",
    "cal samples: 5": "exit 1, TypeError traceback",
    "cal samples: null": "exit 1, TypeError traceback",
    "fit: M_sphere holds a solid cube": "exit 0, E = 5.000 MPa (the bound), no warning",
    "fit: wrong cavities in the sample table": "exit 0, E at a bound, δ₀ = -8.09 mm written",
    "fit: M_sphere holds a larger cavity": "exit 0, E = 0.020 MPa (the lower bound) written",
    "fit: one reference, one force": "exit 1, OverflowError or NaN in the file",
    "calibrate model --on ,": "every sample (a full FEM calibration starts)",
    "calibrate model --gripper ,": "every gripper",
    "estimate --families sphere,,cube": "accepted as sphere,cube",
    "readings 0.5 mm on every jaw": "exit 0, sphere r = 21.0 (table's edge)",
    "readings 0.8 mm on every jaw": "exit 0, sphere r = 21.0 (table's edge)",
    "readings 0.001 mm on every jaw": "exit 0, cube a = 42 (table's edge)",
    "readings 20 mm on every jaw": "exit 0, cube a = 42 (table's edge)",
}


class _PowerResponse:
    """A hand-made FEM response (the ``measurement_model.Response`` protocol): depth ∝ (F·E0/E)^0.9,
    ``k`` mm at 7.5 N and E0 = 0.25 MPa; what a cube of that compliance would read in FEM."""

    def __init__(self, k: float):
        self.k = k

    def depths_at(self, force_n, e_mpa: float):
        d = self.k * (force_n * 0.25 / e_mpa / 7.5) ** 0.9
        return d, d, False


def _cli(argv: list[str]) -> str:
    """Exit code and the first line of stderr that says the outcome (an error, or the note that
    the readings are unexplained); empty when there is none."""
    import contextlib
    import io

    from labcore.cli import main as cli_main
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = cli_main(argv)
    first = next((ln for ln in err.getvalue().splitlines() if ln.startswith(("error", "note: unexplained",
                                                                              "note: S: unexplained"))), "")
    return f"exit {code}: {' '.join(first.split())[:110]}"


def _calibration_file(tmp: Path, name: str, change) -> Path:
    from labcore.physics_session import builtin_calibration
    d = builtin_calibration().to_dict()
    change(d)
    p = tmp / f"{name}.json"
    p.write_text(json.dumps(d))
    return p


def _fit_case(readings: dict, cavity_k: dict, on=None) -> str:
    """The calibration fit and its checks on hand-made responses (``_PowerResponse``): sample ->
    reading (mm, on ±X), sample -> the FEM compliance k its stated cavity has."""
    from labcore.errors import InputError
    from labcore.geometry import NoCavity, Sphere
    from labcore.measurement_model import CalibrationJaw, fit_all, select_variant
    from labcore.model_calibration import check_identifiable, refusal
    names = on or list(readings)
    df = pd.DataFrame([(s, "G20", f"{sg}X:center", 1, d, 7.5) for s, d in readings.items() for sg in "+-"],
                      columns=COLUMNS)
    cavities = {s: NoCavity() if cavity_k[s] < 0.4 else Sphere(20.0) for s in names}
    try:
        check_identifiable(df[df["sample"].isin(names)], cavities, "G20")
    except InputError as exc:
        return f"refused: {str(exc)[:100]}"
    jaws = [CalibrationJaw(s, "G20", f"{sg}X:center", 7.5, readings[s], _PowerResponse(cavity_k[s]), 1)
            for s in names for sg in "+-"]
    best = select_variant(fit_all(jaws))
    why = refusal(best, cavities, {s: "name" for s in names})
    return f"refused: {why[:100]}" if why else f"accepted: E = {best.model.e_mpa:.3f} MPa, δ₀ = {best.model.offset_mm:.2f}"


def calibration_cases(tmp: Path) -> list[tuple[str, str, object]]:
    """Issue 22's calibration and out-of-range cases (after: the outcome now)."""
    def cal(name, key, value):
        def change(d):
            if value is KeyError:
                d["models"]["G20"].pop(key)
            elif key in ("samples",):
                d[key] = value
            else:
                d["models"]["G20"][key] = value
        return lambda: _cli(["estimate", "--model", "physics", "--calibration",
                             str(_calibration_file(tmp, name.replace(" ", "_"), change))])

    def flat(depth):
        p = tmp / f"flat_{depth}.csv"
        p.write_text(HEADER + "".join(f"S,G20,{sg}{a}:center,1,{depth},\n" for a in "XYZ" for sg in "+-"))
        return lambda: _cli(["estimate", str(p), "--model", "physics"])

    solid, sphere = 0.3, 0.8  # FEM compliances (mm at 7.5 N, E0) of the solid cube and a sphere r=20
    rows = [
        ("cal δ₀ = 50 mm", "exit 2", cal("d50", "offset_mm", 50.0)),
        ("cal δ₀ = -5 mm", "exit 2", cal("dm5", "offset_mm", -5.0)),
        ("cal E = -0.6 MPa", "exit 2", cal("eneg", "e_mpa", -0.6)),
        ("cal E = 1e6 MPa", "exit 2", cal("ebig", "e_mpa", 1e6)),
        ("cal E = NaN", "exit 2", cal("enan", "e_mpa", float("nan"))),
        ("cal E = 0", "exit 2", cal("e0", "e_mpa", 0.0)),
        ("cal E = inf", "exit 2", cal("einf", "e_mpa", float("inf"))),
        ('cal e_mpa "0.6" (a string)', "exit 2", cal("estr", "e_mpa", "0.6")),
        ("cal e_mpa missing, calibrated: true", "exit 2", cal("nokey", "e_mpa", KeyError)),
        ("cal model error -0.1", "exit 2", cal("errneg", "sample_rel_error", -0.1)),
        ("cal samples: 5", "exit 2", cal("s5", "samples", 5)),
        ("cal samples: null", "exit 2", cal("snull", "samples", None)),
        ("fit: M_sphere holds a solid cube", "refused",
         lambda: _fit_case({"M_full": 1.30, "M_sphere": 1.30}, {"M_full": solid, "M_sphere": sphere})),
        ("fit: wrong cavities in the sample table", "refused",
         lambda: _fit_case({"M_full": 1.30, "M_sphere": 2.00}, {"M_full": sphere, "M_sphere": solid})),
        ("fit: M_sphere holds a larger cavity", "refused",
         lambda: _fit_case({"M_full": 1.30, "M_sphere": 6.36}, {"M_full": solid, "M_sphere": sphere})),
        ("fit: right cavities (control)", "accepted",
         lambda: _fit_case({"M_full": 1.30, "M_sphere": 2.00}, {"M_full": solid, "M_sphere": sphere})),
        ("fit: one reference, one force", "refused",
         lambda: _fit_case({"M_full": 1.30, "M_sphere": 2.00}, {"M_full": solid, "M_sphere": sphere}, ["M_full"])),
        ("calibrate model --on ,", "exit 2", lambda: _cli(["calibrate", "model", "--on", ","])),
        ("calibrate model --gripper ,", "exit 2", lambda: _cli(["calibrate", "model", "--gripper", ","])),
        ("estimate --families sphere,,cube", "exit 2", lambda: _cli(["estimate", "--families", "sphere,,cube"])),
        ("readings 0.5 mm on every jaw", "exit 0: note: unexplained", flat(0.5)),
        ("readings 0.8 mm on every jaw", "exit 0: note: unexplained", flat(0.8)),
        ("readings 0.001 mm on every jaw", "exit 0: note: unexplained", flat(0.001)),
        ("readings 20 mm on every jaw", "exit 0: note: unexplained", flat(20.0)),
    ]
    return rows


def print_calibration_cases(tmp: Path) -> None:
    rows = calibration_cases(tmp)
    width = max(len(name) for name, _, _ in rows)
    print("\nissue 22: calibrations and out-of-range readings (before: on the base commit, or as the issue reported)")
    for name, expected, fn in rows:
        got = outcome(fn)
        got = got.removeprefix("accepted: ")  # each case says its outcome itself (exit code, refused, accepted)
        ok = "ok" if got.startswith(expected) else "MISMATCH"
        before = CALIBRATION_BEFORE.get(name, "–")
        print(f"{name:{width}s}  expect {expected:26s}  {ok:8s}  before: {before:48s}  now: {got}")


def main() -> None:
    logging.basicConfig(level=logging.ERROR)  # the cache's "corrupt" warnings are the expected outcome here
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rows = table_cases(tmp) + log_cases(tmp) + cache_cases(tmp)
        width = max(len(name) for name, _, _ in rows)
        for name, expected, fn in rows:
            got = outcome(fn)
            ok = "ok" if got.startswith(expected) else "MISMATCH"
            print(f"{name:{width}s}  expect {expected:8s}  {ok:8s}  {got}")
        print_calibration_cases(tmp)


if __name__ == "__main__":
    main()

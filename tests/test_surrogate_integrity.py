"""Surrogate tables that cannot silently change an answer (issue 22, item 4): a content hash
over their values and sanity checks on every read; ``surrogate check`` verifies both and
re-solves nodes (here with the fake FEM of tests/surrogate_fakes.py); every tampered copy is
refused with exit 2 (CLI) and a ``SurrogateFileError`` (API) naming the file and the problem."""

from __future__ import annotations

import copy
import json
import math
from importlib import resources

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import sim.surrogate_build as sb
from labcore.commands.cli import main
from labcore.core.errors import InputError
from labcore.core.geometry import Sphere
from labcore.stages.surrogate import BUILTIN_FILES, SurrogateTable, builtin_table, shipped_table
from labcore.core.surrogate_file import HASH_KEY, SurrogateFileError, content_hash, stamp
from tests.surrogate_fakes import fake_fem, fake_table

#: the shipped tables' hashes: a re-stamp for a new engine (surrogate check --fem N --restamp)
#: changes them, since the engine digest is part of what is hashed; the depths stay the same
#: (gripper, kind) -> the content hash of that shipped file (labcore.stages.surrogate.BUILTIN_FILES)
SHIPPED_HASHES = {("G20", "center"): "7322a2623b015a51570c4d049629f297b6129229aaaded3fdcf1e2b07f411770",
                  ("G20", "off"): "a5a25c737c8a32ce3ab5f206770720a19e7c7d03eae725891b323f5ab784ad5d",
                  ("G20", "edge"): "2498d5719ac655e304245da9ada04b39213bd8ea0e0d42489db3d56507247983",
                  ("G25", "center"): "8f0da3b7e862cce9ec8b37c066c692bf53e51c9790588be16b3449e29b96fddc",
                  ("G25", "off"): "ea215c86f3f9a0c6f5b07b63c4845b9b3cef798bedb54134d25c9a9f8906aa6f",
                  ("G25", "edge"): "b5ff60dfda3857e9822958344f9156aaad8997b5792eda1f964c8f8a5f869678"}


def shipped(gripper: str = "G20", kind: str = "center") -> dict:
    name = BUILTIN_FILES[kind].format(gripper=gripper)
    return json.loads(resources.files("labcore").joinpath("data", "surrogate", name).read_text())


def _sphere(d, group="X:center"):
    return d["families"]["sphere"]["groups"][group]


def _scale(d):
    for g in d["families"]["sphere"]["groups"].values():
        for k in ("plus", "minus"):
            g[k] = [[1.3 * v for v in node] for node in g[k]]


def _set(group, node, rung, value, key="plus"):
    def run(d):
        _sphere(d, group)[key][node][rung] = value
    return run


def _swap_levels(d):
    lv = d["families"]["sphere"]["levels"][0]
    lv[1], lv[2] = lv[2], lv[1]


#: (tampering, what the refusal must name); the hash is left as it was (the edit's tell)
TAMPERED = {
    "sphere depths x1.3": (_scale, "content hash mismatch"),
    "one depth 1 % off": (lambda d: _sphere(d, "Y:center")["plus"][3].__setitem__(2, 1.01 * _sphere(d, "Y:center")
                                                                                  ["plus"][3][2]),
                          "content hash mismatch"),
    "one depth nulled": (_set("Y:center", 3, 2, None), "content hash mismatch"),  # as if the FEM had failed there
    "negative depth": (_set("X:center", 2, 1, -0.3), "sphere X:center plus jaw, sphere node r=14"),
    "NaN depth": (_set("X:center", 2, 1, math.nan), "is not a finite number"),
    "infinite depth": (_set("X:center", 2, 1, math.inf, "minus"), "is not a finite number"),
    "depth beyond the half-side": (_set("X:center", 4, 3, 30.0), "beyond the cube's half-side"),
    "reversed ladder": (lambda d: _sphere(d, "Y:center")["plus"][3].reverse(), "is not deeper than"),
    "depth as a string": (_set("Z:center", 3, 0, "0.6"), "'0.6' is not a depth"),
    "levels out of order": (_swap_levels, "is not strictly increasing"),
    "rung dropped": (lambda d: d["families"]["cuboid"]["groups"]["Z:center"]["minus"][2][3][1].pop(),
                     "need a list of 4"),
    "flag as a number": (lambda d: d["families"]["sphere"]["groups"]["X:center"]["extrapolated"][0].__setitem__(0, 0),
                         "is not true or false"),
    "group missing": (lambda d: d["families"]["pyramid"]["groups"].pop("Z:center"), "no depths for group Z:center"),
    "negative E0": (lambda d: d.__setitem__("e0_mpa", -0.25), "e0_mpa is -0.25"),
    "ladder reversed": (lambda d: d["ladder_n"].reverse(), "ladder_n [6.0, 4.5, 3.0, 2.0] is not strictly"),
    "negative validation error": (lambda d: d["validation"]["families"]["sphere"].__setitem__("rms_pct", -1.0),
                                  "validation sphere rms_pct is -1.0"),
    "unknown interpolation": (lambda d: d["families"]["sphere"]["interpolation"].__setitem__("kind", "quintic"),
                              "unknown interpolation"),
    "engine label changed": (lambda d: d.__setitem__("engine", "0123456789abcdef"), "content hash mismatch"),
    "no content hash": (lambda d: d.pop(HASH_KEY), "surrogate check --table"),
}


def tampered_file(tmp_path, name) -> tuple:
    d = shipped()
    TAMPERED[name][0](d)
    f = tmp_path / f"{name.replace(' ', '_')}.json"
    f.write_text(json.dumps(d))  # NaN/Infinity as json.dump writes them
    return f, TAMPERED[name][1]


# -- the shipped tables ------------------------------------------------------------------------
def test_every_shipped_table_is_listed_here():
    files = {p.name for p in resources.files("labcore").joinpath("data", "surrogate").iterdir()}
    assert files == {BUILTIN_FILES[kind].format(gripper=g) for g, kind in SHIPPED_HASHES}


@pytest.mark.parametrize("gripper,kind", list(SHIPPED_HASHES))
def test_the_shipped_tables_carry_their_content_hash_and_pass(gripper, kind, tmp_path, capsys):
    want = SHIPPED_HASHES[(gripper, kind)]
    t = shipped_table(gripper, kind)
    assert t.hashed and t.content_hash == want == t.data[HASH_KEY]
    assert content_hash(shipped(gripper, kind)) == want
    assert t.provenance()[HASH_KEY] == want
    assert main(["surrogate", "check", "--gripper", gripper]) == 0  # every file, stamped by the installed engine
    out = capsys.readouterr().out
    assert f"content hash {want[:16]}" in out
    assert "0 nodes re-solved with the FEM" in out


def test_the_builtin_table_names_every_file_it_joined():
    t = builtin_table("G20")
    parts = [k for g, k in SHIPPED_HASHES if g == "G20"]
    assert t.content_hash == "+".join(SHIPPED_HASHES[("G20", k)] for k in parts)
    assert [p[HASH_KEY] for p in t.parts] == [SHIPPED_HASHES[("G20", k)] for k in parts]


def test_the_hash_is_canonical_not_textual(tmp_path):
    """Re-indented, keys reordered, 2 written as 2.0: the same table, the same hash; one
    digit changed anywhere that answers depend on: another."""
    d = shipped()
    h = d[HASH_KEY]
    pretty = json.loads(json.dumps(dict(reversed(list(d.items()))), indent=2))
    pretty["ladder_n"] = [2, 3, 4.5, 6]
    assert content_hash(pretty) == h
    for edit in (lambda x: x["families"]["cuboid"]["levels"][0].__setitem__(1, 5.000001),
                 lambda x: x["families"]["pyramid"]["groups"]["Y:center"]["extrapolated"][1][1][1].__setitem__(0, True),
                 lambda x: x["validation"]["families"]["cube"].__setitem__("rms_pct", 0.5),
                 lambda x: x.__setitem__("e0_mpa", 0.26)):
        e = copy.deepcopy(d)
        edit(e)
        assert content_hash(e) != h


# -- tampered copies ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(TAMPERED))
def test_a_tampered_table_is_refused_by_the_api(tmp_path, name):
    f, names = tampered_file(tmp_path, name)
    with pytest.raises(SurrogateFileError) as exc:
        SurrogateTable.load(f)
    assert str(f) in str(exc.value) and names in str(exc.value)
    assert isinstance(exc.value, InputError)


@pytest.mark.parametrize("name", ["sphere depths x1.3", "negative depth", "NaN depth", "reversed ladder",
                                  "depth as a string", "rung dropped", "no content hash"])
def test_a_tampered_table_is_refused_by_estimate_and_check(tmp_path, capsys, name):
    f, names = tampered_file(tmp_path, name)
    assert main(["estimate", "--model", "physics", "--surrogate", str(f), "--out", str(tmp_path / "r.json")]) == 2
    err = capsys.readouterr().err
    assert str(f) in "".join(err.split()) and names in " ".join(err.split()) and "Traceback" not in err
    assert not (tmp_path / "r.json").exists()
    assert main(["surrogate", "check", "--table", str(f)]) == 2
    assert names in " ".join(capsys.readouterr().err.split())


def test_auto_refuses_a_tampered_table_it_was_given(tmp_path, capsys):
    f, _ = tampered_file(tmp_path, "sphere depths x1.3")
    assert main(["estimate", "--surrogate", str(f), "--out", str(tmp_path / "r.json")]) == 2
    assert "content hash mismatch" in " ".join(capsys.readouterr().err.split())


def test_a_sane_table_built_in_memory_needs_no_hash_but_a_file_does(tmp_path):
    data = copy.deepcopy(fake_table().data)
    data.pop(HASH_KEY)
    t = SurrogateTable(data, "in memory")
    assert not t.hashed and t.depths(Sphere(10.0), "X:center", 3.0, 0.25)[0] > 0
    data["families"]["sphere"]["groups"]["X:center"]["plus"][1][2] = -1.0
    with pytest.raises(SurrogateFileError, match="in memory: sphere X:center plus jaw, sphere node p0=8"):
        SurrogateTable(data, "in memory")  # the sanity checks hold for every table


def test_the_results_json_names_the_table_and_its_hash(tmp_path):
    f = tmp_path / "t.json"
    f.write_text(json.dumps(fake_table().data))
    out = tmp_path / "r.json"
    assert main(["estimate", "--model", "physics", "--surrogate", str(f), "--out", str(out)]) == 0
    recs = json.loads(out.read_text())["results"]
    assert {r["surrogate"]["source"] for r in recs} == {str(f)}
    assert {r["surrogate"][HASH_KEY] for r in recs} == {fake_table().data[HASH_KEY]}
    assert all(r["surrogate"]["hash_verified"] for r in recs)


# -- surrogate check --fem, --restamp (the fake FEM) ---------------------------------------------
def _unhashed_fake(tmp_path):
    data = copy.deepcopy(fake_table(families=("sphere",)).data)
    data.pop(HASH_KEY)
    data["mesh"] = {}  # the default mesh settings, for the re-solve
    f = tmp_path / "old.json"
    f.write_text(json.dumps(data))
    return f


def test_check_restamps_a_table_without_a_hash_once_the_fem_agrees(tmp_path, monkeypatch, capsys):
    f = _unhashed_fake(tmp_path)
    assert main(["surrogate", "check", "--table", str(f)]) == 2  # refused, naming the command that stamps it
    assert "--fem N --restamp" in " ".join(capsys.readouterr().err.split())
    solved = fake_fem(monkeypatch)
    out = tmp_path / "stamped.json"
    assert main(["surrogate", "check", "--table", str(f), "--fem", "2", "--restamp", "--out", str(out)]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert len(solved) == 2 and "2 nodes re-solved with the FEM" in text and "stamped: it had none" in text
    t = SurrogateTable.load(out)
    assert t.hashed and t.data["engine_checks"][-1]["content_sha256_before"] is None
    assert t.data["families"] == json.loads(f.read_text())["families"]  # no value changed
    assert main(["surrogate", "check", "--table", str(out)]) == 0
    assert "content hash" in capsys.readouterr().out


def test_check_with_a_disagreeing_fem_stamps_nothing(tmp_path, monkeypatch, capsys):
    f = _unhashed_fake(tmp_path)
    fake_fem(monkeypatch, factor=1.3)
    out = tmp_path / "stamped.json"
    assert main(["surrogate", "check", "--table", str(f), "--fem", "1", "--restamp", "--out", str(out)]) == 1
    assert "FAILED" in capsys.readouterr().out and not out.exists()


def test_check_refuses_a_missing_output_folder_before_any_fem(tmp_path, monkeypatch, capsys):
    solved = fake_fem(monkeypatch)
    args = ["surrogate", "check", "--table", str(_unhashed_fake(tmp_path)), "--fem", "1", "--restamp",
            "--out", str(tmp_path / "nowhere" / "t.json")]
    assert main(args) == 2 and not solved
    assert "does not exist" in capsys.readouterr().err


def test_write_table_stamps_and_replaces_whole(tmp_path):
    data = copy.deepcopy(fake_table(families=("sphere",)).data)
    data.pop(HASH_KEY)
    _sphere(data)["plus"][1][3] = math.nan  # a failed rung: written as null, hashed as NaN
    f = tmp_path / "t.json"
    sb.write_table(data, f)
    stored = json.loads(f.read_text())
    assert stored["families"]["sphere"]["groups"]["X:center"]["plus"][1][3] is None
    assert SurrogateTable.load(f).content_hash == stored[HASH_KEY]
    assert [p.name for p in tmp_path.iterdir()] == ["t.json"]  # no temporary file left


# -- fuzzing ---------------------------------------------------------------------------------------
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
BASE = fake_table(families=("sphere", "cuboid")).data
DEPTH_VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-3, 3), st.none(),
                         st.sampled_from(["0.6", True, 1e300, -0.0]), st.builds(list), st.builds(dict))
PATHS = st.sampled_from([
    ("families", "sphere", "groups", "X:center", "plus", 2, 1), ("families", "sphere", "groups", "Y:center", "minus", 0),
    ("families", "cuboid", "groups", "Z:center", "plus", 1, 2, 3), ("families", "sphere", "levels", 0, 1),
    ("families", "sphere", "levels", 0), ("families", "cuboid", "coords", 1), ("ladder_n", 0), ("ladder_n",),
    ("e0_mpa",), ("groups", 0), ("groups",), ("families", "sphere", "groups", "X:center", "extrapolated", 1, 0),
    ("families", "sphere", "interpolation"), ("families", "cuboid", "params"), ("families",), ("gripper",),
    ("validation",), ("families", "cuboid", "groups", "X:center", "minus", 4),
])


def _put(d, path, value):
    """Set the value at ``path`` (nothing when an earlier edit replaced a part of the way)."""
    for k in path[:-1]:
        if not isinstance(d, dict | list) or (isinstance(d, list) and not (isinstance(k, int) and k < len(d))) \
                or (isinstance(d, dict) and k not in d):
            return
        d = d[k]
    if isinstance(d, dict) or (isinstance(d, list) and isinstance(path[-1], int) and path[-1] < len(d)):
        d[path[-1]] = value


#: a node's whole ladder scaled (a sane edit: positive, still increasing in force)
SCALE = st.tuples(st.sampled_from([("sphere", "X:center", "plus", (1,)), ("sphere", "Z:center", "minus", (4,)),
                                   ("cuboid", "Y:center", "plus", (2, 2, 3)), ("cuboid", "X:center", "minus", (0, 0, 0))]),
                  st.floats(0.2, 5.0))


@FUZZ
@given(edits=st.lists(st.tuples(PATHS, DEPTH_VALUES), max_size=3), scales=st.lists(SCALE, max_size=2),
       restamp=st.booleans(), how=st.sampled_from(["json", "text"]))
def test_fuzzed_tables_load_sane_or_are_refused_with_a_named_error(tmp_path, edits, scales, restamp, how):
    """Any edit: refused with SurrogateFileError naming the file; a stamped edit (as a
    forger would) that loads must answer finite, positive depths for the whole grid."""
    d = copy.deepcopy(BASE)
    for (fam, group, key, node), factor in scales:
        ladder = d["families"][fam]["groups"][group][key]
        for i in node[:-1]:
            ladder = ladder[i]
        ladder[node[-1]] = [factor * v for v in ladder[node[-1]]]
    for path, value in edits:
        _put(d, path, value)
    f = tmp_path / "fuzz.json"
    if restamp:
        try:
            d = stamp(d)
        except SurrogateFileError:
            pass  # a broken structure cannot be stamped: its file is refused below all the same
    text = json.dumps(d)
    if how == "text":  # a byte cut from the file
        text = text[: len(text) // 2]
    f.write_text(text)
    try:
        t = SurrogateTable.load(f)
    except SurrogateFileError as exc:
        assert str(f) in str(exc)
        event("refused")
        return
    event("loaded, stamped" if t.content_hash != BASE[HASH_KEY] else "loaded, unchanged")
    # loaded: the edits changed nothing (the hash is the original's), or a forger stamped them
    assert t.content_hash == BASE[HASH_KEY] or (restamp and how == "json")
    for fam, cav in (("sphere", Sphere(12.0)), ("sphere", Sphere(22.0))):
        if fam in t.families:
            for g in t.groups:
                dp, dm, _ = t.depths(cav, g, 3.0, 0.25)
                assert math.isfinite(dp) and math.isfinite(dm) and dp > 0 and dm > 0

"""Surrogate of the FEM response: jaw depths at a force for any cavity of a family (issue 11).

The table (built by ``sim.surrogate_build``, shipped for G20/G25 under
``labcore/data/surrogate/``, one file per location kind: the centred pairs, the off-centre and
the edge grasps, read as one by ``builtin_table``) holds, for every node of a grid over a
family's half-lengths and every location group, both jaw depths at a ladder of forces at
E0 = 0.25 MPa. For a modulus E and an applied force F the FEM depth is the E0 response at
F·E0/E (Neo-Hookean stress ∝ E at fixed ν), interpolated along the ladder (monotone PCHIP
through the origin).

Between grid nodes the depth is interpolated in the coordinate u = −log(L/2 − a), the log of
the wall left by a half-length a: the depth grows steeply as the wall thins and is nearly
polynomial in u. The interpolant is by default a tensor-product PCHIP of log(depth)
(monotone, C¹, no overshoot; averaged over the axis orders, since PCHIP is nonlinear and the
order would otherwise break the cube's symmetry); a family's entry may name another
(``interpolation``: kind, values and per-axis coordinates; the shipped spheres use a
monotone not-a-knot cubic, the boxes and pyramids the default). It is resampled once per
(family, group, E, F) on a fine grid, which is then read multilinearly — so a stage-2 fit
evaluates thousands of cavities in a few milliseconds.

Error: a table's ``validation`` block holds its measured error against fresh FEM at
cavities off the grid (``bench/surrogate_error.py --write``), overall and per family and jaw
(RMS and max % of the FEM depth); ``SurrogateTable.model_error(family)`` reads it.

Flags: a node whose force lies beyond its last rung, or whose rung the FEM had to
extrapolate (a buckling wall), and the band between the top level and the feasibility bound
(1.25 mm wall) are marked ``extrapolated`` in every evaluation that touches them.

Integrity (issue 22): a table file must carry ``content_sha256``, the hash of its values,
and pass the sanity checks (finite, positive depths increasing in force, increasing grid
axes, consistent shapes) before it answers anything; ``labcore.core.surrogate_file`` defines both
and raises ``SurrogateFileError`` (bad input) naming the file and what is wrong.

Pure numpy/scipy: the FEM engine's digest is given by the caller (``engine_mismatch``), so
this stage never imports ``sim``.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import os
from importlib import resources
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline, PchipInterpolator, RBFInterpolator

from ..core.geometry import HALF_SIDE, W_MIN, Cavity, Pyramid
from ..core.locations import LocationGroup, parse_group
from ..core.surrogate_file import HASH_KEY, SurrogateError, SurrogateFileError, verify

TABLE_FORMAT = "cavitylab-surrogate"
TABLE_VERSION = 1
FINE_POINTS = 61  # per dimension of the resampled grid
#: how a family's depths are interpolated between nodes when its table says nothing
#: (``interpolation`` in the family's entry): tensor-product PCHIP of log(depth) — a thinning
#: wall multiplies the depth; monotone, no overshoot. A table may name another
#: ``{"kind": "pchip" | "cubic", "values": "log" | "linear", "monotone": bool}`` per family:
#: the shipped sphere grids use a not-a-knot cubic of the depth itself, made monotone in the
#: size (``monotone``), which held-out FEM and leave-one-level-out both measured 3–14× closer
#: than PCHIP of log depth (bench/surrogate_error.py, README). Optional keys: ``axes`` (one
#: ``AXIS_MAPS`` name per parameter) or ``along``/``across`` (a box's grasp axis / the other
#: two: u along and the half-length across was better on both measures on G20's box grid
#: before its 14 mm level, the default as good after it); ``kernel``/``degree``/``scale``/
#: ``smoothing`` for 'rbf'.
DEFAULT_INTERPOLATION = {"kind": "pchip", "values": "log"}
INTERPOLATION_KINDS = ("pchip", "cubic", "rbf")
U_MAX = -math.log(W_MIN)  # u at the feasibility bound (wall W_MIN)
UPPER_LINEAR = HALF_SIDE - W_MIN  # |coordinate| bound of the 'linear' parameters (positions)


def wall_u(a):
    """u = −log(L/2 − a): the interpolation coordinate of a half-length a (mm)."""
    return -np.log(HALF_SIDE - np.asarray(a, float))


class SurrogateTable:
    """One gripper's table; ``depths(cavity, group, force, E)`` and batched ``evaluator``s."""

    def __init__(self, data: dict, source: str = "table", hashes: str = "ignore"):
        """``hashes``: how the content hash is held (``surrogate_file.verify``): 'require' for
        a file (``load``, ``builtin_table``), 'if-present' for ``surrogate check``, 'ignore'
        for a table built in memory. The sanity checks hold for every table."""
        if not isinstance(data, dict) or data.get("format") != TABLE_FORMAT:
            raise SurrogateFileError(f"{source}: not a cavitylab surrogate table")
        if data.get("version") != TABLE_VERSION:
            raise SurrogateFileError(f"{source}: table version {data.get('version')}, this cavitylab reads {TABLE_VERSION}")
        self.content_hash, self.hashed = verify(data, source, hashes, also=_check_interpolations)
        self.data, self.source = data, source
        self.gripper = data["gripper"]
        self.e0 = float(data["e0_mpa"])
        self.ladder = np.asarray(data["ladder_n"], float)
        self.groups = list(data["groups"])
        self.families = dict(data["families"])
        self.parts = [self.provenance()]
        self._part_of = {g: self for g in self.groups}  # which table answers a group (a union: its parts)
        self._memo: dict = {}

    @classmethod
    def union(cls, tables: list["SurrogateTable"]) -> "SurrogateTable":
        """One table over several of the same gripper, ladder, E0 and grids (the shipped
        centred, off-centre and edge tables): each group is read by the table that holds it
        (its evaluators are kept there, shared by every union of it), with that table's
        measured error (``model_error``). Each part was checked on its own read; the union is
        not checked again."""
        if len(tables) == 1:
            return tables[0]
        first = tables[0]
        families: dict = {}
        for t in tables:
            _check_joinable(first, t)
            for fam, d in t.families.items():
                if fam in families:
                    _check_same_grid(families[fam], d, fam, first.source, t.source)
                    families[fam] = {**families[fam], "groups": {**families[fam]["groups"], **d["groups"]}}
                else:
                    families[fam] = d
        out = cls.__new__(cls)
        engines = list(dict.fromkeys(t.engine for t in tables))
        out.data = {"format": TABLE_FORMAT, "version": TABLE_VERSION, "gripper": first.gripper, "e0_mpa": first.e0,
                    "ladder_n": first.ladder.tolist(), "engine": "+".join(engines),
                    "groups": [g for t in tables for g in t.groups], "families": families}
        out.source = " + ".join(t.source for t in tables)
        out.content_hash = "+".join(t.content_hash or "" for t in tables)
        out.hashed = all(t.hashed for t in tables)
        out.gripper, out.e0, out.ladder = first.gripper, first.e0, first.ladder
        out.groups, out.families = list(dict.fromkeys(out.data["groups"])), families
        out.parts = [p for t in tables for p in t.parts]
        out._part_of = {}
        for t in tables:
            out._part_of.update({g: part for g, part in t._part_of.items() if g not in out._part_of})
        out._memo = {}
        return out

    # -- provenance -------------------------------------------------------------------------
    @property
    def engine(self) -> str:
        return self.data.get("engine", "")

    def engine_mismatch(self, current_digest: str) -> str | None:
        """A warning when the table was built by another FEM engine than ``current_digest``."""
        if self.engine == current_digest:
            return None
        return (f"the surrogate table {self.source} was built by FEM engine {self.engine or '?'}, the installed engine "
                f"is {current_digest}: its depths may differ from a fresh solve. Rebuild it with "
                f"`python -m labcore surrogate build --gripper {self.gripper} --groups {','.join(self.groups)}` "
                "(uses the grasp cache; see README)")

    def provenance(self) -> dict:
        """What a results file records of the table an answer came from."""
        return {"source": self.source, "gripper": self.gripper, HASH_KEY: self.content_hash,
                "hash_verified": self.hashed, "engine": self.engine}

    @classmethod
    def load(cls, path: str | os.PathLike, hashes: str = "require") -> "SurrogateTable":
        p = Path(path)
        try:
            return cls(json.loads(p.read_text()), str(p), hashes)
        except FileNotFoundError:
            raise FileNotFoundError(f"surrogate table {p} not found") from None
        except (UnicodeDecodeError, IsADirectoryError) as exc:
            raise SurrogateFileError(f"{p}: not a surrogate table file ({exc})") from None
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise SurrogateFileError(f"{p}: broken surrogate table ({type(exc).__name__}: {exc})") from exc

    def model_error(self, family: str, groups=None) -> float | None:
        """The table's measured RMS error for ``family`` as a fraction of the depth (its
        ``validation`` block, fresh FEM off the grid), or None when the table has none.
        ``groups``: the grasps read (default every group); a union of tables states the
        largest error of the parts that hold them, None when one of those has none."""
        errors = set()
        for g in self.groups if groups is None else [g for g in groups if g in self._part_of]:
            fams = self._part_of[g].data.get("validation", {}).get("families", {})
            v = fams.get(family) or fams.get(table_family(family))
            if v is None:
                return None
            errors.add(float(v["rms_pct"]) / 100.0)
        return max(errors) if errors else None

    # -- evaluation -------------------------------------------------------------------------
    def supports(self, family: str, group: str) -> bool:
        fam = table_family(family)
        part = self._part_of.get(group)
        if part is None:
            return False
        return family == "none" or (fam in part.families and group in part.families[fam]["groups"])

    def evaluator(self, family: str, group: str, e_mpa: float, force_n: float) -> "GridEvaluator":
        part = self._part_of.get(group)
        if part is not None and part is not self:
            return part.evaluator(family, group, e_mpa, force_n)
        fam = table_family(family)
        if family == "none":  # the solid cube: any grid's zero node, the cuboid's when there is one
            fam = "cuboid" if "cuboid" in self.families else next(iter(self.families))
        if fam not in self.families:
            raise SurrogateError(f"the surrogate table {self.source} has no {family} family "
                                 f"(it has {', '.join(self.families)})")
        if group not in self.families[fam]["groups"]:
            raise SurrogateError(f"the surrogate table {self.source} has no group {group} for {family} (it has "
                                 f"{', '.join(self.families[fam]['groups'])}); build one with `python -m labcore "
                                 "surrogate build`")
        key = (fam, group, round(float(e_mpa), 12), round(float(force_n), 12))
        if key not in self._memo:
            self._memo[key] = GridEvaluator(self.families[fam], group, self.ladder, force_n * self.e0 / e_mpa)
        return self._memo[key]

    def multi_evaluator(self, family: str, keys, e_mpa: float) -> MultiEvaluator:
        """One evaluator for several (group, force) keys of a family (the fit's inner loop)."""
        keys = tuple(keys)
        mkey = ("multi", family, keys, round(float(e_mpa), 12))
        if mkey not in self._memo:
            self._memo[mkey] = MultiEvaluator([self.evaluator(family, g, e_mpa, f) for g, f in keys])
        return self._memo[mkey]

    def depths(self, cavity: Cavity, group: str, force_n: float, e_mpa: float) -> tuple[float, float, bool]:
        """(depth₊, depth₋, extrapolated) of one cavity (FEM side, no measurement offset)."""
        fam, sign = cavity.family, 1
        if cavity.family == "pyramid":
            coords, group, sign = pyramid_coords(cavity, group)
        else:
            coords = family_coords(cavity)
        ev = self.evaluator(fam, group, e_mpa, force_n)
        if fam == "none":
            coords = np.zeros(ev.ndim)
        dp, dm, fl = ev(coords[None])
        if sign < 0:
            dp, dm = dm, dp
        return float(dp[0]), float(dm[0]), bool(fl[0])


def _check_joinable(first: SurrogateTable, t: SurrogateTable) -> None:
    for what, a, b in (("gripper", first.gripper, t.gripper), ("E0", first.e0, t.e0),
                       ("force ladder", first.ladder.tolist(), t.ladder.tolist())):
        if a != b:
            raise SurrogateError(f"cannot join the surrogate tables {first.source} and {t.source}: their {what} "
                                 f"differs ({a} vs {b})")


def _check_same_grid(a: dict, b: dict, family: str, src_a: str, src_b: str) -> None:
    """The grids of a family in two tables to join must span the same ranges of the same
    coordinates: the fit's bounds come from them, and a batch of groups is read on one fine
    grid. Their inner levels and interpolation may differ (each group is read by its own
    table; the centred tables were extended where their held-out error asked for it)."""
    def extent(d):
        return [(float(lv[0]), float(lv[-1])) for lv in d["levels"]]

    for what, va, vb in (("parameters", a.get("params"), b.get("params")),
                         ("coordinates", a.get("coords"), b.get("coords")), ("grid's range", extent(a), extent(b))):
        if va != vb:
            raise SurrogateError(f"cannot join the surrogate tables {src_a} and {src_b}: the {family} family's "
                                 f"{what} differ ({va} vs {vb})")


#: [choice] what each family is on the surrogate's grid: the table it is read from and its
#: coordinates there. One keyed table, not methods on the cavity classes: this is the
#: surrogate's layout (a cube cavity is read from the cuboid grid; the pyramid maps its six
#: orientations onto one, ``pyramid_coords``), which the core families must not depend on.
#: A family missing here has no surrogate (the ellipsoid: ``surrogate build`` has no grid).
TABLE_COORDINATES = {
    "none": ("none", lambda c: np.zeros(3)),
    "sphere": ("sphere", lambda c: np.array([c.r])),
    "cube": ("cuboid", lambda c: np.asarray(c.half_lengths, float)),
    "cuboid": ("cuboid", lambda c: np.asarray(c.half_lengths, float)),
}


def table_family(family: str) -> str:
    """The grid a family is read from (``TABLE_COORDINATES``; the pyramid: its own)."""
    return TABLE_COORDINATES[family][0] if family in TABLE_COORDINATES else family


def family_coords(cavity: Cavity) -> np.ndarray:
    """The table coordinates of a cavity (half-lengths; the solid cube is all zeros)."""
    if cavity.family not in TABLE_COORDINATES:
        raise SurrogateError(f"no surrogate coordinates for the {cavity.family} family")
    if cavity.family != "none" and any(c != 0.0 for c in getattr(cavity, "center", (0.0, 0.0, 0.0))):
        raise SurrogateError(f"{cavity}: the surrogate covers centred cavities only")
    return TABLE_COORDINATES[cavity.family][1](cavity)


def pyramid_coords(p: Pyramid, group: str) -> tuple[np.ndarray, str, int]:
    """Table coordinates (b, t_base, t_apex) of a square-based pyramid, the table group its
    grasp ``group`` maps to and the jaw sign (−1: the table's jaws are swapped): see
    ``pyramid_group``."""
    if not math.isclose(p.b1, p.b2, rel_tol=1e-9, abs_tol=1e-9):
        raise SurrogateError(f"{p}: the surrogate covers square-based pyramids only (b1 = b2)")
    t_base = p.sign * p.c
    table_group, sign = pyramid_group(p.axis, p.sign, group)
    return np.array([p.b1, t_base, t_base + p.h]), table_group, sign


def pyramid_group(axis: int, sign: int, group: str) -> tuple[str, int]:
    """The table group that a grasp ``group`` of a pyramid on ``axis`` (apex toward ``sign``)
    is read from, and the jaw sign (−1: the table's jaws are swapped).

    The table holds the apex toward +Y. A symmetry of the cube carries the pyramid's axis
    onto +Y (reflected when ``sign`` is −1); the grasp's squeeze axis goes to Y when it is
    the pyramid's axis, else to X, and the third axis to the letter left. So a centred grasp
    along the axis is the table's Y:center grasp (the + jaw on the apex side when sign = +1),
    one across it the X:center grasp; an off-centre or edge grasp keeps its offset's side,
    reflected with the apex when the offset runs along the pyramid's axis. The jaws swap
    when the symmetry reverses the squeeze axis."""
    g = parse_group(group)
    others = [a for a in range(3) if a != axis]
    if g.axis == axis:
        image = {axis: 1, others[0]: 0, others[1]: 2}
    else:
        image = {g.axis: 0, next(a for a in others if a != g.axis): 2, axis: 1}
    flip = {a: (sign if a == axis else 1) for a in range(3)}
    direction = None if g.direction is None else (image[g.direction[0]], g.direction[1] * flip[g.direction[0]])
    return LocationGroup(image[g.axis], g.kind, direction).name, flip[g.axis]


LOCATION_AXIS = {"X": 0, "Y": 1, "Z": 2}


def summarize_validation(rows, family_of: dict) -> dict:
    """The ``validation`` block of a table from error rows (dicts with ``cavity``, ``rel`` =
    (table − FEM)/FEM of one jaw at one force rung): RMS and max |error| in % of the FEM
    depth, overall, per cavity family (keyed as the cavity's family: a cube cavity is
    'cube' though it is read from the cuboid grid) and, for rows with a ``jaw_label``, per
    family and jaw (the pyramid's apex, base and across jaws differ)."""
    def stats(rs):
        e = 100.0 * np.abs([r["rel"] for r in rs])
        return {"points": len({r["cavity"] for r in rs}), "jaw_rungs": int(e.size),
                "rms_pct": float(np.sqrt(np.mean(e ** 2))), "max_pct": float(e.max())}

    rows = list(rows)
    if not rows:
        raise ValueError("no validation rows")
    fams = {}
    for r in rows:
        fams.setdefault(family_of[r["cavity"]], []).append(r)
    jaws = {}
    for r in rows:
        if "jaw_label" in r:
            jaws.setdefault(family_of[r["cavity"]], {}).setdefault(r["jaw_label"], []).append(r)
    return {**stats(rows), "families": {f: stats(rs) for f, rs in sorted(fams.items())},
            "jaws": {f: {j: stats(rs) for j, rs in sorted(js.items())} for f, js in sorted(jaws.items())},
            "metric": "|table − FEM| / FEM, both jaws of the centred grasps at every force rung, fresh FEM on "
                      "the table's mesh at cavities off the grid (rows flagged extrapolated left out)"}


def _fill_missing(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nodes with no FEM result (NaN) get the mean of their valid neighbours (repeatedly);
    returns the filled array and the mask of filled nodes (reported as extrapolated)."""
    a = a.copy()
    missing = ~np.isfinite(a)
    todo = missing.copy()
    for _ in range(a.ndim * max(a.shape)):
        if not todo.any():
            break
        acc, cnt = np.zeros_like(a), np.zeros_like(a)
        valid = ~todo
        for ax in range(a.ndim - 1):  # neighbours along the grid axes, not along the ladder
            for shift in (1, -1):
                v = np.roll(np.where(valid, a, 0.0), shift, axis=ax)
                m = np.roll(valid, shift, axis=ax)
                edge = [slice(None)] * a.ndim
                edge[ax] = 0 if shift == 1 else -1
                v[tuple(edge)], m[tuple(edge)] = 0.0, False
                acc += v
                cnt += m
        fill = todo & (cnt > 0)
        a[fill] = acc[fill] / cnt[fill]
        todo &= ~fill
    return a, missing


class GridEvaluator:
    """Depths at one (group, E, F) over a family's grid, resampled fine; call with (B, p) θ."""

    def __init__(self, fam: dict, group: str, ladder: np.ndarray, q_n: float):
        g = fam["groups"][group]
        levels = [np.asarray(lv, float) for lv in fam["levels"]]
        self.ndim = len(levels)
        self.q_n = float(q_n)
        node_vals, node_flag = [], None
        for key in ("plus", "minus"):
            raw = np.array(g[key], dtype=float)  # (..., rungs); JSON null -> nan
            raw, filled = _fill_missing(raw)
            vals, beyond = _along_ladder(raw, ladder, self.q_n)
            node_vals.append(vals)
            flag = np.any(filled, axis=-1) | beyond | _flag_upto(np.array(g["extrapolated"], bool), ladder, self.q_n)
            node_flag = flag if node_flag is None else (node_flag | flag)
        self.wall = np.array([c == "wall" for c in fam.get("coords", ["wall"] * self.ndim)])
        u_levels = [wall_u(lv) if w else lv for lv, w in zip(levels, self.wall)]
        self.u0 = np.array([u[0] for u in u_levels])
        self.u_top = np.array([u[-1] for u in u_levels])
        # the fine grid runs to the feasibility bound (wall W_MIN): the band past the top level
        # is extrapolated, and flagged in __call__
        u_end = np.where(self.wall, U_MAX, np.maximum(self.u_top, UPPER_LINEAR))
        self.u_start = np.where(self.wall, self.u0, np.minimum(self.u0, -UPPER_LINEAR))
        self.du = (u_end - self.u_start) / (FINE_POINTS - 1)
        fine = [np.linspace(a, b, FINE_POINTS) for a, b in zip(self.u_start, u_end)]
        vals = np.stack([node_vals[0], node_vals[1]], axis=-1)
        smooth = _interpolate(vals, u_levels, fine, {**DEFAULT_INTERPOLATION, **fam.get("interpolation", {})},
                              group, self.wall)
        # a fine cell is flagged when any coarse node of its coarse cell is flagged
        flag = _resample(node_flag.astype(float), u_levels, fine, kind="nearest-up") > 0
        self.values = np.concatenate([smooth, flag[..., None].astype(float)], axis=-1)  # (..., 3)

    def __call__(self, theta: np.ndarray):
        """θ (B, p) half-lengths → (depth₊ (B,), depth₋ (B,), extrapolated (B,) bool)."""
        out, beyond = _read(self, self.values, theta)
        return out[:, 0], out[:, 1], (out[:, 2] > 0) | beyond


class MultiEvaluator:
    """Several (group, force) evaluators of one family read in one pass (same grid)."""

    def __init__(self, evaluators: list[GridEvaluator]):
        e0 = evaluators[0]
        if any(not (np.allclose(e.u_start, e0.u_start) and np.allclose(e.du, e0.du)) for e in evaluators):
            raise SurrogateError("the evaluators of one batch must share their fine grid (tables of one range)")
        self.ndim, self.wall, self.u0, self.u_top, self.u_start, self.du = (
            e0.ndim, e0.wall, e0.u0, e0.u_top, e0.u_start, e0.du)
        self.values = np.concatenate([e.values for e in evaluators], axis=-1)  # (..., 3K)
        self.k = len(evaluators)

    def __call__(self, theta: np.ndarray):
        """θ (B, p) → depth₊ (B, K), depth₋ (B, K), extrapolated (B, K)."""
        out, beyond = _read(self, self.values, theta)
        out = out.reshape(len(out), self.k, 3)
        return out[:, :, 0], out[:, :, 1], (out[:, :, 2] > 0) | beyond[:, None]


def _read(ev, values: np.ndarray, theta: np.ndarray):
    """Multilinear read of the fine grid at θ (B, p): (B, m) values and the beyond-range flag."""
    theta = np.atleast_2d(np.asarray(theta, float))
    lo = np.where(ev.wall, 0.0, -UPPER_LINEAR)
    a = np.minimum(np.maximum(theta, lo), UPPER_LINEAR)
    u = np.where(ev.wall, -np.log(HALF_SIDE - np.where(ev.wall, a, 0.0)), a)
    beyond = (((u > ev.u_top + 1e-9) | (u < ev.u0 - 1e-9) | (theta > UPPER_LINEAR + 1e-9) | (theta < lo - 1e-9))
              .any(axis=1))
    x = (u - ev.u_start) / ev.du
    i = np.minimum(np.maximum(np.floor(x).astype(int), 0), FINE_POINTS - 2)
    t = np.minimum(np.maximum(x - i, 0.0), 1.0)
    return _multilinear(values, i, t), beyond


def _along_ladder(raw: np.ndarray, ladder: np.ndarray, q: float):
    """Depth of every node at force q (N at E0): PCHIP through the origin over the rungs;
    beyond the last rung the last secant, flagged."""
    f = np.concatenate([[0.0], ladder])
    y = np.concatenate([np.zeros(raw.shape[:-1] + (1,)), raw], axis=-1)
    if q <= f[-1]:
        return PchipInterpolator(f, y, axis=-1)(q), np.zeros(raw.shape[:-1], bool)
    slope = (y[..., -1] - y[..., -2]) / (f[-1] - f[-2])
    return y[..., -1] + (q - f[-1]) * slope, np.ones(raw.shape[:-1], bool)


def _flag_upto(flags: np.ndarray, ladder: np.ndarray, q: float) -> np.ndarray:
    """A node is flagged at force q when a rung it needs (the ones bracketing q) is flagged."""
    k = int(np.searchsorted(ladder, q))
    need = flags[..., max(0, k - 1):min(len(ladder), k + 1)]
    return need.any(axis=-1) if need.shape[-1] else flags[..., -1]


def _resample(vals: np.ndarray, u_levels, fine, kind: str = "pchip") -> np.ndarray:
    """Tensor-product PCHIP or not-a-knot cubic (or a conservative nearest-up for flags) onto
    the fine grid (levels and fine points in the interpolation's coordinates).

    PCHIP is nonlinear in the data, so resampling axis after axis depends on the order; the
    mean over every order keeps the result symmetric (a cube cavity reads alike on X, Y, Z).
    (The cubic spline is linear in the data: every order gives the same result.)"""
    if kind != "pchip":  # linear in the data (cubic) or per cell (flags): one order suffices
        return _resample_order(vals, u_levels, fine, kind, range(len(u_levels)))
    orders = list(itertools.permutations(range(len(u_levels))))
    return sum(_resample_order(vals, u_levels, fine, kind, o) for o in orders) / len(orders)


def _resample_order(vals, u_levels, fine, kind, order) -> np.ndarray:
    out = vals
    for ax in order:
        u, uf = u_levels[ax], fine[ax]
        if kind == "pchip":
            out = PchipInterpolator(u, out, axis=ax, extrapolate=True)(uf)
        elif kind == "cubic":  # not-a-knot (scipy: a parabola through 3 levels, a line through 2)
            out = CubicSpline(u, out, axis=ax, bc_type="not-a-knot", extrapolate=True)(uf)
        else:
            lo = np.clip(np.searchsorted(u, uf, side="right") - 1, 0, len(u) - 1)
            hi = np.clip(lo + 1, 0, len(u) - 1)
            out = np.maximum(np.take(out, lo, axis=ax), np.take(out, hi, axis=ax))
    return out


#: the coordinate an axis is interpolated in, from its grid coordinate (u = −log wall for a
#: size, the value itself for a position), each increasing with it: 'grid' keeps it;
#: 'wall_below' / 'wall_above' make a position t the +log / −log of the wall between the
#: plane at t and the cube's −/+ face (the pyramid's base plane and apex; its table's apex
#: points to +Y); 'size' makes u the half-length itself
AXIS_MAPS = {"grid": lambda x: x,
             "size": lambda u: HALF_SIDE - np.exp(-np.asarray(u, float)),
             "wall_below": lambda t: np.log(HALF_SIDE + np.asarray(t, float)),
             "wall_above": lambda t: -np.log(HALF_SIDE - np.asarray(t, float))}
#: what is interpolated, as (from depths d with the solid cube's d0, back to depths): 'log' —
#: a thinning wall multiplies the depth; 'linear'; 'excess_cbrt' — the cube root of the depth
#: over the solid's (a thin plate's deflection ∝ span^k / wall³, so its cube root is ∝ 1/wall)
VALUE_MAPS = {"log": (lambda d, d0: np.log(np.maximum(d, 1e-9)), lambda y, d0: np.exp(y)),
              "linear": (lambda d, d0: d, lambda y, d0: np.maximum(y, 0.0)),
              "excess_cbrt": (lambda d, d0: np.cbrt(d - d0), lambda y, d0: np.maximum(d0 + y ** 3, 1e-9))}


def _interpolate(vals: np.ndarray, u_levels, fine, how: dict, group: str, wall: np.ndarray) -> np.ndarray:
    """The node depths ``vals`` (n₁ × … × n_p × 2) interpolated onto the fine grid (given in
    the grid's coordinates) as ``how`` says: its axis maps, value map and kind."""
    names = _axes(how, group, wall)
    if (how["kind"] not in INTERPOLATION_KINDS or how["values"] not in VALUE_MAPS
            or any(a not in AXIS_MAPS for a in names) or len(names) != len(u_levels)):
        raise SurrogateError(f"unknown interpolation {how} (kinds {', '.join(INTERPOLATION_KINDS)}; values "
                             f"{', '.join(VALUE_MAPS)}; axes, one per parameter: {', '.join(AXIS_MAPS)})")
    x_levels = [AXIS_MAPS[a](u) for a, u in zip(names, u_levels)]
    x_fine = [AXIS_MAPS[a](u) for a, u in zip(names, fine)]
    to_values, from_values = VALUE_MAPS[how["values"]]
    d0 = vals[(0,) * len(u_levels)]  # the solid cube: every family's first node
    y = to_values(vals, d0)
    if how["kind"] == "rbf":
        smooth = from_values(_resample_rbf(y, x_levels, x_fine, how), d0)
    else:
        smooth = from_values(_resample(y, x_levels, x_fine, how["kind"]), d0)
    if how.get("monotone"):
        # a larger cavity contains the smaller one: the body only loses material, so no
        # jaw's depth may fall as a size grows (a cubic may dip, e.g. just above the solid)
        for ax in np.flatnonzero(wall):
            smooth = np.maximum.accumulate(smooth, axis=ax)
    return smooth


def _axes(how: dict, group: str, wall: np.ndarray) -> list[str]:
    """The axis maps of an interpolation for one group: ``axes`` (one per parameter), or, on
    a grid of the half-lengths along X, Y, Z, ``along`` for the grasp's axis and ``across``
    for the other two (the wall under the jaws and the span across them act differently)."""
    if "along" in how:
        if len(wall) != 3 or not wall.all():
            raise SurrogateError(f"interpolation {how}: 'along'/'across' need a grid of three half-lengths")
        ax = LOCATION_AXIS[group[0]]
        return [how["along"] if k == ax else how["across"] for k in range(3)]
    return list(how.get("axes", ["grid"] * len(wall)))


def _check_interpolations(data: dict, source: str) -> None:
    for fam in data["families"].values():
        _check_interpolation(fam, source)


def _check_interpolation(fam: dict, source: str) -> None:
    """A family's ``interpolation`` names what ``_interpolate`` knows (checked on load, so a
    file that names another is refused before any fit, as bad input)."""
    how = fam.get("interpolation", {})
    wall = np.array([c == "wall" for c in fam.get("coords", ["wall"] * len(fam["levels"]))])
    if not isinstance(how, dict):
        raise SurrogateFileError(f"{source}: unknown interpolation {how!r} (an object)")
    how = {**DEFAULT_INTERPOLATION, **how}
    if "along" in how and (len(wall) != 3 or not wall.all()):
        raise SurrogateFileError(f"{source}: interpolation {how}: 'along'/'across' need a grid of three half-lengths")
    names = [how.get("along"), how.get("across")] if "along" in how else how.get("axes", ["grid"] * len(wall))
    if not isinstance(names, list):
        raise SurrogateFileError(f"{source}: unknown interpolation {how} (axes: a list, one per parameter)")
    if (not isinstance(how["kind"], str) or not isinstance(how["values"], str)
            or how["kind"] not in INTERPOLATION_KINDS or how["values"] not in VALUE_MAPS
            or any(not isinstance(a, str) or a not in AXIS_MAPS for a in names)
            or ("along" not in how and len(names) != len(wall))):
        raise SurrogateFileError(f"{source}: unknown interpolation {how} (kinds {', '.join(INTERPOLATION_KINDS)}; "
                                 f"values {', '.join(VALUE_MAPS)}; axes, one per parameter: {', '.join(AXIS_MAPS)})")


def _resample_rbf(vals: np.ndarray, x_levels, x_fine, how: dict) -> np.ndarray:
    """A radial-basis-function fit through every node (scipy's RBFInterpolator: ``kernel``,
    polynomial ``degree``, per-axis ``scale``), evaluated on the fine grid."""
    p = len(x_levels)
    scale = np.asarray(how.get("scale", np.ones(p)), float)
    nodes = np.stack(np.meshgrid(*x_levels, indexing="ij"), axis=-1).reshape(-1, p)
    at = np.stack(np.meshgrid(*x_fine, indexing="ij"), axis=-1).reshape(-1, p)
    rbf = RBFInterpolator(nodes * scale, vals.reshape(len(nodes), -1), kernel=how.get("kernel", "thin_plate_spline"),
                          degree=how.get("degree", 1), smoothing=how.get("smoothing", 0.0))
    return rbf(at * scale).reshape(tuple(len(f) for f in x_fine) + vals.shape[p:])


@functools.lru_cache(maxsize=64)
def _cell_layout(shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For a grid of ``shape``: its flat-index strides, the (2^p, p) 0/1 offsets of a cell's
    corners and those offsets as a mask (cached, not to be modified: the fit reads the same
    few grids thousands of times)."""
    p = len(shape)
    strides = np.cumprod((1,) + shape[::-1][:-1])[::-1]
    bits = np.array([[(c >> k) & 1 for k in range(p)] for c in range(1 << p)], dtype=int)
    return strides, bits, bits.astype(bool)[None]


def _multilinear(arr: np.ndarray, i: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Multilinear interpolation of arr (n₁ × … × n_p × m) at cells i (B, p), fractions t (B, p):
    one gather of all 2^p corners through flat indices (the fit calls it thousands of times
    on a handful of points, where per-corner numpy calls cost more than the arithmetic)."""
    B, p = i.shape
    strides, bits, mask = _cell_layout(arr.shape[:p])  # bits (C, p)
    flat = (i[:, None, :] + bits[None]) @ strides  # (B, C)
    w = np.where(mask, t[:, None, :], 1.0 - t[:, None, :]).prod(axis=2)  # (B, C)
    vals = arr.reshape(-1, arr.shape[-1])[flat]  # (B, C, m)
    return np.einsum("bc,bcm->bm", w, vals)


# -- leave one level out -------------------------------------------------------------------------
def leave_one_level_out(table: SurrogateTable, family: str, interpolation: dict | None = None) -> np.ndarray:
    """Relative errors (predicted − stored)/stored of every node on an interior level of any
    axis, predicted by the table's own interpolant built without that level (all groups,
    both jaws, every rung). A pessimistic error of the grid (one level sparser than it is),
    free of FEM: it ranks interpolation choices. ``interpolation`` overrides the family's."""
    fam = table.families[family]
    if interpolation is not None:
        fam = {**fam, "interpolation": interpolation}
    levels = [np.asarray(v, float) for v in fam["levels"]]
    errs = []
    for ax, lv in enumerate(levels):
        for i in range(1, len(lv) - 1):
            keep = [j for j in range(len(lv)) if j != i]
            reduced = {**fam, "levels": [list(v[keep]) if k == ax else list(v) for k, v in enumerate(levels)],
                       "groups": {g: {key: np.take(np.array(d[key], dtype=float if key != "extrapolated" else bool),
                                                   keep, axis=ax).tolist() for key in ("plus", "minus", "extrapolated")}
                                  for g, d in fam["groups"].items()}}
            at = np.array(list(itertools.product(*[range(len(v)) for v in levels])))
            at = at[at[:, ax] == i]
            theta = np.stack([levels[k][at[:, k]] for k in range(len(levels))], axis=1)
            for g, d in fam["groups"].items():
                for k, q in enumerate(table.ladder):
                    ev = GridEvaluator(reduced, g, table.ladder, float(q))
                    dp, dm, _ = ev(theta)
                    for pred, key in ((dp, "plus"), (dm, "minus")):
                        stored = np.array(d[key], dtype=float)[tuple(at.T)][:, k]
                        ok = np.isfinite(stored) & (stored > 0)
                        errs.append((pred[ok] - stored[ok]) / stored[ok])
    return np.concatenate(errs) if errs else np.zeros(0)


# -- the shipped tables ---------------------------------------------------------------------------
#: the tables shipped per gripper, one file per location kind: the centred pairs (issue 11),
#: the off-centre and the edge grasps (issue 20)
BUILTIN_FILES = {"center": "surrogate_{gripper}.json", "off": "surrogate_{gripper}_off.json",
                 "edge": "surrogate_{gripper}_edge.json"}


def builtin_table(gripper: str, groups=None) -> SurrogateTable:
    """The table shipped in the package for ``gripper`` (G20, G25): its files for the
    location kinds of ``groups`` (default: every kind; the centred file always), joined
    (``SurrogateTable.union``). Reading only the kinds asked for keeps a centred study from
    parsing the other files; a kind with no file is left out (the caller names the groups
    the table lacks)."""
    wanted = None if groups is None else {parse_group(g).kind for g in groups} | {"center"}
    return _builtin_union(gripper, tuple(k for k in BUILTIN_FILES if wanted is None or k in wanted))


@functools.lru_cache(maxsize=16)
def _builtin_union(gripper: str, kinds: tuple[str, ...]) -> SurrogateTable:
    return SurrogateTable.union(shipped_tables(gripper, kinds))


def shipped_tables(gripper: str, kinds=tuple(BUILTIN_FILES)) -> list[SurrogateTable]:
    """The files the package ships for ``gripper`` of the location kinds ``kinds``, each on
    its own; FileNotFoundError (with the build command) when there is none."""
    parts = [t for t in (shipped_table(gripper, k) for k in kinds) if t is not None]
    if not parts:
        name = BUILTIN_FILES["center"].format(gripper=gripper)
        raise FileNotFoundError(f"no built-in surrogate table for gripper {gripper}; build one with "
                                f"`python -m labcore surrogate build --gripper {gripper} --out {name}`")
    return parts


@functools.lru_cache(maxsize=16)
def shipped_table(gripper: str, kind: str) -> SurrogateTable | None:
    """One shipped file of ``gripper`` (``kind``: a key of ``BUILTIN_FILES``) on its own, or
    None when the package has none."""
    name = BUILTIN_FILES[kind].format(gripper=gripper)
    ref = resources.files("labcore").joinpath("data", "surrogate", name)
    if not ref.is_file():
        return None
    return SurrogateTable(json.loads(ref.read_text()), f"labcore/data/surrogate/{name}", hashes="require")

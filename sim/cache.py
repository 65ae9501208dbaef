"""Content-addressed on-disk cache of solved grasps.

A grasp is identified by everything that determines its result (``GraspJob``): the cavity
geometry (``labcore.geometry.cavity_to_dict``), the mesh settings, the material, the solver
settings, the gripper, the location group and the load — ``('squeeze', total squeeze in mm)``
or ``('force', jaw force in N)`` — plus ``CODE_VERSION`` and a digest of the FEM engine's
sources (``sim/mesh.py``, ``sim/fem.py``, ``sim/grasp.py``), so that a change to the engine
never serves stale numbers. The key is the SHA-256 of the canonical JSON of all that.

Layout under the cache folder (``$CAVITYLAB_CACHE`` or ``~/.cache/cavitylab/grasps``)::

    ab/abcdef…0123.json   small summary: forces, depths, iterations, elements, model, timings
    ab/abcdef…0123.npz    optional full fields: points, undeformed points, cells, surface,
                          per-element von Mises stress

Every file is written to a temporary file in the same folder and moved into place with
``os.replace`` (atomic on POSIX), the ``.npz`` before the ``.json``: a reader sees either a
complete entry or none, so concurrent processes can share one cache folder. An entry that
cannot be read (truncated, corrupt, wrong key) counts as a miss; it is recomputed and
overwritten.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from labcore.geometry import cavity_to_dict
from labcore.locations import as_gripper, as_group

from .fem import Material, SolverSettings
from .mesh import MeshSettings

#: bump when a change outside the engine sources alters cached numbers (e.g. the load protocol)
CODE_VERSION = "cavitylab-grasp-1"
ENGINE_SOURCES = ("mesh.py", "fem.py", "linsolve.py", "sealed_air.py", "grasp.py")
LOAD_KINDS = ("squeeze", "force")
FIELD_NAMES = ("points", "undeformed_points", "cells", "surface", "von_mises")
SUMMARY_KEYS = ("force_n", "depth_plus_mm", "depth_minus_mm", "squeeze_mm", "axis", "gripper", "group",
                "cavity", "model", "elements", "nodes", "newton_iterations", "cavity_volume_mm3",
                "gauge_pressure_mpa", "linear_solver")
ENV_VAR = "CAVITYLAB_CACHE"


def default_cache_dir() -> Path:
    env = os.environ.get(ENV_VAR)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "cavitylab" / "grasps"


@lru_cache(maxsize=1)
def engine_digest() -> str:
    """SHA-256 (hex, 16 chars) of the FEM engine's source files."""
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for name in ENGINE_SOURCES:
        p = here / name
        h.update(name.encode())
        h.update(p.read_bytes() if p.exists() else b"<missing>")
    return h.hexdigest()[:16]


def _canonical(obj):
    """JSON-ready canonical form: floats rounded to 12 significant digits, tuples as lists."""
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in sorted(obj.items())}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        if not math.isfinite(v):
            return repr(v)
        if v == 0.0:
            return 0.0  # -0.0 and 0.0 alike
        return float(f"{v:.12g}")
    return obj


def canonical_json(obj) -> str:
    return json.dumps(_canonical(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)


def _names(gripper, group) -> tuple[str, str]:
    return as_gripper(gripper).name, as_group(group).name  # canonical spelling


@dataclass(frozen=True)
class GraspJob:
    """One load case of one grasp: everything its result depends on."""

    cavity: object  # labcore.geometry.Cavity
    gripper: str
    group: str
    kind: str  # 'squeeze' | 'force'
    value: float  # total squeeze (mm) or jaw force (N)
    settings: object = None  # sim.mesh.MeshSettings (None: defaults)
    material: object = None  # sim.fem.Material
    solver: object = None  # sim.fem.SolverSettings
    max_squeeze_mm: float | None = None  # force loads: squeeze limit (extrapolated beyond)

    def __post_init__(self):
        if self.kind not in LOAD_KINDS:
            raise ValueError(f"load kind must be one of {LOAD_KINDS}, got {self.kind!r}")
        if not math.isfinite(float(self.value)):
            raise ValueError(f"load value must be finite, got {self.value!r}")
        g, q = _names(self.gripper, self.group)
        object.__setattr__(self, "gripper", g)
        object.__setattr__(self, "group", q)
        object.__setattr__(self, "value", float(self.value))
        if self.settings is None:
            object.__setattr__(self, "settings", MeshSettings())
        if self.material is None:
            object.__setattr__(self, "material", Material())
        if self.solver is None:
            object.__setattr__(self, "solver", SolverSettings())

    def key_payload(self) -> dict:
        return {
            "version": CODE_VERSION,
            "engine": engine_digest(),
            "cavity": cavity_to_dict(self.cavity),
            "mesh": self.settings.to_dict(),
            "material": self.material.to_dict(),
            "solver": self.solver.to_dict(),
            "gripper": self.gripper,
            "group": self.group,
            "load": ({"kind": self.kind, "value": self.value} if self.max_squeeze_mm is None else
                     {"kind": self.kind, "value": self.value, "max_squeeze_mm": float(self.max_squeeze_mm)}),
        }

    def key(self) -> str:
        return hashlib.sha256(canonical_json(self.key_payload()).encode()).hexdigest()

    def describe(self) -> str:
        unit = "mm" if self.kind == "squeeze" else "N"
        return f"{self.cavity} {self.gripper} {self.group} {self.kind}={self.value:g} {unit}"


@dataclass
class GraspRecord:
    """What the cache holds for one grasp: the summary numbers and, optionally, full fields.

    Attribute names follow ``sim.grasp.GraspResult``; ``fields`` (when loaded) maps
    ``points``, ``undeformed_points``, ``cells``, ``surface``, ``von_mises`` to arrays.
    """

    force_n: float
    depth_plus_mm: float
    depth_minus_mm: float
    squeeze_mm: float
    axis: int
    gripper: str
    group: str
    cavity: str
    model: str
    elements: int
    nodes: int
    newton_iterations: int
    cavity_volume_mm3: float = math.nan
    gauge_pressure_mpa: float = 0.0
    linear_solver: str = ""
    mesh_settings: dict = field(default_factory=dict)
    material: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    seconds: float = 0.0  # wall time of the solve that produced it (mesh + all loads so far)
    cached: bool = False  # True when read back from the cache
    key: str = ""
    extrapolated: bool = False  # force load past the squeeze limit: depths extrapolated
    note: str = ""
    fields: dict | None = None

    @classmethod
    def from_result(cls, res, seconds: float = 0.0, key: str = "", with_fields: bool = False) -> "GraspRecord":
        d = {k: getattr(res, k) for k in SUMMARY_KEYS}
        rec = cls(**d, mesh_settings=dict(res.mesh_settings), material=dict(res.material),
                  timings=dict(res.timings), seconds=float(seconds), key=key)
        rec.force_n, rec.depth_plus_mm, rec.depth_minus_mm, rec.squeeze_mm = (
            float(rec.force_n), float(rec.depth_plus_mm), float(rec.depth_minus_mm), float(rec.squeeze_mm))
        rec.elements, rec.nodes, rec.newton_iterations = int(rec.elements), int(rec.nodes), int(rec.newton_iterations)
        if with_fields:
            rec.fields = {k: np.asarray(getattr(res, k)) for k in FIELD_NAMES}
        return rec

    def summary(self) -> dict:
        out = {k: getattr(self, k) for k in SUMMARY_KEYS}
        out.update(mesh_settings=self.mesh_settings, material=self.material, timings=self.timings,
                   seconds=self.seconds, key=self.key, extrapolated=self.extrapolated, note=self.note)
        return out

    @property
    def depths(self) -> tuple[float, float]:
        return self.depth_plus_mm, self.depth_minus_mm


def _atomic_write(path: Path, write) -> None:
    """Write via ``write(fileobj)`` to a temp file beside ``path``, then os.replace it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


class GraspCache:
    """The on-disk cache. ``enabled=False`` makes every lookup a miss and every store a no-op
    (the ``--no-cache`` path)."""

    def __init__(self, root: str | os.PathLike | None = None, enabled: bool = True):
        self.root = Path(root).expanduser() if root is not None else default_cache_dir()
        self.enabled = bool(enabled)
        self.hits = 0
        self.misses = 0
        self.stores = 0
        self.corrupt = 0

    def __repr__(self) -> str:
        state = "" if self.enabled else ", disabled"
        return f"GraspCache({str(self.root)!r}{state})"

    def __getstate__(self):  # picklable for worker processes
        return {"root": str(self.root), "enabled": self.enabled}

    def __setstate__(self, s):
        self.__init__(s["root"], s["enabled"])

    def paths(self, key: str) -> tuple[Path, Path]:
        d = self.root / key[:2]
        return d / f"{key}.json", d / f"{key}.npz"

    # -- reading ------------------------------------------------------------------------
    def get(self, job: GraspJob, need_fields: bool = False) -> GraspRecord | None:
        """The cached record, or None (miss, disabled, unreadable, or fields needed but absent)."""
        if not self.enabled:
            return None
        key = job.key()
        jpath, npath = self.paths(key)
        try:
            raw = jpath.read_text()
        except OSError:  # absent (the usual miss) or unreadable
            self.misses += 1
            return None
        try:
            d = json.loads(raw)
            if d.get("key") != key:
                raise ValueError("key mismatch")
            s = d["summary"]
            rec = GraspRecord(**{k: s[k] for k in SUMMARY_KEYS}, mesh_settings=s.get("mesh_settings", {}),
                              material=s.get("material", {}), timings=s.get("timings", {}),
                              seconds=float(s.get("seconds", 0.0)), cached=True, key=key,
                              extrapolated=bool(s.get("extrapolated", False)), note=str(s.get("note", "")))
            if not all(math.isfinite(float(getattr(rec, k))) for k in ("force_n", "depth_plus_mm", "depth_minus_mm")):
                raise ValueError("non-finite numbers")
        except (ValueError, KeyError, TypeError):
            self.corrupt += 1
            self.misses += 1
            return None
        if need_fields:
            try:
                with np.load(npath, allow_pickle=False) as z:
                    rec.fields = {k: np.array(z[k]) for k in FIELD_NAMES}
            except (OSError, ValueError, KeyError, EOFError):
                # no fields stored (or a corrupt file): a miss for whoever needs them
                self.misses += 1
                return None
            except Exception:  # zipfile.BadZipFile and friends
                self.corrupt += 1
                self.misses += 1
                return None
        self.hits += 1
        return rec

    def has(self, job: GraspJob, need_fields: bool = False) -> bool:
        if not self.enabled:
            return False
        jpath, npath = self.paths(job.key())
        return jpath.exists() and (not need_fields or npath.exists())

    # -- writing ------------------------------------------------------------------------
    def put(self, job: GraspJob, rec: GraspRecord) -> None:
        """Store ``rec`` (with its fields when it carries them) under ``job``'s key."""
        if not self.enabled:
            return
        key = job.key()
        jpath, npath = self.paths(key)
        if rec.fields is not None:
            def write_npz(f):
                np.savez_compressed(f, **{k: np.asarray(rec.fields[k]) for k in FIELD_NAMES})

            _atomic_write(npath, write_npz)
        summary = rec.summary()
        summary["key"] = key
        payload = {"key": key, "job": job.key_payload(), "summary": summary, "has_fields": npath.exists()}
        text = json.dumps(_jsonable(payload), indent=1, allow_nan=True).encode()
        _atomic_write(jpath, lambda f: f.write(text))
        rec.key = key
        self.stores += 1

    def clear(self) -> int:
        """Delete every entry; returns how many files were removed."""
        n = 0
        if not self.root.exists():
            return 0
        for p in self.root.glob("*/*"):
            if p.suffix in (".json", ".npz", ".tmp"):
                try:
                    p.unlink()
                    n += 1
                except OSError:
                    pass
        return n

    def stats(self) -> dict:
        return {"root": str(self.root), "enabled": self.enabled, "hits": self.hits, "misses": self.misses,
                "stores": self.stores, "corrupt": self.corrupt}


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def as_cache(cache) -> GraspCache:
    """``True``/``None`` → the default cache, ``False`` → a disabled one, a path → a cache there."""
    if isinstance(cache, GraspCache):
        return cache
    if cache is None or cache is True:
        return GraspCache()
    if cache is False:
        return GraspCache(enabled=False)
    return GraspCache(cache)

"""Content-addressed on-disk cache of solved grasps.

A grasp is identified by everything that determines its result (``GraspJob``): the cavity
geometry (``labcore.core.geometry.cavity_to_dict``), the mesh settings, the material, the solver
settings, the gripper, the location group and the load — ``('squeeze', total squeeze in mm)``
or ``('force', jaw force in N)`` — plus ``CODE_VERSION`` and a digest of the sources of every
module that shapes a record (``RECORD_MODULES``: the mesher, the FEM body, the grasp, the
batch runner's extrapolation, the jaw centres of ``labcore.core.locations``, the cavity shapes of
``labcore.core.geometry``), so that a change to any of them never serves stale numbers. The key is
the SHA-256 of the canonical JSON of all that.

Layout under the cache folder (``$CAVITYLAB_CACHE`` or ``~/.cache/cavitylab/grasps``)::

    ab/abcdef…0123.json   small summary: forces, depths, iterations, elements, model, timings,
                          and a SHA-256 of the summary and of every stored array
    ab/abcdef…0123.npz    optional full fields: points, undeformed points, cells, surface,
                          per-element von Mises stress
    ab/abcdef…0123.lock   the claim of whoever is solving that grasp (flock)
    corrupt/              entries that failed their checks, moved aside (never deleted)

Every file is written to a temporary file in the same folder and moved into place with
``os.replace`` (atomic on POSIX), the ``.npz`` before the ``.json``: a reader sees either a
complete entry or none, so concurrent processes can share one cache folder. On read, an entry
must parse (UTF-8 JSON object), carry its key, match its checksums and hold values of the
right types and ranges (a force is a finite number ≥ 0, a count a whole number …); one that
does not is moved to ``corrupt/``, logged, and counts as a miss, so it is solved again.

A process about to solve a grasp first claims its key (``GraspCache.claim``, an exclusive
``flock`` on the ``.lock`` file); a second process wanting the same grasp waits for the claim,
then finds the entry. The lock dies with its process, so a killed solver blocks nobody.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import logging
import math
import os
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from labcore.core.geometry import cavity_to_dict
from labcore.core.locations import as_gripper, as_group

from .fem import Material, SolverSettings
from .mesh import MeshSettings

try:  # POSIX advisory locks; elsewhere the claim is a no-op (concurrent solvers then duplicate work)
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

log = logging.getLogger(__name__)

#: bump when a change outside ``RECORD_MODULES`` alters cached numbers or the entry format
CODE_VERSION = "cavitylab-grasp-2"
#: every module whose source shapes a cached record, by import name (a module that is renamed
#: or split is a one-line change here; tests/test_cache_integrity.py checks that every
#: labcore/sim module these import is listed or exempt); a package counts whole
RECORD_MODULES = ("sim.mesh", "sim.fem", "sim.linsolve", "sim.sealed_air", "sim.grasp", "sim.batch",
                  "labcore.core.locations", "labcore.core.geometry", "labcore.core.cavities")
#: imported by the record modules but shaping no number: storage, progress display, and the
#: cavity syntax and reference cubes (they name a cavity; its geometry is in the key already)
NOT_RECORD_MODULES = ("sim.cache", "labcore.commands.cli", "labcore.core.cavity_syntax", "labcore.core.reference")
LOAD_KINDS = ("squeeze", "force")
FIELD_NAMES = ("points", "undeformed_points", "cells", "surface", "von_mises")
SUMMARY_KEYS = ("force_n", "depth_plus_mm", "depth_minus_mm", "squeeze_mm", "axis", "gripper", "group",
                "cavity", "model", "elements", "nodes", "newton_iterations", "cavity_volume_mm3",
                "gauge_pressure_mpa", "linear_solver")
ENV_VAR = "CAVITYLAB_CACHE"


def default_cache_dir() -> Path:
    env = os.environ.get(ENV_VAR)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "cavitylab" / "grasps"


def module_source(name: str) -> bytes:
    """The source of module ``name``, found the way ``import`` finds it (without importing it
    beyond its parent package); for a package, every ``.py`` file under it, by relative path,
    so that a family added to a package of families changes the key too. ImportError when
    it does not exist."""
    spec = importlib.util.find_spec(name)
    if spec is None or not spec.origin or not os.path.isfile(spec.origin):
        raise ImportError(f"the cache key covers module {name!r}, which has no source file; update RECORD_MODULES")
    if not spec.submodule_search_locations:
        return Path(spec.origin).read_bytes()
    parts = []
    for folder in spec.submodule_search_locations:
        for path in sorted(Path(folder).rglob("*.py")):
            parts.append(f"{path.relative_to(folder)}\n".encode() + path.read_bytes())
    return b"\0".join(parts)


@lru_cache(maxsize=1)
def engine_digest() -> str:
    """SHA-256 (hex, 16 chars) of the sources of ``RECORD_MODULES``."""
    h = hashlib.sha256()
    for name in RECORD_MODULES:
        src = module_source(name)
        h.update(f"{name}:{len(src)}:".encode())
        h.update(src)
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

    cavity: object  # labcore.core.geometry.Cavity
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


class _Corrupt(ValueError):
    """A cache entry failed a check on read; the message says which."""


def _num(s: dict, name: str, lo: float, hi: float, nan_ok: bool = False) -> float:
    v = s.get(name)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _Corrupt(f"{name} is {v!r} ({type(v).__name__}), not a number")
    v = float(v)
    if not (lo <= v <= hi or (nan_ok and math.isnan(v))):
        raise _Corrupt(f"{name} = {v!r} lies outside [{lo:g}, {hi:g}]")
    return v


def _whole(s: dict, name: str, lo: int, hi: int) -> int:
    v = s.get(name)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise _Corrupt(f"{name} is {v!r}, not a whole number in [{lo}, {hi}]")
    return v


def _typed(s: dict, name: str, kind: type, default=None):
    v = s.get(name, default)
    if isinstance(v, bool) != (kind is bool) or not isinstance(v, kind):
        raise _Corrupt(f"{name} is {v!r} ({type(v).__name__}), not a {kind.__name__}")
    return v


#: a 50 mm silicone cube: forces of a few N, depths and squeezes below the side
_SIDE_MM = 50.0
_MAX_FORCE_N = 1000.0


def _record_from_summary(s: dict, job: "GraspJob", key: str) -> "GraspRecord":
    """The record an entry's summary describes, every value checked for type and range."""
    for name, want in (("gripper", job.gripper), ("group", job.group)):
        if s.get(name) != want:
            raise _Corrupt(f"{name} is {s.get(name)!r}, the job asks for {want!r}")
    return GraspRecord(
        force_n=_num(s, "force_n", 0.0, _MAX_FORCE_N),
        depth_plus_mm=_num(s, "depth_plus_mm", -_SIDE_MM, _SIDE_MM),
        depth_minus_mm=_num(s, "depth_minus_mm", -_SIDE_MM, _SIDE_MM),
        squeeze_mm=_num(s, "squeeze_mm", 0.0, _SIDE_MM),
        axis=_whole(s, "axis", 0, 2), gripper=job.gripper, group=job.group,
        cavity=_typed(s, "cavity", str), model=_typed(s, "model", str),
        elements=_whole(s, "elements", 1, 10**9), nodes=_whole(s, "nodes", 4, 10**9),
        newton_iterations=_whole(s, "newton_iterations", 0, 10**9),
        cavity_volume_mm3=_num(s, "cavity_volume_mm3", 0.0, _SIDE_MM**3, nan_ok=True),
        gauge_pressure_mpa=_num(s, "gauge_pressure_mpa", -1e3, 1e3),
        linear_solver=_typed(s, "linear_solver", str, ""),
        mesh_settings=_typed(s, "mesh_settings", dict, {}), material=_typed(s, "material", dict, {}),
        timings=_typed(s, "timings", dict, {}), seconds=_num({"seconds": s.get("seconds", 0.0)}, "seconds", 0.0, 1e9),
        cached=True, key=key, extrapolated=_typed(s, "extrapolated", bool, False), note=_typed(s, "note", str, ""))


def _array_digest(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}:{a.shape}:".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def _entry_digest(summary: dict, fields_sha: dict | None) -> str:
    """SHA-256 of the summary as stored (floats by repr: exact through a JSON round trip) and
    of the arrays' digests."""
    text = json.dumps({"summary": summary, "fields": fields_sha}, sort_keys=True, separators=(",", ":"),
                      allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _parse_entry(raw: bytes, key: str, job: "GraspJob") -> tuple["GraspRecord", dict | None]:
    """(record, array digests or None) from the bytes of a ``.json`` entry, or ``_Corrupt``."""
    try:
        d = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise _Corrupt(f"not UTF-8 ({exc.reason} at byte {exc.start})") from None
    except ValueError as exc:
        raise _Corrupt(f"not JSON ({exc})") from None
    if not isinstance(d, dict):
        kind = {list: "array", str: "string", bool: "boolean", type(None): "null"}.get(type(d), "number")
        raise _Corrupt(f"a JSON {kind}, not an object")
    if d.get("key") != key:
        raise _Corrupt("stored under another key")
    summary, fields_sha = d.get("summary"), d.get("fields_sha256")
    if not isinstance(summary, dict):
        raise _Corrupt("no summary object")
    if fields_sha is not None and not (isinstance(fields_sha, dict) and set(fields_sha) == set(FIELD_NAMES)
                                       and all(isinstance(v, str) for v in fields_sha.values())):
        raise _Corrupt("malformed array digests")
    if d.get("checksum") != _entry_digest(summary, fields_sha):
        raise _Corrupt("checksum mismatch: the summary is not what was stored")
    return _record_from_summary(summary, job, key), fields_sha


def _load_fields(npath: Path, fields_sha: dict) -> dict:
    try:
        with np.load(npath, allow_pickle=False) as z:
            arrays = {k: np.array(z[k]) for k in FIELD_NAMES}
    except Exception as exc:  # OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error …
        raise _Corrupt(f"unreadable fields ({type(exc).__name__}: {exc})") from None
    for k, a in arrays.items():
        if _array_digest(a) != fields_sha[k]:
            raise _Corrupt(f"checksum mismatch in the {k!r} array")
    return arrays


# -- claims ---------------------------------------------------------------------------------------
_held: dict[str, int] = {}  # lock files this process holds: a claim inside a claim does not wait on itself


class Claim:
    """An exclusive claim on one key (see ``GraspCache.acquire``); ``release()`` ends it."""

    def __init__(self, path: Path | None, fd: int | None):
        self.path, self.fd = path, fd

    def release(self) -> None:
        if self.path is None:
            return
        name = str(self.path)
        _held[name] -= 1
        if _held[name] == 0:
            del _held[name]
            os.close(self.fd)  # closing the descriptor drops the flock
        self.path = None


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
        self.waits = 0  # claims that had to wait for another process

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
        """The cached record, or None (miss, disabled, failed checks, or fields needed but
        absent). An entry that fails a check is moved to ``corrupt/`` and logged."""
        if not self.enabled:
            return None
        key = job.key()
        jpath, npath = self.paths(key)
        try:
            raw = jpath.read_bytes()
        except OSError as exc:  # absent (the usual miss) or unreadable
            if not isinstance(exc, FileNotFoundError):
                log.warning("grasp cache: cannot read %s (%s); solving %s again", jpath, exc, job.describe())
            self.misses += 1
            return None
        try:
            rec, fields_sha = _parse_entry(raw, key, job)
        except _Corrupt as exc:
            self._reject(job, (jpath, npath), str(exc))
            return None
        if need_fields:
            if fields_sha is None or not npath.exists():  # a summary-only entry: a miss for whoever needs fields
                self.misses += 1
                return None
            try:
                rec.fields = _load_fields(npath, fields_sha)
            except _Corrupt as exc:
                self._reject(job, (npath,), str(exc))
                return None
        self.hits += 1
        return rec

    def _reject(self, job: GraspJob, paths, reason: str) -> None:
        """Move a failed entry aside (kept for inspection until ``clear``), log it, count a miss."""
        self.corrupt += 1
        self.misses += 1
        dest = self.root / "corrupt"
        moved = []
        for p in paths:
            if not p.exists():
                continue
            try:
                dest.mkdir(parents=True, exist_ok=True)
                target = dest / f"{time.time_ns()}-{p.name}"
                os.replace(p, target)
                moved.append(target.name)
            except OSError:
                try:
                    p.unlink()
                except OSError:
                    pass
        log.warning("grasp cache: entry %s for %s is corrupt (%s); moved to %s (%s); solving it again",
                    job.key()[:16], job.describe(), reason, dest, ", ".join(moved) or "nothing left to move")

    def has(self, job: GraspJob, need_fields: bool = False) -> bool:
        if not self.enabled:
            return False
        jpath, npath = self.paths(job.key())
        return jpath.exists() and (not need_fields or npath.exists())

    # -- claims -------------------------------------------------------------------------
    def acquire(self, job: GraspJob, wait: bool = True, poll_s: float = 0.1) -> Claim | None:
        """Claim ``job``'s key before solving it: an exclusive ``flock`` on ``<key>.lock``.
        ``wait=False``: None when another process holds it. ``wait=True``: wait until the
        holder releases it (it has stored the entry, failed, or died: the lock dies with its
        process), then hold it. A disabled cache (or no ``fcntl``) claims nothing."""
        if not self.enabled or fcntl is None:
            return Claim(None, None)
        path = self.paths(job.key())[0].with_suffix(".lock")
        name = str(path)
        if name in _held:  # this process holds it already
            _held[name] += 1
            return Claim(path, None)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        waited = False
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if not wait:
                    os.close(fd)
                    return None
                if not waited:
                    waited = True
                    self.waits += 1
                    log.info("grasp cache: another process is solving %s; waiting for it", job.describe())
                time.sleep(poll_s)
        _held[name] = 1
        return Claim(path, fd)

    @contextmanager
    def claim(self, job: GraspJob):
        """``with cache.claim(job):`` look up again, solve on a miss, store — one solver per key."""
        c = self.acquire(job, wait=True)
        try:
            yield c
        finally:
            c.release()

    # -- writing ------------------------------------------------------------------------
    def put(self, job: GraspJob, rec: GraspRecord) -> None:
        """Store ``rec`` (with its fields when it carries them) under ``job``'s key. A record
        that would fail the read checks (a NaN force …) is not stored: logged instead."""
        if not self.enabled:
            return
        key = job.key()
        jpath, npath = self.paths(key)
        summary = _jsonable(rec.summary())
        summary["key"] = key
        try:
            _record_from_summary(summary, job, key)
        except _Corrupt as exc:
            log.warning("grasp cache: not storing %s: %s", job.describe(), exc)
            return
        fields_sha = None
        if rec.fields is not None:
            arrays = {k: np.ascontiguousarray(rec.fields[k]) for k in FIELD_NAMES}
            fields_sha = {k: _array_digest(a) for k, a in arrays.items()}
            _atomic_write(npath, lambda f: np.savez_compressed(f, **arrays))
        payload = {"key": key, "job": _jsonable(job.key_payload()), "summary": summary,
                   "has_fields": fields_sha is not None, "fields_sha256": fields_sha,
                   "checksum": _entry_digest(summary, fields_sha)}
        text = json.dumps(payload, indent=1, allow_nan=True).encode()
        _atomic_write(jpath, lambda f: f.write(text))
        rec.key = key
        self.stores += 1

    def clear(self) -> int:
        """Delete every entry (and the entries moved to ``corrupt/``); returns how many files
        were removed."""
        n = 0
        if not self.root.exists():
            return 0
        for p in self.root.glob("*/*"):
            if p.suffix in (".json", ".npz", ".tmp", ".lock"):
                try:
                    p.unlink()
                    n += 1
                except OSError:
                    pass
        return n

    def stats(self) -> dict:
        return {"root": str(self.root), "enabled": self.enabled, "hits": self.hits, "misses": self.misses,
                "stores": self.stores, "corrupt": self.corrupt, "waits": self.waits}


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

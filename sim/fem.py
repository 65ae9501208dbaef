"""Quasi-static large-deformation solve of the gripped cube.

Body: felupe's ``SolidBodyNearlyIncompressible`` on quadratic tetrahedra — the P2/P0/P0
three-field (Hu–Washizu, mean-dilatation) form, free of volumetric locking at ν = 0.49
(within 0.35 % at h = 3 mm in design/fem.md, where plain P2 tets were +4.8 % stiff).
Energy W = μ/2 (J^-2/3 I1 − 3) + K/2 (J̄ − 1)² with J̄ the cell-wise dilatation.

Modules: ``sim.linsolve`` (the sparse Cholesky backends and the METIS ordering),
``sim.sealed_air`` (the enclosed volume and the gas term); here the material, the solver
settings and the Newton loop with load stepping.

The Newton loop is our own (not ``felupe.newtonrhapson``) so that we control the linear
solver (CHOLMOD from the ``cvxopt`` wheel, else ``cholespy``, else SciPy SuperLU; with a
METIS ordering from ``pymetis`` when installed), factor reuse near convergence (chord
iterations), the load stepping (bisection on failure, a clear ``ConvergenceError`` at the
end) and the optional sealed-air term, which adds a rank-one update to the tangent
(solved with Sherman–Morrison).
"""

from __future__ import annotations

import importlib
import logging
import math
import threading
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from labcore.core.locations import E_DEFAULT, NU_DEFAULT

# the linear solvers and the sealed air live in their own modules; their names stay
# importable from here (bench/, tests and callers of the engine use them as sim.fem.*)
from . import linsolve
from .linsolve import (LINEAR_SOLVERS, NotPositiveDefinite, _available, _warn_once, choose_linear_solver,  # noqa: F401
                       factorize, nested_dissection)
from .sealed_air import SealedAir, enclosed_volume  # noqa: F401

log = logging.getLogger(__name__)

P_ATM = 0.101325  # MPa, absolute pressure of the air sealed at rest


#: what a solve imports on first use: SciPy's sparse matrices (0.16 s; sim.fem, .linsolve
#: and .sealed_air import them lazily, so the command's own path does not), felupe (0.35 s
#: more: scipy.interpolate, .special, .sparse.linalg), the CHOLMOD wheel and METIS
_SOLVER_MODULES = ("scipy.sparse", "felupe", "cvxopt.cholmod", "pymetis")
_preload_lock = threading.Lock()
_preload_thread = None


def preload_solver_modules() -> None:
    """Import the solve's modules in a background thread, once per process: called before
    meshing, whose gmsh calls run in C without the GIL, so the imports overlap the meshing
    on the second core (~0.5 s off a cold grasp through the CLI). A module that fails to
    import is left for the solve to import (and fail on) itself."""
    global _preload_thread
    with _preload_lock:
        if _preload_thread is not None:
            return
        _preload_thread = threading.Thread(target=_import_quietly, args=(_SOLVER_MODULES,),
                                           name="sim-preload", daemon=True)
        _preload_thread.start()


def __getattr__(name):
    if name == "LowerCSC":  # sim.linsolve's, made on first use (it subclasses SciPy's csc_matrix)
        return linsolve.LowerCSC
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _import_quietly(names) -> None:
    for name in names:
        try:
            importlib.import_module(name)
        except Exception as e:  # noqa: BLE001 - optional modules; the solve reports what it lacks
            log.debug("preloading %s: %s", name, e)


class ConvergenceError(RuntimeError):
    """The nonlinear solve did not converge; no result is returned for that load."""


class Unstable(ConvergenceError):
    """Newton failed where the tangent was indefinite: the load passes an instability
    (a thin wall buckling) that the solver could not get past."""


@dataclass(frozen=True)
class Material:
    """Compressible Neo-Hookean silicone; optional ideal gas sealed in the cavity."""

    E: float = E_DEFAULT  # MPa, Dragon Skin 10 (labcore.core.locations: the one definition)
    nu: float = NU_DEFAULT
    sealed_air: bool = False  # isothermal ideal gas p·V = p0·V0 in the cavity
    p0: float = P_ATM  # MPa absolute, pressure of the sealed air at rest

    def __post_init__(self):
        if not (self.E > 0 and -1 < self.nu < 0.5 and self.p0 > 0):
            raise ValueError(f"invalid material E={self.E}, nu={self.nu}, p0={self.p0}")

    @property
    def mu(self) -> float:
        return self.E / (2 * (1 + self.nu))

    @property
    def bulk(self) -> float:
        return self.E / (3 * (1 - 2 * self.nu))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Material":
        return cls(**d)


@dataclass(frozen=True)
class SolverSettings:
    """Newton and load-stepping controls."""

    # ‖free residual‖ / ‖reaction‖. At 1e-4 the jaw force is within ~5e-5 of the exact
    # discrete solution (uniaxial test); 1e-5 costs a cheap chord iteration or two more.
    rtol: float = 1e-5
    max_iter: int = 25  # (modified-)Newton iterations per load increment
    # keep the last factor once the residual is below chord_below and while each
    # iteration cuts it by at least chord_rate, for at most chord_max iterations
    # (chord_below=0: full Newton). A factorisation costs 10-15 chord iterations at
    # 50 k unknowns; with 0.1 / 0.5 the Anderson-accelerated chord gave up at a cut of
    # 0.53 on M_pyramid Y:center and refactored (3 factorisations instead of 2).
    chord_below: float = 0.5
    chord_rate: float = 0.7
    chord_max: int = 8
    # Anderson acceleration of the chord iterations (depth of the history; 0: plain chord)
    anderson: int = 5
    initial_increments: int = 1  # quadratic P2/P0/P0 converges in one step (fem.md)
    max_cuts: int = 8  # bisections of an increment before giving up
    shift: float = 1e-4  # first diagonal shift (relative) tried for an indefinite tangent
    max_shifted: int = 2  # shifted factorisations per Newton solve before it is called Unstable
    linear_solver: str = "auto"  # 'auto' | 'cvxopt' | 'cholespy' | 'scipy'
    ordering: str = "metis"  # 'metis' (pymetis, for cvxopt's CHOLMOD) | 'amd' (CHOLMOD's own)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SolverSettings":
        return cls(**d)


# --------------------------------------------------------------------------------------
# the nonlinear problem


@dataclass
class SolveStats:
    newton_iterations: int = 0
    increments: int = 0
    factorizations: int = 0
    shifted_factorizations: int = 0  # indefinite tangents (buckling) factored with a shift
    max_shift: float = 0.0
    cuts: int = 0
    assembly_s: float = 0.0
    linear_s: float = 0.0
    linear_solver: str = ""
    history: list = field(default_factory=list)  # (squeeze, iterations) per increment


class Problem:
    """A meshed sub-model with its prescribed jaw/mirror displacements.

    The prescribed values are ``squeeze · pattern``: the +A jaw moves by −s/2 along A, the
    −A jaw (when in the model) by +s/2; all other components of the jaw nodes stay 0 (full
    stick; ``stick=False`` frees them: frictionless jaws, for verification), and the normal
    component on mirror planes is 0.
    """

    def __init__(self, mesh, axis: int, material: Material, solver: SolverSettings,
                 stick: bool = True):
        import felupe as fem

        self.stick = stick
        self.mesh = mesh
        self.axis = axis
        self.material = material
        self.solver = solver
        fmesh = fem.Mesh(mesh.points, mesh.cells, "tetra10")
        self.region = fem.RegionQuadraticTetra(fmesh)
        self.field = fem.FieldContainer([fem.Field(self.region, dim=3)])
        umat = fem.NeoHooke(mu=material.mu)  # isochoric part only; K/2(J̄-1)² by the body
        self.solid = fem.SolidBodyNearlyIncompressible(umat, self.field, bulk=material.bulk)
        self.ndof = 3 * len(mesh.points)
        self._setup_dofs()
        self.air = None
        if material.sealed_air and len(mesh.cavity_faces):
            self.air = SealedAir(mesh.points, mesh.cavity_faces, material.p0, 2 ** len(mesh.sym_axes))
        self.squeeze = 0.0  # currently imposed total squeeze (mm)
        self.stats = SolveStats()
        self._r = None  # residual at the current state
        self._chol_cache = {}  # symbolic Cholesky analysis, reused across iterations
        self._perm = None  # fill-reducing ordering of the free dofs (False: none)
        self._perm_thread = None  # computing it in the background (see _start_ordering)
        self._factor = None  # (factor of K11, K10, rank-one gas term) of the last tangent
        self._split = None  # gather maps of the tangent's free blocks (see _split_maps)
        self._shifts_this_solve = 0  # indefinite tangents in the current Newton solve
        self._start_ordering()

    # -- boundary conditions ------------------------------------------------------
    def _setup_dofs(self):
        A = self.axis
        pattern = {}
        for i in self.mesh.sym_axes:
            on = np.flatnonzero(np.abs(self.mesh.points[:, i]) < 1e-5)
            pattern.update({3 * n + i: 0.0 for n in on})
        for sign, nodes in self.mesh.jaw_nodes.items():
            # stick: all components follow the jaw; frictionless: only the normal one
            for comp in range(3) if self.stick else (A,):
                v = -0.5 * sign if comp == A else 0.0
                pattern.update({3 * n + comp: v for n in nodes})
        self.dof0 = np.array(sorted(pattern), dtype=np.int64)
        self.pattern = np.array([pattern[d] for d in self.dof0])
        free = np.ones(self.ndof, bool)
        free[self.dof0] = False
        self.dof1 = np.flatnonzero(free)
        # reaction of the +A jaw, scaled to the whole jaw (cut by in-plane mirror planes)
        self._jaw_dofs = 3 * self.mesh.jaw_nodes[+1] + A
        self._jaw_mult = 2 ** sum(1 for i in self.mesh.sym_axes if i != A)

    def _start_ordering(self):
        """Compute the METIS ordering in a background thread, joined by the first
        ``_refactor``: it depends on the mesh only, and pymetis and NumPy release the GIL, so
        on the second core it overlaps felupe's first residual and tangent (≈0.25 s of the
        ≈0.8 s, whose sparsity pattern felupe builds on the first call). The result is the
        same ordering as computed inline."""
        if self.solver.ordering != "metis":
            return
        out = {}

        def run():
            try:
                out["perm"] = nested_dissection(self.mesh.cells, len(self.mesh.points), self.dof1)
            except BaseException as e:  # noqa: BLE001 - re-raised on the solving thread
                out["error"] = e

        self._perm_thread = (threading.Thread(target=run, name="sim-metis", daemon=True), out)
        self._perm_thread[0].start()

    def _ordering(self):
        """The fill-reducing ordering of the free dofs (None: CHOLMOD's own AMD)."""
        if self._perm is None and self._perm_thread is not None:
            thread, out = self._perm_thread
            thread.join()
            self._perm_thread = None
            if "error" in out:
                raise out["error"]
            self._perm = out["perm"]
            if self._perm is None:
                self._perm = False
                _warn_once("pymetis not installed: CHOLMOD's AMD ordering (≈2x slower)")
        return self._perm if self._perm is not False else None

    # -- state --------------------------------------------------------------------
    @property
    def u(self) -> np.ndarray:
        return self.field[0].values

    def _set_u(self, u_flat):
        self.field[0].values[:] = u_flat.reshape(-1, 3)

    def checkpoint(self):
        return (self.solid.checkpoint(), self.squeeze, self._r)

    def restore(self, cp):
        self._factor = None  # it may come from a diverged iterate
        self.solid.restore(cp[0])
        self.squeeze, self._r = cp[1], cp[2]

    # -- assembly -----------------------------------------------------------------
    def _residual(self):
        t = time.perf_counter()
        with np.errstate(invalid="ignore"):  # J ≤ 0 gives NaN, caught by the caller
            r = np.asarray(self.solid.assemble.vector(field=self.field).toarray()).ravel()
        if self.air is not None:
            r = r + self.air.assemble(self.u.ravel(), self.ndof, with_tangent=False)[0]
        self.stats.assembly_s += time.perf_counter() - t
        return r

    def _tangent(self):
        """Tangent after ``_residual`` at the same state: (K, rank-one part or None)."""
        t = time.perf_counter()
        K = self.solid.assemble.matrix().tocsr()
        rank1 = None
        if self.air is not None:
            _, Ka, rank1, _ = self.air.assemble(self.u.ravel(), self.ndof)
            K = K + Ka
        self.stats.assembly_s += time.perf_counter() - t
        return K, rank1

    # -- Newton -------------------------------------------------------------------
    def _partition(self, K):
        """(K11, K10): free-free and free-prescribed blocks of the tangent."""
        K1 = K[self.dof1]
        return K1[:, self.dof1], K1[:, self.dof0]

    def _split_maps(self, K):
        """Gather maps from the data of felupe's (fixed-pattern) tangent to the lower
        triangle of K11 (CSC, CHOLMOD's input) and to K10: one cheap gather per tangent
        instead of fancy indexing, ``tril`` and a COO rebuild (≈0.5 s at 45 k unknowns)."""
        import scipy.sparse as sp

        K = K.tocsr()
        key = (K.shape, K.nnz)
        m = self._split
        if m is not None and m["key"] == key and np.array_equal(m["indices"], K.indices) \
                and np.array_equal(m["indptr"], K.indptr):
            return m
        T = sp.csr_matrix((np.arange(1, K.nnz + 1, dtype=np.float64), K.indices, K.indptr), shape=K.shape)
        K11, K10 = self._partition(T)
        L = sp.tril(K11, format="csc")
        L.sort_indices()
        K10 = K10.tocsr()
        K10.sort_indices()
        m = dict(key=key, indices=K.indices.copy(), indptr=K.indptr.copy(),
                 L_src=L.data.astype(np.int64) - 1, L_indices=L.indices, L_indptr=L.indptr,
                 n11=K11.shape[0], K10_src=K10.data.astype(np.int64) - 1, K10_indices=K10.indices,
                 K10_indptr=K10.indptr, K10_shape=K10.shape)
        self._split = m
        return m

    def _split_fast(self, K):
        """(lower triangle of K11 as LowerCSC, K10 as CSR) of a felupe tangent."""
        import scipy.sparse as sp

        m = self._split_maps(K)
        n = m["n11"]
        L = linsolve.LowerCSC((K.data[m["L_src"]], m["L_indices"], m["L_indptr"]), shape=(n, n))
        K10 = sp.csr_matrix((K.data[m["K10_src"]], m["K10_indices"], m["K10_indptr"]), shape=m["K10_shape"])
        return L, K10

    def _refactor(self) -> None:
        """Assemble the tangent at the current state and factorise its free block. An
        indefinite tangent is factored shifted and counted; past ``max_shifted`` of them in
        one Newton solve, ``Unstable`` is raised."""
        import scipy.sparse as sp

        K, rank1 = self._tangent()
        t = time.perf_counter()
        if rank1 is None and self.air is None and isinstance(K, sp.csr_matrix) and K.has_canonical_format:
            K11, K10 = self._split_fast(K)
        else:
            K11, K10 = self._partition(K)
        perm = self._ordering()
        shifted = self._shifts_this_solve > 0  # indefinite before in this solve: skip the failing try
        if not shifted:
            try:
                f = factorize(K11, self.solver.linear_solver, self._chol_cache, perm, indefinite="raise")
            except NotPositiveDefinite:
                shifted = True
        if shifted:
            f = self._factor_shifted(K11, perm)
        self.stats.linear_solver = f.kind
        self.stats.factorizations += 1
        self._factor = (f, K10, rank1)
        self.stats.linear_s += time.perf_counter() - t
        if shifted:
            self._shifts_this_solve += 1
            if self._shifts_this_solve > self.solver.max_shifted:
                raise Unstable(f"tangent indefinite in {self._shifts_this_solve} factorisations on the way "
                               f"from {self.squeeze:.4g} mm (a buckling wall?)")

    def _factor_shifted(self, K11, perm):
        """Cholesky of K11 + σ·|diag(K11)| for an indefinite tangent, σ grown tenfold from
        ``SolverSettings.shift`` until it is positive definite.

        An indefinite tangent means the iterate is past a thin wall's buckling point or near
        a saddle of the energy. The shifted matrix is the Hessian of a convex local model
        (Levenberg–Marquardt on the energy): its step goes downhill, so Newton heads for a
        stable equilibrium rather than a saddle, and it keeps the fast supernodal Cholesky
        (measured on the 21 585-element quarter model of the 40 mm cube cavity: CHOLMOD's
        simplicial LDLᵀ took ~100 s per factor, SuperLU minutes and ~5 GB). Within one
        Newton solve, once a tangent was indefinite the later ones are shifted at once (the
        failing Cholesky costs as much as a factor); the next load step tries the plain one
        again. σ changes the path of the iterates, not the equilibrium they converge to."""
        import scipy.sparse as sp

        d = np.abs(K11.diagonal())  # |·|: a negative pivot must not be pushed further down
        d = np.maximum(d, 1e-12 * d.max())
        lower = getattr(K11, "is_lower_csc", False)
        if lower:  # sorted lower CSC: each column starts at its diagonal entry
            dpos = K11.indptr[:-1]
            if not np.array_equal(K11.indices[dpos], np.arange(K11.shape[0])):
                raise ConvergenceError("tangent has a structurally zero diagonal entry")
        sigma = self.solver.shift
        while sigma <= 1.0:
            if lower:
                data = K11.data.copy()
                data[dpos] += sigma * d
                A = linsolve.LowerCSC((data, K11.indices, K11.indptr), shape=K11.shape)
            else:
                A = K11 + sp.diags(sigma * d)
            try:
                f = factorize(A, self.solver.linear_solver, self._chol_cache, perm, indefinite="raise")
            except NotPositiveDefinite:
                sigma *= 10
                continue
            log.info("indefinite tangent at squeeze %.4g mm: shifted by %.0e·diag", self.squeeze, sigma)
            self.stats.shifted_factorizations += 1
            self.stats.max_shift = max(self.stats.max_shift, sigma)
            return f
        raise ConvergenceError("tangent not positive definite even shifted by 1·diag(K)")

    def _linear_step(self, r, du0):
        """Solve (K11 + c g1 g1ᵀ) du1 = −r1 − K10 du0 − c g1 (g0·du0) with the stored factor
        (Sherman–Morrison for the rank-one gas term)."""
        f, K10, rank1 = self._factor
        t = time.perf_counter()
        b = -r[self.dof1]
        if np.any(du0):
            b = b - K10 @ du0
        if rank1 is None:
            du1 = f.solve(b)
        else:
            c, g = rank1
            g1 = g[self.dof1]
            b = b - c * g1 * (g[self.dof0] @ du0)
            y = f.solve(np.column_stack([b, g1]))
            yb, yg = y[:, 0], y[:, 1]
            du1 = yb - yg * (c * (g1 @ yb) / (1.0 + c * (g1 @ yg)))
        self.stats.linear_s += time.perf_counter() - t
        return du1

    def _norms(self, r):
        r0 = np.linalg.norm(r[self.dof0])
        return np.linalg.norm(r[self.dof1]) / max(r0, 1e-12)

    def _newton(self, squeeze_target):
        """Newton from the current state to the prescribed squeeze. Returns iterations;
        raises ConvergenceError (state then undefined: the caller restores), ``Unstable``
        when it fails after an indefinite tangent or needs more than
        ``SolverSettings.max_shifted`` shifted factorisations.

        Factorising dominates the cost, so in Newton's quadratic range (residual below
        ``chord_below``) the last factor is kept (chord iterations) for as long as each
        iteration still cuts the residual by ``chord_rate``, at most ``chord_max``
        iterations (a stalling chord then costs a few cheap iterations, never the
        increment's ``max_iter``). The factor from the previous
        load also serves for the predictor of the next one (secant steps, increments).
        Far from the solution the tangent is rebuilt every iteration: a chord step with
        the rest-state tangent diverged on the 1.3 mm squeeze. The chord iterations are
        Anderson-accelerated (``SolverSettings.anderson``): plain chord steps stalled near
        1e-2 and forced a third factorisation on most reference cubes; with the
        acceleration each 1.3 mm grasp needs two (rest state and after the predictor;
        M_pyramid Y:center needed a third until ``chord_below``/``chord_rate`` went from
        0.1/0.5 to 0.5/0.7: its chord cut the residual by 0.53 once, then by 0.14).
        """
        self._shifts_this_solve = 0
        try:
            return self._newton_iterations(squeeze_target)
        except Unstable:
            raise
        except ConvergenceError as e:
            if self._shifts_this_solve:
                raise Unstable(f"{e} after {self._shifts_this_solve} indefinite tangent(s)") from e
            raise

    def _newton_iterations(self, squeeze_target):
        opts = self.solver
        u = self.u.ravel().copy()
        du0 = squeeze_target * self.pattern - u[self.dof0]
        r = self._r if self._r is not None else self._residual()
        if self._factor is None:
            self._refactor()
        fn_prev = math.inf
        hist = []  # Anderson history: (free dofs, chord step) since the last factorisation
        on_factor = 0  # iterations on the current factor
        for it in range(1, opts.max_iter + 1):
            g = self._linear_step(r, du0)
            if not np.all(np.isfinite(g)):
                raise ConvergenceError("linear solve returned non-finite values")
            du1 = g
            if opts.anderson > 0 and not np.any(du0):
                x = u[self.dof1].copy()
                if hist:
                    DX = np.column_stack([x - hx for hx, _ in hist])
                    DG = np.column_stack([g - hg for _, hg in hist])
                    gamma = np.linalg.lstsq(DG, g, rcond=None)[0]
                    du1 = g - (DX + DG) @ gamma
                hist.append((x, g))
                hist = hist[-opts.anderson:]
            u[self.dof1] += du1
            u[self.dof0] += du0
            du0 = np.zeros_like(du0)
            self._set_u(u)
            r = self._residual()
            if not np.all(np.isfinite(r)):
                raise ConvergenceError("non-finite residual (inverted elements?)")
            fn = self._norms(r)
            if fn < opts.rtol:
                self._r = r
                self.squeeze = squeeze_target
                return it
            if fn > 1e6:
                raise ConvergenceError(f"Newton diverging (relative residual {fn:.2e})")
            on_factor += 1
            keep = fn < opts.chord_below and fn < opts.chord_rate * fn_prev and on_factor < opts.chord_max
            if not keep:
                self._refactor()
                hist = []
                on_factor = 0
            fn_prev = fn
        raise ConvergenceError(f"no convergence in {opts.max_iter} iterations (relative residual {fn:.2e})")

    def solve(self, squeeze_target: float, bisect_unstable: bool = True) -> int:
        """Move the jaws from the current state to ``squeeze_target`` (mm, total), with
        automatic load stepping: an increment that fails is bisected, a success lets the
        next increment grow again. Returns the Newton iterations spent.

        ``bisect_unstable=False``: an increment that fails as ``Unstable`` is not bisected;
        ``Unstable`` is raised at once, the state left at the last converged squeeze (a
        force-controlled search then knows the stable range ends there)."""
        opts = self.solver
        start = self.squeeze
        total = squeeze_target - start
        if total == 0:
            return 0
        dt = 1.0 / max(1, opts.initial_increments)
        t, iters, cuts = 0.0, 0, 0
        while t < 1.0 - 1e-12:
            dt = min(dt, 1.0 - t)
            cp = self.checkpoint()
            target = start + (t + dt) * total
            try:
                n = self._newton(target)
            except (ConvergenceError, FloatingPointError, np.linalg.LinAlgError, RuntimeError) as e:
                self.restore(cp)
                cuts += 1
                self.stats.cuts += 1
                if isinstance(e, Unstable) and not bisect_unstable:
                    self.stats.newton_iterations += iters
                    raise Unstable(f"squeeze {target:.4g} mm: {e}; stable up to {self.squeeze:.4g} mm") from e
                if cuts > opts.max_cuts:
                    err = Unstable if isinstance(e, Unstable) else ConvergenceError
                    raise err(
                        f"squeeze {squeeze_target:.4g} mm did not converge: stuck at "
                        f"{self.squeeze:.4g} mm after {cuts - 1} bisections (last: {e})"
                    ) from e
                log.info("increment to %.4g mm failed (%s); bisecting", target, e)
                dt /= 2
                continue
            iters += n
            t += dt
            self.stats.increments += 1
            self.stats.history.append((target, n))
            if n <= 4:
                dt *= 2  # easy increment: try a longer one
        self.stats.newton_iterations += iters
        return iters

    # -- outputs ------------------------------------------------------------------
    def jaw_force(self) -> float:
        """Axial force (N) the body exerts on the +A jaw (positive in compression)."""
        r = self._r if self._r is not None else self._residual()
        return float(-r[self._jaw_dofs].sum() * self._jaw_mult)

    def mean_translation(self) -> float:
        """Volume-weighted mean displacement along the squeeze axis (mm). In a sub-model
        mirrored in A it is 0 by symmetry; mirror planes in the other axes keep u_A even."""
        if self.axis in self.mesh.sym_axes:
            return 0.0
        uq = self.field[0].interpolate()[self.axis]  # (q, cells)
        dV = self.region.dV
        return float((uq * dV).sum() / dV.sum())

    def von_mises(self) -> np.ndarray:
        """Per-element von Mises stress of the Cauchy stress (MPa), volume-averaged."""
        sig = self.solid.evaluate.cauchy_stress(self.field)  # (3, 3, q, cells)
        dV = self.region.dV
        s = (sig * dV).sum(axis=2) / dV.sum(axis=0)  # (3, 3, cells)
        dev = s - np.trace(s)[None, None] / 3 * np.eye(3)[:, :, None]
        return np.sqrt(1.5 * np.einsum("ijc,ijc->c", dev, dev))

    def cavity_state(self):
        """(deformed cavity volume of the whole cube mm³, gauge pressure MPa) or (nan, 0)."""
        if len(self.mesh.cavity_faces) == 0:
            return math.nan, 0.0
        m = 2 ** len(self.mesh.sym_axes)
        V = m * enclosed_volume(self.mesh.points + self.u, self.mesh.cavity_faces)[0]
        p = self.air.gauge(V) if self.air is not None else 0.0
        return float(V), float(p)

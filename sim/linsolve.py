"""Sparse linear solvers for the FEM tangent: CHOLMOD (cvxopt wheel, else cholespy), SciPy
SuperLU as the last resort, and a METIS nested-dissection ordering (pymetis).

The solver packages are imported where they are first used: each is optional (a fallback
with a log line), and importing cvxopt costs time the cache-hit path never needs. SciPy is
imported on first use too (``LowerCSC`` is made then): a cold grasp imports it in
``sim.fem.preload_solver_modules``'s thread while gmsh meshes, not on the command's path
(0.16 s).
"""

from __future__ import annotations

import functools
import logging

import numpy as np

log = logging.getLogger(__name__)

# linear solvers
#
# The tangent of a stable equilibrium is symmetric positive definite, so a sparse
# Cholesky is the fast path. Measured on this machine (P2 tets, 12 k / 44 k unknowns):
# CHOLMOD in the cvxopt wheel (supernodal, OpenBLAS) 0.17 s / 1.7 s, CHOLMOD in the
# cholespy wheel (simplicial) 0.59 s / 7.1 s, SciPy SuperLU 16.7 s / — (bench/fem_speed.py).

LINEAR_SOLVERS = ("cvxopt", "cholespy", "scipy")


def _available(kind: str) -> bool:
    try:
        if kind == "cvxopt":
            import cvxopt.cholmod  # noqa: F401
        elif kind == "cholespy":
            import cholespy  # noqa: F401
        return True
    except ImportError:
        return False


_WARNED = set()


def _warn_once(msg):
    if msg not in _WARNED:
        _WARNED.add(msg)
        log.warning(msg)


def choose_linear_solver(kind: str = "auto") -> str:
    """Resolve 'auto' to the fastest installed solver; refuse an unavailable explicit one."""
    if kind != "auto":
        if kind not in LINEAR_SOLVERS:
            raise ValueError(f"linear_solver must be 'auto' or one of {LINEAR_SOLVERS}, got {kind!r}")
        if not _available(kind):
            raise ImportError(f"linear_solver={kind!r} is not installed (pip install {kind})")
        return kind
    for k in LINEAR_SOLVERS:
        if _available(k):
            if k == "scipy":
                _warn_once("neither cvxopt nor cholespy installed: SciPy SuperLU fallback (~100x slower)")
            return k
    return "scipy"


class NotPositiveDefinite(ArithmeticError):
    pass


class _Factor:
    """A factorisation of a sparse symmetric matrix with ``.solve(b)`` (b: (n,) or (n, k)).

    ``cache`` (a dict owned by the caller) keeps CHOLMOD's symbolic analysis (the fill-
    reducing ordering) between Newton iterations, whose matrices share one pattern.
    """

    def __init__(self, A, kind: str, cache: dict | None = None, perm=None):
        self.n = A.shape[0]
        self.kind = kind
        if kind == "cvxopt":
            self._init_cvxopt(A, cache if cache is not None else {}, perm)
        elif kind == "cholespy":
            import cholespy

            coo = A.tocoo()
            try:
                self._f = cholespy.CholeskySolverD(
                    self.n, coo.row.astype(np.int32), coo.col.astype(np.int32),
                    coo.data.astype(np.float64), cholespy.MatrixType.COO,
                )
            except ValueError as e:  # "Matrix is not positive definite!"
                raise NotPositiveDefinite(str(e)) from e
        else:
            from scipy.sparse.linalg import splu

            self._f = splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A")

    def _init_cvxopt(self, A, cache, perm):
        import cvxopt
        import cvxopt.cholmod
        import scipy.sparse as sp

        # cvxopt's CHOLMOD reads the lower triangle; A may already be it (csc, sorted)
        L = A if getattr(A, "is_lower_csc", False) else sp.tril(A, format="csc")
        if not getattr(A, "is_lower_csc", False):
            L.sort_indices()
        key = (self.n, L.nnz)
        same = cache.get("key") == key and (
            cache.get("indices") is L.indices or np.array_equal(cache.get("indices"), L.indices))
        if same:
            M = cache["M"]
            M.V = cvxopt.matrix(L.data)  # same pattern: refresh the values in place
        else:
            M = cvxopt.spmatrix(
                cvxopt.matrix(L.data), cvxopt.matrix(L.indices.astype(np.int64)),
                cvxopt.matrix(np.repeat(np.arange(self.n), np.diff(L.indptr))), (self.n, self.n),
            )
            cvxopt.cholmod.options["supernodal"] = 2
            p = None if perm is None else cvxopt.matrix(perm.astype(np.int64).tolist())
            sym = cvxopt.cholmod.symbolic(M, p=p) if p is not None else cvxopt.cholmod.symbolic(M)
            cache.update(key=key, indices=L.indices, symbolic=sym, M=M)
        F = cache["symbolic"]
        try:
            cvxopt.cholmod.numeric(M, F)
        except ArithmeticError as e:
            # the symbolic analysis stays valid: the next numeric() on it (e.g. of the shifted
            # matrix) succeeds (tested: residual 5e-12 after a failed attempt)
            raise NotPositiveDefinite("CHOLMOD: matrix not positive definite") from e
        self._f = F

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.ascontiguousarray(b, dtype=np.float64)
        if self.kind == "cvxopt":
            import cvxopt
            import cvxopt.cholmod

            B = cvxopt.matrix(b.reshape(self.n, -1))
            cvxopt.cholmod.solve(self._f, B)
            return np.array(B).reshape(b.shape)
        if self.kind == "cholespy":
            x = np.zeros_like(b)
            self._f.solve(b, x)
            return x
        return self._f.solve(b)


def nested_dissection(cells, n_nodes, free_dofs):
    """METIS nested-dissection ordering of the free dofs, computed on the (3x smaller)
    node graph; None without pymetis. It halves CHOLMOD's factor time against its built-in
    AMD on these 3-D meshes (0.70 s vs 1.44 s CPU at 53 k unknowns, M_cube's octant)."""
    try:
        import pymetis
    except ImportError:
        return None
    import scipy.sparse as sp

    k = cells.shape[1]
    rows = np.repeat(cells, k, axis=1).ravel()
    cols = np.tile(cells, (1, k)).ravel()
    G = sp.csr_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n_nodes, n_nodes))
    G.setdiag(0)
    G.eliminate_zeros()
    # pymetis returns (perm, iperm): perm[k] is the node eliminated k-th. (Taking the pair as
    # one array made ``rank[order] = …`` write iperm's inverse, i.e. perm, as the rank: a
    # scrambled ordering that factored 2x slower than METIS, even slower than AMD.)
    perm, _ = pymetis.nested_dissection(pymetis.CSRAdjacency(G.indptr, G.indices))
    rank = np.empty(n_nodes, np.int64)
    rank[np.asarray(perm)] = np.arange(n_nodes)
    # free dofs sorted by their node's rank, components kept together
    return np.lexsort((free_dofs % 3, rank[free_dofs // 3]))


@functools.cache
def _lower_csc_class():
    import scipy.sparse as sp

    class LowerCSC(sp.csc_matrix):
        """The lower triangle (sorted CSC) of a symmetric matrix, passed as is to CHOLMOD."""

        is_lower_csc = True

        def full(self) -> sp.csr_matrix:
            L = sp.csc_matrix(self)
            return (L + sp.triu(L.T, k=1)).tocsr()

    LowerCSC.__module__ = __name__
    LowerCSC.__qualname__ = "LowerCSC"
    return LowerCSC


def __getattr__(name):
    if name == "LowerCSC":  # a scipy.sparse.csc_matrix subclass, made on first use
        return _lower_csc_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def factorize(A, kind: str = "auto", cache: dict | None = None, perm=None,
              indefinite: str = "lu") -> _Factor:
    """Sparse Cholesky of a symmetric positive definite ``A``.

    ``A`` may be a :class:`LowerCSC` (only the lower triangle, CHOLMOD's input). When ``A``
    is not positive definite: ``indefinite='lu'`` factors it with SciPy's SuperLU (correct
    but slow on 3-D meshes: minutes and ~5 GB at 40 k unknowns), ``'raise'`` raises
    :class:`NotPositiveDefinite` so that the caller can shift it (``Problem``)."""
    if indefinite not in ("lu", "raise"):
        raise ValueError(f"indefinite must be 'lu' or 'raise', got {indefinite!r}")
    kind = choose_linear_solver(kind)
    lower = getattr(A, "is_lower_csc", False)
    if kind != "scipy":
        try:
            return _Factor(A if kind == "cvxopt" or not lower else A.full(), kind, cache, perm)
        except NotPositiveDefinite:
            if indefinite == "raise":
                raise
            log.info("matrix not positive definite: SuperLU")
    return _Factor(A.full() if lower else A, "scipy")

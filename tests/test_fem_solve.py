"""Solver verification on coarse meshes (the fine-mesh figures are in bench/fem_verify.py)."""

import numpy as np
import pytest

from labcore.core.geometry import REFERENCE_CUBES, CubeCavity, NoCavity, Sphere
from labcore.core.locations import Gripper
from sim.analytic import uniaxial_force_linear, uniaxial_force_neo_hooke
from sim.fem import ConvergenceError, Material, SolverSettings, enclosed_volume
from sim.grasp import GraspModel, squeeze
from sim.mesh import MeshSettings, unfold

COARSE = MeshSettings().scaled(2.0)
PLATEN = Gripper("platen", 50.0)  # a "jaw" covering the whole face


def test_uniaxial_block_matches_closed_form():
    """Frictionless platens on the whole ±X faces of the homogeneous cube: uniaxial stress."""
    m = Material()
    gm = GraspModel(NoCavity(), PLATEN, "X:center", MeshSettings(h_bulk=8, h_jaw=8, h_jaw_edge=8), stick=False,
                    solver=SolverSettings(rtol=1e-10))
    small = gm.squeeze(0.1)  # ε = 0.2 %
    assert small.force_n == pytest.approx(uniaxial_force_linear(m, 2500.0, 0.1 / 50), rel=5e-3)
    assert small.force_n == pytest.approx(uniaxial_force_neo_hooke(m, 2500.0, 1 - 0.1 / 50), rel=1e-5)
    large = gm.squeeze(5.0)  # 10 %: the hyperelastic answer, not the linear one
    assert large.force_n == pytest.approx(uniaxial_force_neo_hooke(m, 2500.0, 0.9), rel=1e-5)
    assert large.depth_plus_mm == pytest.approx(2.5) and large.depth_minus_mm == pytest.approx(2.5)


def test_homogeneous_jaw_force_close_to_reference():
    """fem.md converged value 12.72 N at 1.3 mm per jaw (G20, X:center)."""
    r = squeeze(NoCavity(), "G20", "X:center", 2.6, settings=COARSE)
    assert r.force_n == pytest.approx(12.72, rel=0.02)
    assert r.model == "octant"
    assert r.depth_plus_mm == pytest.approx(1.3) and r.depth_minus_mm == pytest.approx(1.3)


def test_unfolded_full_model_equals_sub_model():
    """Same discretisation mirrored to the full cube: the mirror-plane BCs are exact."""
    tight = SolverSettings(rtol=1e-10)
    s = MeshSettings().scaled(3.0)
    cav = CubeCavity(10.0, 10.0)
    gm = GraspModel(cav, "G20", "X:center", s, solver=tight)
    sub = gm.squeeze(2.6)
    full = GraspModel(cav, "G20", "X:center", s, solver=tight,
                      mesh=unfold(gm.mesh, gm.jaws)).squeeze(2.6)
    assert full.model == "full" and sub.model == "octant"
    assert full.force_n == pytest.approx(sub.force_n, rel=1e-8)
    assert full.depth_plus_mm == pytest.approx(1.3, abs=1e-8)
    assert full.cavity_volume_mm3 == pytest.approx(sub.cavity_volume_mm3, rel=1e-8)
    assert np.sort(full.von_mises) == pytest.approx(np.sort(sub.von_mises), rel=1e-6, abs=1e-9)


def test_result_is_the_whole_cube():
    r = squeeze(Sphere(20.0), "G20", "X:center", 2.6, settings=COARSE)
    assert r.points.shape == r.undeformed_points.shape
    assert r.cells.shape[1] == 10 and r.tets.shape[1] == 4
    assert len(r.von_mises) == len(r.cells) == 8 * r.elements
    assert np.all(r.von_mises >= 0) and np.all(np.isfinite(r.von_mises))
    lo, hi = r.undeformed_points.min(0), r.undeformed_points.max(0)
    assert lo == pytest.approx([-25, -25, -25]) and hi == pytest.approx([25, 25, 25])
    # jaws moved the ±X faces inward by 1.3 mm at the face centres
    x = r.points[np.argmin(np.linalg.norm(r.undeformed_points - [25, 0, 0], axis=1))]
    assert x[0] == pytest.approx(25 - 1.3, abs=1e-9)
    assert r.surface.shape[1] == 3 and r.surface.max() < len(r.points)


def test_unsymmetric_cavity_splits_the_depths():
    """Pyramid with its apex toward +Y, squeezed along Y: the body shifts, depths differ."""
    cav = REFERENCE_CUBES["M_pyramid"].cavity
    r = squeeze(cav, "G20", "Y:center", 2.6, settings=COARSE)
    assert r.model == "quarter"
    assert r.depth_plus_mm + r.depth_minus_mm == pytest.approx(2.6)
    assert abs(r.depth_plus_mm - r.depth_minus_mm) > 0.05


def test_force_control_hits_the_target():
    gm = GraspModel(NoCavity(), "G25", "X:center", COARSE)
    r = gm.squeeze_to_force(7.5)
    assert r.force_n == pytest.approx(7.5, rel=1e-3)
    assert 0.5 < r.depth_plus_mm < 0.7  # fem.md: 0.577 mm converged
    # the same model reused at a different load restarts from the last state
    r2 = gm.squeeze_to_force(3.0)
    assert r2.force_n == pytest.approx(3.0, rel=1e-3) and r2.squeeze_mm < r.squeeze_mm


def test_large_squeeze_of_thin_walled_cube_converges():
    """6 mm per jaw on the 5 mm-walled cube cavity (fem.md: 3.35 N at h = 2)."""
    r = squeeze(CubeCavity(20.0, 20.0), "G20", "X:center", 12.0, settings=COARSE)
    assert 2.8 < r.force_n < 3.8


def test_impossible_load_raises_a_clear_error():
    # 90 % compression of the solid cube: Newton fails, bisection gives up, no number
    with pytest.raises(ConvergenceError, match="did not converge"):
        squeeze(NoCavity(), "G20", "X:center", 45.0, settings=MeshSettings().scaled(3.0),
                solver=SolverSettings(max_cuts=2, max_iter=6))
    # the walls of the hollow cube would pass through each other: refused, not returned
    with pytest.raises(ConvergenceError, match="interpenetrate"):
        squeeze(CubeCavity(20.0, 20.0), "G20", "X:center", 44.0, settings=MeshSettings().scaled(3.0))
    with pytest.raises(ValueError, match="squeeze"):
        squeeze(NoCavity(), "G20", "X:center", -1.0, settings=COARSE)


def test_volume_derivatives_match_finite_differences():
    rng = np.random.default_rng(0)
    gm = GraspModel(Sphere(12.0), "G20", "X:center", COARSE)
    faces = gm.mesh.cavity_faces[:40]
    x = gm.mesh.points + rng.normal(scale=0.3, size=gm.mesh.points.shape)
    V, g, H = enclosed_volume(x, faces, hessian=True)
    k, a, i = 3, 4, 1  # one face, one node, one component
    node = faces[k, a]
    eps = 1e-6
    xp, xm = x.copy(), x.copy()
    xp[node, i] += eps
    xm[node, i] -= eps
    Vp, gp, _ = enclosed_volume(xp, faces)
    Vm, gm_, _ = enclosed_volume(xm, faces)
    # global gradient of the node = sum over the faces it belongs to
    gsum = sum(g[f, b, i] for f in range(len(faces)) for b in range(6) if faces[f, b] == node)
    assert gsum == pytest.approx((Vp - Vm) / (2 * eps), rel=1e-6)
    dg = (gp[k] - gm_[k]) / (2 * eps)  # derivative of face k's gradient blocks
    assert H[k, :, :, a, i] == pytest.approx(dg, rel=1e-5, abs=1e-8)
    Hk = H[k].reshape(18, 18)
    assert Hk == pytest.approx(Hk.T, abs=1e-10)


def test_sealed_air_stiffens_the_hollow_cube():
    cav = CubeCavity(20.0, 20.0)
    free = squeeze(cav, "G20", "X:center", 2.6, settings=COARSE)
    sealed = squeeze(cav, "G20", "X:center", 2.6, settings=COARSE, material=Material(sealed_air=True))
    assert sealed.force_n > free.force_n
    assert sealed.gauge_pressure_mpa > 0
    V0 = cav.volume()
    assert sealed.gauge_pressure_mpa == pytest.approx(0.101325 * (V0 / sealed.cavity_volume_mm3 - 1), rel=1e-9)
    assert sealed.cavity_volume_mm3 < V0
    assert free.cavity_volume_mm3 < sealed.cavity_volume_mm3  # the air resists compression


def test_material_and_solver_settings_roundtrip():
    m = Material(E=0.3, nu=0.45, sealed_air=True)
    assert Material.from_dict(m.to_dict()) == m and hash(m) == hash(Material.from_dict(m.to_dict()))
    assert m.mu == pytest.approx(0.3 / 2.9) and m.bulk == pytest.approx(0.3 / 0.3)
    assert SolverSettings.from_dict(SolverSettings().to_dict()) == SolverSettings()
    with pytest.raises(ValueError):
        Material(nu=0.5)


def test_indefinite_tangent_is_shifted_not_lu_factored():
    """A tangent with a negative pivot: the Cholesky refuses it, the Problem factors
    K + σ|diag K| with the smallest σ (×10 steps) that makes it definite."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import eigsh

    from sim.fem import LowerCSC, NotPositiveDefinite, factorize

    gm = GraspModel(NoCavity(), "G20", "X:center", MeshSettings().scaled(3.0))
    p = gm.problem
    p._residual()
    K, _ = p._tangent()
    L, _ = p._split_fast(K)
    # the smallest eigenvalue by shift-invert Lanczos (a dense eigvalsh of this 2751² matrix
    # took 40 s); the tangent is definite, so the eigenvalue nearest 0 is the smallest
    lam = float(eigsh(L.full().tocsc(), k=1, sigma=0.0, which="LM", return_eigenvectors=False)[0])
    assert lam > 0
    data = L.data.copy()
    data[L.indptr[:-1]] -= 1.5 * lam  # K − 1.5 λ_min I: one negative eigenvalue, as past a buckle
    A = LowerCSC((data, L.indices, L.indptr), shape=L.shape)
    with pytest.raises(NotPositiveDefinite):
        factorize(A, "cvxopt", {}, indefinite="raise")
    f = p._factor_shifted(A, None)
    assert p.stats.shifted_factorizations == 1
    sigma = p.stats.max_shift
    assert 0 < sigma <= 1.0
    full = A.full()
    shifted = full + sp.diags(sigma * np.abs(full.diagonal()))
    b = np.linspace(-1.0, 1.0, A.shape[0])
    x = f.solve(b)
    assert np.linalg.norm(shifted @ x - b) <= 1e-8 * np.linalg.norm(b)
    x_lu = factorize(A, "cvxopt", {}).solve(b)  # the default: SuperLU solves A itself
    assert np.linalg.norm(full @ x_lu - b) <= 1e-8 * np.linalg.norm(b)


def test_metis_ordering_eliminates_nodes_in_metis_order():
    """``nested_dissection`` orders the free dofs node by node in METIS's elimination order
    (pymetis returns (perm, iperm); reading the pair as one array once scrambled the order
    and doubled CHOLMOD's factor time)."""
    pymetis = pytest.importorskip("pymetis")
    import scipy.sparse as sp

    from sim.linsolve import nested_dissection

    gm = GraspModel(NoCavity(), "G20", "X:center", MeshSettings().scaled(3.0))
    cells, n = gm.mesh.cells, len(gm.mesh.points)
    free = gm.problem.dof1
    order = nested_dissection(cells, n, free)
    assert sorted(order) == list(range(len(free)))
    nodes = free[order] // 3
    first = np.r_[True, nodes[1:] != nodes[:-1]]
    assert len(np.unique(nodes)) == first.sum()  # each node's free dofs are consecutive
    k = cells.shape[1]
    G = sp.csr_matrix((np.ones(cells.size * k, np.int8), (np.repeat(cells, k, axis=1).ravel(),
                                                          np.tile(cells, (1, k)).ravel())), shape=(n, n))
    G.setdiag(0)
    G.eliminate_zeros()
    perm, _ = pymetis.nested_dissection(pymetis.CSRAdjacency(G.indptr, G.indices))
    has_free = np.zeros(n, bool)
    has_free[free // 3] = True
    expected = [v for v in perm if has_free[v]]
    assert nodes[first].tolist() == expected

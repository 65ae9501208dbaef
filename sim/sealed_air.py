"""Sealed air in the cavity (``Material.sealed_air``): the enclosed volume of the cavity's
quadratic surface and its exact derivatives, and the isothermal gas p·V = p0·V0 as an
energy with a rank-one tangent."""

from __future__ import annotations

import numpy as np

# 6-point degree-4 Dunavant rule on the reference triangle (weights sum to 1/2): the
# integrand x·(x_ξ × x_η) of a quadratic triangle is of degree 4, so the volume is exact.
_A1, _B1, _W1 = 0.445948490915965, 0.108103018168070, 0.223381589678011
_A2, _B2, _W2 = 0.091576213509771, 0.816847572980459, 0.109951743655322
_TRI_QP = np.array(
    [(_A1, _A1), (_B1, _A1), (_A1, _B1), (_A2, _A2), (_B2, _A2), (_A2, _B2)]
)
_TRI_QW = 0.5 * np.array([_W1] * 3 + [_W2] * 3)


def _tri6_shape(xi, eta):
    """Shape functions and derivatives of the 6-node triangle [a, b, c, ab, bc, ca]."""
    l1, l2, l3 = 1 - xi - eta, xi, eta
    N = np.array([l1 * (2 * l1 - 1), l2 * (2 * l2 - 1), l3 * (2 * l3 - 1), 4 * l1 * l2, 4 * l2 * l3, 4 * l3 * l1])
    dxi = np.array([-(4 * l1 - 1), 4 * l2 - 1, 0.0, 4 * (l1 - l2), 4 * l3, -4 * l3])
    deta = np.array([-(4 * l1 - 1), 0.0, 4 * l3 - 1, -4 * l2, 4 * l2, 4 * (l1 - l3)])
    return N, dxi, deta


_TRI_N = np.array([_tri6_shape(*q) for q in _TRI_QP])  # (q, 3 [N, dξ, dη], 6)


def _skew(v):
    """[v]× for v of shape (..., 3) -> (..., 3, 3)."""
    z = np.zeros_like(v[..., 0])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def enclosed_volume(x, faces, hessian=False):
    """Volume enclosed by quadratic triangles ``faces`` (k, 6) at nodal positions ``x``.

    The faces are oriented with normals pointing out of the solid, i.e. into the cavity,
    so V = −1/3 ∮ x·n da. Faces lying on mirror planes through the origin are not needed:
    there x·n = 0. Returns V, dV/dx as (k, 6, 3) per-face blocks, and optionally the
    exact Hessian as (k, 6, 3, 6, 3) blocks (symmetric: the Hessian of a scalar).
    """
    X = x[faces]  # (k, 6, 3)
    N, Nx, Ne = _TRI_N[:, 0], _TRI_N[:, 1], _TRI_N[:, 2]  # (q, 6)
    xq = np.einsum("qa,kai->kqi", N, X)
    xxi = np.einsum("qa,kai->kqi", Nx, X)
    xeta = np.einsum("qa,kai->kqi", Ne, X)
    c = np.cross(xxi, xeta)
    s = -1.0 / 3.0
    w = _TRI_QW
    V = s * np.einsum("q,kqi,kqi->", w, xq, c)
    g = s * (
        np.einsum("q,qa,kqi->kai", w, N, c)
        + np.einsum("q,qa,kqi->kai", w, Nx, np.cross(xeta, xq))
        + np.einsum("q,qa,kqi->kai", w, Ne, np.cross(xq, xxi))
    )
    if not hessian:
        return V, g, None
    Sx, Sxi, Seta = _skew(xq), _skew(xxi), _skew(xeta)  # (k, q, 3, 3)
    H = s * (
        np.einsum("q,qa,qb,kqij->kaibj", w, N, Ne, Sxi)
        - np.einsum("q,qa,qb,kqij->kaibj", w, N, Nx, Seta)
        - np.einsum("q,qa,qb,kqij->kaibj", w, Nx, Ne, Sx)
        + np.einsum("q,qa,qb,kqij->kaibj", w, Nx, N, Seta)
        - np.einsum("q,qa,qb,kqij->kaibj", w, Ne, N, Sxi)
        + np.einsum("q,qa,qb,kqij->kaibj", w, Ne, Nx, Sx)
    )
    return V, g, H


class SealedAir:
    """Isothermal ideal gas in the cavity: gauge pressure p − p0 = p0 (V0/V − 1).

    It is conservative, with potential Π_gas(V) = p0 V0 ln(V0/V) + p0 (V − V0), so it
    enters Newton as an exact residual −p_g ∂V/∂x (the follower pressure on the deformed
    cavity walls) and tangent Π'' ∂V ⊗ ∂V + Π' ∂²V (rank one + follower-load stiffness).
    In a sub-model with k mirror planes the whole cavity holds m = 2^k times the sub-model's
    volume, and the sub-model carries 1/m of the gas energy.
    """

    def __init__(self, points, faces, p0, multiplicity):
        self.X = points
        self.faces = faces
        self.p0 = p0
        self.m = multiplicity
        self.V0 = self.m * enclosed_volume(points, faces)[0]
        if not self.V0 > 0:
            raise ValueError(f"sealed air: cavity volume {self.V0} ≤ 0 (orientation?)")
        self.dofs = (3 * faces[:, :, None] + np.arange(3)).reshape(len(faces), -1)  # (k, 18)

    def volume(self, u) -> float:
        return self.m * enclosed_volume(self.X + u, self.faces)[0]

    def gauge(self, V) -> float:
        return self.p0 * (self.V0 / V - 1.0)

    def assemble(self, u, ndof, with_tangent=True):
        """Residual vector, sparse tangent (without the rank-one part) and its rank-one
        part as (c, g): K_total = K + c g gᵀ."""
        V_sub, g, H = enclosed_volume(self.X + u.reshape(-1, 3), self.faces, hessian=with_tangent)
        V = self.m * V_sub
        dpi = -self.gauge(V)  # Π'(V)
        gvec = np.bincount(self.dofs.ravel(), g.reshape(-1), minlength=ndof)
        r = dpi * gvec
        if not with_tangent:
            return r, None, None, V
        import scipy.sparse as sp  # lazy: see sim.linsolve

        k = len(self.faces)
        rows = np.repeat(self.dofs, 18, axis=1).ravel()
        cols = np.tile(self.dofs, (1, 18)).ravel()
        K = sp.csr_matrix((dpi * H.reshape(k, -1).ravel(), (rows, cols)), shape=(ndof, ndof))
        c = self.m * self.p0 * self.V0 / V**2  # Π''(V) · m (V = m V_sub)
        return r, K, (c, gvec), V

"""Cavity geometry: the families of method.md §2, the reference cubes, meshes and CSG.

All lengths are mm. The silicone cube has side ``SIDE`` and is centred at the origin.
Internally every family is parameterised by half-lengths (θ); reports and the cavity
syntax use full lengths (``labcore.core.cavity_syntax``). Each family is one class in
``labcore.core.cavities``; this module gathers them with the operations on whole cavities
(the cube minus a cavity, intersection, IoU, surface distance).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # both load on first use: trimesh alone costs ~1 s to import
    import trimesh

from .cavities import (AXES, FAMILIES, HALF_SIDE, MIN_HALF, PYRAMID_ORIENTATIONS, SIDE, W_MIN, Cavity,
                       CavitySyntaxError, CubeCavity, Cuboid, Ellipsoid, NoCavity, Pyramid, Sphere, finite_float,
                       other_axes, point_triangle_distance)
from .cavity_syntax import cavity_from_dict, cavity_to_dict, format_cavity, parse_cavity
from .reference import REFERENCE_CUBES, ReferenceCube

__all__ = [
    "AXES", "FAMILIES", "HALF_SIDE", "MIN_HALF", "PYRAMID_ORIENTATIONS", "REFERENCE_CUBES", "SIDE", "W_MIN", "Cavity",
    "CavitySyntaxError", "CubeCavity", "Cuboid", "Ellipsoid", "NoCavity", "Pyramid", "ReferenceCube", "Sphere",
    "cavity_from_dict", "cavity_to_dict", "finite_float", "format_cavity", "intersection_volume", "iou",
    "other_axes", "parse_cavity", "point_triangle_distance", "solid_mesh", "surface_distance",
]


# -- meshes and set operations ----------------------------------------------------------
def _to_manifold(mesh: trimesh.Trimesh):
    import manifold3d

    m = manifold3d.Manifold(
        manifold3d.Mesh(
            vert_properties=np.ascontiguousarray(mesh.vertices, dtype=np.float32),
            tri_verts=np.ascontiguousarray(mesh.faces, dtype=np.uint32),
        )
    )
    if m.status() != manifold3d.Error.NoError:
        raise ValueError(f"mesh is not a closed manifold: {m.status()}")
    return m


def _from_manifold(m) -> trimesh.Trimesh:
    import trimesh

    out = m.to_mesh()
    return trimesh.Trimesh(np.asarray(out.vert_properties)[:, :3], np.asarray(out.tri_verts), process=True)


def solid_mesh(cavity: Cavity) -> trimesh.Trimesh:
    """The silicone cube minus the cavity (CSG with manifold3d), a watertight mesh."""
    import manifold3d

    cube = manifold3d.Manifold.cube([SIDE] * 3, center=True)
    if isinstance(cavity, NoCavity):
        return _from_manifold(cube)
    return _from_manifold(cube - _to_manifold(cavity.surface_mesh()))


def intersection_volume(a: Cavity, b: Cavity) -> float:
    if isinstance(a, NoCavity) or isinstance(b, NoCavity):
        return 0.0
    return float((_to_manifold(a.surface_mesh()) ^ _to_manifold(b.surface_mesh())).volume())


def iou(a: Cavity, b: Cavity) -> float:
    """Volumetric intersection over union of two cavities (1 for two empty cavities)."""
    if isinstance(a, NoCavity) and isinstance(b, NoCavity):
        return 1.0
    # Use mesh volumes throughout so that IoU(a, a) is exactly 1 for faceted spheres too.
    va = 0.0 if isinstance(a, NoCavity) else a.surface_mesh().volume
    vb = 0.0 if isinstance(b, NoCavity) else b.surface_mesh().volume
    inter = intersection_volume(a, b)
    return float(inter / (va + vb - inter))


def surface_distance(a: Cavity, b: Cavity, samples: int = 4000, seed: int = 0) -> float:
    """Symmetric mean surface distance (mm) between two cavity surfaces.

    Points sampled on one surface are measured with the other cavity's exact signed distance
    function, which avoids a spatial index over the other mesh.
    """
    if isinstance(a, NoCavity) or isinstance(b, NoCavity):
        return 0.0 if type(a) is type(b) else math.inf
    import trimesh

    pa, _ = trimesh.sample.sample_surface(a.surface_mesh(), samples, seed=seed)
    pb, _ = trimesh.sample.sample_surface(b.surface_mesh(), samples, seed=seed + 1)
    return float(0.5 * (np.abs(b.sdf(pa)).mean() + np.abs(a.sdf(pb)).mean()))

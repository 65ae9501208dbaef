"""The reference cubes of method.md §2: their cavities and weighed masses."""

from __future__ import annotations

from dataclasses import dataclass

from .cavities import Cavity, CubeCavity, Cuboid, Ellipsoid, NoCavity, Pyramid, Sphere


@dataclass(frozen=True)
class ReferenceCube:
    name: str
    cavity: Cavity
    mass_g: float


REFERENCE_CUBES: dict[str, ReferenceCube] = {
    r.name: r
    for r in (
        ReferenceCube("M_full", NoCavity(), 130.0),
        ReferenceCube("M_sphere", Sphere(20.0), 100.0),
        ReferenceCube("M_cuboid", Cuboid(20.0, 15.0, 20.0), 82.0),
        ReferenceCube("M_cube", CubeCavity(20.0, 20.0), 65.0),
        ReferenceCube("M_pyramid", Pyramid(c=-20.0, b1=20.0, b2=20.0, h=40.0, axis=1, sign=1), 111.0),
    )
}

#: Stage 1's hypothesis for the ellipsoid family, ``ellipsoid:x=40,y=30,z=36`` (no reference
#: cube holds an ellipsoid; these are the axes of the cuboid's box with a 36 mm height).
ELLIPSOID_HYPOTHESIS = Ellipsoid(20.0, 15.0, 18.0)

"""The cavity families, one module each (``base`` says what a family holds), and their
registry ``FAMILIES`` (family name → class, in the order reports list them).

A new family is a new module here with its ``Cavity`` subclass, one line in ``FAMILIES``, the
OCC solid in ``sim.mesh`` (``_OCC_SOLIDS``), and its tests."""

from __future__ import annotations

from .base import (AXES, HALF_SIDE, MIN_HALF, SIDE, W_MIN, BatchedDistance, Cavity, CavitySyntaxError, finite_float,
                   other_axes)
from .box import CubeCavity, Cuboid
from .ellipsoid import Ellipsoid
from .none import NoCavity
from .pyramid import PYRAMID_ORIENTATIONS, Pyramid, point_triangle_distance
from .sphere import Sphere

FAMILIES: dict[str, type[Cavity]] = {
    cls.family: cls for cls in (NoCavity, Sphere, CubeCavity, Cuboid, Pyramid, Ellipsoid)
}
#: The families of the paper: what stages 1 and 2 consider unless told otherwise.
PAPER_FAMILIES: tuple[str, ...] = ("none", "sphere", "cube", "cuboid", "pyramid")

__all__ = [
    "AXES", "FAMILIES", "PAPER_FAMILIES", "HALF_SIDE", "MIN_HALF", "PYRAMID_ORIENTATIONS", "SIDE", "W_MIN", "BatchedDistance", "Cavity",
    "CavitySyntaxError", "CubeCavity", "Cuboid", "Ellipsoid", "NoCavity", "Pyramid", "Sphere", "finite_float",
    "other_axes", "point_triangle_distance",
]

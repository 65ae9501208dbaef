"""Grippers and the 54 candidate indentation locations in 27 groups (method.md §1).

A location group is (squeeze axis, type, in-plane direction): both jaws of one grasp share
it. A single location adds the face sign. Names: group ``X:center``, ``Y:edge:-X``,
``Z:off:+Y``; location ``+X:center``, ``-Z:off:+Y``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import AXES, HALF_SIDE

E_DEFAULT = 0.25  # MPa, Dragon Skin 10 (method.md §1)
NU_DEFAULT = 0.49
DENSITY_G_PER_MM3 = 1.05e-3  # Dragon Skin 10, method.md §1
F_MAX = 7.5  # N per jaw
KINDS = ("center", "edge", "off")


class LocationError(ValueError):
    """A location, group or gripper name could not be read."""


@dataclass(frozen=True)
class Gripper:
    name: str
    jaw_mm: float  # side of the square jaw face
    f_max_n: float = F_MAX

    @property
    def edge_offset(self) -> float:
        """Offset of an ``edge`` jaw centre from the face centre: the jaw touches the border."""
        return HALF_SIDE - self.jaw_mm / 2

    @property
    def off_offset(self) -> float:
        return self.edge_offset / 2

    def h_flat(self, e_mpa: float = E_DEFAULT, nu: float = NU_DEFAULT, force_n: float | None = None) -> float:
        """The paper's analytic homogeneous depth (mm): centre deflection of a uniform pressure
        on a half-space over a circle of the jaw's area, a_c = s/√π."""
        f = self.f_max_n if force_n is None else force_n
        a_c = self.jaw_mm / math.sqrt(math.pi)
        return 2 * (1 - nu**2) * f / (math.pi * e_mpa * a_c)


GRIPPERS: dict[str, Gripper] = {g.name: g for g in (Gripper("G20", 20.0), Gripper("G25", 25.0))}


def parse_gripper(name: str) -> Gripper:
    try:
        return GRIPPERS[name.strip().upper()]
    except KeyError:
        raise LocationError(f"unknown gripper {name!r} (expected one of {', '.join(GRIPPERS)})") from None


def _axis_index(letter: str, what: str, name: str) -> int:
    if len(letter) != 1 or letter.upper() not in AXES:
        raise LocationError(f"{name!r}: {what} must be X, Y or Z, got {letter!r}")
    return AXES.index(letter.upper())


def _signed_axis(text: str, name: str) -> tuple[int, int]:
    if len(text) != 2 or text[0] not in "+-":
        raise LocationError(f"{name!r}: expected a signed axis like +Y, got {text!r}")
    return _axis_index(text[1], "axis", name), 1 if text[0] == "+" else -1


def _sign_str(sign: int) -> str:
    return "+" if sign > 0 else "-"


@dataclass(frozen=True, order=True)
class LocationGroup:
    """Both jaws of a grasp: squeeze axis, location type, and in-plane offset direction."""

    axis: int
    kind: str
    direction: tuple[int, int] | None = None  # (in-plane axis, sign) for edge/off

    def __post_init__(self):
        if self.kind not in KINDS:
            raise LocationError(f"location type must be one of {KINDS}, got {self.kind!r}")
        if (self.kind == "center") != (self.direction is None):
            raise LocationError(f"{self.kind} location {'takes no' if self.kind == 'center' else 'needs a'} direction")
        if self.direction is not None and self.direction[0] == self.axis:
            raise LocationError("the offset direction must lie in the face plane")

    @property
    def name(self) -> str:
        s = f"{AXES[self.axis]}:{self.kind}"
        if self.direction is not None:
            s += f":{_sign_str(self.direction[1])}{AXES[self.direction[0]]}"
        return s

    def offset(self, gripper: Gripper) -> np.ndarray:
        """In-plane offset vector of the jaw centres from the face centres (mm)."""
        v = np.zeros(3)
        if self.direction is not None:
            d = gripper.edge_offset if self.kind == "edge" else gripper.off_offset
            v[self.direction[0]] = self.direction[1] * d
        return v

    def jaw_center(self, gripper: Gripper, sign: int) -> np.ndarray:
        """Centre of the jaw on the face ``sign``·axis of the undeformed cube."""
        p = self.offset(gripper)
        p[self.axis] = sign * HALF_SIDE
        return p

    def locations(self) -> tuple[Location, Location]:
        return Location(self, 1), Location(self, -1)

    def __str__(self) -> str:
        return self.name


@dataclass(frozen=True, order=True)
class Location:
    """One jaw of a grasp: a group and the face sign."""

    group: LocationGroup
    sign: int

    @property
    def name(self) -> str:
        g = self.group.name
        return _sign_str(self.sign) + g

    @property
    def axis(self) -> int:
        return self.group.axis

    @property
    def kind(self) -> str:
        return self.group.kind

    def point(self, gripper: Gripper) -> np.ndarray:
        return self.group.jaw_center(gripper, self.sign)

    def opposite(self) -> Location:
        return Location(self.group, -self.sign)

    def __str__(self) -> str:
        return self.name


def _all_groups() -> list[LocationGroup]:
    groups = []
    for axis in range(3):
        groups.append(LocationGroup(axis, "center"))
        for kind in ("edge", "off"):
            for d_axis in (a for a in range(3) if a != axis):
                for s in (1, -1):
                    groups.append(LocationGroup(axis, kind, (d_axis, s)))
    return groups


GROUPS: list[LocationGroup] = _all_groups()
LOCATIONS: list[Location] = [loc for g in GROUPS for loc in g.locations()]
GROUPS_BY_NAME = {g.name: g for g in GROUPS}
LOCATIONS_BY_NAME = {loc.name: loc for loc in LOCATIONS}
CENTER_GROUPS = [g for g in GROUPS if g.kind == "center"]


def parse_group(name: str) -> LocationGroup:
    """Read a group name such as ``X:center`` or ``Y:edge:-X``."""
    parts = name.strip().split(":")
    if len(parts) not in (2, 3):
        raise LocationError(f"{name!r}: a location group is AXIS:center or AXIS:edge|off:±AXIS, e.g. X:off:+Z")
    axis = _axis_index(parts[0], "the squeeze axis", name)
    kind = parts[1].lower()
    if kind not in KINDS:
        raise LocationError(f"{name!r}: location type must be center, edge or off, got {parts[1]!r}")
    direction = _signed_axis(parts[2].upper(), name) if len(parts) == 3 else None
    if kind != "center" and direction is None:
        raise LocationError(f"{name!r}: an {kind} location needs a direction, e.g. {parts[0]}:{kind}:+Y")
    if kind == "center" and direction is not None:
        raise LocationError(f"{name!r}: a center location takes no direction")
    if direction is not None and direction[0] == axis:
        raise LocationError(f"{name!r}: the offset direction must lie in the face (not along {parts[0]})")
    return LocationGroup(axis, kind, direction)


def parse_location(name: str) -> Location:
    """Read a location name such as ``+X:center`` or ``-Z:off:+Y``."""
    text = name.strip()
    if not text or text[0] not in "+-":
        raise LocationError(f"{name!r}: a location starts with the face sign, e.g. +X:center or -Z:off:+Y")
    return Location(parse_group(text[1:]), 1 if text[0] == "+" else -1)


def region_counts() -> dict[str, int]:
    """N_reg: how many of the 54 candidate locations lie in each region."""
    return {k: sum(1 for loc in LOCATIONS if loc.kind == k) for k in KINDS}


def as_gripper(gripper: Gripper | str) -> Gripper:
    """A ``Gripper`` from itself or its name (LocationError on an unknown name)."""
    return gripper if isinstance(gripper, Gripper) else parse_gripper(gripper)


def as_group(group: LocationGroup | Location | str) -> LocationGroup:
    """A ``LocationGroup`` from itself, a group name (``X:center``), or one of its locations
    (``+X:center`` or a ``Location``): the grasp that location belongs to."""
    if isinstance(group, LocationGroup):
        return group
    if isinstance(group, Location):
        return group.group
    text = group.strip()
    if text[:1] in "+-":
        return parse_location(text).group
    return parse_group(text)

"""The arm's own shape from our URDF: every link's collision geometry (boxes, cylinders,
spheres), placed by forward kinematics, for the two things that need to know where the arm is
in an image:

- the cube tracker masks the arm out of the depth points (``mask``: the shapes in the camera
  frame, inflated by a margin, as a ``hardware.tracking.ArmMask``);
- the twin's ray-caster draws the arm (``scene_objects``), so that frames rendered without a
  Vulkan device show the arm as SAPIEN's (which renders the same URDF shapes) and the real
  D435i do.

The shapes are the URDF's ``<collision>`` elements (and ``<visual>`` when a link has no
collision). For the real arm they must envelope its links: the margin covers what the masking
does not know exactly (see ``ARM_MASK_MARGIN_M``), not a link drawn smaller than the metal.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from sim.m750 import FINGER_JOINT, GRIPPERS_MM, TOOL_LINK, finger_q_for_gap_m, jaw_gap_m, urdf_path

from .kinematics import Kinematics, rpy_matrix
from .render import SceneObject
from .tracking import ArmMask, JawBox

#: Inflation of every link shape for the mask (m). What it covers, at the bench's 0.45 m:
#: the D435's depth noise (σ ≈ 0.0036 m⁻¹ z² ≈ 0.7 mm, so 3σ ≈ 2 mm) that scatters the arm's
#: surface points outward; the hand-eye error (≤ 1 mm, ≤ 0.2° ≈ 1 mm over the arm's reach);
#: the joints' read-back and backlash at the wrist (≈ 1 mm); and the pixel footprint (≈ 0.7 mm).
ARM_MASK_MARGIN_M = 0.005
ARM_BGR = (75.0, 70.0, 65.0)  # the m750's dark grey, as SAPIEN draws it: any plausible colour
JAW_BGR = (60.0, 60.0, 70.0)  # dark PLA (hardware.render.JAW_BGR)


@dataclass(frozen=True)
class LinkShape:
    """One primitive of a link, in the link's frame. ``size``: box full extents (x, y, z);
    cylinder (radius, length along its own z); sphere (radius,)."""

    link: str
    kind: str  # "box" | "cylinder" | "sphere"
    size: tuple[float, ...]
    T_link_shape: np.ndarray


def _floats(text: str | None, n: int) -> np.ndarray:
    values = np.zeros(n) if text is None else np.array([float(v) for v in text.split()])
    if values.shape != (n,):
        raise ValueError(f"expected {n} numbers, got {text!r}")
    return values


def urdf_shapes(urdf: Path | str) -> list[LinkShape]:
    """The primitives of every link of a URDF file. A mesh geometry is refused with its link's
    name: the mask needs primitives (convert the mesh to a box or cylinder that envelopes it)."""
    root = ET.parse(str(urdf)).getroot()
    shapes = []
    for link in root.findall("link"):
        name = link.get("name")
        elements = link.findall("collision") or link.findall("visual")
        for el in elements:
            T = np.eye(4)
            origin = el.find("origin")
            if origin is not None:
                T[:3, :3] = rpy_matrix(*_floats(origin.get("rpy"), 3))
                T[:3, 3] = _floats(origin.get("xyz"), 3)
            geometry = el.find("geometry")
            g = geometry[0] if geometry is not None and len(geometry) else None
            if g is None:
                raise ValueError(f"{urdf}: link {name!r} has a {el.tag} without geometry")
            if g.tag == "box":
                size = tuple(_floats(g.get("size"), 3))
            elif g.tag == "cylinder":
                size = (float(g.get("radius")), float(g.get("length")))
            elif g.tag == "sphere":
                size = (float(g.get("radius")),)
            else:
                raise ValueError(f"{urdf}: link {name!r} has a {g.tag} geometry; the arm mask and the ray-caster "
                                 "take boxes, cylinders and spheres only")
            shapes.append(LinkShape(name, g.tag, size, T))
    return shapes


def shape_mesh(shape: LinkShape) -> trimesh.Trimesh:
    """A triangle mesh of the primitive in its own frame (cylinders with 32 sides)."""
    if shape.kind == "box":
        return trimesh.creation.box(extents=shape.size)
    if shape.kind == "cylinder":
        return trimesh.creation.cylinder(radius=shape.size[0], height=shape.size[1], sections=32)
    return trimesh.creation.icosphere(subdivisions=2, radius=shape.size[0])


class ArmGeometry:
    """The m750's links (our URDF for the named jaws) and its kinematics."""

    def __init__(self, gripper: str = "G20", margin_m: float = ARM_MASK_MARGIN_M):
        if not (0.0 <= margin_m < 0.05):
            raise ValueError(f"arm mask margin must be in [0, 0.05) m, got {margin_m}")
        self.gripper = gripper
        self.urdf = urdf_path(gripper)
        self.shapes = urdf_shapes(self.urdf)
        self.kinematics = Kinematics(self.urdf, TOOL_LINK)
        self.margin_m = margin_m
        # the links a prismatic joint moves are the fingers: their shapes touch the cube
        self.finger_links = {j.child for j in self.kinematics.joints if j.kind == "prismatic"}
        self._meshes = [shape_mesh(s) for s in self.shapes]
        finger = next(j for j in self.kinematics.joints if j.name == FINGER_JOINT)
        self.open_gap_m = jaw_gap_m(finger.upper)  # the fingers at the open end of their travel

    @classmethod
    def for_jaw_side(cls, jaw_side_mm: float, **kw) -> "ArmGeometry":
        names = [g for g, side in GRIPPERS_MM.items() if math.isclose(side, jaw_side_mm)]
        if not names:
            raise ValueError(f"no URDF for jaws of {jaw_side_mm} mm (known: {GRIPPERS_MM})")
        return cls(names[0], **kw)

    def link_poses(self, q_rad, gap_m: float) -> dict[str, np.ndarray]:
        """T_base_link of every link, the fingers at the jaw gap."""
        return self.kinematics.link_poses(q_rad, {FINGER_JOINT: finger_q_for_gap_m(gap_m)})

    def scene_objects(self, link_poses: dict[str, np.ndarray], T_world_base: np.ndarray | None = None) -> list[SceneObject]:
        """The links as ray-caster objects (named ``arm:<link>``)."""
        T0 = np.eye(4) if T_world_base is None else np.asarray(T_world_base, float)
        return [SceneObject(f"arm:{s.link}", mesh, T0 @ link_poses[s.link] @ s.T_link_shape,
                            JAW_BGR if s.link in self.finger_links else ARM_BGR)
                for s, mesh in zip(self.shapes, self._meshes)]

    def mask(self, T_cam_base: np.ndarray, link_poses: dict[str, np.ndarray],
             margin_m: float | None = None) -> ArmMask:
        """The arm in the camera frame for the tracker: every shape inflated by the margin, and
        the fingers' shapes (not inflated) as the boxes whose touched cube faces are left out."""
        margin = self.margin_m if margin_m is None else margin_m
        poses = [T_cam_base @ link_poses[s.link] @ s.T_link_shape for s in self.shapes]
        jaws = [JawBox(T, tuple(np.asarray(s.size) / 2)) for s, T in zip(self.shapes, poses)
                if s.link in self.finger_links and s.kind == "box"]
        return ArmMask.from_shapes([(s.kind, s.size, T) for s, T in zip(self.shapes, poses)], margin, jaws)

"""Forward and inverse kinematics of the m750 from our URDF (``sim/assets/m750_*.urdf``).

Why our own FK and a small damped-least-squares IK rather than SAPIEN's Pinocchio model:
- the real-bench path (a lab PC or a Raspberry Pi beside the arm) must not need SAPIEN, whose
  wheels exist for few platforms and whose import alone takes about a second; numpy is enough;
- the safety layer needs the IK to respect *our* limits (the tighter of firmware and URDF,
  possibly narrowed further by the bench configuration) and to say clearly when a target is
  out of reach; with our own loop both are a few lines;
- a 6-joint chain is small: FK is 6 matrix products, the geometric Jacobian is exact, and DLS
  converges in a few dozen iterations (well under a millisecond each).
``tests/test_kinematics.py`` checks FK against SAPIEN's link poses and the IK against
Pinocchio's FK at random joint vectors, so the two routes stay in agreement.

Poses are 4 × 4 matrices ``T_a_b`` (maps points of frame b into frame a), metres, radians.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hardware.interfaces import LimitError
from sim.m750 import TOOL_LINK, urdf_path


class Unreachable(LimitError):
    """No joint vector within the limits puts the tool at the target."""


@dataclass(frozen=True)
class UrdfJoint:
    name: str
    kind: str  # revolute | prismatic | fixed | continuous
    parent: str
    child: str
    T_parent_joint: np.ndarray  # (4, 4) the joint's origin in the parent link
    axis: np.ndarray  # (3,) unit, in the joint frame
    lower: float
    upper: float
    mimic: tuple[str, float, float] | None  # (joint, multiplier, offset)


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' rotation about a unit axis."""
    x, y, z = axis
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


_EYE4 = np.eye(4)


def _cross4(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The axis' cross-product matrix K and K² embedded in 4 × 4 (rotation part only)."""
    K = np.zeros((4, 4))
    x, y, z = axis
    K[:3, :3] = [[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]]
    return K, K @ K


def _floats(text: str | None, n: int, default: float = 0.0) -> np.ndarray:
    if text is None:
        return np.full(n, default)
    values = np.array([float(v) for v in text.split()])
    if values.shape != (n,):
        raise ValueError(f"expected {n} numbers, got {text!r}")
    return values


def parse_urdf(path: Path | str) -> list[UrdfJoint]:
    """The joints of a URDF file (our subset: origin, axis, limit, mimic)."""
    root = ET.parse(str(path)).getroot()
    joints = []
    for el in root.findall("joint"):
        origin = el.find("origin")
        T = np.eye(4)
        if origin is not None:
            T[:3, :3] = rpy_matrix(*_floats(origin.get("rpy"), 3))
            T[:3, 3] = _floats(origin.get("xyz"), 3)
        axis_el = el.find("axis")
        axis = _floats(axis_el.get("xyz") if axis_el is not None else None, 3, 0.0)
        axis = axis / np.linalg.norm(axis) if np.linalg.norm(axis) > 0 else np.array([1.0, 0, 0])
        limit = el.find("limit")
        lo = float(limit.get("lower", "-inf")) if limit is not None else -math.inf
        hi = float(limit.get("upper", "inf")) if limit is not None else math.inf
        mimic_el = el.find("mimic")
        mimic = None if mimic_el is None else (mimic_el.get("joint"),
                                                 float(mimic_el.get("multiplier", "1")),
                                                 float(mimic_el.get("offset", "0")))
        joints.append(UrdfJoint(el.get("name"), el.get("type"), el.find("parent").get("link"),
                                el.find("child").get("link"), T, axis, lo, hi, mimic))
    return joints


def joint_motion(joint: UrdfJoint, value: float) -> np.ndarray:
    """The joint's own motion (in its frame) for a joint value (rad or m)."""
    M = np.eye(4)
    if joint.kind in ("revolute", "continuous"):
        M[:3, :3] = _axis_angle(joint.axis, value)
    elif joint.kind == "prismatic":
        M[:3, 3] = joint.axis * value
    return M


class Kinematics:
    """The serial chain from the URDF's root to ``tool_link``; its movable joints are the arm
    joints (six for the m750), in chain order."""

    def __init__(self, urdf: Path | str, tool_link: str = "tcp"):
        self.joints = parse_urdf(urdf)
        by_child = {j.child: j for j in self.joints}
        if tool_link not in by_child:
            raise ValueError(f"{urdf}: no link named {tool_link!r}")
        chain = []
        link = tool_link
        while link in by_child:
            chain.append(by_child[link])
            link = by_child[link].parent
        self.root_link = link
        self.tool_link = tool_link
        self.chain: list[UrdfJoint] = chain[::-1]
        self.arm_joints = [j for j in self.chain if j.kind != "fixed"]
        self.joint_names = tuple(j.name for j in self.arm_joints)
        self.lower_rad = np.array([j.lower for j in self.arm_joints])
        self.upper_rad = np.array([j.upper for j in self.arm_joints])
        self._rodrigues = [_cross4(j.axis) for j in self.chain]

    @property
    def dof(self) -> int:
        return len(self.arm_joints)

    def _check_q(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.dof,) or not np.all(np.isfinite(q)):
            raise ValueError(f"expected {self.dof} finite joint values, got {q!r}")
        return q

    def fk(self, q_rad) -> np.ndarray:
        """T_base_tool for the arm joints."""
        return self.chain_frames(q_rad)[-1]

    def chain_frames(self, q_rad) -> list[np.ndarray]:
        """T_base_(joint frame) of each chain joint after its motion; the last is the tool."""
        q = self._check_q(q_rad)
        T = np.eye(4)
        frames = []
        i = 0
        for j, (K, K2) in zip(self.chain, self._rodrigues):
            T = T @ j.T_parent_joint
            if j.kind == "prismatic":
                T = T @ joint_motion(j, q[i])
            elif j.kind != "fixed":  # Rodrigues with the joint's precomputed cross-product matrix
                T = T @ (_EYE4 + math.sin(q[i]) * K + (1.0 - math.cos(q[i])) * K2)
            i += j.kind != "fixed"
            frames.append(T)
        return frames

    def link_poses(self, q_rad, extra: dict[str, float] | None = None) -> dict[str, np.ndarray]:
        """T_base_link of every link in the URDF: arm joints from ``q_rad``, others (the
        fingers) from ``extra`` by joint name, mimic joints following their leader, 0 else."""
        q = self._check_q(q_rad)
        values = dict(zip(self.joint_names, q))
        values.update(extra or {})
        for j in self.joints:
            if j.mimic is not None:
                leader, mult, offset = j.mimic
                values[j.name] = mult * values.get(leader, 0.0) + offset
        poses = {self.root_link: np.eye(4)}
        pending = list(self.joints)
        while pending:  # parents before children, whatever the file's order
            ready = [j for j in pending if j.parent in poses]
            if not ready:
                raise ValueError(f"links not connected to {self.root_link}: {[j.child for j in pending]}")
            for j in ready:
                poses[j.child] = poses[j.parent] @ j.T_parent_joint @ joint_motion(j, values.get(j.name, 0.0))
                pending.remove(j)
        return poses

    def jacobian(self, q_rad) -> np.ndarray:
        """Geometric Jacobian (6 × dof) of the tool centre in the base frame: rows v (m/unit),
        then ω (rad/unit)."""
        return self._jacobian(self.chain_frames(q_rad))

    def _jacobian(self, frames: list[np.ndarray]) -> np.ndarray:
        p_tool = frames[-1][:3, 3]
        J = np.zeros((6, self.dof))
        i = 0
        for j, T in zip(self.chain, frames):
            if j.kind == "fixed":
                continue
            axis = T[:3, :3] @ j.axis
            if j.kind == "prismatic":
                J[:3, i] = axis
            else:
                J[:3, i] = np.cross(axis, p_tool - T[:3, 3])
                J[3:, i] = axis
            i += 1
        return J

    def within_limits(self, q_rad, margin_rad: float = 0.0) -> bool:
        q = self._check_q(q_rad)
        return bool(np.all(q >= self.lower_rad + margin_rad) and np.all(q <= self.upper_rad - margin_rad))

    def ik(self, T_target: np.ndarray, q_seed_rad, *, lower_rad=None, upper_rad=None,
           tol_m: float = 1e-4, tol_rad: float = 1e-3, restarts: int = 8,
           rng_seed: int = 0) -> np.ndarray:
        """Joint vector within the limits that puts the tool at ``T_target``.

        Damped least squares from the seed (the current joints: the nearest solution wins),
        then from deterministic random restarts inside the limits; raises Unreachable when
        none converges."""
        T_target = np.asarray(T_target, dtype=float)
        if T_target.shape != (4, 4) or not np.all(np.isfinite(T_target)):
            raise ValueError("T_target must be a finite 4 × 4 matrix")
        lo = self.lower_rad if lower_rad is None else np.maximum(self.lower_rad, lower_rad)
        hi = self.upper_rad if upper_rad is None else np.minimum(self.upper_rad, upper_rad)
        rng = np.random.default_rng(rng_seed)
        seeds = [np.clip(self._check_q(q_seed_rad), lo, hi)]
        seeds += [rng.uniform(lo, hi) for _ in range(restarts)]
        best = (math.inf, None)
        for seed in seeds:
            q, pos_err, rot_err = self._dls(T_target, seed, lo, hi, tol_m, tol_rad)
            if pos_err <= tol_m and rot_err <= tol_rad:
                return q
            score = pos_err + 0.1 * rot_err
            if score < best[0]:
                best = (score, (pos_err, rot_err))
        pos_err, rot_err = best[1]
        raise Unreachable(f"no joint vector within the limits reaches the target: best "
                          f"{pos_err * 1000:.1f} mm / {math.degrees(rot_err):.2f}° away "
                          f"(target position {np.round(T_target[:3, 3], 4).tolist()} m)")

    def _dls(self, T_target, q, lo, hi, tol_m, tol_rad, iterations: int = 100):
        """Damped least squares with the joints clamped to the limits after every step. The
        damping shrinks with the error (large far away, for robustness near singularities;
        small close by, for quadratic convergence)."""
        pos_err = rot_err = math.inf
        for _ in range(iterations):
            frames = self.chain_frames(q)
            e = pose_error(frames[-1], T_target)
            pos_err, rot_err = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
            if pos_err <= tol_m and rot_err <= tol_rad:
                break
            J = self._jacobian(frames)
            lam2 = 1e-6 + 0.1 * float(e @ e)
            dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), e)
            step = np.max(np.abs(dq))
            if step > 0.3:  # rad; keeps the linearisation honest far from the target
                dq *= 0.3 / step
            q = np.clip(q + dq, lo, hi)
        return q, pos_err, rot_err


def pose_error(T: np.ndarray, T_target: np.ndarray) -> np.ndarray:
    """6-vector (position error m, rotation-vector error rad) taking T to T_target, base frame."""
    dR = T_target[:3, :3] @ T[:3, :3].T
    cos_a = np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos_a)
    w = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
    if angle < 1e-9:
        rotvec = 0.5 * w
    elif angle > math.pi - 1e-6:  # near 180°: the axis from the symmetric part
        axis = np.sqrt(np.clip((np.diag(dR) + 1.0) / 2.0, 0.0, None))
        axis *= np.sign(np.where(np.abs(w) > 1e-12, w, 1.0))
        rotvec = angle * axis / max(np.linalg.norm(axis), 1e-12)
    else:
        rotvec = angle / (2.0 * math.sin(angle)) * w
    return np.concatenate([T_target[:3, 3] - T[:3, 3], rotvec])


def m750(gripper: str = "G20") -> Kinematics:
    """The kinematics of our m750 with the named jaws (tool centre between the jaw faces)."""
    return Kinematics(urdf_path(gripper), TOOL_LINK)

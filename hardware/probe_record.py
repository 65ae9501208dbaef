"""Rerun recording of a probe run: the arm moving, the jaws, the tracked cube, the deformed cube
coloured by von Mises stress (twin only: the FEM fields of the grasp), and per jaw the force
and the depth as time series.

Entity layout:
    world/table, world/arm/chain, world/arm/{link}   link poses over time ("sim_time"/"time")
    world/arm/gripper_left/pad, …/gripper_right/pad  the jaws
    world/cube, world/cube/deformed                   the twin's true cube; the FEM cube of the grasp (von Mises colours)
    world/tracked_cube                                the tracked cube pose (box outline), per grasp
    plots/depth_mm/{location}, plots/force_n/{location}  per jaw and grasp (timelines "grasp", "repetition")
    plots/current_ma/{group}                          the stop current read back, per grasp
    log                                               phases of the run; an adaptive run's decisions
Positions are in metres (the robot's base frame). The recording opens on
``labcore.recording.blueprints.bench_probe_blueprint``.
"""

from __future__ import annotations

import math

import numpy as np
import rerun as rr

from labcore.core.geometry import HALF_SIDE
from labcore.core.locations import GRIPPERS
from labcore.recording.blueprints import bench_probe_blueprint, send
from labcore.recording import close_recording, open_recording

JAW_THICKNESS_M = 0.005
FINGER_STEM_M = 0.010


def stress_colors(values: np.ndarray, vmax: float | None = None) -> np.ndarray:
    """RGB colours (uint8) of a blue → green → yellow → red ramp over [0, vmax]."""
    v = np.asarray(values, float)
    top = vmax if vmax else (float(np.percentile(v, 99)) if v.size else 1.0) or 1.0
    u = np.clip(v / top, 0, 1)
    stops = np.array([[40, 60, 200], [40, 180, 120], [240, 220, 40], [220, 40, 30]], float)
    x = u * (len(stops) - 1)
    i = np.minimum(x.astype(int), len(stops) - 2)
    f = (x - i)[:, None]
    return ((1 - f) * stops[i] + f * stops[i + 1]).astype(np.uint8)


def node_stress(n_nodes: int, cells: np.ndarray, cell_values: np.ndarray) -> np.ndarray:
    """Per-node mean of the per-element values over the elements that share the node."""
    corners = np.asarray(cells)[:, :4]
    acc = np.zeros(n_nodes)
    cnt = np.zeros(n_nodes)
    np.add.at(acc, corners.ravel(), np.repeat(cell_values, corners.shape[1]))
    np.add.at(cnt, corners.ravel(), 1)
    return acc / np.maximum(cnt, 1)


def _transform(T: np.ndarray) -> rr.Transform3D:
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


class ProbeRecorder:
    """Writes the .rrd of a probe run. ``link_poses(q_rad, gap_m) -> {link: T}`` gives the
    arm's kinematics (the twin's SAPIEN scene, or the real arm's model)."""

    def __init__(self, path, link_poses, jaw_side_mm: float, *, table=None, sample: str = ""):
        self.rec = open_recording(path)
        send(self.rec, bench_probe_blueprint())
        self.link_poses = link_poses
        self.side_m = jaw_side_mm / 1000.0
        self.sample = sample
        self.k = 0
        self._vm_max = None
        if table is not None:  # (centre xyz, half sizes) in metres
            self.rec.log("world/table", rr.Boxes3D(centers=[table[0]], half_sizes=[table[1]],
                                                   colors=[[150, 120, 90]]), static=True)
        self.rec.log("world/cube/outline", rr.Boxes3D(half_sizes=[[HALF_SIDE / 1000] * 3], colors=[[200, 200, 230]]),
                     static=True)
        self.rec.log("world/tracked_cube/outline", rr.Boxes3D(half_sizes=[[HALF_SIDE / 1000] * 3],
                                                              colors=[[90, 200, 90]]), static=True)

    def close(self) -> None:
        close_recording(self.rec)

    # -- over time ---------------------------------------------------------------------
    def arm(self, time_s: float, q_rad, gap_m: float) -> None:
        self.rec.set_time("sim_time", duration=float(time_s))
        poses = self.link_poses(np.asarray(q_rad, float), float(gap_m))
        chain = [T[:3, 3] for name, T in poses.items() if not name.startswith("gripper_")]
        self.rec.log("world/arm/chain", rr.LineStrips3D([chain], colors=[[90, 90, 100]], radii=0.012))
        for name, T in poses.items():
            self.rec.log(f"world/arm/{name}", _transform(T))
        s, t = self.side_m, JAW_THICKNESS_M
        for name, sign in (("gripper_left", 1), ("gripper_right", -1)):
            if name in poses:
                self.rec.log(f"world/arm/{name}/pad", rr.Boxes3D(centers=[[0, FINGER_STEM_M + s / 2, sign * t / 2]],
                                                               half_sizes=[[s / 2, s / 2, t / 2]],
                                                               colors=[[240, 240, 240]], fill_mode="solid"))

    def world_listener(self, world) -> None:
        """Hook for ``SimWorld.listeners``: every motion sample of the twin."""
        self.arm(world.clock_s, world.q, world.gap_mm / 1000.0)
        self.rec.log("world/cube", _transform(world.T_base_cube))

    def phase(self, what: str, group: str, repetition: int) -> None:
        self.rec.log("log", rr.TextLog(f"{group} #{repetition}: {what}"))

    def decision(self, d: dict) -> None:
        """An adaptive probe's decision (``labcore.stages.next_grasp.Decision.to_dict``) in the
        routine's log: the ranking with its gains, then the group chosen or why it stopped."""
        ranking = ", ".join(f"{r['group']} {r['gain']:.2f}{'=' if r['tied'] else ''}" for r in d["ranking"])
        self.rec.log("log", rr.TextLog(f"decision before grasp {d['step']}: "
                                       + (f"gains (bits) {ranking}; " if ranking else "") + d["why"]))

    # -- per grasp ---------------------------------------------------------------------
    def grasp(self, record: dict, bench) -> None:
        self.k += 1
        self.rec.set_time("grasp", sequence=self.k)
        self.rec.set_time("repetition", sequence=int(record["repetition"]))
        g = record["group"]
        self.rec.log("world/tracked_cube", _transform(np.asarray(record["T_base_cube"])))
        force = record.get("force_n_est", math.nan)
        for jaw, key in (("+", "depth_plus_mm"), ("-", "depth_minus_mm")):
            self.rec.log(f"plots/depth_mm/{jaw}{g}", rr.Scalars([record[key]]))
            self.rec.log(f"plots/force_n/{jaw}{g}", rr.Scalars([force]))
        self.rec.log(f"plots/current_ma/{g}", rr.Scalars([record["current_ma"]]))
        world = getattr(bench, "world", None)
        if world is not None:
            self._deformed(world)

    def _deformed(self, world) -> None:
        """The FEM cube of the grasp the twin holds, in the cube's frame (metres)."""
        hold = world.hold
        if hold is None or hold.answer is None or hold.answer.fields is None:
            return
        f = hold.answer.fields
        k = hold.force_n / max(world_fmax(world), 1e-9)
        pts0 = np.asarray(f["undeformed_points"])
        pts = pts0 + k * (np.asarray(f["points"]) - pts0)  # the F(s)-linear scaling of the twin
        # the FEM body translates by t = (d₊ − d₋)/2 along A (sim.grasp); the cube's frame follows it
        a = hold.group.axis
        fem = world.cube.answer(hold.group)
        pts[:, a] -= k * 0.5 * (fem.depth_plus_mm - fem.depth_minus_mm)
        tri = np.asarray(f["surface"])
        used, inverse = np.unique(tri.ravel(), return_inverse=True)
        vm = node_stress(len(pts), f["cells"], np.asarray(f["von_mises"]) * k)[used]
        if self._vm_max is None:
            self._vm_max = float(np.percentile(vm, 99)) or 1.0
        # the FEM cube frame is the cube's own: log it under the true cube's transform
        self.rec.log("world/cube", _transform(world.T_base_cube))
        self.rec.log("world/cube/deformed", rr.Mesh3D(
            vertex_positions=(pts[used] / 1000.0).astype(np.float32),
            triangle_indices=inverse.reshape(-1, 3).astype(np.uint32),
            vertex_colors=stress_colors(vm, self._vm_max)))


def world_fmax(world) -> float:
    return GRIPPERS[world.gripper_name].f_max_n

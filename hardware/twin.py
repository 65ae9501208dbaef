"""The simulated twin of the bench: ``SimArm``, ``SimGripper``, ``SimCamera`` and a cube tracker,
sharing one ``SimWorld`` (the SAPIEN scene of ``sim.scene`` and the cube's hidden cavity).

What the twin hides, and the calibrations must recover, is in ``GripperTruth`` (drawn from a
seed, so no procedure can be tuned to constants):

- the gripper joint reading against the jaw gap: a linkage-like monotone curve (sine blended
  with a line), read back through an encoder of 4096 counts per turn;
- the servo current against the jaw force: idle current plus a convex monotone term, with
  per-sample noise; the gripper stops when the line fitted to its last samples reaches the
  threshold (``hardware.stop_detector``, shared with the real driver);
- the servo's yield under load: position control of finite stiffness, so the jaw stops short
  of the command and only the read-back tells where it is;
- the fingers' bending under load (``finger_compliance_mm_per_n``): the encoder sits on the
  servo's shaft, so under a jaw force F the read-back gap is 2·c·F smaller than the real gap
  between the jaw faces, and every depth computed from it reads c·F too deep. The caliper (free
  jaws) and the load cell (force, not gap) cannot see it; at F_MAX it is the per-bench offset
  δ₀ of the measurement model (``labcore.stages.measurement_model``), which ``calibrate model`` fits.

The cube's answer to a squeeze comes from the FEM engine for the hidden cavity in a silicone of
modulus E (``FemCube``): the response curve of the grasp at the engine's E0 read at F_MAX·E0/E
(``sim.response``; cached, so repetitions cost nothing). With the defaults (``TWIN_E_MPA``,
``TWIN_OFFSET_MM``) the twin reads like the paper's bench, not like the plain FEM at 0.25 MPa.
Between contact and F_MAX the cube's force is taken linear in the squeeze through that point
(the FEM's F(s) is nearly linear, ``sim.grasp.solve_to_force``); a stop a little above or
below F_MAX thus moves both depths in proportion, as a real cube would. Per-reading noise, like
the paper's repetitions (std 0.02-0.3 mm, method.md §9), comes from its physical sources: the
current noise (the stop force jitters, so compliant cubes scatter more), the jaws' seating on
the silicone, the encoder's counts, the joint read-back and the tracker's noise; an optional
tracker bias is the cube pose error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from labcore.core.geometry import HALF_SIDE, Cavity
from labcore.core.locations import F_MAX, GROUPS, GRIPPERS, LocationGroup
from sim.baseline import Hypothesis, plan_baseline
from sim.fem import ConvergenceError
from sim.response import FORCE_LADDER_N, response_curves
from sim.scene import BenchScene
from sim.simulator import FemSimulator

from . import render, safety
from .arm_geometry import ArmGeometry
from .probe import quarter_turn
from .gripper_calibration import FORCE_CURRENTS_MA, GAP_POSITIONS, calibrate_force, calibrate_gap
from .interfaces import (ArmLimits, Bench, GripperReading, HardwareError, Intrinsics, LimitError, MoveTimeout, RGBDFrame,
                         StopCondition)
from .render import DepthNoise, d435_color_intrinsics
from .stop_detector import StopDetector

CUBE_SIDE_MM = 2 * HALF_SIDE
ENCODER_STEP_DEG = 360.0 / 4096
COLLISION_TOLERANCE_M = 1e-4  # PhysX reports grazing contacts at ~0 separation: not a collision
SNAP_MM = 2.0  # jaw centre within this of a location group: the FEM grasp of that group
#: the twin arm's home: the tool 0.25 m above the table over the cube's spot, pointing down, the
#: hand out of the camera's view (its base and shoulder stand in it, masked by the tracker)
HOME_Q_DEG = (0.0, -22.0, -40.0, 0.0, 73.0, -90.0)
#: the twin's hidden cube modulus and per-bench offset δ₀ (mm per jaw at F_MAX): bench-like
#: defaults, rounded from what the paper's G20 bench calibrates to (labcore/data/
#: calibration_G20.json: E ≈ 0.62 MPa, δ₀ ≈ 0.99 mm), not tuned to any result. E = E0 of the
#: engine (0.25 MPa) and δ₀ = 0 give the plain-FEM twin of before (``GripperTruth.with_offset``).
TWIN_E_MPA = 0.6
TWIN_OFFSET_MM = 1.0


# -- the hidden truth ---------------------------------------------------------------------
@dataclass(frozen=True)
class GripperTruth:
    """The twin gripper's real relations (hidden from the software: only the calibrations
    know them, approximately)."""

    gap_open_mm: float = 85.0  # jaw gap at the open end of the travel
    gap_closed_mm: float = 16.0  # jaw faces at the finger joints' zero (sim.m750)
    reading_closed: float = 2.0  # servo degrees at the closed end (firmware J7 limit)
    reading_open: float = -118.0
    sine_share: float = 0.7  # linkage curvature: 0 = linear, 1 = pure sine
    idle_current_ma: float = 55.0
    current_per_n: float = 38.0  # mA/N
    current_per_n2: float = 1.2  # mA/N²: the servo's losses grow with load
    current_noise_ma: float = 6.0  # per sample
    servo_stiffness_n_per_mm: float = 4.0  # position loop under load (the servo yields)
    #: each finger's bending per newton of jaw force, between the shaft (the encoder) and the jaw face
    finger_compliance_mm_per_n: float = TWIN_OFFSET_MM / F_MAX
    top_speed_mm_s: float = 25.0  # jaw closing speed at speed_fraction 1
    control_period_s: float = 0.02

    @classmethod
    def drawn(cls, seed: int = 0) -> "GripperTruth":
        """A plausible gripper, different for each seed (±5-15 % on every relation)."""
        r = np.random.default_rng(seed)
        b = cls()
        return replace(b, gap_open_mm=b.gap_open_mm * r.uniform(0.97, 1.0), sine_share=r.uniform(0.5, 0.85),
                       idle_current_ma=b.idle_current_ma * r.uniform(0.85, 1.15),
                       current_per_n=b.current_per_n * r.uniform(0.88, 1.12),
                       current_per_n2=b.current_per_n2 * r.uniform(0.8, 1.2),
                       servo_stiffness_n_per_mm=b.servo_stiffness_n_per_mm * r.uniform(0.85, 1.15))

    def with_offset(self, offset_mm: float, f_max_n: float = F_MAX) -> "GripperTruth":
        """The same gripper with fingers that bend by ``offset_mm`` each at ``f_max_n`` (δ₀)."""
        if not (math.isfinite(offset_mm) and offset_mm >= 0):
            raise ValueError(f"the twin's offset δ₀ must be a depth >= 0 mm, got {offset_mm}")
        return replace(self, finger_compliance_mm_per_n=offset_mm / f_max_n)

    def offset_mm(self, force_n: float = F_MAX) -> float:
        """How much deeper than the real one each jaw's depth reads at ``force_n`` (δ₀ at F_MAX)."""
        return self.finger_compliance_mm_per_n * max(force_n, 0.0)

    def shaft_gap_mm(self, gap_mm: float, force_n: float) -> float:
        """The gap the servo's shaft (and so the encoder) stands for when the jaw faces are
        ``gap_mm`` apart under ``force_n``: both fingers bend outward, away from the object."""
        return gap_mm - 2 * self.offset_mm(force_n)

    def gap_mm(self, reading) -> np.ndarray:
        u = np.clip((self.reading_closed - np.asarray(reading, float)) / (self.reading_closed - self.reading_open), 0, 1)
        shape = self.sine_share * np.sin(0.5 * np.pi * u) + (1 - self.sine_share) * u
        return self.gap_closed_mm + (self.gap_open_mm - self.gap_closed_mm) * shape

    def reading(self, gap_mm: float) -> float:
        """The encoder's reading at a jaw gap (quantised to its counts)."""
        gaps, readings = self._table()
        r = float(np.interp(gap_mm, gaps, readings))
        return round(r / ENCODER_STEP_DEG) * ENCODER_STEP_DEG

    def _table(self):
        """gap → reading on a dense grid (exact to far below one encoder count)."""
        key = "_gap_table"
        if key not in self.__dict__:
            r = np.linspace(self.reading_closed, self.reading_open, 20001)
            object.__setattr__(self, key, (self.gap_mm(r), r))  # gap increases along r's order
        return self.__dict__[key]

    def current_ma(self, force_n: float) -> float:
        f = max(force_n, 0.0)
        return self.idle_current_ma + self.current_per_n * f + self.current_per_n2 * f * f


@dataclass(frozen=True)
class TwinNoise:
    """Per-reading noise sources and the optional pose error (all off: ``TwinNoise.off()``)."""

    seat_mm: float = 0.04  # each jaw's seating on the silicone
    tracking_mm: float = 0.03  # tracker noise per axis (after averaging a few frames)
    tracking_deg: float = 0.05
    joint_readback_deg: float = 0.005
    current: bool = True  # the servo current's per-sample noise (GripperTruth.current_noise_ma)
    pose_error_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)  # tracker bias, cube frame
    pose_error_deg: float = 0.0  # tracker bias about the vertical

    @classmethod
    def off(cls) -> "TwinNoise":
        return cls(0.0, 0.0, 0.0, 0.0, False)


# -- the cube's answer ----------------------------------------------------------------------
@dataclass(frozen=True)
class CubeAnswer:
    """The cube's force-controlled answer to one grasp at F_MAX: depths in the cube's frame
    (+A and −A jaw), and the FEM fields when asked for (deformed points, surface, stress)."""

    depth_plus_mm: float
    depth_minus_mm: float
    fields: dict | None = None
    extrapolated: bool = False

    @property
    def squeeze_mm(self) -> float:
        return self.depth_plus_mm + self.depth_minus_mm


class FemCube:
    """The hidden cavity's answer from the FEM engine, for a silicone of modulus ``e_mpa``
    (cached on disk and in memory).

    With ν fixed the Neo-Hookean force at a given squeeze is ∝ E (``sim.response``), so the
    answer at F_MAX for E is the simulator's E0 answer at F_MAX·E0/E: it is read off the
    grasp's response curve (the force ladder ``FORCE_LADDER_N``, the cube's symmetries
    shared), the very curve that ``calibrate model`` and ``bench/sim_to_real.py`` solve, and one
    curve serves every E. At E = the simulator's own E the grasp is solved at F_MAX directly (the
    plain-FEM twin); sealed air breaks the scaling, so with air it is solved at E itself.
    ``with_fields`` (the recording's deformed cube) adds a direct solve at F_MAX·E0/E, whose
    stress is scaled by E/E0 (same strains, stress ∝ E)."""

    def __init__(self, cavity: Cavity, gripper: str, simulator=None, with_fields: bool = False,
                 e_mpa: float = TWIN_E_MPA):
        if not (math.isfinite(e_mpa) and e_mpa > 0):
            raise ValueError(f"the twin's modulus E must be > 0 MPa, got {e_mpa}")
        self.cavity, self.gripper = cavity, gripper
        self.simulator = simulator or FemSimulator()
        self.with_fields = with_fields
        self.e_mpa = float(e_mpa)
        self._memo: dict[str, CubeAnswer] = {}
        self.solves = 0

    def answer(self, group: LocationGroup) -> CubeAnswer:
        if group.name not in self._memo:
            self._memo[group.name] = self._solve(group)
        return self._memo[group.name]

    def _direct(self, simulator, group: LocationGroup, force_n: float):
        rec = simulator.grasp(self.cavity, self.gripper, group.name, "force", force_n, with_fields=self.with_fields)
        self.solves += 0 if rec.cached else 1
        return rec

    def _solve(self, group: LocationGroup) -> CubeAnswer:
        sim, f_max = self.simulator, GRIPPERS[self.gripper].f_max_n
        e0 = sim.material.E
        if math.isclose(self.e_mpa, e0, rel_tol=1e-9) or sim.material.sealed_air:
            if not math.isclose(self.e_mpa, e0, rel_tol=1e-9):  # air: the grasp at E itself
                sim = FemSimulator(sim.settings, replace(sim.material, E=self.e_mpa), sim.solver, sim.cache)
            rec = self._direct(sim, group, f_max)
            return CubeAnswer(rec.depth_plus_mm, rec.depth_minus_mm, rec.fields, rec.extrapolated)
        d_plus, d_minus, flag = self._curve_depths(group, f_max)
        fields = None
        if self.with_fields:
            fields = dict(self._direct(sim, group, f_max * e0 / self.e_mpa).fields or {})
            if "von_mises" in fields:
                fields["von_mises"] = np.asarray(fields["von_mises"]) * (self.e_mpa / e0)
        return CubeAnswer(d_plus, d_minus, fields or None, bool(flag))

    def _curve_depths(self, group: LocationGroup, force_n: float):
        """(depth₊, depth₋, extrapolated) at ``force_n`` for E off the grasp's response curve. The
        grasp is mapped by the cube's symmetries onto the first equivalent one in ``GROUPS``
        order, whatever order the probe asks in, so every caller shares one cached curve."""
        plan = plan_baseline([Hypothesis("twin", self.cavity.family, self.cavity)], GROUPS)
        entry = next(e for e in plan.entries if e.group == group.name)
        cavity, solved = plan.solves[entry.solve]
        sim = self.simulator
        (curve,) = response_curves([(cavity, self.gripper, solved.name)], sim.settings, ladder=FORCE_LADDER_N,
                                   cache=sim.cache, workers=1)
        try:
            d_plus, d_minus, flag = curve.depths_at(force_n, self.e_mpa)
        except ValueError as exc:  # fewer than two rungs solved (sim.response)
            raise ConvergenceError(f"{self.cavity} {group.name}: no response curve: {exc}; "
                                   f"failed rungs {curve.failed}") from exc
        return (float(d_minus), float(d_plus), flag) if entry.swapped else (float(d_plus), float(d_minus), flag)


class TableCube:
    """A cube whose answers are given (depth₊, depth₋ per group name): for tests of what is
    not the FEM."""

    def __init__(self, depths: dict[str, tuple[float, float]]):
        self.depths = dict(depths)

    def answer(self, group: LocationGroup) -> CubeAnswer:
        try:
            return CubeAnswer(*self.depths[group.name])
        except KeyError:
            raise HardwareError(f"twin: no answer for grasp {group.name}") from None


@dataclass(frozen=True)
class LoadCell:
    """The force calibration's load cell between the jaws, padded with a silicone block to a
    cube-like stiffness (the stop's bias depends on the force ramp: see gripper_calibration)."""

    width_mm: float = 40.0
    stiffness_n_per_mm: float = 5.0
    noise_n: float = 0.02


# -- the world --------------------------------------------------------------------------------
@dataclass
class _Hold:
    """What the jaws hold after a close: the force, and (on the cube) the grasp."""

    force_n: float
    group: LocationGroup | None = None
    answer: CubeAnswer | None = None


class SimWorld:
    """The twin's physical state: arm joints, jaw gap, cube pose, the clock; and the SAPIEN
    scene that gives kinematics and collisions."""

    def __init__(self, scene, cube, gripper_name: str = "G20", *, truth: GripperTruth | None = None,
                 noise: TwinNoise | None = None, seed: int = 0):
        self.scene = scene
        self.cube = cube
        self.gripper_name = gripper_name
        self.jaw_mm = GRIPPERS[gripper_name].jaw_mm
        self.truth = truth or GripperTruth.drawn(0)
        self.noise = noise or TwinNoise()
        self.rng = np.random.default_rng(seed)
        self.clock_s = 0.0
        self.q = np.radians(HOME_Q_DEG)
        self.gap_mm = self.truth.gap_open_mm
        self.T_base_cube = scene.layout.cube_pose()  # a fresh bench: the cube on its spot
        scene.set_cube_pose(self.T_base_cube)
        self.fixture: LoadCell | None = None  # a load cell between the jaws instead of the cube
        self.hold: _Hold | None = None
        self.listeners: list = []  # callables(world) after every motion sample (recording)
        self.faults: dict[str, int] = {}  # test hook: {"move": n} fails the n-th next move
        self.carried: list = []  # callables T_base_tool -> [SceneObject] held by the gripper (a board)
        self.cube_present = True
        scene.set_state(self.q, self.gap_mm / 1000)

    # -- helpers ----------------------------------------------------------------------------
    def tool_pose(self) -> np.ndarray:
        return self.scene.tool_pose(self.q)

    def emit(self) -> None:
        for f in self.listeners:
            f(self)

    def place_cube(self, T_base_cube: np.ndarray) -> None:
        """The operator puts the cube somewhere (e.g. another face up)."""
        self.T_base_cube = np.asarray(T_base_cube, float)
        self.scene.set_cube_pose(self.T_base_cube)

    def remove_cube(self) -> None:
        """The operator clears the table (e.g. for the hand-eye calibration)."""
        self.cube_present = False
        far = np.eye(4)
        far[:3, 3] = (10.0, 10.0, 10.0)
        self.scene.set_cube_pose(far)

    def jaw_target(self):
        """What lies between the jaws: (contact gap mm, stiffness or None, group, sign of the
        tool's closing axis along the cube's A), or None when nothing does."""
        if self.fixture is not None:
            return self.fixture.width_mm, self.fixture.stiffness_n_per_mm, None, 1
        if not self.cube_present:
            return None
        T_cube_tool = np.linalg.inv(self.T_base_cube) @ self.tool_pose()
        x_c = T_cube_tool[:3, 0]  # the closing axis in the cube frame
        p = T_cube_tool[:3, 3] * 1000.0
        axis = int(np.argmax(np.abs(x_c)))
        others = [a for a in range(3) if a != axis]
        half_jaw = self.jaw_mm / 2
        if any(abs(p[a]) >= HALF_SIDE + half_jaw for a in others) or abs(p[axis]) > self.gap_mm / 2:
            return None  # the jaws do not straddle the cube
        if abs(x_c[axis]) < math.cos(math.radians(5)):
            raise HardwareError(f"twin: the jaws close {math.degrees(math.acos(abs(x_c[axis]))):.1f}° off the "
                                "cube's axis; the FEM cube only answers square grasps")
        offset = p.copy()
        offset[axis] = 0.0
        gripper = GRIPPERS[self.gripper_name]
        best = min((g for g in GROUPS if g.axis == axis), key=lambda g: np.linalg.norm(g.offset(gripper) - offset))
        miss = float(np.linalg.norm(best.offset(gripper) - offset))
        if miss > SNAP_MM:
            raise HardwareError(f"twin: the jaws sit {miss:.1f} mm from the nearest location ({best.name}); the "
                                f"FEM cube answers only the 54 locations (within {SNAP_MM:g} mm)")
        return CUBE_SIDE_MM, None, best, int(np.sign(x_c[axis]))

    def finish_squeeze(self, group: LocationGroup, sign: int, answer: CubeAnswer, force_n: float) -> float:
        """The cube after a squeeze at ``force_n``: depths scaled from F_MAX (linear F(s)),
        each jaw's seating noise, and the cube shifted along A to where the jaws centre it.
        Returns the jaw gap (mm)."""
        k = force_n / GRIPPERS[self.gripper_name].f_max_n
        d_plus = k * answer.depth_plus_mm + self.rng.normal(0, self.noise.seat_mm)
        d_minus = k * answer.depth_minus_mm + self.rng.normal(0, self.noise.seat_mm)
        d_plus, d_minus = max(d_plus, 0.0), max(d_minus, 0.0)
        T_cube_tool = np.linalg.inv(self.T_base_cube) @ self.tool_pose()
        x_tool = T_cube_tool[group.axis, 3] * 1000.0
        # the tool centre sits at −(d₊ − d₋)/2 along A in the squeezed cube's frame
        shift_mm = x_tool + 0.5 * (d_plus - d_minus)
        T = self.T_base_cube.copy()
        T[:3, 3] += T[:3, group.axis] * shift_mm / 1000.0
        self.place_cube(T)
        self.hold = _Hold(force_n, group, CubeAnswer(d_plus, d_minus, answer.fields, answer.extrapolated))
        return CUBE_SIDE_MM - d_plus - d_minus


# -- the arm ----------------------------------------------------------------------------------
class SimArm:
    """The m750 in the twin: moves are joint-space interpolations at a capped speed, checked
    against the limits, the workspace box and SAPIEN's collisions before they start."""

    TOP_SPEED_RAD_S = 1.5

    def __init__(self, world: SimWorld, limits: ArmLimits | None = None, sample_s: float = 0.1):
        self.world = world
        sc = world.scene
        lift = np.array([0.0, 0.0, sc.layout.table_z_m])  # the real arm's box (hardware.safety), on our table
        self.limits = limits or ArmLimits(sc.q_min, sc.q_max, np.asarray(safety.DEFAULT_WORKSPACE_MIN_M) + lift,
                                          np.asarray(safety.DEFAULT_WORKSPACE_MAX_M) + lift,
                                          safety.DEFAULT_MAX_SPEED_FRACTION)
        self.sample_s = sample_s
        self.stopped = False

    def joint_positions_rad(self) -> np.ndarray:
        sd = math.radians(self.world.noise.joint_readback_deg)
        return self.world.q + (self.world.rng.normal(0, sd, 6) if sd > 0 else 0.0)

    def tool_pose(self) -> np.ndarray:
        return self.world.scene.tool_pose(self.joint_positions_rad())

    def stop(self) -> None:
        self.stopped = True

    def _check(self, q, speed_fraction: float) -> None:
        lim = self.limits
        if not (0 < speed_fraction <= lim.max_speed_fraction):
            raise LimitError(f"speed fraction {speed_fraction} outside (0, {lim.max_speed_fraction}]")
        bad = [i for i in range(6) if not (lim.joint_min_rad[i] <= q[i] <= lim.joint_max_rad[i])]
        if bad:
            i = bad[0]
            raise LimitError(f"joint{i + 1} target {math.degrees(q[i]):.1f}° outside "
                             f"[{math.degrees(lim.joint_min_rad[i]):.1f}, {math.degrees(lim.joint_max_rad[i]):.1f}]°")
        p = self.world.scene.tool_pose(q)[:3, 3]
        if np.any(p < lim.workspace_min_m) or np.any(p > lim.workspace_max_m):
            raise LimitError(f"tool target {np.round(p, 3).tolist()} m outside the workspace box")

    def move_joints(self, q_rad, *, speed_fraction: float, timeout_s: float) -> None:
        q_rad = np.asarray(q_rad, float)
        self._check(q_rad, speed_fraction)
        w = self.world
        if w.faults.get("move", 0) > 0:
            w.faults["move"] -= 1
            if w.faults["move"] == 0:
                self.stop()
                raise HardwareError("joint3: servo reported an over-current fault (twin fault injection); arm stopped")
        self.stopped = False
        q0 = w.q.copy()
        duration = float(np.max(np.abs(q_rad - q0))) / (speed_fraction * self.TOP_SPEED_RAD_S)
        if duration > timeout_s:
            self.stop()
            raise MoveTimeout(f"move needs {duration:.1f} s, timeout {timeout_s:.1f} s; arm stopped at the start")
        n = max(1, int(math.ceil(duration / self.sample_s)))
        for i in range(1, n + 1):
            q = q0 + (q_rad - q0) * (i / n)
            hits = w.scene.collisions(q, w.gap_mm / 1000.0, ignore_cube=w.hold is not None,
                                      margin_m=COLLISION_TOLERANCE_M)
            if hits:
                self.stop()
                a, b, sep = hits[0]
                raise HardwareError(f"collision of {a} with {b} ({-sep * 1000:.1f} mm deep) on the way; arm stopped "
                                    f"at {np.degrees(w.q).round(1).tolist()}°")
            w.q = q
            w.clock_s += duration / n
            w.emit()

    def reachable(self, T_base_tool) -> bool:
        """An IK solution within the limits and the workspace box, free of collisions."""
        w = self.world
        q = w.scene.inverse_kinematics(np.asarray(T_base_tool, float), w.q)
        if q is None:
            return False
        try:
            self._check(q, self.limits.max_speed_fraction)
        except LimitError:
            return False
        return not w.scene.collisions(q, w.gap_mm / 1000.0, margin_m=COLLISION_TOLERANCE_M)

    def move_tool(self, T_base_tool, *, speed_fraction: float, timeout_s: float) -> None:
        q = self.world.scene.inverse_kinematics(np.asarray(T_base_tool, float), self.world.q)
        if q is None:
            raise LimitError(f"no joint vector within the limits reaches the tool pose at "
                             f"{np.round(np.asarray(T_base_tool)[:3, 3], 3).tolist()} m")
        self.move_joints(q, speed_fraction=speed_fraction, timeout_s=timeout_s)


# -- the gripper ------------------------------------------------------------------------------
class SimGripper:
    """The m750's gripper in the twin. ``gap_mm`` of a reading comes through the gap
    calibration (NaN without one), exactly as on the real gripper."""

    def __init__(self, world: SimWorld, gap_calibration=None):
        self.world = world
        self.jaw_side_mm = world.jaw_mm
        self.gap_calibration = gap_calibration
        self.open_reading, self.closed_reading = -115.0, 0.0  # the stock firmware's ends (hardware.myarm)

    def _current(self, force_n: float) -> float:
        t = self.world.truth
        noise = self.world.rng.normal(0, t.current_noise_ma) if self.world.noise.current else 0.0
        return t.current_ma(force_n) + noise

    def read(self, stopped_by: str = "") -> GripperReading:
        w = self.world
        force = w.hold.force_n if w.hold is not None else 0.0
        reading = w.truth.reading(w.truth.shaft_gap_mm(w.gap_mm, force))  # the encoder is on the shaft
        gap = self.gap_calibration.gap_mm(reading) if self.gap_calibration is not None else math.nan
        return GripperReading(float(reading), float(self._current(force)), float(gap), w.clock_s, stopped_by)

    def _travel(self, target_gap_mm: float, speed_fraction: float, timeout_s: float) -> None:
        w = self.world
        if not (0 < speed_fraction <= 1):
            raise LimitError(f"gripper speed fraction {speed_fraction} outside (0, 1]")
        duration = abs(target_gap_mm - w.gap_mm) / (speed_fraction * w.truth.top_speed_mm_s)
        if duration > timeout_s:
            raise MoveTimeout(f"gripper move needs {duration:.1f} s, timeout {timeout_s:.1f} s")
        w.clock_s += duration
        w.gap_mm = target_gap_mm
        w.scene.set_state(w.q, w.gap_mm / 1000)
        w.emit()

    def open(self, *, timeout_s: float) -> GripperReading:
        self.world.hold = None
        self._travel(self.world.truth.gap_open_mm, 1.0, timeout_s)
        return self.read()

    def move_to_reading(self, reading: float, *, speed_fraction: float, timeout_s: float) -> GripperReading:
        """Raw position command (servo degrees), free jaws: the calibration's path."""
        t = self.world.truth
        if not (min(t.reading_open, t.reading_closed) <= reading <= max(t.reading_open, t.reading_closed)):
            raise LimitError(f"gripper reading {reading} outside [{t.reading_open}, {t.reading_closed}]")
        self.world.hold = None
        self._travel(float(t.gap_mm(reading)), speed_fraction, timeout_s)
        return self.read()

    def close_until(self, stop: StopCondition, *, speed_fraction: float, timeout_s: float) -> GripperReading:
        """Close at ``speed_fraction`` until the current, judged by the shared ``StopDetector``,
        reaches ``stop.current_ma`` or the gap (from the calibration) reaches
        ``stop.min_gap_mm``, polled every control period as the real driver
        (``hardware.myarm.MyGripper``) does."""
        w, t = self.world, self.world.truth
        if not (0 < speed_fraction <= 1):
            raise LimitError(f"gripper speed fraction {speed_fraction} outside (0, 1]")
        target = w.jaw_target()
        contact_mm, k_fix, group, sign = target if target is not None else (0.0, None, None, 1)
        if group is not None:
            answer = w.cube.answer(group)
            k_obj = GRIPPERS[w.gripper_name].f_max_n / max(answer.squeeze_mm, 1e-6)
        else:
            answer, k_obj = None, k_fix
        # the servo's position loop and the two bending fingers in series
        k_s = 1.0 / (1.0 / t.servo_stiffness_n_per_mm + 2 * t.finger_compliance_mm_per_n)
        step = speed_fraction * t.top_speed_mm_s * t.control_period_s
        cmd, gap, force, t_s, reason = w.gap_mm, w.gap_mm, 0.0, 0.0, ""
        detector = StopDetector(stop.current_ma)
        while True:
            cmd -= step
            t_s += t.control_period_s
            if target is None or cmd >= contact_mm:
                gap, force = max(cmd, t.gap_closed_mm), 0.0
            else:  # servo and finger springs against the object's: the jaw yields short of the command
                s = k_s * (contact_mm - cmd) / (k_s + k_obj)
                gap, force = contact_mm - s, k_obj * s
            current = self._current(force)
            shaft = t.shaft_gap_mm(gap, force)
            gap_read = (self.gap_calibration.gap_mm(t.reading(shaft)) if self.gap_calibration is not None else shaft)
            if detector.update(t_s, current):
                reason = "current"
            elif gap_read <= stop.min_gap_mm or gap <= t.gap_closed_mm:
                reason = "min_gap"
            if reason:
                break
            if t_s > timeout_s:
                w.gap_mm = gap
                raise MoveTimeout(f"gripper: stop condition ({stop.current_ma:.0f} mA) not reached in {timeout_s:.1f} s "
                                  f"(gap {gap:.1f} mm, {current:.0f} mA)")
        w.clock_s += t_s
        if group is not None:
            gap = w.finish_squeeze(group, sign, answer, force)
        else:
            w.hold = _Hold(force) if force > 0 else None
        w.gap_mm = gap
        w.scene.set_state(w.q, w.gap_mm / 1000)
        w.emit()
        return self.read(stopped_by=reason)


# -- tracking, instruments --------------------------------------------------------------------
class SimTracker:
    """The cube's tracked pose in the twin: the true pose with the tracker's noise and the
    optional bias (the pose error). It stands for the image-based tracker (``hardware.tracking``)
    whose own accuracy is tested on rendered frames."""

    def __init__(self, world: SimWorld):
        self.world = world

    def cube_pose(self) -> np.ndarray:
        w, n = self.world, self.world.noise
        T = w.T_base_cube.copy()
        bias = np.asarray(n.pose_error_mm, float) / 1000.0
        jitter = w.rng.normal(0, n.tracking_mm / 1000.0, 3) if n.tracking_mm > 0 else np.zeros(3)
        T[:3, 3] += T[:3, :3] @ bias + jitter
        ang = math.radians(n.pose_error_deg) + (w.rng.normal(0, math.radians(n.tracking_deg)) if n.tracking_deg else 0)
        c, s = math.cos(ang), math.sin(ang)
        T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ T[:3, :3]
        return T


def sim_caliper(world: SimWorld, noise_mm: float = 0.02):
    """The simulated caliper: the true jaw gap, read to ±``noise_mm``."""
    return lambda reading: float(world.gap_mm + world.rng.normal(0, noise_mm))


def sim_load_cell(world: SimWorld):
    """The simulated load cell: the force the jaws hold on it."""
    def measure(reading) -> float:
        f = world.hold.force_n if world.hold is not None else 0.0
        noise = world.fixture.noise_n if world.fixture is not None else 0.0
        return float(max(f + world.rng.normal(0, noise), 0.0))
    return measure


def calibrate_twin_gripper(bench: SimBench, *, f_max_n: float = 7.5, progress=None) -> dict:
    """Both gripper calibrations on the twin, as on the bench: the gap against the simulated
    caliper over the gripper's travel, then the force against the simulated load cell (the
    jaws closed on it until each current threshold). The fitted gap calibration is handed to
    the gripper before the force procedure, which needs the gap. ``progress(i, n, text)``
    counts both procedures together. Returns ``{"gripper_gap": …, "gripper_force": …}``."""
    grip, world = bench.gripper, bench.world
    n = GAP_POSITIONS + len(FORCE_CURRENTS_MA)
    step = (lambda off: (lambda i, _n, text: progress(off + i, n, text))) if progress else (lambda off: None)
    readings = np.linspace(grip.open_reading, grip.closed_reading, GAP_POSITIONS)
    gap = calibrate_gap(grip, readings, sim_caliper(world), gripper_name=bench.gripper_name, source="twin",
                        progress=step(0))
    grip.gap_calibration = gap
    world.fixture = LoadCell()
    force = calibrate_force(grip, FORCE_CURRENTS_MA, sim_load_cell(world), gripper_name=bench.gripper_name,
                            source="twin", f_max_n=f_max_n, progress=step(GAP_POSITIONS))
    return {"gripper_gap": gap, "gripper_force": force}


class SimCamera:
    """The twin's D435i: aligned RGB-D frames of the table, the cube and the jaws, seen from the
    scene's camera pose. Rendered by SAPIEN when a Vulkan device exists (``sim.scene``), else
    ray-cast (``hardware.render``); the D435's depth noise is applied to either."""

    def __init__(self, world: SimWorld, intrinsics: Intrinsics | None = None, noise: DepthNoise | None = DepthNoise(),
                 use_sapien: bool | None = None):
        self.world = world
        self.intrinsics = intrinsics or d435_color_intrinsics()
        self.noise = noise
        self.use_sapien = world.scene.render_ok if use_sapien is None else use_sapien
        self.T_base_cam = world.scene.T_base_cam
        self.arm_geometry = ArmGeometry(world.gripper_name)

    def objects(self) -> list:
        """The ray-caster's scene: the table, the whole arm (our URDF's link shapes, as SAPIEN
        draws them, placed by SAPIEN's Pinocchio link poses), the cube, what the jaws carry."""
        w = self.world
        T_table = np.eye(4)
        T_table[:2, 3] = w.scene.layout.table_center_xy_m
        T_table[2, 3] = w.scene.layout.table_z_m
        tab = render.table()
        tab.T_world_obj = T_table @ tab.T_world_obj
        T_tool = w.tool_pose()
        objects = [tab, *self.arm_geometry.scene_objects(w.scene.link_poses(w.q, w.gap_mm / 1000.0))]
        if w.cube_present:
            objects.append(render.cube(w.T_base_cube, CUBE_SIDE_MM / 1000.0))
        for carried in w.carried:
            objects += list(carried(T_tool))
        return objects

    def frame(self, *, timeout_s: float = 2.0) -> RGBDFrame:
        # a carried object (the ChArUco board) exists only as a ray-caster object, not in the
        # SAPIEN scene: those frames are ray-cast so the board is seen
        if self.use_sapien and not self.world.carried:
            color, depth, cos_incidence = self.world.scene.render_rgbd(self.T_base_cam, self.intrinsics)
            if self.noise is not None:
                depth = self.noise.apply(depth, cos_incidence, self.world.rng)
            return RGBDFrame(color, depth, self.intrinsics, self.world.clock_s)
        out = render.Renderer(self.objects()).render(self.intrinsics, self.T_base_cam, noise=self.noise,
                                                     rng=self.world.rng, timestamp_s=self.world.clock_s)
        return out.frame

    def close(self) -> None:
        pass


@dataclass
class SimBench(Bench):
    """The twin bench: a ``Bench`` plus the twin's world, tracker and operator."""

    world: SimWorld | None = None
    tracker: SimTracker | None = None
    extras: dict = field(default_factory=dict)

    def reorient_cube(self, axis: int) -> None:
        """The operator's move: turn the cube a quarter turn so that ``axis`` is horizontal,
        on the same spot of the table (``hardware.probe.quarter_turn``)."""
        w = self.world
        if abs(w.T_base_cube[2, axis]) < 0.5:
            return
        T = w.scene.layout.cube_pose()
        T[:3, :3] = quarter_turn(w.T_base_cube[:3, :3], axis)
        w.place_cube(T)


def build_sim_bench(cube, gripper: str = "G20", *, truth: GripperTruth | None = None, noise: TwinNoise | None = None,
                    seed: int = 0, gap_calibration=None, scene=None) -> SimBench:
    """The twin bench around a cube answer (``FemCube``, ``TableCube``) or None (no cube, for
    the calibrations)."""
    scene = scene or BenchScene(gripper)
    world = SimWorld(scene, cube, gripper, truth=truth, noise=noise, seed=seed)
    bench = SimBench(arm=SimArm(world), gripper=SimGripper(world, gap_calibration), camera=SimCamera(world),
                     gripper_name=gripper, T_base_cam=scene.T_base_cam, world=world, tracker=SimTracker(world))
    return bench

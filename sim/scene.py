"""The twin's SAPIEN scene: the m750 (our URDF, ``sim.m750``) with its jaws, a table, the cube
and the camera's pose, on SAPIEN 3's CPU PhysX.

SAPIEN gives the twin its kinematics (link poses from Pinocchio's model of the URDF), its
inverse kinematics (``compute_inverse_kinematics``, CLIK) and its collision checks (PhysX
contacts between the arm's links and the table or the cube). The cube's deformation is not
SAPIEN's business (sapien 3.0.3 has no soft bodies on a CPU): it comes from our FEM engine
(``sim.grasp``); here the cube is a rigid 50 mm box that the twin moves when a squeeze shifts it.

With no render device (a CPU-only machine without Mesa ≥ 25 lavapipe), SAPIEN refuses to build
visuals; the scene is then built from collision shapes only (the URDF has no ``<visual>``,
the table and cube get none), and ``BenchScene.render_ok`` is False: the camera is then a pose
only and images come from a ray-caster. Units: metres and radians (as URDF and SAPIEN).
"""

from __future__ import annotations

import functools
import math
import subprocess
import sys
import warnings
from dataclasses import dataclass

import numpy as np

from .m750 import ARM_JOINTS, FINGER_JOINT, FINGER_MIMIC_JOINT, TOOL_LINK, finger_q_for_gap_m, jaw_gap_m, urdf_path

CUBE_SIDE_M = 0.050
#: the visuals' colours (RGB 0..1), as the ray-caster's (``hardware.render``: TABLE_BGR, CUBE_BGR)
TABLE_RGB = (150 / 255, 135 / 255, 120 / 255)
CUBE_RGB = (225 / 255, 215 / 255, 205 / 255)  # pale silicone


def _sapien():
    """SAPIEN, imported on first use: the import takes about a second, and the CLI's other
    commands (which import this module through the bench commands) never need it. Its warning
    about a missing system libvulkan is expected on a CPU-only machine."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Failed to find system libvulkan")
        import sapien
    return sapien


#: what the probe runs: creating SAPIEN's render system is what fails without a Vulkan device
_PROBE = ("import warnings; warnings.filterwarnings('ignore'); import sapien; "
          "sapien.render.RenderSystem(); print('vulkan ok')")
NO_DEVICE_HINT = "install mesa-vulkan-drivers >= 25 (Debian: bookworm-backports) for SAPIEN rendering on a CPU"


@functools.cache
def render_device_status(timeout_s: float = 60.0) -> tuple[bool, str]:
    """(available, reason): whether SAPIEN finds a Vulkan device (GPU, or Mesa >= 25 lavapipe
    on a CPU). Probed once per process in a child process with a timeout, because a broken
    Vulkan driver can crash or hang the process that creates the device, not just raise."""
    try:
        run = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=timeout_s,
                             check=False)
    except subprocess.TimeoutExpired:
        return False, f"no Vulkan device: the probe did not answer within {timeout_s:g} s; {NO_DEVICE_HINT}"
    except OSError as e:
        return False, f"no Vulkan device: the probe could not run ({e}); {NO_DEVICE_HINT}"
    if run.returncode == 0 and "vulkan ok" in run.stdout:
        return True, "a Vulkan device is available"
    lines = [ln for ln in run.stderr.strip().splitlines() if ln.strip()]
    why = lines[-1].strip() if lines else f"exit status {run.returncode}"
    return False, f"no Vulkan device ({why}): {NO_DEVICE_HINT}"


def render_device_available() -> bool:
    """True when SAPIEN finds a Vulkan device (``render_device_status``)."""
    return render_device_status()[0]


def pose_matrix(pose) -> np.ndarray:
    """4 × 4 matrix of a ``sapien.Pose``."""
    return np.asarray(pose.to_transformation_matrix(), dtype=float)


def sapien_pose(T: np.ndarray):
    return _sapien().Pose(np.asarray(T, dtype=float))


@dataclass(frozen=True)
class Layout:
    """Where things stand in the robot's base frame (metres). The table top is the plane
    z = ``table_z_m``; the arm's base sits on it."""

    table_z_m: float = 0.0
    table_size_m: tuple[float, float, float] = (1.2, 1.2, 0.02)  # as the ray-caster's table
    table_center_xy_m: tuple[float, float] = (0.2, 0.0)
    cube_xy_m: tuple[float, float] = (0.26, 0.0)
    cube_yaw_rad: float = 0.0
    #: eye-to-hand camera: in front of the cube, looking at it from 0.45 m (≥ 0.3 m, the
    #: D435i's minimum range), camera axes as OpenCV (x right, y down, z forward)
    camera_eye_m: tuple[float, float, float] = (0.62, 0.22, 0.32)

    def cube_pose(self, T_rot: np.ndarray | None = None) -> np.ndarray:
        """The cube resting on the table at ``cube_xy_m``; ``T_rot`` (3 × 3) turns it first
        (e.g. to put another face up)."""
        c, s = math.cos(self.cube_yaw_rad), math.sin(self.cube_yaw_rad)
        T = np.eye(4)
        T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ (np.eye(3) if T_rot is None else T_rot)
        T[:3, 3] = (*self.cube_xy_m, self.table_z_m + CUBE_SIDE_M / 2)
        return T

    def camera_pose(self) -> np.ndarray:
        """T_base_cam looking at the cube (OpenCV camera axes)."""
        target = np.array([*self.cube_xy_m, self.table_z_m + CUBE_SIDE_M / 2])
        eye = np.asarray(self.camera_eye_m, dtype=float)
        z = target - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, :3] = np.column_stack([x, y, z])
        T[:3, 3] = eye
        return T


class BenchScene:
    """The SAPIEN scene of the bench for one gripper (``G20`` or ``G25``)."""

    def __init__(self, gripper: str = "G20", layout: Layout | None = None, render: bool | None = None):
        sapien = _sapien()
        self.gripper = gripper
        self.layout = layout or Layout()
        self.render_ok = render_device_available() if render is None else bool(render)
        systems = [sapien.physx.PhysxCpuSystem()]
        if self.render_ok:
            systems.append(sapien.render.RenderSystem())
        self.scene = sapien.Scene(systems)
        self.scene.set_timestep(1 / 240)
        self._build_table()
        self.cube = self._build_cube()
        self.robot = self._load_robot()
        self.set_cube_pose(self.layout.cube_pose())
        self.T_base_cam = self.layout.camera_pose()

    # -- building ----------------------------------------------------------------------
    def _build_table(self):
        lay = self.layout
        b = self.scene.create_actor_builder()
        half = np.asarray(lay.table_size_m) / 2
        b.add_box_collision(half_size=half)
        if self.render_ok:
            b.add_box_visual(half_size=half, material=TABLE_RGB)
        b.set_initial_pose(sapien_pose(_translation([*lay.table_center_xy_m, lay.table_z_m - half[2]])))
        self.table = b.build_static(name="table")

    def _build_cube(self):
        b = self.scene.create_actor_builder()
        half = [CUBE_SIDE_M / 2] * 3
        b.add_box_collision(half_size=half)
        if self.render_ok:
            b.add_box_visual(half_size=half, material=CUBE_RGB)
        return b.build_kinematic(name="cube")

    def _load_robot(self):
        loader = self.scene.create_urdf_loader()
        loader.fix_root_link = True
        loader.collision_is_visual = self.render_ok
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            robot = loader.load(str(urdf_path(self.gripper)))
        if robot is None:
            raise RuntimeError(f"SAPIEN could not load {urdf_path(self.gripper)}")
        robot.set_root_pose(sapien_pose(_translation([0, 0, self.layout.table_z_m])))
        self.joint_names = [j.name for j in robot.get_active_joints()]
        missing = [n for n in (*ARM_JOINTS, FINGER_JOINT) if n not in self.joint_names]
        if missing:
            raise RuntimeError(f"the URDF lacks the joints {missing}")
        self.link_names = [link.name for link in robot.get_links()]
        self._arm_idx = [self.joint_names.index(n) for n in ARM_JOINTS]
        self._finger_idx = [self.joint_names.index(n) for n in (FINGER_JOINT, FINGER_MIMIC_JOINT)
                            if n in self.joint_names]
        with warnings.catch_warnings():  # pip has no working pinocchio: SAPIEN's built-in one is used
            warnings.filterwarnings("ignore", message="pinnochio package is broken")
            self.pinocchio = robot.create_pinocchio_model()
        self._tool_index = self.link_names.index(TOOL_LINK)
        lim = robot.get_qlimits()
        self.q_min = np.array([lim[i][0] for i in self._arm_idx])
        self.q_max = np.array([lim[i][1] for i in self._arm_idx])
        for j in robot.get_active_joints():  # hold every joint where it is put (no sag)
            j.set_drive_properties(1e4, 1e2)
        return robot

    # -- state -------------------------------------------------------------------------
    def full_qpos(self, q_arm_rad, gap_m: float) -> np.ndarray:
        q = np.zeros(len(self.joint_names))
        q[self._arm_idx] = q_arm_rad
        q[self._finger_idx] = finger_q_for_gap_m(gap_m)
        return q

    def set_state(self, q_arm_rad, gap_m: float) -> None:
        q = self.full_qpos(q_arm_rad, gap_m)
        self.robot.set_qpos(q)
        for j, v in zip(self.robot.get_active_joints(), q):
            j.set_drive_target(float(v))

    def set_cube_pose(self, T_base_cube: np.ndarray) -> None:
        self.cube.set_pose(sapien_pose(T_base_cube))

    def cube_pose(self) -> np.ndarray:
        return pose_matrix(self.cube.get_pose())

    # -- kinematics (Pinocchio through SAPIEN) -----------------------------------------
    def link_poses(self, q_arm_rad, gap_m: float) -> dict[str, np.ndarray]:
        """T_base_link of every link."""
        self.pinocchio.compute_forward_kinematics(self.full_qpos(q_arm_rad, gap_m))
        return {n: pose_matrix(self.pinocchio.get_link_pose(i)) for i, n in enumerate(self.link_names)}

    def tool_pose(self, q_arm_rad) -> np.ndarray:
        self.pinocchio.compute_forward_kinematics(self.full_qpos(q_arm_rad, jaw_gap_m(0.0)))
        return pose_matrix(self.pinocchio.get_link_pose(self._tool_index))

    def inverse_kinematics(self, T_base_tool: np.ndarray, q_seed_rad, *, tol_m: float = 1e-4,
                           tol_rad: float = 1e-3) -> np.ndarray | None:
        """Joint vector (within the limits) putting the tool at ``T_base_tool``, or None.
        SAPIEN's CLIK from the seed; the result is checked by forward kinematics."""
        mask = np.zeros(len(self.joint_names), dtype=int)
        mask[self._arm_idx] = 1
        for start in self._seeds(np.asarray(q_seed_rad, float)):
            q, _ok, _err = self.pinocchio.compute_inverse_kinematics(
                self._tool_index, sapien_pose(T_base_tool), initial_qpos=self.full_qpos(start, jaw_gap_m(0.0)),
                active_qmask=mask, max_iterations=300)
            q_arm = np.asarray(q)[self._arm_idx]
            if np.any(q_arm < self.q_min - 1e-9) or np.any(q_arm > self.q_max + 1e-9):
                continue
            T = self.tool_pose(q_arm)
            dp = np.linalg.norm(T[:3, 3] - T_base_tool[:3, 3])
            dr = _rotation_angle(T[:3, :3].T @ T_base_tool[:3, :3])
            if dp <= tol_m and dr <= tol_rad:
                return q_arm
        return None

    def _seeds(self, q_seed: np.ndarray):
        """CLIK is local: start from the seed, then the seed with the wrist turned ±90°/180°,
        then the middle of the joint ranges."""
        yield q_seed
        for turn in (math.pi / 2, -math.pi / 2, math.pi, -math.pi):
            q = q_seed.copy()
            q[5] = q[5] + turn
            if self.q_min[5] <= q[5] <= self.q_max[5]:
                yield q
        yield 0.5 * (self.q_min + self.q_max)

    # -- rendering (only with a Vulkan device) -----------------------------------------
    def render_rgbd(self, T_base_cam: np.ndarray, intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(BGR uint8, depth in m (0 where nothing is hit), cosine of the incidence angle) from
        SAPIEN's rasteriser at an OpenCV camera pose with OpenCV/RealSense intrinsics. Needs a
        render device (``render_ok``). The first frame compiles the shaders (seconds on lavapipe)."""
        if not self.render_ok:
            raise RuntimeError(f"SAPIEN rendering needs a Vulkan device: {render_device_status()[1]}")
        camera = self._render_camera(intrinsics)
        # SAPIEN's camera looks along its x with y left and z up; OpenCV's along z, x right, y down
        cv_from_sapien = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], float)
        camera.entity.set_pose(sapien_pose(T_base_cam @ cv_from_sapien))
        self.scene.update_render()
        camera.take_picture()
        rgba = np.asarray(camera.get_picture("Color"))
        pos = np.asarray(camera.get_picture("Position"))  # OpenGL camera frame (z backward); w = 1 on the far plane
        normal = np.asarray(camera.get_picture("Normal"))[..., :3]  # same frame
        hit = pos[..., 3] < 1.0
        depth = np.where(hit, -pos[..., 2], 0.0).astype(np.float32)
        ray = pos[..., :3] / np.maximum(np.linalg.norm(pos[..., :3], axis=-1, keepdims=True), 1e-12)
        n = normal / np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
        cos_incidence = np.where(hit, np.abs(np.sum(ray * n, axis=-1)), 0.0)
        bgr = (np.clip(rgba[..., [2, 1, 0]], 0, 1) * 255).round().astype(np.uint8)
        return bgr, depth, cos_incidence

    def _render_camera(self, k):
        """The scene's camera for these intrinsics (made again when they change), and the lights.
        SAPIEN (OpenGL) puts pixel centres at half-integers, OpenCV and RealSense at integers: the
        principal point is shifted by half a pixel so a point projects to the same pixel in both."""
        key = (k.width, k.height, k.fx, k.fy, k.ppx, k.ppy)
        if getattr(self, "_camera_key", None) == key:
            return self._camera
        if any(getattr(k, "coeffs", ()) or ()):
            raise ValueError("SAPIEN renders an ideal pinhole: intrinsics with distortion coefficients are not supported")
        if getattr(self, "_camera", None) is None:
            self.scene.add_directional_light([0.3, 0.3, -1.0], [1.0, 1.0, 1.0])
            self.scene.set_ambient_light([0.35, 0.35, 0.35])
        else:
            self.scene.remove_camera(self._camera)
        fovy = 2 * math.atan(k.height / (2 * k.fy))
        self._camera = self.scene.add_camera("d435", k.width, k.height, fovy, 0.1, 5.0)
        self._camera.set_focal_lengths(k.fx, k.fy)
        self._camera.set_principal_point(k.ppx + 0.5, k.ppy + 0.5)
        self._camera_key = key
        return self._camera

    # -- collisions (PhysX) ------------------------------------------------------------
    def collisions(self, q_arm_rad, gap_m: float, *, ignore_cube: bool = False,
                   margin_m: float = 0.0) -> list[tuple[str, str, float]]:
        """Contacts of the arm with the table, the cube or itself at this configuration:
        (body, body, separation in m) for each penetrating (or closer than ``margin_m``) pair.
        The arm is put there, one PhysX step generates the contacts, and the state is restored."""
        self.set_state(q_arm_rad, gap_m)
        self.robot.set_qvel(np.zeros(len(self.joint_names)))
        self.scene.step()
        out = []
        for c in self.scene.get_contacts():
            a, b = c.bodies[0].entity.name, c.bodies[1].entity.name
            if ignore_cube and "cube" in (a, b):
                continue
            if a in self.link_names and b in self.link_names and _adjacent(self.robot, a, b):
                continue
            sep = min((p.separation for p in c.points), default=math.inf)
            if sep < -margin_m:
                out.append((a, b, float(sep)))
        self.set_state(q_arm_rad, gap_m)
        return out


def _adjacent(robot, a: str, b: str) -> bool:
    """Parent and child links (touch at their joint by construction)."""
    for j in robot.get_joints():
        if j.parent_link is None:
            continue
        pair = {j.parent_link.entity.name, j.child_link.entity.name}
        if pair == {a, b}:
            return True
    fingers = {"gripper_left", "gripper_right"}
    return {a, b} == fingers


def _translation(xyz) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = xyz
    return T


def _rotation_angle(R: np.ndarray) -> float:
    return float(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2))))

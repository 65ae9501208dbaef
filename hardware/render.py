"""A ray-cast RGB-D renderer of triangle meshes with D435-like depth noise.

The simulated camera uses it when no Vulkan device exists for SAPIEN's renderer (CI, most
laptops), so hand-eye calibration and cube tracking run on simulated images everywhere. The
ray casting is trimesh's (Intel Embree through ``embreex`` when installed, trimesh's pure-numpy
intersector otherwise); what is written here is only what no library does for us: the pinhole
ray bundle in the RealSense/OpenCV pixel convention, the texture lookup at the hit (the ChArUco
board), a headlight shading, and the stereo depth error model of a D435.

Frames: the camera frame is OpenCV's (x right, y down, z forward); depth is the z coordinate
in that frame, as the RealSense reports it (not the range along the ray).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy import ndimage

from hardware.interfaces import Intrinsics, RGBDFrame

try:  # Embree is ~30x faster than trimesh's numpy intersector; both give the same hits.
    from trimesh.ray.ray_pyembree import RayMeshIntersector as _Intersector
except ImportError:  # pragma: no cover - depends on the installed wheels
    from trimesh.ray.ray_triangle import RayMeshIntersector as _Intersector


# -- the scene ----------------------------------------------------------------------------
@dataclass
class SceneObject:
    """A mesh in its own frame (metres) placed in the world by ``T_world_obj``. Colour is BGR
    in 0..255; a texture (grey or BGR image) is looked up through per-vertex ``uv`` (u to the
    right, v down, both 0..1 across the image)."""

    name: str
    mesh: trimesh.Trimesh
    T_world_obj: np.ndarray = field(default_factory=lambda: np.eye(4))
    color_bgr: tuple[float, float, float] = (200.0, 200.0, 200.0)
    texture: np.ndarray | None = None
    uv: np.ndarray | None = None

    def __post_init__(self) -> None:
        T = np.asarray(self.T_world_obj, dtype=float)
        if T.shape != (4, 4):
            raise ValueError(f"{self.name}: T_world_obj must be 4 x 4, got {T.shape}")
        if (self.texture is None) != (self.uv is None):
            raise ValueError(f"{self.name}: a texture needs per-vertex uv and uv needs a texture")
        if self.uv is not None and len(self.uv) != len(self.mesh.vertices):
            raise ValueError(f"{self.name}: {len(self.uv)} uv rows for {len(self.mesh.vertices)} vertices")
        self.T_world_obj = T


def box(name: str, extents_m, T_world_obj=None, color_bgr=(200.0, 200.0, 200.0)) -> SceneObject:
    """A box centred on its frame's origin."""
    mesh = trimesh.creation.box(extents=np.asarray(extents_m, dtype=float))
    return SceneObject(name, mesh, np.eye(4) if T_world_obj is None else T_world_obj, color_bgr)


def textured_plane(name: str, width_m: float, height_m: float, texture: np.ndarray,
                   T_world_obj=None, origin_m=(0.0, 0.0)) -> SceneObject:
    """A rectangle in its frame's z = 0 plane, from ``origin_m`` to origin + (width, height),
    textured so that the image's top-left is at the origin, columns along +x and rows along +y
    (OpenCV's board convention: the printed side faces -z)."""
    x0, y0 = origin_m
    vertices = np.array([[x0, y0, 0.0], [x0 + width_m, y0, 0.0],
                         [x0 + width_m, y0 + height_m, 0.0], [x0, y0 + height_m, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    return SceneObject(name, mesh, np.eye(4) if T_world_obj is None else T_world_obj,
                       texture=np.asarray(texture), uv=uv)


# -- the depth error of a D435 -------------------------------------------------------------
@dataclass(frozen=True)
class DepthNoise:
    """Stereo depth error like a D435's.

    Intel's RMS formula for active stereo, σ_z = z² · subpixel / (f · baseline), with subpixel
    0.08, f ≈ 450 px (848 wide, 87° field) and baseline 50 mm, gives σ_z ≈ 0.0036 m⁻¹ · z²
    (0.9 mm at 0.5 m). The error is spatially correlated over the stereo matching window
    (``correlation_px``). Holes: random dropouts, pixels at depth jumps (occlusion shadows and
    mixed pixels the sensor invalidates), grazing surfaces, and anything closer than the
    minimum range. Finally depth is quantised at the depth unit (1 mm by default), as the z16
    stream is."""

    sigma_per_m2: float = 0.0036
    correlation_px: float = 1.0
    dropout_fraction: float = 0.01
    edge_jump_m: float = 0.01
    edge_dropout_prob: float = 0.5
    grazing_cos: float = 0.15
    min_depth_m: float = 0.28
    max_depth_m: float = 3.0
    depth_unit_m: float = 0.001

    def apply(self, depth_m: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        valid = depth_m > 0
        white = rng.standard_normal(depth_m.shape)
        if self.correlation_px > 0:
            white = ndimage.gaussian_filter(white, self.correlation_px)
            white /= white.std() or 1.0  # keep σ_z as stated after smoothing
        noisy = depth_m + white * self.sigma_per_m2 * depth_m ** 2
        drop = rng.random(depth_m.shape) < self.dropout_fraction
        jump = ndimage.maximum_filter(depth_m, 3) - ndimage.minimum_filter(np.where(valid, depth_m, np.inf), 3)
        drop |= (jump > self.edge_jump_m) & (rng.random(depth_m.shape) < self.edge_dropout_prob)
        drop |= cos_incidence < self.grazing_cos
        drop |= (depth_m < self.min_depth_m) | (depth_m > self.max_depth_m)
        quantised = np.round(noisy / self.depth_unit_m) * self.depth_unit_m
        return np.where(valid & ~drop, quantised, 0.0).astype(np.float32)


# -- the renderer -------------------------------------------------------------------------
@dataclass
class Rendering:
    """A rendered frame plus what only a simulation knows: the noise-free depth and, per pixel,
    the index of the object seen (-1 for none)."""

    frame: RGBDFrame
    depth_true_m: np.ndarray
    object_index: np.ndarray


def pixel_rays(intrinsics: Intrinsics, scale: int = 1, window: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """Unnormalised ray directions (x, y, 1) in the camera frame, row-major over the pixels of
    ``window`` (rows r0:r1, columns c0:c1; default the whole image); pixel centres at integer
    coordinates (RealSense and OpenCV). With ``scale`` > 1, a scale × scale grid of sub-pixel
    rays per pixel, grouped per pixel."""
    k = intrinsics
    r0, r1, c0, c1 = window or (0, k.height, 0, k.width)
    offsets = (np.arange(scale) + 0.5) / scale - 0.5
    u = np.arange(c0, c1)[:, None] + offsets[None, :]  # (W, s)
    v = np.arange(r0, r1)[:, None] + offsets[None, :]  # (H, s)
    uu = np.broadcast_to(u[None, None, :, :], (r1 - r0, scale, c1 - c0, scale))
    vv = np.broadcast_to(v[:, :, None, None], (r1 - r0, scale, c1 - c0, scale))
    # Group the sub-pixel rays per pixel: (H, W, s, s).
    uu, vv = uu.transpose(0, 2, 1, 3), vv.transpose(0, 2, 1, 3)
    x = ((uu - k.ppx) / k.fx).ravel()
    y = ((vv - k.ppy) / k.fy).ravel()
    return np.stack([x, y, np.ones_like(x)], axis=1)


class Renderer:
    """Ray-casts a list of scene objects from a pinhole camera. Rebuild (cheap) when objects
    move: ``Renderer(objects).render(...)``."""

    def __init__(self, objects: list[SceneObject]):
        if not objects:
            raise ValueError("nothing to render: the scene has no objects")
        self.objects = objects
        meshes = [o.mesh.copy().apply_transform(o.T_world_obj) for o in objects]
        counts = np.array([len(m.faces) for m in meshes])
        self._face_object = np.repeat(np.arange(len(objects)), counts)
        self._face_start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self._world = trimesh.util.concatenate(meshes)
        self._intersector = _Intersector(self._world)

    def cast(self, T_world_cam: np.ndarray, rays_cam: np.ndarray):
        """First hits of camera-frame rays: (ray index, face index, hit point in the world,
        all unit ray directions in the world)."""
        R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
        directions = np.einsum("ij,kj->ik", rays_cam, R)
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        origins = np.ascontiguousarray(np.broadcast_to(t, directions.shape))  # embree is slow on stride-0 views
        first = self._intersector.intersects_first(origins, directions)
        rays = np.flatnonzero(first >= 0)
        faces = first[rays]
        # Hit points in double precision on the hit triangle's plane (embree works in float32).
        normals = self._world.face_normals[faces]
        v0 = self._world.triangles[faces, 0]
        d = directions[rays]
        dist = np.einsum("ij,ij->i", v0 - t, normals) / np.einsum("ij,ij->i", d, normals)
        return rays, faces, t + d * dist[:, None], directions

    def _albedo(self, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Per-hit BGR colour: the object's colour or its texture at the hit's uv."""
        obj = self._face_object[faces]
        albedo = np.array([o.color_bgr for o in self.objects], dtype=float)[obj]
        for i, o in enumerate(self.objects):
            if o.texture is None:
                continue
            sel = np.flatnonzero(obj == i)
            if sel.size == 0:
                continue
            local_faces = faces[sel] - self._face_start[i]
            tri = self._world.triangles[faces[sel]]
            bary = trimesh.triangles.points_to_barycentric(tri, points[sel])
            uv = np.einsum("nk,nkj->nj", bary, o.uv[o.mesh.faces[local_faces]])
            albedo[sel] = _sample(o.texture, uv)
        return albedo

    def render(self, intrinsics: Intrinsics, T_world_cam: np.ndarray, *, noise: DepthNoise | None = None,
               rng: np.random.Generator | None = None, supersample: int = 1, timestamp_s: float = 0.0,
               ambient: float = 0.35, color_noise: float = 2.0) -> Rendering:
        """Render one aligned RGB-D frame. ``supersample`` > 1 anti-aliases the colour image
        (s² rays per pixel); depth always comes from the pixel-centre ray."""
        T_world_cam = np.asarray(T_world_cam, dtype=float)
        rng = np.random.default_rng() if rng is None else rng
        H, W = intrinsics.height, intrinsics.width
        window = self._window(intrinsics, T_world_cam)
        r0, r1, c0, c1 = window
        h, w = r1 - r0, c1 - c0
        rays, faces, points, directions = self.cast(T_world_cam, pixel_rays(intrinsics, 1, window))
        depth, cos_inc, index = np.zeros(h * w), np.zeros(h * w), np.full(h * w, -1)
        depth[rays] = (points - T_world_cam[:3, 3]) @ T_world_cam[:3, 2]
        cos_inc[rays] = np.abs(np.einsum("ij,ij->i", self._world.face_normals[faces], directions[rays]))
        index[rays] = self._face_object[faces]
        hits = (rays, faces, points, directions) if supersample == 1 else None
        color_w = self._shade(intrinsics, T_world_cam, supersample, ambient, window, hits)
        color = np.zeros((H, W, 3))
        depth_true, cos_full, index_full = np.zeros((H, W), np.float32), np.zeros((H, W)), np.full((H, W), -1)
        color[r0:r1, c0:c1] = color_w
        depth_true[r0:r1, c0:c1] = depth.reshape(h, w)
        cos_full[r0:r1, c0:c1] = cos_inc.reshape(h, w)
        index_full[r0:r1, c0:c1] = index.reshape(h, w)
        color = np.clip(color + rng.normal(0.0, color_noise, color.shape), 0, 255).astype(np.uint8)
        depth_out = depth_true if noise is None else noise.apply(depth_true, cos_full, rng)
        return Rendering(RGBDFrame(color, depth_out, intrinsics, timestamp_s), depth_true, index_full)

    def _window(self, intrinsics: Intrinsics, T_world_cam: np.ndarray) -> tuple[int, int, int, int]:
        """The image rectangle the scene can cover (all of it when a vertex is behind the
        camera): rays outside it would miss, so they are not cast."""
        local = (self._world.vertices - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
        if np.any(local[:, 2] <= 1e-6):
            return 0, intrinsics.height, 0, intrinsics.width
        u = intrinsics.fx * local[:, 0] / local[:, 2] + intrinsics.ppx
        v = intrinsics.fy * local[:, 1] / local[:, 2] + intrinsics.ppy
        c0, c1 = (int(np.clip(x, 0, intrinsics.width)) for x in (np.floor(u.min()), np.ceil(u.max()) + 1))
        r0, r1 = (int(np.clip(x, 0, intrinsics.height)) for x in (np.floor(v.min()), np.ceil(v.max()) + 1))
        if r1 <= r0 or c1 <= c0:
            return 0, 1, 0, 1  # nothing in view: cast one ray
        return r0, r1, c0, c1

    def _shade(self, intrinsics: Intrinsics, T_world_cam: np.ndarray, supersample: int,
               ambient: float, window, hits=None) -> np.ndarray:
        """Headlight Lambertian shading of the window, averaged over the sub-pixel rays
        (``hits``: the pixel-centre cast, reused when there is no supersampling)."""
        r0, r1, c0, c1 = window
        h, w, s2 = r1 - r0, c1 - c0, supersample ** 2
        if hits is None:
            hits = self.cast(T_world_cam, pixel_rays(intrinsics, supersample, window))
        rays, faces, points, directions = hits
        cos_inc = np.abs(np.einsum("ij,ij->i", self._world.face_normals[faces], directions[rays]))
        shade = ambient + (1.0 - ambient) * cos_inc
        color = np.zeros((h * w * s2, 3))
        color[rays] = self._albedo(faces, points) * shade[:, None]
        return color.reshape(h, w, s2, 3).mean(axis=2)


def _sample(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a grey or BGR texture at uv (0..1, v down) -> (n, 3) BGR."""
    tex = texture if texture.ndim == 3 else texture[:, :, None]
    h, w = tex.shape[:2]
    cols = np.clip(uv[:, 0] * w - 0.5, 0, w - 1)
    rows = np.clip(uv[:, 1] * h - 0.5, 0, h - 1)
    out = np.stack([ndimage.map_coordinates(tex[:, :, c].astype(float), [rows, cols], order=1, mode="nearest")
                    for c in range(tex.shape[2])], axis=1)
    return np.repeat(out, 3, axis=1) if out.shape[1] == 1 else out


# -- the bench as the camera sees it ------------------------------------------------------
def look_at(eye_m, target_m, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam of a camera at ``eye_m`` looking at ``target_m`` (OpenCV axes: z forward,
    y down, so the world's ``up`` is up in the image)."""
    eye, target = np.asarray(eye_m, float), np.asarray(target_m, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: the viewing direction is parallel to 'up'")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def d435_color_intrinsics(width: int = 848, height: int = 480) -> Intrinsics:
    """A D435i colour stream's pinhole (69° x 42° field), scaled to the resolution."""
    fx = (width / 2) / np.tan(np.radians(69.4) / 2)
    return Intrinsics(width, height, fx, fx, (width - 1) / 2, (height - 1) / 2)


TABLE_BGR = (120.0, 135.0, 150.0)
CUBE_BGR = (205.0, 215.0, 225.0)  # pale silicone
JAW_BGR = (60.0, 60.0, 70.0)  # dark PLA


def table(size_m: float = 1.2, thickness_m: float = 0.02) -> SceneObject:
    """The table top, its upper face at world z = 0."""
    T = np.eye(4)
    T[2, 3] = -thickness_m / 2
    return box("table", (size_m, size_m, thickness_m), T, TABLE_BGR)


def cube(T_world_cube: np.ndarray, side_m: float = 0.05) -> SceneObject:
    return box("cube", (side_m,) * 3, T_world_cube, CUBE_BGR)


def jaw_pair(T_world_tool: np.ndarray, gap_m: float, face_m: float = 0.020, thickness_m: float = 0.008,
             finger_length_m: float = 0.06) -> list[SceneObject]:
    """The two PLA jaws and their fingers around the tool centre: the jaws close along the
    tool's x axis, their square faces ``gap_m`` apart, and the fingers run up the tool's -z
    (towards the wrist)."""
    if gap_m <= 0:
        raise ValueError(f"jaw gap must be positive, got {gap_m} m")
    parts = []
    for sign, side in ((1.0, "+"), (-1.0, "-")):
        offset = np.eye(4)
        offset[0, 3] = sign * (gap_m + thickness_m) / 2
        parts.append(box(f"jaw{side}", (thickness_m, face_m, face_m), T_world_tool @ offset, JAW_BGR))
        finger = offset.copy()
        finger[2, 3] = -(face_m + finger_length_m) / 2
        parts.append(box(f"finger{side}", (thickness_m, face_m, finger_length_m), T_world_tool @ finger, JAW_BGR))
    return parts

"""Markerless pose of the silicone cube from an aligned RGB-D frame.

The paper tracked the cube with ViSP, which is not on PyPI. This does what ViSP's depth tracker
does for a box, with numpy, OpenCV and scipy: deproject the depth, find the table plane by
RANSAC, keep the points above it, initialise from their centroid and ``cv2.minAreaRect``, and
refine with ``scipy.optimize.least_squares`` on the box's signed distance with a robust loss.
The arm's points are masked out (``ArmMask``: its links, gripper and jaws in the camera frame,
from forward kinematics and the hand-eye result; ``hardware.arm_geometry`` builds it), and
while the cube is squeezed only the faces the jaws do not touch are fitted: the touched faces
are indented and would pull the fit. When the free faces seen span fewer than two axes (the
hand hides the rest) or pin its rotation loosely, the cube is fitted standing on the table
plane (3 degrees of freedom), by each point's range along its ray.

The vectorised RANSAC and the box signed distance with its Jacobian are written here because
no installed library offers them for a few thousand points at camera rate (Open3D's plane
segmentation would add a 300 MB dependency for ten lines).

All poses are in the camera frame, metres: ``T_cam_cube`` maps cube-frame points (origin at
the cube's centre, axes along its edges) to the camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from itertools import product
from typing import Sequence

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from hardware.interfaces import HardwareError, Intrinsics, RGBDFrame

CUBE_SIDE_M = 0.050
EDGE_BAND_M = 0.005
#: A six-degree-of-freedom fit whose rotation the points pin down more loosely than this (formal
#: standard deviation) is redone standing on the table: a third of the tracking goal (1°), where
#: every free cube in view of the bench sits near 0.08°.
ROTATION_SD_LIMIT_DEG = 1.0 / 3


class TrackingLost(HardwareError):
    """The cube could not be found (no table plane, no points above it, or a fit that does not
    explain the points)."""


@dataclass(frozen=True)
class JawBox:
    """A jaw as a box in the camera frame (centre and axes of ``T_cam_jaw``)."""

    T_cam_jaw: np.ndarray
    half_extents_m: tuple[float, float, float]


@dataclass(frozen=True)
class ArmMask:
    """The arm in the camera frame, already inflated by the mask's margin: oriented boxes,
    cylinders (along their own z) and spheres, and the jaw boxes (not inflated) whose touched
    cube faces are left out of the fit. ``hardware.arm_geometry`` builds it from the URDF and
    the arm's joints; ``from_jaws`` from jaw boxes alone."""

    box_R: np.ndarray  # (nb, 3, 3) columns: the box's axes in the camera frame
    box_t: np.ndarray  # (nb, 3)
    box_half_m: np.ndarray  # (nb, 3)
    cyl_R: np.ndarray  # (nc, 3, 3)
    cyl_t: np.ndarray  # (nc, 3)
    cyl_radius_m: np.ndarray  # (nc,)
    cyl_half_length_m: np.ndarray  # (nc,)
    sphere_t: np.ndarray  # (ns, 3)
    sphere_radius_m: np.ndarray  # (ns,)
    jaws: tuple[JawBox, ...] = ()

    @classmethod
    def from_shapes(cls, shapes, margin_m: float, jaws: Sequence[JawBox] = ()) -> "ArmMask":
        """From ``(kind, size, T_cam_shape)`` triples (URDF sizes: box full extents, cylinder
        (radius, length), sphere (radius,)), each inflated by ``margin_m``."""
        by = {"box": [], "cylinder": [], "sphere": []}
        for kind, size, T in shapes:
            if kind not in by:
                raise ValueError(f"arm mask: unknown shape kind {kind!r}")
            by[kind].append((np.asarray(size, float), np.asarray(T, float)))
        box, cyl, sph = by["box"], by["cylinder"], by["sphere"]
        return cls(_rotations(box), _origins(box), np.array([s / 2 + margin_m for s, _ in box]).reshape(-1, 3),
                   _rotations(cyl), _origins(cyl), np.array([s[0] + margin_m for s, _ in cyl]),
                   np.array([s[1] / 2 + margin_m for s, _ in cyl]),
                   _origins(sph), np.array([s[0] + margin_m for s, _ in sph]), tuple(jaws))

    @classmethod
    def from_jaws(cls, jaws: Sequence[JawBox], margin_m: float) -> "ArmMask":
        """The jaws alone (no arm model): each jaw box inflated by ``margin_m``."""
        return cls.from_shapes([("box", 2 * np.asarray(j.half_extents_m), j.T_cam_jaw) for j in jaws],
                               margin_m, jaws)

    def on_arm(self, points: np.ndarray) -> np.ndarray:
        """True for the points inside any (inflated) shape. Shapes whose bounding sphere misses
        the points' bounding sphere are skipped, so only the links near the cube cost time."""
        hit = np.zeros(len(points), bool)
        if len(points) == 0:
            return hit
        lo, hi = points.min(axis=0), points.max(axis=0)
        centre, reach = (lo + hi) / 2, np.linalg.norm(hi - lo) / 2
        near = np.linalg.norm(self.box_t - centre, axis=1) < reach + np.linalg.norm(self.box_half_m, axis=1)
        if near.any():
            local = _in_frames(points, self.box_R[near], self.box_t[near])
            hit |= np.any(np.all(np.abs(local) < self.box_half_m[near], axis=2), axis=1)
        near = np.linalg.norm(self.cyl_t - centre, axis=1) < reach + np.hypot(self.cyl_radius_m, self.cyl_half_length_m)
        if near.any():
            local = _in_frames(points, self.cyl_R[near], self.cyl_t[near])
            radial2 = local[..., 0] ** 2 + local[..., 1] ** 2
            hit |= np.any((radial2 < self.cyl_radius_m[near] ** 2)
                          & (np.abs(local[..., 2]) < self.cyl_half_length_m[near]), axis=1)
        for c, r in zip(self.sphere_t, self.sphere_radius_m):
            hit |= np.einsum("pi,pi->p", points - c, points - c) < r * r
        return hit


def _in_frames(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points (n, 3) in each of k frames (R (k, 3, 3), t (k, 3)) -> (n, k, 3), by one matrix
    product (R^T (p - t) = R^T p - R^T t for every frame at once)."""
    k = len(R)
    axes = R.transpose(1, 0, 2).reshape(3, 3 * k)  # columns: the frames' axes, frame after frame
    offsets = np.einsum("ki,kij->kj", t, R).reshape(3 * k)
    return (points @ axes - offsets).reshape(len(points), k, 3)


def _rotations(items) -> np.ndarray:
    return np.array([T[:3, :3] for _, T in items]).reshape(-1, 3, 3)


def _origins(items) -> np.ndarray:
    return np.array([T[:3, 3] for _, T in items]).reshape(-1, 3)


@dataclass(frozen=True)
class Plane:
    """n · p + d = 0 in the camera frame, n pointing to the camera's side (up from the table)."""

    normal: np.ndarray
    d: float

    def height(self, points: np.ndarray) -> np.ndarray:
        return points @ self.normal + self.d


@dataclass(frozen=True)
class CubePose:
    T_cam_cube: np.ndarray
    residual_rms_m: float  # of the points within 3 f_scale of the fitted surface
    inlier_fraction: float
    n_points: int
    plane: Plane
    masked_faces: tuple[str, ...]  # faces left out because a jaw touches them, e.g. ("+x", "-x")
    faces_fitted: tuple[str, ...] = ()  # faces with enough points in the fit, e.g. ("+y", "+z")
    fit: str = "free"  # "free": all six degrees of freedom; "on_table": standing on the table plane (3)


# -- geometry helpers ----------------------------------------------------------------------
@lru_cache(maxsize=8)
def _normalised_rays(intrinsics: Intrinsics, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """x/z and y/z of the subsampled pixels (undistorted when the intrinsics have coefficients)."""
    v, u = np.mgrid[0:intrinsics.height:stride, 0:intrinsics.width:stride]
    xy = intrinsics.normalised(np.stack([u.ravel(), v.ravel()], axis=1))
    return xy[:, 0].reshape(u.shape), xy[:, 1].reshape(u.shape)


def deproject(frame: RGBDFrame, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points of the valid depth pixels on a stride grid, and their flat indices
    in that grid (for image-space operations)."""
    x, y = _normalised_rays(frame.intrinsics, stride)
    z = frame.depth_m[::stride, ::stride]
    valid = np.flatnonzero(z.ravel() > 0)
    zf = z.ravel()[valid].astype(np.float64)
    return np.stack([x.ravel()[valid] * zf, y.ravel()[valid] * zf, zf], axis=1), valid


def box_distance(points_box: np.ndarray, half_m: float) -> np.ndarray:
    """Signed distance of box-frame points to a cube of half side ``half_m`` (no gradient)."""
    q = np.abs(points_box) - half_m
    return np.sqrt(np.einsum("ij,ij->i", *(np.maximum(q, 0.0),) * 2)) + np.minimum(q.max(axis=1), 0.0)


def ray_box_residual(points_cam: np.ndarray, T_cam_box: np.ndarray, half_m: float) -> np.ndarray:
    """Residuals of camera-frame points to a cube at ``T_cam_box`` as a depth camera errs: each
    pixel's ray is exact and only its range is noisy, so a point whose ray meets the cube is
    off by its range minus the range at which the ray enters the cube (slab test); a point
    whose ray misses the cube keeps its distance to the surface (``box_distance``). The
    nearest-surface distance alone would treat the range noise as isotropic: at the cube's
    outline, where rays graze a face, it lets noisy points sit beyond the face's edge or
    behind the next face cheaply, and biases the outline, which alone fixes the cube along a
    face seen without its neighbours."""
    R, t = T_cam_box[:3, :3], T_cam_box[:3, 3]
    range_m = np.linalg.norm(points_cam, axis=1)
    direction = (points_cam / np.maximum(range_m, 1e-12)[:, None]) @ R  # rays in the box frame
    origin = -t @ R  # the camera's centre in the box frame
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / direction
        t_lo, t_hi = (-half_m - origin) * inverse, (half_m - origin) * inverse
    t_enter = np.nan_to_num(np.minimum(t_lo, t_hi), nan=-np.inf).max(axis=1)
    t_exit = np.nan_to_num(np.maximum(t_lo, t_hi), nan=np.inf).min(axis=1)
    residual = box_distance((points_cam - t) @ R, half_m)
    hit = (t_enter <= t_exit) & (t_enter > 0)
    residual[hit] = (range_m - t_enter)[hit]
    return residual


def box_sdf(points_box: np.ndarray, half_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance of box-frame points to a cube of half side ``half_m`` and its gradient."""
    q = np.abs(points_box) - half_m
    outside = np.maximum(q, 0.0)
    out_norm = np.linalg.norm(outside, axis=1)
    qmax = q.max(axis=1)
    sdf = out_norm + np.minimum(qmax, 0.0)
    sign = np.sign(points_box)
    grad = np.where(out_norm[:, None] > 0, outside / np.maximum(out_norm, 1e-12)[:, None], 0.0)
    inside = out_norm == 0
    if inside.any():
        axis = q[inside].argmax(axis=1)
        g = np.zeros((inside.sum(), 3))
        g[np.arange(len(axis)), axis] = 1.0
        grad[inside] = g
    return sdf, grad * sign


@lru_cache(maxsize=1)
def _cube_symmetries() -> np.ndarray:
    """The 24 rotations that map a cube onto itself."""
    mats = []
    for perm in ([0, 1, 2], [1, 2, 0], [2, 0, 1], [0, 2, 1], [2, 1, 0], [1, 0, 2]):
        for signs in product((1, -1), repeat=3):
            M = np.zeros((3, 3))
            M[[0, 1, 2], perm] = signs
            if np.linalg.det(M) > 0:
                mats.append(M)
    return np.array(mats)


def closest_symmetric(R: np.ndarray, R_reference: np.ndarray) -> np.ndarray:
    """Of the 24 equivalent orientations of a cube, the one closest to ``R_reference``."""
    candidates = R @ _cube_symmetries()
    traces = np.einsum("kij,ij->k", candidates, R_reference)
    return candidates[int(np.argmax(traces))]


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# -- the table plane ----------------------------------------------------------------------
def fit_plane_ransac(points: np.ndarray, rng: np.random.Generator, *, threshold_m: float = 0.003,
                     iterations: int = 200, sample_size: int = 3000) -> tuple[Plane, np.ndarray]:
    """The dominant plane (the table) by RANSAC on a subsample, refined by least squares on its
    inliers among all points. Returns the plane and the inlier mask over ``points``."""
    if len(points) < 50:
        raise TrackingLost(f"only {len(points)} depth points: nothing to find a table in")
    sub = points[rng.choice(len(points), min(sample_size, len(points)), replace=False)]
    tri = sub[rng.integers(0, len(sub), (iterations, 3))]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-9
    normals, tri = normals[ok] / norms[ok, None], tri[ok]
    d = -np.einsum("ij,ij->i", normals, tri[:, 0])
    counts = (np.abs(sub @ normals.T + d) < threshold_m).sum(axis=0)
    best = int(np.argmax(counts))
    plane = Plane(normals[best], float(d[best]))
    for _ in range(2):  # least-squares refinement on the inliers
        plane, inliers = _refit_plane(points, plane, threshold_m)
    return plane, inliers


def _refit_plane(points: np.ndarray, plane: Plane, threshold_m: float) -> tuple[Plane, np.ndarray]:
    inliers = np.abs(plane.height(points)) < threshold_m
    if inliers.sum() < 3:
        raise TrackingLost("the table plane has no inliers")
    P = points[inliers]
    centre = P.mean(axis=0)
    normal = np.linalg.svd(P - centre, full_matrices=False)[2][2]
    if normal @ centre > 0:  # point the normal to the camera (at the origin)
        normal = -normal
    return Plane(normal, float(-normal @ centre)), inliers


# -- the tracker --------------------------------------------------------------------------
class CubeTracker:
    """Tracks the cube frame to frame. The first frame (or after ``reset``) initialises from
    the points above the table; later frames start from the previous pose and only look near it.

    ``reference_R_cam_cube`` resolves the cube's 24-fold symmetry on initialisation (the face
    labels +x, -x, … must stay on the same physical faces); by default the cube's z is the
    table normal and x is the image's x projected onto the table.
    """

    def __init__(self, side_m: float = CUBE_SIDE_M, *, stride: int = 2, max_points: int = 3000,
                 min_height_m: float = 0.004, f_scale_m: float = 0.0015, jaw_margin_m: float = 0.004,
                 min_face_points: int = 30, reference_R_cam_cube: np.ndarray | None = None, seed: int = 0):
        if side_m <= 0 or stride < 1 or max_points < 50:
            raise ValueError(f"bad tracker settings: side {side_m} m, stride {stride}, max_points {max_points}")
        self.half_m = side_m / 2
        self.stride, self.max_points = stride, max_points
        self.min_height_m, self.f_scale_m, self.jaw_margin_m = min_height_m, f_scale_m, jaw_margin_m
        self.min_face_points = min_face_points
        self.reference_R = reference_R_cam_cube
        self.rng = np.random.default_rng(seed)
        self.previous: CubePose | None = None

    def reset(self) -> None:
        self.previous = None

    def track(self, frame: RGBDFrame, jaws: Sequence[JawBox] = (), arm: ArmMask | None = None) -> CubePose:
        """The cube's pose in this frame. ``arm``: the arm (links, gripper, jaws) in the camera
        frame, whose points are left out; or only ``jaws``, masked with ``jaw_margin_m``."""
        if arm is None:
            arm = ArmMask.from_jaws(jaws, self.jaw_margin_m)
        if self.previous is None:
            plane, cube_pts, T0 = self._initialise(frame, arm)
        else:
            plane, cube_pts, T0 = self._follow(frame, arm)
        cube_pts, masked = self._drop_touched_faces(cube_pts, T0, arm.jaws)
        if len(cube_pts) < 30:
            raise TrackingLost(f"only {len(cube_pts)} cube points above the table")
        if len(cube_pts) > self.max_points:
            cube_pts = cube_pts[self.rng.choice(len(cube_pts), self.max_points, replace=False)]
        pose = self._refine(cube_pts, T0, plane, masked)
        self.previous = pose
        return pose

    def _above(self, points: np.ndarray, plane: Plane) -> np.ndarray:
        height = plane.height(points)
        return (height > self.min_height_m) & (height < 4 * self.half_m)

    def _initialise(self, frame: RGBDFrame, arm: ArmMask):
        """Whole image on the stride grid: RANSAC table, largest blob above it (the arm's points
        left out: a hand near the cube would merge with it), minAreaRect."""
        points, grid_index = deproject(frame, self.stride)
        plane = fit_plane_ransac(points, self.rng)[0]
        above = self._above(points, plane)
        candidates = np.flatnonzero(above)
        above[candidates[arm.on_arm(points[candidates])]] = False
        cube_pts = points[self._largest_blob(frame, grid_index, above)]
        return plane, cube_pts, self._initial_pose(cube_pts, plane)

    def _follow(self, frame: RGBDFrame, arm: ArmMask):
        """From the previous pose: the table refitted on a random pixel sample (it is static),
        the cube's points at full resolution in the image box around its previous pose."""
        T0 = self.previous.T_cam_cube
        x, y = _normalised_rays(frame.intrinsics, 1)
        flat = self.rng.integers(0, x.size, 6000)
        sample = _points(frame.depth_m.ravel()[flat], x.ravel()[flat], y.ravel()[flat])
        plane, inliers = _refit_plane(sample, self.previous.plane, 0.004)
        if inliers.mean() < 0.3:  # the camera or the table moved: start again
            plane = fit_plane_ransac(deproject(frame, self.stride)[0], self.rng)[0]
        rows, cols = _image_box(T0, self.half_m + 0.01, frame.intrinsics)
        pts = _points(frame.depth_m[rows, cols].ravel(), x[rows, cols].ravel(), y[rows, cols].ravel())
        pts = pts[self._above(pts, plane)]
        pts = pts[box_sdf(_box_frame(pts, T0), self.half_m)[0] < 0.012]
        return plane, pts[~arm.on_arm(pts)], T0

    def _largest_blob(self, frame: RGBDFrame, grid_index: np.ndarray, above: np.ndarray) -> np.ndarray:
        """Indices (into the points) of the largest image-connected region above the table."""
        shape = frame.depth_m[::self.stride, ::self.stride].shape
        mask = np.zeros(shape[0] * shape[1], np.uint8)
        mask[grid_index[above]] = 1
        mask = cv2.morphologyEx(mask.reshape(shape), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n < 2:
            raise TrackingLost("nothing stands on the table (no point above it)")
        biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        if stats[biggest, cv2.CC_STAT_AREA] < 30:
            raise TrackingLost("nothing stands on the table (no region of 30 points above it)")
        return np.flatnonzero(above & (labels.ravel()[grid_index] == biggest))

    def _initial_pose(self, pts: np.ndarray, plane: Plane) -> np.ndarray:
        """Cube standing on the table: z = table normal, yaw and centre from the minimum-area
        rectangle of the points projected onto the table."""
        if len(pts) < 30:
            raise TrackingLost(f"only {len(pts)} points above the table")
        n = plane.normal
        e1 = np.cross(n, [0.0, 1.0, 0.0]) if abs(n[1]) < 0.9 else np.cross(n, [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        flat = np.stack([pts @ e1, pts @ e2], axis=1)
        (cx, cy), _, angle = cv2.minAreaRect(flat.astype(np.float32))
        a = np.radians(angle)
        x = np.cos(a) * e1 + np.sin(a) * e2
        R = np.stack([x, np.cross(n, x), n], axis=1)
        foot = cx * e1 + cy * e2 - plane.d * n  # on the plane
        T = np.eye(4)
        T[:3, :3] = closest_symmetric(R, self._reference(plane))
        # minAreaRect of the visible faces is biased toward the camera; the fit removes it.
        T[:3, 3] = foot + self.half_m * n
        return T

    def _reference(self, plane: Plane) -> np.ndarray:
        if self.reference_R is not None:
            return self.reference_R
        n = plane.normal
        x = np.array([1.0, 0.0, 0.0]) - n[0] * n
        x /= np.linalg.norm(x)
        return np.stack([x, np.cross(n, x), n], axis=1)

    def touched_faces(self, T_cam_cube: np.ndarray, jaws: Sequence[JawBox]) -> tuple[str, ...]:
        """The faces of the cube at ``T_cam_cube`` that a jaw presses on (its centre within its
        half thickness plus ``jaw_margin_m`` of the surface), e.g. ("+x", "-x")."""
        faces = []
        for jaw in jaws:
            c = _box_frame(jaw.T_cam_jaw[None, :3, 3], T_cam_cube)
            if box_sdf(c, self.half_m)[0][0] > min(jaw.half_extents_m) + self.jaw_margin_m:
                continue  # a finger or a jaw clear of the cube
            axis = int(np.argmax(np.abs(c[0])))
            faces.append(("+" if c[0, axis] > 0 else "-") + "xyz"[axis])
        return tuple(dict.fromkeys(faces))  # a jaw's pad and stem touch the same face

    def _drop_touched_faces(self, pts: np.ndarray, T0: np.ndarray, jaws: Sequence[JawBox]):
        """Leave out the points of the faces a jaw presses on (nearest face, at the pose T0).
        Points within ``EDGE_BAND_M`` of a face's edge stay: they belong to the free faces as
        much as to the touched one, and along the squeeze only those edges locate the cube."""
        touched = self.touched_faces(T0, jaws)
        if not touched:
            return pts, ()
        local = _box_frame(pts, T0)
        q = np.sort(np.abs(local) - self.half_m, axis=1)
        interior = q[:, 1] < -EDGE_BAND_M  # the second-nearest face is not within the band
        labels = np.where(interior, _face_labels(local), "")
        return pts[~np.isin(labels, touched)], touched

    def _refine(self, pts: np.ndarray, T0: np.ndarray, plane: Plane, masked) -> CubePose:
        """Robust least squares over a pose increment (rotation vector, translation) applied in
        the cube frame: T = T0 · exp(δ). Refitted standing on the table when it does not converge,
        explains too few points, or sees free faces along fewer than two axes."""
        local0 = _box_frame(pts, T0)

        def transform(x):
            R = Rotation.from_rotvec(x[:3]).as_matrix()
            return (local0 - x[3:]) @ R  # R^T (p - t) for row vectors

        def residuals(x):
            return box_distance(transform(x), self.half_m)

        def jacobian(x):
            p = transform(x)
            _, g = box_sdf(p, self.half_m)
            # d p / d ω ≈ [p]_x, d p / d τ ≈ -R^T (first order in the increment)
            R = Rotation.from_rotvec(x[:3]).as_matrix()
            return np.hstack([np.cross(g, p), -g @ R.T])

        sol = least_squares(residuals, np.zeros(6), jac=jacobian, loss="soft_l1",
                            f_scale=self.f_scale_m, x_scale=np.array([0.05, 0.05, 0.05, 0.003, 0.003, 0.003]),
                            xtol=1e-8, ftol=1e-8, max_nfev=40, tr_solver="lsmr")
        if not sol.success and sol.status <= 0:  # six unknowns the points do not pin down
            return self._refine_on_table(pts, T0, plane, masked)
        dT = np.eye(4)
        dT[:3, :3] = Rotation.from_rotvec(sol.x[:3]).as_matrix()
        dT[:3, 3] = sol.x[3:]
        T = T0 @ dT
        T[:3, :3] = closest_symmetric(T[:3, :3], T0[:3, :3])
        try:
            inliers, rms = self._inliers(sol.fun)
        except TrackingLost:  # a fit gone astray along what the points do not fix
            return self._refine_on_table(pts, T0, plane, masked)
        fitted = self._faces_fitted(_box_frame(pts[inliers], T), masked, T, plane)
        if len({f[1] for f in fitted}) < 2 or _formal_sd(sol.jac, rms, 3)[0] > ROTATION_SD_LIMIT_DEG:
            # e.g. a sliver of the top beside the gripper "fixes" the tilt: the table does it better
            return self._refine_on_table(pts, T0, plane, masked)
        return CubePose(T, rms, float(inliers.mean()), len(pts), plane, tuple(masked), fitted, "free")

    def _refine_on_table(self, pts: np.ndarray, T0: np.ndarray, plane: Plane, masked) -> CubePose:
        """The fit with the cube standing on the table (its face nearest the table on the plane):
        only its turn about the table normal and its place on the table are fitted. For when the
        visible faces span fewer than two axes: one face alone fixes only its own plane, and the
        height and tilt the free fit would then take from the face's outline (the pixels at the
        arm's and the cube's silhouettes) come here from the table's thousands of points. The
        cube rests on the table while it is probed (the jaws close horizontally, above it)."""
        T_seat = _seated(T0, plane, self.half_m)
        n = plane.normal
        up = int(np.argmax(np.abs(T_seat[:3, :3].T @ n)))
        e1 = T_seat[:3, (up + 1) % 3]
        e2 = np.cross(n, e1)

        def pose(x) -> np.ndarray:
            T = np.eye(4)
            T[:3, :3] = Rotation.from_rotvec(x[0] * n).as_matrix() @ T_seat[:3, :3]
            T[:3, 3] = T_seat[:3, 3] + x[1] * e1 + x[2] * e2
            return T

        def surface(x):
            return box_distance(_box_frame(pts, pose(x)), self.half_m)

        def along_rays(x):  # here the outline alone fixes the cube along the face seen: no bias there
            return ray_box_residual(pts, pose(x), self.half_m)

        # the nearest-surface distance first (smooth: it finds the basin), then the range residual,
        # flat inside a face's outline, from there
        sol = None
        for residuals in (surface, along_rays):
            sol = least_squares(residuals, np.zeros(3) if sol is None else sol.x, loss="soft_l1", f_scale=self.f_scale_m,
                                x_scale=np.array([0.05, 0.003, 0.003]), xtol=1e-8, ftol=1e-8, max_nfev=60)
        if not sol.success and sol.status <= 0:
            raise TrackingLost(f"the cube fit on the table did not converge: {sol.message}")
        T = pose(sol.x)
        inliers, rms = self._inliers(sol.fun)
        local = _box_frame(pts[inliers], T)
        fitted = self._faces_fitted(local, masked, T, plane)
        # the side points fitted, the jaws' edge strips included: the strips of a pressed face
        # locate the cube along the squeeze, and their outline across it (the fit here needs no
        # face's tilt, which the strips would not give)
        side_points = int(np.sum(np.char.find(_face_labels(local), "xyz"[up]) < 0))
        if side_points < self.min_face_points:
            labels, counts = np.unique(_face_labels(local), return_counts=True)
            detail = ", ".join(f"{f} {c}" for f, c in zip(labels, counts)) or "none"
            raise TrackingLost(f"too little of the cube is visible to fit: fewer than {self.min_face_points} points on "
                               f"the side faces (free, or the jaws' edge strips), even with the cube standing on the table (points per face: {detail}; "
                               f"pressed by the jaws: {', '.join(masked) or 'none'})")
        return CubePose(T, rms, float(inliers.mean()), len(pts), plane, tuple(masked), fitted, "on_table")

    def _inliers(self, residuals: np.ndarray) -> tuple[np.ndarray, float]:
        """The points the fitted box explains (within 3 f_scale) and their RMS distance."""
        r = np.abs(residuals)
        inliers = r < 3 * self.f_scale_m
        if inliers.mean() < 0.5:
            raise TrackingLost(f"the box explains only {inliers.mean():.0%} of the points above the table")
        return inliers, float(np.sqrt(np.mean(r[inliers] ** 2)))

    def _faces_fitted(self, local: np.ndarray, masked, T_cam_cube: np.ndarray, plane: Plane) -> tuple[str, ...]:
        """The free faces ("+x", …) with at least ``min_face_points`` fitted points. The edge
        strips kept of the faces the jaws press on do not count: they locate the cube along
        the squeeze, but do not fix a face's plane. Nor does the face on the table, which no
        camera above it sees: points it gets are a side face's, below a box fitted too high."""
        down = T_cam_cube[:3, :3].T @ -plane.normal
        axis = int(np.argmax(np.abs(down)))
        bottom = ("+" if down[axis] > 0 else "-") + "xyz"[axis]
        labels, counts = np.unique(_face_labels(local), return_counts=True)
        return tuple(str(f) for f, c in zip(labels, counts)
                     if c >= self.min_face_points and f not in masked and f != bottom)


def _formal_sd(jac: np.ndarray, rms_m: float, n_rotation: int) -> tuple[float, float]:
    """The largest formal standard deviations (deg, m) of a fit's rotation and translation
    unknowns (the first ``n_rotation`` columns are radians, the rest metres), from the
    Gauss-Newton covariance rms² (JᵀJ)⁻¹ of the (robustly weighted) Jacobian at the solution."""
    info = np.asarray(jac.T @ jac, float)
    try:
        sd = np.sqrt(np.abs(np.diag(np.linalg.inv(info)))) * rms_m
    except np.linalg.LinAlgError:
        return np.inf, np.inf
    return float(np.degrees(sd[:n_rotation].max())), float(sd[n_rotation:].max())


def _seated(T: np.ndarray, plane: Plane, half_m: float) -> np.ndarray:
    """The pose nearest T with the cube's face nearest the table lying on the plane."""
    R = T[:3, :3]
    k = int(np.argmax(np.abs(R.T @ plane.normal)))
    axis = R[:, k] * np.sign(R[:, k] @ plane.normal)
    align = Rotation.align_vectors(plane.normal[None, :], axis[None, :])[0].as_matrix()
    out = np.eye(4)
    out[:3, :3] = align @ R
    out[:3, 3] = T[:3, 3] - (plane.height(T[:3, 3]) - half_m) * plane.normal
    return out


def _points(z: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    ok = z > 0
    z = z[ok].astype(np.float64)
    return np.stack([x[ok] * z, y[ok] * z, z], axis=1)


def _image_box(T_cam_box: np.ndarray, half_m: float, k: Intrinsics) -> tuple[slice, slice]:
    """Row and column slices of the image box around a cube (inflated to ``half_m``)."""
    corners = np.array(list(product((-half_m, half_m), repeat=3))) @ T_cam_box[:3, :3].T + T_cam_box[:3, 3]
    if np.any(corners[:, 2] <= 0):
        raise TrackingLost("the cube's previous pose is behind the camera")
    u = k.fx * corners[:, 0] / corners[:, 2] + k.ppx
    v = k.fy * corners[:, 1] / corners[:, 2] + k.ppy
    c0, c1 = int(np.clip(np.floor(u.min()), 0, k.width)), int(np.clip(np.ceil(u.max()) + 1, 0, k.width))
    r0, r1 = int(np.clip(np.floor(v.min()), 0, k.height)), int(np.clip(np.ceil(v.max()) + 1, 0, k.height))
    if c1 <= c0 or r1 <= r0:
        raise TrackingLost("the cube's previous pose is out of the image")
    return slice(r0, r1), slice(c0, c1)


def _box_frame(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return (points - T[:3, 3]) @ T[:3, :3]


def _face_labels(local: np.ndarray) -> np.ndarray:
    """The nearest face ("+x", "-y", …) of each cube-frame point (largest coordinate)."""
    axis = np.argmax(np.abs(local), axis=1)
    positive = local[np.arange(len(local)), axis] > 0
    return np.char.add(np.where(positive, "+", "-"), np.array(list("xyz"))[axis])

"""Eye-to-hand calibration: where the fixed camera is in the arm's base frame.

A ChArUco board is held by the gripper. At each of ≥ 10 arm poses, chosen by ``choose_poses``
to be well conditioned (rotations about diverse axes, the board seen whole and facing the
camera, every pose reachable), the board is detected (``cv2.aruco.CharucoDetector``,
``board.matchImagePoints``, ``cv2.solvePnP``) and the tool pose is read back from the joints.
``cv2.calibrateHandEye`` with the inverted forward kinematics (eye-to-hand) gives the camera
pose T_base_cam; a joint least-squares refinement of T_base_cam and the board's pose on the
tool (T_tool_board) on the corners' reprojection errors then uses every corner with its proper
weight (the closed-form methods weight each view's PnP pose equally, and PnP is poorest along
the viewing ray). The residuals say how well the chain closes: reprojection in pixels, and
the rotation / translation disagreement between the arm's and the camera's view of the board.

Poses are 4 × 4 matrices ``T_a_b`` (points from b to a), metres.
"""

from __future__ import annotations

import datetime as _dt
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from labcore.core import atomic

from hardware.interfaces import Arm, Camera, CalibrationError, Intrinsics
from hardware.render import SceneObject, textured_plane

CALIBRATION_VERSION = 1
MIN_POSES = 10
MIN_CORNERS = 8  # per view, for a PnP pose worth using
SUBPIX_HALF_WINDOW = 5


# -- the board ----------------------------------------------------------------------------
@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares along x (columns) and y (rows), their side and the markers'
    side in metres, and the ArUco dictionary's OpenCV name. The default fits a gripper: 7 × 5
    squares of 20 mm (140 × 100 mm)."""

    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.020
    marker_m: float = 0.015
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise ValueError(f"a ChArUco board needs ≥ 3 × 3 squares, got {self.squares_x} × {self.squares_y}")
        if not 0 < self.marker_m < self.square_m:
            raise ValueError(f"marker side {self.marker_m} m must be positive and below the square's {self.square_m} m")
        if not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r}")

    def board(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, dictionary)

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    @property
    def centre_m(self) -> np.ndarray:
        """The board's centre in its own frame (origin at the outer corner of the first square)."""
        return np.array([self.size_m[0] / 2, self.size_m[1] / 2, 0.0])

    def image(self, px_per_square: int = 80, margin_squares: float = 0.5) -> np.ndarray:
        """The printable board with a white margin (as ``cv2.aruco.CharucoBoard.generateImage``)."""
        margin = int(round(margin_squares * px_per_square))
        size = (self.squares_x * px_per_square + 2 * margin, self.squares_y * px_per_square + 2 * margin)
        return self.board().generateImage(size, marginSize=margin, borderBits=1)

    def scene_object(self, T_world_board: np.ndarray, px_per_square: int = 80,
                     margin_squares: float = 0.5) -> SceneObject:
        """The board as a textured plane for the renderer (printed side towards the board's -z)."""
        margin_m = margin_squares * self.square_m
        w, h = self.size_m
        return textured_plane("charuco", w + 2 * margin_m, h + 2 * margin_m,
                              self.image(px_per_square, margin_squares), T_world_board,
                              origin_m=(-margin_m, -margin_m))


@dataclass(frozen=True)
class BoardView:
    """One detection: the ChArUco corners found (pixels, their ids, their board-frame points)
    and the board pose by PnP with its reprojection RMS. For a RealSense colour stream with
    inverse Brown-Conrady distortion the pixels are the undistorted (ideal pinhole) ones."""

    corners_px: np.ndarray  # (n, 2)
    ids: np.ndarray  # (n,)
    object_points_m: np.ndarray  # (n, 3)
    T_cam_board: np.ndarray
    reprojection_rms_px: float


def _camera(intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's camera matrix and distortion. RealSense's inverse Brown-Conrady model is not
    OpenCV's: for it the corners are undistorted first (``_ideal_pixels``) and OpenCV sees an
    ideal pinhole."""
    if intrinsics.model == "inverse_brown_conrady":
        return intrinsics.matrix(), np.zeros(5)
    return intrinsics.matrix(), np.asarray(intrinsics.coeffs, dtype=float)


def _ideal_pixels(pixels: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    if intrinsics.model != "inverse_brown_conrady" or not any(intrinsics.coeffs):
        return pixels
    xy = intrinsics.normalised(pixels.reshape(-1, 2))
    return (xy * [intrinsics.fx, intrinsics.fy] + [intrinsics.ppx, intrinsics.ppy]).reshape(pixels.shape).astype(pixels.dtype)


def detect_board(image_bgr: np.ndarray, intrinsics: Intrinsics, spec: BoardSpec = BoardSpec()) -> BoardView | None:
    """Find the board and its pose; None when fewer than MIN_CORNERS corners are seen."""
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
        raise ValueError(f"detect_board wants a BGR image, got shape {image_bgr.shape}")
    board = spec.board()
    gray = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    if ids is None or len(ids) < MIN_CORNERS:
        return None
    # A wider sub-pixel window than the detector's own: the saddle points of 20-px squares
    # are located better from 11 x 11 pixels than from 7 x 7.
    corners = cv2.cornerSubPix(gray, corners.astype(np.float32).reshape(-1, 1, 2), (SUBPIX_HALF_WINDOW,) * 2, (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-3))
    obj, img = board.matchImagePoints(_ideal_pixels(corners, intrinsics), ids)
    K, dist = _camera(intrinsics)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    obj, img = obj.reshape(-1, 3), img.reshape(-1, 2)  # OpenCV 4 gives (n, 1, k), OpenCV 5 (n, k)
    projected, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - img) ** 2, axis=1))))
    return BoardView(img, ids.ravel(), obj, _pose(rvec, tvec), rms)


def draw_detection(image_bgr: np.ndarray, view: BoardView | None, intrinsics: Intrinsics,
                   spec: BoardSpec = BoardSpec()) -> np.ndarray:
    """A copy of the image with the corners found, their ids and the board's axes drawn (for
    the app to show while calibrating)."""
    out = image_bgr.copy()
    if view is None:
        cv2.putText(out, "no board", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 255), 2)
        return out
    cv2.aruco.drawDetectedCornersCharuco(out, view.corners_px.reshape(-1, 1, 2).astype(np.float32),
                                         view.ids.reshape(-1, 1), (0, 255, 0))
    K, dist = _camera(intrinsics)
    rvec = cv2.Rodrigues(view.T_cam_board[:3, :3])[0]
    cv2.drawFrameAxes(out, K, dist, rvec, view.T_cam_board[:3, 3], 2 * spec.square_m)
    cv2.putText(out, f"{len(view.ids)} corners, {view.reprojection_rms_px:.2f} px", (10, 30),
                cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 255, 0), 2)
    return out


def _pose(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float))[0]
    T[:3, 3] = np.asarray(tvec, float).ravel()
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def rotation_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """The angle of the rotation between two poses."""
    return float(np.degrees(Rotation.from_matrix(T_a[:3, :3].T @ T_b[:3, :3]).magnitude()))


# -- choosing the arm poses ---------------------------------------------------------------
def board_in_view(T_cam_board: np.ndarray, intrinsics: Intrinsics, spec: BoardSpec = BoardSpec(), *,
                  max_tilt_deg: float = 50.0, margin_px: float = 15.0) -> bool:
    """True when the whole board is in the image (with a margin) and its printed side (-z)
    faces the camera within ``max_tilt_deg``."""
    w, h = spec.size_m
    outline = np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]], float)
    pts = outline @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]
    if np.any(pts[:, 2] <= 0.05):
        return False
    centre = T_cam_board[:3, :3] @ spec.centre_m + T_cam_board[:3, 3]
    if T_cam_board[:3, 2] @ centre / np.linalg.norm(centre) < np.cos(np.radians(max_tilt_deg)):
        return False
    K, dist = _camera(intrinsics)
    px, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, dist)
    px = px.reshape(-1, 2)
    return bool(np.all((px >= margin_px) & (px <= [intrinsics.width - 1 - margin_px, intrinsics.height - 1 - margin_px])))


def _candidate_board_poses(rng, count, intrinsics, spec, distance_m, tilt_deg, roll_deg):
    """Board poses in the camera frame: centre in the middle of the image at a distance in
    ``distance_m``, tilted about a random in-plane axis and rolled about its normal."""
    poses = []
    for _ in range(count):
        d = rng.uniform(*distance_m)
        u = rng.uniform(0.3, 0.7) * intrinsics.width
        v = rng.uniform(0.3, 0.7) * intrinsics.height
        centre = d * np.array([(u - intrinsics.ppx) / intrinsics.fx, (v - intrinsics.ppy) / intrinsics.fy, 1.0])
        axis_angle = rng.uniform(0, 2 * np.pi)
        tilt = np.radians(rng.uniform(*tilt_deg)) * np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0])
        R = (Rotation.from_rotvec([0, 0, np.radians(rng.uniform(-roll_deg, roll_deg))])
             * Rotation.from_rotvec(tilt)).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = centre - R @ spec.centre_m
        poses.append(T)
    return poses


def choose_poses(T_base_cam: np.ndarray, T_tool_board: np.ndarray, intrinsics: Intrinsics,
                 reachable: Callable[[np.ndarray], bool], *, spec: BoardSpec = BoardSpec(), n: int = 15,
                 distance_m: tuple[float, float] = (0.40, 0.60), tilt_deg: tuple[float, float] = (15.0, 35.0),
                 roll_deg: float = 40.0, candidates: int = 600, seed: int = 0) -> list[np.ndarray]:
    """``n`` tool poses (T_base_tool) for the calibration, well conditioned: each next pose is
    the reachable candidate whose board orientation differs most from those already chosen
    (so the relative rotations turn about diverse axes), all with the board whole in view and
    facing the camera. ``T_base_cam`` is a rough guess (``rough_camera_pose``); ``reachable``
    answers for a tool pose (inverse kinematics within the limits and the workspace box)."""
    if n < MIN_POSES:
        raise ValueError(f"hand-eye calibration needs ≥ {MIN_POSES} poses, asked for {n}")
    rng = np.random.default_rng(seed)
    T_board_tool = _inv(T_tool_board)
    pool = []
    for T_cam_board in _candidate_board_poses(rng, candidates, intrinsics, spec, distance_m, tilt_deg, roll_deg):
        T_base_tool = T_base_cam @ T_cam_board @ T_board_tool
        if board_in_view(T_cam_board, intrinsics, spec) and reachable(T_base_tool):
            pool.append((T_cam_board, T_base_tool))
    if len(pool) < n:
        raise CalibrationError(f"only {len(pool)} of {candidates} candidate poses are reachable with the board "
                               f"in view; need {n}: move the camera closer to the arm's workspace or widen distance_m")
    rotations = Rotation.from_matrix(np.array([c[:3, :3] for c, _ in pool]))
    chosen = [int(np.argmin(rotations.magnitude()))]  # start from the most frontal view
    min_angle = (rotations.inv() * rotations[chosen[0]]).magnitude()
    while len(chosen) < n:
        k = int(np.argmax(min_angle))
        chosen.append(k)
        min_angle = np.minimum(min_angle, (rotations.inv() * rotations[k]).magnitude())
    return [pool[k][1] for k in chosen]


def rough_camera_pose(T_base_tool: np.ndarray, view: BoardView, T_tool_board: np.ndarray) -> np.ndarray:
    """A first guess of T_base_cam from one view and the board's nominal mount on the tool
    (what ``choose_poses`` needs before the calibration exists)."""
    return T_base_tool @ T_tool_board @ _inv(view.T_cam_board)


def motion_conditioning(T_base_tools: Sequence[np.ndarray]) -> float:
    """How well the poses excite the hand-eye problem: the ratio of the smallest to the largest
    eigenvalue of the scatter of the pairwise relative rotations' axis-angle vectors (0: all
    about one axis, which leaves the problem degenerate; 1: isotropic)."""
    R = Rotation.from_matrix(np.array([T[:3, :3] for T in T_base_tools]))
    i, j = np.triu_indices(len(R), 1)
    v = (R[i].inv() * R[j]).as_rotvec()
    eig = np.linalg.eigvalsh(v.T @ v)
    return float(eig[0] / eig[-1]) if eig[-1] > 0 else 0.0


# -- collecting and solving ---------------------------------------------------------------
@dataclass
class HandEyeSample:
    """One calibration pose: the tool pose from the joints read back after the move, and what
    the camera saw."""

    T_base_tool: np.ndarray
    view: BoardView
    joints_rad: list[float] | None = None


@dataclass
class HandEyeResult:
    T_base_cam: np.ndarray
    T_tool_board: np.ndarray
    method: str  # the closed form the refinement started from
    reprojection_rms_px: float  # of all corners through the whole chain base -> tool -> board -> camera
    per_pose_reprojection_px: list[float]
    per_pose_rotation_deg: list[float]  # disagreement of arm and camera on the board's orientation
    per_pose_translation_mm: list[float]  # … and on its centre's position
    conditioning: float
    closed_form: dict[str, np.ndarray] = field(default_factory=dict)  # method -> its T_base_cam

    def summary(self) -> str:
        return (f"reprojection {self.reprojection_rms_px:.2f} px RMS; arm vs camera on the board: rotation "
                f"{_rms(self.per_pose_rotation_deg):.3f}° RMS (max {max(self.per_pose_rotation_deg):.3f}°), "
                f"translation {_rms(self.per_pose_translation_mm):.2f} mm RMS "
                f"(max {max(self.per_pose_translation_mm):.2f} mm); conditioning {self.conditioning:.2f}")


def _rms(values) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


HAND_EYE_METHODS = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
                    "horaud": cv2.CALIB_HAND_EYE_HORAUD, "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
                    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}


def _closed_form(samples: Sequence[HandEyeSample], method: int) -> np.ndarray:
    """cv2.calibrateHandEye, eye-to-hand: the gripper poses go in inverted (base in the tool
    frame), and the 'camera to gripper' it returns is then the camera in the base frame."""
    T_tool_base = [_inv(s.T_base_tool) for s in samples]
    R, t = cv2.calibrateHandEye([T[:3, :3] for T in T_tool_base], [T[:3, 3] for T in T_tool_base],
                                [s.view.T_cam_board[:3, :3] for s in samples],
                                [s.view.T_cam_board[:3, 3] for s in samples], method=method)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.ravel(t)
    return T


def _board_on_tool(samples: Sequence[HandEyeSample], T_base_cam: np.ndarray) -> np.ndarray:
    """T_tool_board averaged over the poses, given the camera pose."""
    Ys = [_inv(s.T_base_tool) @ T_base_cam @ s.view.T_cam_board for s in samples]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_matrix(np.array([Y[:3, :3] for Y in Ys])).mean().as_matrix()
    T[:3, 3] = np.mean([Y[:3, 3] for Y in Ys], axis=0)
    return T


def _to_params(X, Y):
    return np.concatenate([Rotation.from_matrix(X[:3, :3]).as_rotvec(), X[:3, 3],
                           Rotation.from_matrix(Y[:3, :3]).as_rotvec(), Y[:3, 3]])


def _from_params(p):
    X, Y = np.eye(4), np.eye(4)
    X[:3, :3], X[:3, 3] = Rotation.from_rotvec(p[:3]).as_matrix(), p[3:6]
    Y[:3, :3], Y[:3, 3] = Rotation.from_rotvec(p[6:9]).as_matrix(), p[9:12]
    return X, Y


def _reprojection(samples, intrinsics, X, Y) -> list[np.ndarray]:
    """Per pose, the corners' pixel errors when the board is placed through the arm's chain."""
    K, dist = _camera(intrinsics)
    X_inv = _inv(X)
    out = []
    for s in samples:
        T = X_inv @ s.T_base_tool @ Y
        px, _ = cv2.projectPoints(s.view.object_points_m, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, dist)
        out.append(px.reshape(-1, 2) - s.view.corners_px)
    return out


def calibrate(samples: Sequence[HandEyeSample], intrinsics: Intrinsics, spec: BoardSpec = BoardSpec(), *,
              arm_rotation_deg: float = 0.1, arm_translation_mm: float = 0.5, corner_px: float = 0.3) -> HandEyeResult:
    """The camera pose from the samples. Every closed form of cv2.calibrateHandEye is tried and
    the one whose chain reprojects best starts a maximum-likelihood refinement: T_base_cam,
    T_tool_board and a small correction of each arm pose (its read-back error, RMS
    ``arm_rotation_deg`` / ``arm_translation_mm``) are fitted together to all the corners
    (detection noise ``corner_px``), with a robust loss. Treating the arm as exact instead
    lets its error through unweighted; the closed forms weight each PnP pose equally."""
    if len(samples) < MIN_POSES:
        raise CalibrationError(f"hand-eye calibration needs ≥ {MIN_POSES} poses with the board seen, got {len(samples)}")
    closed = {name: _closed_form(samples, m) for name, m in HAND_EYE_METHODS.items()}

    def cost(X):
        e = np.concatenate(_reprojection(samples, intrinsics, X, _board_on_tool(samples, X)))
        return float(np.mean(np.sum(e ** 2, axis=1)))

    method = min(closed, key=lambda name: cost(closed[name]) if np.all(np.isfinite(closed[name])) else np.inf)
    X0 = closed[method]
    n = len(samples)
    sigma = np.r_[[np.radians(arm_rotation_deg) / np.sqrt(3)] * 3, [arm_translation_mm * 1e-3 / np.sqrt(3)] * 3]

    def residuals(p):
        X, Y = _from_params(p[:12])
        delta = p[12:].reshape(n, 6)
        moved = [_corrected(s, d) for s, d in zip(samples, delta)]
        e = np.concatenate(_reprojection(moved, intrinsics, X, Y)).ravel() / corner_px
        return np.concatenate([e, (delta / sigma).ravel()])

    p0 = np.concatenate([_to_params(X0, _board_on_tool(samples, X0)), np.zeros(6 * n)])
    scale = np.r_[[0.01] * 3, [0.005] * 3, [0.01] * 3, [0.005] * 3, np.tile(sigma, n)]
    sol = least_squares(residuals, p0, loss="soft_l1", f_scale=3.0, x_scale=scale,
                        jac_sparsity=_sparsity(samples))
    X, Y = _from_params(sol.x[:12])
    return _result(samples, intrinsics, spec, X, Y, method, closed)


def _corrected(sample: HandEyeSample, delta: np.ndarray) -> HandEyeSample:
    """The sample with its arm pose corrected by a small (rotation vector, translation)."""
    dT = np.eye(4)
    dT[:3, :3], dT[:3, 3] = Rotation.from_rotvec(delta[:3]).as_matrix(), delta[3:]
    return HandEyeSample(sample.T_base_tool @ dT, sample.view, sample.joints_rad)


def _sparsity(samples: Sequence[HandEyeSample]) -> np.ndarray:
    """Which residuals depend on which parameters: each pose's corners on X, Y and its own
    correction; each correction's prior on itself."""
    n = len(samples)
    rows = [2 * len(s.view.ids) for s in samples]
    S = np.zeros((sum(rows) + 6 * n, 12 + 6 * n), dtype=bool)
    r = 0
    for i, m in enumerate(rows):
        S[r:r + m, :12] = True
        S[r:r + m, 12 + 6 * i:18 + 6 * i] = True
        r += m
    S[r:, 12:] = np.eye(6 * n, dtype=bool)
    return S


def _result(samples, intrinsics, spec, X, Y, method, closed) -> HandEyeResult:
    errors = _reprojection(samples, intrinsics, X, Y)
    c = np.r_[spec.centre_m, 1.0]
    rot, trans = [], []
    for s in samples:
        by_arm, by_camera = s.T_base_tool @ Y, X @ s.view.T_cam_board
        rot.append(rotation_deg(by_arm, by_camera))
        trans.append(float(np.linalg.norm((by_arm @ c - by_camera @ c)[:3]) * 1e3))
    all_e = np.concatenate(errors)
    return HandEyeResult(
        T_base_cam=X, T_tool_board=Y, method=method,
        reprojection_rms_px=float(np.sqrt(np.mean(np.sum(all_e ** 2, axis=1)))),
        per_pose_reprojection_px=[float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))) for e in errors],
        per_pose_rotation_deg=rot, per_pose_translation_mm=trans,
        conditioning=motion_conditioning([s.T_base_tool for s in samples]), closed_form=closed)


def collect_samples(arm: Arm, camera: Camera, tool_poses: Sequence[np.ndarray], intrinsics: Intrinsics,
                    spec: BoardSpec = BoardSpec(), *, speed_fraction: float = 0.2, timeout_s: float = 30.0,
                    settle_s: float = 0.5, on_view: Callable | None = None) -> list[HandEyeSample]:
    """Move to each pose, let the arm settle, grab a frame, detect the board and read the tool
    pose back from the joints (not the command). ``on_view(index, frame, view)`` lets an app
    show each detection (``draw_detection``). Poses where the board is not found are skipped."""
    samples = []
    for k, T in enumerate(tool_poses):
        arm.move_tool(T, speed_fraction=speed_fraction, timeout_s=timeout_s)
        time.sleep(settle_s)
        frame = camera.frame()
        view = detect_board(frame.color_bgr, intrinsics, spec)
        if on_view is not None:
            on_view(k, frame, view)
        if view is not None:
            samples.append(HandEyeSample(arm.tool_pose(), view, [float(q) for q in arm.joint_positions_rad()]))
    if len(samples) < MIN_POSES:
        raise CalibrationError(f"the board was found in only {len(samples)} of {len(tool_poses)} poses; need "
                               f"{MIN_POSES}: check the lighting, the board's print and that it faces the camera")
    return samples


# -- the calibration file -----------------------------------------------------------------
def write_calibration(path: str | Path, result: HandEyeResult, samples: Sequence[HandEyeSample],
                      intrinsics: Intrinsics, spec: BoardSpec = BoardSpec(), *, now: _dt.datetime | None = None) -> Path:
    """Write the versioned calibration file: date, board, intrinsics, every pose with its raw
    detection, the result and its residuals. Written to a temporary file and renamed, so a
    crash never leaves half a file."""
    now = now or _dt.datetime.now(_dt.timezone.utc)
    doc = {
        "kind": "hand-eye", "version": CALIBRATION_VERSION, "date": now.isoformat(),
        "setup": "eye-to-hand (fixed camera, ChArUco board on the tool)",
        "board": {k: getattr(spec, k) for k in ("squares_x", "squares_y", "square_m", "marker_m", "dictionary")},
        "intrinsics": {k: getattr(intrinsics, k) for k in ("width", "height", "fx", "fy", "ppx", "ppy")}
                      | {"coeffs": list(intrinsics.coeffs)},
        "poses": [{"T_base_tool": s.T_base_tool.tolist(), "joints_rad": s.joints_rad,
                   "T_cam_board": s.view.T_cam_board.tolist(), "ids": s.view.ids.tolist(),
                   "corners_px": s.view.corners_px.tolist(),
                   "pnp_reprojection_rms_px": s.view.reprojection_rms_px} for s in samples],
        "result": {"T_base_cam": result.T_base_cam.tolist(), "T_tool_board": result.T_tool_board.tolist(),
                   "start_method": result.method,
                   "closed_form_T_base_cam": {k: v.tolist() for k, v in result.closed_form.items()}},
        "residuals": {"reprojection_rms_px": result.reprojection_rms_px,
                      "per_pose_reprojection_px": result.per_pose_reprojection_px,
                      "per_pose_rotation_deg": result.per_pose_rotation_deg,
                      "per_pose_translation_mm": result.per_pose_translation_mm,
                      "conditioning": result.conditioning},
    }
    path = Path(path)
    atomic.write_text(path, json.dumps(doc, indent=1))  # temp file, fsync, rename
    return path


def load_calibration(path: str | Path, *, max_age_days: float | None = None,
                     now: _dt.datetime | None = None) -> tuple[np.ndarray, dict]:
    """T_base_cam and the whole document; CalibrationError when the file is missing, not a
    hand-eye calibration of this version, or older than ``max_age_days``."""
    path = Path(path)
    if not path.exists():
        raise CalibrationError(f"no hand-eye calibration at {path}: run `python -m labcore calibrate hand-eye`")
    try:
        doc = json.loads(path.read_text())
        kind, version, date = doc["kind"], doc["version"], _dt.datetime.fromisoformat(doc["date"])
        T = np.array(doc["result"]["T_base_cam"], dtype=float)
    except (ValueError, KeyError, TypeError) as exc:
        raise CalibrationError(f"{path} is not a readable hand-eye calibration: {exc}") from exc
    if kind != "hand-eye" or version != CALIBRATION_VERSION:
        raise CalibrationError(f"{path} is a {kind!r} calibration of version {version}; "
                               f"expected 'hand-eye' version {CALIBRATION_VERSION}")
    if T.shape != (4, 4):
        raise CalibrationError(f"{path}: T_base_cam is {T.shape}, not 4 x 4")
    age_days = ((now or _dt.datetime.now(_dt.timezone.utc)) - date).total_seconds() / 86400
    if max_age_days is not None and age_days > max_age_days:
        raise CalibrationError(f"{path} is {age_days:.1f} days old (limit {max_age_days} days): calibrate again")
    return T, doc


def run_calibration(arm: Arm, camera: Camera, intrinsics: Intrinsics, T_base_cam_guess: np.ndarray,
                    T_tool_board_nominal: np.ndarray, reachable: Callable[[np.ndarray], bool],
                    out_path: str | Path, *, spec: BoardSpec = BoardSpec(), n: int = 15,
                    on_view: Callable | None = None, **collect_options) -> HandEyeResult:
    """The whole procedure: choose the poses, visit them, solve, write the file."""
    poses = choose_poses(T_base_cam_guess, T_tool_board_nominal, intrinsics, reachable, spec=spec, n=n)
    samples = collect_samples(arm, camera, poses, intrinsics, spec, on_view=on_view, **collect_options)
    result = calibrate(samples, intrinsics, spec)
    write_calibration(out_path, result, samples, intrinsics, spec)
    return result

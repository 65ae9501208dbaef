"""The cube's pose in the arm's base frame from the camera: the markerless tracker
(``hardware.tracking``) on each frame, with the whole arm (links, gripper and jaws: our URDF's
shapes placed by forward kinematics from the joints read back and the gripper's gap) masked out
through the hand-eye pose ``T_base_cam``. The same code runs on the real bench and on the
twin's rendered frames.

When the arm hides so much of a squeezed cube that no fit can be trusted, the pose of the last
good fit is kept, because the jaws hold the cube still, and the reading says so (``signals``:
``"pose": "held"``, why, and since when); anywhere else a lost cube is an error
(``TrackingLost``), as a pose made up there would steer the arm.
"""

from __future__ import annotations

import math

import numpy as np

from .arm_geometry import ArmGeometry
from .tracking import ArmMask, CubeTracker, TrackingLost

class TrackedCube:
    """``track()`` → T_base_cube (m). ``expect(R_base_cube)`` after the cube was turned: the
    tracker restarts and labels the faces from that orientation (the cube is 24-fold symmetric).

    ``mask_arm=False`` masks only the jaws (the fingers' shapes), as the tracker did before it
    knew the arm: for comparisons, never for measuring."""

    def __init__(self, camera, arm, gripper, T_base_cam: np.ndarray, jaw_side_mm: float,
                 tracker: CubeTracker | None = None, geometry: ArmGeometry | None = None, mask_arm: bool = True):
        self.camera, self.arm, self.gripper = camera, arm, gripper
        self.T_base_cam = np.asarray(T_base_cam, float)
        self.T_cam_base = np.linalg.inv(self.T_base_cam)
        self.tracker = tracker or CubeTracker()
        self.geometry = geometry or ArmGeometry.for_jaw_side(jaw_side_mm)
        self.mask_arm = mask_arm
        self.last = None  # the last CubePose fitted
        self.signals: dict = {}  # how the last returned pose was obtained (the probe logs it)
        self._last_fit_s: float | None = None

    def expect(self, R_base_cube: np.ndarray) -> None:
        self.tracker.reference_R = self.T_cam_base[:3, :3] @ np.asarray(R_base_cube, float)
        self.tracker.reset()
        self.last = None

    def arm_mask(self) -> ArmMask:
        """The arm where its joints and the gripper's gap say it is, in the camera frame."""
        gap_m = self.gripper.read().gap_mm / 1000.0
        if not math.isfinite(gap_m):
            # outside the gap calibration: the gripper is opened past its calibrated travel (the
            # closing stops at the cube or the minimum gap, well inside it), so the fingers are
            # put at the open end of their travel
            gap_m = self.geometry.open_gap_m
        links = self.geometry.link_poses(self.arm.joint_positions_rad(), gap_m)
        mask = self.geometry.mask(self.T_cam_base, links)
        if not self.mask_arm:
            return ArmMask.from_jaws(mask.jaws, self.geometry.margin_m)
        return mask

    def __call__(self) -> np.ndarray:
        frame = self.camera.frame()
        mask = self.arm_mask()
        try:
            self.last = self.tracker.track(frame, arm=mask)
        except TrackingLost as exc:
            return self._held(exc, mask, frame.timestamp_s)
        self._last_fit_s = frame.timestamp_s
        self.signals = {"pose": "fitted", "fit": self.last.fit, "points": self.last.n_points, "residual_rms_mm": 1e3 * self.last.residual_rms_m,
                        "inlier_fraction": self.last.inlier_fraction, "faces_fitted": list(self.last.faces_fitted),
                        "faces_masked": list(self.last.masked_faces)}
        return self.T_base_cam @ self.last.T_cam_cube

    def _held(self, exc: TrackingLost, mask: ArmMask, timestamp_s: float) -> np.ndarray:
        """The last good pose, if the jaws now hold the cube there (two opposite faces touched);
        else the loss is raised."""
        if self.last is None:
            raise exc
        touched = self.tracker.touched_faces(self.last.T_cam_cube, mask.jaws)
        if len(touched) < 2 or len({f[1] for f in touched}) != 1:
            raise TrackingLost(f"{exc} (and the jaws do not hold the cube, so its last pose cannot stand in)") from exc
        self.signals = {"pose": "held", "reason": str(exc), "held_since_s": self._last_fit_s,
                        "faces_touched": list(touched)}
        return self.T_base_cam @ self.last.T_cam_cube

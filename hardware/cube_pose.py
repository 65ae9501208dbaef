"""The cube's pose in the arm's base frame from the camera: the markerless tracker
(``hardware.tracking``) on each frame, the jaws masked out using the arm's forward kinematics,
the gripper's gap and the hand-eye pose ``T_base_cam``. The same code runs on the real bench and
on the twin's rendered frames."""

from __future__ import annotations

import numpy as np

from .tracking import CubeTracker, JawBox

JAW_THICKNESS_M = 0.008
FINGER_LENGTH_M = 0.06


def jaw_boxes(T_cam_tool: np.ndarray, gap_m: float, face_m: float) -> list[JawBox]:
    """The two jaws and their fingers as boxes in the camera frame (closing along tool x,
    fingers up the tool's −z)."""
    boxes = []
    for sign in (1.0, -1.0):
        pad = np.eye(4)
        pad[0, 3] = sign * (gap_m + JAW_THICKNESS_M) / 2
        boxes.append(JawBox(T_cam_tool @ pad, (JAW_THICKNESS_M / 2, face_m / 2, face_m / 2)))
        finger = pad.copy()
        finger[2, 3] = -(face_m + FINGER_LENGTH_M) / 2
        boxes.append(JawBox(T_cam_tool @ finger, (JAW_THICKNESS_M / 2, face_m / 2, FINGER_LENGTH_M / 2)))
    return boxes


class TrackedCube:
    """``track()`` → T_base_cube (m). ``expect(R_base_cube)`` after the cube was turned: the
    tracker restarts and labels the faces from that orientation (the cube is 24-fold symmetric)."""

    def __init__(self, camera, arm, gripper, T_base_cam: np.ndarray, jaw_side_mm: float,
                 tracker: CubeTracker | None = None):
        self.camera, self.arm, self.gripper = camera, arm, gripper
        self.T_base_cam = np.asarray(T_base_cam, float)
        self.T_cam_base = np.linalg.inv(self.T_base_cam)
        self.face_m = jaw_side_mm / 1000.0
        self.tracker = tracker or CubeTracker()
        self.last = None

    def expect(self, R_base_cube: np.ndarray) -> None:
        self.tracker.reference_R = self.T_cam_base[:3, :3] @ np.asarray(R_base_cube, float)
        self.tracker.reset()

    def __call__(self) -> np.ndarray:
        frame = self.camera.frame()
        gap_mm = self.gripper.read().gap_mm
        jaws = jaw_boxes(self.T_cam_base @ self.arm.tool_pose(), gap_mm / 1000.0, self.face_m)
        self.last = self.tracker.track(frame, jaws)
        return self.T_base_cam @ self.last.T_cam_cube

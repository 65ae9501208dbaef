"""The RealSense path through the SDK's own software device: synthetic depth and colour with
known intrinsics and extrinsics go through the syncer and rs.align."""

import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hardware.interfaces import DeviceMissing, Intrinsics
from hardware.realsense import RealSenseCamera, SoftwareD435, sdk_missing_reason

try:  # importorskip would error at collection when the wheel is there but libusb is not
    import pyrealsense2 as rs
    SDK_MISSING = ""
except ImportError as exc:
    rs, SDK_MISSING = None, sdk_missing_reason(exc)
needs_sdk = pytest.mark.skipif(rs is None, reason=f"skipped: {SDK_MISSING}")

W, H = 848, 480
DEPTH_K = Intrinsics(W, H, 425.0, 425.0, 423.5, 239.5)  # the wider depth imager
COLOR_K = Intrinsics(W, H, 612.0, 611.0, 428.0, 245.0)


def extrinsics():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("y", 0.5, degrees=True).as_matrix()
    T[:3, 3] = [0.015, 0.0003, -0.0002]  # colour imager 15 mm from the left depth imager
    return T


def scene_depth_raw():
    """A wall at 0.6 m with a block at 0.45 m in front of it (depth units of 1 mm)."""
    depth = np.full((H, W), 600, np.uint16)
    depth[180:300, 350:470] = 450
    depth[:, :8] = 0  # the D435's invalid band on the left
    return depth


def expected_alignment(depth_raw, T_color_depth):
    """The aligned depth written out for this scene of fronto-parallel planes: from each colour
    pixel, the ray to each plane (nearest first, as the SDK keeps the nearest), back into the
    depth image; the plane is seen there if that depth pixel holds it. The SDK's convention:
    the value is the depth sensor's z."""
    v, u = np.mgrid[0:H, 0:W]
    ray = np.stack([(u - COLOR_K.ppx) / COLOR_K.fx, (v - COLOR_K.ppy) / COLOR_K.fy, np.ones_like(u, float)], axis=-1)
    R, t = T_color_depth[:3, :3], T_color_depth[:3, 3]
    ray_d, origin_d = ray @ R, -R.T @ t  # in the depth frame: p_d = R^T (s ray - t)
    out = np.zeros((H, W))
    for z_mm in sorted(set(np.unique(depth_raw)) - {0}):
        s = (z_mm * 1e-3 - origin_d[2]) / ray_d[..., 2]
        p = origin_d + s[..., None] * ray_d
        ud = np.round(p[..., 0] / p[..., 2] * DEPTH_K.fx + DEPTH_K.ppx).astype(int)
        vd = np.round(p[..., 1] / p[..., 2] * DEPTH_K.fy + DEPTH_K.ppy).astype(int)
        inside = (ud >= 0) & (ud < W) & (vd >= 0) & (vd < H)
        seen = np.zeros((H, W), bool)
        seen[inside] = depth_raw[vd[inside], ud[inside]] == z_mm
        out[(out == 0) & seen] = z_mm
    return out


@pytest.fixture
def camera():
    cam = SoftwareD435(DEPTH_K, COLOR_K, extrinsics())
    yield cam
    cam.close()


@needs_sdk
def test_aligned_depth_matches_the_projection_through_the_extrinsics(camera):
    depth = scene_depth_raw()
    color = np.zeros((H, W, 3), np.uint8)
    color[..., 1] = 90
    for k in range(3):  # the syncer pairs frames once both streams have arrived
        camera.push(depth, color, timestamp_s=k / 30)
    frame = camera.frame(timeout_s=2.0)

    assert frame.depth_m.shape == (H, W) and frame.depth_m.dtype == np.float32
    assert frame.color_bgr.shape == (H, W, 3) and frame.color_bgr[100, 100, 1] == 90
    assert frame.intrinsics == COLOR_K  # read back from the device's colour profile
    assert camera.depth_scale_m == pytest.approx(0.001)
    assert min(abs(frame.timestamp_s - k / 30) for k in range(3)) < 1e-6

    expected = expected_alignment(depth, extrinsics()) * 1e-3
    both = (frame.depth_m > 0) & (expected > 0)
    assert both.mean() > 0.9
    agree = np.abs(frame.depth_m - expected) < 1e-4
    assert agree[both].mean() > 0.99  # edges may differ by a pixel's rounding
    # The block sits in the colour image where the intrinsics and extrinsics put it.
    rows = frame.depth_m[235:245]
    block_cols = np.flatnonzero(np.all(np.abs(rows - 0.45) < 1e-6, axis=0))
    exp_cols = np.flatnonzero(np.all(np.abs(expected[235:245] - 0.45) < 1e-6, axis=0))
    assert abs(block_cols[0] - exp_cols[0]) <= 1 and abs(block_cols[-1] - exp_cols[-1]) <= 1
    assert len(block_cols) > 160  # 120 depth pixels seen by the longer colour lens: not copied through


@needs_sdk
def test_push_checks_the_image_sizes(camera):
    with pytest.raises(ValueError, match="push wants depth"):
        camera.push(np.zeros((10, 10), np.uint16), np.zeros((H, W, 3), np.uint8), 0.0)


@needs_sdk
def test_no_device_is_a_clear_error():
    if len(rs.context().query_devices()) > 0:
        pytest.skip("a RealSense is connected")
    with pytest.raises(DeviceMissing, match="no RealSense device connected"):
        RealSenseCamera()


def test_no_sdk_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import now raises ImportError
    with pytest.raises(DeviceMissing, match="pip install pyrealsense2"):
        RealSenseCamera()


class _WheelWithoutLibusb:
    """A finder that fails ``import pyrealsense2`` as the wheel does on a machine without libusb."""

    def find_spec(self, name, path=None, target=None):
        if name == "pyrealsense2":
            raise ImportError("libusb-1.0.so.0: cannot open shared object file: No such file or directory")
        return None


def test_a_missing_libusb_names_the_system_package(monkeypatch):
    monkeypatch.delitem(sys.modules, "pyrealsense2", raising=False)
    monkeypatch.setattr(sys, "meta_path", [_WheelWithoutLibusb(), *sys.meta_path])
    with pytest.raises(DeviceMissing, match=r"libusb-1\.0\.so\.0.*apt-get install libusb-1\.0-0"):
        RealSenseCamera()


@needs_sdk
@pytest.mark.parametrize("model", ["inverse_brown_conrady", "brown_conrady"])
def test_deprojection_follows_the_sdk_for_both_distortion_models(model):
    k = Intrinsics(W, H, 612.0, 611.0, 428.0, 245.0, (0.12, -0.25, 0.001, -0.0015, 0.1), model)
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = W, H, k.fx, k.fy, k.ppx, k.ppy
    intr.model, intr.coeffs = getattr(rs.distortion, model), list(k.coeffs)
    pixels = np.array([[0.0, 0.0], [847.0, 479.0], [100.5, 400.25], [428.0, 245.0], [700.0, 30.0]])
    ours = k.normalised(pixels)
    sdk = np.array([rs.rs2_deproject_pixel_to_point(intr, [float(u), float(v)], 1.0)[:2] for u, v in pixels])
    assert np.allclose(ours, sdk, atol=2e-5)

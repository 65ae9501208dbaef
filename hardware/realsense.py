"""The Intel RealSense D435i through ``pyrealsense2``: depth aligned to colour at 848 × 480,
intrinsics and depth scale read from the device.

``pyrealsense2`` is imported when a camera is opened, not when this module is, so the rest of
the bench (and CI) works without it; with no package or no device connected the error
(``DeviceMissing``) says what is needed.

``SoftwareD435`` is a RealSense *software device*: frames pushed into it go through the SDK's
own syncer and ``rs.align``, exactly as a camera's do, so the alignment path is tested without
a camera. Note the SDK's convention, kept here: an aligned depth pixel carries the depth
sensor's z of the point it came from (not its z in the colour frame); for a D435i, whose
depth-to-colour rotation is a fraction of a degree, the two differ by well under a millimetre.
"""

from __future__ import annotations

import numpy as np

from hardware.interfaces import DeviceMissing, HardwareError, Intrinsics, RGBDFrame

WIDTH, HEIGHT, FPS = 848, 480, 30


#: The system libraries the SDK's wheel links against but does not ship, with the Debian
#: package that provides each (what a user is told to install when one is missing).
SYSTEM_LIBRARIES = {"libusb-1.0.so.0": "libusb-1.0-0"}


def sdk_missing_reason(exc: ImportError) -> str:
    """What the user must install, from the ImportError of ``import pyrealsense2``: the package
    itself, or a system library the installed wheel cannot load."""
    text = str(exc)
    for library, package in SYSTEM_LIBRARIES.items():
        if library in text:
            return (f"the Intel RealSense SDK (pyrealsense2) is installed but cannot load the system library "
                    f"{library}: install it (Debian/Ubuntu: apt-get install {package})")
    if "cannot open shared object file" in text:
        return f"the Intel RealSense SDK (pyrealsense2) is installed but cannot load a system library: {text}"
    return ("the RealSense camera needs the Intel RealSense SDK's Python package: "
            "pip install pyrealsense2 (wheels for x86-64 and arm64 Linux, Windows, macOS)")


def load_sdk():
    try:
        import pyrealsense2 as rs  # lazy: only a real or software camera needs the SDK
    except ImportError as exc:  # the package, or a library its wheel links (libusb), is missing
        raise DeviceMissing(sdk_missing_reason(exc)) from exc
    return rs


def intrinsics_from_rs(intr) -> Intrinsics:
    model = str(intr.model).rsplit(".", 1)[-1]  # "distortion.inverse_brown_conrady" -> the name
    return Intrinsics(int(intr.width), int(intr.height), float(intr.fx), float(intr.fy),
                      float(intr.ppx), float(intr.ppy), tuple(float(c) for c in intr.coeffs),
                      "brown_conrady" if model == "none" else model)


class _AlignedCamera:
    """Depth aligned to colour from a source of framesets (a pipeline or a software device)."""

    def __init__(self, rs, wait, depth_scale_m: float, intrinsics: Intrinsics):
        self._rs, self._wait = rs, wait
        self._align = rs.align(rs.stream.color)
        self.depth_scale_m = float(depth_scale_m)
        self.intrinsics = intrinsics

    def frame(self, *, timeout_s: float = 2.0) -> RGBDFrame:
        """The next frameset with both streams, aligned by the SDK."""
        ms = max(1, int(timeout_s * 1000))
        try:
            frames = self._wait(ms)
            aligned = self._align.process(frames)
        except RuntimeError as exc:  # the SDK raises RuntimeError on a timeout or a lost device
            raise HardwareError(f"RealSense: no aligned frame within {timeout_s} s ({exc})") from exc
        depth, color = aligned.get_depth_frame(), aligned.get_color_frame()
        if not depth or not color:
            raise HardwareError("RealSense: a frameset without both depth and colour")
        depth_m = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(self.depth_scale_m)
        color_bgr = np.array(np.asanyarray(color.get_data()), dtype=np.uint8, copy=True)
        if depth_m.shape != color_bgr.shape[:2]:
            raise HardwareError(f"RealSense: aligned depth {depth_m.shape} and colour {color_bgr.shape[:2]} differ")
        return RGBDFrame(color_bgr, depth_m, self.intrinsics, color.get_timestamp() / 1000.0)


class RealSenseCamera(_AlignedCamera):
    """A connected D435i (or any RealSense with depth and colour), streaming z16 depth and bgr8
    colour at ``width`` × ``height``; ``serial`` picks one of several cameras."""

    def __init__(self, width: int = WIDTH, height: int = HEIGHT, fps: int = FPS, serial: str | None = None):
        rs = load_sdk()
        serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
        if not serials:
            raise DeviceMissing("no RealSense device connected: plug the D435i into a USB 3 port "
                                "(`rs-enumerate-devices` should list it)")
        if serial is not None and serial not in serials:
            raise DeviceMissing(f"RealSense {serial} is not connected; connected: {', '.join(serials)}")
        config = rs.config()
        if serial is not None:
            config.enable_device(serial)
        config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        config.enable_stream(rs.stream.color, width, height, rs.format.bgr8, fps)
        self._pipeline = rs.pipeline()
        try:
            profile = self._pipeline.start(config)
        except RuntimeError as exc:
            raise DeviceMissing(f"the RealSense would not start {width}x{height} at {fps} fps: {exc}") from exc
        depth_scale = profile.get_device().first_depth_sensor().get_depth_scale()
        color_intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        super().__init__(rs, self._pipeline.wait_for_frames, depth_scale, intrinsics_from_rs(color_intr))

    def close(self) -> None:
        self._pipeline.stop()


class SoftwareD435(_AlignedCamera):
    """A software RealSense with a depth and a colour sensor of the given intrinsics and the
    depth-to-colour extrinsics ``T_color_depth`` (metres). ``push`` a raw z16 depth image and a
    BGR image with one timestamp; ``frame`` returns them synced and aligned by the SDK."""

    def __init__(self, depth_intrinsics: Intrinsics, color_intrinsics: Intrinsics,
                 T_color_depth: np.ndarray = np.eye(4), depth_unit_m: float = 0.001, fps: int = FPS):
        rs = load_sdk()
        self._device = rs.software_device()
        self._depth_sensor = self._device.add_sensor("Depth")
        self._color_sensor = self._device.add_sensor("Color")
        self._depth_profile = self._depth_sensor.add_video_stream(
            _video_stream(rs, rs.stream.depth, rs.format.z16, 2, depth_intrinsics, fps, uid=0))
        self._color_profile = self._color_sensor.add_video_stream(
            _video_stream(rs, rs.stream.color, rs.format.bgr8, 3, color_intrinsics, fps, uid=1))
        self._depth_sensor.add_read_only_option(rs.option.depth_units, depth_unit_m)
        extrinsics = rs.extrinsics()
        extrinsics.rotation = [float(x) for x in np.asarray(T_color_depth)[:3, :3].T.ravel()]  # column-major
        extrinsics.translation = [float(x) for x in np.asarray(T_color_depth)[:3, 3]]
        self._depth_profile.register_extrinsics_to(self._color_profile, extrinsics)
        self._device.create_matcher(rs.matchers.default)
        self._syncer = rs.syncer()
        for sensor, profile in ((self._depth_sensor, self._depth_profile), (self._color_sensor, self._color_profile)):
            sensor.open(profile)
            sensor.start(self._syncer)
        self._sizes = {"depth": (depth_intrinsics.height, depth_intrinsics.width),
                       "color": (color_intrinsics.height, color_intrinsics.width)}
        self._count = 0
        # Intrinsics and depth scale read back from the device, as for a real camera.
        scale = self._depth_sensor.get_option(rs.option.depth_units)
        super().__init__(rs, self._wait_for_both, scale,
                         intrinsics_from_rs(self._color_profile.as_video_stream_profile().get_intrinsics()))

    def push(self, depth_raw: np.ndarray, color_bgr: np.ndarray, timestamp_s: float) -> None:
        depth_raw = np.ascontiguousarray(depth_raw, dtype=np.uint16)
        color_bgr = np.ascontiguousarray(color_bgr, dtype=np.uint8)
        if depth_raw.shape != self._sizes["depth"] or color_bgr.shape != (*self._sizes["color"], 3):
            raise ValueError(f"push wants depth {self._sizes['depth']} uint16 and colour {self._sizes['color']} x 3, "
                             f"got {depth_raw.shape} and {color_bgr.shape}")
        rs = self._rs
        for sensor, profile, pixels, bpp in ((self._depth_sensor, self._depth_profile, depth_raw, 2),
                                             (self._color_sensor, self._color_profile, color_bgr, 3)):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = pixels, bpp, bpp * pixels.shape[1]
            f.timestamp, f.frame_number = timestamp_s * 1000.0, self._count
            f.domain = rs.timestamp_domain.hardware_clock
            f.profile = profile.as_video_stream_profile()
            if bpp == 2:
                f.depth_units = self.depth_scale_m
            sensor.on_video_frame(f)
        self._count += 1

    def _wait_for_both(self, timeout_ms: int):
        """The syncer hands out what it has; wait until a frameset holds both streams."""
        while True:
            frames = self._syncer.wait_for_frames(timeout_ms)
            if frames.size() >= 2:
                return frames

    def close(self) -> None:
        for sensor in (self._depth_sensor, self._color_sensor):
            sensor.stop()
            sensor.close()


def _video_stream(rs, kind, fmt, bpp: int, intrinsics: Intrinsics, fps: int, uid: int):
    intr = rs.intrinsics()
    intr.width, intr.height = intrinsics.width, intrinsics.height
    intr.fx, intr.fy, intr.ppx, intr.ppy = intrinsics.fx, intrinsics.fy, intrinsics.ppx, intrinsics.ppy
    intr.model = getattr(rs.distortion, intrinsics.model) if any(intrinsics.coeffs) else rs.distortion.none
    intr.coeffs = list(intrinsics.coeffs)
    stream = rs.video_stream()
    stream.type, stream.index, stream.uid = kind, 0, uid
    stream.width, stream.height, stream.fps, stream.bpp, stream.fmt = intrinsics.width, intrinsics.height, fps, bpp, fmt
    stream.intrinsics = intr
    return stream

"""The robot's cameras: the base RealSense D435i (pyrealsense2, depth aligned to colour) and the tip camera, read
through OpenCV from a capture device, a video stream or a file.

The paper's tip camera is an AKK BA2, an analog camera: its picture reaches the computer through a USB video
grabber, which OpenCV opens as a device. Frames are resized to the configured size (320x240, what the detector and
the servo were tuned on) and, given the lens's distortion, undistorted.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from perception.camera import Intrinsics
from robot.errors import HardwareUnavailable
from robot.interfaces import Clock, RGBDFrame, TipFrame
from robot.transforms import FloatArray

log = logging.getLogger(__name__)


def rgbd_frame(
    color_rgb: NDArray[np.uint8],
    depth_raw: NDArray[np.uint16],
    depth_scale_m: float,
    intrinsics: Intrinsics,
    T_base_camera: FloatArray,
    time_s: float,
) -> RGBDFrame:
    """An ``RGBDFrame`` from a colour image and depth aligned to it in the sensor's units (``depth_scale_m``
    metres each; 0 where the sensor has no depth, and 0 it stays)."""
    h, w = intrinsics.height_px, intrinsics.width_px
    if color_rgb.shape != (h, w, 3) or depth_raw.shape != (h, w):
        raise ValueError(
            f"colour {color_rgb.shape} and depth {depth_raw.shape} must both be {w}x{h}, the intrinsics' size"
        )
    depth_m = depth_raw.astype(np.float32) * np.float32(depth_scale_m)
    return RGBDFrame(
        np.ascontiguousarray(color_rgb, np.uint8), depth_m, intrinsics, np.asarray(T_base_camera, float), time_s
    )


@dataclass(frozen=True)
class RealSenseConfig:
    serial: str | None = None
    """The camera's serial number; None: the only one connected."""
    width_px: int = 640
    height_px: int = 480
    fps: int = 30
    exposure_ms: float | None = None
    """Fixed exposure of the colour sensor (0.1 ms steps, as its firmware takes it); None: auto exposure. The paper
    chose the exposure for outdoor light by experiment."""
    timeout_ms: int = 2000


def _realsense() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise HardwareUnavailable(
            "pyrealsense2 is not installed: pip install 'detect2grasp[hardware]' (or pyrealsense2)"
        ) from exc
    return rs


class RealSenseCamera:
    """The base camera. ``pose`` gives the colour optical frame in base_link when a frame is captured (from the
    pan-tilt unit's angles and the URDF, see robot/hardware/backend.py)."""

    def __init__(self, config: RealSenseConfig, pose: Callable[[], FloatArray], clock: Clock) -> None:
        rs = _realsense()
        serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
        if not serials:
            raise HardwareUnavailable(
                "no RealSense camera is connected: check its USB 3 cable (a USB 2 port is too slow)"
            )
        if config.serial is not None and config.serial not in serials:
            raise HardwareUnavailable(
                f"no RealSense camera with serial {config.serial}; connected: {', '.join(serials)}"
            )
        self.config, self._pose, self._clock = config, pose, clock
        cfg = rs.config()
        if config.serial is not None:
            cfg.enable_device(config.serial)
        cfg.enable_stream(rs.stream.color, config.width_px, config.height_px, rs.format.rgb8, config.fps)
        cfg.enable_stream(rs.stream.depth, config.width_px, config.height_px, rs.format.z16, config.fps)
        self._pipeline = rs.pipeline()
        profile = self._pipeline.start(cfg)
        device = profile.get_device()
        self._depth_scale = float(device.first_depth_sensor().get_depth_scale())
        if config.exposure_ms is not None:
            color_sensor = device.first_color_sensor()
            color_sensor.set_option(rs.option.enable_auto_exposure, 0)
            color_sensor.set_option(rs.option.exposure, max(1.0, round(config.exposure_ms * 10)))
        i = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self._intrinsics = Intrinsics(int(i.width), int(i.height), float(i.fx), float(i.fy), float(i.ppx), float(i.ppy))
        self._align = rs.align(rs.stream.color)

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def capture(self) -> RGBDFrame:
        frames = self._align.process(self._pipeline.wait_for_frames(self.config.timeout_ms))
        color = np.asanyarray(frames.get_color_frame().get_data()).copy()
        depth = np.asanyarray(frames.get_depth_frame().get_data()).copy()
        return rgbd_frame(color, depth, self._depth_scale, self._intrinsics, self._pose(), self._clock.now())

    def close(self) -> None:
        self._pipeline.stop()


@dataclass(frozen=True)
class TipCameraConfig:
    source: str = "0"
    """A capture device (its number, as in /dev/video0, or its path), a stream URL or a video file."""
    width_px: int = 320
    height_px: int = 240
    rate_hz: float = 30.0
    """The camera's frame rate; a video file is played at it."""
    hfov_deg: float = 100.0
    """The horizontal field of view, for the intrinsics until the camera is calibrated."""
    intrinsics_px: tuple[float, float, float, float] | None = None
    """(fx, fy, cx, cy) at width_px x height_px from a calibration; None: from hfov_deg, centred."""
    distortion: tuple[float, ...] | None = None
    """OpenCV's lens distortion (k1, k2, p1, p2[, k3]) fitted with ``intrinsics_px`` (``hardware calibrate-tip``
    prints both). Given, every frame is undistorted before anyone sees it, so the pipeline's pinhole model holds
    out to the corners; the camera's intrinsics are then those of the undistorted frame (``undistortion``)."""
    loop: bool = False
    """A video file starts again at its end (for demos); otherwise its last frame stays the latest."""

    def __post_init__(self) -> None:
        if self.rate_hz <= 0 or self.width_px <= 0 or self.height_px <= 0:
            raise ValueError("the tip camera's rate and size must be above 0")
        if self.distortion is not None:
            if len(self.distortion) not in (4, 5):
                raise ValueError(f"distortion takes 4 or 5 numbers (k1, k2, p1, p2[, k3]), got {len(self.distortion)}")
            if self.intrinsics_px is None:
                raise ValueError("distortion needs the intrinsics_px it was fitted with (hardware calibrate-tip)")


def undistortion(
    K: Intrinsics, distortion: Sequence[float]
) -> tuple[Intrinsics, tuple[NDArray[np.int16], NDArray[np.uint16]]]:
    """The pinhole camera of a distorted one's undistorted frames, and the maps that make them (``cv2.remap``).
    The frame keeps its size and only pixels the lens saw (OpenCV's ``alpha=0``): no black corners for the
    detector, at the cost of the widest rim."""
    size = (K.width_px, K.height_px)
    dist = np.asarray(distortion, float)
    M_new, _ = cv2.getOptimalNewCameraMatrix(K.K, dist, size, 0.0, size)
    maps = cv2.initUndistortRectifyMap(K.K, dist, None, M_new, size, cv2.CV_16SC2)
    fx, fy, cx, cy = (float(M_new[0, 0]), float(M_new[1, 1]), float(M_new[0, 2]), float(M_new[1, 2]))
    map_xy, map_fine = np.asarray(maps[0], np.int16), np.asarray(maps[1], np.uint16)
    return Intrinsics(K.width_px, K.height_px, fx, fy, cx, cy), (map_xy, map_fine)


class VideoTipCamera:
    """The newest frame of a capture device, stream or file, read on a thread of its own."""

    def __init__(self, config: TipCameraConfig, clock: Clock) -> None:
        self.config, self._clock = config, clock
        source = config.source
        self._is_file = Path(source).is_file()
        self._capture = cv2.VideoCapture(int(source) if source.isdigit() else source)
        if not self._capture.isOpened():
            raise HardwareUnavailable(
                f"the tip camera {source!r} does not open: is the video grabber plugged in (ls /dev/video*), "
                "and not held by another program?"
            )
        if not self._is_file:
            self._capture.set(cv2.CAP_PROP_FPS, config.rate_hz)
        if config.intrinsics_px is not None:
            fx, fy, cx, cy = config.intrinsics_px
            self._intrinsics = Intrinsics(config.width_px, config.height_px, fx, fy, cx, cy)
        else:
            self._intrinsics = Intrinsics.from_horizontal_fov(
                config.width_px, config.height_px, math.radians(config.hfov_deg)
            )
        self._maps: tuple[NDArray[np.int16], NDArray[np.uint16]] | None = None
        if config.distortion is not None:
            self._intrinsics, self._maps = undistortion(self._intrinsics, config.distortion)
        self._lock = threading.Lock()
        self._index = -1
        self._frame: TipFrame | None = None
        self._closed = threading.Event()
        if not self._grab():
            self._capture.release()
            raise HardwareUnavailable(f"the tip camera {source!r} opened but gave no frame")
        self._thread = threading.Thread(target=self._run, name="tip-camera", daemon=True)
        self._thread.start()

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    @property
    def rate_hz(self) -> float:
        return self.config.rate_hz

    def _grab(self) -> bool:
        ok, bgr = self._capture.read()
        if not ok and self._is_file and self.config.loop:
            self._capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, bgr = self._capture.read()
        if not ok:
            return False
        size = (self.config.width_px, self.config.height_px)
        if (bgr.shape[1], bgr.shape[0]) != size:
            bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)
        if self._maps is not None:
            bgr = cv2.remap(bgr, self._maps[0], self._maps[1], cv2.INTER_LINEAR)
        rgb = np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), np.uint8)
        with self._lock:
            self._index += 1
            self._frame = TipFrame(rgb, self._clock.now(), self._index)
        return True

    def _run(self) -> None:
        period, due = 1.0 / self.config.rate_hz, time.monotonic()
        while not self._closed.is_set():
            if self._is_file:  # a device paces itself; a file is played at the camera's rate
                due += period
                time.sleep(max(0.0, due - time.monotonic()))
            if not self._grab():
                if not self._is_file:
                    log.error("the tip camera %r stopped giving frames", self.config.source)
                return

    def latest(self) -> TipFrame:
        with self._lock:
            assert self._frame is not None  # the constructor read one
            return self._frame

    @property
    def closed(self) -> bool:
        return self._closed.is_set()

    def close(self) -> None:
        self._closed.set()
        self._thread.join(timeout=2.0)
        self._capture.release()

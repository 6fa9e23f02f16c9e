"""The real robot as one ``RobotBackend``, from a TOML file that says where each device is.

    [arm]            # robot.hardware.lite6.Lite6Config
    ip = "192.168.1.185"
    max_speed_scale = 0.3
    gripper = "cgpio:0"
    [base_camera]    # robot.hardware.cameras.RealSenseConfig
    exposure_ms = 5.0
    [tip_camera]     # robot.hardware.cameras.TipCameraConfig
    source = "0"
    [pan_tilt]       # robot.hardware.pan_tilt.FixedPanTilt
    pan_rad = 0.0
    tilt_rad = 0.3
    [extrinsics]
    T_camera_correction = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]

Every section and key may be left out (the defaults above are the dataclasses'); an unknown one is an error that
names the keys the section takes. ``T_camera_correction`` is the hand-eye correction of the base camera: its pose
is the URDF's ``base_camera_color_optical`` at the pan-tilt's angles, times this.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from robot.hardware.cameras import RealSenseCamera, RealSenseConfig, TipCameraConfig, VideoTipCamera
from robot.hardware.clock import WallClock
from robot.hardware.lite6 import Lite6Arm, Lite6Config
from robot.hardware.pan_tilt import FixedPanTilt
from robot.interfaces import Clock, PanTilt, RobotBackend
from robot.model import RobotModel
from robot.transforms import FloatArray, is_rigid

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


@dataclass(frozen=True)
class PanTiltConfig:
    pan_rad: float = 0.0
    tilt_rad: float = 0.3


@dataclass(frozen=True)
class HardwareConfig:
    arm: Lite6Config = field(default_factory=Lite6Config)
    base_camera: RealSenseConfig = field(default_factory=RealSenseConfig)
    tip_camera: TipCameraConfig = field(default_factory=TipCameraConfig)
    pan_tilt: PanTiltConfig = field(default_factory=PanTiltConfig)
    T_camera_correction: tuple[tuple[float, ...], ...] = tuple(tuple(row) for row in np.eye(4).tolist())


def _section(cls: type, values: dict[str, Any], name: str) -> Any:
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"[{name}] has no key {', '.join(unknown)}; it takes: {', '.join(sorted(known))}")
    tuples = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    return cls(**tuples)


def load_hardware_config(path: Path) -> HardwareConfig:
    """Read a hardware TOML file (see the module's docstring); errors name the file and what is wrong."""
    try:
        raw = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ValueError(f"no hardware configuration at {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path} is not valid TOML: {exc}") from None
    sections = {
        "arm": Lite6Config,
        "base_camera": RealSenseConfig,
        "tip_camera": TipCameraConfig,
        "pan_tilt": PanTiltConfig,
    }
    unknown = sorted(set(raw) - {*sections, "extrinsics"})
    if unknown:
        raise ValueError(
            f"{path}: no section {', '.join(unknown)}; the sections are {', '.join([*sections, 'extrinsics'])}"
        )
    try:
        parts = {key: _section(cls, raw.get(key, {}), key) for key, cls in sections.items()}
        extrinsics = raw.get("extrinsics", {})
        bad = sorted(set(extrinsics) - {"T_camera_correction"})
        if bad:
            raise ValueError(f"[extrinsics] has no key {', '.join(bad)}; it takes: T_camera_correction")
        T = np.asarray(extrinsics.get("T_camera_correction", np.eye(4)), float)
        if not is_rigid(T):
            raise ValueError(f"[extrinsics] T_camera_correction must be a 4x4 rigid transform, got {T.tolist()}")
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from None
    return HardwareConfig(T_camera_correction=tuple(tuple(row) for row in T.tolist()), **parts)


def base_camera_pose(model: RobotModel, pan_tilt: PanTilt, T_correction: FloatArray) -> Callable[[], FloatArray]:
    """The base camera's colour optical frame in base_link at the pan-tilt's present angles."""

    def pose() -> FloatArray:
        pan, tilt = pan_tilt.angles()
        return model.forward({"camera_pan": pan, "camera_tilt": tilt}, "base_camera_color_optical") @ T_correction

    return pose


def fixed_pan_tilt(config: HardwareConfig) -> FixedPanTilt:
    return FixedPanTilt(config.pan_tilt.pan_rad, config.pan_tilt.tilt_rad)


def open_base_camera(config: HardwareConfig, pan_tilt: PanTilt, clock: Clock) -> RealSenseCamera:
    """The RealSense, its pose from ``pan_tilt``'s angles, the URDF and the configured correction."""
    pose = base_camera_pose(RobotModel.from_urdf(), pan_tilt, np.asarray(config.T_camera_correction, float))
    return RealSenseCamera(config.base_camera, pose, clock)


def build_hardware_backend(config: HardwareConfig) -> RobotBackend:
    """Open every device; if one fails, those already open are closed and the error says which one failed."""
    clock = WallClock()
    pan_tilt = fixed_pan_tilt(config)
    opened: list[Any] = []
    try:
        arm = Lite6Arm.connect(config.arm, clock)
        opened.append(arm)
        base_camera = open_base_camera(config, pan_tilt, clock)
        opened.append(base_camera)
        tip_camera = VideoTipCamera(config.tip_camera, clock)
    except Exception:
        for device in reversed(opened):
            device.close()
        raise
    return RobotBackend(arm, pan_tilt, base_camera, tip_camera, clock, name="lite6")

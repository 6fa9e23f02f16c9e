"""The small interfaces that the pipeline talks to and every backend implements.

The pybullet world (sim/) is one implementation, the real Lite 6, RealSense and tip camera another.
Test doubles live in tests/. All quantities are SI; images are numpy arrays, RGB uint8, H x W x 3.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from perception.camera import Intrinsics
from robot.transforms import FloatArray


@dataclass(frozen=True)
class JointState:
    names: tuple[str, ...]
    positions_rad: FloatArray
    velocities_rad_s: FloatArray
    time_s: float


@dataclass(frozen=True)
class RGBDFrame:
    """A colour image with depth aligned to it, and where the camera was (as the robot believes)."""

    color: NDArray[np.uint8]  # H x W x 3 RGB
    depth_m: NDArray[np.float32]  # H x W, metres along the optical axis, 0 where missing
    intrinsics: Intrinsics
    T_base_camera: FloatArray  # pose of base_camera_color_optical in base_link
    time_s: float


@dataclass(frozen=True)
class TipFrame:
    image: NDArray[np.uint8]  # H x W x 3 RGB
    time_s: float
    index: int  # frame counter, increases by one per new frame


@runtime_checkable
class Clock(Protocol):
    """Time as the robot experiences it: wall time on hardware, simulated time in the simulator."""

    def now(self) -> float: ...

    def sleep(self, duration_s: float) -> None: ...


@runtime_checkable
class Arm(Protocol):
    """The manipulator with its gripper. Motion commands return at once; poll ``is_moving``."""

    def joint_state(self) -> JointState: ...

    def move_to_joints(self, q_rad: FloatArray, speed_scale: float = 1.0) -> None:
        """Start a joint-space motion to ``q_rad`` (joint1..joint6) at up to ``speed_scale`` of the limits."""
        ...

    def set_tip_velocity(self, twist_tip: FloatArray) -> None:
        """Command the tip's twist (vx, vy, vz, wx, wy, wz) in its own frame until the next command."""
        ...

    def stop(self) -> None:
        """Halt as fast as the acceleration limit allows and drop any motion in progress."""
        ...

    def open_gripper(self) -> None: ...

    def close_gripper(self) -> None: ...

    def gripper_closed(self) -> bool: ...

    def is_moving(self) -> bool: ...

    def fault(self) -> str | None:
        """None when healthy, else a sentence on what is wrong."""
        ...


@runtime_checkable
class PanTilt(Protocol):
    def angles(self) -> tuple[float, float]:
        """(pan, tilt) in radians."""
        ...

    def move_to(self, pan_rad: float, tilt_rad: float) -> None: ...

    def is_moving(self) -> bool: ...


@runtime_checkable
class RGBDCamera(Protocol):
    """The base camera (a RealSense D435i on the pan-tilt unit)."""

    @property
    def intrinsics(self) -> Intrinsics: ...

    def capture(self) -> RGBDFrame: ...


@runtime_checkable
class TipCamera(Protocol):
    """The small RGB camera between the gripper fingers."""

    @property
    def intrinsics(self) -> Intrinsics: ...

    @property
    def rate_hz(self) -> float: ...

    def latest(self) -> TipFrame: ...


@dataclass
class RobotBackend:
    """Everything the pipeline needs from a robot, real or simulated."""

    arm: Arm
    pan_tilt: PanTilt
    base_camera: RGBDCamera
    tip_camera: TipCamera
    clock: Clock
    name: str = "robot"

    def close(self) -> None:
        """Release the devices: each part that has a ``close`` method is closed (the simulator's parts have none;
        its world is closed with it)."""
        for part in (self.arm, self.base_camera, self.tip_camera, self.pan_tilt):
            close = getattr(part, "close", None)
            if callable(close):
                close()

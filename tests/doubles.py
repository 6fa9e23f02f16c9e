"""Test doubles of robot/'s interfaces: a kinematic arm, an analytic RGB-D camera and fake detectors.

One berry (a sphere) in an empty world. The arm integrates joint motions and tip twists in the fake
clock's time; the cameras and detectors project the sphere exactly. Fast and deterministic, so the
pipeline's state machine can be tested without pybullet. Also a full disk, for the trial store. Never used by the
package itself.
"""

from __future__ import annotations

import errno
import math
import os
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from perception.camera import Intrinsics, depth_to_points, project
from perception.detection import Detection
from robot.interfaces import JointState, RGBDFrame, RobotBackend, TipFrame
from robot.kinematics import ArmKinematics
from robot.model import ARM_JOINTS
from robot.transforms import FloatArray, invert
from sim.world import HOME_Q

HOME = HOME_Q


@dataclass
class FakeWorld:
    kin: ArmKinematics
    p_berry_m: FloatArray
    radius_m: float = 0.0125
    time_s: float = 0.0
    q: FloatArray = field(default_factory=lambda: HOME.copy())
    pan_tilt: FloatArray = field(default_factory=lambda: np.zeros(2))
    motion: tuple[FloatArray, FloatArray, float, float] | None = None  # q0, q1, t0, duration
    twist: FloatArray | None = None
    twist_until_s: float = 0.0
    gripper_closed: bool = False
    stop_calls: list[float] = field(default_factory=list)
    tip_visible: bool = True
    """Whether the tip detector reports the berry (False: a leaf hides it)."""

    def step(self, dt: float) -> None:
        self.time_s += dt
        if self.motion is not None:
            q0, q1, t0, d = self.motion
            s = min((self.time_s - t0) / d, 1.0)
            self.q = q0 + s * (q1 - q0)
            if s >= 1.0:
                self.motion = None
        elif self.twist is not None and self.time_s <= self.twist_until_s:
            self.q = self.q + self.kin.tool_twist_to_joint_velocity(self.q, self.twist) * dt

    def T_base_tip(self) -> FloatArray:
        return self.kin.fk(self.q)


@dataclass
class FakeClock:
    world: FakeWorld

    def now(self) -> float:
        return self.world.time_s

    def sleep(self, duration_s: float) -> None:
        n = max(1, round(duration_s / 0.005))
        for _ in range(n):
            self.world.step(duration_s / n)


@dataclass
class FakeArm:
    world: FakeWorld

    def joint_state(self) -> JointState:
        return JointState(ARM_JOINTS, self.world.q.copy(), np.zeros(6), self.world.time_s)

    def move_to_joints(self, q_rad: FloatArray, speed_scale: float = 1.0) -> None:
        w = self.world
        w.twist = None
        d = max(float(np.max(np.abs(np.asarray(q_rad) - w.q))) / (2.0 * speed_scale), 0.05)
        w.motion = (w.q.copy(), np.asarray(q_rad, float).copy(), w.time_s, d)

    def set_tip_velocity(self, twist_tip: FloatArray) -> None:
        self.world.motion = None
        self.world.twist = np.asarray(twist_tip, float).copy()
        self.world.twist_until_s = self.world.time_s + 0.25

    def stop(self) -> None:
        self.world.stop_calls.append(self.world.time_s)
        self.world.motion = None
        self.world.twist = None

    def open_gripper(self) -> None:
        self.world.gripper_closed = False

    def close_gripper(self) -> None:
        self.world.gripper_closed = True

    def gripper_closed(self) -> bool:
        return self.world.gripper_closed

    def is_moving(self) -> bool:
        return self.world.motion is not None

    def fault(self) -> str | None:
        return None


@dataclass
class FakePanTilt:
    world: FakeWorld

    def angles(self) -> tuple[float, float]:
        return float(self.world.pan_tilt[0]), float(self.world.pan_tilt[1])

    def move_to(self, pan_rad: float, tilt_rad: float) -> None:
        self.world.pan_tilt = np.array([pan_rad, tilt_rad])

    def is_moving(self) -> bool:
        return False


def sphere_depth(K: Intrinsics, T_base_camera: FloatArray, p_base: FloatArray, radius: float) -> np.ndarray:
    """Exact depth image of a sphere (0 elsewhere)."""
    c = (invert(T_base_camera) @ np.append(p_base, 1.0))[:3]
    rays, _ = depth_to_points(K, np.ones((K.height_px, K.width_px), np.float32))
    b = rays @ c
    disc = b**2 - (rays * rays).sum(1) * (c @ c - radius**2)
    t = (b - np.sqrt(np.maximum(disc, 0.0))) / (rays * rays).sum(1)
    depth = np.where(disc > 0, t, 0.0)  # rays have z = 1, so t is the depth along the optical axis
    return depth.reshape(K.height_px, K.width_px).astype(np.float32)


@dataclass
class FakeBaseCamera:
    world: FakeWorld
    model_T: FloatArray  # T_base_camera at pan = tilt = 0

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics.from_vertical_fov(320, 240, math.radians(42.5))

    def capture(self) -> RGBDFrame:
        K = self.intrinsics
        depth = sphere_depth(K, self.model_T, self.world.p_berry_m, self.world.radius_m)
        color = np.zeros((K.height_px, K.width_px, 3), np.uint8)
        color[depth > 0] = (200, 30, 20)
        return RGBDFrame(color, depth, K, self.model_T, self.world.time_s)


@dataclass
class FakeTipCamera:
    world: FakeWorld

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics.from_horizontal_fov(320, 240, math.radians(100.0))

    @property
    def rate_hz(self) -> float:
        return 30.0

    def latest(self) -> TipFrame:
        index = math.floor(self.world.time_s * 30.0 + 1e-9)
        return TipFrame(np.zeros((240, 320, 3), np.uint8), index / 30.0, index)


def box_of_sphere(K: Intrinsics, T_base_cam: FloatArray, p_base: FloatArray, radius: float) -> Detection | None:
    c = (invert(T_base_cam) @ np.append(p_base, 1.0))[:3]
    if c[2] <= radius:
        return None
    uv = project(K, c[None])[0]
    r_px = K.fx_px * radius / math.sqrt(max(c[2] ** 2 - radius**2, 1e-9))
    if not (0 <= uv[0] < K.width_px and 0 <= uv[1] < K.height_px):
        return None
    return Detection(uv[0] - r_px, uv[1] - r_px, uv[0] + r_px, uv[1] + r_px, 0.9, "ripe")


@dataclass
class SphereDetector:
    """Finds the fake world's berry in the base camera image (from the depth it was drawn with)."""

    world: FakeWorld
    camera: FakeBaseCamera

    def detect(self, image_rgb: np.ndarray, threshold: float | None = None) -> list[Detection]:
        det = box_of_sphere(self.camera.intrinsics, self.camera.model_T, self.world.p_berry_m, self.world.radius_m)
        return [] if det is None else [det]

    def prepare(self, width_px: int, height_px: int) -> None:
        pass


@dataclass
class TipSphereDetector:
    world: FakeWorld
    camera: FakeTipCamera

    def detect(self, image_rgb: np.ndarray, threshold: float | None = None) -> list[Detection]:
        if not self.world.tip_visible:
            return []
        det = box_of_sphere(self.camera.intrinsics, self.world.T_base_tip(), self.world.p_berry_m, self.world.radius_m)
        return [] if det is None else [det]

    def prepare(self, width_px: int, height_px: int) -> None:
        pass


def fake_robot(
    kin: ArmKinematics, p_berry_m: FloatArray
) -> tuple[RobotBackend, FakeWorld, SphereDetector, TipSphereDetector]:
    world = FakeWorld(kin, np.asarray(p_berry_m, float))
    T_cam = kin.model.forward({}, "base_camera_color_optical")
    base_cam = FakeBaseCamera(world, T_cam)
    tip_cam = FakeTipCamera(world)
    backend = RobotBackend(FakeArm(world), FakePanTilt(world), base_cam, tip_cam, FakeClock(world), name="fake")
    return backend, world, SphereDetector(world, base_cam), TipSphereDetector(world, tip_cam)


class ManualClock:
    """Time that moves only when a test says so."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def sleep(self, duration_s: float) -> None:
        self.t += max(duration_s, 0.0)


@dataclass
class FakeXArmAPI:
    """A double of the calls robot/hardware/lite6.py makes on the xArm SDK's ``XArmAPI``, with the controller's
    rules as the SDK documents them: a motion is taken only in the mode made for it, after ``set_state(0)`` since
    the last ``set_mode`` or stop; ``set_state(4)`` stops the arm, and the motors are enabled again before the next
    motion (the SDK's ``emergency_stop`` does stop, enable, ready); a joint velocity lapses after its ``duration``.
    Joints move in ``advance``, and the reported state lags the command until then, as a report cycle does."""

    clock: ManualClock
    q: FloatArray
    connected: bool = True
    error_code: int = 0
    warn_code: int = 0
    refuse: int = 0
    """A code every motion command answers with (0: take it)."""
    enabled: bool = False
    mode: int = 0
    ready: bool = False
    stopped: bool = False
    target: FloatArray | None = None
    speed: float = 0.0
    qd: FloatArray = field(default_factory=lambda: np.zeros(6))
    qd_until: float = 0.0
    reported_moving: bool = False
    outputs: list[tuple[str, int, int]] = field(default_factory=list)
    calls: list[tuple[str, dict]] = field(default_factory=list)
    NOT_READY = 9

    def _record(self, name: str, **kwargs: object) -> None:
        self.calls.append((name, kwargs))

    def motion_enable(self, enable: bool = True) -> int:
        self._record("motion_enable", enable=enable)
        self.enabled = enable
        return 0

    def set_mode(self, mode: int = 0) -> int:
        self._record("set_mode", mode=mode)
        self.mode, self.ready = mode, False
        return 0

    def set_state(self, state: int = 0) -> int:
        self._record("set_state", state=state)
        if state == 0:
            self.ready, self.stopped = self.enabled, False
        elif state == 4:  # motors need enabling again after it, as the SDK's emergency_stop sequence has it
            self.ready, self.stopped, self.target, self.reported_moving = False, True, None, False
            self.enabled = False
            self.qd = np.zeros(6)
        return 0

    def get_state(self) -> tuple[int, int]:
        return 0, 1 if self.reported_moving else (4 if self.stopped else 2)

    def get_joint_states(self, is_radian: bool | None = None) -> tuple[int, list[list[float]]]:
        assert is_radian, "the adapter reads radians"
        moving_qd = self.qd if self.clock.now() < self.qd_until else np.zeros(6)
        return 0, [[*map(float, self.q), 0.0], [*map(float, moving_qd), 0.0], [0.0] * 7]

    def set_servo_angle(self, *, angle: list[float], speed: float, mvacc: float, is_radian: bool, wait: bool) -> int:
        self._record("set_servo_angle", angle=angle, speed=speed, mvacc=mvacc, is_radian=is_radian, wait=wait)
        if self.refuse:
            return self.refuse
        if self.mode != 0 or not self.ready:
            return self.NOT_READY
        self.target, self.speed = np.array(angle, float), speed
        return 0

    def vc_set_joint_velocity(self, speeds: list[float], is_radian: bool, is_sync: bool, duration: float) -> int:
        self._record("vc_set_joint_velocity", speeds=speeds, is_radian=is_radian, is_sync=is_sync, duration=duration)
        if self.refuse:
            return self.refuse
        if self.mode != 4 or not self.ready:
            return self.NOT_READY
        self.qd = np.array(speeds, float)
        self.qd_until = self.clock.now() + duration if duration > 0 else math.inf
        return 0

    def set_cgpio_digital(self, ionum: int, value: int) -> int:
        self.outputs.append(("cgpio", ionum, value))
        return 0

    def set_tgpio_digital(self, ionum: int, value: int) -> int:
        self.outputs.append(("tgpio", ionum, value))
        return 0

    def open_lite6_gripper(self) -> int:
        self.outputs.append(("lite6", 0, 0))
        return 0

    def close_lite6_gripper(self) -> int:
        self.outputs.append(("lite6", 0, 1))
        return 0

    def disconnect(self) -> None:
        self.connected = False

    def advance(self, dt: float, step: float = 0.005) -> None:
        """Let ``dt`` of the controller's time pass: a joint move runs synchronised at its speed, a velocity until
        it lapses."""
        end = self.clock.now() + dt
        while self.clock.now() < end - 1e-12:
            h = min(step, end - self.clock.now())
            if self.target is not None:
                delta = self.target - self.q
                span = float(np.max(np.abs(delta)))
                self.reported_moving = span > 1e-9
                if span <= self.speed * h:
                    self.q, self.target, self.reported_moving = self.target.copy(), None, False
                else:
                    self.q = self.q + delta * (self.speed * h / span)
            elif self.clock.now() < self.qd_until:
                self.q = self.q + self.qd * min(h, self.qd_until - self.clock.now())
                self.reported_moving = bool(np.any(self.qd != 0))
            else:
                self.reported_moving = False
            self.clock.t += h


class _FullDatabase(sqlite3.Connection):
    """A connection to a database on a full disk: writes fail as SQLite fails them there (SQLITE_FULL)."""

    def execute(self, sql: str, *args: Any) -> sqlite3.Cursor:  # type: ignore[override]
        if sql.lstrip().split(None, 1)[0].upper() in ("INSERT", "UPDATE", "DELETE"):
            raise sqlite3.OperationalError("database or disk is full")
        return super().execute(sql, *args)


@dataclass
class FullDisk:
    """The disk under ``folder`` full while ``full``: SQLite's writes there fail with SQLITE_FULL and writing a file
    there fails with ENOSPC, as on a real full disk; reads go on. Set ``full`` False to free space."""

    monkeypatch: Any
    folder: Path
    full: bool = True

    def __post_init__(self) -> None:
        connect, write_bytes = sqlite3.connect, Path.write_bytes

        def full_connect(database: Any, *args: Any, **kwargs: Any) -> sqlite3.Connection:
            if self.full and self._under(Path(database)):
                kwargs["factory"] = _FullDatabase
            return connect(database, *args, **kwargs)

        def full_write_bytes(path: Path, data: Any) -> int:
            if self.full and self._under(path):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
            return write_bytes(path, data)

        self.monkeypatch.setattr(sqlite3, "connect", full_connect)
        self.monkeypatch.setattr(Path, "write_bytes", full_write_bytes)

    def _under(self, path: Path) -> bool:
        return path.resolve().is_relative_to(self.folder.resolve())

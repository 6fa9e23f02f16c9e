"""robot/'s interfaces implemented on the pybullet world: what the pipeline sees of the simulator.

Nothing here hands out ground truth: cameras return images and the pose the robot believes, the arm its
joint state. Time passes only through the clock (``SimClock.sleep`` steps the physics).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from perception.camera import Intrinsics
from robot.base_calibration import BALL_RADIUS_M
from robot.interfaces import JointState, RGBDFrame, RobotBackend, TipFrame
from robot.model import ARM_JOINTS
from robot.transforms import FloatArray
from sim.config import SceneConfig, get_scene
from sim.plants import PlantLayout
from sim.render import RenderResult, render, render_scaled
from sim.scorer import Score, plucked_berry, score
from sim.sensors import add_color_noise, apply_depth_noise, auto_exposure, tip_camera_image
from sim.surfaces import live_berry_surfaces
from sim.world import SimWorld


def frame_index(time_s: float, rate_hz: float) -> int:
    """The number of the newest camera frame at ``time_s`` for a camera running at ``rate_hz``."""
    return int(np.floor(time_s * rate_hz + 1e-9))


@dataclass
class SimClock:
    world: SimWorld
    lock: threading.RLock
    realtime: bool = False
    """Pace the simulation against the wall clock (for people watching); off for tests and experiments."""
    _wall_origin: float | None = field(default=None, init=False)

    def now(self) -> float:
        return self.world.time_s

    def sleep(self, duration_s: float) -> None:
        if duration_s < 0:
            raise ValueError(f"cannot sleep a negative duration ({duration_s} s)")
        with self.lock:
            start_sim = self.world.time_s
            self.world.advance(duration_s)
        if self.realtime:
            if self._wall_origin is None:
                self._wall_origin = time.monotonic() - start_sim
            lag = (self._wall_origin + self.world.time_s) - time.monotonic()
            if lag > 0:
                time.sleep(lag)
            else:
                self._wall_origin = time.monotonic() - self.world.time_s  # fell behind: do not race to catch up


@dataclass
class SimArm:
    world: SimWorld
    lock: threading.RLock

    def joint_state(self) -> JointState:
        # Lock-free, like the other reads here: the controller replaces its arrays each step rather than
        # writing into them, so a reader (the console's request handlers) never waits for a physics step or a
        # render; the pybullet calls themselves stay under the lock.
        j = self.world.arm.joints
        return JointState(ARM_JOINTS, j.q.copy(), j.qd.copy(), self.world.time_s)

    def move_to_joints(self, q_rad: FloatArray, speed_scale: float = 1.0) -> None:
        q = self.world.kinematics.joint_targets(q_rad)
        with self.lock:
            self.world.arm.move_to(q, speed_scale)

    def set_tip_velocity(self, twist_tip: FloatArray) -> None:
        with self.lock:
            self.world.arm.set_tip_twist(np.asarray(twist_tip, float))

    def stop(self) -> None:
        with self.lock:
            self.world.arm.stop()

    def open_gripper(self) -> None:
        with self.lock:
            self.world.drop_held()  # into the harvest bin (or onto the ground): either way out of the world
            self.world.fingers.move_to(self.world.fingers.lower)

    def close_gripper(self) -> None:
        with self.lock:
            self.world.fingers.move_to(self.world.fingers.upper)

    def gripper_closed(self) -> bool:
        with self.lock:
            f = self.world.fingers
            return bool(np.all(f.q > f.upper - 1e-4)) and not f.moving

    def is_moving(self) -> bool:
        return self.world.arm.joints.moving

    def fault(self) -> str | None:
        return None


@dataclass
class SimPanTilt:
    world: SimWorld
    lock: threading.RLock

    def angles(self) -> tuple[float, float]:
        reported = self.world.pan_tilt.q + self.world.truth.pan_tilt_offset_rad
        return float(reported[0]), float(reported[1])

    def move_to(self, pan_rad: float, tilt_rad: float) -> None:
        with self.lock:
            self.world.pan_tilt.move_to(np.array([pan_rad, tilt_rad]) - self.world.truth.pan_tilt_offset_rad)

    def is_moving(self) -> bool:
        return self.world.pan_tilt.moving


@dataclass
class SimBaseCamera:
    world: SimWorld
    lock: threading.RLock
    _frames: int = field(default=0, init=False)

    @property
    def intrinsics(self) -> Intrinsics:
        cfg = self.world.scene.base_camera
        return Intrinsics.from_vertical_fov(cfg.width_px, cfg.height_px, np.radians(cfg.vfov_deg))

    def capture_with_render(self) -> tuple[RGBDFrame, RenderResult]:
        """The frame, and the clean render behind it (for the simulator's own tools, not the pipeline)."""
        cfg = self.world.scene.base_camera
        K = self.intrinsics
        with self.lock:
            result = render(
                self.world.client, self.world.T_base_camera_true(), K, cfg.near_m, cfg.far_m, self.world.scene.lighting
            )
            T_believed = self.world.T_base_camera_believed()
            t = self.world.time_s
            self._frames += 1
            rng = np.random.default_rng([self.world.seed, 1, self._frames])
        rgb = result.rgb
        if self.world.scene.berry_surfaces:
            with self.lock:
                rgb = live_berry_surfaces(
                    rgb, result.body, self.world, self.world.T_base_camera_true(), K,
                    self.world.scene.lighting.direction,
                )  # fmt: skip
        color = add_color_noise(auto_exposure(rgb, self.world.scene.lighting), cfg.color_noise_std, rng)
        empty = result.body < 0
        depth_true = np.where(empty, 0.0, result.depth_m).astype(np.float32)
        depth = apply_depth_noise(depth_true, cfg.depth, K.fx_px, rng)
        return RGBDFrame(color, depth, K, T_believed, t), result

    def capture(self) -> RGBDFrame:
        return self.capture_with_render()[0]


@dataclass
class SimTipCamera:
    world: SimWorld
    lock: threading.RLock
    _cache: tuple[TipFrame, RenderResult] | None = field(default=None, init=False)

    @property
    def intrinsics(self) -> Intrinsics:
        cfg = self.world.scene.tip_camera
        return Intrinsics.from_horizontal_fov(cfg.width_px, cfg.height_px, np.radians(cfg.hfov_deg))

    @property
    def rate_hz(self) -> float:
        return self.world.scene.tip_camera.rate_hz

    def latest_with_render(self) -> tuple[TipFrame, RenderResult]:
        cfg = self.world.scene.tip_camera
        with self.lock:
            index = frame_index(self.world.time_s, cfg.rate_hz)
            if self._cache is not None and self._cache[0].index == index:
                return self._cache
            K = self.intrinsics
            T = self.world.T_base_frame("tip_camera_optical")
            light = self.world.scene.lighting
            with self.world.leaves_outside_hidden(T, K, cfg.near_m, cfg.far_m):
                result = render_scaled(self.world.client, T, K, cfg.near_m, cfg.far_m, light, cfg.render_scale)
            rgb = result.rgb
            if self.world.scene.berry_surfaces:
                rgb = live_berry_surfaces(rgb, result.body, self.world, T, K, light.direction)
        rng = np.random.default_rng([self.world.seed, 2, index])
        image = tip_camera_image(auto_exposure(rgb, self.world.scene.lighting), cfg, rng)
        self._cache = (TipFrame(image, index / cfg.rate_hz, index), result)
        return self._cache

    def latest(self) -> TipFrame:
        """The newest frame: frames arrive at ``rate_hz`` in simulated time, each rendered once when first asked for."""
        return self.latest_with_render()[0]


@dataclass
class GroundTruth:
    """The simulator's own answers about its world, for scoring trials: never handed to the pipeline."""

    world: SimWorld

    def layout(self) -> PlantLayout:
        return self.world.truth.layout

    def score(self, target_id: str, since_s: float, pipeline_cause: str | None) -> Score:
        return score(self.world, target_id, since_s, pipeline_cause)

    def hold_ball(
        self, radius_m: float = BALL_RADIUS_M, offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ) -> None:
        """A person puts a red ball between the fingers (for ``detect2grasp calibrate base-camera``)."""
        self.world.hold_ball(radius_m, offset_m)

    def drop_ball(self) -> None:
        self.world.drop_ball()

    def hide_plants(self) -> None:
        """As if the robot faced open space (``SimWorld.hide_plants``)."""
        self.world.hide_plants()

    def show_plants(self) -> None:
        self.world.show_plants()

    def T_base_camera_true(self) -> FloatArray:
        """Where the base camera really is now, to judge a calibration by."""
        return self.world.T_base_camera_true()

    def close(self) -> None:
        self.world.close()


def make_sim_backend(
    scene: SceneConfig | str = "base", seed: int = 0, realtime: bool = False
) -> tuple[RobotBackend, SimWorld]:
    """A simulated robot in a fresh world; the world is returned for the simulator's own tools and scorer."""
    cfg = get_scene(scene) if isinstance(scene, str) else scene
    world = SimWorld(cfg, seed=seed)

    def pluck() -> None:  # the fingers have just closed: a clean grasp takes the berry off the plant
        berry_id = plucked_berry(world)
        if berry_id is not None:
            world.hold(berry_id)

    world.on_fingers_closed = pluck
    lock = threading.RLock()
    backend = RobotBackend(
        arm=SimArm(world, lock),
        pan_tilt=SimPanTilt(world, lock),
        base_camera=SimBaseCamera(world, lock),
        tip_camera=SimTipCamera(world, lock),
        clock=SimClock(world, lock, realtime=realtime),
        name=f"sim:{cfg.name}:seed{seed}",
    )
    return backend, world

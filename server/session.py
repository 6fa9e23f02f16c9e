"""One robot session: the backend, the simulator behind it (if any), and the thread that keeps time flowing."""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from robot.base_calibration import BaseCameraCalibration, calibrated_backend
from robot.errors import RobotError
from robot.interfaces import RGBDFrame, RobotBackend, TipFrame
from server.settings import Settings
from sim.backend import GroundTruth, make_sim_backend
from sim.plants import PlantLayout
from sim.process import make_sim_process_backend
from sim.scorer import Score

log = logging.getLogger(__name__)

PULL_HOLD_S = 2.0
"""After a viewer pulls a tip frame, the idle tip view stays live this long for its next pull."""


class Simulator(Protocol):
    """What the console asks a simulator besides the robot's interfaces (real hardware has none)."""

    def layout(self) -> PlantLayout: ...

    def score(self, target_id: str, since_s: float, pipeline_cause: str | None) -> Score: ...

    def hold_ball(self) -> None:
        """Put the base camera's calibration ball between the fingers (``sim.calibration``)."""

    def drop_ball(self) -> None: ...

    def hide_plants(self) -> None:
        """Take the plants out of the scene, as if the robot faced open space (``SimWorld.hide_plants``)."""

    def show_plants(self) -> None: ...

    def T_base_camera_true(self) -> np.ndarray:
        """Where the base camera really is (what judges a calibration)."""

    def close(self) -> None: ...


def _sim(settings: Settings) -> tuple[RobotBackend, Simulator | None]:
    """The pybullet world in a process of its own (sim/process.py): its renders never stall the server."""
    return make_sim_process_backend(settings.scene, settings.seed, realtime=settings.realtime)


def _sim_inprocess(settings: Settings) -> tuple[RobotBackend, Simulator | None]:
    """The pybullet world inside the server's process (simpler to debug, but it competes for the GIL)."""
    backend, world = make_sim_backend(settings.scene, settings.seed, realtime=settings.realtime)
    return backend, GroundTruth(world)


def _hardware(settings: Settings) -> tuple[RobotBackend, Simulator | None]:
    """The real robot: the Lite 6, the RealSense and the tip camera named in ``settings.hardware_config``."""
    from robot.hardware.backend import build_hardware_backend, load_hardware_config

    if settings.hardware_config is None:
        raise ValueError("the hardware backend needs a configuration file (serve --hardware-config FILE)")
    return build_hardware_backend(load_hardware_config(settings.hardware_config)), None


BACKENDS: dict[str, Callable[[Settings], tuple[RobotBackend, Simulator | None]]] = {
    "sim": _sim,
    "sim-inprocess": _sim_inprocess,
    "hardware": _hardware,
}
"""Backends this console can drive, by name."""


@dataclass
class RobotSession:
    backend: RobotBackend
    simulator: Simulator | None
    tick_s: float = 1.0 / 60.0
    _stop: threading.Event = field(default_factory=threading.Event, init=False)
    _driving: threading.Event = field(default_factory=threading.Event, init=False)
    _thread: threading.Thread | None = field(default=None, init=False)
    last_scan: RGBDFrame | None = field(default=None, init=False)
    on_idle_tip_frame: Callable[[TipFrame], None] | None = field(default=None, init=False)
    """Called with each new tip frame while no trial runs and someone watches (see ``watching``)."""
    on_robot_error: Callable[[RobotError], object] | None = field(default=None, init=False)
    """Told when the idle clock finds the robot failing (once, until it answers again)."""
    on_robot_answers: Callable[[], object] | None = field(default=None, init=False)
    """Told when the idle clock finds the robot answering again after it failed."""
    watchers: int = field(default=0, init=False)
    """Open MJPEG streams of the live tip view."""
    _pulled_at: float = field(default=-math.inf, init=False)

    def pulled(self) -> None:
        """A viewer took a single tip frame (the page pulls them one by one): keep the idle view live a while."""
        self._pulled_at = time.monotonic()

    @property
    def watching(self) -> bool:
        """Someone watches the live tip view: a stream is open, or a frame was pulled within ``PULL_HOLD_S``."""
        return self.watchers > 0 or time.monotonic() - self._pulled_at < PULL_HOLD_S

    @classmethod
    def create(cls, settings: Settings) -> RobotSession:
        if settings.backend not in BACKENDS:
            raise ValueError(f"unknown backend {settings.backend!r}; available: {', '.join(sorted(BACKENDS))}")
        calibration = None
        if settings.base_calibration is not None:  # read first: a bad file leaves no device open
            calibration = BaseCameraCalibration.load(settings.base_calibration)
        backend, simulator = BACKENDS[settings.backend](settings)
        if calibration is not None:
            backend = calibrated_backend(backend, calibration)
        return cls(backend, simulator)

    def start(self) -> None:
        """Keep simulated time flowing between trials (the real robot's time flows by itself), and pass the tip
        camera's new frames to the live view meanwhile."""
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="idle-clock", daemon=True)
        self._thread.start()

    @contextlib.contextmanager
    def driving(self) -> Iterator[None]:
        """The caller advances time itself (the pipeline sleeps on the clock): the idle clock pauses meanwhile."""
        self._driving.set()
        try:
            yield
        finally:
            self._driving.clear()

    def _run(self) -> None:
        last_index = -1
        due = time.monotonic()
        failing = False
        while not self._stop.is_set():
            if self._driving.is_set():
                time.sleep(0.005)
                due = time.monotonic()
                continue
            try:
                self.backend.clock.sleep(self.tick_s)
                frame = self.backend.tip_camera.latest() if self.watching else None
                if failing:
                    log.info("the idle clock: the robot answers again")
                    if self.on_robot_answers is not None:
                        self.on_robot_answers()
                failing = False
            except RobotError as exc:  # the simulator's process gone, a camera unplugged: the next action says so
                if not failing:
                    log.error("the idle clock: %s (trying again each second)", exc)
                    if self.on_robot_error is not None:
                        self.on_robot_error(exc)
                failing = True
                time.sleep(1.0)
                due = time.monotonic()
                continue
            if frame is not None and self.on_idle_tip_frame is not None and frame.index != last_index:
                last_index = frame.index
                self.on_idle_tip_frame(frame)
            # Idle time flows at the wall clock's pace even when trials run faster than real time: nothing is
            # gained by fast-forwarding a robot that waits, and a spinning idle loop (rendering tip frames for
            # the live view as fast as it can) starves the browser and the request handlers. Sleep at least a
            # little even when late, so that request handlers get the world's lock between ticks.
            due += self.tick_s
            now = time.monotonic()
            if due < now:
                due = now
            time.sleep(max(due - now, 0.001))

    def scan(self) -> RGBDFrame:
        self.last_scan = self.backend.base_camera.capture()
        return self.last_scan

    def joint_positions(self) -> dict[str, float]:
        state = self.backend.arm.joint_state()
        q = dict(zip(state.names, state.positions_rad, strict=True))
        pan, tilt = self.backend.pan_tilt.angles()
        q.update(camera_pan=pan, camera_tilt=tilt)
        return {k: float(v) for k, v in q.items()}

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.backend.close()
        if self.simulator is not None:
            self.simulator.close()

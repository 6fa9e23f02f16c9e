"""The simulated robot in a process of its own, behind robot/'s interfaces.

pybullet's CPU renderer and physics steps hold Python's GIL for as long as they run (a tip frame is about
9 ms of it), so a simulator inside the console's server process makes every other thread there (the
tip-view encoder, the joint stream, the request handlers) wait on it. Here the world lives in a child
process, like a real robot's drivers do: commands travel over a pipe, one at a time, and the readings the
console polls many times a second (joint state, pan-tilt angles, motion flags, simulated time) sit in a
small shared-memory block the child rewrites after every command, so reading them never waits for a
render or a physics step.

``make_sim_process_backend`` returns a ``RobotBackend`` whose parts implement the same protocols as
sim/backend.py's in-process ones, and a ``SimProcess`` that also answers the simulator's own questions
(the plant layout, the scorer) for the console's automatic failure causes.
"""

from __future__ import annotations

import argparse
import contextlib
import mmap
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from perception.camera import Intrinsics
from robot.base_calibration import BALL_RADIUS_M
from robot.errors import RobotError
from robot.interfaces import JointState, RGBDFrame, RobotBackend, TipFrame
from robot.model import ARM_JOINTS
from robot.transforms import FloatArray
from sim.backend import GroundTruth, frame_index, make_sim_backend
from sim.plants import PlantLayout
from sim.scorer import Score

# Layout of the shared block (float64): a sequence counter, then the readings.
_SEQ, _TIME, _Q, _QD, _ARM_MOVING, _PAN_TILT, _PAN_TILT_MOVING = 0, 1, 2, 8, 14, 15, 17
_STATE_LEN = 18
_STATE_BYTES = _STATE_LEN * 8
START_TIMEOUT_S = 60.0


class SimProcessError(RobotError):
    """The simulator's process is gone or did not answer; restart the console."""


class RemoteError(RobotError):
    """An error raised in the simulator's process whose type could not be rebuilt here."""


def _publish(state: np.ndarray, backend: RobotBackend) -> None:
    """Rewrite the shared readings under a sequence lock (odd while writing)."""
    js = backend.arm.joint_state()
    pan, tilt = backend.pan_tilt.angles()
    state[_SEQ] += 1.0
    state[_TIME] = backend.clock.now()
    state[_Q : _Q + 6] = js.positions_rad
    state[_QD : _QD + 6] = js.velocities_rad_s
    state[_ARM_MOVING] = float(backend.arm.is_moving())
    state[_PAN_TILT : _PAN_TILT + 2] = (pan, tilt)
    state[_PAN_TILT_MOVING] = float(backend.pan_tilt.is_moving())
    state[_SEQ] += 1.0


def _portable(exc: BaseException) -> BaseException:
    """The exception itself if it survives a pickle round trip, else a ``RemoteError`` carrying its text."""
    import pickle

    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # an exception type whose __init__ does not take its own args
        return RemoteError(f"{type(exc).__name__}: {exc}")


def _child_main(conn: Connection, state: np.ndarray, scene: str, seed: int, realtime: bool) -> None:
    try:
        backend, world = make_sim_backend(scene, seed, realtime=realtime)
    except Exception as exc:
        conn.send((False, _portable(exc)))
        return
    targets: dict[str, Any] = {
        "arm": backend.arm,
        "pan_tilt": backend.pan_tilt,
        "base_camera": backend.base_camera,
        "tip_camera": backend.tip_camera,
        "clock": backend.clock,
        "world": GroundTruth(world),
    }
    static = {
        "name": backend.name,
        "base_intrinsics": backend.base_camera.intrinsics,
        "tip_intrinsics": backend.tip_camera.intrinsics,
        "tip_rate_hz": backend.tip_camera.rate_hz,
    }
    _publish(state, backend)
    conn.send((True, static))
    try:
        while True:
            try:
                message = conn.recv()
            except (EOFError, OSError):  # the console closed the pipe or died: nobody is left to serve
                break
            if message is None:
                break
            target, method, args = message
            try:
                reply: tuple[bool, Any] = (True, getattr(targets[target], method)(*args))
            except Exception as exc:  # sent back and raised in the caller's thread
                reply = (False, _portable(exc))
            _publish(state, backend)
            try:
                conn.send(reply)
            except OSError:
                break
    finally:
        targets["world"].close()


class SimProcess:
    """The child process holding the pybullet world, and the one pipe that talks to it."""

    def __init__(self, scene: str = "base", seed: int = 0, realtime: bool = False) -> None:
        # A fresh interpreter (``python -m sim.process``) rather than multiprocessing: a fork would copy the
        # server's threads and torch, and multiprocessing's spawn re-runs the caller's main script.
        self._state_file = tempfile.TemporaryFile()  # noqa: SIM115 (lives as long as the process; closed in close())
        self._state_file.truncate(_STATE_BYTES)
        self._map = mmap.mmap(self._state_file.fileno(), _STATE_BYTES)
        self._state = np.frombuffer(self._map, dtype=np.float64)
        ours, theirs = socket.socketpair()
        command = [
            sys.executable, "-m", "sim.process", "--pipe-fd", str(theirs.fileno()),
            "--state-fd", str(self._state_file.fileno()), "--scene", scene, "--seed", str(seed),
        ] + (["--realtime"] if realtime else [])  # fmt: skip
        self._process = subprocess.Popen(command, pass_fds=(theirs.fileno(), self._state_file.fileno()))
        theirs.close()
        self._conn = Connection(ours.detach())
        self._lock = threading.Lock()
        self._closed = False
        self._broken = False
        if not self._conn.poll(START_TIMEOUT_S):
            self._process.kill()
            raise SimProcessError(f"the simulator did not start within {START_TIMEOUT_S:.0f} s")
        try:
            ok, static = self._conn.recv()
        except EOFError as exc:
            raise SimProcessError(f"the simulator exited while starting (exit code {self._process.wait()})") from exc
        if not ok:
            self._process.wait(timeout=5.0)
            raise static
        self.static: dict[str, Any] = static

    def call(self, target: str, method: str, *args: Any) -> Any:
        """Run ``target.method(*args)`` in the simulator and return its result (or raise its error here)."""
        with self._lock:
            if self._closed:
                raise SimProcessError("the simulator has been closed")
            try:
                self._conn.send((target, method, args))
                ok, result = self._conn.recv()
            except (EOFError, OSError) as exc:
                self._broken = True
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self._process.wait(timeout=2.0)  # for its exit code
                raise SimProcessError(self.exit_message()) from exc
        if not ok:
            raise result
        return result

    def readings(self) -> np.ndarray:
        """A consistent copy of the shared readings, without waiting for the simulator."""
        for _ in range(1000):
            seq = self._state[_SEQ]
            if seq % 2 == 0:
                snapshot = self._state.copy()
                if self._state[_SEQ] == seq:
                    return snapshot
            time.sleep(0)
        raise SimProcessError("the simulator's shared readings stayed mid-update")

    def exit_message(self) -> str:
        return f"the simulator process exited (exit code {self._process.poll()}); restart the console"

    def alive(self) -> bool:
        return not self._broken and self._process.poll() is None

    @property
    def pid(self) -> int:
        return self._process.pid

    def layout(self) -> PlantLayout:
        return self.call("world", "layout")

    def score(self, target_id: str, since_s: float, pipeline_cause: str | None) -> Score:
        return self.call("world", "score", target_id, since_s, pipeline_cause)

    def hold_ball(
        self, radius_m: float = BALL_RADIUS_M, offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ) -> None:
        self.call("world", "hold_ball", radius_m, offset_m)

    def drop_ball(self) -> None:
        self.call("world", "drop_ball")

    def hide_plants(self) -> None:
        self.call("world", "hide_plants")

    def show_plants(self) -> None:
        self.call("world", "show_plants")

    def T_base_camera_true(self) -> np.ndarray:
        return self.call("world", "T_base_camera_true")

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            with contextlib.suppress(OSError):  # already gone
                self._conn.send(None)
            self._conn.close()
        try:
            self._process.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait(timeout=5.0)
        self._state = self._state.copy()  # the last readings stay readable; the mapping can then go
        self._map.close()
        self._state_file.close()


@dataclass
class ProcessClock:
    sim: SimProcess

    def now(self) -> float:
        return float(self.sim.readings()[_TIME])

    def sleep(self, duration_s: float) -> None:
        self.sim.call("clock", "sleep", float(duration_s))


@dataclass
class ProcessArm:
    sim: SimProcess

    def joint_state(self) -> JointState:
        r = self.sim.readings()
        return JointState(ARM_JOINTS, r[_Q : _Q + 6].copy(), r[_QD : _QD + 6].copy(), float(r[_TIME]))

    def move_to_joints(self, q_rad: FloatArray, speed_scale: float = 1.0) -> None:
        self.sim.call("arm", "move_to_joints", np.asarray(q_rad, float), float(speed_scale))

    def set_tip_velocity(self, twist_tip: FloatArray) -> None:
        self.sim.call("arm", "set_tip_velocity", np.asarray(twist_tip, float))

    def stop(self) -> None:
        self.sim.call("arm", "stop")

    def open_gripper(self) -> None:
        self.sim.call("arm", "open_gripper")

    def close_gripper(self) -> None:
        self.sim.call("arm", "close_gripper")

    def gripper_closed(self) -> bool:
        return bool(self.sim.call("arm", "gripper_closed"))

    def is_moving(self) -> bool:
        return bool(self.sim.readings()[_ARM_MOVING])

    def fault(self) -> str | None:
        return None if self.sim.alive() else self.sim.exit_message()


@dataclass
class ProcessPanTilt:
    sim: SimProcess

    def angles(self) -> tuple[float, float]:
        r = self.sim.readings()
        return float(r[_PAN_TILT]), float(r[_PAN_TILT + 1])

    def move_to(self, pan_rad: float, tilt_rad: float) -> None:
        self.sim.call("pan_tilt", "move_to", float(pan_rad), float(tilt_rad))

    def is_moving(self) -> bool:
        return bool(self.sim.readings()[_PAN_TILT_MOVING])


@dataclass
class ProcessBaseCamera:
    sim: SimProcess

    @property
    def intrinsics(self) -> Intrinsics:
        return self.sim.static["base_intrinsics"]

    def capture(self) -> RGBDFrame:
        return self.sim.call("base_camera", "capture")


class ProcessTipCamera:
    """Frames come over the pipe only when simulated time has reached a new one (else the last is reused)."""

    def __init__(self, sim: SimProcess) -> None:
        self.sim = sim
        self._last: TipFrame | None = None

    @property
    def intrinsics(self) -> Intrinsics:
        return self.sim.static["tip_intrinsics"]

    @property
    def rate_hz(self) -> float:
        return float(self.sim.static["tip_rate_hz"])

    def latest(self) -> TipFrame:
        index = frame_index(float(self.sim.readings()[_TIME]), self.rate_hz)
        last = self._last
        if last is not None and last.index == index:
            return last
        frame: TipFrame = self.sim.call("tip_camera", "latest")
        self._last = frame
        return frame


def make_sim_process_backend(
    scene: str = "base", seed: int = 0, realtime: bool = False
) -> tuple[RobotBackend, SimProcess]:
    """A simulated robot whose world runs in a child process; close the ``SimProcess`` when done."""
    sim = SimProcess(scene, seed, realtime)
    backend = RobotBackend(
        arm=ProcessArm(sim),
        pan_tilt=ProcessPanTilt(sim),
        base_camera=ProcessBaseCamera(sim),
        tip_camera=ProcessTipCamera(sim),
        clock=ProcessClock(sim),
        name=str(sim.static["name"]),
    )
    return backend, sim


def _child_entry(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="The simulator's process (started by SimProcess, not by hand).")
    parser.add_argument("--pipe-fd", type=int, required=True)
    parser.add_argument("--state-fd", type=int, required=True)
    parser.add_argument("--scene", default="base")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--realtime", action="store_true")
    args = parser.parse_args(argv)
    # Ctrl-C in a terminal reaches the whole process group: the console shuts down and closes the pipe, which
    # ends this loop (as does the console dying outright); the signal itself would only print a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    shared = mmap.mmap(args.state_fd, _STATE_BYTES)
    os.close(args.state_fd)
    _child_main(Connection(args.pipe_fd), np.frombuffer(shared, dtype=np.float64), args.scene, args.seed, args.realtime)


if __name__ == "__main__":
    _child_entry()

"""The simulator in its own process behaves exactly like the in-process one, behind the same interfaces."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator

import numpy as np
import pytest

from robot.errors import JointLimitViolation
from robot.interfaces import Arm, Clock, PanTilt, RGBDCamera, RobotBackend, TipCamera
from sim.backend import GroundTruth, make_sim_backend
from sim.process import SimProcess, SimProcessError, make_sim_process_backend


@pytest.fixture
def remote() -> Iterator[tuple[RobotBackend, SimProcess]]:
    backend, sim = make_sim_process_backend("base", seed=2)
    yield backend, sim
    sim.close()


@pytest.fixture
def local() -> Iterator[tuple[RobotBackend, GroundTruth]]:
    backend, world = make_sim_backend("base", seed=2)
    yield backend, GroundTruth(world)
    world.close()


def drive(backend: RobotBackend) -> dict[str, object]:
    """The same commands on either backend; what comes back."""
    q0 = backend.arm.joint_state().positions_rad
    backend.arm.move_to_joints(q0 + np.array([0.25, -0.1, 0.15, 0.0, 0.1, 0.0]), 0.8)
    backend.pan_tilt.move_to(0.1, -0.2)
    moving = backend.arm.is_moving()
    for _ in range(20):
        backend.clock.sleep(1 / 30)
    tip = backend.tip_camera.latest()
    backend.arm.set_tip_velocity(np.array([0.0, 0.0, 0.02, 0.0, 0.0, 0.0]))
    backend.clock.sleep(0.3)
    backend.arm.stop()
    backend.clock.sleep(0.5)
    return {
        "moving": moving,
        "q": backend.arm.joint_state().positions_rad,
        "time": backend.clock.now(),
        "pan_tilt": backend.pan_tilt.angles(),
        "tip": tip,
        "base": backend.base_camera.capture(),
        "still": not backend.arm.is_moving(),
    }


def test_process_backend_satisfies_the_protocols(remote: tuple[RobotBackend, SimProcess]) -> None:
    backend, _ = remote
    parts = (backend.arm, backend.pan_tilt, backend.base_camera, backend.tip_camera, backend.clock)
    for part, protocol in zip(parts, (Arm, PanTilt, RGBDCamera, TipCamera, Clock), strict=True):
        assert isinstance(part, protocol), f"{type(part).__name__} does not implement {protocol.__name__}"
    assert backend.tip_camera.rate_hz == 30.0
    assert backend.tip_camera.intrinsics.width_px == 320


def test_same_commands_give_the_same_world_in_either_process(
    remote: tuple[RobotBackend, SimProcess], local: tuple[RobotBackend, GroundTruth]
) -> None:
    a, b = drive(remote[0]), drive(local[0])
    assert a["moving"] and b["moving"] and a["still"] and b["still"]
    np.testing.assert_allclose(a["q"], b["q"], atol=1e-12)
    assert a["time"] == pytest.approx(b["time"])
    assert a["pan_tilt"] == pytest.approx(b["pan_tilt"])
    assert a["tip"].index == b["tip"].index and np.array_equal(a["tip"].image, b["tip"].image)
    assert np.array_equal(a["base"].color, b["base"].color)
    assert np.array_equal(a["base"].depth_m, b["base"].depth_m)
    np.testing.assert_allclose(a["base"].T_base_camera, b["base"].T_base_camera)
    # The simulator's own answers agree too: the layout, and the scorer's verdict.
    ids_a = [x.id for x in remote[1].layout().berries]
    assert ids_a == [x.id for x in local[1].layout().berries]
    assert remote[1].score(ids_a[0], 0.0, None) == local[1].score(ids_a[0], 0.0, None)


def test_tip_frames_cross_only_when_new(remote: tuple[RobotBackend, SimProcess]) -> None:
    backend, _ = remote
    f0 = backend.tip_camera.latest()
    assert backend.tip_camera.latest() is f0  # same simulated instant: no second transfer
    backend.clock.sleep(1.0)
    f1 = backend.tip_camera.latest()
    assert f1.index - f0.index == 30 and f1.image.shape == (240, 320, 3)


def test_errors_keep_their_type_across_the_process(remote: tuple[RobotBackend, SimProcess]) -> None:
    backend, _ = remote
    with pytest.raises(JointLimitViolation) as info:
        backend.arm.move_to_joints(np.full(6, 9.0))
    assert info.value.joint == "joint1" and info.value.value_rad == 9.0
    with pytest.raises(ValueError, match="6 joint targets"):
        backend.arm.move_to_joints(np.zeros(5))
    with pytest.raises(ValueError, match="negative"):
        backend.clock.sleep(-1.0)
    assert backend.arm.fault() is None  # the simulator is still there after errors


def test_a_dead_simulator_is_a_fault_and_a_clear_error() -> None:
    backend, sim = make_sim_process_backend("base", seed=3)
    try:
        pid = sim.pid
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(SimProcessError, match="exited"):
            backend.arm.stop()
        fault = backend.arm.fault()
        assert fault is not None and "exited" in fault
        backend.arm.joint_state()  # the last readings stay readable
    finally:
        sim.close()
    with pytest.raises(SimProcessError, match="closed"):
        backend.clock.sleep(0.1)


def _running(pid: int) -> bool:
    """Alive and not a zombie waiting to be reaped."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_the_simulator_ends_when_the_process_that_started_it_dies() -> None:
    script = "\n".join(
        ["import time", "from sim.process import SimProcess", "s = SimProcess('base', 1)",
         "print('PID', s.pid, flush=True)", "time.sleep(60)"]
    )  # fmt: skip
    parent = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    try:
        assert parent.stdout is not None
        line = ""
        while not line.startswith("PID "):  # the simulator shares this stdout (pybullet prints a banner)
            line = parent.stdout.readline()
            assert line, "the parent exited before it started the simulator"
        pid = int(line.split()[1])
        assert _running(pid)
    finally:
        parent.kill()  # no clean-up code runs: the pipe just breaks
        parent.wait()
    deadline = time.monotonic() + 10.0
    while _running(pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _running(pid)

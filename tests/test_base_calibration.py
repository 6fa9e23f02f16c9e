"""The base camera's calibration from a ball between the fingers: the fit on views made up with a known answer, the
file, and the whole procedure in the simulator, judged by its ground truth."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pybullet as pb
import pytest
from typer.testing import CliRunner

from perception.camera import Intrinsics, deproject
from perception.learned import LearnedDetector
from robot.base_calibration import (
    BALL_RADIUS_M,
    INTO_PLANTS,
    BallObservation,
    BaseCalibrationConfig,
    BaseCameraCalibration,
    CalibratedBaseCamera,
    Trail,
    ball_orientations,
    calibrate_base_camera,
    collect_observations,
    fit_base_camera,
    pan_rotation,
    return_arm,
    skipped_reasons,
    with_ball,
)
from robot.clearance import SurfaceIndex
from robot.collision import CollisionModel
from robot.errors import CalibrationFailed
from robot.kinematics import GRASP_FRAME, ArmKinematics
from robot.model import RobotModel
from robot.scan import ScanConfig
from robot.transforms import axis_angle_to_matrix, make_transform
from server.calibrate_base import calibrate_on
from server.cli import app
from server.session import RobotSession
from server.settings import Settings
from sim.backend import GroundTruth, make_sim_backend
from sim.calibration import judge_points, pose_error, pose_gaps
from tests.live_server import live_server

MODEL = RobotModel.from_urdf()
K_WIDTH, K_HEIGHT = 640, 480


def _believed(pan: float, tilt: float) -> np.ndarray:
    return MODEL.forward({"camera_pan": pan, "camera_tilt": tilt}, "base_camera_color_optical")


def _shifted(o: BallObservation, dp_m: list[float]) -> BallObservation:
    return BallObservation(o.T_base_camera_believed, o.p_camera_ball_m + np.array(dp_m), o.T_base_grasp)


def _true_calibration() -> BaseCameraCalibration:
    axis = np.array([0.4, -0.5, 0.77])
    R = axis_angle_to_matrix(axis / np.linalg.norm(axis), 0.02)
    return BaseCameraCalibration(
        pan_rotation(MODEL, 0.012),
        make_transform(R, np.array([0.002, -0.003, 0.001])),
        0.012,
        np.array([0.0, 0.0, 0.006]),  # the ball 6 mm nearer the fingertips than the grasp centre
    )


def _ball_views(truth: BaseCameraCalibration, noise_m: float) -> tuple[Intrinsics, list[BallObservation]]:
    """The ball where the default configuration puts it in each of the scan's views, held by a gripper turned one of
    the ways ``ball_orientations`` offers about the line of sight (drawn at random), at ``truth.ball_offset_m`` from
    the grasp centre, and seen through ``truth`` with ``noise_m`` of localisation noise on each axis."""
    K = Intrinsics.from_vertical_fov(K_WIDTH, K_HEIGHT, np.radians(42.5))
    rng = np.random.default_rng(0)
    observations = []
    for pan, tilt in ScanConfig().views_rad:
        T_believed = _believed(pan, tilt)
        T_true = truth.apply(T_believed)
        for fu, fv, r in BaseCalibrationConfig().image_points:
            p_camera = deproject(K, np.array([[fu * K_WIDTH, fv * K_HEIGHT]]), np.array([r]))[0]
            p_base = (T_true @ np.append(p_camera, 1.0))[:3]
            rotations = ball_orientations(T_true[:3, :3] @ p_camera, 12)
            R = rotations[int(rng.integers(len(rotations)))]
            T_base_grasp = make_transform(R, p_base - R @ truth.ball_offset_m)
            observations.append(BallObservation(T_believed, p_camera + rng.normal(0.0, noise_m, 3), T_base_grasp))
    return K, observations


def test_two_tilts_tell_the_pan_zero_from_the_mount_and_the_turns_of_the_hand_tell_where_the_ball_sits() -> None:
    truth = _true_calibration()
    _, observations = _ball_views(truth, noise_m=0.0)
    fitted, used = fit_base_camera(observations, MODEL)
    assert all(used)
    assert fitted.pan_offset_rad == pytest.approx(0.012, abs=1e-5)
    assert np.allclose(fitted.T_camera_correction, truth.T_camera_correction, atol=1e-5)
    assert np.allclose(fitted.ball_offset_m, truth.ball_offset_m, atol=1e-5)


def test_the_fit_puts_the_camera_within_about_a_millimetre_and_drops_the_views_that_disagree() -> None:
    """With half a millimetre of noise the split between the pan zero, the mount and the ball's seat is loose (two
    tilts 0.45 rad apart), but the pose they make together holds at 40 cm, in the views fitted and in one never
    seen: under a millimetre on average, 1.5 mm at the image's corners."""
    truth = _true_calibration()
    K, observations = _ball_views(truth, noise_m=0.0005)
    observations[3] = _shifted(observations[3], [0.0, 0.0, 0.03])  # a leaf's depth, say
    observations[17] = _shifted(observations[17], [0.02, 0.0, 0.0])  # a neighbour's box

    fitted, used = fit_base_camera(observations, MODEL)

    assert [i for i, u in enumerate(used) if not u] == [3, 17]
    assert fitted.n_used == 28
    assert fitted.rms_m is not None and fitted.rms_before_m is not None
    assert fitted.rms_m < 0.0012 < 0.005 < fitted.rms_before_m
    for pan, tilt in [*ScanConfig().views_rad, (0.2, 0.1)]:
        T = _believed(pan, tilt)
        gap = pose_gaps(fitted.apply(T), truth.apply(T), judge_points(K))
        assert gap.mean() < 0.001 and gap.max() < 0.0015, (pan, tilt, gap)


def test_too_few_views_of_the_ball_is_an_error_that_says_so() -> None:
    T = _believed(0.0, 0.3)
    with pytest.raises(CalibrationFailed, match="3 views of the ball, need at least 6"):
        fit_base_camera([BallObservation(T, np.array([0.0, 0.0, 0.3]), np.eye(4))] * 3, MODEL)


def test_a_calibration_file_round_trips_and_a_bad_one_names_itself(tmp_path: Path) -> None:
    calibration = _true_calibration()
    path = tmp_path / "cal.json"
    calibration.save(path)
    loaded = BaseCameraCalibration.load(path)
    T = _believed(0.3, -0.1)
    assert np.allclose(loaded.apply(T), calibration.apply(T), atol=1e-8)
    assert loaded.pan_offset_rad == calibration.pan_offset_rad
    assert np.allclose(loaded.ball_offset_m, calibration.ball_offset_m)

    raw = json.loads(path.read_text())
    raw["T_camera_correction"][0][0] = 2.0
    path.write_text(json.dumps(raw))
    with pytest.raises(ValueError, match=r"cal\.json: T_camera_correction must be a 4x4 rigid transform"):
        BaseCameraCalibration.load(path)
    with pytest.raises(ValueError, match="calibrate base-camera"):
        BaseCameraCalibration.load(tmp_path / "none.json")
    result = CliRunner().invoke(app, ["serve", "--base-calibration", str(path)])
    assert result.exit_code == 2
    assert "rigid transform" in result.output


@pytest.mark.slow
def test_a_ball_between_the_fingers_calibrates_the_simulated_base_camera() -> None:
    """Seed 1's world has its pan-tilt and mount errors; four of the scan's views, three ball positions each. The
    ball sits 6 mm nearer the fingertips than the grasp centre, as a hand might put it. The robot faces open space
    (the plants are out of the scene), as the calibration should be run."""
    backend, world = make_sim_backend("base", 1)
    truth = GroundTruth(world)
    try:
        truth.hold_ball(offset_m=(0.0, 0.0, 0.006))
        truth.hide_plants()
        q_start = backend.arm.joint_state().positions_rad.copy()
        config = BaseCalibrationConfig(
            views_rad=((0.0, 0.30), (0.45, 0.30), (0.45, -0.15), (0.0, -0.15)),
            image_points=BaseCalibrationConfig().image_points[:3],
        )
        seen: list[str] = []
        calibration, reports = calibrate_base_camera(
            backend, LearnedDetector(), config, lambda r: seen.append(r.skipped or "ok"),
            on_look=lambda n: seen.append(f"looked at {n}"),
        )  # fmt: skip
        assert seen[:4] == [f"looked at {n}" for n in (1, 2, 3, 4)]  # every view, before the arm moves
        assert len(reports) == len(seen) - 4 == 12
        for r in reports:  # where the ball went: the arm's own grasp centre where it got there
            assert r.outcome in ("seen", "not seen", "unreachable") and not r.moved  # nothing in the way here
            if r.observation is not None:
                assert np.allclose(r.target_m, r.observation.T_base_grasp[:3, 3]) and r.outcome == "seen"
        assert calibration.n_used >= 9
        assert np.allclose(calibration.ball_offset_m, [0.0, 0.0, 0.006], atol=0.002)
        assert np.allclose(backend.arm.joint_state().positions_rad, q_start, atol=1e-3)  # back where it started
        world.drop_ball()
        before, after = pose_error(backend, truth.T_base_camera_true, calibration)
        assert before > 0.010  # this world's camera is off by over a centimetre at 40 cm ...
        assert after < 0.003, (before, after)  # ... and the calibration takes most of it away

        camera = CalibratedBaseCamera(backend.base_camera, calibration)
        frame = camera.capture()
        assert np.allclose(frame.T_base_camera, calibration.apply(backend.base_camera.capture().T_base_camera))
        assert (
            pose_gaps(frame.T_base_camera, truth.T_base_camera_true(), judge_points(camera.intrinsics)).mean() < 0.003
        )
    finally:
        world.close()


def _plant_contacts(world: Any, since_s: float) -> set[tuple[str, str]]:
    """The plant parts the robot reached into by more than 2 mm since ``since_s``: (kind, object)."""
    return {
        (c.kind, c.object_id)
        for c in world.contacts
        if c.time_s >= since_s and c.kind not in ("ground", "other") and c.penetration_m > 0.002
    }


@pytest.mark.slow
def test_in_front_of_the_row_the_arm_keeps_off_the_leaves_and_fruit_the_camera_saw() -> None:
    """Seed 2's row, two views: without the check the arm reaches into berries, leaves and a peduncle; with it the
    camera looks first, the poses it would take there are moved or skipped for the plants, the arm comes back the
    way it went, and it touches nothing. Then the same views with the plants taken away (as if facing open space):
    nothing is in the way and the row comes back as it was."""
    views = ((0.0, 0.30), (0.45, 0.30))
    touched = {}
    for margin in (None, BaseCalibrationConfig().plant_margin_m):
        backend, world = make_sim_backend("base", 2)
        truth = GroundTruth(world)
        try:
            truth.hold_ball()
            q_start = backend.arm.joint_state().positions_rad.copy()
            t0 = world.time_s
            reports = collect_observations(
                backend, LearnedDetector(), BaseCalibrationConfig(views_rad=views, plant_margin_m=margin)
            )
            touched[margin] = _plant_contacts(world, t0)
            skipped = skipped_reasons(reports)
            assert np.allclose(backend.arm.joint_state().positions_rad, q_start, atol=1e-3)
            if margin is None:
                assert {kind for kind, _ in touched[margin]} >= {"berry", "leaf"}, touched[margin]
                assert INTO_PLANTS not in skipped
                continue
            assert touched[margin] == set(), touched[margin]
            assert skipped[INTO_PLANTS] >= 1, skipped
            assert sum(r.outcome == "plants" for r in reports) == skipped[INTO_PLANTS]
            assert any(r.moved and r.outcome == "seen" for r in reports)  # moved off the plants and seen there
            assert sum(r.observation is not None for r in reports) >= 5

            colours = [pb.getVisualShapeData(b, physicsClientId=world.client)[0][7] for b in world.truth.kinds]
            truth.hide_plants()
            t1 = world.time_s
            reports = collect_observations(backend, LearnedDetector(), BaseCalibrationConfig(views_rad=views))
            assert _plant_contacts(world, t1) == set()
            assert INTO_PLANTS not in skipped_reasons(reports)
            truth.show_plants()
            assert [pb.getVisualShapeData(b, physicsClientId=world.client)[0][7] for b in world.truth.kinds] == colours
            t2 = world.time_s  # and the robot touches them again
            collect_observations(
                backend, LearnedDetector(), BaseCalibrationConfig(views_rad=views, plant_margin_m=None)
            )
            assert _plant_contacts(world, t2) == touched[None]
        finally:
            world.close()


@dataclass
class _GripperLog:
    """The simulated arm, noting where the arm was at each command to the fingers."""

    arm: Any
    calls: list[tuple[str, np.ndarray]] = field(default_factory=list)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.arm, name)

    def close_gripper(self) -> None:
        self.calls.append(("close", self.arm.joint_state().positions_rad.copy()))
        self.arm.close_gripper()

    def open_gripper(self) -> None:
        self.calls.append(("open", self.arm.joint_state().positions_rad.copy()))
        self.arm.open_gripper()


@pytest.mark.slow
def test_without_a_ball_the_calibration_fails_and_says_what_it_saw() -> None:
    """As on the real robot (no simulator to hold the ball): the fingers close before the arm moves and open once it
    is back, also when the calibration fails. The robot faces open space (the plants are out of the scene)."""
    backend, world = make_sim_backend("base", 1)
    try:
        world.hide_plants()
        arm = _GripperLog(backend.arm)
        robot = replace(backend, arm=arm)
        q_start = backend.arm.joint_state().positions_rad.copy()
        config = BaseCalibrationConfig(views_rad=((0.0, 0.30),), image_points=BaseCalibrationConfig().image_points[:3])
        with pytest.raises(CalibrationFailed, match=r"the ball was seen at 0 of 3 poses.*between the fingers"):
            calibrate_on(robot, None, LearnedDetector(), config)
        assert [what for what, _ in arm.calls] == ["close", "open"]
        for _, q in arm.calls:
            assert np.allclose(q, q_start, atol=1e-3)
    finally:
        world.close()


@pytest.mark.slow
def test_the_command_calibrates_the_simulator_and_the_console_uses_the_file(tmp_path: Path) -> None:
    out = tmp_path / "base_camera.json"
    result = CliRunner().invoke(app, ["calibrate", "base-camera", "--seed", "2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    found = re.search(r"were off by ([\d.]+) mm on average before, ([\d.]+) mm after", result.output)
    assert found is not None, result.output
    before_mm, after_mm = map(float, found.groups())
    assert before_mm > 5.0 and after_mm < 3.0
    assert f"detect2grasp serve --backend sim --seed 2 --data-dir {tmp_path} starts with it" in result.output
    calibration = BaseCameraCalibration.load(out)
    assert calibration.made_for == {"robot": "simulator", "scene": "base", "seed": 2} and calibration.made_at

    session = RobotSession.create(Settings(backend="sim", seed=2, realtime=False, base_calibration=out))
    try:
        camera = session.backend.base_camera
        assert isinstance(camera, CalibratedBaseCamera)
        frame = camera.capture()
        assert np.allclose(frame.T_base_camera, calibration.apply(camera.camera.capture().T_base_camera))
    finally:
        session.backend.close()
        assert session.simulator is not None
        session.simulator.close()

    # A console on the same world, keeping its data where the command wrote, starts with the file by itself.
    settings = Settings(seed=2, data_dir=tmp_path, token="cal")
    with live_server(settings) as url:
        state = httpx.get(f"{url}/api/state", headers={"Authorization": "Bearer cal"}, timeout=30).json()
    assert state["base_calibration"]["file"] == str(out)
    assert state["base_calibration"]["rms_m"] == pytest.approx(calibration.rms_m)
    assert state["base_calibration"]["made_at"] == calibration.made_at
    assert state["base_calibration_note"].startswith(f"applying the saved {out}, made {calibration.made_at}")


@dataclass
class _FaultAfter:
    """The simulated arm, whose controller reports a fault once it has been sent ``moves`` joint moves."""

    arm: Any
    moves: int

    def __getattr__(self, name: str) -> Any:
        return getattr(self.arm, name)

    def move_to_joints(self, q_rad: np.ndarray, speed_scale: float = 1.0) -> None:
        self.moves -= 1
        self.arm.move_to_joints(q_rad, speed_scale)

    def fault(self) -> str | None:
        return "C22: self-collision detected" if self.moves < 0 else None


@pytest.mark.slow
def test_an_arm_fault_stops_the_calibration_where_the_arm_halted() -> None:
    backend, world = make_sim_backend("base", 1)
    try:
        faulty = replace(backend, arm=_FaultAfter(backend.arm, moves=1))
        world.hold_ball()
        world.hide_plants()
        q_start = backend.arm.joint_state().positions_rad.copy()
        config = BaseCalibrationConfig(views_rad=((0.0, 0.30),), image_points=BaseCalibrationConfig().image_points[:3])
        with pytest.raises(CalibrationFailed, match="arm fault: C22"):
            calibrate_base_camera(faulty, LearnedDetector(), config)
        backend.clock.sleep(1.0)  # it brakes at its acceleration limit
        assert not backend.arm.is_moving()
        q_halted = backend.arm.joint_state().positions_rad.copy()
        assert np.abs(q_halted - q_start).max() > 0.1  # it halted on the way to the second pose ...
        backend.clock.sleep(1.0)
        assert np.allclose(backend.arm.joint_state().positions_rad, q_halted, atol=1e-6)  # ... and no way back began
    finally:
        world.close()


@dataclass
class _MoveLog:
    """The simulated arm, noting every joint move it is sent."""

    arm: Any
    moves: list[np.ndarray] = field(default_factory=list)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.arm, name)

    def move_to_joints(self, q_rad: np.ndarray, speed_scale: float = 1.0) -> None:
        self.moves.append(np.asarray(q_rad, float).copy())
        self.arm.move_to_joints(q_rad, speed_scale)


def test_the_way_back_is_the_way_the_arm_came_when_the_straight_one_would_cross_a_surface() -> None:
    """The arm went from where it began (q0) to qa, then to qb. A surface lies on the straight joint path from qb
    back to q0 and on neither leg it came by: with the calibration's trail the arm goes back by qa; without one,
    or with nothing in the way, straight."""
    backend, world = make_sim_backend("base", 2)
    try:
        world.hide_plants()
        q0 = backend.arm.joint_state().positions_rad.copy()
        qa = q0 + np.array([0.6, 0.0, 0.0, 0.0, 0.0, 0.0])
        qb = qa + np.array([0.0, 0.5, 0.0, 0.0, 0.0, 0.0])
        model = RobotModel.from_urdf()
        sweep = with_ball(CollisionModel.from_urdf(model), BALL_RADIUS_M)
        halfway = ArmKinematics(model, tool_frame=GRASP_FRAME).fk(0.5 * (q0 + qb))[:3, 3]
        in_the_way = SurfaceIndex(halfway[None] + np.random.default_rng(0).normal(0.0, 0.003, (10, 3)))
        config = BaseCalibrationConfig()
        for trail, route in (
            (Trail([q0, qa, qb], in_the_way, sweep), [qa, q0]),
            (Trail([q0, qa, qb], SurfaceIndex(np.zeros((0, 3))), sweep), [q0]),
            (None, [q0]),
        ):
            world.teleport(arm_q=qb)
            log = _MoveLog(backend.arm)
            return_arm(replace(backend, arm=log), q0, config, trail=trail)
            assert len(log.moves) == len(route), log.moves
            assert all(np.allclose(a, b) for a, b in zip(log.moves, route, strict=True)), log.moves
            assert np.allclose(backend.arm.joint_state().positions_rad, q0, atol=1e-3)
    finally:
        world.close()

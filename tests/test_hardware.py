"""The real robot's adapters (robot/hardware/): the Lite 6 through a double of the xArm SDK's calls, the tip camera
on real video files, the RealSense's frame conversion, the configuration file and `detect2grasp hardware check`."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from perception.camera import Intrinsics
from robot.errors import ArmFault, HardwareUnavailable, JointLimitViolation
from robot.hardware.backend import load_hardware_config
from robot.hardware.cameras import RealSenseCamera, RealSenseConfig, TipCameraConfig, VideoTipCamera, rgbd_frame
from robot.hardware.clock import WallClock
from robot.hardware.lite6 import JOINT_VELOCITY_MODE, POSITION_MODE, STOPPING, Lite6Arm, Lite6Config, connect_xarm
from robot.hardware.pan_tilt import FixedPanTilt
from robot.interfaces import Arm, Clock, RGBDFrame, RobotBackend, TipCamera
from robot.kinematics import ArmKinematics
from robot.limits import LITE6_LIMITS
from tests.doubles import HOME, FakeXArmAPI, ManualClock

EXAMPLE = Path(__file__).resolve().parents[1] / "robot" / "hardware" / "example.toml"
KIN = ArmKinematics.default()


def lite6(config: Lite6Config | None = None) -> tuple[Lite6Arm, FakeXArmAPI, ManualClock]:
    clock = ManualClock()
    api = FakeXArmAPI(clock, HOME.copy())
    return Lite6Arm(api, config or Lite6Config(), clock, KIN), api, clock


def test_the_adapters_implement_the_interfaces() -> None:
    arm, _, _ = lite6()
    assert isinstance(arm, Arm) and isinstance(WallClock(), Clock)


def test_a_joint_move_goes_out_in_radians_and_slowed_so_the_tip_keeps_its_speed_limit() -> None:
    arm, api, _ = lite6(Lite6Config(max_speed_scale=0.5))
    assert api.enabled  # motors enabled on connect
    q1 = HOME + np.array([0.6, -0.3, 0.4, 0.0, 0.2, 0.1])
    arm.move_to_joints(q1, speed_scale=1.0)
    (name, call) = api.calls[-1]
    assert name == "set_servo_angle" and call["is_radian"] and not call["wait"]
    assert np.allclose(call["angle"], q1) and api.mode == POSITION_MODE
    span = float(np.max(np.abs(q1 - HOME)))
    peak_tip_m_s = call["speed"] / span * KIN.tip_speed_along(HOME, q1)
    assert call["speed"] <= 0.5 * float(np.min(KIN.velocity_limits)) + 1e-12
    assert peak_tip_m_s <= 0.5 * LITE6_LIMITS.tcp_speed_m_s + 1e-9
    assert arm.is_moving()  # before the controller reports the motion: the command is what counts
    for _ in range(2000):
        api.advance(0.02)
        if not arm.is_moving():
            break
    assert not arm.is_moving() and np.allclose(arm.joint_state().positions_rad, q1)
    with pytest.raises(JointLimitViolation):
        arm.move_to_joints(HOME + np.array([10.0, 0, 0, 0, 0, 0]))


def test_a_tip_twist_becomes_the_joint_velocity_that_moves_the_tip_so_and_lapses() -> None:
    arm, api, clock = lite6(Lite6Config(velocity_lapse_s=0.2))
    T0 = KIN.fk(HOME)
    twist = np.array([0.0, 0.0, 0.04, 0.0, 0.0, 0.0])  # 4 cm/s along the camera's line of sight
    arm.set_tip_velocity(twist)
    name, call = api.calls[-1]
    assert name == "vc_set_joint_velocity" and api.mode == JOINT_VELOCITY_MODE and call["duration"] == 0.2
    assert np.allclose(call["speeds"], KIN.tool_twist_to_joint_velocity(HOME, twist))
    api.advance(0.1)
    moved = KIN.fk(arm.joint_state().positions_rad)[:3, 3] - T0[:3, 3]
    assert np.allclose(moved, T0[:3, :3] @ np.array([0, 0, 0.004]), atol=2e-4)  # 4 mm along the tip's z
    assert arm.is_moving()
    api.advance(0.3)  # not renewed: it lapses
    assert not arm.is_moving()
    q_still = arm.joint_state().positions_rad
    api.advance(0.2)
    assert np.allclose(arm.joint_state().positions_rad, q_still)
    arm.set_tip_velocity(np.array([5.0, 0, 0, 0, 0, 3.0]))  # far beyond the limits: scaled into them
    speeds = np.abs(api.calls[-1][1]["speeds"])
    assert np.all(speeds <= 0.5 * KIN.velocity_limits + 1e-9)
    assert clock.now() > 0


def test_a_stop_brakes_and_the_next_command_makes_the_controller_ready_again() -> None:
    arm, api, _ = lite6()
    arm.set_tip_velocity(np.array([0.0, 0.0, 0.03, 0.0, 0.0, 0.0]))
    arm.stop()
    names = [n for n, _ in api.calls[-2:]]
    assert names == ["vc_set_joint_velocity", "set_state"] and api.calls[-1][1]["state"] == STOPPING
    assert np.all(np.array(api.calls[-2][1]["speeds"]) == 0) and not arm.is_moving()
    arm.move_to_joints(HOME + 0.1)  # motors on, position mode, ready, then the motion
    assert [n for n, _ in api.calls[-4:]] == ["motion_enable", "set_mode", "set_state", "set_servo_angle"]
    assert api.target is not None and arm.fault() is None


def test_refusals_and_faults_say_what_happened() -> None:
    arm, api, _ = lite6()
    api.refuse = 23
    with pytest.raises(ArmFault, match="SDK code 23"):
        arm.move_to_joints(HOME + 0.1)
    assert "SDK code 23" in (arm.fault() or "")
    api.refuse = 0
    arm.move_to_joints(HOME + 0.1)
    assert arm.fault() is None  # a command that is taken clears it
    api.error_code = 31
    assert "error 31" in (arm.fault() or "")
    api.connected = False
    assert "192.168.1.185" in (arm.fault() or "") and "not connected" in (arm.fault() or "")
    with pytest.raises(ValueError, match="gripper"):
        Lite6Config(gripper="valve")
    with pytest.raises(ValueError, match="lapse"):
        Lite6Config(velocity_lapse_s=0)


@pytest.mark.parametrize(("gripper", "closed", "opened"), [
    ("cgpio:2", ("cgpio", 2, 1), ("cgpio", 2, 0)),
    ("tgpio:0", ("tgpio", 0, 1), ("tgpio", 0, 0)),
    ("lite6", ("lite6", 0, 1), ("lite6", 0, 0)),
])  # fmt: skip
def test_the_gripper_valve_and_its_closing_time(gripper: str, closed: tuple, opened: tuple) -> None:
    arm, api, clock = lite6(Lite6Config(gripper=gripper, gripper_close_s=0.5))
    arm.close_gripper()
    assert api.outputs[-1] == closed and not arm.gripper_closed()
    clock.sleep(0.6)
    assert arm.gripper_closed()
    arm.open_gripper()
    assert api.outputs[-1] == opened and not arm.gripper_closed()


def _video(path: Path, frames: int, size: tuple[int, int] = (640, 480)) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, size)
    for i in range(frames):
        bgr = np.zeros((size[1], size[0], 3), np.uint8)
        bgr[:, :, 2] = 220  # red in OpenCV's BGR
        cv2.circle(bgr, (size[0] // 2, size[1] // 2), 30 + i, (0, 200, 0), -1)
        writer.write(bgr)
    writer.release()
    return path


def test_the_tip_camera_plays_a_video_file_at_its_rate_in_rgb_at_its_size(tmp_path: Path) -> None:
    camera = VideoTipCamera(TipCameraConfig(source=str(_video(tmp_path / "tip.avi", 20)), rate_hz=30.0), WallClock())
    try:
        assert isinstance(camera, TipCamera)
        first = camera.latest()
        assert first.image.shape == (240, 320, 3) and first.image.dtype == np.uint8
        assert first.image[5, 5, 0] > 180 and first.image[5, 5, 2] < 60  # red stays red: RGB, not BGR
        time.sleep(0.3)
        later = camera.latest()
        assert later.index > first.index and later.time_s > first.time_s
        assert (later.index - first.index) / (later.time_s - first.time_s) == pytest.approx(30, rel=0.35)
        time.sleep(0.6)  # past the file's 20 frames: the last stays the latest
        assert camera.latest().index == 19
        K = camera.intrinsics
        assert K.width_px == 320 and np.degrees(K.hfov_rad) == pytest.approx(100.0)
    finally:
        camera.close()
    with pytest.raises(HardwareUnavailable, match="/dev/video"):
        VideoTipCamera(TipCameraConfig(source=str(tmp_path / "none.avi")), WallClock())


def test_a_realsense_frame_becomes_metres_with_missing_depth_kept_missing() -> None:
    K = Intrinsics.from_vertical_fov(8, 6, 1.0)
    raw = np.full((6, 8), 400, np.uint16)
    raw[0, 0] = 0
    frame = rgbd_frame(np.zeros((6, 8, 3), np.uint8), raw, 0.001, K, np.eye(4), 1.5)
    assert frame.depth_m.dtype == np.float32 and frame.depth_m[0, 0] == 0.0
    assert frame.depth_m[1, 1] == pytest.approx(0.4) and frame.time_s == 1.5
    with pytest.raises(ValueError, match="8x6"):
        rgbd_frame(np.zeros((6, 8, 3), np.uint8), np.zeros((5, 8), np.uint16), 0.001, K, np.eye(4), 0.0)


def test_missing_sdks_say_how_to_install_them(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import then fails as if it were not installed
    with pytest.raises(HardwareUnavailable, match=r"pip install 'detect2grasp\[hardware\]'"):
        RealSenseCamera(RealSenseConfig(), lambda: np.eye(4), WallClock())
    monkeypatch.setitem(sys.modules, "xarm", None)
    monkeypatch.setitem(sys.modules, "xarm.wrapper", None)
    with pytest.raises(HardwareUnavailable, match="xarm-python-sdk"):
        connect_xarm("192.168.1.185")


def test_a_failed_connection_names_the_address_and_leaves_the_process_socket_timeout_alone(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The xArm SDK sets a process-wide 1 s default socket timeout as it connects (xarm/core/comm/socket_port.py),
    which made the simulator's pipe, opened later in the same process, time out at start; connect_xarm puts the
    default back. A stand-in for the SDK's module does what the SDK does, and fails as it does with no controller."""
    import socket
    import types

    class XArmAPI:
        def __init__(self, port: str, is_radian: bool, do_not_open: bool) -> None:
            assert is_radian and do_not_open
            self.connected = False

        def connect(self) -> None:
            socket.setdefaulttimeout(1)
            raise Exception("connect socket failed")  # what the SDK raises

    wrapper = types.ModuleType("xarm.wrapper")
    wrapper.XArmAPI = XArmAPI  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "xarm", types.ModuleType("xarm"))
    monkeypatch.setitem(sys.modules, "xarm.wrapper", wrapper)
    before = socket.getdefaulttimeout()
    with pytest.raises(
        HardwareUnavailable, match=r"no Lite 6 controller answers at 10\.0\.0\.9.*connect socket failed"
    ):
        connect_xarm("10.0.0.9")
    assert socket.getdefaulttimeout() == before


def test_the_configuration_file_loads_and_names_what_it_does_not_know(tmp_path: Path) -> None:
    config = load_hardware_config(EXAMPLE)
    assert config.arm.max_speed_scale == 0.3 and config.tip_camera.source == "0" and config.pan_tilt.tilt_rad == 0.3
    bad = tmp_path / "bad.toml"
    bad.write_text('[arm]\nipp = "10.0.0.2"\n')
    with pytest.raises(ValueError, match=r"\[arm\] has no key ipp; it takes: .*\bip\b"):
        load_hardware_config(bad)
    bad.write_text("[wheels]\n")
    with pytest.raises(ValueError, match="no section wheels"):
        load_hardware_config(bad)
    for matrix in ("[[1, 0], [0, 1]]", "[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]"):
        bad.write_text(f"[extrinsics]\nT_camera_correction = {matrix}\n")  # not 4x4; a scale, not a rotation
        with pytest.raises(ValueError, match="4x4 rigid transform"):
            load_hardware_config(bad)
    good = tmp_path / "good.toml"  # what calibrate-tip prints, pasted in
    good.write_text("[tip_camera]\nintrinsics_px = [150.0, 150.0, 160.0, 120.0]\ndistortion = [-0.28, 0.07, 0, 0, 0]\n")
    assert load_hardware_config(good).tip_camera.distortion == (-0.28, 0.07, 0, 0, 0)
    bad.write_text("[tip_camera]\ndistortion = [-0.28, 0.07, 0, 0, 0]\n")
    with pytest.raises(ValueError, match=r"bad.toml: distortion needs the intrinsics_px"):
        load_hardware_config(bad)
    bad.write_text("[arm\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_hardware_config(bad)
    with pytest.raises(ValueError, match="no hardware configuration"):
        load_hardware_config(tmp_path / "missing.toml")


def test_hardware_check_reports_each_device_and_fails_when_one_does(tmp_path: Path) -> None:
    from server.cli import app

    video = _video(tmp_path / "tip.avi", 60)
    config = tmp_path / "robot.toml"
    text = EXAMPLE.read_text().replace('ip = "192.168.1.185"', 'ip = "127.0.0.1"')
    config.write_text(text.replace('source = "0"', f'source = "{video}"'))
    result = CliRunner().invoke(app, ["hardware", "check", "--config", str(config)])
    out = result.output
    assert result.exit_code == 1, out
    assert "arm: FAILED: " in out and "base camera: FAILED: " in out  # nothing answers here
    assert "tip camera: ok" in out and "320x240" in out and "frames/s" in out and "pan-tilt: fixed" in out
    assert "frames as the lens gives them" in out and "(from hfov_deg 100: not calibrated)" in out
    missing = CliRunner().invoke(app, ["hardware", "check", "--config", str(tmp_path / "none.toml")])
    assert missing.exit_code == 2 and "no hardware configuration" in missing.output
    serve = CliRunner().invoke(app, ["serve", "--backend", "hardware"])
    assert serve.exit_code == 2 and "--hardware-config" in serve.output
    interval = sys.getswitchinterval()  # serve sets its own
    try:
        args = ["--hardware-config", str(config), "--port", "0", "--data-dir", str(tmp_path / "data")]
        serve = CliRunner().invoke(app, ["serve", "--backend", "hardware", *args])
    finally:
        sys.setswitchinterval(interval)
    assert isinstance(serve.exception, ValueError), serve.output  # main() prints it as "Error: ..." with status 2
    assert str(serve.exception).startswith("the console did not start: ")


class BlankCamera:
    """A base camera that sees nothing (no depth anywhere)."""

    intrinsics = Intrinsics.from_vertical_fov(640, 480, np.radians(42.0))

    def capture(self) -> RGBDFrame:
        K = self.intrinsics
        return rgbd_frame(
            np.zeros((K.height_px, K.width_px, 3), np.uint8), np.zeros((K.height_px, K.width_px), np.uint16), 0.001,
            K, np.eye(4), time.monotonic(),
        )  # fmt: skip


@pytest.mark.browser
@pytest.mark.slow
def test_the_console_runs_on_the_hardware_adapters(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The console on the real robot's adapters, with the SDK's double for the arm and a video file for the tip
    camera: joints reach the state, tip frames the live view with no simulator behind them, a scan runs, and the
    devices are closed at shutdown."""
    import httpx

    from server.session import BACKENDS
    from server.settings import Settings
    from server.tip import placeholder_jpeg
    from tests.live_server import live_server
    from tests.test_browser import chromium, open_page

    video = _video(tmp_path / "tip.avi", 30)
    opened: list[VideoTipCamera] = []

    def doubles(settings: Settings) -> tuple[RobotBackend, None]:
        clock = WallClock()
        tip = VideoTipCamera(TipCameraConfig(source=str(video), loop=True), clock)
        opened.append(tip)
        arm = Lite6Arm(FakeXArmAPI(ManualClock(), HOME.copy()), Lite6Config(), clock, KIN)
        return RobotBackend(arm, FixedPanTilt(), BlankCamera(), tip, clock, name="lite6"), None

    monkeypatch.setitem(BACKENDS, "hardware-doubles", doubles)
    token = "hardware-test"
    settings = Settings(backend="hardware-doubles", scene="real", data_dir=tmp_path, token=token)
    with live_server(settings) as url, httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}) as c:
        state = c.get("/api/state").json()
        assert state["backend"] == "lite6" and state["scene"] == "real"
        assert np.allclose([state["joints_rad"][f"joint{i + 1}"] for i in range(6)], HOME)
        with c.stream("GET", "/api/tip.mjpg", timeout=10) as stream:
            data = b""
            for chunk in stream.iter_bytes():
                data += chunk
                jpeg = data[data.find(b"\xff\xd8") : data.find(b"\xff\xd9") + 2]
                if jpeg == placeholder_jpeg():  # sent while no frame has come yet: wait for the camera's
                    data = data[data.find(b"\xff\xd9") + 2 :]
                elif b"\xff\xd9" in data[data.find(b"\xff\xd8") :]:
                    break
        image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (240, 320, 3) and image[5, 5, 2] > 150  # the video's red, in OpenCV's BGR
        scan = c.post("/api/scan", timeout=30)
        assert scan.status_code == 200 and scan.json()["berries"] == []  # a camera that sees nothing
        # The page's calibration dialog on the real robot: Start waits until the operator says the ball is in place
        # and the way is clear; there is no plants box (the plants are wherever the robot stands).
        with chromium() as (browser, errors):
            page = open_page(browser, errors)
            page.goto(f"{url}/?token={token}")
            page.get_by_test_id("calibrate").click(no_wait_after=True)
            page.get_by_test_id("calibrate-dialog").wait_for(state="visible", timeout=30_000)
            assert "Put a red ball" in page.get_by_test_id("calibrate-instructions").inner_text()
            start, ready = page.get_by_test_id("calibrate-start"), page.get_by_test_id("calibrate-ready")
            assert not page.get_by_test_id("keep-plants").is_visible() and ready.is_visible()
            assert start.is_disabled()
            ready.check(no_wait_after=True)
            assert start.is_enabled()
            page.get_by_test_id("calibrate-cancel").click(no_wait_after=True)
            page.close()
        assert c.get("/api/calibration/base-camera").json()["last_run"] is None  # nothing started
    assert opened and opened[0].closed


def _board_views(
    folder: Path, K: np.ndarray, n: int, size: tuple[int, int] = (640, 480),
    distortion: tuple[float, ...] | None = None, spread_m: tuple[float, float] = (0.04, 0.03),
) -> list[Path]:  # fmt: skip
    """Pictures of a 10x7-square board (9x6 inner corners, 25 mm squares) seen by a pinhole camera ``K`` from ``n``
    poses, each the board's texture warped by the plane's homography, moved up to ``spread_m`` across and down;
    with ``distortion`` (OpenCV's k1, k2, p1, p2, k3), then bent by that lens."""
    from scipy.spatial.transform import Rotation

    s_px, margin, square_m = 40, 40, 0.025
    texture = np.full(((7 + 2) * s_px, (10 + 2) * s_px), 255, np.uint8)
    for j in range(7):
        for i in range(10):
            if (i + j) % 2 == 0:
                y, x = margin + j * s_px, margin + i * s_px
                texture[y : y + s_px, x : x + s_px] = 0
    k, o = square_m / s_px, margin + s_px  # texture pixels -> metres from the first inner corner
    A = np.array([[k, 0, -o * k], [0, k, -o * k], [0, 0, 1]])
    rng = np.random.default_rng(3)
    paths = []
    for v in range(n):
        R = Rotation.from_euler("xyz", rng.uniform(-0.45, 0.45, 3)).as_matrix()
        centre = np.array([0.1, 0.0625, 0.0])  # the board's middle, in its own frame
        sx, sy = spread_m
        t = np.array([rng.uniform(-sx, sx), rng.uniform(-sy, sy), rng.uniform(0.26, 0.36)]) - R @ centre
        H = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ A
        image = cv2.warpPerspective(texture, H, size, flags=cv2.INTER_AREA, borderValue=150)
        if distortion is not None:  # each pixel of the bent picture takes the pinhole picture's where the lens saw
            grid = np.stack(np.meshgrid(np.arange(size[0]), np.arange(size[1])), -1).reshape(-1, 1, 2)
            source = cv2.undistortPoints(grid.astype(np.float64), K, np.asarray(distortion), P=K).reshape(
                size[1], size[0], 2
            )
            image = cv2.remap(image, source.astype(np.float32), None, cv2.INTER_LINEAR, borderValue=150)
        paths.append(folder / f"board_{v:02d}.png")
        cv2.imwrite(str(paths[-1]), image)
    return paths


def test_the_tip_camera_calibration_recovers_a_known_camera_at_the_robots_frame_size(tmp_path: Path) -> None:
    from robot.hardware.calibrate import calibrate_tip_camera
    from server.cli import app

    K = np.array([[300.0, 0, 322.0], [0, 300.0, 236.0], [0, 0, 1]])  # at 640x480; the robot uses 320x240
    paths = _board_views(tmp_path, K, 12)
    (tmp_path / "notes.txt").write_text("not an image")
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((480, 640), 200, np.uint8))  # no board in it
    result = calibrate_tip_camera([*paths, tmp_path / "blank.png"], (9, 6), 0.025, (320, 240))
    assert len(result.used) == 12 and result.skipped == ("blank.png",)
    fitted = result.intrinsics
    assert (fitted.width_px, fitted.height_px) == (320, 240)
    assert fitted.fx_px == pytest.approx(150.0, rel=0.02) and fitted.fy_px == pytest.approx(150.0, rel=0.02)
    assert fitted.cx_px == pytest.approx(160.75, abs=2.0) and fitted.cy_px == pytest.approx(117.75, abs=2.0)
    assert result.rms_px < 0.5 and result.distortion_shift_px < 1.0  # a pinhole: hardly any distortion fitted
    out = CliRunner().invoke(app, ["hardware", "calibrate-tip", "--images", str(tmp_path)])
    assert out.exit_code == 0, out.output
    assert "board found in 12 of 13 images" in out.output and "intrinsics_px = [" in out.output
    with pytest.raises(ValueError, match="found the 9x6 board in 1 of 2 images"):
        calibrate_tip_camera([paths[0], tmp_path / "blank.png"])


def test_snapshots_of_the_tip_camera_count_up(tmp_path: Path) -> None:
    from server.cli import app

    video = _video(tmp_path / "tip.avi", 10)
    config = tmp_path / "robot.toml"
    config.write_text(f'[tip_camera]\nsource = "{video}"\n')
    out = tmp_path / "shots"
    for _ in range(2):
        result = CliRunner().invoke(
            app, ["hardware", "snapshot", "--config", str(config), "--out", str(out), "--tip-only"]
        )
        assert result.exit_code == 0, result.output
    shots = sorted(p.name for p in out.iterdir())
    assert shots == ["tip_000.png", "tip_001.png"]
    image = cv2.imread(str(out / shots[0]))
    assert image.shape == (240, 320, 3) and image[5, 5, 2] > 180  # the video's red, as OpenCV writes it
    both = CliRunner().invoke(app, ["hardware", "snapshot", "--config", str(config), "--out", str(out)])
    assert isinstance(both.exception, HardwareUnavailable)  # no RealSense here (or no SDK): said, not hidden
    assert sorted(p.name for p in out.iterdir()) == ["tip_000.png", "tip_001.png", "tip_002.png"]


def test_a_device_that_does_not_open_ends_the_command_with_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from server.cli import TRACEBACK_ENV, main

    config = tmp_path / "robot.toml"
    config.write_text(f'[tip_camera]\nsource = "{tmp_path / "no-such-camera.avi"}"\n')
    monkeypatch.delenv(TRACEBACK_ENV, raising=False)
    monkeypatch.setattr(
        sys, "argv", ["detect2grasp", "hardware", "snapshot", "--config", str(config), "--out", str(tmp_path)]
    )
    with pytest.raises(SystemExit) as exit_info:
        main()
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "Error: the tip camera" in err and "Traceback" not in err


def _board_corners(image: np.ndarray) -> np.ndarray:
    """The 9x6 board's inner corners found in an RGB image (54 x 2, px)."""
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    found, corners = cv2.findChessboardCorners(gray, (9, 6))
    assert found
    return cv2.cornerSubPix(gray, corners, (3, 3), (-1, -1), (cv2.TERM_CRITERIA_EPS, 30, 1e-3)).reshape(-1, 2)


BOARD_M = np.column_stack([np.mgrid[0:9, 0:6].T.reshape(-1, 2) * 0.025, np.zeros(54)])
"""The board's inner corners in its own plane (m), in the order OpenCV finds them."""


def _pinhole_fit_px(corners: np.ndarray, K: Intrinsics) -> float:
    """RMS of the board's corners against the board posed best (``solvePnP``) through the pinhole camera ``K``
    (``Intrinsics``): small only when the picture is a pinhole's and ``K`` is its camera."""
    ok, rvec, tvec = cv2.solvePnP(BOARD_M, corners, K.K, None)
    assert ok
    mapped = cv2.projectPoints(BOARD_M, rvec, tvec, K.K, None)[0].reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum((mapped - corners) ** 2, axis=1))))


def test_a_wide_lens_is_calibrated_and_its_frames_come_undistorted(tmp_path: Path) -> None:
    """A barrel-distorted camera: the calibration finds the distortion and says so; with its two lines in
    [tip_camera], the camera's frames are undistorted: the board seen is a pinhole's picture of it, through the
    intrinsics the camera then reports (the undistorted frame's)."""
    from robot.hardware.calibrate import calibrate_tip_camera
    from server.cli import app

    K = np.array([[300.0, 0, 320.0], [0, 300.0, 240.0], [0, 0, 1]])  # at 640x480
    lens = (-0.28, 0.07, 0.0, 0.0, 0.0)
    paths = _board_views(tmp_path, K, 16, distortion=lens, spread_m=(0.1, 0.07))
    result = calibrate_tip_camera(paths, (9, 6), 0.025, (320, 240))
    assert len(result.used) >= 12 and result.rms_px < 0.5, result
    assert np.allclose(result.distortion[:2], lens[:2], atol=0.02) and result.distortion_shift_px > 3, result
    out = CliRunner().invoke(app, ["hardware", "calibrate-tip", "--images", str(tmp_path)])
    assert out.exit_code == 0, out.output
    assert "keep the distortion line" in out.output and "    distortion = [" in out.output
    fitted = result.intrinsics
    fx, fy, cx, cy = fitted.fx_px, fitted.fy_px, fitted.cx_px, fitted.cy_px

    def frame(path: Path) -> np.ndarray:
        return cv2.cvtColor(
            cv2.resize(cv2.imread(str(path)), (320, 240), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB
        )

    # The view whose board reaches furthest from the centre, where the lens bends it most.
    path = max(paths, key=lambda p: float(np.abs(_board_corners(frame(p)) - [160, 120]).max()))
    config = TipCameraConfig(source=str(path), intrinsics_px=(fx, fy, cx, cy), distortion=result.distortion)
    camera = VideoTipCamera(config, WallClock())
    try:
        image, undistorted = camera.latest().image, camera.intrinsics
    finally:
        camera.close()
    assert image.shape == (240, 320, 3) and undistorted != fitted
    bent_px, straight_px = (
        _pinhole_fit_px(_board_corners(frame(path)), fitted),
        _pinhole_fit_px(_board_corners(image), undistorted),
    )
    assert straight_px < 0.3 and straight_px < bent_px / 4, (bent_px, straight_px)
    # The printed lines pasted into the file: a --tip-only snapshot (for calibrating again) is the lens's own picture.
    lines = [
        line.strip() for line in out.output.splitlines() if line.strip().startswith(("intrinsics_px", "distortion ="))
    ]
    robot_toml = tmp_path / "robot.toml"
    robot_toml.write_text(f'[tip_camera]\nsource = "{path}"\n' + "\n".join(lines) + "\n")
    assert load_hardware_config(robot_toml).tip_camera.distortion is not None
    shot = CliRunner().invoke(
        app, ["hardware", "snapshot", "--config", str(robot_toml), "--out", str(tmp_path / "shots"), "--tip-only"]
    )
    assert shot.exit_code == 0 and "as the lens gives it" in shot.output, shot.output
    written = cv2.cvtColor(cv2.imread(str(tmp_path / "shots" / "tip_000.png")), cv2.COLOR_BGR2RGB)
    assert np.array_equal(written, frame(path)) and not np.array_equal(written, image)
    with pytest.raises(ValueError, match="needs the intrinsics_px"):
        TipCameraConfig(distortion=result.distortion)
    with pytest.raises(ValueError, match="4 or 5 numbers"):
        TipCameraConfig(intrinsics_px=(fx, fy, cx, cy), distortion=(0.1, 0.2))

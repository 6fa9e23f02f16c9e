"""``detect2grasp hardware ...``: bring the real robot up, one device at a time."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

app = typer.Typer(help="The real robot's devices.", no_args_is_help=True)


def _arm(config_path: Path) -> list[str]:
    from robot.hardware.backend import load_hardware_config
    from robot.hardware.lite6 import connect_xarm, sdk_code
    from robot.kinematics import ArmKinematics

    config = load_hardware_config(config_path).arm
    api = connect_xarm(config.ip)  # reads only: no motion_enable, no mode or state change
    try:
        answer = api.get_joint_states(is_radian=True)
        if sdk_code(answer) != 0:
            return [f"joints not reported (SDK code {sdk_code(answer)})"]
        q = np.asarray(answer[1][0][:6], float)
        kin = ArmKinematics.default()
        outside = [f"joint{i + 1}" for i, v in enumerate(q) if not kin.lower[i] <= v <= kin.upper[i]]
        lines = [
            f"connected at {config.ip}; joints (deg) {np.round(np.degrees(q), 1).tolist()}",
            f"controller error {api.error_code}, warning {api.warn_code}",
        ]
        if outside:
            lines.append(f"outside the URDF's limits: {', '.join(outside)} (the planner will not start from here)")
        if api.error_code:
            raise RuntimeError("; ".join([*lines, "clear the controller's error in UFactory Studio"]))
        return lines
    finally:
        api.disconnect()


def _base_camera(config_path: Path) -> list[str]:
    from robot.hardware.backend import base_camera_pose, load_hardware_config
    from robot.hardware.cameras import RealSenseCamera
    from robot.hardware.clock import WallClock
    from robot.hardware.pan_tilt import FixedPanTilt
    from robot.model import RobotModel

    config = load_hardware_config(config_path)
    pan_tilt = FixedPanTilt(config.pan_tilt.pan_rad, config.pan_tilt.tilt_rad)
    pose = base_camera_pose(RobotModel.from_urdf(), pan_tilt, np.asarray(config.T_camera_correction, float))
    camera = RealSenseCamera(config.base_camera, pose, WallClock())
    try:
        frame = camera.capture()
        valid = frame.depth_m > 0
        K = frame.intrinsics
        lines = [f"{K.width_px}x{K.height_px}, fx {K.fx_px:.1f} px; depth on {valid.mean():.0%} of the pixels"]
        if valid.any():
            lines.append(f"median depth {float(np.median(frame.depth_m[valid])):.3f} m")
        return lines
    finally:
        camera.close()


def _tip_camera(config_path: Path) -> list[str]:
    from robot.hardware.backend import load_hardware_config
    from robot.hardware.cameras import VideoTipCamera
    from robot.hardware.clock import WallClock

    config = load_hardware_config(config_path).tip_camera
    camera = VideoTipCamera(config, WallClock())
    try:
        first = camera.latest()
        time.sleep(1.0)
        last = camera.latest()
        rate = (last.index - first.index) / max(last.time_s - first.time_s, 1e-6) if last.index > first.index else 0.0
        h, w = last.image.shape[:2]
        return [f"source {config.source!r}: {w}x{h}, {rate:.1f} frames/s over a second (expected {config.rate_hz:g})"]
    finally:
        camera.close()


@app.command()
def check(
    config: Annotated[Path, typer.Option("--config", help="The hardware TOML file (robot/hardware/backend.py).")],
) -> None:
    """Open each device named in CONFIG and report what it says, moving nothing: the arm's joints and faults, one
    base-camera frame (size, depth coverage), a second of tip-camera frames (rate). Exits 1 if any device fails."""
    from robot.hardware.backend import load_hardware_config

    try:
        load_hardware_config(config)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--config") from None
    failed = 0
    for name, probe in (("arm", _arm), ("base camera", _base_camera), ("tip camera", _tip_camera)):
        try:
            lines = probe(config)
        except Exception as exc:  # each device is reported, whatever its SDK raises, and the others still checked
            failed += 1
            typer.echo(f"{name}: FAILED: {exc}")
            continue
        typer.echo(f"{name}: ok")
        for line in lines:
            typer.echo(f"    {line}")
    pan_tilt = load_hardware_config(config).pan_tilt
    typer.echo(f"pan-tilt: fixed at pan {pan_tilt.pan_rad:.2f}, tilt {pan_tilt.tilt_rad:.2f} rad (no driver moves it)")
    if failed:
        raise typer.Exit(1)

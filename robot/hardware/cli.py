"""``detect2grasp hardware ...``: bring the real robot up, one device at a time."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import numpy as np
import typer

if TYPE_CHECKING:
    from robot.hardware.backend import HardwareConfig

app = typer.Typer(help="The real robot's devices.", no_args_is_help=True)


def _load(path: Path) -> HardwareConfig:
    from robot.hardware.backend import load_hardware_config

    try:
        return load_hardware_config(path)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--config") from None


def _arm(hardware: HardwareConfig) -> list[str]:
    from robot.hardware.lite6 import connect_xarm, sdk_code
    from robot.kinematics import ArmKinematics

    config = hardware.arm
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


def _base_camera(hardware: HardwareConfig) -> list[str]:
    from robot.hardware.backend import fixed_pan_tilt, open_base_camera
    from robot.hardware.clock import WallClock

    camera = open_base_camera(hardware, fixed_pan_tilt(hardware), WallClock())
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


def _tip_camera(hardware: HardwareConfig) -> list[str]:
    from robot.hardware.cameras import VideoTipCamera
    from robot.hardware.clock import WallClock

    config = hardware.tip_camera
    camera = VideoTipCamera(config, WallClock())
    try:
        first = camera.latest()
        time.sleep(1.0)
        last = camera.latest()
        rate = (last.index - first.index) / max(last.time_s - first.time_s, 1e-6) if last.index > first.index else 0.0
        h, w = last.image.shape[:2]
        K = camera.intrinsics
        lens = "as the lens gives them" if config.distortion is None else "undistorted with the file's distortion"
        return [
            f"source {config.source!r}: {w}x{h}, {rate:.1f} frames/s over a second (expected {config.rate_hz:g})",
            f"frames {lens}; intrinsics fx {K.fx_px:.1f}, fy {K.fy_px:.1f}, cx {K.cx_px:.1f}, cy {K.cy_px:.1f} px"
            + ("" if config.intrinsics_px is not None else f" (from hfov_deg {config.hfov_deg:g}: not calibrated)"),
        ]
    finally:
        camera.close()


@app.command()
def check(
    config: Annotated[Path, typer.Option("--config", help="The hardware TOML file (robot/hardware/backend.py).")],
) -> None:
    """Open each device named in CONFIG and report what it says, moving nothing: the arm's joints and faults, one
    base-camera frame (size, depth coverage), a second of tip-camera frames (rate). Exits 1 if any device fails."""
    hardware = _load(config)
    failed = 0
    for name, probe in (("arm", _arm), ("base camera", _base_camera), ("tip camera", _tip_camera)):
        try:
            lines = probe(hardware)
        except Exception as exc:  # each device is reported, whatever its SDK raises, and the others still checked
            failed += 1
            typer.echo(f"{name}: FAILED: {exc}")
            continue
        typer.echo(f"{name}: ok")
        for line in lines:
            typer.echo(f"    {line}")
    pan_tilt = hardware.pan_tilt
    typer.echo(f"pan-tilt: fixed at pan {pan_tilt.pan_rad:.2f}, tilt {pan_tilt.tilt_rad:.2f} rad (no driver moves it)")
    if failed:
        raise typer.Exit(1)


@app.command("calibrate-tip")
def calibrate_tip(
    images: Annotated[Path, typer.Option(help="A folder of tip-camera photos of a printed chessboard (jpg or png).")],
    board: Annotated[str, typer.Option(help="The board's inner corners, across x down.")] = "9x6",
    square_mm: Annotated[float, typer.Option(help="The side of one square, in millimetres.")] = 25.0,
    width: Annotated[int, typer.Option(help="The width the robot uses the frames at.")] = 320,
    height: Annotated[int, typer.Option(help="The height the robot uses the frames at.")] = 240,
) -> None:
    """Fit the tip camera's intrinsics and lens distortion from chessboard photos (15-30, the board tilted and
    moved about the view, into the corners too), and print the lines for \\[tip_camera] in the hardware file: with
    them each frame is undistorted before the pipeline sees it."""
    from tqdm import tqdm

    from robot.hardware.calibrate import calibrate_tip_camera

    if not images.is_dir():
        raise typer.BadParameter(f"no folder {images}", param_hint="--images")
    paths = sorted(p for p in images.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    if not paths:
        raise typer.BadParameter(f"no .jpg or .png images in {images}", param_hint="--images")
    try:
        cols, rows = (int(v) for v in board.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"--board is COLSxROWS of inner corners, such as 9x6; got {board!r}") from None
    with tqdm(total=len(paths), desc="finding the board", unit="image") as bar:
        result = calibrate_tip_camera(paths, (cols, rows), square_mm / 1000.0, (width, height), bar.update)
    K = result.intrinsics
    typer.echo(
        f"board found in {len(result.used)} of {len(paths)} images; RMS reprojection error {result.rms_px:.2f} px"
    )
    typer.echo(f"fx {K.fx_px:.1f}, fy {K.fy_px:.1f}, cx {K.cx_px:.1f}, cy {K.cy_px:.1f} px at {width}x{height}")
    k = ", ".join(f"{v:.3f}" for v in result.distortion)
    typer.echo(
        f"distortion (k1, k2, p1, p2, k3): {k}; it moves the board's corners seen by up to "
        f"{result.distortion_shift_px:.1f} px"
    )
    if result.distortion_shift_px > 3:
        typer.echo(
            "  the pipeline models the tip camera as a pinhole: keep the distortion line below, so that each frame is "
            "undistorted (a lens this wide bends boxes near the edges)"
        )
    typer.echo("For [tip_camera] in the hardware file:")
    typer.echo(f"    {result.toml_line()}")
    typer.echo(f"    {result.distortion_line()}")


def _next_index(out: Path, stem: str) -> int:
    taken = [int(p.stem.rsplit("_", 1)[1]) for p in out.glob(f"{stem}_*.png") if p.stem.rsplit("_", 1)[1].isdigit()]
    return max(taken, default=-1) + 1


@app.command()
def snapshot(
    config: Annotated[Path, typer.Option("--config", help="The hardware TOML file (robot/hardware/backend.py).")],
    out: Annotated[Path, typer.Option(help="Folder to write into (made if missing).")],
    tip_only: Annotated[
        bool,
        typer.Option(
            help="Only the tip camera, as the lens gives it (chessboard photos for calibrate-tip: not undistorted, "
            "even with [tip_camera] distortion)."
        ),
    ] = False,
) -> None:
    """Write what the cameras see now, moving nothing: tip_NNN.png, and unless --tip-only base_rgb_NNN.png and
    base_depth_NNN.png (16-bit, millimetres). NNN counts up from the files already there, so that repeated runs
    collect a series (to calibrate the tip camera, or to run `detector predict` on real frames). The tip frame is
    the pipeline's (undistorted, when the file gives the lens's distortion), but with --tip-only the lens's own."""
    import cv2

    from perception.camera import depth_millimetres
    from robot.hardware.backend import fixed_pan_tilt, open_base_camera
    from robot.hardware.cameras import VideoTipCamera
    from robot.hardware.clock import WallClock

    hardware = _load(config)
    out.mkdir(parents=True, exist_ok=True)
    tip_config = hardware.tip_camera
    lens = tip_only and tip_config.distortion is not None
    if lens:  # a calibration must see the lens's own picture, not one already undistorted
        tip_config = dataclasses.replace(tip_config, distortion=None)
    tip = VideoTipCamera(tip_config, WallClock())
    try:
        path = out / f"tip_{_next_index(out, 'tip'):03d}.png"
        cv2.imwrite(str(path), cv2.cvtColor(tip.latest().image, cv2.COLOR_RGB2BGR))
        typer.echo(f"tip camera -> {path}" + (" (as the lens gives it, not undistorted)" if lens else ""))
    finally:
        tip.close()
    if tip_only:
        return
    camera = open_base_camera(hardware, fixed_pan_tilt(hardware), WallClock())
    try:
        frame = camera.capture()
    finally:
        camera.close()
    n = _next_index(out, "base_rgb")
    cv2.imwrite(str(out / f"base_rgb_{n:03d}.png"), cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(out / f"base_depth_{n:03d}.png"), depth_millimetres(frame.depth_m))
    typer.echo(f"base camera -> {out / f'base_rgb_{n:03d}.png'}, {out / f'base_depth_{n:03d}.png'}")

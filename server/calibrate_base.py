"""``detect2grasp calibrate base-camera``: the base camera's pose from a ball between the fingers, on any backend.

It lives on the top floor because it builds a backend by name, as ``serve`` does (``server.session.BACKENDS``);
the method is ``robot.base_calibration``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
import typer

if TYPE_CHECKING:
    from perception.detection import Detector
    from robot.base_calibration import BaseCalibrationConfig, BaseCameraCalibration, PoseReport
    from robot.interfaces import RobotBackend

GRIP_S = 1.0
"""On the real robot: how long the fingers get to close on the ball before the arm moves."""


def instructions(real_robot: bool, poses: int) -> str:
    """What the operator is told before the arm moves (the command's question, the console's dialog)."""
    if real_robot:
        return (
            "Put a red ball of about 25 mm (or a ripe cherry tomato) between the open fingers; they close on it. "
            f"The arm then moves it through up to {poses} poses in front of the base camera, checked only against "
            "the robot itself, and comes back to where it started, where the fingers open. Is the space in front "
            "clear?"
        )
    return (
        "The simulator puts a red ball between the fingers. The arm moves it through up to "
        f"{poses} poses in front of the base camera and comes back to where it started."
    )


def calibrate_on(
    robot: RobotBackend,
    simulator: Any,
    detector: Detector,
    config: BaseCalibrationConfig,
    on_pose: Callable[[PoseReport], None] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
) -> tuple[BaseCameraCalibration, list[PoseReport]]:
    """The calibration on any backend (the command's and the console's). A simulator puts the ball between the
    fingers itself (``sim.calibration.calibrate_with_ball``). On the real robot the fingers close on the ball the
    operator put there, and open again once the arm is back where it started (over the bin, where a harvest lets
    go of its berries), also when too few views end it; a stop or a fault leaves them closed where the arm halted."""
    from robot.base_calibration import calibrate_base_camera
    from sim.calibration import calibrate_with_ball

    if simulator is not None:
        return calibrate_with_ball(robot, simulator, detector, config, on_pose, should_stop)
    q_start = robot.arm.joint_state().positions_rad.copy()
    robot.arm.close_gripper()
    robot.clock.sleep(GRIP_S)
    try:
        return calibrate_base_camera(robot, detector, config, on_pose, should_stop)
    finally:
        if np.allclose(robot.arm.joint_state().positions_rad, q_start, atol=0.01):
            robot.arm.open_gripper()


def base_camera(
    backend: Annotated[
        str, typer.Option(help="sim (pybullet in a process of its own), sim-inprocess, or hardware.")
    ] = "sim",
    scenario: Annotated[str, typer.Option("--scene", help="With a simulator: the scene.")] = "base",
    seed: Annotated[
        int, typer.Option(help="With a simulator: the world's seed (its calibration error comes with it).")
    ] = 1,
    hardware_config: Annotated[
        Path | None, typer.Option(help="With --backend hardware: the TOML file of the robot's devices.")
    ] = None,
    weights: Annotated[
        Path | None, typer.Option(help="BerryNet weights that find the ball (default: the shipped ones).")
    ] = None,
    out: Annotated[Path, typer.Option(help="Where to write the calibration (JSON).")] = Path("data/base_camera.json"),
    yes: Annotated[bool, typer.Option("--yes", help="On the real robot: do not ask before the arm moves.")] = False,
) -> None:
    """Calibrate the base camera's pose with a red ball (about 25 mm, or a ripe cherry tomato) between the fingers.
    The arm holds it at up to 30 poses across the scan's six views, 26-32 cm in front of the camera; the detector and
    the localiser find it, and a least-squares fit corrects the pan encoder's zero and the camera's mount. Clear the
    space in front first: the paths are checked against the robot itself only. The simulator holds the ball itself
    and reports, from its truth, how far the camera's pose was off before and after. Then: `detect2grasp serve
    --base-calibration OUT`."""
    from tqdm import tqdm

    from perception.learned import DEFAULT_WEIGHTS, LearnedDetector
    from robot.base_calibration import BaseCalibrationConfig, skipped_reasons
    from server.session import BACKENDS
    from server.settings import Settings
    from sim.calibration import JUDGE_RANGE_M, pose_error
    from sim.config import SCENES

    if backend not in BACKENDS:
        raise typer.BadParameter(f"unknown backend {backend!r}; available: {', '.join(sorted(BACKENDS))}")
    if backend == "hardware" and hardware_config is None:
        raise typer.BadParameter("the hardware backend needs its devices' file", param_hint="--hardware-config")
    if backend != "hardware" and scenario not in SCENES:
        raise typer.BadParameter(f"unknown scene {scenario!r}; choose one of: {', '.join(SCENES)}")
    if weights is not None and not weights.is_file():
        raise typer.BadParameter(f"no weights file at {weights}", param_hint="--weights")
    detector = LearnedDetector(weights or DEFAULT_WEIGHTS)
    settings = Settings(
        backend=backend, scene=scenario, seed=seed, realtime=False, hardware_config=hardware_config
    )  # fmt: skip
    config = BaseCalibrationConfig()
    total = config.poses
    if backend == "hardware" and not yes:
        typer.confirm(instructions(True, total), abort=True)
    robot, simulator = BACKENDS[backend](settings)
    sim: Any = simulator
    try:
        with tqdm(total=total, unit="pose", desc="ball poses") as bar:
            seen = 0

            def advance(report: PoseReport) -> None:
                nonlocal seen
                seen += report.observation is not None
                bar.set_postfix(seen=seen)
                bar.update(1)

            calibration, reports = calibrate_on(robot, sim, detector, config, advance)
        calibration.save(out)
        d = calibration.as_dict()
        typer.echo(
            f"ball seen at {len([r for r in reports if r.observation])} of {len(reports)} poses, "
            f"{calibration.n_used} used in the fit"
        )
        for why, n in skipped_reasons(reports).items():
            typer.echo(f"    skipped {n}: {why}")
        assert calibration.rms_before_m is not None and calibration.rms_m is not None
        typer.echo(
            f"ball residual RMS {calibration.rms_before_m * 1000:.1f} mm uncorrected, "
            f"{calibration.rms_m * 1000:.1f} mm calibrated; pan zero {np.degrees(calibration.pan_offset_rad):+.2f} "
            f"deg, camera mount {np.degrees(d['camera_rotation_rad']):.2f} deg and "
            f"{d['camera_translation_m'] * 1000:.1f} mm"
        )
        if sim is not None:
            before, after = pose_error(robot, sim.T_base_camera_true, calibration)
            typer.echo(
                f"in the simulator, points {JUDGE_RANGE_M * 100:.0f} cm in front of the camera over the scan's views "
                f"were off by {before * 1000:.1f} mm on average before, {after * 1000:.1f} mm after"
            )
        hint = ""
        if sim is not None:
            hint = f" --seed {seed}" + ("" if scenario == "base" else f" --scenario {scenario}")
        typer.echo(f"wrote {out}; use it: detect2grasp serve --backend {backend}{hint} --base-calibration {out}")
    finally:
        robot.close()
        if sim is not None:
            sim.close()

"""``detect2grasp calibrate base-camera``: the base camera's pose from a ball between the fingers, on any backend.

It lives on the top floor because it builds a backend by name, as ``serve`` does (``server.session.BACKENDS``);
the method is ``robot.base_calibration``.
"""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Callable
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
import typer

if TYPE_CHECKING:
    from perception.detection import Detector
    from robot.base_calibration import BaseCalibrationConfig, BaseCameraCalibration, PoseReport, Trail
    from robot.interfaces import RobotBackend
    from server.settings import Settings

SAVED_FILE = "base_camera.json"
"""Where the page's Calibrate camera writes in the console's data folder (and ``calibrate base-camera`` by default,
in ``data/``); a console starts with it when it was made for its robot (``choose_base_calibration``)."""


def previous_path(path: Path) -> Path:
    """Where ``save_keeping_previous`` keeps the file it replaced: ``base_camera.previous.json``."""
    return path.with_suffix(".previous.json")


def undone_path(path: Path) -> Path:
    """Where ``undo_save`` keeps the file it took back: ``base_camera.undone.json``."""
    return path.with_suffix(".undone.json")


def save_keeping_previous(calibration: BaseCameraCalibration, path: Path) -> bool:
    """Write ``path``; the file it replaces is kept as ``previous_path`` (one older than that is dropped). The new
    file is written in full before anything moves, so a folder that cannot take it (full, read-only) keeps what it
    had, and the ``OSError`` says why. Returns whether a file was replaced."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fresh = path.with_name(f".{path.name}.new")
    try:
        calibration.save(fresh)
    except OSError:
        with contextlib.suppress(OSError):  # a half-written file, if any
            fresh.unlink(missing_ok=True)
        raise
    replaced = path.exists()
    if replaced:
        path.replace(previous_path(path))
    fresh.replace(path)
    return replaced


def undo_save(path: Path, replaced: bool) -> Path:
    """Take back what ``save_keeping_previous`` did: its file is kept as ``undone_path`` (returned), and the one it
    replaced, if any, is put back. A file gone missing meanwhile is a ``FileNotFoundError`` before anything moves."""
    for needed in [path, previous_path(path)] if replaced else [path]:
        if not needed.is_file():
            raise FileNotFoundError(f"{needed} is gone")
    undone = undone_path(path)
    path.replace(undone)
    if replaced:
        previous_path(path).replace(path)
    return undone


GRIP_S = 1.0
"""On the real robot: how long the fingers get to close on the ball before the arm moves."""


def instructions(real_robot: bool, poses: int) -> str:
    """What the operator is told before the arm moves (the command's question, the console's dialog)."""
    if real_robot:
        return (
            "Put a red ball of about 25 mm (or a ripe cherry tomato) between the open fingers; they close on it. "
            "The base camera first looks at its views with the arm still. The arm then moves the ball through up to "
            f"{poses} poses in front of the camera, by paths clear of the robot and of the leaves and fruit the "
            "camera saw, and comes back to where it started, where the fingers open. What the camera cannot see, "
            "the arm cannot avoid: is the robot facing open space?"
        )
    return (
        "The simulator puts a red ball between the fingers and, unless the plants are kept, takes them away while "
        "the calibration runs, as if the robot faced open space, as a real one should; the row comes back as it "
        "was. The base camera first looks at its views with the arm still; the arm then moves the ball through up "
        f"to {poses} poses in front of it and comes back to where it started."
    )


def robot_identity(settings: Settings) -> dict[str, Any]:
    """Which robot a calibration made under ``settings`` belongs to. In the simulator, its world: the camera's
    errors are drawn from the seed, under the scene's settings. On the real robot, its devices' file by content,
    since the fit corrects the pose that file's configuration gives."""
    if settings.backend != "hardware":
        return {"robot": "simulator", "scene": settings.scene, "seed": settings.seed}
    path = settings.hardware_config
    digest = None
    if path is not None and Path(path).is_file():
        digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    return {"robot": "hardware", "hardware_config": str(path), "hardware_config_sha256": digest}


def stamped(calibration: BaseCameraCalibration, made_for: dict[str, Any]) -> BaseCameraCalibration:
    """The calibration with the robot it was made on (``robot_identity``, taken when the robot was opened: a devices'
    file edited since does not change what it was made with) and the time, as it is saved."""
    made_at = datetime.now(UTC).isoformat(timespec="seconds")
    return replace(calibration, made_for=made_for, made_at=made_at)


def not_made_for(made_for: dict[str, Any] | None, here: dict[str, Any]) -> str | None:
    """Why a calibration made for ``made_for`` does not belong to the robot ``here`` (``robot_identity``); None
    when it does."""
    if made_for is None:
        return "it does not say which robot it was made on (a file from before 2026-12-24, or written by hand)"
    if made_for.get("robot") != here["robot"]:
        names = {"simulator": "the simulated robot", "hardware": "the real robot"}
        other = names.get(str(made_for.get("robot")), repr(made_for.get("robot")))
        return f"it was made on {other} and this console drives {names[here['robot']]}"
    if here["robot"] == "simulator":
        theirs, ours = (made_for.get("scene"), made_for.get("seed")), (here["scene"], here["seed"])
        if theirs != ours:
            return (
                f"it was made in the simulated world of scene {theirs[0]}, seed {theirs[1]}, and this console's "
                f"world is scene {ours[0]}, seed {ours[1]}"
            )
        return None
    if made_for.get("hardware_config_sha256") != here["hardware_config_sha256"]:
        return (
            f"it was made with the devices' file {made_for.get('hardware_config')} as it was then, and "
            f"{here['hardware_config']} is not that file now"
        )
    return None


def choose_base_calibration(settings: Settings, use_saved: bool = True) -> tuple[Path | None, str | None]:
    """The base camera's calibration a console starts with, and what to tell the operator about it.

    ``settings.base_calibration``, when given, is applied (the note warns when it was made on another robot); a
    file that cannot be read is a ``ValueError``. Otherwise ``DATA_DIR/base_camera.json``, which the page's
    Calibrate camera writes, is applied when it was made on this robot and ``use_saved`` holds, so a calibration
    outlives a restart; one made on another robot, or unreadable, is left alone and the note says why."""
    from robot.base_calibration import BaseCameraCalibration

    here = robot_identity(settings)
    if settings.base_calibration is not None:
        calibration = BaseCameraCalibration.load(settings.base_calibration)
        why = not_made_for(calibration.made_for, here)
        made = f", made {calibration.made_at}" if calibration.made_at else ""
        if why is None:
            return settings.base_calibration, f"applying {settings.base_calibration}{made}"
        return settings.base_calibration, f"applying {settings.base_calibration}{made}, although {why}"
    path = settings.data_dir / SAVED_FILE
    if not path.is_file():
        return None, None
    if not use_saved:
        return None, f"not applying the saved {path} (--no-saved-calibration)"
    try:
        calibration = BaseCameraCalibration.load(path)
    except ValueError as exc:
        return None, f"not applying the saved {exc}"
    why = not_made_for(calibration.made_for, here)
    if why is not None:
        return None, f"not applying the saved {path}: {why} (--base-calibration {path} applies it anyway)"
    residual = "no residual recorded" if calibration.rms_m is None else f"residual {calibration.rms_m * 1000:.1f} mm"
    return path, (
        f"applying the saved {path}, made {calibration.made_at} on this robot "
        f"({residual}; --no-saved-calibration starts without it)"
    )


def calibrate_on(
    robot: RobotBackend,
    simulator: Any,
    detector: Detector,
    config: BaseCalibrationConfig,
    on_pose: Callable[[PoseReport], None] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    open_space: bool = True,
    trail: Trail | None = None,
    on_look: Callable[[int], None] | None = None,
) -> tuple[BaseCameraCalibration, list[PoseReport]]:
    """The calibration on any backend (the command's and the console's). A simulator puts the ball between the
    fingers itself (``sim.calibration.calibrate_with_ball``) and, with ``open_space``, takes the plants away while
    it runs. On the real robot the fingers close on the ball the operator put there, and open again once the arm is
    back where it started (over the bin, where a harvest lets go of its berries), also when too few views end it; a
    stop or a fault leaves them closed where the arm halted. ``trail`` keeps the way the arm went (``Trail``);
    ``on_pose`` and ``on_look`` follow the progress (``robot.base_calibration.collect_observations``)."""
    from robot.base_calibration import calibrate_base_camera
    from sim.calibration import calibrate_with_ball

    if simulator is not None:
        return calibrate_with_ball(
            robot, simulator, detector, config, on_pose, should_stop, open_space, trail, on_look
        )  # fmt: skip
    q_start = robot.arm.joint_state().positions_rad.copy()
    robot.arm.close_gripper()
    robot.clock.sleep(GRIP_S)
    try:
        return calibrate_base_camera(robot, detector, config, on_pose, should_stop, trail, on_look)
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
    out: Annotated[
        Path,
        typer.Option(help="Where to write the calibration (JSON); a file it replaces is kept as NAME.previous.json."),
    ] = Path("data/base_camera.json"),
    yes: Annotated[bool, typer.Option("--yes", help="On the real robot: do not ask before the arm moves.")] = False,
    keep_plants: Annotated[
        bool,
        typer.Option(
            "--keep-plants",
            help="With a simulator: calibrate in front of the row as it stands. Without it the simulator takes the "
            "plants away while the calibration runs, as if the robot faced open space, as the real one should.",
        ),
    ] = False,
) -> None:
    """Calibrate the base camera's pose with a red ball (about 25 mm, or a ripe cherry tomato) between the fingers.
    The camera first looks at the scan's six views with the arm still; the arm then holds the ball at up to 30 poses
    across them, 20-32 cm in front of the camera, by paths clear of the robot itself and of every surface the camera
    saw (a pose that would run into leaves or fruit is moved nearer or aside, or skipped), and comes back the way it
    came. The detector and the localiser find the ball, and a least-squares fit corrects the pan encoder's zero and
    the camera's mount. What the camera cannot see the check cannot keep the arm from: face open space. The simulator
    holds the ball itself, takes the plants away while it runs (--keep-plants: not), and reports, from its truth, how
    far the camera's pose was off before and after. A console on the same robot whose data folder holds OUT as
    base_camera.json starts with it (the default: data/); otherwise `detect2grasp serve --base-calibration OUT`."""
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
    made_for = robot_identity(settings)
    robot, simulator = BACKENDS[backend](settings)
    sim: Any = simulator
    try:
        views = config.looks
        with (
            tqdm(total=views, unit="view", desc="views, arm still") as looks,
            tqdm(total=total, unit="pose", desc="ball poses") as bar,
        ):
            seen = 0

            def looked(n: int) -> None:
                looks.update(n - looks.n)
                if n == views:  # done: its time stays the look's own
                    looks.close()

            def advance(report: PoseReport) -> None:
                nonlocal seen
                seen += report.observation is not None
                bar.set_postfix(seen=seen)
                bar.update(1)

            calibration, reports = calibrate_on(
                robot, sim, detector, config, advance, open_space=not keep_plants, on_look=looked
            )  # fmt: skip
        calibration = stamped(calibration, made_for)
        replaced = save_keeping_previous(calibration, out)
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
        hint = f" --hardware-config {hardware_config}" if sim is None else f" --seed {seed}"
        if sim is not None and scenario != "base":
            hint += f" --scenario {scenario}"
        if replaced:
            typer.echo(f"the file it replaced is kept as {previous_path(out)}")
        if out.name == SAVED_FILE:  # where a console keeps its own: it starts with it on this robot
            folder = "" if out.parent == Path("data") else f" --data-dir {out.parent}"
            typer.echo(f"wrote {out}; detect2grasp serve --backend {backend}{hint}{folder} starts with it")
        else:
            typer.echo(f"wrote {out}; use it: detect2grasp serve --backend {backend}{hint} --base-calibration {out}")
    finally:
        robot.close()
        if sim is not None:
            sim.close()

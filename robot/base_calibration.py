"""The base camera's pose from a ball between the fingers: a hand-eye calibration with the robot's own detector.

The pose the robot computes for the base camera (the URDF at the pan-tilt's reported angles, and the configured
mount) is off by a few millimetres and a fraction of a degree: the pan encoder's zero, and the camera's seat on its
bracket. Both put a berry's estimate off by about a centimetre at 40 cm, which is what the tip camera's search then
has to make up.

The fix needs nothing but a red ball (or a ripe cherry tomato) between the closed fingers. The arm holds it at poses
spread over the views the scan uses; at each the base camera sees it, the pipeline's detector boxes it and the
pipeline's localiser puts its centre in the camera frame, while the arm's kinematics put it near ``grasp_center`` in
the base frame (how far along the fingers is fitted too: a hand puts it there only roughly). The calibration is the
two rigid corrections that bring the one onto the other::

    T_base_camera = T_base_correction @ T_base_camera_believed @ T_camera_correction

``T_base_correction`` turns about the pan axis (the pan encoder's offset, ``pan_offset_rad``); ``T_camera_correction``
is a full rigid transform in the camera frame (the mount, and the tilt encoder's offset, which turns about an axis
fixed to the camera and so cannot be told apart from it). The pan offset is only seen from more than one tilt: the
views span two.

The arm works in front of the base camera, where a row's leaves and fruit may be. Before it moves, the camera looks
at every view (``look_around``); each pose and path then keeps the arm and the ball clear of the surfaces seen, and
goes elsewhere or is skipped when it cannot. What the camera does not see stays unchecked: face open space.

Geometry and fitting are pure functions; ``collect_observations`` drives a ``RobotBackend``. ``CalibrationFailed``
(robot/errors.py) says why too few views were usable.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from perception.camera import Intrinsics, deproject, project
from perception.detection import Detector
from perception.localize import LocalizationConfig, localize
from robot.clearance import ObstacleCloud, SurfaceIndex, capsule_hits
from robot.collision import BASE_LINKS, Capsule, CollisionModel, joint_path, segment_distances
from robot.errors import CalibrationFailed, CalibrationStopped
from robot.interfaces import RGBDCamera, RGBDFrame, RobotBackend
from robot.kinematics import GRASP_FRAME, ArmKinematics, IKOptions
from robot.model import RobotModel
from robot.scan import ScanConfig
from robot.transforms import FloatArray, axis_angle_to_matrix, invert, is_rigid, make_transform, rotation_log

PAN_JOINT = "camera_pan"
FIXED_LINKS = (*BASE_LINKS, "link_base")
"""The robot's links that stay where they are while the arm moves."""
BALL_RADIUS_M = 0.0125
"""The calibration ball's radius: about a cherry tomato's."""
IK = IKOptions(restarts=4, diagnose=False)
IK_FROM_HERE = IKOptions(restarts=0, max_iterations=100, diagnose=False)


@dataclass(frozen=True)
class BaseCameraCalibration:
    """What ``fit_base_camera`` found; ``apply`` turns a believed camera pose into the calibrated one."""

    T_base_correction: FloatArray = field(default_factory=lambda: np.eye(4))
    T_camera_correction: FloatArray = field(default_factory=lambda: np.eye(4))
    pan_offset_rad: float = 0.0
    ball_offset_m: FloatArray = field(default_factory=lambda: np.zeros(3))
    """Where the ball's centre sat in the ``grasp_center`` frame: along the fingers (z) it is fitted, since a hand
    puts the ball there only roughly; across them the closed fingers centre it. Not part of the correction; a large
    one says the ball was not between the fingers' middles."""
    rms_m: float | None = None
    """Root mean square of the ball's residuals after the fit, over the observations it used."""
    rms_before_m: float | None = None
    """The same residuals with no correction, over the same observations."""
    n_used: int = 0
    made_for: dict | None = None
    """Which robot it was made on (``server.calibrate_base.robot_identity``: the simulator's scene and seed, or the
    real robot's devices' file), so a console can tell whether a saved one is its own. None: not recorded."""
    made_at: str | None = None
    """When it was made (ISO 8601, UTC)."""

    def apply(self, T_base_camera_believed: FloatArray) -> FloatArray:
        return self.T_base_correction @ np.asarray(T_base_camera_believed, float) @ self.T_camera_correction

    def as_dict(self) -> dict:
        return {
            "T_base_correction": np.round(self.T_base_correction, 9).tolist(),
            "T_camera_correction": np.round(self.T_camera_correction, 9).tolist(),
            "pan_offset_rad": self.pan_offset_rad,
            "ball_offset_m": np.round(self.ball_offset_m, 6).tolist(),
            "camera_rotation_rad": float(np.linalg.norm(rotation_log(self.T_camera_correction[:3, :3]))),
            "camera_translation_m": float(np.linalg.norm(self.T_camera_correction[:3, 3])),
            "rms_m": self.rms_m,
            "rms_before_m": self.rms_before_m,
            "n_used": self.n_used,
            "made_for": self.made_for,
            "made_at": self.made_at,
        }

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.as_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: Path) -> BaseCameraCalibration:
        """Read a file ``save`` wrote; a missing file or a bad matrix is a ``ValueError`` that names the file."""
        try:
            raw = json.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ValueError(f"{path}: no such file (make one with `detect2grasp calibrate base-camera`)") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not JSON ({exc})") from None
        matrices = {}
        for key in ("T_base_correction", "T_camera_correction"):
            T = np.asarray(raw.get(key, np.eye(4)), float)
            if not is_rigid(T):
                raise ValueError(f"{path}: {key} must be a 4x4 rigid transform")
            matrices[key] = T
        return cls(
            matrices["T_base_correction"],
            matrices["T_camera_correction"],
            float(raw.get("pan_offset_rad", 0.0)),
            np.asarray(raw.get("ball_offset_m", np.zeros(3)), float).reshape(3),
            raw.get("rms_m"),
            raw.get("rms_before_m"),
            int(raw.get("n_used", 0)),
            made_for if isinstance(made_for := raw.get("made_for"), dict) else None,
            raw.get("made_at"),
        )


@dataclass
class CalibratedBaseCamera:
    """A base camera whose frames carry the calibrated pose (for any backend's ``RGBDCamera``)."""

    camera: RGBDCamera
    calibration: BaseCameraCalibration

    @property
    def intrinsics(self) -> Intrinsics:
        return self.camera.intrinsics

    def capture(self) -> RGBDFrame:
        frame = self.camera.capture()
        return replace(frame, T_base_camera=self.calibration.apply(frame.T_base_camera))

    def close(self) -> None:
        close = getattr(self.camera, "close", None)
        if callable(close):
            close()


def calibrated_backend(backend: RobotBackend, calibration: BaseCameraCalibration) -> RobotBackend:
    return replace(backend, base_camera=CalibratedBaseCamera(backend.base_camera, calibration))


# ---------------------------------------------------------------------------------------------------- the fit
@dataclass(frozen=True)
class BallObservation:
    """One view of the ball: where the camera put it, and the pose of the ``grasp_center`` that holds it."""

    T_base_camera_believed: FloatArray
    p_camera_ball_m: FloatArray
    T_base_grasp: FloatArray
    label: str = ""


def pan_axis(model: RobotModel) -> tuple[FloatArray, FloatArray]:
    """The pan joint's axis in the base frame: a point on it and its direction."""
    joint = model.joints[PAN_JOINT]
    T = model.forward({PAN_JOINT: 0.0}, joint.child)
    return T[:3, 3].copy(), T[:3, :3] @ np.asarray(joint.axis, float)


def pan_rotation(model: RobotModel, angle_rad: float) -> FloatArray:
    """A turn of ``angle_rad`` about the pan axis, as a transform of the base frame."""
    point, axis = pan_axis(model)
    R = axis_angle_to_matrix(axis, angle_rad)
    return make_transform(R, point - R @ point)


def _calibration_from(params: FloatArray, model: RobotModel) -> BaseCameraCalibration:
    rotvec, t, dp, along = params[:3], params[3:6], float(params[6]), float(params[7])
    angle = float(np.linalg.norm(rotvec))
    R = np.eye(3) if angle < 1e-12 else axis_angle_to_matrix(rotvec / angle, angle)
    return BaseCameraCalibration(pan_rotation(model, dp), make_transform(R, t), dp, np.array([0.0, 0.0, along]))


def ball_residuals(observations: Sequence[BallObservation], calibration: BaseCameraCalibration) -> FloatArray:
    """(N, 3): where the calibrated camera puts each ball, less where the arm holds it (at the ball's offset)."""
    ball = np.append(calibration.ball_offset_m, 1.0)
    seen = [calibration.apply(o.T_base_camera_believed) @ np.append(o.p_camera_ball_m, 1.0) for o in observations]
    held = [o.T_base_grasp @ ball for o in observations]
    return np.array([(a - b)[:3] for a, b in zip(seen, held, strict=True)]).reshape(-1, 3)


def fit_base_camera(
    observations: Sequence[BallObservation],
    model: RobotModel | None = None,
    outlier_m: float = 0.008,
    min_observations: int = 6,
) -> tuple[BaseCameraCalibration, list[bool]]:
    """Least squares over the pan offset, the camera's rigid correction and the ball's offset along the fingers
    (robust loss, 3 mm scale); then the observations whose residual exceeds ``outlier_m`` and three times the median
    are dropped and the fit is run again. Returns the calibration and which observations it kept. The ball's offset
    is told from the camera's translation by the gripper's different orientations across the poses."""
    model = model or RobotModel.from_urdf()
    used = [True] * len(observations)
    if len(observations) < min_observations:
        raise CalibrationFailed(f"{len(observations)} views of the ball, need at least {min_observations}")
    params = np.zeros(8)
    for _ in range(2):
        kept = [o for o, u in zip(observations, used, strict=True) if u]
        if len(kept) < min_observations:
            raise CalibrationFailed(f"{len(kept)} consistent views of the ball, need at least {min_observations}")

        def residuals(x: FloatArray, obs: list[BallObservation] = kept) -> FloatArray:
            return ball_residuals(obs, _calibration_from(x, model)).ravel()

        params = least_squares(residuals, params, loss="soft_l1", f_scale=0.003, x_scale=0.01).x
        errors = np.linalg.norm(ball_residuals(observations, _calibration_from(params, model)), axis=1)
        limit = max(outlier_m, 3.0 * float(np.median(errors[np.array(used)])))
        new_used = [bool(e <= limit) for e in errors]
        if new_used == used:
            break
        used = new_used
    kept = [o for o, u in zip(observations, used, strict=True) if u]
    calibration = _calibration_from(params, model)
    after = np.linalg.norm(ball_residuals(kept, calibration), axis=1)
    before = np.linalg.norm(ball_residuals(kept, BaseCameraCalibration()), axis=1)
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    return replace(calibration, rms_m=rms(after), rms_before_m=rms(before), n_used=len(kept)), used


# ------------------------------------------------------------------------------------------- where to hold it
@dataclass(frozen=True)
class BaseCalibrationConfig:
    views_rad: tuple[tuple[float, float], ...] = ScanConfig.views_rad
    """(pan, tilt) of each view: the scan's, so the correction fits where the robot looks."""
    image_points: tuple[tuple[float, float, float], ...] = (
        (0.50, 0.50, 0.30), (0.30, 0.35, 0.26), (0.70, 0.35, 0.32), (0.30, 0.65, 0.32), (0.70, 0.65, 0.26),
    )  # fmt: skip
    """Where the ball goes in each view: image position (shares of the width and height) and range (m). Nearer
    than the stems (about 43 cm from the camera) and within the localiser's range, but among the leaves and fruit in
    front of a row: ``plant_margin_m`` keeps the arm off what the camera sees of them, and most poses there are
    refused (the README's "Base camera calibration"): calibrate facing open space."""
    rolls: int = 12
    """Turns of the gripper about the camera's line of sight tried for each point (the fingers stay across it)."""
    speed_scale: float = 0.3
    settle_s: float = 0.3
    move_timeout_s: float = 10.0
    gate_px: float = 60.0
    """The ball is the ripe detection nearest where it should appear, within this many pixels."""
    gate_m: float = 0.04
    """... and the localised centre must lie within this of where the arm holds it."""
    sight_clearance_m: float = 0.01
    """The line from the camera to the ball keeps this far from the arm's links."""
    plant_margin_m: float | None = 0.015
    """The arm, the ball and their paths keep this far from every surface the base camera sees in the views, looked
    at once with the arm still before it moves (None: no such check, for a space known to be clear). The surfaces
    are placed by the camera's pose before this calibration, which may be a centimetre or so off at 40 cm (what the
    calibration is for): part of the margin goes to that."""
    plant_points: int = 3
    """... a path runs into them when this many of those surface points lie within the margin (fewer are taken for
    depth noise and flying pixels)."""
    alternates: tuple[tuple[float, float, float], ...] = (
        (0.0, 0.0, -0.03), (0.0, 0.0, -0.06), (-0.12, 0.0, -0.03), (0.12, 0.0, -0.03), (0.0, -0.12, -0.03),
        (0.0, 0.12, -0.03), (-0.12, 0.0, -0.06), (0.12, 0.0, -0.06),
    )  # fmt: skip
    """Where else to hold the ball when no pose at a point will do: shifts of its image position (shares of the
    width and height) and of its range (m), tried in turn; none nearer than ``min_range_m``."""
    min_range_m: float = 0.2
    min_score: float = 0.3
    localization: LocalizationConfig = field(default_factory=LocalizationConfig)

    @property
    def poses(self) -> int:
        """How many ball positions a run tries: every image point in every view."""
        return len(self.views_rad) * len(self.image_points)

    @property
    def looks(self) -> int:
        """How many views the camera looks at with the arm still before it moves (``look_around``): every view,
        none without the plant check."""
        return len(self.views_rad) if self.plant_margin_m is not None else 0


@dataclass(frozen=True)
class PoseReport:
    """What became of one ball position (for the progress bar and the report)."""

    view: int
    point: int
    observation: BallObservation | None
    skipped: str = ""
    target_m: tuple[float, float, float] | None = None
    """Where the ball was to be held, in the base frame by the camera's pose before this calibration (after
    ``moved``, the alternate taken); where the arm held it, by its kinematics, when it got there. None when the
    point lies outside the image."""
    moved: bool = False
    """Whether the point was moved off the plants (``BaseCalibrationConfig.alternates``)."""

    @property
    def outcome(self) -> str:
        """In a word: "seen", "not seen" (held there, the ball not found or not where it should be), "plants"
        (refused: every way there ran into what the camera saw) or "unreachable" (no pose, or the robot itself in
        the way)."""
        if self.observation is not None:
            return "seen"
        if self.skipped == INTO_PLANTS:
            return "plants"
        return "unreachable" if self.skipped in (NO_SOLUTION, INTO_ROBOT, HIDES_BALL) else "not seen"


def _xyz(p: FloatArray) -> tuple[float, float, float]:
    """A point as ``PoseReport.target_m`` keeps it."""
    return float(p[0]), float(p[1]), float(p[2])


def ball_orientations(ray: FloatArray, n: int) -> list[FloatArray]:
    """Rotations of ``grasp_center`` with the fingers' closing axis (x) and the approach (z) across the camera's
    line of sight, the palm's normal (y) along it or against it: the ball shows between the fingers."""
    y = ray / np.linalg.norm(ray)
    helper = np.array([0.0, 0.0, 1.0]) if abs(y[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(y, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(y, e1)
    out = []
    for sign in (1.0, -1.0):
        for k in range(n):
            a = 2 * math.pi * k / n
            z = math.cos(a) * e1 + math.sin(a) * e2
            yy = sign * y
            x = np.cross(yy, z)
            out.append(np.column_stack([x, yy, z]))
    return out


def _sight_clear(
    collisions: CollisionModel, q: FloatArray, q_other: dict[str, float], p_camera: FloatArray, p_ball: FloatArray,
    ball_radius_m: float, clearance_m: float,
) -> bool:  # fmt: skip
    """The segment from the camera to the ball's near side misses every link of the arm (fingers included)."""
    d = p_ball - p_camera
    end = p_ball - d / np.linalg.norm(d) * (ball_radius_m + 0.002)
    for capsule, a, b in collisions.capsule_ends_many(q[None], q_other):
        if capsule.link in ("link_base", "link1"):
            continue
        gap = float(segment_distances(p_camera[None], end[None], a, b)[0]) - capsule.radius_m
        if gap < clearance_m:
            return False
    return True


def head_joints(backend: RobotBackend) -> dict[str, float]:
    """The pan-tilt unit's joints at the angles it reports, for the collision checks of the arm beside it."""
    pan, tilt = backend.pan_tilt.angles()
    return {PAN_JOINT: pan, "camera_tilt": tilt}


def _check_stop(should_stop: Callable[[], bool]) -> None:
    if should_stop():
        raise CalibrationStopped("the calibration was stopped; the arm halted where it was")


def _wait(
    backend: RobotBackend,
    moving: Callable[[], bool],
    what: str,
    config: BaseCalibrationConfig,
    should_stop: Callable[[], bool],
) -> None:
    """Until ``moving`` says no: a stop, a fault or the configured timeout ends the wait with an error."""
    clock = backend.clock
    t0 = clock.now()
    clock.sleep(0.02)
    while moving():
        _check_stop(should_stop)
        if clock.now() - t0 > config.move_timeout_s:
            raise CalibrationFailed(f"the {what} did not stop within {config.move_timeout_s:.0f} s")
        fault = backend.arm.fault()
        if fault:
            raise CalibrationFailed(f"arm fault: {fault}")
        clock.sleep(0.02)


@dataclass
class Trail:
    """The way a calibration's arm went: the poses it stopped at, from where it began, and the surfaces it kept
    clear of (with the model of the arm and ball it checked), so that it can come back the same way, at the end or
    after a stop (``return_arm``). ``collect_observations`` fills it as it goes."""

    visited: list[FloatArray] = field(default_factory=list)
    surfaces: SurfaceIndex | None = None
    sweep: CollisionModel | None = None

    def leads_back_to(self, q_start: FloatArray) -> bool:
        """It began at ``q_start`` and has surfaces to keep clear of."""
        return (
            bool(self.visited)
            and np.allclose(self.visited[0], q_start, atol=1e-4)
            and self.surfaces is not None
            and len(self.surfaces) > 0
            and self.sweep is not None
        )


def return_arm(
    backend: RobotBackend,
    q_start: FloatArray,
    config: BaseCalibrationConfig = BaseCalibrationConfig(),
    should_stop: Callable[[], bool] = lambda: False,
    collisions: CollisionModel | None = None,
    trail: Trail | None = None,
) -> None:
    """Take the arm back to ``q_start`` (where a calibration began): at the end of a calibration, or after a stop or
    a fault left it among the calibration's poses. With the calibration's ``trail`` (and surfaces in it), the way
    it came, clear of the robot and of the surfaces (``Trail``); otherwise by one joint path clear of the robot
    itself at the pan-tilt's angles. A stop halts it again (``CalibrationStopped``)."""
    collisions = collisions or CollisionModel.from_urdf(RobotModel.from_urdf())
    arm = backend.arm
    q_now = arm.joint_state().positions_rad.copy()
    if trail is not None and trail.leads_back_to(q_start) and config.plant_margin_m is not None:
        assert trail.surfaces is not None and trail.sweep is not None
        poses = trail.visited if np.allclose(q_now, trail.visited[-1], atol=1e-4) else [*trail.visited, q_now]
        try:
            _retrace(backend, poses, config, collisions, trail.sweep, trail.surfaces, should_stop)
        except BaseException:
            arm.stop()
            raise
        return
    path = collisions.check_path(q_now, np.asarray(q_start, float), head_joints(backend))
    if not path.free:
        raise CalibrationFailed(f"the way back to the calibration's starting pose: {path.pair} would collide")
    try:
        _check_stop(should_stop)
        arm.move_to_joints(np.asarray(q_start, float), config.speed_scale)
        _wait(backend, arm.is_moving, "arm", config, should_stop)
    except BaseException:
        arm.stop()
        raise


NO_SOLUTION = "no joint solution holds the ball there with the fingers across the view"
INTO_PLANTS = "every way there would run the arm into the leaves or fruit the camera sees"
INTO_ROBOT = "every path there would bring the arm against itself or the base"
HIDES_BALL = "the arm would hide the ball from the camera"


@dataclass(frozen=True)
class _ViewPlan:
    """Where the ball can be held in one view: what a pose must keep clear of, and how it is found."""

    config: BaseCalibrationConfig
    kinematics: ArmKinematics
    collisions: CollisionModel
    sweep: CollisionModel
    surfaces: SurfaceIndex
    K: Intrinsics
    T_view: FloatArray
    q_other: dict[str, float]
    ball_radius_m: float

    def into_plants(self, q_from: FloatArray, q_to: FloatArray) -> bool:
        margin = self.config.plant_margin_m
        if margin is None or len(self.surfaces) == 0:
            return False
        at_goal = self.surfaces.count_near(_arm_capsule_ends(self.sweep, q_to[None], self.q_other), margin)
        if at_goal >= self.config.plant_points:  # the one pose first: cheaper than the path, and often enough
            return True
        hits = swept_surface_points(self.sweep, q_from, q_to, self.q_other, self.surfaces, margin)
        return hits >= self.config.plant_points

    def target_at(self, at: tuple[float, float, float]) -> FloatArray | None:
        """The ball's position in the base frame for ``at`` (shares of the image's width and height, range); None
        outside the image's inner 90% or nearer than ``min_range_m``."""
        K = self.K
        if not (0.05 <= at[0] <= 0.95 and 0.05 <= at[1] <= 0.95) or at[2] < self.config.min_range_m:
            return None
        ray_camera = deproject(K, np.array([[at[0] * K.width_px, at[1] * K.height_px]]), np.array([1.0]))[0]
        p_camera = ray_camera / np.linalg.norm(ray_camera) * at[2]
        return np.asarray((self.T_view @ np.append(p_camera, 1.0))[:3], float)

    def pose_at(
        self, at: tuple[float, float, float], opts: IKOptions, q_now: FloatArray, why: dict[str, str]
    ) -> FloatArray | None:
        """A clear pose holding the ball at ``at`` (shares of the image's width and height, range), the shortest
        motion from ``q_now`` first; None, with the reason in ``why`` ("blocked" or "plants"), when none is."""
        config, T_view = self.config, self.T_view
        p_target = self.target_at(at)
        if p_target is None:
            return None
        rotations = ball_orientations(p_target - T_view[:3, 3], config.rolls)
        targets = np.array([make_transform(R, p_target) for R in rotations])
        solved = [ik.q for ik in self.kinematics.ik_many(targets, q_now, opts) if ik.ok]
        for q in sorted(solved, key=lambda q: float(np.max(np.abs(q - q_now)))):
            if not self.collisions.check_path(q_now, q, self.q_other).free:
                why.setdefault("blocked", INTO_ROBOT)
                continue
            if not _sight_clear(
                self.collisions, q, self.q_other, T_view[:3, 3], p_target, self.ball_radius_m,
                config.sight_clearance_m,
            ):  # fmt: skip
                why.setdefault("blocked", HIDES_BALL)
                continue
            if self.into_plants(q_now, q):
                why["plants"] = INTO_PLANTS
                continue
            return q
        return None


def collect_observations(
    backend: RobotBackend,
    detector: Detector,
    config: BaseCalibrationConfig = BaseCalibrationConfig(),
    on_pose: Callable[[PoseReport], None] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    ball_radius_m: float = BALL_RADIUS_M,
    trail: Trail | None = None,
    on_look: Callable[[int], None] | None = None,
) -> list[PoseReport]:
    """Move the ball (already between the fingers) through the configured points, one view after another, and
    see it with the base camera each time; the arm returns to where it started. Each motion is a joint-space
    path kept clear of the robot itself and, unless ``config.plant_margin_m`` is None, of the surfaces the base
    camera saw in the views before the arm moved (``look_around``): a point whose every pose would run into them
    is moved (``config.alternates``). What no view shows, the check cannot keep the arm from.
    ``should_stop`` is asked between poses and while anything moves: once it says yes, the arm halts where it is
    and ``CalibrationStopped`` is raised (as a fault or Ctrl-C leaves it, it does not return); ``trail`` (a fresh
    one unless given) then holds the way back for ``return_arm``. ``on_look`` is told how many of the views the
    camera has looked at with the arm still, after each (not called when the check is off)."""
    model = RobotModel.from_urdf()
    kinematics = ArmKinematics(model, tool_frame=GRASP_FRAME)
    collisions = CollisionModel.from_urdf(model)
    sweep = with_ball(collisions, ball_radius_m)
    arm, pan_tilt, camera, clock = backend.arm, backend.pan_tilt, backend.base_camera, backend.clock
    q_start = arm.joint_state().positions_rad.copy()
    q_now = q_start.copy()
    trail = trail if trail is not None else Trail()
    trail.visited[:] = [q_start]
    trail.surfaces, trail.sweep = None, sweep
    reports: list[PoseReport] = []

    def check_stop() -> None:
        _check_stop(should_stop)

    def wait(moving: Callable[[], bool], what: str) -> None:
        _wait(backend, moving, what, config, should_stop)

    def move_arm(q: FloatArray) -> None:
        arm.move_to_joints(q, config.speed_scale)
        wait(arm.is_moving, "arm")

    try:
        surfaces = SurfaceIndex(np.zeros((0, 3)))
        if config.plant_margin_m is not None:
            surfaces = SurfaceIndex(look_around(backend, config, sweep, q_start, should_stop, on_look=on_look))
        trail.surfaces = surfaces
        for v, (pan, tilt) in enumerate(config.views_rad):
            check_stop()
            pan_tilt.move_to(pan, tilt)
            wait(pan_tilt.is_moving, "pan-tilt unit")
            clock.sleep(config.settle_s)
            q_other = head_joints(backend)
            first = camera.capture()
            K, T_view = first.intrinsics, first.T_base_camera

            plan = _ViewPlan(config, kinematics, collisions, sweep, surfaces, K, T_view, q_other, ball_radius_m)
            for i, (fu, fv, range_m) in enumerate(config.image_points):
                check_stop()
                state: dict[str, str] = {}
                # From where the arm is first; the random restarts (most of the solving time, spent on the turns
                # that cannot be reached from here) only when none of those will do. Elsewhere only when the
                # plants are in the way, the nearest alternates first, from here only: in front of seeds 1-3's rows
                # the restarts found no alternate that the solutions from here did not, at three times the time.
                here = at = (fu, fv, range_m)
                chosen = plan.pose_at(here, IK_FROM_HERE, q_now, state)
                if chosen is None:
                    chosen = plan.pose_at(here, IK, q_now, state)
                if chosen is None and "plants" in state:
                    for du, dv, dr in config.alternates:
                        instead = (fu + du, fv + dv, range_m + dr)
                        chosen = plan.pose_at(instead, IK_FROM_HERE, q_now, state)
                        if chosen is not None:
                            at = instead
                            break
                why = state.get("plants") or state.get("blocked") or NO_SOLUTION
                if chosen is None:
                    target = plan.target_at(here)
                    report = PoseReport(v, i, None, why, None if target is None else _xyz(target))
                else:
                    move_arm(chosen)
                    q_now = arm.joint_state().positions_rad.copy()
                    trail.visited.append(q_now)
                    clock.sleep(config.settle_s)
                    T_grasp = kinematics.fk(q_now)
                    report = replace(
                        _observe(camera.capture(), detector, T_grasp, config, v, i),
                        target_m=_xyz(T_grasp[:3, 3]),
                        moved=at != here,
                    )
                reports.append(report)
                if on_pose is not None:
                    on_pose(report)
        return_arm(backend, q_start, config, should_stop, collisions, trail)
    except BaseException:  # a fault, a timeout, a stop, Ctrl-C: the arm stays where it halted
        arm.stop()
        raise
    return reports


def _retrace(
    backend: RobotBackend,
    visited: list[FloatArray],
    config: BaseCalibrationConfig,
    collisions: CollisionModel,
    sweep: CollisionModel,
    surfaces: SurfaceIndex,
    should_stop: Callable[[], bool],
) -> None:
    """Back to the first of the ``visited`` poses (where the calibration began) by the way the arm came, each move
    to the earliest visited pose whose path is clear of the robot itself and of the surfaces; the step back to the
    pose before is the way the arm came, kept clear of them on the way out."""
    q_other = head_joints(backend)
    margin = float(config.plant_margin_m or 0.0)
    k = len(visited) - 1
    while k > 0:
        _check_stop(should_stop)
        for j in range(k):
            if j < k - 1 and swept_surface_points(sweep, visited[k], visited[j], q_other, surfaces, margin) >= (
                config.plant_points
            ):
                continue
            if collisions.check_path(visited[k], visited[j], q_other).free:
                break
        else:
            raise CalibrationFailed("no way back to the calibration's starting pose is clear of the robot itself")
        backend.arm.move_to_joints(visited[j], config.speed_scale)
        _wait(backend, backend.arm.is_moving, "arm", config, should_stop)
        k = j


def with_ball(collisions: CollisionModel, ball_radius_m: float) -> CollisionModel:
    """The robot's collision model with the ball between the fingers as one more (round) capsule."""
    T = collisions.model.relative({}, "gripper_base", GRASP_FRAME)
    ball = Capsule("gripper_base", T[:3, 3].copy(), T[:3, 3].copy(), ball_radius_m)
    return CollisionModel(collisions.model, [*collisions.capsules, ball], [], collisions.margin_m)


def _arm_capsule_ends(
    sweep: CollisionModel, Q: FloatArray, q_other: dict[str, float]
) -> list[tuple[FloatArray, FloatArray, float]]:
    return [(a, b, c.radius_m) for c, a, b in sweep.capsule_ends_many(Q, q_other) if c.link not in FIXED_LINKS]


def swept_surface_points(
    sweep: CollisionModel,
    q_from: FloatArray,
    q_to: FloatArray,
    q_other: dict[str, float],
    surfaces: SurfaceIndex,
    margin_m: float,
    step_rad: float = 0.05,
) -> int:
    """How many of the surface points (base frame) the arm and the ball come within ``margin_m`` of on the
    straight joint path from ``q_from`` to ``q_to`` (sampled every ``step_rad``, as the self-collision check)."""
    return surfaces.count_near(_arm_capsule_ends(sweep, joint_path(q_from, q_to, step_rad), q_other), margin_m)


def look_around(
    backend: RobotBackend,
    config: BaseCalibrationConfig,
    sweep: CollisionModel,
    q_arm: FloatArray,
    should_stop: Callable[[], bool] = lambda: False,
    self_margin_m: float = 0.02,
    voxel_m: float = 0.005,
    on_look: Callable[[int], None] | None = None,
) -> FloatArray:
    """The surfaces in the calibration's views, seen with the arm still: each view's depth as points in the base
    frame, merged on a ``voxel_m`` grid, less those within ``self_margin_m`` of the arm and the ball where they
    are (the robot's own pixels). The views are looked at last to first, so the pan-tilt unit ends at the first;
    ``on_look`` is told after each how many have been looked at."""
    cloud = ObstacleCloud(voxel_m)
    for looked, (pan, tilt) in enumerate(reversed(config.views_rad), start=1):
        _check_stop(should_stop)
        backend.pan_tilt.move_to(pan, tilt)
        _wait(backend, backend.pan_tilt.is_moving, "pan-tilt unit", config, should_stop)
        backend.clock.sleep(config.settle_s)
        cloud.add_frame(backend.base_camera.capture(), despeckle=True)
        if on_look is not None:
            on_look(looked)
    ends = _arm_capsule_ends(sweep, np.asarray(q_arm, float)[None], head_joints(backend))
    points = cloud.points_m
    return points[~capsule_hits(points, ends, self_margin_m)]


def _observe(
    frame: RGBDFrame, detector: Detector, T_base_grasp: FloatArray, config: BaseCalibrationConfig, view: int, point: int
) -> PoseReport:
    K, T = frame.intrinsics, frame.T_base_camera
    p_camera_expected = (invert(T) @ T_base_grasp[:, 3])[:3]
    uv_expected = project(K, p_camera_expected[None])[0]
    ripe = [d for d in detector.detect(frame.color) if d.label == "ripe" and d.score >= config.min_score]
    if not ripe:
        return PoseReport(view, point, None, "no ripe detection in the image")
    gaps = [float(np.hypot(*(np.asarray(d.center_px) - uv_expected))) for d in ripe]
    k = int(np.argmin(gaps))
    if gaps[k] > config.gate_px:
        return PoseReport(view, point, None, f"no ripe detection within {config.gate_px:.0f} px of the ball")
    loc = localize(ripe[k], frame.depth_m, K, T, config.localization)
    if loc.p_camera_m is None:
        return PoseReport(view, point, None, f"localisation failed: {loc.detail}")
    off = float(np.linalg.norm(loc.p_camera_m - p_camera_expected))
    if off > config.gate_m:
        return PoseReport(view, point, None, f"the ball's centre came out {off * 100:.1f} cm from the arm's")
    label = f"view {view} point {point}"
    return PoseReport(view, point, BallObservation(T.copy(), loc.p_camera_m.copy(), T_base_grasp.copy(), label))


def skipped_reasons(reports: Sequence[PoseReport]) -> Counter[str]:
    """How many poses were skipped for each reason, in the order the reasons first came up."""
    return Counter(r.skipped for r in reports if r.observation is None)


def calibrate_base_camera(
    backend: RobotBackend,
    detector: Detector,
    config: BaseCalibrationConfig = BaseCalibrationConfig(),
    on_pose: Callable[[PoseReport], None] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    trail: Trail | None = None,
    on_look: Callable[[int], None] | None = None,
) -> tuple[BaseCameraCalibration, list[PoseReport]]:
    """Collect the ball's views and fit; ``CalibrationFailed`` says why when too few are usable
    (``CalibrationStopped`` when ``should_stop`` ended it; ``trail`` then holds the way back). ``on_pose`` and
    ``on_look`` follow the progress (``collect_observations``)."""
    reports = collect_observations(backend, detector, config, on_pose, should_stop, trail=trail, on_look=on_look)
    observations = [r.observation for r in reports if r.observation is not None]
    if len(observations) < 6:
        reasons = skipped_reasons(reports)
        detail = "; ".join(f"{n} x {why}" for why, n in reasons.items())
        hint = "Is it between the fingers, red, and in the base camera's view?"
        if reasons[INTO_PLANTS] * 2 >= len(reports) - len(observations):
            hint = "The plants in front of the camera are in the way: turn the robot to face open space."
        raise CalibrationFailed(
            f"the ball was seen at {len(observations)} of {len(reports)} poses, need at least 6 ({detail}). {hint}"
        )
    calibration, _ = fit_base_camera(observations)
    return calibration, reports

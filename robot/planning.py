"""Planning the approach: from a berry estimate to an initial tip pose with a joint solution and a safe path.

The approach plane and angle come from robot/approach.py and the calibration; the initial tip pose is
offset back along the approach line. A plan is good when inverse kinematics reaches both the initial pose
and the grasp pose further down the same line (so the servo can finish within the workspace), the arm can
follow that line at fixed orientation without nearing a singularity (where velocity commands cannot be obeyed),
and the joint-space motion from where the arm is stands clear of the arm itself and the robot's base. When the
calibrated angle fails, nearby angles and the other gripper roll are tried, nearest first, then the plane turned
about the vertical, then the gripper rolled part of the way about the approach line.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np

from robot.approach import (
    ApproachCalibration,
    ApproachPlane,
    DegenerateApproach,
    approach_plane,
    initial_tip_pose,
    yawed,
)
from robot.clearance import corridor_hits, hand_capsules
from robot.collision import CollisionModel, joint_path
from robot.kinematics import GRASP_FRAME, TIP_FRAME, ArmKinematics, IKOptions, IKResult, Unreachable
from robot.outcomes import FailureCause
from robot.stalks import Stalks, arm_clearance_m, stalks_above
from robot.transforms import FloatArray


@dataclass(frozen=True)
class PlanningConfig:
    offset_m: float = 0.10
    """Initial tip-camera distance from the berry along the approach line (the calibration's offset)."""
    angle_alternatives_rad: tuple[float, ...] = tuple(math.radians(a) for a in (8.0, -8.0, 16.0, -16.0))
    """Tried, relative to the calibrated angle, when it has no solution."""
    yaw_alternatives_rad: tuple[float, ...] = tuple(math.radians(a) for a in (12.0, -12.0, 24.0, -24.0, 36.0, -36.0))
    """Then the plane itself turned about the vertical through the berry (an approach a little from the side);
    36 degrees reaches berries far to the side whose calibrated approach leaves the wrist's range."""
    roll_alternatives_rad: tuple[float, ...] = (math.radians(45.0), math.radians(-45.0))
    """Last, the gripper turned about the approach line by these angles (``initial_tip_pose``'s roll), at the
    calibrated angle and +-8 deg: the bent distal link and the wrist then sit a few centimetres higher or lower
    and can pass a stalk that every level candidate meets. The fingers close at a slant; at 45 deg the berry's own
    pedicel still leaves the grip beside the upper finger (7 mm wide), where at 90 deg it would be pinched.
    Simulated `base` runs (2026-12-18), seeds 1 / 2 / 3: 36 / 33 / 32 of 40 against 35 / 32 / 32 without; +-30 deg
    gave the same totals, +-60 deg 35 / 32 / 33. Tried only when every level candidate passes a stalk or fails."""
    rank_by_clearance: bool = False
    """With a scan's point cloud, try candidate approaches in order of how few of its points the hand would sweep
    through (robot/clearance.py), the calibrated angle first among equals; else in the fixed order. Off by
    default: over 120 simulated trials (seeds 1-3) it reached 92 berries against 91 without, within noise
    (it trades collisions for neighbours between the fingers). The plan reports its count either way."""
    clearance_bucket_points: int = 60
    """Counts within the same bucket of this many points are equals (the cloud is dense on leaves and noisy;
    of 3, 20, 60 and 150 on seed 1, 60 did best)."""
    standoff_m: float = 0.0
    """When positive, the arm first goes to a waypoint this much further back along the approach line, then in
    along the line to the initial pose, so that it enters the plant along the line, not on the arc a joint-space
    motion sweeps from wherever it was; skipped when the waypoint is out of reach. Off by default: 0.08 m
    reached 92 of 120 simulated berries (seeds 1-3) against 91 straight, and added 0.4 s; 0.15 m also 92 (one
    trial changed); most collisions left are the arm's elbow and wrist links passing through a rigid peduncle
    (2026-12-15)."""
    servo_line_max_gain: float = 30.0
    """The servo moves the tip at fixed orientation along the approach line (and a little sideways while it
    centres), up to about 8 cm/s. Near a singularity of the full Jacobian such a velocity command needs joint
    speeds the arm does not have; the joints are scaled into their limits and the tip no longer goes where it is
    told (a simulated trial centred for 13 s there). Among the candidates that pass every other check, the first
    whose line, from the initial pose to ``servo_line_beyond_m`` past the grasp pose, needs at most this many rad/s
    of joint speed per m/s of tip speed (``ArmKinematics.translation_joint_gain``; 30 keeps 8 cm/s within three
    quarters of the Lite 6's 3.14 rad/s) is taken; when none of the first ``servo_line_alternatives`` + 1 does,
    the first of them, as without the check (the servo stops slowly, and berries at the edge of the workspace are
    often reached anyway). inf turns the check off. 60 gave the same 80.0 / 70.0% on simulated seeds 1 / 2."""
    servo_line_step_m: float = 0.01
    """Spacing of the IK solutions that follow the servo's line (on one simulated line the gain rose from 29 to 77
    rad/m in 1 cm)."""
    servo_line_beyond_m: float = 0.01
    """How far past the grasp pose the line is followed (the berry may sit deeper than its estimate)."""
    servo_line_alternatives: int = 4
    """How many more candidates whose lines near a singularity are tried before the first of them is taken."""
    avoid_stalks: bool = True
    """Keep the arm off the stalks the scan's berries imply (``robot/stalks.py``): a candidate whose forearm, wrist
    or hand comes within ``stalk_margin_m`` of one, on the motion to the initial pose or along the servo's line, is
    passed over for the next; when every candidate does, they are taken in the usual order. Simulated `base` runs
    (2026-12-18), seeds 1 / 2 / 3: 35 / 30 / 31 of 40 against 32 / 28 / 30 without."""
    stalk_rise_m: float = 0.035
    """How far above a berry's centre its stalks reach: its radius (10-15 mm) and pedicel (12-20 mm) up to the
    rachis, which runs through that height. Not tuned: 0.025 m, and 0.045 m with a 5 mm margin, each reached 95
    of the 120 simulated berries above (35 / 30 / 30)."""
    stalk_radius_m: float = 0.004
    """A stalk's radius (peduncles are 2 mm; the rest is the slack for where exactly the stalk runs). As thick as a
    berry (12.5 mm) it reached 92 of the 120 simulated berries against 96: fewer candidates stay clear."""
    stalk_exclusion_m: float = 0.05
    """Berries this close to the target are on its own truss and not kept out of (the fingers reach in there)."""
    stalk_margin_m: float = 0.003
    """The gap kept between the arm's surface and a stalk's."""
    speed_scale: float = 1.0
    """Joint motions to the initial pose at this share of the Lite 6's limits (the TCP cap still applies)."""
    ik: IKOptions = field(default_factory=lambda: IKOptions(restarts=1, max_iterations=120))
    """Few restarts: the seed is the arm's current pose, and a plan tries many candidate poses."""


@dataclass
class ApproachPlan:
    id: str
    berry_id: str
    p_base_berry_m: FloatArray
    status: str  # "proposed", "unreachable", then "approved", "rejected", "executed"
    reason: str | None  # a FailureCause value when unreachable
    detail: str
    plane: ApproachPlane | None
    angle_rad: float
    flipped: bool
    offset_m: float
    inside_calibration: bool
    T_base_tip: FloatArray | None
    q_rad: FloatArray | None
    q_grasp_rad: FloatArray | None
    min_clearance_m: float | None = None
    clutter_points: int | None = None
    """Scan points the hand would sweep through along the approach line (None: no cloud was given)."""
    q_standoff_rad: FloatArray | None = None
    """The waypoint ``PlanningConfig.standoff_m`` behind the initial pose (None: the arm goes there directly)."""
    servo_line_gain: float | None = None
    """The largest joint speed per tip speed (rad/m) on the servo's line (``Planner._servo_line_gain``; inf where
    the arm cannot follow the line at fixed orientation; 0 with the check off)."""
    stalks_m: FloatArray | None = None
    """(M, 2, 3): the stalks the planner kept the arm off (``robot/stalks.py``), for the viewer; None: none given."""
    clear_of_stalks: bool | None = None
    """Whether the arm keeps off them (False: every candidate passed one, this is the usual first)."""
    roll_rad: float = 0.0
    """The gripper's turn about the approach line beyond ``flipped`` (``PlanningConfig.roll_alternatives_rad``)."""

    @property
    def ok(self) -> bool:
        return self.q_rad is not None

    @property
    def approach_line_m(self) -> FloatArray | None:
        """(2, 3): the initial tip position and the berry."""
        if self.T_base_tip is None:
            return None
        return np.stack([self.T_base_tip[:3, 3], self.p_base_berry_m])

    def as_dict(self) -> dict:
        def arr(a: FloatArray | None) -> list | None:
            return None if a is None else np.round(np.asarray(a, float), 5).tolist()

        return {
            "id": self.id,
            "berry_id": self.berry_id,
            "status": self.status,
            "reason": self.reason,
            "detail": self.detail,
            "p_base_berry_m": arr(self.p_base_berry_m),
            "angle_rad": round(self.angle_rad, 5),
            "flipped": self.flipped,
            "roll_rad": round(self.roll_rad, 5),
            "offset_m": self.offset_m,
            "inside_calibration": self.inside_calibration,
            "plane_polygon_m": arr(self.plane.polygon(self.p_base_berry_m)) if self.plane is not None else None,
            "approach_line_m": arr(self.approach_line_m),
            "T_base_tip": arr(self.T_base_tip),
            "q_rad": arr(self.q_rad),
            "min_clearance_m": None if self.min_clearance_m is None else round(self.min_clearance_m, 4),
            "clutter_points": self.clutter_points,
            "servo_line_gain": None
            if self.servo_line_gain is None or math.isinf(self.servo_line_gain)
            else round(self.servo_line_gain, 1),
            "stalks_m": arr(self.stalks_m),
            "clear_of_stalks": self.clear_of_stalks,
        }


@dataclass(frozen=True)
class _Candidate:
    """A candidate approach whose initial and grasp poses have IK solutions."""

    key: tuple[float, float, bool, float]  # (yaw, angle change, flipped, roll): the try it came from
    plane: ApproachPlane
    angle: float
    T_tip: FloatArray
    T_grasp: FloatArray
    q_start: FloatArray
    q_grasp: FloatArray
    q_standoff: FloatArray | None
    min_clearance_m: float | None = None
    """The closest the arm comes to itself on both paths, once they are checked."""

    @property
    def yaw(self) -> float:
        return self.key[0]

    @property
    def flipped(self) -> bool:
        return self.key[2]

    @property
    def roll(self) -> float:
        return self.key[3]


STANDOFF_MAX_JOINT_STEP_RAD = 0.6
"""A waypoint whose joints differ more than this from the initial pose's is on another branch: skipped."""

_IK_CAUSE = {
    Unreachable.OUT_OF_REACH: FailureCause.WORKSPACE_LIMIT,
    Unreachable.JOINT_LIMITS: FailureCause.WORKSPACE_LIMIT,
    Unreachable.ORIENTATION: FailureCause.WORKSPACE_LIMIT,
    Unreachable.NO_SOLUTION: FailureCause.PLANNING_FAILURE,
}


class Planner:
    def __init__(
        self,
        kinematics: ArmKinematics,
        calibration: ApproachCalibration,
        collisions: CollisionModel,
        config: PlanningConfig = PlanningConfig(),
    ) -> None:
        if kinematics.tool_frame != TIP_FRAME:
            raise ValueError(f"the planner solves for the tip camera ({TIP_FRAME}), not {kinematics.tool_frame}")
        self.kinematics = kinematics
        self.calibration = calibration
        self.collisions = collisions
        self.config = config
        self.grasp_back_m = float(kinematics.model.relative({}, TIP_FRAME, GRASP_FRAME)[2, 3])
        """How far behind the berry the tip camera is when the berry sits at the grasp centre."""
        self.hand = hand_capsules(collisions)
        self._ids = itertools.count(1)

    def new_id(self) -> str:
        return f"p{next(self._ids)}"

    def solve_pose(self, T_base_tip: FloatArray, q_seed: FloatArray) -> IKResult:
        return self.kinematics.ik(T_base_tip, q_seed, self.config.ik)

    def plan(
        self,
        berry_id: str,
        p_base_berry_m: FloatArray,
        p_base_camera_m: FloatArray,
        q_now: FloatArray,
        offset_m: float | None = None,
        q_other: dict[str, float] | None = None,
        obstacles_m: FloatArray | None = None,
        berry_radius_m: float = 0.0125,
        known_berries_m: FloatArray | None = None,
    ) -> ApproachPlan:
        """The approach to a berry, or an unreachable plan that says why. ``obstacles_m`` (N x 3, base frame):
        surfaces the scan saw near the berry, to rank the candidate approaches by clearance; ``known_berries_m``
        (N x 3): the centres of the berries the scan found, whose stalks the arm keeps off (``avoid_stalks``)."""
        p = np.asarray(p_base_berry_m, float)
        offset = self.config.offset_m if offset_m is None else offset_m
        angle0, inside = self.calibration.angle_at(p)
        flip0 = self.calibration.flipped_at(p)
        try:
            plane = approach_plane(p_base_camera_m, p)
        except DegenerateApproach as exc:
            cause = FailureCause.PLANNING_FAILURE
            return self._unreachable(berry_id, p, None, angle0, flip0, offset, inside, cause, str(exc))
        causes: list[tuple[FailureCause, str]] = []
        cfg = self.config
        nearest = (0.0, *cfg.angle_alternatives_rad[:2])
        tries = [(0.0, da, f, 0.0) for da in (0.0, *cfg.angle_alternatives_rad) for f in (flip0, not flip0)]
        tries += [(yaw, da, flip0, 0.0) for yaw in cfg.yaw_alternatives_rad for da in nearest]
        tries += [(0.0, da, flip0, roll) for roll in cfg.roll_alternatives_rad for da in nearest]
        base_plane = plane
        clutter: dict[tuple[float, float, bool, float], int] = {}
        cloud = obstacles_m if obstacles_m is not None and len(obstacles_m) > 0 else None

        def candidate(t: tuple[float, float, bool, float]) -> tuple[ApproachPlane, float, FloatArray, FloatArray]:
            """The plane, angle, initial tip pose and grasp tip pose of one try (yaw, angle change, flip, roll)."""
            yaw, da, flipped, roll = t
            pl = yawed(base_plane, yaw, p) if yaw else base_plane
            angle = angle0 + da
            return (
                pl, angle,
                initial_tip_pose(pl, p, angle, offset, flipped, roll),
                initial_tip_pose(pl, p, angle, self.grasp_back_m, flipped, roll),
            )  # fmt: skip

        def clutter_of(t: tuple[float, float, bool, float]) -> int:
            if t not in clutter:
                assert cloud is not None
                _, _, T_start, T_grasp = candidate(t)
                clutter[t] = corridor_hits(cloud, T_start, T_grasp, self.hand, p, berry_radius_m + 0.004)
            return clutter[t]

        if cloud is not None and cfg.rank_by_clearance:  # a stable sort: the calibrated angle first among equals
            tries.sort(key=lambda t: clutter_of(t) // max(cfg.clearance_bucket_points, 1))
        stalks = None
        if cfg.avoid_stalks and known_berries_m is not None and len(known_berries_m) > 0:
            stalks = stalks_above(
                known_berries_m, p, cfg.stalk_rise_m, cfg.stalk_radius_m, cfg.stalk_exclusion_m
            )  # fmt: skip
        stalks_m = None if stalks is None else stalks.segments_m  # what each plan shows
        fallback: ApproachPlan | None = None
        near_stalks: list[_Candidate] = []
        quick = replace(cfg.ik, diagnose=False)  # alternatives: only success matters, the first try says why
        starts: dict[int, IKResult] = {}
        grasps: dict[int, IKResult] = {}

        level = [i for i in range(1, len(tries)) if not tries[i][3]]
        rolled = [i for i in range(1, len(tries)) if tries[i][3]]

        def solve_alternatives(k: int) -> None:
            """Initial and grasp poses of the tries after the first, solved together (``ik_many``): the same
            answers as one by one, in a fraction of the time when many have none. The level tries come first and
            the rolled ones (``k`` among them) only once the first pass reaches them."""
            rest = level if k in level else rolled
            T_starts = np.array([candidate(tries[i])[2] for i in rest]).reshape(-1, 4, 4)
            starts.update(zip(rest, self.kinematics.ik_many(T_starts, q_now, quick), strict=True))
            ok = [i for i in rest if starts[i].ok]
            if ok:
                T_grasps = np.array([candidate(tries[i])[3] for i in ok])
                seeds = np.array([starts[i].q for i in ok])
                grasps.update(zip(ok, self.kinematics.ik_many(T_grasps, seeds, cfg.ik), strict=True))

        def paths_checked(c: _Candidate) -> _Candidate | None:
            """The candidate with its clearance when the joint paths to its initial pose and along its servo line
            keep clear of the robot itself, else None (and the cause noted)."""
            path = self.collisions.check_path(q_now if c.q_standoff is None else c.q_standoff, c.q_start, q_other)
            if not path.free:
                causes.append((FailureCause.PLANNING_FAILURE, f"path to the initial pose: {path.pair} would collide"))
                return None
            end = self.collisions.check_path(c.q_start, c.q_grasp, q_other)
            if not end.free:
                causes.append((FailureCause.PLANNING_FAILURE, f"servo towards the berry: {end.pair} would collide"))
                return None
            return replace(c, min_clearance_m=min(path.min_distance_m, end.min_distance_m))

        def named(plan: ApproachPlan) -> ApproachPlan:
            return replace(plan, id=self.new_id())

        def propose(c: _Candidate, clear: bool) -> ApproachPlan:
            hits = None if cloud is None else clutter_of(c.key)
            gain = self._servo_line_gain(c.T_tip, c.T_grasp, c.q_start)
            note = "" if clear else ", near a scanned berry's stalk (every candidate is)"
            return ApproachPlan(
                "", berry_id, p, "proposed", None,  # named once chosen (``named``): ids follow what operators see
                f"angle {math.degrees(c.angle):.0f} deg"
                + (f", turned {math.degrees(c.yaw):+.0f} deg from the camera's plane" if c.yaw else "")
                + (f", gripper rolled {math.degrees(c.roll):+.0f} deg" if c.roll else "")
                + ("" if inside else " (outside the calibration)")
                + ("" if hits is None else f", {hits} scan points in the hand's way")
                + note
                + ("" if gain <= cfg.servo_line_max_gain else ", its servo line nears a singularity"),
                c.plane, c.angle, c.flipped, offset, inside, c.T_tip, c.q_start, c.q_grasp,
                c.min_clearance_m, hits, c.q_standoff, gain, stalks_m, None if stalks_m is None else clear, c.roll,
            )  # fmt: skip

        def first_pass() -> Iterator[_Candidate]:
            """The candidates that pass every check, in order; those near a stalk are set aside."""
            for k, key in enumerate(tries):
                plane, angle, T_tip, T_grasp = candidate(key)
                if k > 0 and k not in starts:
                    solve_alternatives(k)
                start = self.kinematics.ik(T_tip, q_now, cfg.ik) if k == 0 else starts[k]
                if not start.ok:
                    assert start.reason is not None
                    if k == 0:  # undiagnosed alternatives would only say "no solution"
                        causes.append((_IK_CAUSE[start.reason], f"initial pose: {start.detail or start.reason.value}"))
                    continue
                grasp = self.solve_pose(T_grasp, start.q) if k == 0 else grasps[k]
                if not grasp.ok:
                    assert grasp.reason is not None
                    causes.append((_IK_CAUSE[grasp.reason], f"grasp pose: {grasp.detail or grasp.reason.value}"))
                    continue
                q_standoff = self._standoff(T_tip, start.q, q_now, q_other)
                pending = _Candidate(key, plane, angle, T_tip, T_grasp, start.q, grasp.q, q_standoff)
                if stalks is not None and self._near_stalks(pending, q_now, stalks, q_other):
                    near_stalks.append(pending)  # its paths are checked only if every candidate passes a stalk
                    continue
                found = paths_checked(pending)
                if found is not None:
                    yield found

        def second_pass() -> Iterator[_Candidate]:
            """When every candidate passes a stalk: those set aside, in order, as without the stalks."""
            for pending in near_stalks:
                found = paths_checked(pending)
                if found is not None:
                    yield found

        for clear, found_in_order in ((True, first_pass()), (False, second_pass())):
            for near_singular, found in enumerate(found_in_order, start=1):
                plan = propose(found, clear)
                if plan.servo_line_gain is not None and plan.servo_line_gain <= cfg.servo_line_max_gain:
                    return named(plan)
                fallback = fallback or plan
                if near_singular > cfg.servo_line_alternatives:
                    break
            if fallback is not None:  # every good candidate's line nears a singularity: the first of them, as before
                return named(fallback)
        # Name the most telling cause: a pose that was reachable but only through a collision, else the reason
        # the calibrated pose was out of reach.
        collided = [(c, d) for c, d in causes if "would collide" in d]
        cause, detail = (collided or causes or [(FailureCause.WORKSPACE_LIMIT, "no candidate pose reachable")])[0]
        return self._unreachable(berry_id, p, base_plane, angle0, flip0, offset, inside, cause, detail)

    def _near_stalks(self, c: _Candidate, q_now: FloatArray, stalks: Stalks, q_other: dict[str, float] | None) -> bool:
        """Whether the arm comes within the margin of a stalk on the way to the candidate's initial pose (from the
        standoff waypoint when there is one) or along its servo line (its joint-space chord, sampled finely)."""
        q_from = q_now if c.q_standoff is None else c.q_standoff
        Q = np.concatenate([joint_path(q_from, c.q_start, 0.05), joint_path(c.q_start, c.q_grasp, 0.02)])
        return arm_clearance_m(self.collisions, Q, stalks, q_other=q_other) < self.config.stalk_margin_m

    def _servo_line_gain(self, T_start: FloatArray, T_grasp: FloatArray, q_start: FloatArray) -> float:
        """The largest ``translation_joint_gain`` on the servo's line, following it from ``q_start`` by inverse
        kinematics seeded from the step before (so on the branch the servo's velocity commands stay on); inf where
        the line leaves the workspace. Free when the check is off."""
        cfg = self.config
        if math.isinf(cfg.servo_line_max_gain):
            return 0.0
        kin = self.kinematics
        p0 = T_start[:3, 3]
        d = T_grasp[:3, 3] - p0
        length = float(np.linalg.norm(d))
        if length < 1e-9:
            return kin.translation_joint_gain(q_start)
        axis = d / length
        steps = max(math.ceil((length + cfg.servo_line_beyond_m) / cfg.servo_line_step_m), 1)
        follow = replace(cfg.ik, diagnose=False, restarts=0)
        q, worst = q_start, kin.translation_joint_gain(q_start)
        T = T_start.copy()
        for s in np.linspace(0.0, length + cfg.servo_line_beyond_m, steps + 1)[1:]:
            T[:3, 3] = p0 + axis * s
            ik = kin.ik(T, q, follow)
            if not ik.ok:
                return math.inf
            q = ik.q
            worst = max(worst, kin.translation_joint_gain(q))
        return worst

    def _standoff(
        self, T_tip: FloatArray, q_start: FloatArray, q_now: FloatArray, q_other: dict[str, float] | None
    ) -> FloatArray | None:
        """Joints at the waypoint behind the initial pose, on the same IK branch (seeded from it, and close to it
        in every joint, so that the short motion in follows the line), with a collision-free path from
        ``q_now``; None when there is no such waypoint."""
        if self.config.standoff_m <= 0.0:
            return None
        T = T_tip.copy()
        T[:3, 3] -= self.config.standoff_m * T_tip[:3, 2]  # further back along the approach line (tip z)
        ik = self.kinematics.ik(T, q_start, replace(self.config.ik, diagnose=False, restarts=0))
        if not ik.ok or float(np.max(np.abs(ik.q - q_start))) > STANDOFF_MAX_JOINT_STEP_RAD:
            return None
        if not self.collisions.check_path(q_now, ik.q, q_other).free:
            return None
        return ik.q

    def _unreachable(
        self,
        berry_id: str,
        p: FloatArray,
        plane: ApproachPlane | None,
        angle: float,
        flipped: bool,
        offset: float,
        inside: bool,
        cause: FailureCause,
        detail: str,
    ) -> ApproachPlan:
        T_tip = initial_tip_pose(plane, p, angle, offset, flipped) if plane is not None else None
        return ApproachPlan(
            self.new_id(), berry_id, p, "unreachable", cause.value, detail, plane, angle, flipped, offset, inside,
            T_tip, None, None,
        )  # fmt: skip

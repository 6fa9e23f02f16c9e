"""Detect2Grasp: scan, select, plan, (approve), move, search, servo, grasp; on robot/'s interfaces only.

The pipeline runs in the caller's thread and advances time only through the backend's clock, so the
same code drives the simulator (where sleeping steps the physics) and the real robot. ``stop`` may be
called from any other thread: it halts the arm at once and the running step ends at its next tick as
aborted. Everything that happens goes out on ``events`` (robot/events.py).
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial

import numpy as np
from numpy.typing import NDArray

from perception.camera import Intrinsics, project
from perception.detection import Detection, Detector
from perception.localize import DEFAULT_RADIUS_M
from perception.refine import refine_to_disc
from robot.clearance import ObstacleCloud
from robot.errors import ArmFault
from robot.events import Event, EventBus
from robot.interfaces import RobotBackend
from robot.outcomes import FailureCause
from robot.planning import ApproachPlan, Planner, PlanningConfig
from robot.scan import BerryEstimate, BerryMap, ScanConfig, ScanView, scan
from robot.search import SearchConfig, search_poses
from robot.servo import Expectation, Servo, ServoConfig, ServoPhase, is_known_neighbour
from robot.states import ACTIVE, State, check_transition
from robot.transforms import FloatArray

RELEASE_S = 0.2
"""Time given to the fingers to open over the bin at the end of a retreat."""


@dataclass(frozen=True)
class RetreatConfig:
    """Leaving the plant after a trial (``Pipeline.retreat``)."""

    speed_m_s: float = ServoConfig.advance_speed_max_m_s
    """Backing out along the tip camera's line of sight: the servo's top advance speed, in reverse."""
    max_back_m: float = 0.15
    """At most this far back along the line (the approach began ``PlanningConfig.offset_m`` from the berry)."""
    speed_scale: float = 0.5
    """The joint motion to the ready pose at this share of the Lite 6's limits."""
    ready_q_rad: tuple[float, ...] | None = None
    """The ready pose's arm joints; None: the pose the arm had when the pipeline first scanned."""


@dataclass(frozen=True)
class PipelineConfig:
    mode: str = "supervised"
    """"supervised": each plan waits for ``approve``; "autonomous": ``harvest`` approves its own plans."""
    use_tip_camera: bool = True
    """False is the paper's "base depth camera only" ablation: go straight to the base estimate and close."""
    scan: ScanConfig = field(default_factory=ScanConfig)
    planning: PlanningConfig = field(default_factory=PlanningConfig)
    search: SearchConfig = field(default_factory=SearchConfig)
    servo: ServoConfig = field(default_factory=ServoConfig)
    retreat: RetreatConfig = field(default_factory=RetreatConfig)
    move_timeout_s: float = 8.0
    trial_timeout_s: float = 45.0
    """From selection to the servo's stop."""
    grasp_timeout_s: float = 1.0
    straight_speed_m_s: float = 0.04
    """Speed of the depth-only straight approach along the line."""
    joint_margin_rad: float = 0.02
    """While servoing, a joint this close to its limit means the berry is beyond the workspace."""
    min_manipulability: float = 1e-5
    """... as does a Jacobian this close to singular (sqrt det J J^T of the position rows)."""
    servo_max_joint_gain: float = 60.0
    """While servoing, the arm stops once the fixed-orientation motions it is told to make need more than this many
    rad/s of joint speed per m/s of tip speed (``ArmKinematics.translation_joint_gain``; at 60 the servo's 5 cm/s
    forward speed needs the Lite 6's 3 rad/s): closer to a singularity the joints are scaled into their limits and
    the tip no longer goes where it is told. A berry that already fills ``ServoConfig.near_box_fraction`` of the
    image is grasped there; otherwise the trial ends as a workspace limit, as the paper's did when the arm met the
    edge of its workspace while centring at fixed orientation. The planner keeps its lines clear of such places
    where a candidate allows (``PlanningConfig.servo_line_max_gain``)."""
    servo_self_clearance_m: float = 0.005
    """While servoing (no plan checks those motions), the arm stops when two of its parts, or a part and the
    robot's base, come this close: half the planner's margin, about three ticks at the servo's top speed."""

    def __post_init__(self) -> None:
        if self.mode not in ("supervised", "autonomous"):
            raise ValueError(f"mode must be 'supervised' or 'autonomous', got {self.mode!r}")


@dataclass
class TrialOutcome:
    """What the pipeline believes happened; in simulation the scorer judges from ground truth separately."""

    berry_id: str
    plan_id: str | None
    reached: bool
    cause: str | None  # a FailureCause value when not reached
    detail: str
    t_selected_s: float
    t_stop_s: float | None = None  # the servo's stop (or the depth-only approach's end)
    search_poses_tried: int = 0
    servo_frames: int = 0

    @property
    def time_to_reach_s(self) -> float | None:
        return None if self.t_stop_s is None else self.t_stop_s - self.t_selected_s

    def as_dict(self) -> dict:
        return {
            "berry_id": self.berry_id,
            "plan_id": self.plan_id,
            "reached": self.reached,
            "cause": self.cause,
            "detail": self.detail,
            "time_to_reach_s": self.time_to_reach_s,
            "search_poses_tried": self.search_poses_tried,
            "servo_frames": self.servo_frames,
        }


class StopRequested(Exception):
    """Raised inside the running step when ``stop`` was called."""


class TrialFailed(Exception):
    def __init__(self, cause: FailureCause, detail: str) -> None:
        self.cause, self.detail = cause, detail
        super().__init__(f"{cause.value}: {detail}")


class Pipeline:
    def __init__(
        self,
        backend: RobotBackend,
        detector: Detector,
        planner: Planner,
        config: PipelineConfig = PipelineConfig(),
        events: EventBus | None = None,
        tip_detector: Detector | None = None,
    ) -> None:
        self.backend = backend
        self.detector = detector
        self.tip_detector = tip_detector or detector
        self.planner = planner
        self.config = config
        self.events = events or EventBus()
        self.berries = BerryMap(config.scan.merge_distance_m)
        self.plans: dict[str, ApproachPlan] = {}
        self.current_plan: ApproachPlan | None = None
        self._state = State.IDLE
        self._stop = threading.Event()
        self._halted = False
        """A stop halted a trial, a retreat, or the arm while nothing ran: ``retreat`` stays put (until the next scan
        or selection, or an operator's ``retreat(despite_stop=True)``)."""
        self._lock = threading.RLock()
        self._t_selected: float | None = None
        self._p_override: dict[str, FloatArray] = {}
        self._tip_image: NDArray[np.uint8] = np.zeros((1, 1, 3), np.uint8)
        self._shown_tip_index: int | None = None
        self.obstacles = ObstacleCloud()
        """The last scan's surfaces (base frame), for ranking approaches by clearance."""
        ready = config.retreat.ready_q_rad
        self.q_ready_rad: FloatArray | None = None if ready is None else np.asarray(ready, float)
        """Where ``retreat`` takes the arm (set by the first scan unless configured)."""
        for det, camera in ((self.detector, backend.base_camera), (self.tip_detector, backend.tip_camera)):
            det.prepare(camera.intrinsics.width_px, camera.intrinsics.height_px)  # not at the first frames

    # ----------------------------------------------------------------- state
    @property
    def state(self) -> State:
        return self._state

    def _enter(self, new: State, detail: str = "") -> None:
        with self._lock:
            check_transition(self._state, new)
            previous, self._state = self._state, new
        self._publish("state", {"state": new.value, "previous": previous.value, "detail": detail})

    def _publish(self, kind: str, data: dict) -> None:
        self.events.publish(Event(kind, self.backend.clock.now(), data))

    def _failed_midway(self, exc: Exception, step: str) -> None:
        """Anything else escaping a step (the simulator's process gone, a device that stopped answering, a bug):
        halt the arm if it still listens and leave the step for FAILED, so the pipeline is not left in a state that
        refuses every later action; the caller re-raises."""
        with contextlib.suppress(Exception):
            self.backend.arm.stop()
        if self._state not in (State.DONE, State.FAILED):  # the edges there do not lead to FAILED
            self._enter(State.FAILED, f"{step} ended by an error: {exc}")

    def _tick(self, duration_s: float) -> None:
        self.backend.clock.sleep(duration_s)
        if self._stop.is_set():
            raise StopRequested

    def stop(self) -> None:
        """Halt the arm now, from any state and any thread; a running step ends as aborted at its next tick."""
        self._stop.set()
        self.backend.arm.stop()
        with self._lock:
            if self._state == State.AWAIT_APPROVAL and self.current_plan is not None:
                self.current_plan.status = "rejected"
                self._enter(State.IDLE, "stopped while awaiting approval")
            if self._state not in ACTIVE:
                self._stop.clear()  # nothing is running that would consume the flag
                self._halted = True  # and a retreat that was about to start stays put
        self._publish("stop", {"state": self._state.value})

    # ----------------------------------------------------------------- scan and select
    def scan(self) -> list[BerryEstimate]:
        """Sweep the base camera; returns every berry known (merged with earlier scans)."""
        self._stop.clear()
        self._halted = False
        self._enter(State.SCAN)
        if self.q_ready_rad is None:
            self.q_ready_rad = self.backend.arm.joint_state().positions_rad.copy()
        self.obstacles.clear()  # the plant may have moved since the last scan
        try:
            scan(self.backend, self.detector, self.config.scan, self.berries, self._on_view, self._stop.is_set)
        except Exception:
            self._enter(State.FAILED, "scan failed")
            raise
        if self._stop.is_set():
            self._stop.clear()
            self._enter(State.FAILED, "scan stopped")
            return self.berries.all()
        berries = self.berries.all()
        self._publish("berries", {"berries": [b.as_dict() for b in berries]})
        self._enter(State.SELECT, f"{len(berries)} berries")
        return berries

    def _on_view(self, view: ScanView) -> None:
        self.obstacles.add_frame(view.frame)
        self._publish(
            "scan_view",
            {
                "index": view.index,
                "pan_rad": view.pan_rad,
                "tilt_rad": view.tilt_rad,
                "detections": [d.as_list() for d in view.detections],
                "failures": view.failures,
                "frame": view.frame,
            },
        )

    def select(self, berry_id: str, p_base_override_m: FloatArray | None = None) -> ApproachPlan:
        """Make ``berry_id`` the target and plan its approach. ``p_base_override_m`` replaces the estimate
        (an operator's correction, or an experiment's corrupted position)."""
        berry = self.berries.get(berry_id)  # KeyError names the known ids
        if self._state not in (State.SELECT, State.DONE, State.FAILED, State.AWAIT_APPROVAL, State.IDLE):
            raise RuntimeError(f"cannot select a target while {self._state.value}; stop first")
        self._halted = False
        if self._state == State.AWAIT_APPROVAL:
            self._enter(State.SELECT, "new target")
        if self._state in (State.DONE, State.FAILED, State.IDLE):
            self._enter(State.SELECT)
        self._t_selected = self.backend.clock.now()
        if p_base_override_m is not None:
            self._p_override[berry_id] = np.asarray(p_base_override_m, float)
        else:
            self._p_override.pop(berry_id, None)
        return self._plan(berry)

    def replan(self, offset_m: float | None = None) -> ApproachPlan:
        if self._state != State.AWAIT_APPROVAL or self.current_plan is None:
            raise RuntimeError(f"nothing to re-plan while {self._state.value}")
        self.current_plan.status = "rejected"
        return self._plan(self.berries.get(self.current_plan.berry_id), offset_m)

    def reject(self, plan_id: str) -> None:
        plan = self._plan_awaiting(plan_id)
        plan.status = "rejected"
        self._enter(State.SELECT, f"plan {plan_id} rejected")
        self._publish("plan", plan.as_dict())

    def _plan(self, berry: BerryEstimate, offset_m: float | None = None) -> ApproachPlan:
        self._enter(State.PLAN)
        p = self._p_override.get(berry.id, berry.p_base_m)
        # The cloud near the berry: the hand starts ``offset`` back and reaches ~12 cm behind the tip camera.
        reach = (offset_m if offset_m is not None else self.planner.config.offset_m) + 0.12
        plan = self.planner.plan(
            berry.id, p, self._camera_position(), self.backend.arm.joint_state().positions_rad, offset_m,
            obstacles_m=self.obstacles.near(p, reach), berry_radius_m=berry.radius_m,
            known_berries_m=self._other_berries(berry),
        )  # fmt: skip
        self.plans[plan.id] = plan
        self.current_plan = plan
        self._publish("plan", plan.as_dict())
        if self._stop.is_set():  # stopped while the planner ran
            self._stop.clear()
            plan.status, plan.detail = "rejected", "stopped while planning"
            self._enter(State.FAILED, "stopped while planning")
        elif plan.ok:
            self._enter(State.AWAIT_APPROVAL, plan.detail)
        else:
            self._enter(State.SELECT, f"no plan: {plan.reason}: {plan.detail}")
        return plan

    def _other_berries(self, berry: BerryEstimate) -> FloatArray:
        """Centres of the scanned berries whose stalks the arm keeps off: all but the target and those on its truss
        (within ``stalk_exclusion_m`` of its scanned position; the planner also leaves out those near the point it
        plans for, which an override may have moved)."""
        near = self.planner.config.stalk_exclusion_m
        return np.array(
            [
                b.p_base_m
                for b in self.berries.all()
                if b.id != berry.id and float(np.linalg.norm(b.p_base_m - berry.p_base_m)) > near
            ]
        ).reshape(-1, 3)

    def _camera_position(self) -> FloatArray:
        """Where the base camera was when it saw the berries: the centre of its pan-tilt sweep is close enough
        for the approach plane (the paper uses the camera's optical centre)."""
        return self.planner.kinematics.model.forward({}, "base_camera_color_optical")[:3, 3]

    def _plan_awaiting(self, plan_id: str) -> ApproachPlan:
        if plan_id not in self.plans:
            raise KeyError(f"no plan {plan_id!r}")
        plan = self.plans[plan_id]
        if self._state != State.AWAIT_APPROVAL or plan is not self.current_plan:
            raise RuntimeError(f"plan {plan_id} is {plan.status}, not awaiting approval (state {self._state.value})")
        return plan

    # ----------------------------------------------------------------- execute
    def harvest(self, berry_id: str, p_base_override_m: FloatArray | None = None) -> TrialOutcome:
        """Autonomous: select the berry, approve its plan ourselves, execute. Needs mode='autonomous'."""
        if self.config.mode != "autonomous":
            raise RuntimeError("harvest approves its own plans; use mode='autonomous' (or select + approve)")
        plan = self.select(berry_id, p_base_override_m)
        if self._state != State.AWAIT_APPROVAL:  # no plan, or stopped while planning
            cause = plan.reason or FailureCause.ABORTED.value
            outcome = TrialOutcome(berry_id, plan.id, False, cause, plan.detail, self._selected_at())
            if self._state != State.FAILED:
                self._enter(State.FAILED, f"{cause}: {plan.detail}")
            self._publish("outcome", outcome.as_dict())
            return outcome
        return self.approve(plan.id)

    def _selected_at(self) -> float:
        return self._t_selected if self._t_selected is not None else self.backend.clock.now()

    def approve(self, plan_id: str) -> TrialOutcome:
        """Execute an approved plan to its end (blocking: run it in a worker thread to keep a UI live)."""
        plan = self._plan_awaiting(plan_id)
        plan.status = "approved"
        # Time to reach counts from here: an operator's deliberation is not the robot's time (in autonomous runs
        # approval follows selection at once).
        self._t_selected = self.backend.clock.now()
        outcome = TrialOutcome(plan.berry_id, plan.id, False, None, "", self._selected_at())
        try:
            if self.backend.arm.gripper_closed():
                self.backend.arm.open_gripper()  # a trial starts with open fingers (they let go of what they held)
            self._enter(State.MOVE, plan.detail)
            if plan.q_standoff_rad is not None:
                self._move_to(plan.q_standoff_rad, "standoff pose")
            self._move_to(plan.q_rad, "initial pose")
            plan.status = "executed"
            if self.config.use_tip_camera:
                target = self._find_target(plan)
                if target is None:
                    self._enter(State.SEARCH)
                    target = self._search(plan, outcome)
                self._enter(State.SERVO)
                self._servo(outcome, target)
            else:
                self._straight_in(plan)
                outcome.t_stop_s = self.backend.clock.now()
            self._enter(State.GRASP)
            self._grasp()
            outcome.reached = True
            outcome.detail = "berry between the fingers, gripper closed"
            self._enter(State.DONE)
        except StopRequested:
            self._stop.clear()
            self._halted = True  # the arm stays where the stop left it: no back-out follows unless asked for
            self.backend.arm.stop()
            outcome.cause, outcome.detail = FailureCause.ABORTED.value, "stopped"
            self._enter(State.FAILED, "aborted")
        except TrialFailed as failure:
            self.backend.arm.stop()
            outcome.cause, outcome.detail = failure.cause.value, failure.detail
            self._enter(State.FAILED, f"{failure.cause.value}: {failure.detail}")
        except ArmFault as fault:  # a real arm refused a command: named like a fault seen on the way to a pose
            self.backend.arm.stop()
            outcome.cause, outcome.detail = FailureCause.COLLISION.value, f"arm fault: {fault}"
            self._enter(State.FAILED, f"{outcome.cause}: {outcome.detail}")
        except Exception as exc:
            self._failed_midway(exc, "trial")
            raise
        self._publish("outcome", outcome.as_dict())
        return outcome

    def retreat(self, despite_stop: bool = False) -> bool:
        """After a trial (DONE or FAILED): back the tip camera out along its line of sight, as far as the approach
        came in (at most ``RetreatConfig.max_back_m``), then move in joint space to the ready pose. Leaves the
        gripper as it is. Ends in SELECT with no current plan; a stop halts the arm where it is (FAILED,
        "retreat stopped"), and so does a joint limit on the way out or a path to the ready pose that would hit
        the robot itself. Returns whether the arm reached the ready pose; a stop during the trial or since it ended
        keeps the arm where it is (False, no motion) unless ``despite_stop`` (an operator asking for the retreat
        after that stop).

        The gripper: after a grasp (DONE) the closed fingers carry the berry out and open at the ready pose, over
        the harvest bin; after a failure they open first, letting go of whatever they closed on."""
        with self._lock:  # a stop from another thread comes either before (stay put) or after (halt) this
            if self._state not in (State.DONE, State.FAILED):
                raise RuntimeError(f"retreat follows a trial; the pipeline is {self._state.value}")
            if self.q_ready_rad is None:
                raise RuntimeError("no ready pose to retreat to: scan first, or set RetreatConfig.ready_q_rad")
            if self._halted and not despite_stop:
                return False
            self._halted = False
            self._stop.clear()
            holding = self._state == State.DONE
            self._enter(State.RETREAT)
        arm = self.backend.arm
        try:
            if not holding and arm.gripper_closed():
                arm.open_gripper()
            back = self._back_out()
            q = self.backend.arm.joint_state().positions_rad
            path = self.planner.collisions.check_path(q, self.q_ready_rad, leaving=True)
            if not path.free:
                detail = f"the way to the ready pose: {path.pair} would collide"
                raise TrialFailed(FailureCause.PLANNING_FAILURE, detail)
            self._move_to(self.q_ready_rad, "ready pose", self.config.retreat.speed_scale)
            if holding:
                arm.open_gripper()
                self._tick(RELEASE_S)
        except StopRequested:
            self._stop.clear()
            self._halted = True
            self.backend.arm.stop()
            self._enter(State.FAILED, "retreat stopped")
            return False
        except TrialFailed as failure:
            self.backend.arm.stop()
            self._enter(State.FAILED, f"retreat: {failure.detail}")
            return False
        except ArmFault as fault:
            self.backend.arm.stop()
            self._enter(State.FAILED, f"retreat: arm fault: {fault}")
            return False
        except Exception as exc:
            self._failed_midway(exc, "retreat")
            raise
        self.current_plan = None  # executed and left behind: nothing is pending (``plans`` keeps it)
        released = ", fingers opened over the bin" if holding else ""
        self._enter(State.SELECT, f"backed out {back * 100:.0f} cm, at the ready pose{released}")
        return True

    def _back_out(self) -> float:
        """Drive the tip backwards along its optical axis; returns how far it went (m)."""
        cfg = self.config.retreat
        arm, kin = self.backend.arm, self.planner.kinematics
        plan = self.current_plan
        q0 = arm.joint_state().positions_rad
        T0 = kin.fk(q0)
        if plan is None or plan.status != "executed" or plan.T_base_tip is None:
            return 0.0  # the arm never went in
        if float(np.linalg.norm(T0[:3, 3] - plan.p_base_berry_m)) > plan.offset_m + 0.02:
            return 0.0  # not on that approach any more (say, back at the ready pose after a stopped scan)
        distance = min(cfg.max_back_m, float(np.linalg.norm(plan.T_base_tip[:3, 3] - T0[:3, 3])))

        # The servo's self-clearance floor holds on the way out too; a start already below it (the servo stops
        # there) may not get closer.
        floor = min(self.config.servo_self_clearance_m, self.planner.collisions.check(q0).min_distance_m)

        def within_limits(q: FloatArray, done: float) -> None:
            if self._at_workspace_edge(q):
                raise TrialFailed(FailureCause.WORKSPACE_LIMIT, f"a joint limit {done * 100:.0f} cm into backing out")
            too_close = self._self_clearance_failure(q, floor - 1e-4, "backing out", f" ({done * 100:.0f} cm out)")
            if too_close is not None:
                raise too_close

        done = self._drive_tip(T0[:3, 2], distance, -cfg.speed_m_s, within_limits)
        self._tick(0.02)
        return max(done, 0.0)

    def _drive_tip(
        self, axis: FloatArray, distance_m: float, speed_m_s: float, check: Callable[[FloatArray, float], None]
    ) -> float:
        """Drive the tip along its optical axis (forwards for a positive ``speed_m_s``, backwards for a negative one)
        until it has gone ``distance_m`` along ``axis``, slowing over the last centimetres, then stop the arm.
        ``check(q, done_m)`` runs at every control tick before the distance is judged (deadlines, limits).
        Returns how far it went."""
        arm, kin = self.backend.arm, self.planner.kinematics
        sign = 1.0 if speed_m_s > 0 else -1.0
        start = kin.fk(arm.joint_state().positions_rad)[:3, 3]
        while True:
            q = arm.joint_state().positions_rad
            done = sign * float((kin.fk(q)[:3, 3] - start) @ axis)
            check(q, done)
            if done >= distance_m - 1e-3:
                break
            v = min(abs(speed_m_s), max((distance_m - done) * 4.0, 0.005))
            arm.set_tip_velocity(np.array([0.0, 0.0, sign * v, 0.0, 0.0, 0.0]))
            self._show_tip_view()
            self._tick(1.0 / 30.0)
        arm.stop()
        return done

    def _check_deadline(self) -> None:
        if self.backend.clock.now() - self._selected_at() > self.config.trial_timeout_s:
            raise TrialFailed(FailureCause.TIMEOUT, f"over {self.config.trial_timeout_s:.0f} s since selection")

    def _move_to(self, q: FloatArray | None, what: str, speed_scale: float | None = None) -> None:
        assert q is not None
        arm = self.backend.arm
        arm.move_to_joints(q, self.config.planning.speed_scale if speed_scale is None else speed_scale)
        t0 = self.backend.clock.now()
        self._tick(0.02)
        while arm.is_moving():
            self._show_tip_view()
            if self.backend.clock.now() - t0 > self.config.move_timeout_s:
                raise TrialFailed(FailureCause.TIMEOUT, f"the arm did not reach the {what} in time")
            fault = arm.fault()
            if fault:
                raise TrialFailed(FailureCause.COLLISION, f"arm fault on the way to the {what}: {fault}")
            self._tick(0.02)

    def _tip_detections(self, skip_index: int | None = None) -> tuple[list[Detection], int, int, int] | None:
        """The newest tip frame's detections (published with the frame); None if it is ``skip_index`` again."""
        frame = self.backend.tip_camera.latest()
        if frame.index == skip_index:
            return None
        self._tip_image = frame.image
        h, w = frame.image.shape[:2]
        servo = self.config.servo
        # Down to the servo's keep score: the tracked berry's own weak detections keep its track (ServoConfig).
        dets = self.tip_detector.detect(frame.image, threshold=min(servo.keep_score, servo.min_score))
        shown, self._shown_tip_index = self._shown_tip_index == frame.index, frame.index
        if self.events.has_subscribers and not shown:  # the servo's first step looks again at the finder's frame
            boxes = [d.as_list() for d in dets if d.score >= servo.min_score]  # what a new track needs
            self._publish("tip_frame", {"index": frame.index, "image": frame.image, "detections": boxes})
        return dets, w, h, frame.index

    def _show_tip_view(self) -> None:
        """While the arm moves or grasps (no detection needed), pass new tip frames on to whoever watches,
        without boxes (``detections`` None), so a live view never freezes between servo phases."""
        if not (self.config.use_tip_camera and self.events.has_subscribers):
            return
        frame = self.backend.tip_camera.latest()
        if frame.index == self._shown_tip_index:
            return
        self._shown_tip_index = frame.index
        self._publish("tip_frame", {"index": frame.index, "image": frame.image, "detections": None})

    def _find_target(self, plan: ApproachPlan) -> Detection | None:
        """The selected berry in the tip camera within a few frames: the ripe detection nearest to where the
        berry's estimate projects from the current pose (the paper: "if the berry is not detected")."""
        c = self.config.servo
        K = self.backend.tip_camera.intrinsics
        p_tip = self._in_tip_frame(plan.p_base_berry_m)
        if p_tip[2] <= 0:
            return None
        estimate = self.berries.get(plan.berry_id) if plan.berry_id in self.berries else None
        at = _disc_in_tip(K, p_tip, _radius_of(estimate))
        expected = np.asarray(at.center_px)
        period = 1.0 / self.backend.tip_camera.rate_hz
        for _ in range(max(1, round(self.config.search.dwell_s / period))):
            self._tick(period)
            found = self._tip_detections(skip_index=self._shown_tip_index)
            if found is None:  # shown already while the arm arrived: look at the next one
                continue
            dets, w, _, _ = found
            near = [
                (float(np.hypot(*(np.asarray(d.center_px) - expected))), d)
                for d in dets
                if d.score >= c.min_score and d.label in c.track_labels
            ]
            near = [(dist, d) for dist, d in near if dist <= c.acquire_radius * w]
            if c.skip_known_neighbours and near:
                others = self._projected_neighbours(plan, K)
                near = [(dist, d) for dist, d in near if not is_known_neighbour(d, at, others)]
            if near:
                return min(near, key=lambda x: x[0])[1]
        return None

    def _projected_neighbours(self, plan: ApproachPlan, K: Intrinsics) -> list[Expectation]:
        """Where the scanned berries other than the target project in the tip image now, each with its radius plus
        ``ServoConfig.neighbour_margin_m`` (its estimate is off by the base camera's error)."""
        T_tip_base = self._T_tip_base()
        out = []
        for other in self.berries.all():
            if other.id == plan.berry_id:
                continue
            p = T_tip_base[:3, :3] @ other.p_base_m + T_tip_base[:3, 3]
            if p[2] > other.radius_m:
                out.append(_disc_in_tip(K, p, other.radius_m + self.config.servo.neighbour_margin_m))
        return out

    def _search(self, plan: ApproachPlan, outcome: TrialOutcome) -> Detection:
        assert plan.plane is not None and plan.q_rad is not None
        cfg = self.config.search
        t0 = self.backend.clock.now()
        poses = search_poses(
            plan.plane, plan.p_base_berry_m, plan.angle_rad, plan.offset_m, plan.flipped, cfg, plan.roll_rad
        )
        for pose in poses[1:]:  # the first is the initial pose, already seen
            if self.backend.clock.now() - t0 > cfg.budget_s:
                break
            self._check_deadline()
            q_now = self.backend.arm.joint_state().positions_rad
            ik = self.planner.solve_pose(pose.T_base_tip, q_now)
            if not ik.ok or not self.planner.collisions.check_path(q_now, ik.q).free:
                continue
            outcome.search_poses_tried += 1
            self._publish("search_pose", {"label": pose.label, "T_base_tip": np.round(pose.T_base_tip, 5).tolist()})
            self._move_to(ik.q, f"search pose {pose.label}")
            found = self._find_target(plan)
            if found is not None:
                return found
        tried = outcome.search_poses_tried
        raise TrialFailed(FailureCause.OCCLUSION, f"the tip camera did not find the berry from {tried} search poses")

    def _servo(self, outcome: TrialOutcome, target: Detection) -> None:
        cfg = self.config.servo
        arm = self.backend.arm
        K = self.backend.tip_camera.intrinsics
        plan = self.current_plan
        berry = self.berries.get(plan.berry_id) if plan is not None and plan.berry_id in self.berries else None
        servo = Servo(cfg, focal_px=K.fx_px, diameter_m=None if berry is None else 2.0 * berry.radius_m)
        servo.lock(target)
        period = 1.0 / self.backend.tip_camera.rate_hz  # one step per tip frame
        last_index = -1
        while True:
            self._check_deadline()
            found = self._tip_detections(skip_index=last_index)
            if found is None:  # no new frame yet
                self._tick(period / 4)
                continue
            dets, w, h, last_index = found
            outcome.servo_frames += 1
            expected = self._expected_in_tip(K, plan, berry) if servo.lost_s > 0 else None
            cmd = servo.step(dets, w, h, period, refine=partial(refine_to_disc, self._tip_image), expected=expected)
            self._publish(
                "servo",
                {
                    "phase": cmd.phase.value,
                    "error": None if cmd.error is None else [round(float(e), 4) for e in cmd.error],
                    "box_fraction": round(cmd.box_fraction, 4),
                    "target": None if cmd.target is None else cmd.target.as_list(),
                },
            )
            if servo.finished:
                arm.stop()
                outcome.t_stop_s = self.backend.clock.now()
                if cmd.phase == ServoPhase.LOST:
                    raise TrialFailed(FailureCause.OCCLUSION, "lost the berry and creeping did not find it again")
                return
            q = arm.joint_state().positions_rad
            if self._at_workspace_edge(q):
                arm.stop()
                raise TrialFailed(FailureCause.WORKSPACE_LIMIT, "the servo drove the arm to its joint limits")
            gain = self.planner.kinematics.translation_joint_gain(q)
            if gain > self.config.servo_max_joint_gain:
                arm.stop()
                outcome.t_stop_s = self.backend.clock.now()
                if servo.last_fraction >= cfg.near_box_fraction * servo.size_scale:
                    return  # the berry is just ahead, as when it is lost that close: grasp here
                raise TrialFailed(
                    FailureCause.WORKSPACE_LIMIT,
                    f"the servo brought the arm near a singularity (joint gain {gain:.0f} rad/m)",
                )
            too_close = self._self_clearance_failure(q, self.config.servo_self_clearance_m, "the servo")
            if too_close is not None:
                arm.stop()
                raise too_close
            arm.set_tip_velocity(cmd.twist_tip)
            self._tick(period)

    def _T_tip_base(self) -> FloatArray:
        """The base frame in the tip camera's frame at the arm's pose now."""
        T_base_tip = self.planner.kinematics.fk(self.backend.arm.joint_state().positions_rad)
        return np.asarray(np.linalg.inv(T_base_tip), float)

    def _in_tip_frame(self, p_base_m: FloatArray) -> FloatArray:
        """A base-frame point in the tip camera's frame at the arm's pose now."""
        return (self._T_tip_base() @ np.append(p_base_m, 1.0))[:3]

    def _expected_in_tip(
        self, K: Intrinsics, plan: ApproachPlan | None, berry: BerryEstimate | None
    ) -> Expectation | None:
        """Where the selected berry's estimate projects in the tip image from the arm's pose now."""
        if plan is None:
            return None
        p_tip = self._in_tip_frame(plan.p_base_berry_m)
        if p_tip[2] <= 0.01:
            return None
        return _disc_in_tip(K, p_tip, _radius_of(berry) + self.config.servo.reacquire_margin_m)

    def _at_workspace_edge(self, q: FloatArray) -> bool:
        """A joint within ``joint_margin_rad`` of its limit, or the arm near a singularity."""
        return not self.planner.kinematics.within_limits(q, -self.config.joint_margin_rad) or self._near_singular(q)

    def _self_clearance_failure(self, q: FloatArray, floor_m: float, doing: str, where: str = "") -> TrialFailed | None:
        """The failure to raise when the arm's own parts (or the base) are closer than ``floor_m`` at ``q``."""
        near = self.planner.collisions.check(q)
        if near.min_distance_m >= floor_m:
            return None
        a, b = near.pair or ("?", "?")
        detail = f"{doing} brought {a} within {near.min_distance_m * 1000:.0f} mm of {b}{where}"
        return TrialFailed(FailureCause.WORKSPACE_LIMIT, detail)

    def _near_singular(self, q: FloatArray) -> bool:
        J = self.planner.kinematics.jacobian(q)[:3]
        return math.sqrt(max(float(np.linalg.det(J @ J.T)), 0.0)) < self.config.min_manipulability

    def _straight_in(self, plan: ApproachPlan) -> None:
        """Depth-only: drive the tip straight along the approach line until the estimate is at the grasp centre."""
        assert plan.T_base_tip is not None
        distance = plan.offset_m - self.planner.grasp_back_m
        self._drive_tip(
            plan.T_base_tip[:3, 2], distance, self.config.straight_speed_m_s, lambda q, done: self._check_deadline()
        )
        self._tick(0.05)

    def _grasp(self) -> None:
        arm = self.backend.arm
        self._tick(0.02)  # let the arm settle from the stop
        while arm.is_moving():
            self._show_tip_view()
            self._tick(0.01)
        arm.close_gripper()
        t0 = self.backend.clock.now()
        while not arm.gripper_closed():
            self._show_tip_view()
            if self.backend.clock.now() - t0 > self.config.grasp_timeout_s:
                raise TrialFailed(FailureCause.TIMEOUT, "the gripper did not close")
            self._tick(0.02)


def _radius_of(berry: BerryEstimate | None) -> float:
    """The berry's radius as the scan measured it, else a typical cherry tomato's."""
    return berry.radius_m if berry is not None else DEFAULT_RADIUS_M


def _disc_in_tip(K: Intrinsics, p_tip_m: FloatArray, radius_m: float) -> Expectation:
    """Where a sphere at ``p_tip_m`` (tip camera frame, in front of it) appears in the tip image, and how large."""
    u, v = project(K, np.asarray(p_tip_m, float)[None])[0]
    return Expectation((float(u), float(v)), K.fx_px * radius_m / float(p_tip_m[2]))

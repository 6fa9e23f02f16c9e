"""The Detect2Grasp state machine on test doubles (tests/doubles.py): flow, approval, search, stop everywhere."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from robot.calibration import load as load_calibration
from robot.collision import CollisionModel
from robot.events import Event
from robot.kinematics import ArmKinematics
from robot.pipeline import Pipeline, PipelineConfig
from robot.planning import Planner
from robot.states import ACTIVE, TRANSITIONS, IllegalTransition, State, allowed_from, check_transition
from tests.doubles import fake_robot

BERRY = np.array([0.05, 0.48, 0.55])
"""In the fruit zone, in front of the arm, inside the calibration."""


def make(kin: ArmKinematics, mode: str = "autonomous", p_berry: np.ndarray = BERRY):
    backend, world, det, tip_det = fake_robot(kin, p_berry)
    planner = Planner(kin, load_calibration(), CollisionModel.from_urdf(kin.model))
    pipe = Pipeline(backend, det, planner, PipelineConfig(mode=mode), tip_detector=tip_det)
    return pipe, world


def states_of(events: list[Event]) -> list[str]:
    return [e.data["state"] for e in events if e.kind == "state"]


def test_berry_map_merges_views_keeping_the_best_score_and_counting_the_views() -> None:
    """Three views of one berry (scores 0.6, 0.7, 0.5; a noisy-or would read 0.94) and one of a neighbour 2 cm off:
    the berry keeps its id, the inverse-variance mean of its positions, its best score and a count of 3 views."""
    from robot.scan import BerryMap

    berries = BerryMap()
    p = np.array([0.05, 0.48, 0.55])
    first = berries.add(p, 0.004, 0.6, True, 0.012)
    berries.add(p + np.array([0.004, 0, 0]), 0.002, 0.7, True, 0.012)
    merged = berries.add(p - np.array([0.002, 0, 0]), 0.004, 0.5, False, 0.012)
    neighbour = berries.add(p + np.array([0.0, 0.02, 0]), 0.004, 0.9, True, 0.012)
    assert merged is first and merged.id == "b1" and neighbour.id == "b2" and len(berries) == 2
    assert merged.confidence == pytest.approx(0.7) and merged.n_views == 3
    assert merged.ripe  # votes 0.6 + 0.7 - 0.5
    weights = np.array([1 / 0.004**2, 1 / 0.002**2, 1 / 0.004**2])
    xs = np.array([0.05, 0.054, 0.048])
    assert merged.p_base_m[0] == pytest.approx(float((weights * xs).sum() / weights.sum()))
    assert neighbour.confidence == pytest.approx(0.9) and neighbour.n_views == 1


def test_table_covers_every_state_and_failed_is_reachable_from_every_working_state() -> None:
    assert set(TRANSITIONS) == set(State)
    for s in State:
        if s not in (State.DONE, State.FAILED):
            assert State.FAILED in allowed_from(s)
    with pytest.raises(IllegalTransition, match="cannot go from idle to servo"):
        check_transition(State.IDLE, State.SERVO)


def test_autonomous_flow_reaches_the_berry(kin: ArmKinematics) -> None:
    pipe, world = make(kin)
    events: list[Event] = []
    pipe.events.subscribe(events.append)
    berries = pipe.scan()
    assert len(berries) == 1
    assert np.linalg.norm(berries[0].p_base_m - BERRY) < 0.01
    outcome = pipe.harvest(berries[0].id)
    assert outcome.reached, outcome.detail
    assert states_of(events) == [
        "scan", "select", "plan", "await_approval", "move_to_approach", "servo", "grasp", "done",
    ]  # fmt: skip
    assert outcome.time_to_reach_s is not None and 0 < outcome.time_to_reach_s < 20
    # The servo stopped with the berry where the fingers hold it: ~33 mm in front of the tip camera.
    p_tip = np.linalg.inv(world.T_base_tip()) @ np.append(BERRY, 1.0)
    assert abs(p_tip[0]) < 0.006 and abs(p_tip[1]) < 0.006
    assert 0.02 < p_tip[2] < 0.05
    assert world.gripper_closed
    assert any(e.kind == "outcome" and e.data["reached"] for e in events)


def test_the_servo_stops_before_the_arm_comes_too_close_to_itself(kin: ArmKinematics) -> None:
    """The servo's motions follow no checked plan: it stops once the arm's own parts (or the base) come within
    ``servo_self_clearance_m``. The distance it reports is the collision model's, at the stop."""
    pipe, world = make(kin)
    (berry,) = pipe.scan()
    clearance = pipe.planner.collisions.check(world.q).min_distance_m  # at the ready pose: well clear
    pipe.config = replace(pipe.config, servo_self_clearance_m=clearance + 0.5)  # so any pose is too close
    outcome = pipe.harvest(berry.id)
    assert not outcome.reached and outcome.cause == "workspace_limit"
    assert "the servo brought" in outcome.detail and outcome.servo_frames == 1
    assert pipe.state == State.FAILED and world.motion is None


def test_the_servo_stops_near_a_singularity_and_grasps_only_a_berry_already_close(kin: ArmKinematics) -> None:
    """Near a singularity the arm cannot follow the servo's fixed-orientation commands: with the gain limit below
    any pose's, the first tick stops the arm; the berry, still far, is not grasped: a named workspace limit."""
    pipe, world = make(kin)
    (berry,) = pipe.scan()
    pipe.config = replace(pipe.config, servo_max_joint_gain=1.0)
    outcome = pipe.harvest(berry.id)
    assert not outcome.reached and outcome.cause == "workspace_limit"
    assert "near a singularity" in outcome.detail and outcome.servo_frames == 1
    assert world.motion is None and not world.gripper_closed
    # A berry that already fills the near share of the image is taken to be between the fingers: closed on.
    pipe, world = make(kin)
    (berry,) = pipe.scan()
    servo = replace(pipe.config.servo, near_box_fraction=0.0)
    pipe.config = replace(pipe.config, servo_max_joint_gain=1.0, servo=servo)
    outcome = pipe.harvest(berry.id)
    assert outcome.reached and outcome.servo_frames == 1 and world.gripper_closed


def test_tip_view_stays_live_while_the_arm_moves_and_grasps(kin: ArmKinematics) -> None:
    """Someone watching gets every tip frame of a trial: with the servo's boxes while servoing, without boxes
    (None, never stale ones) while moving to the approach pose."""
    pipe, _ = make(kin)
    berries = pipe.scan()
    seen: list[tuple[str, int, bool]] = []
    pipe.events.subscribe(
        lambda e: (
            seen.append((pipe.state.value, e.data["index"], e.data["detections"] is None))
            if e.kind == "tip_frame"
            else None
        )
    )
    assert pipe.harvest(berries[0].id).reached
    by_state = {s: [no_boxes for st, _, no_boxes in seen if st == s] for s in ("move_to_approach", "servo", "grasp")}
    moving = by_state["move_to_approach"]  # on the way (no boxes), then looking for the berry on arrival (boxes)
    assert moving[0] and sum(moving) >= 5 and moving == sorted(moving, reverse=True)
    assert all(by_state["grasp"])  # the double's gripper closes at once; the simulator's takes a few frames
    assert by_state["servo"] and not any(by_state["servo"])
    indices = [i for _, i, _ in seen]
    assert indices == sorted(set(indices))  # each frame once, in order
    assert indices[-1] - indices[0] + 1 - len(indices) <= 0.1 * len(indices)  # hardly a frame missed


def test_supervised_mode_waits_for_approval_and_reject_goes_back_to_select(kin: ArmKinematics) -> None:
    pipe, world = make(kin, mode="supervised")
    (berry,) = pipe.scan()
    with pytest.raises(RuntimeError, match="autonomous"):
        pipe.harvest(berry.id)
    plan = pipe.select(berry.id)
    assert plan.status == "proposed" and pipe.state == State.AWAIT_APPROVAL
    q_before = world.q.copy()
    pipe.reject(plan.id)
    assert pipe.state == State.SELECT and plan.status == "rejected"
    np.testing.assert_array_equal(world.q, q_before)  # nothing moved without approval
    plan2 = pipe.select(berry.id)
    with pytest.raises(RuntimeError, match="not awaiting approval"):
        pipe.approve(plan.id)
    assert pipe.approve(plan2.id).reached


def test_unknown_berry_and_unreachable_target(kin: ArmKinematics) -> None:
    pipe, _ = make(kin, p_berry=np.array([0.10, 1.20, 0.50]))  # far beyond the arm
    berries = pipe.scan()
    with pytest.raises(KeyError, match="no berry 'nope'"):
        pipe.select("nope")
    outcome = pipe.harvest(berries[0].id)
    assert not outcome.reached and outcome.cause == "workspace_limit"
    assert pipe.state == State.FAILED


def test_search_turns_until_the_tip_camera_sees_the_berry(kin: ArmKinematics) -> None:
    pipe, world = make(kin)
    (berry,) = pipe.scan()
    seen: list[str] = []

    def unhide(e: Event) -> None:  # a leaf hides the berry from the initial pose and the first turn
        if e.kind == "search_pose":
            seen.append(e.data["label"])
            world.tip_visible = len(seen) >= 2

    pipe.events.subscribe(unhide)
    world.tip_visible = False
    outcome = pipe.harvest(berry.id)
    assert seen[:2] == ["initial/left", "initial/right"]
    assert outcome.search_poses_tried == 2
    assert outcome.reached, outcome.detail


def test_search_gives_up_as_occlusion(kin: ArmKinematics) -> None:
    pipe, world = make(kin)
    (berry,) = pipe.scan()
    world.tip_visible = False
    outcome = pipe.harvest(berry.id)
    assert not outcome.reached and outcome.cause == "occlusion"
    assert outcome.search_poses_tried >= 5


@pytest.mark.parametrize("state", sorted(ACTIVE, key=lambda s: s.value))
def test_stop_in_every_active_state_halts_within_a_tick_and_aborts(kin: ArmKinematics, state: State) -> None:
    pipe, world = make(kin)
    entered: list[float] = []

    def stop_on_entry(e: Event) -> None:
        if e.kind == "state" and e.data["state"] == state.value and not entered:
            entered.append(world.time_s)
            pipe.stop()

    if state == State.SCAN:
        pipe.events.subscribe(stop_on_entry)
        pipe.scan()
        assert pipe.state == State.FAILED
    elif state == State.RETREAT:  # after the trial: the arm halts where it is
        (berry,) = pipe.scan()
        assert pipe.harvest(berry.id).reached
        pipe.events.subscribe(stop_on_entry)
        pipe.retreat()
        assert pipe.state == State.FAILED
    else:
        (berry,) = pipe.scan()
        world.tip_visible = state != State.SEARCH  # hidden berry: the pipeline searches
        pipe.events.subscribe(stop_on_entry)
        outcome = pipe.harvest(berry.id)
        assert outcome.cause == "aborted", outcome
        assert pipe.state == State.FAILED
    assert entered, f"never entered {state.value}"
    assert world.stop_calls and world.stop_calls[0] - entered[0] <= 1.0 / 30.0
    assert world.motion is None and world.twist is None


@pytest.mark.parametrize("state", [State.IDLE, State.SELECT, State.AWAIT_APPROVAL, State.DONE, State.FAILED])
def test_stop_in_every_resting_state_halts_the_arm(kin: ArmKinematics, state: State) -> None:
    pipe, world = make(kin, mode="autonomous" if state in (State.DONE,) else "supervised")
    if state != State.IDLE:
        (berry,) = pipe.scan()
    if state == State.AWAIT_APPROVAL:
        pipe.select(berry.id)
    if state == State.DONE:
        pipe.harvest(berry.id)
    if state == State.FAILED:
        world.tip_visible = False
        pipe.approve(pipe.select(berry.id).id)
    assert pipe.state == state
    n = len(world.stop_calls)
    pipe.stop()
    assert len(world.stop_calls) == n + 1
    assert pipe.state == (State.IDLE if state == State.AWAIT_APPROVAL else state)
    # The pipeline is usable again afterwards.
    assert pipe.scan()


def test_retreat_backs_out_along_the_line_of_sight_then_returns_to_the_scan_pose(kin: ArmKinematics) -> None:
    pipe, world = make(kin)
    q_scan = world.q.copy()
    (berry,) = pipe.scan()
    with pytest.raises(RuntimeError, match="retreat follows a trial"):
        pipe.retreat()
    assert pipe.harvest(berry.id).reached
    T_stop = world.T_base_tip()
    plan = pipe.current_plan
    assert plan is not None and plan.T_base_tip is not None
    tips: list[np.ndarray] = []
    events: list[Event] = []
    pipe.events.subscribe(events.append)
    pipe.events.subscribe(lambda e: tips.append(world.T_base_tip()[:3, 3].copy()) if e.kind == "tip_frame" else None)
    pipe.retreat()
    assert states_of(events) == ["retreat", "select"]
    np.testing.assert_allclose(world.q, q_scan, atol=1e-3)
    # Backing out: along the tip's optical axis at the stop, as far as the approach came in.
    axis = T_stop[:3, 2]
    back = [float((T_stop[:3, 3] - p) @ axis) for p in tips]
    off_line = [float(np.linalg.norm(T_stop[:3, 3] - back_m * axis - p)) for p, back_m in zip(tips, back, strict=True)]
    went_in = float(np.linalg.norm(plan.T_base_tip[:3, 3] - T_stop[:3, 3]))
    out = next(k for k, b in enumerate(back) if b >= went_in - 0.002)  # then the joint motion to the ready pose
    assert out >= 10 and max(off_line[:out]) < 0.002
    assert pipe.state == State.SELECT
    assert pipe.current_plan is None and pipe.plans[plan.id].status == "executed"  # nothing left pending
    # A retreat from the ready pose (after a stopped scan, say) does not back out again.
    unsubscribe = pipe.events.subscribe(
        lambda e: pipe.stop() if e.kind == "state" and e.data["state"] == "scan" else None
    )
    pipe.scan()
    assert pipe.state == State.FAILED
    assert pipe.retreat() is True
    np.testing.assert_allclose(world.q, q_scan, atol=1e-3)
    # The pipeline takes the next target from there.
    unsubscribe()
    assert pipe.select(berry.id).ok


def test_the_gripper_carries_a_grasp_out_and_lets_go_of_a_failed_one_first(kin: ArmKinematics) -> None:
    pipe, world = make(kin)
    events: list[Event] = []
    closed_while_moving: list[bool] = []  # the gripper at each tip frame
    closed_at_move: list[bool] = []  # the gripper as each move to an approach pose begins

    def watch(e: Event) -> None:
        events.append(e)
        if e.kind == "tip_frame":
            closed_while_moving.append(world.gripper_closed)
        if e.kind == "state" and e.data["state"] == "move_to_approach":
            closed_at_move.append(world.gripper_closed)

    pipe.events.subscribe(watch)
    (berry,) = pipe.scan()
    assert pipe.harvest(berry.id).reached and world.gripper_closed
    closed_while_moving.clear()
    assert pipe.retreat() is True
    assert closed_while_moving and all(closed_while_moving)  # closed all the way out (the berry with it) ...
    assert not world.gripper_closed  # ... and open at the ready pose, over the bin
    assert "fingers opened over the bin" in events[-1].data["detail"]
    # A failed trial: the fingers open before the arm moves out.
    world.tip_visible = False
    pipe.approve(pipe.select(berry.id).id)
    assert pipe.state == State.FAILED
    world.gripper_closed = True  # say a grasp closed on a leaf
    closed_while_moving.clear()
    assert pipe.retreat() is True
    assert closed_while_moving and not any(closed_while_moving)
    # A new trial starts with open fingers.
    world.gripper_closed, world.tip_visible = True, True
    closed_at_move.clear()
    assert pipe.approve(pipe.select(berry.id).id).reached
    assert closed_at_move == [False]


def test_backing_out_keeps_the_servos_self_clearance(kin: ArmKinematics, monkeypatch: pytest.MonkeyPatch) -> None:
    """Should backing out bring the arm closer to itself than the servo may (5 mm), it halts there and says so."""
    from robot.collision import CollisionReport

    pipe, world = make(kin)
    (berry,) = pipe.scan()
    assert pipe.harvest(berry.id).reached
    p_stop = world.T_base_tip()[:3, 3].copy()

    def shrinking(q: np.ndarray, q_other: dict[str, float] | None = None) -> CollisionReport:
        out = float(np.linalg.norm(kin.fk(q)[:3, 3] - p_stop))  # 1 cm out: 4 mm left, and less beyond
        return CollisionReport(True, 0.014 - out, ("link3", "link_base"))

    monkeypatch.setattr(pipe.planner.collisions, "check", shrinking)
    events: list[Event] = []
    pipe.events.subscribe(events.append)
    assert pipe.retreat() is False
    assert pipe.state == State.FAILED
    assert "backing out brought link3 within" in [e for e in events if e.kind == "state"][-1].data["detail"]
    assert world.motion is None and world.twist is None  # halted
    out = float(np.linalg.norm(world.T_base_tip()[:3, 3] - p_stop))
    assert 0.008 < out < 0.015


def test_a_stop_between_the_trial_and_the_retreat_keeps_the_arm_where_it_is(kin: ArmKinematics) -> None:
    pipe, world = make(kin)
    (berry,) = pipe.scan()
    assert pipe.harvest(berry.id).reached
    q_stop = world.q.copy()
    pipe.stop()  # an operator's stop that lands before the console starts the retreat
    assert pipe.retreat() is False
    assert pipe.state == State.DONE
    np.testing.assert_array_equal(world.q, q_stop)
    assert pipe.harvest(berry.id).reached  # a new selection lifts the hold
    assert pipe.retreat() is True and pipe.state == State.SELECT


def test_depth_only_goes_straight_to_the_estimate(kin: ArmKinematics) -> None:
    backend, world, det, _tip_det = fake_robot(kin, BERRY)
    planner = Planner(kin, load_calibration(), CollisionModel.from_urdf(kin.model))
    pipe = Pipeline(backend, det, planner, PipelineConfig(mode="autonomous", use_tip_camera=False))
    (berry,) = pipe.scan()
    outcome = pipe.harvest(berry.id)
    assert outcome.reached
    T_grasp = ArmKinematics(kin.model, tool_frame="grasp_center").fk(world.q)
    assert np.linalg.norm(T_grasp[:3, 3] - berry.p_base_m) < 0.005
    assert math.isclose(outcome.servo_frames, 0)


def test_a_known_neighbour_covers_its_radius_plus_the_estimate_margin(kin: ArmKinematics) -> None:
    """Another scanned berry's estimate is off by the base camera's error, as the target's is: the disc a tip
    detection must sit on to be that neighbour is its projected radius plus ``neighbour_margin_m`` (a 0.5 px miss
    of the bare radius once handed `light_13x` seed 1's trial 2 to a neighbour)."""
    from types import SimpleNamespace

    pipe, world = make(kin)
    [target] = pipe.scan()
    pipe.harvest(target.id)  # leaves the tip camera before the berry, looking at it
    p_other = target.p_base_m + np.array([0.03, 0.0, 0.0])
    pipe.berries.add(p_other, 0.004, 0.9, True, 0.012)
    z = (np.linalg.inv(world.T_base_tip()) @ np.append(p_other, 1.0))[2]
    K = pipe.backend.tip_camera.intrinsics
    plan = SimpleNamespace(berry_id=target.id)
    [disc] = pipe._projected_neighbours(plan, K)  # type: ignore[arg-type]
    margin = pipe.config.servo.neighbour_margin_m
    assert margin == pytest.approx(0.008)
    assert disc.radius_px == pytest.approx(K.fx_px * (0.012 + margin) / z)
    pipe.config = replace(pipe.config, servo=replace(pipe.config.servo, neighbour_margin_m=0.0))
    [bare] = pipe._projected_neighbours(plan, K)  # type: ignore[arg-type]
    assert bare.center_px == disc.center_px and bare.radius_px == pytest.approx(K.fx_px * 0.012 / z)


@pytest.mark.parametrize("error", ["ArmFault", "HardwareUnavailable"])
def test_an_arm_that_refuses_or_stops_answering_ends_the_trial_and_the_retreat_cleanly(
    kin: ArmKinematics, monkeypatch: pytest.MonkeyPatch, error: str
) -> None:
    """A real arm's adapter raises ArmFault when its controller refuses a command (robot/hardware/lite6.py): the
    trial ends FAILED with the fault named, and the console can still back the arm out. Any other robot error (the
    simulator's process gone, a device that stopped answering) reaches the caller, but the pipeline leaves the step
    for FAILED all the same: a later retreat or scan is not refused as an illegal transition from the step it was
    in (it stayed in servo before)."""
    from robot import errors

    exc = getattr(errors, error)
    pipe, world = make(kin)
    (berry,) = pipe.scan()
    arm = pipe.backend.arm
    twist, move = arm.set_tip_velocity, arm.move_to_joints

    def fail(_: np.ndarray) -> None:
        raise exc("the Lite 6 refused to take a joint velocity (SDK code 9)")

    monkeypatch.setattr(arm, "set_tip_velocity", fail)
    if exc is errors.ArmFault:
        outcome = pipe.harvest(berry.id)
        assert not outcome.reached and outcome.cause == "collision"
        assert "arm fault: the Lite 6 refused" in outcome.detail
    else:
        with pytest.raises(exc):
            pipe.harvest(berry.id)
    assert pipe.state == State.FAILED and world.stop_calls
    monkeypatch.setattr(arm, "set_tip_velocity", twist)
    monkeypatch.setattr(arm, "move_to_joints", lambda q, speed_scale=1.0: fail(q))
    events: list[Event] = []
    pipe.events.subscribe(events.append)
    if exc is errors.ArmFault:
        assert not pipe.retreat()  # the way back refused too: it says so and stays put
    else:
        with pytest.raises(exc):
            pipe.retreat()
    assert pipe.state == State.FAILED
    said = "retreat: arm fault" if exc is errors.ArmFault else "retreat ended by an error: the Lite 6 refused"
    assert any(e.kind == "state" and said in str(e.data) for e in events)
    monkeypatch.setattr(arm, "move_to_joints", move)
    assert pipe.retreat(despite_stop=True) and pipe.state == State.SELECT
    assert pipe.scan()  # and the robot works on

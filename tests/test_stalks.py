"""Stalks implied by the scan's berries, and the planner keeping the arm off them."""

from __future__ import annotations

import numpy as np
import pytest

from robot.calibration import load as load_calibration
from robot.collision import Capsule, CollisionModel, _segment_distance, joint_path
from robot.kinematics import ArmKinematics
from robot.planning import Planner, PlanningConfig
from robot.stalks import ARM_LINKS, Stalks, arm_clearance_m, stalks_above

BERRY = np.array([0.05, 0.48, 0.55])  # as in tests/test_planning.py: in front of the arm, inside the calibration
CAMERA = np.array([0.0, 0.0, 0.6])
Q0 = np.array([1.57079633, -0.7, 0.6, 0.0, 1.3, 0.0])


@pytest.fixture(scope="module")
def collisions(kin: ArmKinematics) -> CollisionModel:
    return CollisionModel.from_urdf(kin.model)


def planner(kin: ArmKinematics, collisions: CollisionModel, **config: float | bool) -> Planner:
    return Planner(kin, load_calibration(), collisions, PlanningConfig(**config))  # type: ignore[arg-type]


def test_each_berry_away_from_the_target_stands_for_a_stalk_above_it() -> None:
    target = np.array([0.0, 0.5, 0.5])
    berries = list(target + np.array([[0.03, 0.0, 0.0], [0.0, 0.0, -0.12], [0.09, -0.02, 0.01]]))
    stalks = stalks_above(berries, target, rise_m=0.035, radius_m=0.004, exclude_within_m=0.05)
    assert len(stalks) == 2  # the neighbour 3 cm away is on the target's own truss
    np.testing.assert_allclose(stalks.p0_m, [berries[1], berries[2]])
    np.testing.assert_allclose(stalks.p1_m - stalks.p0_m, [[0, 0, 0.035]] * 2)
    assert len(stalks_above([], target, 0.035, 0.004, 0.05)) == 0


def test_capsule_ends_follow_the_link_poses(collisions: CollisionModel) -> None:
    rng = np.random.default_rng(3)
    Q = Q0 + rng.uniform(-0.5, 0.5, (5, 6))
    for capsule, a, b in collisions.capsule_ends_many(Q, links=ARM_LINKS):
        assert capsule.link in ARM_LINKS
        for q, a_q, b_q in zip(Q, a, b, strict=True):
            T = collisions.link_poses(q)[capsule.link]
            np.testing.assert_allclose(a_q, T[:3, :3] @ capsule.a_m + T[:3, 3], atol=1e-12)
            np.testing.assert_allclose(b_q, T[:3, :3] @ capsule.b_m + T[:3, 3], atol=1e-12)


def test_arm_clearance_is_the_smallest_surface_gap_over_the_path(collisions: CollisionModel) -> None:
    rng = np.random.default_rng(7)
    p0 = rng.uniform([-0.2, 0.3, 0.3], [0.2, 0.6, 0.7], (6, 3))
    stalks = Stalks(p0, p0 + np.array([0.0, 0.0, 0.035]), 0.004)
    Q = joint_path(Q0, Q0 + np.array([0.4, 0.5, -0.3, 0.2, -0.4, 0.3]), 0.1)

    def ends(q: np.ndarray, c: Capsule) -> tuple[np.ndarray, np.ndarray]:
        T = collisions.link_poses(q)[c.link]
        return T[:3, :3] @ c.a_m + T[:3, 3], T[:3, :3] @ c.b_m + T[:3, 3]

    expected = min(
        _segment_distance(*ends(q, c), a, b) - c.radius_m - stalks.radius_m
        for q in Q
        for c in collisions.capsules
        if c.link in ARM_LINKS
        for a, b in zip(stalks.p0_m, stalks.p1_m, strict=True)
    )
    assert arm_clearance_m(collisions, Q, stalks) == pytest.approx(expected, abs=1e-12)
    assert arm_clearance_m(collisions, Q, Stalks(np.zeros((0, 3)), np.zeros((0, 3)), 0.004)) == np.inf


def test_joint_path_samples_every_joint_finely_enough() -> None:
    Q = joint_path(Q0, Q0 + np.array([0.0, 0.23, 0.0, -0.1, 0.0, 0.0]), 0.05)
    np.testing.assert_allclose(Q[[0, -1]], [Q0, Q0 + np.array([0.0, 0.23, 0.0, -0.1, 0.0, 0.0])])
    assert np.max(np.abs(np.diff(Q, axis=0))) <= 0.05 + 1e-12


def test_the_planner_passes_over_a_candidate_through_a_stalk(kin: ArmKinematics, collisions: CollisionModel) -> None:
    plain = planner(kin, collisions).plan("b", BERRY, CAMERA, Q0)
    assert plain.ok and plain.q_rad is not None and plain.q_grasp_rad is not None
    # A berry whose stalk runs through the wrist of the first candidate at its initial pose.
    wrist = next(iter(collisions.capsule_ends_many(plain.q_rad, links=("link6",))))
    p_wrist = (wrist[1][0] + wrist[2][0]) / 2
    other = p_wrist - np.array([0.0, 0.0, 0.02])
    assert np.linalg.norm(other - BERRY) > 0.05
    avoiding = planner(kin, collisions).plan("b", BERRY, CAMERA, Q0, known_berries_m=np.array([other]))
    assert avoiding.ok and avoiding.q_rad is not None and avoiding.q_grasp_rad is not None
    assert (avoiding.angle_rad, avoiding.flipped, avoiding.detail) != (plain.angle_rad, plain.flipped, plain.detail)
    stalk = stalks_above([other], BERRY, 0.035, 0.004, 0.05)
    move, line = joint_path(Q0, avoiding.q_rad, 0.05), joint_path(avoiding.q_rad, avoiding.q_grasp_rad, 0.02)
    path = np.concatenate([move, line])
    assert arm_clearance_m(collisions, path, stalk) >= PlanningConfig().stalk_margin_m
    shown = avoiding.as_dict()  # for the viewer: the stalk kept clear of
    assert shown["clear_of_stalks"] is True
    np.testing.assert_allclose(shown["stalks_m"], [[other, other + np.array([0.0, 0.0, 0.035])]], atol=1e-5)
    assert plain.as_dict()["stalks_m"] is None
    # Turned off, the stalk changes nothing.
    off = planner(kin, collisions, avoid_stalks=False).plan("b", BERRY, CAMERA, Q0, known_berries_m=np.array([other]))
    np.testing.assert_allclose(off.q_rad, plain.q_rad)


def test_when_every_candidate_passes_a_stalk_the_usual_one_stands_and_says_so(
    kin: ArmKinematics, collisions: CollisionModel
) -> None:
    plain = planner(kin, collisions).plan("b", BERRY, CAMERA, Q0)
    # Stalks so thick that every approach to the berry passes one.
    everywhere = planner(kin, collisions, stalk_radius_m=0.3)
    plan = everywhere.plan("b", BERRY, CAMERA, Q0, known_berries_m=np.array([BERRY + np.array([0.0, -0.1, 0.0])]))
    assert plan.ok and "near a scanned berry's stalk (every candidate is)" in plan.detail
    assert plan.clear_of_stalks is False
    assert (plan.angle_rad, plan.flipped) == (plain.angle_rad, plain.flipped)
    np.testing.assert_allclose(plan.q_rad, plain.q_rad)


def test_a_rolled_gripper_is_tried_when_every_level_candidate_passes_a_stalk(
    kin: ArmKinematics, collisions: CollisionModel
) -> None:
    few = {"angle_alternatives_rad": (), "yaw_alternatives_rad": ()}  # only the calibrated angle, either flip
    rolls = PlanningConfig().roll_alternatives_rad
    assert rolls and all(0 < abs(r) < np.pi / 2 for r in rolls)  # partly rolled, never fingers top and bottom
    plain = planner(kin, collisions, **few).plan("b", BERRY, CAMERA, Q0)  # type: ignore[arg-type]
    assert plain.ok and plain.q_rad is not None and plain.roll_rad == 0.0
    # Berries whose stalks run through the wrist of each level candidate (either flip) at its initial pose.
    level_only = planner(kin, collisions, **few, roll_alternatives_rad=())  # type: ignore[arg-type]
    known = np.zeros((0, 3))
    level = plain
    while level.clear_of_stalks is not False:
        assert level.q_rad is not None and len(known) < 2
        wrist = next(iter(collisions.capsule_ends_many(level.q_rad, links=("link6",))))
        known = np.vstack([known, (wrist[1][0] + wrist[2][0]) / 2 - np.array([0.0, 0.0, 0.02])])
        level = level_only.plan("b", BERRY, CAMERA, Q0, known_berries_m=known)
    assert np.all(np.linalg.norm(known - BERRY, axis=1) > 0.05)
    rolled = planner(kin, collisions, **few)  # type: ignore[arg-type]
    plan = rolled.plan("b", BERRY, CAMERA, Q0, known_berries_m=known)
    assert plan.ok and plan.q_rad is not None and plan.q_grasp_rad is not None
    assert plan.clear_of_stalks is True and plan.roll_rad in rolls and "gripper rolled" in plan.detail
    assert plan.as_dict()["roll_rad"] == pytest.approx(plan.roll_rad, abs=1e-5)
    # The approach line is the level one's; the gripper is turned about it.
    assert plan.T_base_tip is not None and plain.T_base_tip is not None
    np.testing.assert_allclose(plan.T_base_tip[:3, 2:], plain.T_base_tip[:3, 2:], atol=1e-9)
    reached = kin.fk(plan.q_rad)  # within the IK's tolerances (0.1 mm, 1 mrad)
    np.testing.assert_allclose(reached[:3, 3], plan.T_base_tip[:3, 3], atol=2e-4)
    np.testing.assert_allclose(reached[:3, :3], plan.T_base_tip[:3, :3], atol=2e-3)
    stalk = stalks_above(known, BERRY, 0.035, 0.004, 0.05)
    path = np.concatenate([joint_path(Q0, plan.q_rad, 0.05), joint_path(plan.q_rad, plan.q_grasp_rad, 0.02)])
    assert arm_clearance_m(collisions, path, stalk) >= PlanningConfig().stalk_margin_m

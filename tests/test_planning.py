"""The planner's check of the servo's line: a candidate whose line nears a singularity gives way to another."""

from __future__ import annotations

import math

import numpy as np

from robot.calibration import load as load_calibration
from robot.collision import CollisionModel
from robot.kinematics import ArmKinematics
from robot.planning import Planner, PlanningConfig

BERRY = np.array([0.05, 0.48, 0.55])
"""In the fruit zone, in front of the arm, inside the calibration (as in tests/test_pipeline.py)."""
CAMERA = np.array([0.0, 0.0, 0.6])
Q0 = np.array([1.57079633, -0.7, 0.6, 0.0, 1.3, 0.0])


def planner(kin: ArmKinematics, **config: float) -> Planner:
    return Planner(kin, load_calibration(), CollisionModel.from_urdf(kin.model), PlanningConfig(**config))


def line_ahead(kin: ArmKinematics, q: np.ndarray, length_m: float) -> tuple[np.ndarray, np.ndarray]:
    T0 = kin.fk(q)
    T1 = T0.copy()
    T1[:3, 3] += length_m * T0[:3, 2]
    return T0, T1


def test_a_plan_keeps_its_servo_line_away_from_singularities(kin: ArmKinematics) -> None:
    p = planner(kin)
    plan = p.plan("b", BERRY, CAMERA, Q0)
    assert plan.ok and plan.q_rad is not None
    T0, T1 = line_ahead(kin, plan.q_rad, plan.offset_m - p.grasp_back_m)
    assert p._servo_line_gain(T0, T1, plan.q_rad) <= p.config.servo_line_max_gain


def test_a_line_into_a_singularity_is_refused_and_the_check_can_be_turned_off(kin: ArmKinematics) -> None:
    # A servo start from a simulated trial whose line ahead passes a singularity of the full Jacobian: the
    # tip, told to hold its orientation, wandered for 13 s there before the line check came in.
    q = np.radians([46.7, 75.1, 104.0, -125.4, 72.2, 82.7])
    T0, T1 = line_ahead(kin, q, 0.065)
    assert kin.translation_joint_gain(q) < 20.0  # the start itself is well conditioned
    assert planner(kin)._servo_line_gain(T0, T1, q) > 30.0
    assert planner(kin, servo_line_max_gain=math.inf)._servo_line_gain(T0, T1, q) == 0.0


def test_the_planner_passes_over_a_candidate_whose_line_nears_a_singularity(kin: ArmKinematics) -> None:
    berry = np.array([-0.2, 0.55, 0.5])  # far to the side: the first good candidate's line ends near one
    unchecked = planner(kin, servo_line_max_gain=math.inf).plan("b", berry, CAMERA, Q0)
    checked = planner(kin).plan("b", berry, CAMERA, Q0)
    assert unchecked.ok and checked.ok and unchecked.T_base_tip is not None and unchecked.q_rad is not None
    T0, T1 = line_ahead(kin, unchecked.q_rad, unchecked.offset_m - planner(kin).grasp_back_m)
    assert planner(kin)._servo_line_gain(T0, T1, unchecked.q_rad) > 30.0
    assert checked.servo_line_gain is not None and checked.servo_line_gain <= 30.0
    assert (checked.angle_rad, checked.detail) != (unchecked.angle_rad, unchecked.detail)
    assert checked.as_dict()["servo_line_gain"] == round(checked.servo_line_gain, 1)


def test_when_every_line_nears_a_singularity_the_first_candidate_stands_and_says_so(kin: ArmKinematics) -> None:
    plan = planner(kin, servo_line_max_gain=1.0).plan("b", BERRY, CAMERA, Q0)
    plain = planner(kin, servo_line_max_gain=math.inf).plan("b", BERRY, CAMERA, Q0)
    assert plan.ok and plan.servo_line_gain is not None and plan.servo_line_gain > 1.0
    assert plan.detail.endswith("its servo line nears a singularity")
    assert (plan.angle_rad, plan.flipped) == (plain.angle_rad, plain.flipped)
    np.testing.assert_allclose(plan.q_rad, plain.q_rad)


def test_plan_ids_count_the_plans_given_not_the_candidates_passed_over(kin: ArmKinematics) -> None:
    # The berry far to the side passes over candidates whose lines near a singularity; the operator, who sees each
    # plan's id, should still see p1, p2, p3 for three plans in a row.
    p = planner(kin)
    plans = [p.plan("b", berry, CAMERA, Q0) for berry in (np.array([-0.2, 0.55, 0.5]), BERRY, np.array([9.0, 0, 0]))]
    assert [plan.id for plan in plans] == ["p1", "p2", "p3"]
    assert [plan.status for plan in plans] == ["proposed", "proposed", "unreachable"]

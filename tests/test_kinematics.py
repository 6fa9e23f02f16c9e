"""Forward kinematics against the published Lite 6 numbers, Jacobians by finite differences, IK."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot.kinematics import GRASP_FRAME, ArmKinematics, Unreachable
from robot.model import RobotModel
from robot.transforms import look_at, make_transform, rot_z, rpy_to_matrix

# The published joint origins, written out independently of the URDF.
PUBLISHED = [
    ((0, 0, 0.2435), (0, 0, 0)),
    ((0, 0, 0), (1.5708, -1.5708, 3.1416)),
    ((0.2002, 0, 0), (-3.1416, 0, 1.5708)),
    ((0.087, -0.22761, 0), (1.5708, 0, 0)),
    ((0, 0, 0), (1.5708, 0, 0)),
    ((0, 0.0625, 0), (-1.5708, 0, 0)),
]
LOWER = np.array([-3.1416, -2.61799, -0.061087, -3.1416, -2.1642, -3.1416])
UPPER = np.array([3.1416, 2.61799, 5.235988, 3.1416, 2.1642, 3.1416])


def published_link6(q: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    for (xyz, rpy), qi in zip(PUBLISHED, q, strict=True):
        T = T @ make_transform(rpy_to_matrix(*rpy), np.array(xyz)) @ make_transform(rot_z(qi))
    return T


joint_vectors = st.lists(st.floats(0.0, 1.0), min_size=6, max_size=6).map(
    lambda u: LOWER + np.array(u) * (UPPER - LOWER)
)


def test_link6_at_zero(model: RobotModel) -> None:
    p = model.relative({}, "link_base", "link6")[:3, 3]
    np.testing.assert_allclose(p, [0.087, 0.0, 0.154], atol=1e-3)


@settings(max_examples=300, deadline=None)
@given(joint_vectors)
def test_link6_matches_published_origins(q: np.ndarray) -> None:
    model = RobotModel.from_urdf()
    T = model.relative(dict(zip([f"joint{i}" for i in range(1, 7)], q, strict=True)), "link_base", "link6")
    T_ref = published_link6(q)
    assert np.linalg.norm(T[:3, 3] - T_ref[:3, 3]) < 1e-3
    np.testing.assert_allclose(T[:3, :3], T_ref[:3, :3], atol=1e-3)


@settings(max_examples=50, deadline=None)
@given(joint_vectors)
def test_chain_fk_agrees_with_tree_fk(q: np.ndarray) -> None:
    model = RobotModel.from_urdf()
    kin = ArmKinematics(model)
    tree = model.forward(dict(zip([f"joint{i}" for i in range(1, 7)], q, strict=True)), "tip_camera_optical")
    np.testing.assert_allclose(kin.fk(q), tree, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(joint_vectors)
def test_jacobian_matches_finite_differences(q: np.ndarray) -> None:
    kin = ArmKinematics.default()
    J = kin.jacobian(q)
    eps = 1e-6
    T0 = kin.fk(q)
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = eps
        T1 = kin.fk(q + dq)
        v = (T1[:3, 3] - T0[:3, 3]) / eps
        dR = (T1[:3, :3] @ T0[:3, :3].T - np.eye(3)) / eps
        w = np.array([dR[2, 1], dR[0, 2], dR[1, 0]])
        np.testing.assert_allclose(J[:3, i], v, atol=1e-5)
        np.testing.assert_allclose(J[3:, i], w, atol=1e-5)


def test_tool_jacobian_is_base_jacobian_rotated(kin: ArmKinematics) -> None:
    q = np.array([0.3, 0.2, 1.0, -0.4, 0.7, 0.1])
    R = kin.fk(q)[:3, :3]
    Jt, Jb = kin.jacobian_tool(q), kin.jacobian(q)
    np.testing.assert_allclose(R @ Jt[:3], Jb[:3], atol=1e-12)
    np.testing.assert_allclose(R @ Jt[3:], Jb[3:], atol=1e-12)


def test_translation_gain_bounds_every_fixed_orientation_motion_and_grows_at_a_singularity(kin: ArmKinematics) -> None:
    q = np.array([0.3, 0.2, 1.0, -0.4, 0.7, 0.1])
    gain = kin.translation_joint_gain(q)
    J_inv = np.linalg.inv(kin.jacobian_tool(q))
    rng = np.random.default_rng(0)
    for v in rng.normal(size=(50, 3)):
        v /= np.linalg.norm(v)
        assert np.linalg.norm(J_inv @ np.r_[v, 0.0, 0.0, 0.0]) <= gain + 1e-9
    assert gain < 20.0
    # Joint 5 at zero lines joints 4 and 6 up: holding the orientation, some translations need unbounded speed.
    wrist = q.copy()
    wrist[4] = 1e-3
    assert kin.translation_joint_gain(wrist) > 1e3


@pytest.mark.parametrize("seed", range(8))
def test_ik_round_trip_within_limits(kin: ArmKinematics, seed: int) -> None:
    rng = np.random.default_rng(seed)
    q_true = rng.uniform(kin.lower, kin.upper) * 0.6
    T = kin.fk(q_true)
    result = kin.ik(T, q_seed=q_true + rng.normal(0, 0.2, 6))
    assert result.ok, result.detail
    assert kin.within_limits(result.q)
    T_sol = kin.fk(result.q)
    assert np.linalg.norm(T_sol[:3, 3] - T[:3, 3]) < 1e-3
    np.testing.assert_allclose(T_sol[:3, :3], T[:3, :3], atol=2e-3)


def test_ik_says_out_of_reach(kin: ArmKinematics) -> None:
    T = make_transform(p=kin.shoulder_base + np.array([0.0, 1.0, 0.0]))
    result = kin.ik(T)
    assert not result.ok
    assert result.reason is Unreachable.OUT_OF_REACH
    assert "reaches" in result.detail


def test_ik_says_orientation_when_only_position_fits(kin: ArmKinematics) -> None:
    # Nearly fully stretched, the gripper cannot turn round to look back at the shoulder.
    d = np.array([0.0, 1.0, 0.2]) / np.linalg.norm([0.0, 1.0, 0.2])
    p = kin.shoulder_base + d * kin.max_reach_m * 0.97
    result = kin.ik(look_at(p, kin.shoulder_base, np.array([0.0, 0.0, 1.0])))
    assert not result.ok
    assert result.reason is Unreachable.ORIENTATION
    assert "orientation" in result.detail


def test_max_reach_is_plausible(kin: ArmKinematics) -> None:
    # Lite 6: 440 mm reach to the flange; our tool adds up to ~0.16 m.
    assert 0.44 < kin.max_reach_m < 0.44 + 0.2


def test_max_reach_is_kept_per_chain_not_per_instance(kin: ArmKinematics, model: RobotModel) -> None:
    import robot.kinematics as K

    again = ArmKinematics(RobotModel.from_urdf())  # another world's kinematics of the same arm
    assert again.max_reach_m == kin.max_reach_m
    assert again._search_max_reach() == kin.max_reach_m
    grasp = ArmKinematics(model, tool_frame=GRASP_FRAME)  # a longer chain: its own, larger reach
    assert grasp.max_reach_m > kin.max_reach_m
    assert len(K._MAX_REACH_BY_CHAIN) >= 2


def test_grasp_frame_chain(model: RobotModel) -> None:
    kin = ArmKinematics(model, tool_frame=GRASP_FRAME)
    tip = ArmKinematics(model)
    q = np.array([0.1, 0.3, 1.1, 0.0, 0.6, 0.0])
    # The grasp centre is ahead of the tip camera along its optical axis.
    d = np.linalg.inv(tip.fk(q)) @ kin.fk(q)
    assert d[2, 3] > 0 and abs(d[0, 3]) < 1e-9 and abs(d[1, 3]) < 1e-9


@pytest.mark.parametrize("diagnose", [True, False])
def test_ik_many_gives_what_ik_gives_one_by_one(kin: ArmKinematics, diagnose: bool) -> None:
    from robot.kinematics import IKOptions

    rng = np.random.default_rng(5)
    targets = []
    for i in range(24):  # reachable poses, poses beyond the joint limits, poses off in position, one out of reach
        q = rng.uniform(kin.lower, kin.upper) * (0.7 if i % 2 else 1.6)
        T = kin.fk(q)
        T[:3, 3] += rng.normal(0, 0.08, 3) if i % 3 == 0 else 0.0
        targets.append(T)
    targets.append(make_transform(p=kin.shoulder_base + np.array([0.0, 1.0, 0.0])))
    seeds = rng.uniform(kin.lower, kin.upper, (len(targets), 6)) * 0.5
    opts = IKOptions(restarts=2, max_iterations=120, diagnose=diagnose)
    many = kin.ik_many(np.array(targets), seeds, opts)
    single = [kin.ik(T, q, opts) for T, q in zip(targets, seeds, strict=True)]
    assert 4 < sum(r.ok for r in single) < len(targets) - 4  # both answers are exercised
    assert {r.reason for r in single} >= {None, Unreachable.OUT_OF_REACH}
    for a, b in zip(single, many, strict=True):
        assert (a.reason, a.detail) == (b.reason, b.detail)
        np.testing.assert_allclose(b.q, a.q, atol=1e-6)
        assert b.position_error_m == pytest.approx(a.position_error_m, abs=1e-9)

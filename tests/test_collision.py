"""Self- and base-collision checks: segment distances, known free and colliding configurations, paths."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from robot.collision import CollisionModel, _segment_distance
from robot.model import ARM_JOINTS, RobotModel
from sim.world import HOME_Q

HOME = HOME_Q

vec = st.lists(st.floats(-1, 1), min_size=3, max_size=3).map(np.array)


@settings(max_examples=200, deadline=None)
@given(p1=vec, q1=vec, p2=vec, q2=vec)
def test_segment_distance_matches_dense_sampling(p1, q1, p2, q2) -> None:  # type: ignore[no-untyped-def]
    s = np.linspace(0, 1, 201)[:, None]
    a = p1 + s * (q1 - p1)
    b = p2 + s * (q2 - p2)
    brute = np.min(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2))
    d = _segment_distance(p1, q1, p2, q2)
    assert d <= brute + 1e-6  # exact, up to segments shorter than the degenerate-case threshold
    assert brute - d < 0.02  # sampling resolution


def test_rest_pose_is_free_and_folding_into_the_base_is_not(model: RobotModel) -> None:
    cm = CollisionModel.from_urdf(model)
    assert cm.check(HOME).free
    folded = cm.check(np.array([math.pi / 2, 1.5, 0.2, 0.0, 1.5, 0.0]))
    assert not folded.free and "link_base" in (folded.pair or ())
    # The wrist turned so that the gripper folds back onto the upper arm.
    back = cm.check(np.array([math.pi / 2, -0.04, 0.8, -2.9, -1.94, 0.0]))
    assert not back.free and back.pair == ("link2", "finger_left")


def test_path_check_finds_a_collision_between_free_ends(model: RobotModel) -> None:
    cm = CollisionModel.from_urdf(model)
    goal = np.array([-1.26, 0.08, 1.18, 0.0, 1.3, 0.0])  # behind the robot: joint 1 swings the gripper past the camera
    assert cm.check(HOME).free and cm.check(goal).free
    report = cm.check_path(HOME, goal)
    assert not report.free and report.pair == ("finger_left", "base_camera_link")
    assert report.at_fraction is not None and 0 < report.at_fraction < 1


def test_a_path_out_of_the_margin_is_allowed_when_leaving_only(model: RobotModel) -> None:
    """Where a servo under the canopy left the arm in a simulated row (seed 2, row 8): the elbow 5 mm from the
    base, inside the 1 cm margin, not touching. The way back to the ready pose gains clearance: refused as a
    plain path, allowed as leaving; going back in, or deeper, is refused either way."""
    cm = CollisionModel.from_urdf(model)
    q_left = np.array([1.9358, 1.4813, 0.9279, -1.8793, 1.7559, 2.3747])
    q_ready = np.array([math.pi / 2, -0.7, 0.6, 0.0, 1.3, 0.0])
    start = cm.check(q_left)
    assert not start.free and 0.0 < start.min_distance_m < cm.margin_m
    assert not cm.check_path(q_left, q_ready).free
    assert cm.check_path(q_left, q_ready, leaving=True).free
    assert not cm.check_path(q_ready, q_left, leaving=True).free
    deeper = q_left - 0.05 * (q_ready - q_left)
    assert not cm.check_path(q_left, deeper, leaving=True).free


def test_distances_along_a_path_match_the_check_at_each_configuration(model: RobotModel) -> None:
    cm = CollisionModel.from_urdf(model)
    rng = np.random.default_rng(0)
    lower, upper = model.limits(ARM_JOINTS)
    Q = rng.uniform(lower, upper, (120, 6))
    other = {"camera_pan": 0.4, "camera_tilt": -0.5, "finger_left_joint": 0.01}
    distances, pairs = cm.distances_many(Q, other)
    single = [cm.check(q, other) for q in Q]
    assert 10 < sum(r.free for r in single) < len(Q) - 10  # free and colliding configurations both
    np.testing.assert_allclose(distances, [r.min_distance_m for r in single], atol=1e-9)  # the same, up to rounding
    assert pairs == [r.pair for r in single]

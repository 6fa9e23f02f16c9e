"""Clutter along an approach (robot/clearance.py) and the planner's ranking by it."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.camera import Intrinsics
from robot.calibration import load as load_calibration
from robot.clearance import (
    ObstacleCloud,
    SurfaceIndex,
    capsule_hits,
    corridor_hits,
    despeckled,
    frame_points,
    hand_capsules,
)
from robot.collision import CollisionModel
from robot.interfaces import RGBDFrame
from robot.kinematics import ArmKinematics
from robot.planning import Planner, PlanningConfig

BERRY = np.array([0.05, 0.48, 0.55])
"""In the fruit zone, in front of the arm, inside the calibration (as in tests/test_pipeline.py)."""


def tip_pose(p_m: np.ndarray, z_axis: np.ndarray) -> np.ndarray:
    z = z_axis / np.linalg.norm(z_axis)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = p_m
    return T


def test_hand_capsules_hold_the_fingers_ahead_of_the_camera_and_the_flange_behind(kin: ArmKinematics) -> None:
    caps = hand_capsules(CollisionModel.from_urdf(kin.model))
    assert len(caps) >= 4
    z = [max(c.a_tip_m[2], c.b_tip_m[2]) for c in caps]
    assert max(z) > 0.03  # finger tips reach well ahead of the tip camera
    assert min(min(c.a_tip_m[2], c.b_tip_m[2]) for c in caps) < -0.02  # the wrist sits behind it


def test_corridor_counts_what_the_hand_sweeps_and_spares_the_target(kin: ArmKinematics) -> None:
    caps = hand_capsules(CollisionModel.from_urdf(kin.model))
    axis = np.array([0.0, 1.0, 0.0])
    start, end = tip_pose(BERRY - 0.10 * axis, axis), tip_pose(BERRY - 0.03 * axis, axis)
    on_line = BERRY - 0.06 * axis  # between start and the berry: every link passes it
    beside = BERRY + np.array([0.15, 0.0, 0.0])  # 15 cm to the side: nothing passes it
    on_target = BERRY + np.array([0.0, -0.008, 0.0])  # the berry's own surface
    pts = np.stack([on_line, beside, on_target])
    assert corridor_hits(pts, start, end, caps, BERRY, 0.0125 + 0.004) == 1
    assert corridor_hits(pts[1:], start, end, caps, BERRY, 0.0125 + 0.004) == 0
    assert corridor_hits(np.zeros((0, 3)), start, end, caps, BERRY, 0.02) == 0


def test_frame_points_lie_on_the_seen_plane_and_skip_missing_depth() -> None:
    K = Intrinsics.from_vertical_fov(64, 48, np.radians(42.0))
    depth = np.full((48, 64), 0.5, np.float32)
    depth[:, :10] = 0.0  # no depth there
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    pts = frame_points(RGBDFrame(np.zeros((48, 64, 3), np.uint8), depth, K, T, 0.0), stride=1)
    assert len(pts) == 48 * 54
    np.testing.assert_allclose(pts[:, 2], 3.5, atol=1e-9)  # optical z is the base z here
    cloud = ObstacleCloud(voxel_m=0.01)
    cloud.add_frame(RGBDFrame(np.zeros((48, 64, 3), np.uint8), depth, K, T, 0.0))
    assert 0 < len(cloud.points_m) <= len(pts)
    assert len(cloud.near(np.array([1.0, 2.0, 3.5]), 0.05)) > 0
    cloud.clear()
    assert len(cloud.points_m) == 0


def test_planner_turns_away_from_a_cluttered_calibrated_approach(kin: ArmKinematics) -> None:
    planner = Planner(
        kin, load_calibration(), CollisionModel.from_urdf(kin.model),
        PlanningConfig(rank_by_clearance=True, clearance_bucket_points=3),
    )  # fmt: skip
    cam = np.array([0.0, 0.0, 0.6])
    q0 = np.array([1.57079633, -0.7, 0.6, 0.0, 1.3, 0.0])
    clear = planner.plan("b", BERRY, cam, q0, obstacles_m=np.zeros((0, 3)))
    assert clear.ok and clear.clutter_points is None
    assert planner.plan("b", BERRY, cam, q0).angle_rad == pytest.approx(clear.angle_rad)
    # A wall of points across the calibrated approach line, 4-8 cm in front of the berry.
    assert clear.T_base_tip is not None
    axis = clear.T_base_tip[:3, 2]
    side = np.cross(axis, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    up = np.cross(side, axis)
    grid = np.linspace(-0.02, 0.02, 9)
    wall = np.array([BERRY - d * axis + a * side + b * up for d in (0.04, 0.06, 0.08) for a in grid for b in grid])
    ranked = planner.plan("b", BERRY, cam, q0, obstacles_m=wall)
    assert ranked.ok and ranked.clutter_points is not None
    T_end = clear.T_base_tip.copy()
    T_end[:3, 3] += (clear.offset_m - planner.grasp_back_m) * axis
    blocked = corridor_hits(wall, clear.T_base_tip, T_end, planner.hand, BERRY, 0.0165)
    assert blocked > 50
    assert ranked.clutter_points < blocked
    assert "scan points in the hand's way" in ranked.detail
    # Ranking off (the default): the calibrated approach again, wall or not, with the wall counted.
    plain = Planner(kin, load_calibration(), CollisionModel.from_urdf(kin.model))
    unranked = plain.plan("b", BERRY, cam, q0, obstacles_m=wall)
    assert unranked.angle_rad == pytest.approx(clear.angle_rad) and unranked.clutter_points == blocked


def test_standoff_waypoint_lies_behind_the_initial_pose_on_the_approach_line(kin: ArmKinematics) -> None:
    cam = np.array([0.0, 0.0, 0.6])
    q0 = np.array([1.57079633, -0.7, 0.6, 0.0, 1.3, 0.0])
    model = CollisionModel.from_urdf(kin.model)
    direct = Planner(kin, load_calibration(), model).plan("b", BERRY, cam, q0)
    assert direct.ok and direct.q_standoff_rad is None  # off by default
    plan = Planner(kin, load_calibration(), model, PlanningConfig(standoff_m=0.08)).plan("b", BERRY, cam, q0)
    assert plan.ok and plan.q_standoff_rad is not None and plan.T_base_tip is not None
    axis = plan.T_base_tip[:3, 2]  # the tip camera looks along the approach line, at the berry
    T_standoff = kin.fk(plan.q_standoff_rad)
    np.testing.assert_allclose(T_standoff[:3, 3], plan.T_base_tip[:3, 3] - 0.08 * axis, atol=2e-3)
    np.testing.assert_allclose(T_standoff[:3, 2], axis, atol=1e-2)
    assert np.max(np.abs(plan.q_standoff_rad - plan.q_rad)) < 0.6  # the same IK branch: a short motion in


def test_despeckling_drops_lone_pixels_and_keeps_surfaces_and_thin_stems() -> None:
    depth = np.zeros((40, 60))
    depth[5:25, 5:25] = 0.40  # a leaf
    depth[:, 40] = 0.35  # a stem one pixel wide, seen end to end
    depth[30, 10] = 0.12  # two specks in front of nothing
    depth[10, 50] = 0.20
    depth[15, 15] = 0.25  # and one in front of the leaf
    out = despeckled(depth)
    assert out[30, 10] == out[10, 50] == out[15, 15] == 0.0
    assert np.all(out[5:25, 5:25][depth[5:25, 5:25] == 0.40] == 0.40)
    assert np.all(out[1:-1, 40] == 0.35)
    assert out.shape == depth.shape


@given(st.integers(0, 2**31 - 1))
@settings(max_examples=25, deadline=None)
def test_the_index_counts_every_point_a_capsule_covers_and_little_beyond(seed: int) -> None:
    """Against the exact count (``capsule_hits``): never fewer, and none further than a few per cent of the reach."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.3, 0.3, (3000, 3))
    n = int(rng.integers(1, 6))  # poses along a motion
    a, b = rng.uniform(-0.2, 0.2, (n, 3)), rng.uniform(-0.2, 0.2, (n, 3))
    r, margin = float(rng.uniform(0.01, 0.05)), 0.015
    ends = [(a, b, r)]
    exact = capsule_hits(points, ends, margin)
    assert SurfaceIndex(points).count_near(ends, margin) >= exact.sum()
    wider = capsule_hits(points, [(a, b, (r + margin) * 1.04 - margin)], margin)
    assert SurfaceIndex(points).count_near(ends, margin) <= wider.sum()
    assert SurfaceIndex(np.zeros((0, 3))).count_near(ends, margin) == 0

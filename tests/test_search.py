"""Search-pose generation: order, geometry of the turns, offsets and further candidates."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from robot.approach import approach_plane, initial_tip_pose
from robot.search import SearchConfig, search_poses

CAMERA = np.array([0.175, 0.13, 0.60])


@settings(max_examples=60, deadline=None)
@given(
    x=st.floats(-0.2, 0.3), y=st.floats(0.3, 0.6), z=st.floats(0.3, 0.9),
    angle=st.floats(-0.6, 0.8), offset=st.floats(0.05, 0.15), flipped=st.booleans(),
)  # fmt: skip
def test_search_poses_turn_about_the_tip_and_back_off_along_the_line(
    x: float, y: float, z: float, angle: float, offset: float, flipped: bool
) -> None:
    berry = np.array([x, y, z])
    plane = approach_plane(CAMERA, berry)
    cfg = SearchConfig()
    poses = search_poses(plane, berry, angle, offset, flipped, cfg)
    labels = [p.label for p in poses]
    assert labels[:5] == ["initial", "initial/left", "initial/right", "initial/up", "initial/down"]
    np.testing.assert_allclose(poses[0].T_base_tip, initial_tip_pose(plane, berry, angle, offset, flipped))
    T0 = poses[0].T_base_tip
    for p in poses[1:5]:
        R = p.T_base_tip[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        np.testing.assert_allclose(p.T_base_tip[:3, 3], T0[:3, 3], atol=1e-12)  # turns keep the position
    for p, sign in zip(poses[1:3], (1, -1), strict=True):  # left/right: about the vertical
        a, b = T0[:3, 2], p.T_base_tip[:3, 2]
        assert math.isclose(a[2], b[2], abs_tol=1e-9)  # same elevation
        yaw = math.atan2(a[0] * b[1] - a[1] * b[0], a[0] * b[0] + a[1] * b[1])
        if np.linalg.norm(a[:2]) > 0.2:
            assert math.isclose(yaw, sign * cfg.turn_rad, abs_tol=1e-6)
    for p in poses[3:5]:  # up/down: stays in the approach plane
        assert abs(float(p.T_base_tip[:3, 2] @ plane.normal)) < 1e-9
        angle_between = math.acos(np.clip(T0[:3, 2] @ p.T_base_tip[:3, 2], -1, 1))
        assert math.isclose(angle_between, cfg.tilt_rad, abs_tol=1e-6)
    backed = [p for p in poses if p.label == "offset+1"]
    assert len(backed) == 1 and math.isclose(backed[0].offset_m, offset + cfg.offset_step_m)
    # Backing off keeps the berry straight ahead on the same line.
    to_berry = berry - backed[0].T_base_tip[:3, 3]
    np.testing.assert_allclose(to_berry / np.linalg.norm(to_berry), T0[:3, 2], atol=1e-9)
    candidates = [p for p in poses if p.label.startswith("candidate")]
    assert len(candidates) == 2 * len(cfg.candidate_angles_rad)
    assert {p.flipped for p in candidates} == {True, False}


def test_a_rolled_plan_searches_with_its_roll() -> None:
    berry = np.array([0.05, 0.45, 0.5])
    plane = approach_plane(CAMERA, berry)
    roll = math.radians(45.0)
    level = search_poses(plane, berry, -0.28, 0.1, False)
    rolled = search_poses(plane, berry, -0.28, 0.1, False, SearchConfig(), roll)
    assert [p.label for p in rolled] == [p.label for p in level]
    np.testing.assert_allclose(rolled[0].T_base_tip, initial_tip_pose(plane, berry, -0.28, 0.1, False, roll))
    for a, b in zip(level, rolled, strict=True):
        # The same positions and viewing directions; the fingers' axis turned by the roll about it.
        np.testing.assert_allclose(b.T_base_tip[:3, 2:], a.T_base_tip[:3, 2:], atol=1e-9)
        assert math.isclose(float(a.T_base_tip[:3, 0] @ b.T_base_tip[:3, 0]), math.cos(roll), abs_tol=1e-9)

"""Approach-plane geometry and approach-angle interpolation (property tests)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from robot.approach import ApproachCalibration, DegenerateApproach, approach_plane, initial_tip_pose

coord = st.floats(-1.0, 1.0)
points = st.tuples(coord, coord, coord).map(np.array)


@given(points, points, st.floats(-1.2, 1.2), st.floats(0.02, 0.2))
def test_plane_holds_the_ray_and_the_vertical(cam: np.ndarray, berry: np.ndarray, angle: float, offset: float) -> None:
    ray = berry - cam
    assume(np.linalg.norm(ray[:2]) > 1e-3)
    plane = approach_plane(cam, berry)
    assert abs(np.dot(plane.normal, ray)) < 1e-9
    assert abs(plane.normal[2]) < 1e-12 and abs(np.linalg.norm(plane.normal) - 1) < 1e-12
    T = initial_tip_pose(plane, berry, angle, offset)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) > 0.999
    # The tip sits in the plane, offset back along its own axis, and looks at the berry.
    assert abs(np.dot(T[:3, 3] - cam, plane.normal)) < 1e-9
    np.testing.assert_allclose(T[:3, 3] + offset * R[:, 2], berry, atol=1e-9)
    # Positive angles point down; the approach keeps heading away from the camera.
    assert np.sign(-R[2, 2]) == np.sign(angle) or abs(angle) < 1e-9
    assert np.dot(R[:, 2], plane.horizontal) >= np.cos(1.2) - 1e-9
    corners = plane.polygon(berry)
    assert np.all(np.abs((corners - cam) @ plane.normal) < 1e-9)


@given(points, points, st.floats(-1.2, 1.2), st.booleans(), st.floats(-1.6, 1.6))
def test_a_roll_turns_the_gripper_about_the_approach_line_only(
    cam: np.ndarray, berry: np.ndarray, angle: float, flipped: bool, roll: float
) -> None:
    assume(np.linalg.norm((berry - cam)[:2]) > 1e-3)
    plane = approach_plane(cam, berry)
    level = initial_tip_pose(plane, berry, angle, 0.1, flipped)
    T = initial_tip_pose(plane, berry, angle, 0.1, flipped, roll)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) > 0.999
    np.testing.assert_allclose(T[:3, 2:], level[:3, 2:], atol=1e-12)  # same line, same tip position
    # The fingers' closing axis turns by the roll, towards the image's y axis.
    assert np.dot(R[:, 0], level[:3, 0]) == pytest.approx(np.cos(roll), abs=1e-9)
    assert np.dot(R[:, 0], level[:3, 1]) == pytest.approx(np.sin(roll), abs=1e-9)


def test_degenerate_plane_is_an_error() -> None:
    with pytest.raises(DegenerateApproach):
        approach_plane(np.zeros(3), np.array([0.0, 0.0, 1.0]))


def _box_calibration(f) -> ApproachCalibration:  # type: ignore[no-untyped-def]
    corners = np.array([[x, y, z] for x in (0.0, 1.0) for y in (0.0, 1.0) for z in (0.0, 1.0)], float)
    return ApproachCalibration(corners, np.array([f(p) for p in corners]))


@settings(max_examples=200)
@given(st.floats(0.01, 0.99), st.floats(0.01, 0.99), st.floats(0.01, 0.99))
def test_interpolation_reproduces_a_linear_field(x: float, y: float, z: float) -> None:
    cal = _box_calibration(lambda p: 0.3 * p[0] - 0.2 * p[1] + 0.5 * p[2] + 0.1)
    angle, inside = cal.angle_at(np.array([x, y, z]))
    assert inside
    assert angle == pytest.approx(0.3 * x - 0.2 * y + 0.5 * z + 0.1, abs=1e-9)


@settings(max_examples=100)
@given(
    st.lists(st.floats(-1.0, 1.0), min_size=8, max_size=8),
    st.floats(0.0, 1.0),
    st.floats(0.0, 1.0),
    st.floats(0.0, 1.0),
)
def test_interpolation_stays_within_the_calibrated_angles(angles: list[float], x: float, y: float, z: float) -> None:
    corners = np.array([[a, b, c] for a in (0.0, 1.0) for b in (0.0, 1.0) for c in (0.0, 1.0)], float)
    cal = ApproachCalibration(corners, np.array(angles))
    angle, _ = cal.angle_at(np.array([x, y, z]))
    assert min(angles) - 1e-9 <= angle <= max(angles) + 1e-9
    for p, a in zip(corners, angles, strict=True):
        assert cal.angle_at(p)[0] == pytest.approx(a, abs=1e-9)


def test_outside_the_hull_takes_the_nearest_point_and_says_so() -> None:
    cal = _box_calibration(lambda p: float(p[0]))
    angle, inside = cal.angle_at(np.array([2.0, 0.1, 0.1]))
    assert not inside and angle == 1.0
    with pytest.raises(ValueError):
        ApproachCalibration(np.zeros((3, 3)), np.zeros(3))

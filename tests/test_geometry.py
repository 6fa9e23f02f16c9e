"""Transforms and camera geometry: round trips and axioms (hypothesis)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.camera import Intrinsics, deproject, depth_to_points, project, voxel_downsample
from robot.transforms import (
    axis_angle_to_matrix,
    invert,
    look_at,
    make_transform,
    matrix_to_rpy,
    rotation_log,
    rpy_to_matrix,
    transform_points,
)

angles = st.floats(-math.pi, math.pi, allow_nan=False)
vec3 = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).map(np.array)


@given(angles, st.floats(-1.5, 1.5), angles)
def test_rpy_round_trip(r: float, p: float, y: float) -> None:
    R = rpy_to_matrix(r, p, y)
    np.testing.assert_allclose(rpy_to_matrix(*matrix_to_rpy(R)), R, atol=1e-9)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


@given(vec3, st.floats(0.0, math.pi - 1e-3))
def test_rotation_log_inverts_axis_angle(axis: np.ndarray, angle: float) -> None:
    if np.linalg.norm(axis) < 1e-3:
        return
    R = axis_angle_to_matrix(axis, angle)
    np.testing.assert_allclose(axis_angle_to_matrix(rotation_log(R), np.linalg.norm(rotation_log(R))), R, atol=1e-6)


@given(angles, angles, angles, vec3)
def test_invert_is_inverse(r: float, p: float, y: float, t: np.ndarray) -> None:
    T = make_transform(rpy_to_matrix(r, p, y), t)
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-12)


@given(vec3, vec3)
def test_look_at_points_z_at_target(eye: np.ndarray, target: np.ndarray) -> None:
    if np.linalg.norm(target - eye) < 1e-2:
        return
    T = look_at(eye, target, np.array([0.0, 0.0, 1.0]))
    d = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(T[:3, 2], d, atol=1e-9)
    assert np.linalg.det(T[:3, :3]) > 0.999
    if abs(d[2]) < 0.95:
        assert T[2, 1] < 0  # image y points down in the world


K_BASE = Intrinsics.from_vertical_fov(640, 480, math.radians(42.5))


@settings(max_examples=200)
@given(st.floats(0.0, 640.0), st.floats(0.0, 480.0), st.floats(0.1, 5.0))
def test_project_deproject_round_trip(u: float, v: float, z: float) -> None:
    p = deproject(K_BASE, np.array([[u, v]]), np.array([z]))
    np.testing.assert_allclose(project(K_BASE, p)[0], [u, v], atol=1e-6)
    assert p[0, 2] == z


def test_points_behind_camera_do_not_project() -> None:
    assert np.isnan(project(K_BASE, np.array([[0.0, 0.0, -1.0]]))).all()


def test_d435_field_of_view() -> None:
    # 42.5 deg vertical at 4:3 gives about 55 deg horizontal; 848x480 (16:9) gives the datasheet's 69.4 deg.
    assert math.degrees(K_BASE.vfov_rad) == np.float64(42.5).round(6)
    wide = Intrinsics.from_vertical_fov(848, 480, math.radians(42.5))
    assert abs(math.degrees(wide.hfov_rad) - 69.4) < 0.5
    assert abs(math.degrees(K_BASE.hfov_rad) - 55.1) < 0.3


def test_depth_to_points_and_transform() -> None:
    depth = np.full((48, 64), 2.0, dtype=np.float32)
    depth[0, 0] = 0.0
    K = K_BASE.scaled(64, 48)
    pts, valid = depth_to_points(K, depth)
    assert pts.shape == (48 * 64, 3) and valid.sum() == 48 * 64 - 1
    np.testing.assert_allclose(pts[valid][:, 2], 2.0)
    T = make_transform(rpy_to_matrix(0.1, 0.2, 0.3), np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(transform_points(invert(T), transform_points(T, pts)), pts, atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 400), st.floats(0.002, 0.05), st.integers(0, 2**32 - 1))
def test_voxel_downsample_keeps_the_first_point_of_each_occupied_cube(n: int, voxel_m: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    points = rng.normal(0.0, 0.05, (n, 3)) + rng.uniform(-1, 1, 3)
    keep = voxel_downsample(points, voxel_m)
    cells = [tuple(c) for c in np.floor(points / voxel_m).astype(int)]
    first: dict[tuple[int, ...], int] = {}
    for i, cell in enumerate(cells):
        first.setdefault(cell, i)
    assert keep.tolist() == sorted(first.values())  # one a cube, the first in input order, ascending


def test_voxel_downsample_merges_overlapping_views_and_drops_non_finite_points() -> None:
    grid = np.stack(np.meshgrid(*[np.arange(10) * 0.01] * 2, [0.5], indexing="ij"), -1).reshape(-1, 3)  # 1 cm apart
    twice = np.concatenate([grid, grid + 0.001, [[np.nan, 0.0, 0.5], [np.inf, 0.0, 0.5]]])  # a second view, 1 mm off
    keep = voxel_downsample(twice, 0.005)
    assert keep.tolist() == list(range(len(grid)))  # each surface point once, from the first view
    assert voxel_downsample(grid, 0.02).size == 25 and voxel_downsample(np.zeros((0, 3)), 0.005).size == 0
    with pytest.raises(ValueError, match="positive"):
        voxel_downsample(grid, 0.0)

"""Rigid transforms as pure functions over numpy arrays.

Convention, written once: ``p_parent = T_parent_child @ p_child`` with 4x4 homogeneous matrices.
Names carry their frames: ``T_base_tip`` maps tip coordinates into the base frame.
Angles are radians, lengths metres.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def rot_x(angle: float) -> FloatArray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> FloatArray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> FloatArray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> FloatArray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def matrix_to_rpy(R: FloatArray) -> tuple[float, float, float]:
    """Inverse of :func:`rpy_to_matrix` (pitch in [-pi/2, pi/2])."""
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    if abs(np.cos(pitch)) < 1e-9:
        roll = 0.0
        yaw = float(np.arctan2(-R[0, 1], R[1, 1]))
    else:
        roll = float(np.arctan2(R[2, 1], R[2, 2]))
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    return roll, pitch, yaw


def make_transform(R: FloatArray | None = None, p: FloatArray | None = None) -> FloatArray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if p is not None:
        T[:3, 3] = p
    return T


def invert(T: FloatArray) -> FloatArray:
    """Inverse of a rigid transform without a general matrix inverse."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def is_rigid(T: FloatArray, atol: float = 1e-6) -> bool:
    """A 4x4 with an orthonormal, right-handed rotation and a bottom row of 0, 0, 0, 1."""
    T = np.asarray(T, float)
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
        return False
    R = T[:3, :3]
    return bool(np.allclose(R.T @ R, np.eye(3), atol=atol) and np.linalg.det(R) > 0)


def transform_points(T: FloatArray, p: FloatArray) -> FloatArray:
    """Apply ``T`` to points of shape (3,) or (N, 3)."""
    p = np.asarray(p, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def axis_angle_to_matrix(axis: FloatArray, angle: float) -> FloatArray:
    """Rodrigues' formula; ``axis`` need not be normalised (zero axis gives identity)."""
    n = float(np.linalg.norm(axis))
    if n < 1e-12:
        return np.eye(3)
    k = skew(np.asarray(axis, dtype=float) / n)
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def axis_angle_to_matrices(axis: FloatArray, angles: FloatArray) -> FloatArray:
    """:func:`axis_angle_to_matrix` for one axis at each of N angles: (N, 3, 3), computed the same way."""
    angles = np.asarray(angles, dtype=float)
    n = float(np.linalg.norm(axis))
    if n < 1e-12:
        return np.broadcast_to(np.eye(3), (len(angles), 3, 3)).copy()
    k = skew(np.asarray(axis, dtype=float) / n)
    return np.eye(3) + np.sin(angles)[:, None, None] * k + (1.0 - np.cos(angles))[:, None, None] * (k @ k)


def rotation_log(R: FloatArray) -> FloatArray:
    """Rotation vector (axis * angle) of R, the inverse of :func:`axis_angle_to_matrix`."""
    cos_theta = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arccos(cos_theta))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-7:
        return 0.5 * w
    if np.pi - theta < 1e-4:
        # Near pi the antisymmetric part vanishes; take the axis from the symmetric part.
        M = (R + np.eye(3)) / 2.0
        col = int(np.argmax(np.diag(M)))
        axis = M[:, col] / np.sqrt(max(M[col, col], 1e-12))
        return axis * theta
    return w * (theta / (2.0 * np.sin(theta)))


def look_at(p_eye: FloatArray, p_target: FloatArray, up: FloatArray) -> FloatArray:
    """Pose of an optical frame (z forward, x right, y down) at ``p_eye`` looking at ``p_target``."""
    z = np.asarray(p_target, float) - np.asarray(p_eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.column_stack([x, y, z]), np.asarray(p_eye, float))

"""Clutter along an approach, from what the base camera saw: which candidate approach runs the hand through
the fewest surfaces.

The pipeline knows no plant model (as in the paper), but the scan's depth images show the surfaces in front
of the camera: leaves, stems, other berries. ``ObstacleCloud`` keeps them as a voxel-downsampled point
cloud in the base frame; ``corridor_hits`` counts the cloud's points that the hand (the links rigidly held
by joint 6: flange, distal link, gripper and fingers, as the collision model's capsules) would sweep
through on its way along an approach line, leaving out the target berry itself. The planner ranks its
candidate approaches by that count, so among the reachable ones it takes the clearest, and the calibrated
angle whenever it is as clear as any. The base camera's calibration keeps the whole arm's poses and paths off the
surfaces it saw with ``SurfaceIndex`` (and ``capsule_hits``, the exact count, to leave out the robot's own pixels).
Pure functions over numpy arrays, plus one small accumulator and one k-d tree.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from perception.camera import depth_to_points, voxel_downsample
from robot.collision import CollisionModel
from robot.interfaces import RGBDFrame
from robot.kinematics import TIP_FRAME
from robot.transforms import FloatArray

HAND_LINKS = ("link6", "distal_link", "gripper_base", "finger_left", "finger_right")
"""The links downstream of joint 6: rigid in the tip camera's frame."""


@dataclass(frozen=True)
class HandCapsule:
    a_tip_m: FloatArray
    b_tip_m: FloatArray
    radius_m: float


def hand_capsules(collisions: CollisionModel) -> list[HandCapsule]:
    """The hand's collision capsules in the tip camera frame (fingers open)."""
    model = collisions.model
    out = []
    for c in collisions.capsules:
        if c.link not in HAND_LINKS:
            continue
        T = model.relative({}, TIP_FRAME, c.link)
        out.append(HandCapsule(T[:3, :3] @ c.a_m + T[:3, 3], T[:3, :3] @ c.b_m + T[:3, 3], c.radius_m))
    return out


def despeckled(depth_m: NDArray[np.floating], tolerance_m: float = 0.01, min_neighbours: int = 2) -> FloatArray:
    """The depth image with its specks taken out (set to 0, no depth): pixels with fewer than ``min_neighbours``
    of their eight neighbours within ``tolerance_m`` of their own depth. A stereo camera's outliers come one or
    two pixels at a time and read anywhere in front of the surface; a surface has its neighbours."""
    d = np.asarray(depth_m, dtype=np.float64)
    padded = np.pad(d, 1)
    h, w = d.shape
    agree = np.zeros(d.shape, np.int8)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                n = padded[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
                agree += (n > 0) & (np.abs(n - d) <= tolerance_m)
    return np.where((d > 0) & (agree >= min_neighbours), d, 0.0)


def frame_points(frame: RGBDFrame, stride: int = 2, max_depth_m: float = 1.2, despeckle: bool = False) -> FloatArray:
    """The frame's valid depth pixels as points in the base frame (every ``stride``-th pixel); ``despeckle``:
    without the depth's specks first (``despeckled``)."""
    depth = despeckled(frame.depth_m) if despeckle else frame.depth_m
    p_cam, valid = depth_to_points(frame.intrinsics, depth, stride)
    p_cam = p_cam[valid & (p_cam[:, 2] < max_depth_m)]
    T = frame.T_base_camera
    return p_cam @ T[:3, :3].T + T[:3, 3]


@dataclass
class ObstacleCloud:
    """The scan's surfaces, merged over views on a voxel grid."""

    voxel_m: float = 0.005
    points_m: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))

    def add_frame(self, frame: RGBDFrame, despeckle: bool = False) -> None:
        merged = np.concatenate([self.points_m, frame_points(frame, despeckle=despeckle)])
        self.points_m = merged[voxel_downsample(merged, self.voxel_m)]

    def clear(self) -> None:
        self.points_m = np.zeros((0, 3))

    def near(self, p_m: FloatArray, radius_m: float) -> FloatArray:
        d = np.linalg.norm(self.points_m - np.asarray(p_m, float), axis=1)
        return self.points_m[d <= radius_m]


def _points_to_segment(p: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def corridor_hits(
    points_base_m: FloatArray,
    T_base_tip_start: FloatArray,
    T_base_tip_end: FloatArray,
    capsules: list[HandCapsule],
    p_base_target_m: FloatArray,
    target_radius_m: float,
    step_m: float = 0.01,
) -> int:
    """How many of the points the hand sweeps through moving (orientation fixed) from the start to the end tip
    pose; points within ``target_radius_m`` of the target's centre are the target and are left out."""
    pts = np.asarray(points_base_m, float)
    pts = pts[np.linalg.norm(pts - p_base_target_m, axis=1) > target_radius_m]
    if len(pts) == 0 or not capsules:
        return 0
    R = T_base_tip_start[:3, :3]
    p0, p1 = T_base_tip_start[:3, 3], T_base_tip_end[:3, 3]
    n = max(2, int(np.ceil(np.linalg.norm(p1 - p0) / step_m)) + 1)
    hit = np.zeros(len(pts), bool)
    for s in np.linspace(0.0, 1.0, n):
        local = (pts - (p0 + s * (p1 - p0))) @ R  # into the tip frame at this sample
        for c in capsules:
            hit |= _points_to_segment(local, c.a_tip_m, c.b_tip_m) <= c.radius_m
    return int(hit.sum())


def capsule_hits(
    points_m: FloatArray, ends: list[tuple[FloatArray, FloatArray, float]], margin_m: float
) -> NDArray[np.bool_]:
    """Which of the points lie within ``margin_m`` of any capsule of ``ends``: (a, b, radius), each end (N, 3) for
    the capsule's N poses along a motion (or (3,) for one), so the points a moving arm sweeps through. The cloud is
    cut to the capsules' bounding box first, as a motion touches few of a scene's points."""
    pts = np.asarray(points_m, float).reshape(-1, 3)
    hit = np.zeros(len(pts), bool)
    if len(pts) == 0 or not ends:
        return hit
    segments = [(np.atleast_2d(a), np.atleast_2d(b), r + margin_m) for a, b, r in ends]
    low = np.min([np.minimum(a, b).min(axis=0) - r for a, b, r in segments], axis=0)
    high = np.max([np.maximum(a, b).max(axis=0) + r for a, b, r in segments], axis=0)
    near = np.flatnonzero(np.all((pts >= low) & (pts <= high), axis=1))
    if len(near) == 0:
        return hit
    sub = pts[near]
    found = np.zeros(len(sub), bool)
    for a, b, r in segments:
        for k in range(len(a)):
            box_low, box_high = np.minimum(a[k], b[k]) - r, np.maximum(a[k], b[k]) + r
            rows = np.flatnonzero(~found & np.all((sub >= box_low) & (sub <= box_high), axis=1))
            if len(rows):
                found[rows[_points_to_segment(sub[rows], a[k], b[k]) <= r]] = True
    hit[near[found]] = True
    return hit


class SurfaceIndex:
    """Surface points (base frame) in a k-d tree, for asking how many of them a moving arm comes near: each capsule
    at each pose of a motion is covered by spheres along its axis (half its reach, radius and margin, apart, each a
    few per cent larger than that reach, so a little more than the capsule is counted) and the tree counts the points
    in them."""

    def __init__(self, points_m: FloatArray) -> None:
        self.points_m = np.asarray(points_m, float).reshape(-1, 3)
        self._tree = cKDTree(self.points_m) if len(self.points_m) else None

    def __len__(self) -> int:
        return len(self.points_m)

    def count_near(self, ends: list[tuple[FloatArray, FloatArray, float]], margin_m: float) -> int:
        """How many of the points lie within ``margin_m`` of any capsule of ``ends`` ((a, b, radius), each end
        (N, 3) for N poses, as ``capsule_hits`` takes them), counted once each."""
        if self._tree is None or not ends:
            return 0
        centres, radii = [], []
        for a, b, r in ends:
            a2, b2 = np.atleast_2d(a), np.atleast_2d(b)
            reach = r + margin_m
            length = float(np.max(np.linalg.norm(b2 - a2, axis=1)))
            n = max(2, int(np.ceil(length / (reach / 2.0))) + 1)
            s = np.linspace(0.0, 1.0, n)
            centres.append((a2[:, None, :] + (b2 - a2)[:, None, :] * s[None, :, None]).reshape(-1, 3))
            radii.append(np.full(len(centres[-1]), float(np.hypot(reach, length / (n - 1) / 2.0))))
        found = self._tree.query_ball_point(np.concatenate(centres), np.concatenate(radii))
        hit = [k for row in found for k in row]
        return len(set(hit))

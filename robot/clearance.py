"""Clutter along an approach, from what the base camera saw: which candidate approach runs the hand through
the fewest surfaces.

The pipeline knows no plant model (as in the paper), but the scan's depth images show the surfaces in front
of the camera: leaves, stems, other berries. ``ObstacleCloud`` keeps them as a voxel-downsampled point
cloud in the base frame; ``corridor_hits`` counts the cloud's points that the hand (the links rigidly held
by joint 6: flange, distal link, gripper and fingers, as the collision model's capsules) would sweep
through on its way along an approach line, leaving out the target berry itself. The planner ranks its
candidate approaches by that count, so among the reachable ones it takes the clearest, and the calibrated
angle whenever it is as clear as any. Pure functions over numpy arrays, plus one small accumulator.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from perception.camera import depth_to_points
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


def voxel_downsample(points_m: FloatArray, voxel_m: float) -> FloatArray:
    """One point (the first) per occupied voxel."""
    if len(points_m) == 0:
        return points_m.reshape(0, 3)
    keys = np.floor(points_m / voxel_m).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points_m[np.sort(first)]


def frame_points(frame: RGBDFrame, stride: int = 2, max_depth_m: float = 1.2) -> FloatArray:
    """The frame's valid depth pixels as points in the base frame (every ``stride``-th pixel)."""
    p_cam, valid = depth_to_points(frame.intrinsics, frame.depth_m, stride)
    p_cam = p_cam[valid & (p_cam[:, 2] < max_depth_m)]
    T = frame.T_base_camera
    return p_cam @ T[:3, :3].T + T[:3, 3]


@dataclass
class ObstacleCloud:
    """The scan's surfaces, merged over views on a voxel grid."""

    voxel_m: float = 0.005
    points_m: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))

    def add_frame(self, frame: RGBDFrame) -> None:
        merged = np.concatenate([self.points_m, frame_points(frame)])
        self.points_m = voxel_downsample(merged, self.voxel_m)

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

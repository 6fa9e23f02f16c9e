"""Search poses (paper, "Computing Initial Pose"): where to look when the tip camera does not see the berry.

From the initial pose: turn left and right (about the vertical through the tip camera, in case the berry is
beside the view), then up and down within the approach plane; then back off along the approach line and
repeat; then further candidates (other approach angles, the other gripper roll). Pure geometry: the
pipeline filters the poses through inverse kinematics and visits them in order within a time budget.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robot.approach import UP, ApproachPlane, initial_tip_pose
from robot.transforms import FloatArray, axis_angle_to_matrix


@dataclass(frozen=True)
class SearchConfig:
    turn_rad: float = math.radians(25.0)
    """Left/right turn about the vertical through the tip camera."""
    tilt_rad: float = math.radians(20.0)
    """Up/down turn about the plane's normal through the tip camera."""
    offset_step_m: float = 0.04
    """How much further back each round of the search starts."""
    offset_rounds: int = 1
    """Rounds at increased offsets after the first (so 1 means offsets d and d + step)."""
    candidate_angles_rad: tuple[float, ...] = (math.radians(15.0), math.radians(-15.0))
    """Approach angles relative to the calibrated one, tried last, each also with the other gripper roll."""
    dwell_s: float = 0.2
    """Time to look at each pose (several tip frames) before moving on."""
    budget_s: float = 12.0
    """Simulated or real time allowed for the whole search, moves included."""


@dataclass(frozen=True)
class SearchPose:
    label: str
    T_base_tip: FloatArray
    angle_rad: float
    offset_m: float
    flipped: bool


def turned(T_base_tip: FloatArray, axis: FloatArray, angle_rad: float) -> FloatArray:
    """The tip pose rotated by ``angle_rad`` about ``axis`` (base frame) through the tip's own position."""
    T = T_base_tip.copy()
    T[:3, :3] = axis_angle_to_matrix(np.asarray(axis, float), angle_rad) @ T_base_tip[:3, :3]
    return T


def search_poses(
    plane: ApproachPlane,
    p_base_berry_m: FloatArray,
    angle_rad: float,
    offset_m: float,
    flipped: bool,
    cfg: SearchConfig = SearchConfig(),
    roll_rad: float = 0.0,
) -> list[SearchPose]:
    """Every pose the search may visit, in order; the first is the initial pose itself (the plan's roll kept)."""
    poses: list[SearchPose] = []

    def ring(angle: float, offset: float, flip: bool, tag: str) -> None:
        T0 = initial_tip_pose(plane, p_base_berry_m, angle, offset, flip, roll_rad)
        poses.append(SearchPose(f"{tag}", T0, angle, offset, flip))
        for name, axis, a in (
            ("left", UP, cfg.turn_rad),
            ("right", UP, -cfg.turn_rad),
            ("up", plane.normal, cfg.tilt_rad),
            ("down", plane.normal, -cfg.tilt_rad),
        ):
            poses.append(SearchPose(f"{tag}/{name}", turned(T0, axis, a), angle, offset, flip))

    for r in range(cfg.offset_rounds + 1):
        ring(angle_rad, offset_m + r * cfg.offset_step_m, flipped, "initial" if r == 0 else f"offset+{r}")
    for da in cfg.candidate_angles_rad:
        for flip in (flipped, not flipped):
            poses.append(
                SearchPose(
                    f"candidate{math.degrees(da):+.0f}deg{'/flipped' if flip != flipped else ''}",
                    initial_tip_pose(plane, p_base_berry_m, angle_rad + da, offset_m, flip, roll_rad),
                    angle_rad + da,
                    offset_m,
                    flip,
                )
            )
    return poses

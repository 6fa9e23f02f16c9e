"""Initial-pose geometry of Detect2Grasp (paper, "Computing Initial Pose"), as pure functions.

The approach plane holds the ray from the base camera to the berry and the vertical axis; the gripper
approaches within it at an angle interpolated from a calibration over the arm's workspace, and starts
offset back from the berry along that line. Frames: base_link, z up. Angles: positive approach angle
means the gripper points downwards (it comes from above).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import Delaunay

from robot.transforms import FloatArray, make_transform

UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class ApproachPlane:
    origin_m: FloatArray  # the base camera's optical centre
    horizontal: FloatArray  # unit, horizontal, from the camera towards the berry
    normal: FloatArray  # unit, horizontal, normal of the plane (horizontal x up)

    def direction(self, angle_rad: float) -> FloatArray:
        """Unit approach direction in the plane, ``angle_rad`` below the horizontal."""
        return np.cos(angle_rad) * self.horizontal - np.sin(angle_rad) * UP

    def polygon(self, p_berry_m: FloatArray, beyond_m: float = 0.1, height_m: float = 0.25) -> FloatArray:
        """Four corners (4, 3) of the plane's patch from the camera to just past the berry, for a viewer."""
        along = float(np.dot(np.asarray(p_berry_m) - self.origin_m, self.horizontal)) + beyond_m
        z0, z1 = float(p_berry_m[2]) - height_m, float(p_berry_m[2]) + height_m
        a, b = self.origin_m.copy(), self.origin_m + self.horizontal * along
        return np.array([[a[0], a[1], z0], [b[0], b[1], z0], [b[0], b[1], z1], [a[0], a[1], z1]])


def yawed(plane: ApproachPlane, yaw_rad: float, p_pivot_m: FloatArray) -> ApproachPlane:
    """The plane turned by ``yaw_rad`` about the vertical through ``p_pivot_m`` (the berry): an approach from a
    little to the side, for when the camera's own plane is out of the arm's reach."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    pivot = np.asarray(p_pivot_m, float)
    return ApproachPlane(pivot + R @ (plane.origin_m - pivot), R @ plane.horizontal, R @ plane.normal)


class DegenerateApproach(ValueError):
    """The berry is straight above or below the camera: the plane is not defined."""


def approach_plane(p_base_camera_m: FloatArray, p_base_berry_m: FloatArray) -> ApproachPlane:
    ray = np.asarray(p_base_berry_m, float) - np.asarray(p_base_camera_m, float)
    horizontal = ray - np.dot(ray, UP) * UP
    n = float(np.linalg.norm(horizontal))
    if n < 1e-6:
        raise DegenerateApproach("the berry is vertically above or below the camera; no approach plane")
    horizontal /= n
    return ApproachPlane(np.asarray(p_base_camera_m, float), horizontal, np.cross(horizontal, UP))


def initial_tip_pose(
    plane: ApproachPlane,
    p_base_berry_m: FloatArray,
    angle_rad: float,
    offset_m: float,
    flipped: bool = False,
    roll_rad: float = 0.0,
) -> FloatArray:
    """T_base_tip: the tip camera ``offset_m`` back from the berry along the approach line, looking at it.

    Tip axes: z along the approach, x along the plane normal (fingers close horizontally, so the stalk above
    a hanging berry passes between them), y = z x x. ``flipped`` turns the gripper half a turn about the
    approach line (same finger plane, image upside down): the bent distal link often reaches only one of the two.
    ``roll_rad`` then turns it a little further about the approach line (fingers closing at a slant), which moves
    the wrist and the bent link up or down by a few centimetres.
    """
    z = plane.direction(angle_rad)
    x = -plane.normal if flipped else plane.normal
    if roll_rad:
        x = math.cos(roll_rad) * x + math.sin(roll_rad) * np.cross(z, x)
    y = np.cross(z, x)
    return make_transform(np.column_stack([x, y, z]), np.asarray(p_base_berry_m, float) - offset_m * z)


@dataclass(frozen=True)
class ApproachCalibration:
    """Desirable approach angles at points of the workspace boundary, linearly interpolated inside their hull."""

    points_m: FloatArray  # (N, 3), base frame
    angles_rad: FloatArray  # (N,)
    flipped: NDArray[np.bool_] | None = None
    """(N,) which gripper roll reached each point (see ``initial_tip_pose``); None: unflipped everywhere."""

    def __post_init__(self) -> None:
        if self.points_m.ndim != 2 or self.points_m.shape[1] != 3 or len(self.points_m) != len(self.angles_rad):
            raise ValueError("points_m must be (N, 3) with one angle per point")
        if self.flipped is not None and len(self.flipped) != len(self.points_m):
            raise ValueError("flipped needs one flag per point")
        if len(self.points_m) < 4:
            raise ValueError("an approach calibration needs at least 4 points spanning a volume")

    @cached_property
    def _hull(self) -> Delaunay:
        return Delaunay(self.points_m)

    def flipped_at(self, p_base_m: FloatArray) -> bool:
        """The gripper roll of the nearest calibration point (a roll cannot be interpolated)."""
        if self.flipped is None:
            return False
        nearest = int(np.argmin(np.linalg.norm(self.points_m - np.asarray(p_base_m, float), axis=1)))
        return bool(self.flipped[nearest])

    def angle_at(self, p_base_m: FloatArray) -> tuple[float, bool]:
        """(angle, inside): barycentric interpolation in the Delaunay simplex holding the point; outside the
        hull, the angle of the nearest calibration point and ``inside`` False."""
        p = np.asarray(p_base_m, float)
        simplex = int(self._hull.find_simplex(p))
        if simplex < 0:
            nearest = int(np.argmin(np.linalg.norm(self.points_m - p, axis=1)))
            return float(self.angles_rad[nearest]), False
        T = self._hull.transform[simplex]
        bary = T[:3] @ (p - T[3])
        weights = np.append(bary, 1.0 - bary.sum())
        vertices = self._hull.simplices[simplex]
        return float(weights @ self.angles_rad[vertices]), True

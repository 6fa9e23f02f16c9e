"""Pinhole camera geometry: intrinsics, projection and deprojection as pure functions, and the point clouds of depth
images.

Points are in an optical frame (z forward, x right, y down), metres; pixels are (u_px, v_px) with the
origin at the top-left corner of the top-left pixel, so the centre of pixel (0, 0) is (0.5, 0.5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Intrinsics:
    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float

    @classmethod
    def from_vertical_fov(cls, width_px: int, height_px: int, vfov_rad: float) -> Intrinsics:
        """Square pixels, principal point at the image centre, vertical field of view given."""
        f = (height_px / 2.0) / math.tan(vfov_rad / 2.0)
        return cls(width_px, height_px, f, f, width_px / 2.0, height_px / 2.0)

    @classmethod
    def from_horizontal_fov(cls, width_px: int, height_px: int, hfov_rad: float) -> Intrinsics:
        f = (width_px / 2.0) / math.tan(hfov_rad / 2.0)
        return cls(width_px, height_px, f, f, width_px / 2.0, height_px / 2.0)

    @property
    def hfov_rad(self) -> float:
        return 2.0 * math.atan(self.width_px / (2.0 * self.fx_px))

    @property
    def vfov_rad(self) -> float:
        return 2.0 * math.atan(self.height_px / (2.0 * self.fy_px))

    @property
    def K(self) -> FloatArray:
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    def scaled(self, width_px: int, height_px: int) -> Intrinsics:
        """The same optics at another resolution."""
        sx, sy = width_px / self.width_px, height_px / self.height_px
        return Intrinsics(width_px, height_px, self.fx_px * sx, self.fy_px * sy, self.cx_px * sx, self.cy_px * sy)


def project(K: Intrinsics, p_camera: FloatArray) -> FloatArray:
    """Pixel coordinates (N, 2) of optical-frame points (N, 3); points behind the camera give NaN."""
    p = np.atleast_2d(np.asarray(p_camera, float))
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K.fx_px * p[:, 0] / z + K.cx_px
        v = K.fy_px * p[:, 1] / z + K.cy_px
    uv = np.stack([u, v], axis=1)
    uv[z <= 0] = np.nan
    return uv


def deproject(K: Intrinsics, uv_px: FloatArray, depth_m: FloatArray) -> FloatArray:
    """Optical-frame points (N, 3) at pixel coordinates (N, 2) with depth along z (N,)."""
    uv = np.atleast_2d(np.asarray(uv_px, float))
    z = np.asarray(depth_m, float).reshape(-1)
    x = (uv[:, 0] - K.cx_px) / K.fx_px * z
    y = (uv[:, 1] - K.cy_px) / K.fy_px * z
    return np.stack([x, y, z], axis=1)


def depth_to_points(
    K: Intrinsics, depth_m: NDArray[np.floating], stride: int = 1
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Points (H*W/stride^2, 3) of a depth image at pixel centres, and the mask of valid (non-zero) depth."""
    d = np.asarray(depth_m, float)[::stride, ::stride]
    vs, us = np.mgrid[0 : depth_m.shape[0] : stride, 0 : depth_m.shape[1] : stride]
    uv = np.stack([us.ravel() + 0.5, vs.ravel() + 0.5], axis=1)
    pts = deproject(K, uv, d.ravel())
    return pts, d.ravel() > 0


def depth_millimetres(depth_m: NDArray[np.floating]) -> NDArray[np.uint16]:
    """Depth in metres as whole millimetres in 16 bits, as depth images are written (0, no depth, stays 0; beyond
    65.535 m saturates)."""
    return np.clip(np.round(np.asarray(depth_m) * 1000.0), 0, 65535).astype(np.uint16)


def voxel_downsample(points_m: FloatArray, voxel_m: float) -> NDArray[np.intp]:
    """Indices (ascending) of one point in each occupied cube of side ``voxel_m`` (cubes aligned to the origin): the
    first of its points in input order. Overlapping views of one surface thin to one point a cube (the 3D view draws
    them so, the clearance check counts them so); points that are not finite are dropped."""
    if not voxel_m > 0:
        raise ValueError(f"voxel_m must be positive, got {voxel_m}")
    p = np.asarray(points_m, float).reshape(-1, 3)
    finite = np.flatnonzero(np.isfinite(p).all(axis=1))
    cells = np.floor(p[finite] / voxel_m).astype(np.int64)
    order = np.lexsort(cells.T[::-1])  # stable: within a cube, input order
    cells = cells[order]
    starts = np.ones(len(cells), bool)
    starts[1:] = (cells[1:] != cells[:-1]).any(axis=1)
    return np.sort(finite[order[starts]])

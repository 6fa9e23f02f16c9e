"""RGB-D localisation: a berry's centre in the base frame from a detection box and aligned depth.

The depth inside a box mixes the berry's front surface with leaves in front and background behind,
plus flying and missing pixels. We keep the central disc of the box, take the densest cluster of
depths (the berry's front surface), reject outliers by their median absolute deviation, then move
from the surface to the centre by the berry's radius along the viewing ray. A box cut by one side of the
image is the visible part of a round berry: its uncut extent gives the diameter, and the centre lies half a
diameter in from the box's inner side, not at the middle of the visible part.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from perception.camera import FloatArray, Intrinsics, deproject
from perception.detection import Detection

DEFAULT_RADIUS_M = 0.0125
"""Cherry tomatoes are 2-3 cm across."""
RADIUS_BOUNDS_M = (0.008, 0.02)
EDGE_PX = 1.0
"""A box side within this many pixels of the image's border is taken to be cut by it."""


class LocalizationFailure(str, enum.Enum):
    NO_DEPTH = "no_depth"  # too few valid depth pixels on the berry
    INCONSISTENT_DEPTH = "inconsistent_depth"  # the depths on the berry disagree too much
    OUT_OF_RANGE = "out_of_range"  # closer or farther than the camera measures reliably
    BOX_OUTSIDE_IMAGE = "box_outside_image"


@dataclass(frozen=True)
class LocalizationConfig:
    core_fraction: float = 0.6
    """Use the central disc of the box, this fraction of its size (edges carry flying pixels)."""
    min_pixels: int = 6
    cluster_width_m: float = 0.015
    """Depths within this of the densest depth count as the berry's surface."""
    max_spread_m: float = 0.02
    min_fraction: float = 0.35
    """Share of the disc's valid depths that must agree on one surface."""
    range_m: tuple[float, float] = (0.12, 2.0)


@dataclass(frozen=True)
class Localization:
    p_camera_m: FloatArray | None
    p_base_m: FloatArray | None
    sigma_m: float
    """One-sigma uncertainty of the centre (isotropic approximation)."""
    radius_m: float
    n_pixels: int
    failure: LocalizationFailure | None = None
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.failure is None


def estimate_radius_m(box_width_px: float, box_height_px: float, surface_depth_m: float, K: Intrinsics) -> float:
    """Radius from the box's larger side (the smaller one is often cut by occlusion)."""
    r = 0.5 * max(box_width_px / K.fx_px, box_height_px / K.fy_px) * surface_depth_m
    return float(np.clip(r, *RADIUS_BOUNDS_M))


def localize(
    det: Detection,
    depth_m: NDArray[np.floating],
    K: Intrinsics,
    T_base_camera: FloatArray,
    cfg: LocalizationConfig = LocalizationConfig(),
) -> Localization:
    """Centre of the berry in ``det``; ``depth_m`` is aligned to the image the box came from (0 = missing)."""
    h, w = depth_m.shape
    x1, y1, x2, y2 = max(0.0, det.x1_px), max(0.0, det.y1_px), min(float(w), det.x2_px), min(float(h), det.y2_px)
    if x2 - x1 < 1 or y2 - y1 < 1:
        return _failed(LocalizationFailure.BOX_OUTSIDE_IMAGE, "box lies outside the depth image", 0)
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    rx, ry = (x2 - x1) / 2 * cfg.core_fraction, (y2 - y1) / 2 * cfg.core_fraction
    u0, u1 = int(np.floor(cx - rx)), int(np.ceil(cx + rx))
    v0, v1 = int(np.floor(cy - ry)), int(np.ceil(cy + ry))
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, w), min(v1, h)
    vs, us = np.mgrid[v0:v1, u0:u1]
    inside = ((us + 0.5 - cx) / max(rx, 0.5)) ** 2 + ((vs + 0.5 - cy) / max(ry, 0.5)) ** 2 <= 1.0
    d = np.asarray(depth_m, float)[v0:v1, u0:u1][inside]
    d = d[(d > 0) & np.isfinite(d)]
    if len(d) < cfg.min_pixels:
        return _failed(
            LocalizationFailure.NO_DEPTH, f"{len(d)} valid depth pixels on the berry, need {cfg.min_pixels}", len(d)
        )
    # The densest depth (4 mm bins): the berry fills most of the central disc, leaves and background less.
    counts, edges = np.histogram(d, bins=np.arange(d.min(), d.max() + 0.008, 0.004))
    counts = np.convolve(counts, [1, 2, 1], mode="same")
    mode = float(edges[int(np.argmax(counts))] + 0.002)
    surface = d[(d >= mode - cfg.cluster_width_m * 2 / 3) & (d <= mode + cfg.cluster_width_m)]
    if len(surface) < cfg.min_fraction * len(d) or len(surface) < cfg.min_pixels:
        return _failed(
            LocalizationFailure.INCONSISTENT_DEPTH,
            f"only {len(surface)} of {len(d)} depth pixels agree on a surface",
            len(surface),
        )
    med = float(np.median(surface))
    mad = float(np.median(np.abs(surface - med))) * 1.4826
    kept = surface[np.abs(surface - med) <= max(3 * mad, 0.003)]
    z_surface = float(np.median(kept))
    spread = float(np.std(kept))
    if spread > cfg.max_spread_m:
        return _failed(
            LocalizationFailure.INCONSISTENT_DEPTH, f"depth spread {spread * 100:.1f} cm on the berry", len(kept)
        )
    if not cfg.range_m[0] <= z_surface <= cfg.range_m[1]:
        return _failed(
            LocalizationFailure.OUT_OF_RANGE,
            f"berry surface at {z_surface:.2f} m, outside {cfg.range_m[0]}-{cfg.range_m[1]} m",
            len(kept),
        )
    radius = estimate_radius_m(det.size_px[0], det.size_px[1], z_surface, K)
    ux, uy = uncut_center_px((x1, y1, x2, y2), w, h, K)
    p_surface = deproject(K, np.array([[ux, uy]]), np.array([z_surface]))[0]
    ray = p_surface / np.linalg.norm(p_surface)
    p_center = p_surface + ray * radius * _surface_to_center(cfg.core_fraction)
    p_base = (T_base_camera @ np.append(p_center, 1.0))[:3]
    sigma = float(np.hypot(spread / np.sqrt(len(kept)) + 0.002, radius * 0.3))
    return Localization(p_center, p_base, sigma, radius, len(kept))


def uncut_center_px(box: tuple[float, float, float, float], w: int, h: int, K: Intrinsics) -> tuple[float, float]:
    """The image position of a round berry's centre from its box (clipped to the image): the box's middle, except
    where one side of the image cuts the box and the uncut extent is the larger. Then the uncut extent is the
    diameter and the centre lies half of it in from the box's inner side. A box cut on two sides stays as it is.
    When the centre itself lies outside the image, the uncut extent is a chord, shorter than the diameter: the
    estimate then falls short of the true centre, but less than the box's middle does."""
    x1, y1, x2, y2 = box
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    left, right, top, bottom = x1 <= EDGE_PX, x2 >= w - EDGE_PX, y1 <= EDGE_PX, y2 >= h - EDGE_PX
    across_u = (y2 - y1) * K.fx_px / K.fy_px  # the diameter in horizontal pixels, from the vertical extent
    across_v = (x2 - x1) * K.fy_px / K.fx_px
    if left != right and not (top or bottom) and across_u > x2 - x1:
        cx = x2 - across_u / 2 if left else x1 + across_u / 2
    if top != bottom and not (left or right) and across_v > y2 - y1:
        cy = y2 - across_v / 2 if top else y1 + across_v / 2
    return cx, cy


def _surface_to_center(core_fraction: float) -> float:
    """Depth from the typical surface point of a sphere's central disc to its centre, in radii.

    Over a disc of ``a`` radii, the mean of sqrt(1 - rho^2) is 2 / (3 a^2) * (1 - (1 - a^2)^1.5).
    """
    a = float(np.clip(core_fraction, 1e-3, 1.0))
    return 2.0 / (3.0 * a * a) * (1.0 - (1.0 - a * a) ** 1.5)


def _failed(reason: LocalizationFailure, detail: str, n_pixels: int) -> Localization:
    return Localization(None, None, float("inf"), 0.0, int(n_pixels), reason, detail)

"""Ground truth seen through a camera: which berries are where in an image (simulator and scorer only)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from perception.camera import Intrinsics, project
from robot.transforms import FloatArray, invert, transform_points
from sim.render import RenderResult
from sim.world import SimWorld


@dataclass(frozen=True)
class BerryView:
    berry_id: str
    ripe: bool
    p_camera_m: FloatArray
    box_px: tuple[float, float, float, float] | None  # visible part, x1 y1 x2 y2, pixel edges
    visible_fraction: float


def projected_disc_area_px(K: Intrinsics, p_camera: FloatArray, radius_m: float) -> float:
    """Pixels a sphere would cover with nothing in front of it, clipped to the image."""
    z = float(p_camera[2])
    if z <= radius_m:
        return float(K.width_px * K.height_px)
    uv = project(K, p_camera[None])[0]
    r_px = K.fx_px * radius_m / np.sqrt(max(z * z - radius_m * radius_m, 1e-12))
    r_py = K.fy_px * radius_m / np.sqrt(max(z * z - radius_m * radius_m, 1e-12))
    x0, x1 = int(max(0, np.floor(uv[0] - r_px))), int(min(K.width_px, np.ceil(uv[0] + r_px)))
    y0, y1 = int(max(0, np.floor(uv[1] - r_py))), int(min(K.height_px, np.ceil(uv[1] + r_py)))
    if x0 >= x1 or y0 >= y1:
        return 0.0
    ys, xs = np.mgrid[y0:y1, x0:x1]
    inside = ((xs + 0.5 - uv[0]) / r_px) ** 2 + ((ys + 0.5 - uv[1]) / r_py) ** 2 <= 1.0
    return float(inside.sum())


Stretch = tuple[float, float, float]
"""How a berry's outline departs from a disc in an image: the unit image direction (u, v) of its vertical axis and
the outline's semi-axis along it over its radius across (1: a disc)."""


def silhouette_stretch(T_camera_base: FloatArray, K: Intrinsics, center_m: FloatArray, elongation: float) -> Stretch:
    """The outline of a berry ``elongation`` times as tall as wide (``sim.meshes.ellipsoid``), seen from a camera,
    as the orthographic view at its centre gives it: the vertical semi-axis seen at an angle from the line of
    sight shows ``sqrt(e^2 sin^2 + cos^2)`` of the radius, and the axis looked along is seen as a disc."""
    p = transform_points(T_camera_base, np.asarray(center_m, float))
    up = T_camera_base[:3, :3] @ np.array([0.0, 0.0, 1.0])
    cos = float(up @ p) / float(np.linalg.norm(p))
    ratio = float(np.sqrt(elongation**2 * (1.0 - cos * cos) + cos * cos))
    uv = project(K, np.stack([p, p + 1e-3 * up]))
    d = uv[1] - uv[0]
    n = float(np.hypot(*d))
    if n < 1e-9:
        return (0.0, 1.0, 1.0)
    return (float(d[0] / n), float(d[1] / n), ratio)


def visible_box(body_ids: NDArray[np.int32], body: int) -> tuple[float, float, float, float] | None:
    """The box (x1 y1 x2 y2, pixel edges) of the pixels of ``body`` in a render's body ids; None where none shows."""
    ys, xs = np.nonzero(body_ids == body)
    if len(xs) == 0:
        return None
    return (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))


def berry_views(world: SimWorld, result: RenderResult, T_base_camera: FloatArray, K: Intrinsics) -> list[BerryView]:
    """Every berry in front of the camera with its visible box and visible fraction in this render."""
    T_camera_base = invert(T_base_camera)
    views = []
    by_id = {b.id: b for b in world.truth.layout.berries}
    ids, counts = np.unique(result.body, return_counts=True)
    pixel_count = dict(zip(ids.tolist(), counts.tolist(), strict=True))
    for body, berry_id in world.truth.berry_bodies.items():
        berry = by_id[berry_id]
        p_cam = transform_points(T_camera_base, berry.center_m)
        if p_cam[2] <= 0:
            continue
        full = projected_disc_area_px(K, p_cam, berry.radius_m)
        if berry.elongation != 1.0:  # an oval's outline is larger, or a flat berry's smaller, by its stretch
            full *= silhouette_stretch(T_camera_base, K, berry.center_m, berry.elongation)[2]
        if full <= 0:
            continue
        n_visible = pixel_count.get(body, 0)
        box = visible_box(result.body, body) if n_visible else None
        views.append(BerryView(berry_id, berry.ripe, p_cam, box, min(1.0, n_visible / full)))
    return views

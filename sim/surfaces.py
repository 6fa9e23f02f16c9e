"""Glossy berry surfaces over the renderer's flat-lit facets: the training renders and the live cameras share them.

pybullet's tiny renderer lights each facet flat; a real tomato is a smooth, glossy sphere with a darker limb and
specular highlights. ``texture_berries`` repaints each berry's own pixels (its segmentation mask, so the labels
stay as they were). The training renders draw a new look and a random light for every berry in every image;
the live cameras (``live_berry_surfaces``) give each berry one look for the life of the world and light it from
the scene's own light, so that nothing flickers from frame to frame and the highlights move as the camera does.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import NDArray

from perception.camera import Intrinsics, project
from robot.transforms import FloatArray, invert, transform_points
from sim.truth import Stretch, silhouette_stretch

if TYPE_CHECKING:
    from sim.world import SimWorld

Disc = tuple[int, float, float, float]
"""Body id, projected centre u and v, and radius, in pixels."""

MIN_RADIUS_PX = 2.5
"""Berries smaller than this are left as rendered: a few pixels across, there is nothing to see."""


def berry_discs(
    world: SimWorld, T_base_camera: FloatArray, K: Intrinsics, moved: dict[int, FloatArray] | None = None
) -> list[Disc]:
    """Body id, projected centre (u, v) and radius in pixels of every berry in front of the camera; ``moved`` gives
    the centres (base frame) of berries no longer where they grew (one held in the fingers)."""
    by_id = {b.id: b for b in world.truth.layout.berries}
    bodies = list(world.truth.berry_bodies.items())
    if not bodies:
        return []
    moved = moved or {}
    centres = np.array([moved.get(body, by_id[name].center_m) for body, name in bodies], float)
    radii = np.array([by_id[name].radius_m for _, name in bodies], float)
    T_camera_base = invert(T_base_camera)
    p = np.array([transform_points(T_camera_base, c) for c in centres])  # one by one: the same bits as ever
    front = p[:, 2] > radii
    uv = project(K, p[front])
    r_px = K.fx_px * radii[front] / p[front, 2]
    ids = [body for (body, _), f in zip(bodies, front, strict=True) if f]
    return [(b, float(u), float(v), float(r)) for b, (u, v), r in zip(ids, uv, r_px, strict=True)]


def berry_stretches(world: SimWorld, T_base_camera: FloatArray, K: Intrinsics) -> dict[int, Stretch]:
    """The outline of each berry that is not a sphere (``RowConfig.berry_elongation``), by body id, for
    ``texture_berries``; empty where every berry is a sphere."""
    by_id = {b.id: b for b in world.truth.layout.berries}
    T_camera_base = invert(T_base_camera)
    return {
        body: silhouette_stretch(T_camera_base, K, by_id[name].center_m, by_id[name].elongation)
        for body, name in world.truth.berry_bodies.items()
        if by_id[name].elongation != 1.0
    }


@dataclass(frozen=True)
class BerryLook:
    """One berry's drawn look; sizes are fractions of its radius in pixels, so one look fits every distance."""

    smooth: float
    """Blur sigma that smooths the facets away."""
    smooth_mix: float
    light: tuple[float, float, float] | None
    """Towards the light (disc axes), when the look draws its own."""
    shade: float
    limb: float
    mottle_field: NDArray[np.float32]
    mottle: float
    tint: NDArray[np.float32]
    spots: tuple[tuple[float, float, float, float, float, bool, float], ...]
    """Highlights: offset from the reflection point (x, y), size, aspect, angle, sharp edge, strength."""


def draw_look(g: np.random.Generator, own_light: bool = True) -> BerryLook:
    """A berry's look; ``own_light`` also draws a light towards the camera's side."""
    smooth, smooth_mix = float(g.uniform(0.08, 0.2)), float(g.uniform(0.4, 1.0))
    light = None
    if own_light:
        lx, ly = g.normal(0, 0.5, 2)
        lz = float(g.uniform(0.3, 1.0))
        norm = math.sqrt(lx * lx + ly * ly + lz * lz)
        light = (lx / norm, ly / norm, lz / norm)  # numpy scalars: the shading keeps their float64 precision
    shade, limb = float(g.uniform(0.1, 0.45)), float(g.uniform(0.0, 0.3))
    cells = int(g.integers(2, 5))
    field = g.standard_normal((cells, cells)).astype(np.float32)
    mottle = float(g.uniform(0.0, 0.08))
    tint = np.asarray([1.0, g.uniform(0.9, 1.0), g.uniform(0.8, 1.0)], np.float32) * 255.0
    spots = []
    for _ in range(int(g.choice([0, 1, 1, 1, 2, 3]))):
        dx, dy = float(g.normal(0, 0.2)), float(g.normal(0, 0.2))
        size, aspect, ang = float(g.uniform(0.05, 0.22)), float(g.uniform(1.0, 2.5)), float(g.uniform(0, np.pi))
        sharp = bool(g.random() < 0.3)  # a window or the film reflected: a sharper edge
        spots.append((dx, dy, size, aspect, ang, sharp, float(g.uniform(0.3, 1.0))))
    return BerryLook(smooth, smooth_mix, light, shade, limb, field, mottle, tint, tuple(spots))


def texture_berries(
    rgb: NDArray[np.uint8], body: NDArray[np.integer], discs: list[Disc],
    looks: np.random.Generator | Callable[[int], BerryLook],
    light: tuple[float, float, float] | None = None, stretches: dict[int, Stretch] | None = None,
) -> NDArray[np.uint8]:  # fmt: skip
    """Real fruit are glossy spheres: the renderer draws flat-lit facets. Over each berry's own pixels (``discs``),
    smooth the facets away, shade the disc as a sphere under the light with a darker limb, mottle it a little and
    add zero to three specular highlights, soft spots or sharp window reflections. The mask, and so the label, is
    unchanged.

    ``looks`` is either one generator that every berry draws its look from in turn (a new look each call), or a
    function from body id to a look (the live cameras: the same look in every frame). ``light`` is the unit vector
    towards the light in the disc's axes (image right, image down, towards the camera); ``None`` takes each look's
    own. With a given light the highlights sit about the point that mirrors it into the camera, and a berry lit
    from behind shows none. ``stretches``: by body id, the outlines of berries that are not spheres
    (``berry_stretches``), shaded as the spheroid they are."""
    out = rgb.copy()
    h, w = body.shape
    for bid, cx, cy, r in discs:
        if r < MIN_RADIUS_PX:
            continue
        stretch = (stretches or {}).get(bid)
        reach = r if stretch is None else r * max(1.0, stretch[2])
        x0, x1 = max(0, int(cx - reach) - 2), min(w, int(cx + reach) + 3)
        y0, y1 = max(0, int(cy - reach) - 2), min(h, int(cy + reach) + 3)
        if x1 - x0 < 2 or y1 - y0 < 2:
            continue
        m = body[y0:y1, x0:x1] == bid
        if m.sum() < 6:
            continue
        look = looks(bid) if callable(looks) else draw_look(looks, own_light=light is None)
        if light is None:
            assert look.light is not None
            lx, ly, lz = look.light
            spot_x, spot_y = 0.5 * lx, 0.5 * ly  # about halfway between the disc's centre and the light's side
        else:
            lx, ly, lz = light
            half = math.sqrt(lx * lx + ly * ly + (lz + 1.0) ** 2)  # the normal halfway to the light and the eye
            spot_x, spot_y = (lx / half, ly / half) if lz > 0.05 else (math.nan, math.nan)
        patch = out[y0:y1, x0:x1].astype(np.float32)
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        u, v = (xx + 0.5 - cx) / r, (yy + 0.5 - cy) / r
        if stretch is not None:  # the part along the vertical axis shrunk to the sphere's: the spheroid's normal
            au, av, k = stretch
            along = u * au + v * av
            u, v = u + along * (1.0 / k - 1.0) * au, v + along * (1.0 / k - 1.0) * av
        nz = np.sqrt(np.clip(1.0 - u * u - v * v, 0.0, 1.0))
        sigma = max(0.6, r * look.smooth)
        mf = m.astype(np.float32)
        num = cv2.GaussianBlur(patch * mf[..., None], (0, 0), sigma)
        den = cv2.GaussianBlur(mf, (0, 0), sigma)[..., None]
        k = look.smooth_mix
        col = patch * (1 - k) + num / np.maximum(den, 1e-3) * k
        ndotl = np.clip(u * lx + v * ly + nz * lz, 0.0, 1.0)
        gain = 1.0 + look.shade * (ndotl - 0.6)
        gain *= 1.0 - look.limb * (1.0 - nz)
        field = cv2.resize(look.mottle_field, (x1 - x0, y1 - y0), interpolation=cv2.INTER_CUBIC)
        gain *= 1.0 + look.mottle * field
        col *= gain[..., None]
        if not math.isnan(spot_x):
            for dx, dy, size_r, aspect, ang, sharp, strength in look.spots:
                ox, oy, size = r * (spot_x + dx), r * (spot_y + dy), r * size_r
                if stretch is not None:  # where the spheroid's normal points there: further along its axis
                    along = (ox * stretch[0] + oy * stretch[1]) * (stretch[2] - 1.0)
                    ox, oy = ox + along * stretch[0], oy + along * stretch[1]
                hx, hy = cx + ox, cy + oy
                du, dv = xx + 0.5 - hx, yy + 0.5 - hy
                a = (du * math.cos(ang) + dv * math.sin(ang)) / size
                b = (-du * math.sin(ang) + dv * math.cos(ang)) / (size * aspect)
                spot = np.exp(-0.5 * (a * a + b * b))
                if sharp:
                    spot = np.clip((spot - 0.3) * 3.0, 0.0, 1.0)
                spot = (spot * strength)[..., None]
                col = col * (1 - spot) + look.tint * spot
        out[y0:y1, x0:x1][m] = np.clip(col[m].astype(np.float32), 0, 255).astype(np.uint8)  # rounded as before
    return out


@functools.lru_cache(maxsize=4096)
def _live_look(world_seed: int, body: int) -> BerryLook:
    return draw_look(np.random.default_rng([world_seed, 0x5EED, body]), own_light=False)


def live_berry_surfaces(
    rgb: NDArray[np.uint8], body: NDArray[np.integer], world: SimWorld, T_base_camera: FloatArray, K: Intrinsics,
    direction: tuple[float, float, float],
) -> NDArray[np.uint8]:  # fmt: skip
    """``texture_berries`` for a live camera: each berry's look is seeded by the world and its body id, so it is
    the same in every frame, and the scene's light ``direction`` (towards the light, base frame) lights it."""
    L = invert(T_base_camera)[:3, :3] @ np.asarray(direction, np.float64)
    L /= max(float(np.linalg.norm(L)), 1e-12)
    light = (float(L[0]), float(L[1]), float(-L[2]))  # optical z looks away from the camera; the disc's faces it
    seed = world.seed

    def look(bid: int) -> BerryLook:
        return _live_look(seed, bid)

    moved = {}
    if world.held is not None:
        held, T_grip_berry = world.held
        moved[held] = (world.T_base_frame("gripper_base") @ T_grip_berry)[:3, 3]
    stretches = {b: s for b, s in berry_stretches(world, T_base_camera, K).items() if b not in moved}
    return texture_berries(rgb, body, berry_discs(world, T_base_camera, K, moved), look, light, stretches)

"""Glossy berry surfaces in the live cameras: only berry pixels change, each berry keeps its look from frame to
frame, and the highlights follow the scene's light."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from sim.backend import make_sim_backend
from sim.config import get_scene
from sim.surfaces import BerryLook, live_berry_surfaces, texture_berries


def _disc_scene() -> tuple[np.ndarray, np.ndarray]:
    h, w = 120, 160
    yy, xx = np.mgrid[:h, :w]
    body = np.full((h, w), 4, np.int32)
    body[(xx - 80.5) ** 2 + (yy - 60.5) ** 2 < 40**2] = 2
    rgb = np.full((h, w, 3), 90, np.uint8)
    rgb[body == 2] = (170, 30, 25)
    return rgb, body


_PLAIN = BerryLook(
    smooth=0.1, smooth_mix=1.0, light=None, shade=0.3, limb=0.1, mottle_field=np.zeros((2, 2), np.float32),
    mottle=0.0, tint=np.full(3, 255.0, np.float32), spots=((0.0, 0.0, 0.1, 1.0, 0.0, False, 1.0),),
)  # fmt: skip


@pytest.mark.parametrize(
    ("light", "side"),
    [((0.0, 0.0, 1.0), (0, 0)), ((0.8, 0.0, 0.6), (1, 0)), ((0.0, -0.8, 0.6), (0, -1))],
)
def test_the_highlight_sits_where_the_sphere_mirrors_the_light(
    light: tuple[float, float, float], side: tuple[int, int]
) -> None:
    rgb, body = _disc_scene()
    out = texture_berries(rgb, body, [(2, 80.5, 60.5, 40.0)], lambda _: _PLAIN, light)
    assert (out[body != 2] == rgb[body != 2]).all()
    white = out.astype(int).min(axis=2) * (body == 2)  # a highlight raises all three channels
    y, x = np.unravel_index(int(np.argmax(white)), white.shape)
    assert white[y, x] > 200
    dx, dy = (x + 0.5 - 80.5) / 40.0, (y + 0.5 - 60.5) / 40.0
    lx, ly, lz = light
    half = np.hypot(np.hypot(lx, ly), lz + 1.0)  # the normal halfway between the light and the camera
    assert (dx, dy) == pytest.approx((lx / half, ly / half), abs=0.08)
    assert np.sign(round(dx, 1)) == side[0] and np.sign(round(dy, 1)) == side[1]


def test_a_berry_lit_from_behind_shows_no_highlight_and_is_darker() -> None:
    rgb, body = _disc_scene()
    front = texture_berries(rgb, body, [(2, 80.5, 60.5, 40.0)], lambda _: _PLAIN, (0.0, 0.0, 1.0))
    behind = texture_berries(rgb, body, [(2, 80.5, 60.5, 40.0)], lambda _: _PLAIN, (0.0, 0.0, -1.0))
    assert behind[body == 2].min(axis=1).max() < 60  # nothing near white
    assert behind[body == 2, 0].mean() < front[body == 2, 0].mean()


def test_live_cameras_paint_only_berries_with_a_look_that_stays() -> None:
    scene = get_scene("base")
    backend, world = make_sim_backend(scene, seed=2)
    flat_backend, flat_world = make_sim_backend(replace(scene, berry_surfaces=False), seed=2)
    try:
        frame, result = backend.base_camera.capture_with_render()
        flat, _ = flat_backend.base_camera.capture_with_render()
        berry = np.isin(result.body, list(world.truth.berry_bodies))
        changed = (frame.color != flat.color).any(axis=2)
        assert changed[berry].mean() > 0.3  # the berries are repainted ...
        assert not changed[~berry].any()  # ... and nothing else (same noise, same exposure at 1x)
        # The same view again gives the same paint: the look belongs to the berry, not to the frame.
        T, K = world.T_base_camera_true(), backend.base_camera.intrinsics
        light = scene.lighting.direction
        once = live_berry_surfaces(result.rgb, result.body, world, T, K, light)
        again = live_berry_surfaces(result.rgb, result.body, world, T, K, light)
        assert (once == again).all() and (once != result.rgb).any()
        tip, tip_result = backend.tip_camera.latest_with_render()
        flat_tip = flat_backend.tip_camera.latest().image
        tip_berry = np.isin(tip_result.body, list(world.truth.berry_bodies))
        assert tip_berry.sum() > 500  # berries in the tip camera's view from the arm's home pose
        tip_changed = (tip.image.astype(int) - flat_tip).any(axis=2)
        assert tip_changed[tip_berry].mean() > 0.3
    finally:
        world.close()
        flat_world.close()

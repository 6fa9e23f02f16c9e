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


def test_an_oval_berry_is_shaded_to_the_ends_of_its_outline_with_a_highlight_where_the_light_mirrors() -> None:
    """A berry 1.5 times as tall as wide (``RowConfig.berry_elongation``): its outline reaches past the disc of its
    radius, and without its stretch the shading stopped at that disc, leaving the ends as rendered."""
    h, w = 160, 160
    yy, xx = np.mgrid[:h, :w]
    body = np.full((h, w), 4, np.int32)
    oval = ((xx + 0.5 - 80.5) / 30.0) ** 2 + ((yy + 0.5 - 80.5) / 45.0) ** 2 < 1.0
    body[oval] = 2
    rgb = np.full((h, w, 3), 90, np.uint8)
    rgb[oval] = (170, 30, 25)
    ends = oval & (np.abs(yy + 0.5 - 80.5) > 33)  # beyond the disc's reach (30 px and its 2 px margin)
    disc = [(2, 80.5, 80.5, 30.0)]
    as_disc = texture_berries(rgb, body, disc, lambda _: _PLAIN, (0.0, -0.6, 0.8))
    as_oval = texture_berries(rgb, body, disc, lambda _: _PLAIN, (0.0, -0.6, 0.8), {2: (0.0, -1.0, 1.5)})
    assert (as_disc[ends] == rgb[ends]).all()
    assert (as_oval[ends] != rgb[ends]).any(axis=1).mean() > 0.9
    assert (as_oval[~oval] == rgb[~oval]).all()
    white = as_oval.astype(int).min(axis=2) * oval
    y, x = np.unravel_index(int(np.argmax(white)), white.shape)
    # The light lies up and towards the camera: the highlight sits on the upper half, as far up the taller outline as
    # the sphere's would sit up its disc (the normal halfway to the light and the eye: 0.32 of the way).
    assert white[y, x] > 200 and x + 0.5 == pytest.approx(80.5, abs=2)
    assert (80.5 - (y + 0.5)) / 45.0 == pytest.approx(0.6 / np.hypot(0.6, 1.8), abs=0.06)


def test_berry_shapes_draw_taller_or_flatter_outlines_in_the_same_world() -> None:
    """``RowConfig.berry_elongation`` changes the drawn berries only: the same layout, the same centres, and in a
    base-camera render outlines as wide as the spheres' but taller by about the elongation."""
    from perception.camera import Intrinsics
    from sim.render import render
    from sim.truth import berry_views, silhouette_stretch
    from sim.world import SimWorld

    base = get_scene("base")
    heights: dict[float, dict[str, tuple[float, float]]] = {}
    for e in (1.0, 1.3):
        world = SimWorld(replace(base, row=replace(base.row, berry_elongation=(e, e))), seed=3)
        try:
            T = world.T_base_camera_true()
            bc = world.scene.base_camera
            K = Intrinsics.from_vertical_fov(bc.width_px, bc.height_px, np.radians(bc.vfov_deg))
            result = render(world.client, T, K, bc.near_m, bc.far_m, world.scene.lighting)
            views = {v.berry_id: v for v in berry_views(world, result, T, K) if v.box_px is not None}
            heights[e] = {
                b: (v.box_px[2] - v.box_px[0], v.box_px[3] - v.box_px[1])
                for b, v in views.items()
                if v.visible_fraction >= 0.99  # nothing in front of it
            }
            if e != 1.0:
                assert all(b.elongation == e for b in world.truth.layout.berries)
                berry = world.truth.layout.berries[0]
                _, av, k = silhouette_stretch(np.linalg.inv(T), K, berry.center_m, e)
                assert av < -0.9 and 1.2 < k <= 1.3  # the base camera looks across: up in the image, nearly e
        finally:
            world.close()
    both = sorted(set(heights[1.0]) & set(heights[1.3]))
    assert len(both) >= 3
    widths = np.array([heights[1.3][b][0] / heights[1.0][b][0] for b in both])
    tall = np.array([heights[1.3][b][1] / heights[1.0][b][1] for b in both])
    assert np.median(widths) == pytest.approx(1.0, abs=0.08)
    assert np.median(tall) == pytest.approx(1.3, abs=0.1)

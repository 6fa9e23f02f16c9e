"""Sensor models: depth error grows with z^2, edges fly, pixels go missing, bright light saturates (or, through a
camera that exposes first, keeps its colour)."""

from __future__ import annotations

import numpy as np
import pytest

from sim.config import DepthNoise, Lighting
from sim.sensors import apply_depth_noise, auto_exposure, axial_sigma_m

F_PX = 565.0


def _noise_std(z: float, cfg: DepthNoise, seed: int = 0) -> float:
    depth = np.full((240, 320), z, dtype=np.float32)
    out = apply_depth_noise(depth, cfg, F_PX, np.random.default_rng(seed))
    valid = out > 0
    return float((out[valid] - z).std())


def test_axial_error_grows_with_square_of_distance() -> None:
    cfg = DepthNoise(dropout_fraction=0.0)
    s1, s2 = _noise_std(0.5, cfg), _noise_std(1.0, cfg)
    assert s2 / s1 == pytest.approx(4.0, rel=0.1)
    assert s1 == pytest.approx(float(axial_sigma_m(np.array(0.5), cfg)), rel=0.1)


def test_noise_off_is_exact_within_range() -> None:
    depth = np.array([[0.05, 0.4], [1.0, 9.0]], dtype=np.float32)
    out = apply_depth_noise(depth, DepthNoise(enabled=False), F_PX, np.random.default_rng(0))
    np.testing.assert_array_equal(out, np.array([[0.0, 0.4], [1.0, 0.0]], dtype=np.float32))


def test_missing_pixels_are_zero_at_the_configured_rate() -> None:
    depth = np.full((200, 200), 0.8, dtype=np.float32)
    out = apply_depth_noise(depth, DepthNoise(dropout_fraction=0.05), F_PX, np.random.default_rng(1))
    assert (out == 0).mean() == pytest.approx(0.05, abs=0.01)


def test_flying_pixels_and_occlusion_band_at_an_edge() -> None:
    # A near box (0.4 m) in front of a wall (1.2 m).
    depth = np.full((100, 200), 1.2, dtype=np.float32)
    depth[:, 100:140] = 0.4
    cfg = DepthNoise(dropout_fraction=0.0, subpixel_px=0.0, flying_pixel_probability=1.0)
    out = apply_depth_noise(depth, cfg, F_PX, np.random.default_rng(2))
    between = (out > 0.45) & (out < 1.15)
    assert between.any()  # flying pixels, at the edges only
    cols = np.nonzero(between.any(axis=0))[0]
    assert set(cols) <= {98, 99, 100, 101, 138, 139, 140, 141}
    # Left of the near object the right imager is blind: a band of missing pixels.
    band = int(F_PX * cfg.baseline_m * (1 / 0.4 - 1 / 1.2))
    missing_cols = np.nonzero((out == 0).all(axis=0))[0]
    assert len(missing_cols) >= band - 4
    assert missing_cols.max() < 100 and missing_cols.min() >= 100 - band - 2


def test_bright_light_saturates() -> None:
    rng = np.random.default_rng(0)
    scene = rng.integers(40, 140, (120, 160, 3)).astype(np.float32)
    for intensity, expect_clipped in ((1.0, False), (20.0, True)):
        lit = np.clip(scene * (0.55 + 0.45 * intensity), 0, 255).astype(np.uint8)  # the renderer clips
        out = auto_exposure(lit, Lighting(intensity=intensity))
        flat = (out == out.max()).mean()
        assert (flat > 0.5) == expect_clipped
        assert out.mean() <= max(lit.mean(), 1.0)


def test_the_exposed_20x_scene_keeps_ripe_berries_red_where_the_paper_scene_washes_them_out() -> None:
    """`light_20x_exposed`: the same row as `light_20x`, but its cameras expose before they clip
    (``Lighting.exposes_first``), so the ripe berries keep their colour in both cameras."""
    import cv2

    from sim.backend import make_sim_backend
    from sim.config import get_scene

    saturation = {}
    for name in ("light_20x", "light_20x_exposed"):
        backend, world = make_sim_backend(get_scene(name), seed=2)
        try:
            layout = world.truth.layout
            ripe = [body for body, berry in world.truth.berry_bodies.items() if layout.berry(berry).ripe]
            frame, result = backend.base_camera.capture_with_render()
            tip, tip_result = backend.tip_camera.latest_with_render()
            values = []
            for image, body in ((frame.color, result.body), (tip.image, tip_result.body)):
                mask = np.isin(body, ripe)
                assert mask.sum() > 200
                values.append(float(np.median(cv2.cvtColor(image, cv2.COLOR_RGB2HSV)[..., 1][mask])))
            saturation[name] = values
        finally:
            world.close()
    for clipped, exposed in zip(saturation["light_20x"], saturation["light_20x_exposed"], strict=True):
        assert exposed > clipped + 40, saturation

"""Sensor models applied to rendered images: exposure, colour noise, and D435i-like depth errors.

Pure functions of arrays and a seeded generator; sim/README.md documents each effect.
"""

from __future__ import annotations

import functools
from dataclasses import replace

import cv2
import numpy as np
from numpy.typing import NDArray

from sim.config import DepthNoise, Lighting, TipCameraConfig

EXPOSURE_TARGET_LEVEL = 140.0
"""Mean 8-bit level (mid grey) that auto exposure aims for, metered on the centre of the image."""


def auto_exposure(rgb: NDArray[np.uint8], lighting: Lighting) -> NDArray[np.uint8]:
    """Darken an over-lit image towards the target level, by at most the camera's range.

    The renderer has already clipped channels that the key light pushed past 255, so strong light
    leaves flat, desaturated highlights that exposure cannot bring back, as on a real sensor.
    """
    h, w = rgb.shape[:2]
    mean = float(rgb[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4].mean())
    if mean <= EXPOSURE_TARGET_LEVEL:
        return rgb
    gain = max(EXPOSURE_TARGET_LEVEL / mean, 1.0 / lighting.auto_exposure_max_reduction)
    return np.clip(rgb.astype(np.float32) * gain, 0, 255).astype(np.uint8)


def exposed_lighting(lighting: Lighting) -> Lighting:
    """The light as the renderer must draw it for a camera that shortens its exposure before its pixels clip
    (``Lighting.exposes_first``, the strength ``s``), rather than darkening clipped pixels afterwards
    (``auto_exposure``): every coefficient divided by ``g ** s``, where ``g`` brings the lit side of a surface facing
    the key light back to what 1x gives. So the lit side keeps its colour and the shade, lit by the ambient term
    alone, darkens by as much. ``s`` 0, or light of 1x or less, leaves the light as it is."""
    if lighting.exposes_first <= 0:
        return lighting
    full = lighting.ambient + lighting.diffuse * lighting.intensity
    g = max(1.0, full / (lighting.ambient + lighting.diffuse)) ** lighting.exposes_first
    return replace(lighting, ambient=lighting.ambient / g, intensity=lighting.intensity / g)


def add_color_noise(rgb: NDArray[np.uint8], std: float, rng: np.random.Generator) -> NDArray[np.uint8]:
    if std <= 0:
        return rgb
    noisy = rgb.astype(np.float32) + std * rng.standard_normal(rgb.shape, dtype=np.float32)
    return np.clip(noisy, 0, 255).astype(np.uint8)


_NOISE_BANK_SEED = 20261215


@functools.lru_cache(maxsize=4)
def _gaussian_bank(h: int, w: int) -> NDArray[np.float32]:
    """Unit Gaussian noise twice the image's size: each frame takes a window at a random offset (drawing a
    fresh field costs more than the render's own noise budget allows at 30 Hz)."""
    return np.random.default_rng(_NOISE_BANK_SEED).standard_normal((2 * h, 2 * w), dtype=np.float32)


def tip_camera_image(rgb: NDArray[np.uint8], cfg: TipCameraConfig, rng: np.random.Generator) -> NDArray[np.uint8]:
    """Analog camera look: soft optics, luminance and chroma noise, a faint line-to-line jitter."""
    img = cv2.GaussianBlur(rgb, (0, 0), cfg.blur_px) if cfg.blur_px > 0 else rgb
    h, w = img.shape[:2]
    oy, ox = (int(v) for v in rng.integers(0, (h, w)))
    sign = 1.0 if rng.random() < 0.5 else -1.0
    noise = _gaussian_bank(h, w)[oy : oy + h, ox : ox + w] * np.float32(sign * cfg.noise_std)
    noise += rng.normal(0.0, cfg.noise_std * 0.4, (h, 1)).astype(np.float32)  # line jitter
    chroma = rng.normal(0.0, cfg.chroma_noise_std, (h // 4 + 1, w // 4 + 1, 3)).astype(np.float32)
    out = np.asarray(cv2.resize(chroma, (w, h), interpolation=cv2.INTER_LINEAR), dtype=np.float32)
    out += noise[:, :, None]
    out += img
    return np.clip(out, 0, 255, out=out).astype(np.uint8)


def axial_sigma_m(depth_m: NDArray[np.floating], cfg: DepthNoise) -> NDArray[np.floating]:
    """RMS depth error of active stereo: sigma_z = z^2 * subpixel / (f * baseline)."""
    return depth_m**2 * (cfg.subpixel_px / (cfg.depth_focal_px * cfg.baseline_m))


def apply_depth_noise(
    depth_true_m: NDArray[np.float32],
    cfg: DepthNoise,
    color_focal_px: float,
    rng: np.random.Generator,
) -> NDArray[np.float32]:
    """The depth a D435i would report for a perfect depth image (0 = no data)."""
    z: NDArray[np.float64] = depth_true_m.astype(np.float64)
    valid = (z >= cfg.min_range_m) & (z <= cfg.max_range_m)
    if not cfg.enabled:
        return np.where(valid, z, 0.0).astype(np.float32)
    h, w = z.shape
    # Axial noise growing with z^2: part smooth (correlated blobs), part per pixel.
    coarse = rng.normal(0.0, 1.0, (h // 16 + 2, w // 16 + 2))
    smooth = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC).astype(np.float64)
    smooth = smooth / max(float(smooth.std()), 1e-9)
    white = rng.standard_normal((h, w), dtype=np.float32)
    c = cfg.correlated_fraction
    out = z + axial_sigma_m(z, cfg) * (np.sqrt(c) * smooth + np.sqrt(1.0 - c) * white)
    # Flying pixels: at depth edges the matcher mixes foreground and background.
    kernel = np.ones((3, 3), np.uint8)
    z_max = cv2.dilate(z, kernel)
    z_min = cv2.erode(z, kernel)
    edge = (z_max - z_min) > cfg.edge_jump_m
    fly = edge & (rng.random((h, w)) < cfg.flying_pixel_probability)
    out[fly] = z_min[fly] + rng.random(int(fly.sum())) * (z_max[fly] - z_min[fly])
    # Stereo occlusion: background just left of a near object is unseen by the right imager.
    if cfg.occlusion_band:
        # Pixel u is hidden from the right imager when some pixel u' > u lands left of it there:
        # d(u') - u' > d(u) - u. A running maximum from the right finds that in one pass per row.
        # Pixels with nothing behind them count as infinitely far (zero disparity).
        disparity = np.where(z > 0, color_focal_px * cfg.baseline_m / np.maximum(z, 1e-3), 0.0)
        g = disparity - np.arange(w)[None, :]
        max_right = np.maximum.accumulate(g[:, ::-1], axis=1)[:, ::-1]
        beyond = np.full_like(g, -np.inf)
        beyond[:, :-1] = max_right[:, 1:]
        valid &= ~(beyond > g)
    valid &= rng.random((h, w)) >= cfg.dropout_fraction
    return np.where(valid, out, 0.0).astype(np.float32)

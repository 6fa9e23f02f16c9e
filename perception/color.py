"""A classical colour-threshold detector: the baseline, and a fallback that needs no weights.

Ripe fruit: red hues with enough saturation; unripe: light yellow-green hues brighter than foliage.
Blobs are split by a distance transform so touching berries give separate boxes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from perception.detection import Detection, Label


@dataclass(frozen=True)
class ColorThresholds:
    """OpenCV HSV ranges (H in 0-179)."""

    ripe_hue_low: int = 170
    ripe_hue_high: int = 10
    ripe_min_saturation: int = 90
    ripe_min_value: int = 50
    unripe_hue: tuple[int, int] = (28, 45)
    unripe_min_saturation: int = 60
    unripe_min_value: int = 110
    min_area_fraction: float = 0.00005
    min_fill: float = 0.45
    """Blob area over its box area: berries are round, stems and leaf edges are not."""


DEFAULT_THRESHOLDS = ColorThresholds()


def color_masks(
    image_rgb: NDArray[np.uint8], t: ColorThresholds = DEFAULT_THRESHOLDS
) -> dict[Label, NDArray[np.uint8]]:
    """Per-label masks (uint8, 0/1) of ripe-red and unripe-green fruit colours, opened to drop speckle."""
    hsv = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2HSV)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    red_hue = (h >= t.ripe_hue_low) | (h <= t.ripe_hue_high)
    ripe = red_hue & (s >= t.ripe_min_saturation) & (v >= t.ripe_min_value)
    unripe_hue = (h >= t.unripe_hue[0]) & (h <= t.unripe_hue[1])
    unripe = unripe_hue & (s >= t.unripe_min_saturation) & (v >= t.unripe_min_value)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))

    def clean(m: NDArray[np.bool_]) -> NDArray[np.uint8]:
        return np.asarray(cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_OPEN, kernel), dtype=np.uint8)

    return {"ripe": clean(ripe), "unripe": clean(unripe)}


class ColorDetector:
    name = "color"
    score_kind = "colour blobs' fill of their boxes"

    def __init__(self, thresholds: ColorThresholds = ColorThresholds(), max_side_px: int = 1280) -> None:
        self.t = thresholds
        self.max_side_px = max_side_px

    def _masks(self, image_rgb: NDArray[np.uint8]) -> dict[Label, NDArray[np.uint8]]:
        return color_masks(image_rgb, self.t)

    def prepare(self, width_px: int, height_px: int) -> None:
        """Nothing to prepare (``Detector.prepare``)."""

    def detect(self, image_rgb: NDArray[np.uint8], threshold: float | None = None) -> list[Detection]:
        """Boxes in the image's pixels; the score is the blob's fill of its box. Large photos are analysed at
        most ``max_side_px`` wide."""
        h, w = image_rgb.shape[:2]
        scale = min(1.0, self.max_side_px / max(h, w))
        if scale < 1.0:
            small = cv2.resize(image_rgb, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
            found = [
                Detection(d.x1_px / scale, d.y1_px / scale, d.x2_px / scale, d.y2_px / scale, d.score, d.label)
                for d in self._detect(np.asarray(small, dtype=np.uint8))
            ]
        else:
            found = self._detect(image_rgb)
        return [d for d in found if threshold is None or d.score >= threshold]

    def _detect(self, image_rgb: NDArray[np.uint8]) -> list[Detection]:
        h, w = image_rgb.shape[:2]
        min_area = max(6.0, self.t.min_area_fraction * h * w)
        out: list[Detection] = []
        for label, mask in self._masks(image_rgb).items():
            dist = cv2.distanceTransform(mask, cv2.DIST_L2, 3)
            if dist.max() <= 0:
                continue
            # Seeds: cores of blobs, so two touching berries come apart.
            cores = (dist >= 0.5 * cv2.dilate(dist, np.ones((9, 9), np.uint8))) & (dist > 1.5)
            n, markers = cv2.connectedComponents(cores.astype(np.uint8))
            markers = markers + 1
            markers[(mask > 0) & (markers == 1)] = 0
            markers = cv2.watershed(cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), markers.astype(np.int32))
            regions = np.maximum(markers, 0)  # watershed's boundaries (-1) belong to no region
            areas = np.bincount(regions.ravel(), minlength=n + 1)
            # Each region's box from one pass over the image, not one pass a region: a photo has hundreds.
            for k, box in enumerate(ndimage.find_objects(regions, max_label=n), start=1):
                if k < 2 or box is None or areas[k] < min_area:
                    continue
                (y1, y2), (x1, x2) = ((sl.start, sl.stop) for sl in box)
                fill = areas[k] / ((x2 - x1) * (y2 - y1))
                aspect = (x2 - x1) / (y2 - y1)
                if fill < self.t.min_fill or not 0.4 < aspect < 2.5:
                    continue
                out.append(Detection(float(x1), float(y1), float(x2), float(y2), float(min(1.0, fill)), label))
        return out

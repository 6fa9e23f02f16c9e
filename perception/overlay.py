"""Detections drawn on their image for people to look at: the console's live tip view, its keyframes, and
``detector predict --draw``. Ripe boxes red, unripe yellow, each score written beside its box where it covers no
other score."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

RIPE_BGR = (60, 60, 255)
UNRIPE_BGR = (40, 220, 240)
BASE_SIDE_PX = 400
"""Up to this long side (the tip camera's 320 px frames) the boxes are 1 px and the scores small; larger images get
both in proportion, so that a phone's photo shows them as the tip view does."""


def score_label_positions(
    boxes: Sequence[tuple[float, float, float, float]], text_px: tuple[int, int], image_px: tuple[int, int]
) -> list[tuple[int, int] | None]:
    """Where each box's score goes (the text's bottom-left corner), or None where it would cover another's: above the
    box, or below it when there is no room above (or that spot is taken), pulled inside the image's right edge. Boxes
    are placed in the given order (the caller sorts them, highest score first), so in a dense cluster the surer boxes
    keep their scores and the rest show only their outlines."""
    (tw, th), (w, h) = text_px, image_px
    taken: list[tuple[int, int, int, int]] = []
    out: list[tuple[int, int] | None] = []
    for x1, y1, _, y2 in boxes:
        x = int(np.clip(x1, 0, max(w - tw - 1, 0)))
        spots = [int(y1) - 3] if y1 >= th + 4 else []
        spots.append(min(int(y2) + th + 3, h - 2))
        placed = None
        for y in spots:
            rect = (x - 1, y - th - 1, x + tw + 1, y + 2)
            if all(rect[2] <= a or b <= rect[0] or rect[3] <= c or d <= rect[1] for a, c, b, d in taken):
                taken.append(rect)
                placed = (x, y)
                break
        out.append(placed)
    return out


def draw_detections(image_rgb: NDArray[np.uint8], detections: Sequence[Sequence[Any]]) -> NDArray[np.uint8]:
    """The image (RGB) as BGR with its detections (``[x1, y1, x2, y2, score, label]``, in its pixels) drawn: ripe red,
    unripe yellow. Each score is written above its box, or below it when the box touches the image's top, outlined
    in black to read on pale backgrounds; a score that would cover another's is left out (``score_label_positions``)."""
    bgr = np.ascontiguousarray(cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    h, w = bgr.shape[:2]
    grow = max(1.0, max(w, h) / BASE_SIDE_PX)
    font, scale, line = cv2.FONT_HERSHEY_PLAIN, 0.8 * grow, max(1, round(grow))
    ordered = sorted(detections, key=lambda d: -float(d[4]))
    colors = [RIPE_BGR if d[5] == "ripe" else UNRIPE_BGR for d in ordered]
    for (x1, y1, x2, y2, *_), color in zip(ordered, colors, strict=True):
        cv2.rectangle(bgr, (int(x1), int(y1)), (int(x2), int(y2)), color, line)
    (tw, th), _ = cv2.getTextSize("0.00", font, scale, line)
    spots = score_label_positions([(d[0], d[1], d[2], d[3]) for d in ordered], (tw, th), (w, h))
    for d, color, spot in zip(ordered, colors, spots, strict=True):
        if spot is None:
            continue
        for ink, thickness in (((0, 0, 0), 3 * line), (color, line)):
            cv2.putText(bgr, f"{float(d[4]):.2f}", spot, font, scale, ink, thickness, cv2.LINE_AA)
    return np.asarray(bgr, np.uint8)

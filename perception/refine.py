"""Box refinement for close-up berries: fit the fruit's disc under a detection.

A berry that fills a large part of the tip camera's view often gets a box smaller than the fruit (or two
boxes on one fruit): the detector was trained mostly on smaller berries. The servo's stop rule needs the
fruit's true apparent size, so we fit the largest disc of the detection's colour that has its centre inside
the box: on the distance transform of the colour mask, climb from the box's deepest point to the nearest
local maximum, the centre of the inscribed disc of the fruit under the box. Neighbouring fruit that touch
it in the image have their own maxima, beyond a saddle, and are left alone. A closer neighbour that covers
much of the fruit can hold the box's deepest point, and the climb then ends on the neighbour; a disc that does
not cover the box's own centre is such a neighbour and is not taken. Where the colour mask finds no
convincing disc, the detection is kept as is. Holes in the colour mask are filled first: a glossy fruit's
specular highlight is near white, and as a hole it would pull the inscribed disc off the fruit's centre.

A known limit: where bright light washes the fruit's lit side out of its colour (orange-yellow or pale pink at 20x),
the gap reaches the fruit's edge, is no hole, and the disc fits the darker rest, smaller than the fruit and off its
centre. `bench/servo_targets.py` measures it in harvest trials (at 20x the tracked boxes fit worse than the
detector's own). Keeping the detector's box where the disc is smaller made the boxes fit but did not raise the
harvest's success (docs/harvest_history.md, "The servo's disc refinement at 20x light"), so it stays as it is.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from perception.color import DEFAULT_THRESHOLDS, ColorThresholds, color_masks
from perception.detection import Detection


def fill_holes(mask: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """``mask`` with every hole it encloses filled: a specular highlight is white, not the fruit's colour, and would
    otherwise cut a hole into the fruit's disc."""
    outside = np.pad(1 - mask, 1, constant_values=1)  # a background border joins every gap open to the edge
    reached = np.zeros((outside.shape[0] + 2, outside.shape[1] + 2), np.uint8)
    cv2.floodFill(outside, reached, (0, 0), 2)
    return np.asarray(outside[1:-1, 1:-1] != 2, dtype=np.uint8)


def refine_to_disc(
    image_rgb: NDArray[np.uint8],
    det: Detection,
    thresholds: ColorThresholds = DEFAULT_THRESHOLDS,
    min_radius_fraction: float = 0.6,
) -> Detection:
    """``det`` grown (or shrunk) to the colour disc it sits on; unchanged when no disc of at least
    ``min_radius_fraction`` of the box's half-size is found, or when the disc found does not cover the box's
    centre (it belongs to a neighbour in front of the fruit)."""
    h, w = image_rgb.shape[:2]
    bw, bh = det.size_px
    # The whole frame: a close fruit can be several times its box (~1 ms at 320x240).
    mask = fill_holes(color_masks(image_rgb, thresholds)[det.label])
    # Pad with background so the image border does not count as fruit (a disc cut by the border stays cut).
    dist = cv2.distanceTransform(np.pad(mask, 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
    bx0, by0 = max(int(det.x1_px), 0), max(int(det.y1_px), 0)
    bx1, by1 = min(int(np.ceil(det.x2_px)), w), min(int(np.ceil(det.y2_px)), h)
    inside = dist[by0:by1, bx0:bx1]
    if inside.size == 0:
        return det
    v, u = divmod(int(np.argmax(inside)), inside.shape[1])
    v, u = v + by0, u + bx0
    for _ in range(4 * max(dist.shape)):  # hill-climb, 2 px per step
        win = dist[max(v - 2, 0) : v + 3, max(u - 2, 0) : u + 3]
        dv, du = divmod(int(np.argmax(win)), win.shape[1])
        nv, nu = max(v - 2, 0) + dv, max(u - 2, 0) + du
        if dist[nv, nu] <= dist[v, u]:
            break
        v, u = nv, nu
    r = float(dist[v, u])
    if r < min_radius_fraction * min(bw, bh) / 2:
        return det
    u_c, v_c = u + 0.5, v + 0.5
    cu, cv = det.center_px
    if np.hypot(u_c - cu, v_c - cv) > r:
        return det
    return Detection(u_c - r, v_c - r, u_c + r, v_c + r, det.score, det.label)

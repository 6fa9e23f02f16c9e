"""Box refinement on synthetic images: a too-small box grows to the fruit's disc, a neighbour is ignored."""

from __future__ import annotations

import cv2
import numpy as np

from perception.detection import Detection
from perception.refine import fill_holes, refine_to_disc


def image_with(*discs: tuple[int, int, int]) -> np.ndarray:
    img = np.full((240, 320, 3), (60, 120, 50), np.uint8)  # foliage green
    for u, v, r in discs:
        cv2.circle(img, (u, v), r, (200, 30, 25), -1)
    return img


def test_small_off_centre_box_grows_to_the_disc() -> None:
    img = image_with((160, 120, 60))
    d = refine_to_disc(img, Detection(150, 130, 190, 170, 0.8, "ripe"))
    assert abs(d.center_px[0] - 160) < 2 and abs(d.center_px[1] - 120) < 2
    assert abs(d.size_px[0] - 120) < 4
    assert d.score == 0.8 and d.label == "ripe"


def test_touching_neighbour_is_left_alone() -> None:
    img = image_with((120, 120, 40), (195, 120, 40))  # two berries touching in the image
    d = refine_to_disc(img, Detection(100, 100, 135, 140, 0.8, "ripe"))
    assert abs(d.center_px[0] - 120) < 3
    assert abs(d.size_px[0] - 80) < 4


def test_a_closer_neighbour_covering_much_of_the_fruit_does_not_take_over_its_box() -> None:
    """The neighbour in front holds the deepest point of the fruit's box (seen in a simulated trial, where the
    servo then followed the neighbour): the box stays on the fruit."""
    img = image_with((150, 135, 18), (172, 112, 28))  # drawn second: in front
    box = Detection(132, 117, 168, 153, 0.8, "ripe")
    assert refine_to_disc(img, box) == box
    # The neighbour's own box still grows to the neighbour.
    d = refine_to_disc(img, Detection(160, 100, 190, 130, 0.8, "ripe"))
    assert abs(d.center_px[0] - 172) < 2 and abs(d.center_px[1] - 112) < 2 and abs(d.size_px[0] - 56) < 4


def test_no_colour_support_keeps_the_box() -> None:
    img = image_with()
    box = Detection(100, 100, 140, 140, 0.7, "ripe")
    assert refine_to_disc(img, box) == box


def test_a_specular_highlight_does_not_shrink_the_disc() -> None:
    """A glossy berry's highlight is near white, outside the fruit's colour: a hole in its colour mask that would
    move the inscribed disc off it (seen on the simulator's glossy berries). Holes are filled first; a gap that
    reaches the image's edge is not a hole and stays open."""
    img = image_with((160, 120, 50))
    cv2.ellipse(img, (148, 106), (12, 7), 30, 0, 360, (250, 245, 240), -1)
    d = refine_to_disc(img, Detection(125, 85, 195, 155, 0.8, "ripe"))
    assert abs(d.center_px[0] - 160) < 2 and abs(d.center_px[1] - 120) < 2
    assert abs(d.size_px[0] - 100) < 4
    mask = np.zeros((9, 9), np.uint8)
    mask[1:8, 1:8] = 1
    mask[3:5, 3:5] = 0  # a hole
    mask[4:6, 6:9] = 0  # a notch open to the edge
    filled = fill_holes(mask)
    assert filled[3:5, 3:5].all() and not filled[4:6, 7:9].any() and not filled[0].any()

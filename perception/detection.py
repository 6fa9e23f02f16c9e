"""Detections, the detector interface, and letterboxing between an image and a model's input."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import cv2
import numpy as np
from numpy.typing import NDArray

Label = Literal["ripe", "unripe"]
LABELS: tuple[Label, Label] = ("ripe", "unripe")


@dataclass(frozen=True)
class Detection:
    """A box in the image's own pixels: (x1, y1) top-left corner, (x2, y2) bottom-right, edges of pixels."""

    x1_px: float
    y1_px: float
    x2_px: float
    y2_px: float
    score: float
    label: Label

    @property
    def center_px(self) -> tuple[float, float]:
        return (self.x1_px + self.x2_px) / 2, (self.y1_px + self.y2_px) / 2

    @property
    def size_px(self) -> tuple[float, float]:
        return self.x2_px - self.x1_px, self.y2_px - self.y1_px

    def as_list(self) -> list[float | str]:
        return [round(self.x1_px, 1), round(self.y1_px, 1), round(self.x2_px, 1), round(self.y2_px, 1),
                round(self.score, 4), self.label]  # fmt: skip


@runtime_checkable
class Detector(Protocol):
    """Finds berries in an RGB image (H x W x 3, uint8)."""

    name: str

    def detect(self, image_rgb: NDArray[np.uint8], threshold: float | None = None) -> list[Detection]:
        """Detections scoring at least ``threshold`` (None: the detector's own operating threshold)."""
        ...

    def prepare(self, width_px: int, height_px: int) -> None:
        """Get ready for a stream of frames of this size before the first one comes (the learned detector traces
        its graph for it); nothing to do for most detectors."""
        ...


@dataclass(frozen=True)
class Letterbox:
    """How an image was scaled and padded into a model input: input = image * scale + (pad_x, pad_y)."""

    scale: float
    pad_x_px: float
    pad_y_px: float
    input_width_px: int
    input_height_px: int

    def to_image(self, boxes_px: NDArray[np.floating]) -> NDArray[np.float64]:
        """Boxes (N, 4) in input pixels back to the original image's pixels."""
        b = np.asarray(boxes_px, dtype=np.float64).reshape(-1, 4).copy()
        b[:, [0, 2]] = (b[:, [0, 2]] - self.pad_x_px) / self.scale
        b[:, [1, 3]] = (b[:, [1, 3]] - self.pad_y_px) / self.scale
        return b

    def to_input(self, boxes_px: NDArray[np.floating]) -> NDArray[np.float64]:
        b = np.asarray(boxes_px, dtype=np.float64).reshape(-1, 4).copy()
        b[:, [0, 2]] = b[:, [0, 2]] * self.scale + self.pad_x_px
        b[:, [1, 3]] = b[:, [1, 3]] * self.scale + self.pad_y_px
        return b


INPUT_MULTIPLE_PX = 16
"""Model inputs are rounded up to a multiple of this. BerryNet takes any multiple of its stride, 4 (each stage
halves the map, rounding up, and the pyramid's nearest upsampling then lines the maps up cell for cell); 16 runs
both cameras' frames as they are (320x240, 640x480) and keeps the servo's 160 px input at 160x128, as the harvest
rows were measured with it (at 160x120 `base` seed 1 lost a trial to a neighbour the tip camera then took for its
target). Rounding up to 32, as before the thirty-sixth session, padded a tip frame to 320x256: 7% more pixels for the
same mean ripe AP50 over the eleven render sets (0.8388 against 0.8386)."""


def input_size_for(
    width_px: int, height_px: int, max_side_px: int = 640, multiple: int = INPUT_MULTIPLE_PX
) -> tuple[int, int]:
    """Model input size for an image: native size when it fits (rounded up to ``multiple``), else scaled down."""
    scale = min(1.0, max_side_px / max(width_px, height_px))
    w = int(np.ceil(width_px * scale / multiple) * multiple)
    h = int(np.ceil(height_px * scale / multiple) * multiple)
    return w, h


def _fit(width_px: int, height_px: int, size: tuple[int, int]) -> tuple[Letterbox, int, int]:
    """The letterbox of an image of this size in ``size`` (w, h), and the size the image is resized to in it."""
    W, H = size
    scale = min(W / width_px, H / height_px)
    nw, nh = round(width_px * scale), round(height_px * scale)
    return Letterbox(scale, float((W - nw) // 2), float((H - nh) // 2), W, H), nw, nh


def letterbox_geometry(width_px: int, height_px: int, size: tuple[int, int]) -> Letterbox:
    """How ``letterbox`` fits an image of this size into ``size`` (w, h), without the pixels."""
    return _fit(width_px, height_px, size)[0]


def letterbox(image: NDArray[np.uint8], size: tuple[int, int], fill: int = 114) -> tuple[NDArray[np.uint8], Letterbox]:
    """Scale ``image`` to fit ``size`` (w, h) keeping its aspect ratio, centred on a grey canvas."""
    h, w = image.shape[:2]
    box, nw, nh = _fit(w, h, size)
    resized = image if (nw, nh) == (w, h) else cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    pad_x, pad_y = int(box.pad_x_px), int(box.pad_y_px)
    canvas = np.full((box.input_height_px, box.input_width_px, 3), fill, dtype=np.uint8)
    canvas[pad_y : pad_y + nh, pad_x : pad_x + nw] = resized
    return canvas, box

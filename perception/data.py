"""YOLO-format datasets: reading, writing, and the augmentations and targets used in training."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from perception.model import NUM_CLASSES, STRIDE

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
IGNORE_DIR = "ignore"
"""Beside ``labels/``: optional YOLO files of ignore regions (fruit too hidden or small to label), where a
detection is neither right nor wrong. Our synthetic datasets write them; other datasets simply lack them."""
VISIBILITY_DIR = "visibility"
"""Beside ``labels/``: optional files of one number per label line, the share of that fruit that is visible (our
synthetic datasets write them, for the evaluation's breakdown by occlusion)."""
KEEP_CROPPED_SHARE = 0.45
"""A box cut by a training crop stays a label when this share of it is inside; less, and it becomes an ignore
region (a detector that finds a half-cut berry is not wrong)."""


def _no_boxes() -> NDArray[np.float32]:
    return np.zeros((0, 4), np.float32)


@dataclass
class Sample:
    name: str
    image: NDArray[np.uint8]  # RGB
    boxes_px: NDArray[np.float32]  # (N, 4) x1 y1 x2 y2
    classes: NDArray[np.int64]  # (N,)
    ignore_px: NDArray[np.float32] = field(default_factory=_no_boxes)
    """(M, 4): ignore regions, any class."""


def list_images(images_dir: Path) -> list[Path]:
    if not images_dir.is_dir():
        raise FileNotFoundError(f"no image folder at {images_dir}")
    return sorted(p for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def labelled_images(images_dir: Path, labels_dir: Path) -> list[Path]:
    """``list_images``, checked against ``labels_dir`` when there are images: a labels folder that is missing, or
    holds a label file (NAME.txt for NAME.jpg) for none of them, is an error, where it would read as a set without
    fruit (a misnamed folder trained every fruit as background). An image without a label file of its own, among
    others that have one, shows no fruit (YOLO's convention); as our writers give every image a label file, even an
    empty one, a set where some lack one may have lost them, so that is warned of (``MissingLabelsWarning``)."""
    paths = list_images(images_dir)
    if paths and not labels_dir.is_dir():
        raise FileNotFoundError(f"no labels folder at {labels_dir}")
    unlabelled = [p for p in paths if not (labels_dir / f"{p.stem}.txt").is_file()]
    if paths and len(unlabelled) == len(paths):
        raise FileNotFoundError(
            f"none of the {len(paths)} images in {images_dir} has a label file in {labels_dir} "
            f"(expected {paths[0].stem}.txt and so on, YOLO format)"
        )
    if unlabelled:
        shown = ", ".join(p.name for p in unlabelled[:3]) + (" and others" if len(unlabelled) > 3 else "")
        warnings.warn(
            MissingLabelsWarning(
                f"{len(unlabelled)} of the {len(paths)} images in {images_dir} "
                f"{'has' if len(unlabelled) == 1 else 'have'} no label file in {labels_dir} "
                f"({shown}); they count as images without fruit"
            ),
            stacklevel=2,
        )
    return paths


class MissingLabelsWarning(UserWarning):
    """Some images of a labelled set have no label file of their own (``labelled_images``)."""


def read_rgb(path: Path) -> NDArray[np.uint8]:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"cannot read image {path}")
    return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2RGB), dtype=np.uint8)


def read_yolo_labels(path: Path, width_px: int, height_px: int) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    """Boxes in pixels and class ids from a YOLO label file (missing file: no boxes)."""
    boxes, classes = [], []
    if path.is_file():
        for n, line in enumerate(path.read_text().splitlines(), 1):
            parts = line.split()
            if not parts:
                continue
            if len(parts) != 5:
                raise ValueError(f"{path}:{n}: expected 'class cx cy w h', got {line!r}")
            c, cx, cy, w, h = int(parts[0]), *map(float, parts[1:])
            boxes.append(
                [(cx - w / 2) * width_px, (cy - h / 2) * height_px, (cx + w / 2) * width_px, (cy + h / 2) * height_px]
            )
            classes.append(c)
    return np.array(boxes, np.float32).reshape(-1, 4), np.array(classes, np.int64)


def read_visibility(path: Path, n_labels: int) -> NDArray[np.float64]:
    """The visible share of each of a label file's ``n_labels`` boxes, from its visibility file (see
    ``VISIBILITY_DIR``); a missing file, or one whose line count differs from the labels', is an error."""
    if not path.is_file():
        raise FileNotFoundError(f"no visibility file at {path}")
    values = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            v = float(line)
        except ValueError:
            raise ValueError(f"{path}:{n}: expected a visible share between 0 and 1, got {line!r}") from None
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"{path}:{n}: a visible share must lie between 0 and 1, got {v}")
        values.append(v)
    if len(values) != n_labels:
        raise ValueError(f"{path}: {len(values)} visible shares for {n_labels} labelled boxes")
    return np.array(values, float)


def load_dataset(root: Path, max_side_px: int = 640, class_map: dict[int, int] | None = None) -> list[Sample]:
    """Every image under ``root/images`` with its labels from ``root/labels`` (and ignore regions from
    ``root/ignore`` where there is one), shrunk to ``max_side_px``.

    ``class_map`` maps the dataset's class ids to ours (0 ripe, 1 unripe); ids it lacks are dropped.
    """
    samples = []
    for path in labelled_images(root / "images", root / "labels"):
        image = read_rgb(path)
        h, w = image.shape[:2]
        boxes, classes = read_yolo_labels(root / "labels" / f"{path.stem}.txt", w, h)
        ignore, _ = read_yolo_labels(root / IGNORE_DIR / f"{path.stem}.txt", w, h)
        if class_map is not None:
            keep = np.array([c in class_map for c in classes], bool)
            boxes, classes = boxes[keep], np.array([class_map[int(c)] for c in classes[keep]], np.int64)
        scale = min(1.0, max_side_px / max(h, w))
        if scale < 1.0:
            image = np.asarray(cv2.resize(image, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA))
            boxes, ignore = boxes * scale, ignore * scale
        samples.append(Sample(path.stem, image, boxes.astype(np.float32), classes, ignore.astype(np.float32)))
    return samples


def augment(
    sample: Sample,
    size: tuple[int, int],
    rng: np.random.Generator,
    zoom_prob: float = 0.0,
    native_prob: float = 0.0,
) -> tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.int64], NDArray[np.float32]]:
    """Random scale, crop, flip and photometric jitter into a ``size`` (w, h) training image: the image, its
    boxes, their classes and the ignore regions (the sample's, and labels the crop cut to less than
    ``KEEP_CROPPED_SHARE``). With probability ``zoom_prob`` the image is enlarged around one fruit until it is
    50-150 px across (close-ups, photos); of the other crops, a share ``native_prob`` keeps the image at its own
    scale (0.8-1.25x), as the detector sees the cameras' frames, blur, noise and JPEG blocks included."""
    W, H = size
    n_labels = len(sample.boxes_px)
    img, boxes = sample.image, np.concatenate([sample.boxes_px, sample.ignore_px]).astype(np.float32)
    h, w = img.shape[:2]
    zoom_on: int | None = None
    if n_labels and rng.random() < zoom_prob:
        zoom_on = int(rng.integers(n_labels))
        side = float(max(boxes[zoom_on, 2] - boxes[zoom_on, 0], boxes[zoom_on, 3] - boxes[zoom_on, 1], 1.0))
        scale = float(np.clip(rng.uniform(50.0, 150.0) / side, 0.3, 8.0))
    elif native_prob > 0 and rng.random() < native_prob:  # no draw when off: older recipes see the same crops
        scale = float(np.exp(rng.uniform(np.log(0.8), np.log(1.25))))
    elif rng.random() < 0.5:
        # Scale relative to the image's own pixels: the detector runs at native resolution (up to 640 px).
        scale = min(float(np.exp(rng.uniform(np.log(0.3), np.log(1.25)))), 640.0 / max(w, h) * 1.25)
    else:
        # Or shrink the whole image into the crop, so fruit as large as the frame is learnt too.
        scale = min(W / w, H / h) * float(rng.uniform(0.6, 1.3))
    nw, nh = max(8, round(w * scale)), max(8, round(h * scale))
    img = np.asarray(cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR))
    boxes = boxes * np.array([nw / w, nh / h, nw / w, nh / h], np.float32)
    # Crop (or pad) to the training size; a zoomed crop keeps its fruit inside.
    if zoom_on is not None:
        bx = boxes[zoom_on]
        cx, cy = float(bx[0] + bx[2]) / 2, float(bx[1] + bx[3]) / 2
        x0 = round(cx - W / 2 + rng.uniform(-0.25, 0.25) * W)
        y0 = round(cy - H / 2 + rng.uniform(-0.25, 0.25) * H)
    else:
        x0 = int(rng.integers(min(0, nw - W), max(0, nw - W) + 1))
        y0 = int(rng.integers(min(0, nh - H), max(0, nh - H) + 1))
    canvas = np.full((H, W, 3), rng.integers(0, 256, 3), dtype=np.uint8)
    sx0, sy0 = max(0, x0), max(0, y0)
    dx0, dy0 = max(0, -x0), max(0, -y0)
    cw, ch = min(nw - sx0, W - dx0), min(nh - sy0, H - dy0)
    canvas[dy0 : dy0 + ch, dx0 : dx0 + cw] = img[sy0 : sy0 + ch, sx0 : sx0 + cw]
    boxes = boxes - np.array([x0, y0, x0, y0], np.float32)
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    clipped = boxes.copy()
    clipped[:, [0, 2]] = clipped[:, [0, 2]].clip(0, W)
    clipped[:, [1, 3]] = clipped[:, [1, 3]].clip(0, H)
    kept_area = (clipped[:, 2] - clipped[:, 0]).clip(0) * (clipped[:, 3] - clipped[:, 1]).clip(0)
    inside = kept_area > 0
    keep = (
        (kept_area > KEEP_CROPPED_SHARE * np.maximum(area, 1e-6))
        & (clipped[:, 2] - clipped[:, 0] >= 3)
        & (clipped[:, 3] - clipped[:, 1] >= 3)
    )
    is_label = np.arange(len(clipped)) < n_labels
    ignore = clipped[inside & ~(keep & is_label)]
    boxes, classes = clipped[keep & is_label], sample.classes[keep[:n_labels]]
    if rng.random() < 0.5:
        canvas = canvas[:, ::-1].copy()
        flip = np.array([-1, 1, -1, 1], np.float32), np.array([W, 0, W, 0], np.float32)
        boxes = boxes[:, [2, 1, 0, 3]] * flip[0] + flip[1]
        ignore = ignore[:, [2, 1, 0, 3]] * flip[0] + flip[1]
    # Photometric jitter that keeps ripe red and unripe green apart: small hue shifts only.
    hsv = cv2.cvtColor(canvas, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-4, 4)) % 180
    hsv[..., 1] *= rng.uniform(0.6, 1.3)
    hsv[..., 2] *= rng.uniform(0.6, 1.4)
    canvas = np.asarray(cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB), dtype=np.uint8)
    if rng.random() < 0.3:
        canvas = np.asarray(cv2.GaussianBlur(canvas, (0, 0), float(rng.uniform(0.3, 1.5))), dtype=np.uint8)
    if rng.random() < 0.3:
        quality = int(rng.integers(40, 90))
        ok, buf = cv2.imencode(".jpg", canvas, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok:
            canvas = np.asarray(cv2.imdecode(buf, cv2.IMREAD_COLOR), dtype=np.uint8)
    return canvas, boxes.astype(np.float32), classes, ignore.astype(np.float32)


def ignore_weights(ignore_px: NDArray[np.float32], size: tuple[int, int]) -> NDArray[np.float32]:
    """(H/4, W/4): 0 on the heatmap cells an ignore region touches, 1 elsewhere (weights of the negatives)."""
    W, H = size[0] // STRIDE, size[1] // STRIDE
    weights = np.ones((H, W), np.float32)
    for x1, y1, x2, y2 in np.asarray(ignore_px, np.float32).reshape(-1, 4) / STRIDE:
        c0, r0 = max(0, math.floor(x1)), max(0, math.floor(y1))
        c1, r1 = min(W, math.ceil(x2)), min(H, math.ceil(y2))
        weights[r0:r1, c0:c1] = 0.0
    return weights


def make_targets(
    boxes_px: NDArray[np.float32], classes: NDArray[np.int64], size: tuple[int, int], reg_radius: int = 0
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """Heatmap (C, H/4, W/4), size and offset targets (2, H/4, W/4), and the weights of the cells that learn the
    box: 1 at each centre cell and, within ``reg_radius`` cells of it, the heatmap's Gaussian (offsets there are
    measured from that cell, so a peak one cell off still decodes the right box). A centre cell is never taken
    by another fruit's neighbourhood."""
    W, H = size[0] // STRIDE, size[1] // STRIDE
    heat = np.zeros((NUM_CLASSES, H, W), np.float32)
    wh = np.zeros((2, H, W), np.float32)
    off = np.zeros((2, H, W), np.float32)
    mask = np.zeros((H, W), np.float32)
    centre = np.zeros((H, W), bool)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    order = np.argsort(-(boxes_px[:, 2] - boxes_px[:, 0]) * (boxes_px[:, 3] - boxes_px[:, 1]))  # small ones win
    for i in order:
        x1, y1, x2, y2 = boxes_px[i] / STRIDE
        bw, bh = max(x2 - x1, 1e-3), max(y2 - y1, 1e-3)
        cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
        ix, iy = min(int(cx), W - 1), min(int(cy), H - 1)
        sx, sy = max(0.5, bw / 6), max(0.5, bh / 6)
        g = np.exp(-((xs - cx) ** 2) / (2 * sx * sx) - ((ys - cy) ** 2) / (2 * sy * sy))
        c = int(classes[i])
        heat[c] = np.maximum(heat[c], g)
        heat[c, iy, ix] = 1.0
        for jy in range(max(0, iy - reg_radius), min(H, iy + reg_radius + 1)):
            for jx in range(max(0, ix - reg_radius), min(W, ix + reg_radius + 1)):
                is_centre = (jx, jy) == (ix, iy)
                if centre[jy, jx] and not is_centre:
                    continue
                wh[:, jy, jx] = (math.log(bw), math.log(bh))
                off[:, jy, jx] = (cx - jx, cy - jy)
                mask[jy, jx] = 1.0 if is_centre else float(g[jy, jx])
                centre[jy, jx] |= is_centre
    return heat, wh, off, mask

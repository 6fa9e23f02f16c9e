"""Detection metrics: IoU, average precision at an IoU threshold (all-point interpolation), P/R, latency."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from perception.detection import Detection


def iou_matrix(a: NDArray[np.floating], b: NDArray[np.floating]) -> NDArray[np.float64]:
    """Pairwise IoU of boxes (N, 4) and (M, 4), x1 y1 x2 y2."""
    a = np.asarray(a, float).reshape(-1, 4)
    b = np.asarray(b, float).reshape(-1, 4)
    ix1 = np.maximum(a[:, None, 0], b[None, :, 0])
    iy1 = np.maximum(a[:, None, 1], b[None, :, 1])
    ix2 = np.minimum(a[:, None, 2], b[None, :, 2])
    iy2 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(ix2 - ix1, 0, None) * np.clip(iy2 - iy1, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


@dataclass(frozen=True)
class APResult:
    ap: float
    n_ground_truth: int
    n_predictions: int
    n_true_positives: int
    """Ranked predictions that matched a true box: over ``n_ground_truth``, the recall at the lowest score ranked,
    which ``ap`` can never exceed."""


SizeRange = tuple[float, float]
"""Box sizes in pixels, lowest included, highest not; a box's size is the square root of its area."""


def box_size_px(boxes: NDArray[np.floating]) -> NDArray[np.float64]:
    """The size of boxes (N, 4) as ``SizeRange`` measures it: the side of a square of the same area."""
    b = np.asarray(boxes, float).reshape(-1, 4)
    return np.sqrt(np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None))


def _in_range(boxes: NDArray[np.floating], size_range: SizeRange) -> NDArray[np.bool_]:
    size = box_size_px(boxes)
    return (size >= size_range[0]) & (size < size_range[1])


def _score_order(predictions: Sequence[tuple[float, NDArray[np.float64]]]) -> list[int]:
    """Indices of the predictions, highest score first (ties in the order given)."""
    return sorted(range(len(predictions)), key=lambda i: -predictions[i][0])


def match_flags(
    predictions: Sequence[tuple[float, NDArray[np.float64]]],
    truth: NDArray[np.floating],
    iou: float,
    ignore: NDArray[np.floating] | None = None,
    size_range: SizeRange | None = None,
) -> list[bool | None]:
    """Greedy matching in score order for one image: per prediction, in the order given, True (a true positive),
    False (a false positive) or None (left out).

    A prediction that matches no true box but does match an ``ignore`` box (too small or too hidden to
    demand) is left out rather than counted as a false positive, as KITTI and COCO do. With ``size_range``
    only true boxes of those sizes are demanded, as in COCO's small / medium / large AP: the others become
    ignore boxes, and a prediction outside the range that matches nothing is left out too.
    """
    if size_range is not None:
        truth = np.asarray(truth, float).reshape(-1, 4)
        inside = _in_range(truth, size_range)
        extra = truth[~inside]
        ignore = extra if ignore is None else np.concatenate([np.asarray(ignore, float).reshape(-1, 4), extra])
        truth = truth[inside]
    order = _score_order(predictions)
    pred_boxes = np.array([p[1] for p in predictions]).reshape(-1, 4)
    used = np.zeros(len(truth), bool)
    ious = iou_matrix(pred_boxes, truth)
    ignore_iou = iou_matrix(pred_boxes, ignore) if ignore is not None and len(ignore) else None
    countable = np.ones(len(pred_boxes), bool) if size_range is None else _in_range(pred_boxes, size_range)
    flags: list[bool | None] = [None] * len(predictions)
    for i in order:
        if len(truth):
            cand = np.where(~used, ious[i], -1.0)
            j = int(np.argmax(cand))
            if cand[j] >= iou:
                used[j] = True
                flags[i] = True
                continue
        if ignore_iou is not None and ignore_iou[i].max() >= iou:
            continue
        if not countable[i]:  # a false positive only inside the size range
            continue
        flags[i] = False
    return flags


def match(
    predictions: Sequence[tuple[float, NDArray[np.float64]]],
    truth: NDArray[np.floating],
    iou: float,
    ignore: NDArray[np.floating] | None = None,
    size_range: SizeRange | None = None,
) -> list[tuple[float, bool]]:
    """(score, is_true_positive) per counted prediction, in score order (``match_flags``)."""
    flags = match_flags(predictions, truth, iou, ignore, size_range)
    order = _score_order(predictions)
    return [(predictions[i][0], flag) for i in order if (flag := flags[i]) is not None]


def average_precision(
    predictions: dict[str, list[tuple[float, NDArray[np.float64]]]],
    truth: dict[str, NDArray[np.floating]],
    iou: float = 0.5,
    ignore: dict[str, NDArray[np.floating]] | None = None,
    size_range: SizeRange | None = None,
) -> APResult:
    """AP over a set of images: area under the precision envelope of the ranked predictions; ``size_range``:
    of the true boxes of those sizes only (see ``match``)."""
    scored: list[tuple[float, bool]] = []
    for image, gt in truth.items():
        image_ignore = None if ignore is None else ignore.get(image)
        scored += match(predictions.get(image, []), gt, iou, image_ignore, size_range)
    if size_range is None:
        n_gt = int(sum(len(g) for g in truth.values()))
    else:
        n_gt = int(sum(_in_range(g, size_range).sum() for g in truth.values()))
    return ap_of_ranked(scored, n_gt)


def ap_of_ranked(scored: Sequence[tuple[float, bool]], n_gt: int) -> APResult:
    """AP of matched predictions, (score, is_true_positive) from ``match`` over any number of images, against
    ``n_gt`` true boxes."""
    if n_gt == 0:
        return APResult(float("nan"), 0, len(scored), 0)
    if not scored:
        return APResult(0.0, n_gt, 0, 0)
    ranked = sorted(scored, key=lambda s: -s[0])
    tp = np.cumsum([s[1] for s in ranked])
    fp = np.cumsum([not s[1] for s in ranked])
    recall = tp / n_gt
    precision = tp / np.maximum(tp + fp, 1)
    r = np.concatenate([[0.0], recall, [recall[-1]]])
    p = np.concatenate([[1.0], precision, [0.0]])
    p = np.maximum.accumulate(p[::-1])[::-1]
    ap = float(np.sum((r[1:] - r[:-1]) * p[1:]))
    return APResult(ap, n_gt, len(ranked), int(tp[-1]))


def ap_over_images(matched: dict[str, list[tuple[float, bool]]], images: Sequence[str], n_gt: dict[str, int]) -> float:
    """AP of one detector's per-image matches (``match``) over ``images``, an image named twice counted twice."""
    return ap_of_ranked([s for name in images for s in matched.get(name, [])], sum(n_gt[name] for name in images)).ap


def bootstrap_ap(
    matched: Sequence[dict[str, list[tuple[float, bool]]]],
    n_gt: dict[str, int],
    resamples: int = 2000,
    seed: int = 0,
    progress: Callable[[int], object] | None = None,
) -> NDArray[np.float64]:
    """AP of each detector over ``resamples`` draws of the images with replacement, the same draws for every
    detector (a paired bootstrap): an array (detectors, resamples). ``matched``: per detector, each image's
    (score, is_true_positive) from ``match``; matching is per image, so a drawn image brings its own matches.
    ``progress`` is called with 1 after each draw."""
    images = sorted(n_gt)
    rng = np.random.default_rng(seed)
    out = np.empty((len(matched), resamples))
    for j in range(resamples):
        draw = [images[i] for i in rng.integers(0, len(images), len(images))]
        for k, per_image in enumerate(matched):
            out[k, j] = ap_over_images(per_image, draw, n_gt)
        if progress is not None:
            progress(1)
    return out


def precision_recall(
    predictions: dict[str, list[tuple[float, NDArray[np.float64]]]],
    truth: dict[str, NDArray[np.floating]],
    threshold: float,
    iou: float = 0.5,
    ignore: dict[str, NDArray[np.floating]] | None = None,
) -> tuple[float, float]:
    tp = fp = 0
    for image, gt in truth.items():
        kept = [p for p in predictions.get(image, []) if p[0] >= threshold]
        for _, ok in match(kept, gt, iou, None if ignore is None else ignore.get(image)):
            tp += ok
            fp += not ok
    n_gt = sum(len(g) for g in truth.values())
    return (tp / (tp + fp) if tp + fp else 1.0), (tp / n_gt if n_gt else float("nan"))


def latency_ms(fn: Callable[[], object], repeats: int = 30, warmup: int = 3) -> tuple[float, float]:
    """Median and 95th percentile wall time of ``fn`` in milliseconds."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1000)
    return float(np.median(times)), float(np.percentile(times, 95))


def by_label(detections: list[Detection], label: str | None) -> list[tuple[float, NDArray[np.float64]]]:
    return [
        (d.score, np.array([d.x1_px, d.y1_px, d.x2_px, d.y2_px]))
        for d in detections
        if label is None or d.label == label
    ]

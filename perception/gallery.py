"""Pictures of where a detector goes wrong on a labelled set: the ripe fruit it missed and its confident ripe
boxes on no fruit, as tiled crops, for people who would rather look than read counts."""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from perception.data import read_rgb
from perception.metrics import SizeRange, box_size_px, iou_matrix

TILE_PX = 160
COLUMNS = 8
MISS_IOU = 0.5
"""A ripe label is missed when no ripe box at the operating threshold overlaps it this much (AP50's rule)."""
NO_FRUIT_IOU = 0.1
"""A ripe box is on no fruit when it overlaps no label and no ignore region (of any class) this much."""

Boxes = NDArray[np.float64]
Scored = list[tuple[float, NDArray[np.float64]]]


def _best_ious(boxes: Boxes, others: Boxes) -> NDArray[np.float64]:
    """Each box's best IoU with any of ``others`` (0 where there are none)."""
    boxes, others = np.asarray(boxes, float).reshape(-1, 4), np.asarray(others, float).reshape(-1, 4)
    if not len(boxes) or not len(others):
        return np.zeros(len(boxes))
    return np.asarray(iou_matrix(boxes, others).max(axis=1), float)


def _tile(
    image: NDArray[np.uint8], box: NDArray[np.float64], caption: str, truth: Boxes, preds: Scored,
    pixels: bool = False,
) -> NDArray:  # fmt: skip
    """A square crop around ``box``, 2.4 times its size (at least 48 px), labels in green, ripe boxes in magenta.
    ``pixels``: enlarge the camera's pixels as squares (nearest neighbour), not smoothed."""
    x1, y1, x2, y2 = box
    half = max(24.0, 1.2 * max(x2 - x1, y2 - y1))
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    x0, y0 = cx - half, cy - half
    scale = TILE_PX / (2 * half)
    m = np.array([[scale, 0, -x0 * scale], [0, scale, -y0 * scale]], np.float32)
    flags = cv2.INTER_NEAREST if pixels else cv2.INTER_AREA
    tile = cv2.warpAffine(image, m, (TILE_PX, TILE_PX), flags=flags, borderValue=(0, 0, 0))

    def draw(b: NDArray[np.float64], color: tuple[int, int, int], width: int) -> None:
        p1 = (int((b[0] - x0) * scale), int((b[1] - y0) * scale))
        p2 = (int((b[2] - x0) * scale), int((b[3] - y0) * scale))
        cv2.rectangle(tile, p1, p2, color, width)

    for t in truth:
        draw(t, (0, 255, 0), 2)
    for _, p in preds:
        draw(p, (255, 0, 255), 1)
    cv2.putText(tile, caption, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1, cv2.LINE_AA)
    return tile


def _reader(paths: dict[str, Path]) -> Callable[[str], NDArray[np.uint8]]:
    """Each image by its stem, read once however many crops are drawn from it."""
    return functools.cache(lambda stem: read_rgb(paths[stem]))


def _mosaic(tiles: list[NDArray], path: Path) -> None:
    rows = max(1, -(-len(tiles) // COLUMNS))
    sheet = np.zeros((rows * TILE_PX, COLUMNS * TILE_PX, 3), np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, COLUMNS)
        sheet[r * TILE_PX : (r + 1) * TILE_PX, c * TILE_PX : (c + 1) * TILE_PX] = t
    cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))


def write_error_gallery(
    out_dir: Path, paths: dict[str, Path], ripe_truth: dict[str, Boxes], any_box: dict[str, Boxes],
    ripe_preds: dict[str, Scored], threshold: float, limit: int = 40,
) -> dict[str, int]:  # fmt: skip
    """Write ``out_dir/misses.png`` (ripe labels without a ripe box at ``threshold``, largest first) and
    ``out_dir/false_positives.png`` (ripe boxes at ``threshold`` on no label or ignore region in ``any_box``,
    highest score first), ``limit`` crops each. Returns how many of each there were in all."""
    out_dir.mkdir(parents=True, exist_ok=True)
    misses: list[tuple[float, str, NDArray[np.float64], float]] = []
    false: list[tuple[float, str, NDArray[np.float64]]] = []
    shown = {stem: [(s, b) for s, b in preds if s >= threshold] for stem, preds in ripe_preds.items()}
    for stem, truth in ripe_truth.items():
        kept = shown[stem]
        pred_boxes = np.array([b for _, b in kept]).reshape(-1, 4)
        for t, best in zip(truth, _best_ious(truth, pred_boxes), strict=True):
            if best < MISS_IOU:
                misses.append((float(box_size_px(t)[0]), stem, t, float(best)))
        for (s, b), best in zip(kept, _best_ious(pred_boxes, any_box[stem]), strict=True):
            if best < NO_FRUIT_IOU:
                false.append((s, stem, b))
    misses.sort(key=lambda m: -m[0])
    false.sort(key=lambda f: -f[0])
    image = _reader(paths)
    miss_tiles = [
        _tile(image(st), t, f"{size:.0f}px iou {iou:.2f}", ripe_truth[st], shown[st])
        for size, st, t, iou in misses[:limit]
    ]
    false_tiles = [
        _tile(image(st), b, f"{s:.2f} {box_size_px(b)[0]:.0f}px", ripe_truth[st], shown[st])
        for s, st, b in false[:limit]
    ]
    _mosaic(miss_tiles, out_dir / "misses.png")
    _mosaic(false_tiles, out_dir / "false_positives.png")
    return {"misses": len(misses), "false_positives": len(false)}


def write_small_fruit_sheet(
    path: Path, paths: dict[str, Path], ripe_truth: dict[str, Boxes], ripe_preds: dict[str, Scored],
    threshold: float, bins: Sequence[SizeRange], per_bin: int = 16, seed: int = 0,
) -> dict[str, tuple[int, int]]:  # fmt: skip
    """Write ``path``: a seeded random draw of ``per_bin`` ripe labels from each size range of ``bins``
    (``perception.metrics.box_size_px``; the evaluation passes its two smallest), for judging by eye whether fruit
    that small should count. Each label is a pair of tiles, both with the camera's pixels enlarged as squares: the
    crop as the camera saw it, nothing drawn on it, captioned with the size and "found" (a ripe box at ``threshold``
    matches it at IoU 0.5) or "missed"; then the same crop with that label alone (green) and the ripe boxes at
    ``threshold`` (magenta). A bin's draw starts a new row. Returns, per bin ("A-B px"), how many of its labels
    there are and how many of them are found."""
    rng = np.random.default_rng(seed)
    shown = {stem: [(s, b) for s, b in preds if s >= threshold] for stem, preds in ripe_preds.items()}
    labels: list[tuple[str, NDArray[np.float64], float, bool]] = []  # stem, box, size, found
    for stem in sorted(ripe_truth):
        truth = ripe_truth[stem]
        best = _best_ious(truth, np.array([b for _, b in shown.get(stem, [])]))
        labels += [
            (stem, t, float(size), bool(iou >= MISS_IOU))
            for t, size, iou in zip(truth, box_size_px(truth), best, strict=True)
        ]
    tiles: list[NDArray] = []
    counts: dict[str, tuple[int, int]] = {}
    image = _reader(paths)
    for lo, hi in bins:
        picks = [label for label in labels if lo <= label[2] < hi]
        counts[f"{lo:.0f}-{hi:.0f} px"] = (len(picks), sum(found for *_, found in picks))
        chosen = sorted(rng.choice(len(picks), size=min(per_bin, len(picks)), replace=False)) if picks else []
        for i in chosen:
            stem, t, size, found = picks[i]
            rgb = image(stem)
            tiles.append(
                _tile(rgb, t, f"{size:.1f}px {'found' if found else 'missed'}", np.zeros((0, 4)), [], pixels=True)
            )
            tiles.append(_tile(rgb, t, "", t[None], shown.get(stem, []), pixels=True))
        tiles.extend([np.zeros((TILE_PX, TILE_PX, 3), np.uint8)] * (-len(tiles) % COLUMNS))
    _mosaic(tiles, path)
    return counts


RELIABILITY_BINS = 10
RELIABILITY_PX = 480


def reliability_bins(
    ripe_preds: dict[str, Scored],
    ripe_truth: dict[str, Boxes],
    ripe_ignore: dict[str, Boxes],
    bins: int = RELIABILITY_BINS,
) -> list[tuple[int, float, float]]:
    """Per score bin (``bins`` equal bins of [0, 1]): how many ripe boxes, their mean score, and the share of them
    that match a ripe label at IoU 0.5, matched greedily in score order as AP matches them (boxes on ignore regions
    only are left out)."""
    from perception.metrics import match_flags

    scores: list[float] = []
    right: list[bool] = []
    for stem, preds in ripe_preds.items():
        flags = match_flags(preds, ripe_truth.get(stem, np.zeros((0, 4))), 0.5, ripe_ignore.get(stem))
        for (score, _), flag in zip(preds, flags, strict=True):
            if flag is not None:
                scores.append(score)
                right.append(flag)
    s, r = np.array(scores), np.array(right, bool)
    index = np.minimum((s * bins).astype(int), bins - 1)
    out = []
    for b in range(bins):
        mine = index == b
        n = int(mine.sum())
        out.append((n, float(s[mine].mean()) if n else float("nan"), float(r[mine].mean()) if n else float("nan")))
    return out


def write_reliability_diagram(path: Path, bins: list[tuple[int, float, float]], title: str) -> None:
    """A reliability diagram: per score bin a bar up to the share of boxes that were right, a dot at the bins'
    mean score, the diagonal where the two agree, and each bin's number of boxes under its bar."""
    size, margin = RELIABILITY_PX, 56
    plot = size - 2 * margin
    canvas = np.full((size, size, 3), 255, np.uint8)

    def xy(score: float, share: float) -> tuple[int, int]:
        return int(margin + score * plot), int(size - margin - share * plot)

    font = cv2.FONT_HERSHEY_SIMPLEX
    for tick in np.linspace(0, 1, 6):
        cv2.line(canvas, xy(0, tick), xy(1, tick), (225, 225, 225), 1)
        cv2.putText(canvas, f"{tick:.1f}", (8, xy(0, tick)[1] + 4), font, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
        cv2.putText(canvas, f"{tick:.1f}", (xy(tick, 0)[0] - 10, size - margin + 16), font, 0.4, (60, 60, 60), 1)
    width = 1.0 / len(bins)
    for i, (n, mean_score, share) in enumerate(bins):
        if not n:
            continue
        cv2.rectangle(canvas, xy(i * width + 0.1 * width, share), xy((i + 0.9) * width, 0), (90, 150, 230), -1)
        cv2.circle(canvas, xy(mean_score, share), 4, (20, 20, 20), -1)
        label = f"{n}" if n < 10_000 else f"{n // 1000}k"
        cv2.putText(canvas, label, (xy(i * width, 0)[0] + 2, size - margin + 32), font, 0.33, (60, 60, 60), 1)
    cv2.line(canvas, xy(0, 0), xy(1, 1), (200, 60, 60), 1, cv2.LINE_AA)
    cv2.rectangle(canvas, xy(0, 1), xy(1, 0), (0, 0, 0), 1)
    scale = 0.5
    while scale > 0.3 and cv2.getTextSize(title, font, scale, 1)[0][0] > size - margin - 8:
        scale -= 0.02
    cv2.putText(canvas, title, (margin, 30), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, "score", (size // 2 - 20, size - 6), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, "share right", (4, margin - 10), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))

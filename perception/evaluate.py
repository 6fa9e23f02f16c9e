"""Evaluating a detector on a labelled image folder: ripe AP50, all-fruit AP50, P/R, latency."""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from perception.data import list_images, read_rgb, read_yolo_labels
from perception.detection import Detection, Detector
from perception.metrics import average_precision, by_label, latency_ms, precision_recall

AP_SCORE_FLOOR = 0.05
"""Detections down to this score are ranked for AP; precision and recall use the operating threshold."""


@dataclass(frozen=True)
class EvalReport:
    detector: str
    images: int
    ripe_ap50: float
    all_ap50: float
    ripe_precision: float
    ripe_recall: float
    operating_threshold: float
    min_box_px: float
    """Labelled boxes with a side shorter than this are ignored (neither missed nor false positives)."""
    ignore_regions: int
    """Boxes read from the ignore folder (0 without one)."""
    ripe_boxes: int
    all_boxes: int
    latency_median_ms: float
    latency_p95_ms: float

    def as_dict(self) -> dict[str, float | int | str]:
        return asdict(self)


def evaluate(
    detector: Detector,
    images_dir: Path,
    labels_dir: Path,
    ripe_classes: Collection[int] = (0,),
    operating_threshold: float = 0.3,
    progress: bool = True,
    min_box_px: float = 0.0,
    ignore_dir: Path | None = None,
) -> EvalReport:
    """``ignore_dir``: YOLO files of ignore regions (fruit too hidden or small to label); a detection matching
    one and no label is neither a true nor a false positive, for ripe AP the ripe ones only."""
    if ignore_dir is not None and not ignore_dir.is_dir():
        raise FileNotFoundError(f"no ignore folder at {ignore_dir}")
    ripe_truth: dict[str, np.ndarray] = {}
    all_truth: dict[str, np.ndarray] = {}
    ripe_ignore: dict[str, np.ndarray] = {}
    all_ignore: dict[str, np.ndarray] = {}
    preds: dict[str, list[Detection]] = {}
    n_ignore = 0
    paths = list_images(images_dir)
    if not paths:
        raise ValueError(f"no images in {images_dir}")
    first = None
    for path in tqdm(paths, disable=not progress, unit="img", desc="evaluating"):
        image = read_rgb(path)
        first = image if first is None else first
        boxes, classes = read_yolo_labels(labels_dir / f"{path.stem}.txt", image.shape[1], image.shape[0])
        small = np.minimum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]) < min_box_px
        ripe = np.isin(classes, list(ripe_classes))
        ripe_truth[path.stem], ripe_ignore[path.stem] = boxes[ripe & ~small], boxes[ripe & small]
        all_truth[path.stem], all_ignore[path.stem] = boxes[~small], boxes[small]
        if ignore_dir is not None:
            regions, region_classes = read_yolo_labels(ignore_dir / f"{path.stem}.txt", image.shape[1], image.shape[0])
            n_ignore += len(regions)
            region_ripe = regions[np.isin(region_classes, list(ripe_classes))]
            ripe_ignore[path.stem] = np.concatenate([ripe_ignore[path.stem], region_ripe])
            all_ignore[path.stem] = np.concatenate([all_ignore[path.stem], regions])
        preds[path.stem] = detector.detect(image, threshold=AP_SCORE_FLOOR)
    ripe_preds = {k: by_label(v, "ripe") for k, v in preds.items()}
    all_preds = {k: by_label(v, None) for k, v in preds.items()}
    ripe_ap = average_precision(ripe_preds, ripe_truth, ignore=ripe_ignore)
    all_ap = average_precision(all_preds, all_truth, ignore=all_ignore)
    precision, recall = precision_recall(ripe_preds, ripe_truth, operating_threshold, ignore=ripe_ignore)
    assert first is not None
    med, p95 = latency_ms(lambda: detector.detect(first), repeats=20)
    return EvalReport(
        detector=detector.name, images=len(paths), ripe_ap50=ripe_ap.ap, all_ap50=all_ap.ap,
        ripe_precision=precision, ripe_recall=recall, operating_threshold=operating_threshold, min_box_px=min_box_px,
        ignore_regions=n_ignore,
        ripe_boxes=ripe_ap.n_ground_truth, all_boxes=all_ap.n_ground_truth,
        latency_median_ms=med, latency_p95_ms=p95,
    )  # fmt: skip

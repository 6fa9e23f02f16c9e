"""Evaluating a detector on a labelled image folder: ripe AP50, all-fruit AP50, P/R, latency."""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
from tqdm import tqdm

from perception.data import labelled_images, read_rgb, read_visibility, read_yolo_labels
from perception.detection import Detection, Detector
from perception.metrics import (
    APResult,
    SizeRange,
    ap_over_images,
    average_precision,
    bootstrap_ap,
    by_label,
    latency_ms,
    match,
    precision_recall,
)

AP_SCORE_FLOOR = 0.05
"""Detections down to this score are ranked for AP; precision and recall use the operating threshold. A detector
with its own floor for ranking (``ranking_floor``: BerryNet with a score calibration floors its heatmap's peaks
instead, so the same boxes are ranked with or without the calibration) is asked for that."""
SIZE_BINS_PX: dict[str, SizeRange] = {
    "under 8 px": (0.0, 8.0),
    "8-16 px": (8.0, 16.0),
    "16-32 px": (16.0, 32.0),
    "32 px and over": (32.0, float("inf")),
}
"""Fruit sizes (square root of the box's area) for the ripe AP by size: a far berry in the tip camera's wide view
is a few pixels, one between the fingers fills the frame."""
VISIBILITY_BINS: dict[str, tuple[float, float]] = {
    "under half visible": (0.0, 0.5),
    "half to 80% visible": (0.5, 0.8),
    "80% visible and more": (0.8, float("inf")),
}
"""Shares of a fruit's disc in view, for the ripe AP by occlusion (datasets with a visibility folder). Half is the
line the harvest experiments draw between the berries they count as visible targets and the rest
(``sim.harvest.HarvestConfig.min_visible_fraction``)."""
HARVESTABLE_VISIBILITY = 0.5
"""``ripe_ap50_half_visible`` demands the ripe fruit at least this visible; the others are ignore boxes."""


@dataclass(frozen=True)
class Breakdown:
    """Ripe AP50 of one part of an evaluation: fruit of some sizes, or the images of one size (one camera)."""

    ripe_ap50: float
    ripe_boxes: int
    ripe_found: float
    """Share of these fruit that a ripe box matches at IoU 0.5, every ranked box counted: the most ``ripe_ap50``
    could be, however the boxes were scored."""

    def describe(self) -> str:
        return f"{self.ripe_ap50:.4f} ({self.ripe_boxes} ripe boxes, {self.ripe_found:.3f} found)"


@dataclass(frozen=True)
class Latency:
    """Wall time of one ``detect`` call on the first image of one size (``bench/detector.py`` is the benchmark)."""

    median_ms: float
    p95_ms: float

    def describe(self) -> str:
        return f"median {self.median_ms:.1f} ms, 95th percentile {self.p95_ms:.1f} ms"


def _ranking_floor(detector: Detector) -> float:
    """The threshold to ask ``detector`` for so that every box AP ranks comes back (``AP_SCORE_FLOOR``)."""
    return float(getattr(detector, "ranking_floor", AP_SCORE_FLOOR))


def _score_kind(detector: Detector) -> str:
    """What the detector's scores are, in words."""
    return str(getattr(detector, "score_kind", "the detector's own"))


def _found(part: APResult) -> float:
    return part.n_true_positives / part.n_ground_truth if part.n_ground_truth else float("nan")


@dataclass(frozen=True)
class _ImageLabels:
    """One image's labels in its pixels, as ``evaluate`` and ``compare`` read them."""

    boxes: np.ndarray
    ripe: np.ndarray
    """Which of ``boxes`` are of a ripe class."""
    regions: np.ndarray
    """Ignore regions, every class (none without an ignore folder)."""
    ripe_regions: np.ndarray
    """The ignore regions of a ripe class."""


def _labelled_images(images_dir: Path, labels_dir: Path) -> list[Path]:
    """The images to score, checked before any is detected (``perception.data.labelled_images``)."""
    paths = labelled_images(images_dir, labels_dir)
    if not paths:
        raise ValueError(f"no images in {images_dir}")
    return paths


def _read_labels(
    stem: str, width: int, height: int, labels_dir: Path, ripe_classes: Collection[int], ignore_dir: Path | None
) -> _ImageLabels:
    boxes, classes = read_yolo_labels(labels_dir / f"{stem}.txt", width, height)
    regions, region_classes = np.zeros((0, 4), np.float32), np.zeros(0, np.int64)
    if ignore_dir is not None:
        regions, region_classes = read_yolo_labels(ignore_dir / f"{stem}.txt", width, height)
    ripe_ids = list(ripe_classes)
    return _ImageLabels(boxes, np.isin(classes, ripe_ids), regions, regions[np.isin(region_classes, ripe_ids)])


def _latency(detector: Detector, image: np.ndarray) -> Latency:
    return Latency(*latency_ms(lambda: detector.detect(image), repeats=20))


def _breakdown(
    predictions: dict[str, list[tuple[float, np.ndarray]]],
    truth: dict[str, np.ndarray],
    ignore: dict[str, np.ndarray],
    size_range: SizeRange | None = None,
) -> Breakdown:
    part = average_precision(predictions, truth, ignore=ignore, size_range=size_range)
    return Breakdown(part.ap, part.n_ground_truth, _found(part))


@dataclass(frozen=True)
class EvalReport:
    detector: str
    scores: str
    """What the scores are: BerryNet's calibrated chances (naming the calibration file) or its heatmap's peaks."""
    images: int
    ripe_ap50: float
    all_ap50: float
    ripe_ap30: float
    """Ripe AP at IoU 0.3: above ``ripe_ap50`` by what boxes on the fruit but a pixel or two off cost."""
    ripe_ap50_unripe_ignored: float
    """Ripe AP50 with ripe boxes on unripe-labelled fruit (IoU 0.5) counted neither way: above ``ripe_ap50`` by
    what calling unripe fruit ripe costs."""
    ripe_precision: float
    ripe_recall: float
    ripe_recall_ceiling: float
    """Ripe recall at IoU 0.5 counting every ranked box (down to the ranking floor): ``ripe_ap50`` can never be above
    it, however the boxes were scored. Under it by the fruit that no ripe box covers well enough."""
    ripe_ap50_half_visible: float | None
    """Ripe AP50 with the labelled fruit less than ``HARVESTABLE_VISIBILITY`` visible as ignore boxes; None without
    visibility files."""
    operating_threshold: float
    min_box_px: float
    """Labelled boxes with a side shorter than this are ignored (neither missed nor false positives)."""
    ignore_regions: int
    """Boxes read from the ignore folder (0 without one)."""
    ripe_boxes: int
    all_boxes: int
    latency_median_ms: float
    latency_p95_ms: float
    """Wall time of one ``detect`` call at ``latency_image_size``, on the first image of that size."""
    latency_image_size: str
    """"WxH": the largest image size in the folder (a mixed folder's slowest frames), where the figures above are
    timed; ``latency_by_image_size`` has every size."""
    latency_by_image_size: dict[str, Latency]
    by_fruit_size: dict[str, Breakdown]
    """Ripe AP50 of the fruit in each of ``SIZE_BINS_PX``: the others are ignore boxes (COCO's rule for AP by area)."""
    by_image_size: dict[str, Breakdown]
    """Ripe AP50 over the images of each size, "WxH" (in our synthetic sets: 320x240 tip, 640x480 base camera)."""
    by_visibility: dict[str, Breakdown]
    """Ripe AP50 of the fruit in each of ``VISIBILITY_BINS``, the others ignore boxes; every box that matches no
    fruit still counts against each part (a box has no visibility), so a part with few fruit has a low AP: its
    ``ripe_found`` says more. Empty without visibility files."""

    def as_dict(self) -> dict[str, object]:
        return asdict(self)

    def lines(self) -> list[str]:
        """The report as aligned text lines, the breakdowns indented under their headings."""
        out = []
        for field in fields(self):
            key, value = field.name, getattr(self, field.name)
            if isinstance(value, dict):
                out.append(f"{key}:")
                out.extend(f"  {part:22s} {v.describe()}" for part, v in value.items())
            else:
                out.append(f"{key:24s} {value:.4f}" if isinstance(value, float) else f"{key:24s} {value}")
        return out


def evaluate(
    detector: Detector,
    images_dir: Path,
    labels_dir: Path,
    ripe_classes: Collection[int] = (0,),
    operating_threshold: float = 0.3,
    progress: bool = True,
    min_box_px: float = 0.0,
    ignore_dir: Path | None = None,
    gallery_dir: Path | None = None,
    reliability_png: Path | None = None,
    visibility_dir: Path | None = None,
) -> EvalReport:
    """``ignore_dir``: YOLO files of ignore regions (fruit too hidden or small to label); a detection matching
    one and no label is neither a true nor a false positive, for ripe AP the ripe ones only. ``gallery_dir``: also
    write pictures of the missed ripe fruit, the confident ripe boxes on no fruit and a draw of the ripe fruit
    under 16 px there (``perception.gallery``). ``reliability_png``: also draw the ripe boxes' reliability diagram
    there (score bins against the share of boxes that match a ripe label,
    ``perception.gallery.write_reliability_diagram``).
    ``visibility_dir``: the visible share of each label (``perception.data.VISIBILITY_DIR``), for the breakdown by
    occlusion."""
    for folder, what in ((ignore_dir, "ignore"), (visibility_dir, "visibility")):
        if folder is not None and not folder.is_dir():
            raise FileNotFoundError(f"no {what} folder at {folder}")
    ripe_truth: dict[str, np.ndarray] = {}
    all_truth: dict[str, np.ndarray] = {}
    unripe_truth: dict[str, np.ndarray] = {}
    ripe_ignore: dict[str, np.ndarray] = {}
    all_ignore: dict[str, np.ndarray] = {}
    ripe_visible: dict[str, np.ndarray] = {}
    preds: dict[str, list[Detection]] = {}
    image_size: dict[str, str] = {}
    n_ignore = 0
    paths = _labelled_images(images_dir, labels_dir)
    floor = _ranking_floor(detector)
    first_of_size: dict[str, np.ndarray] = {}
    for path in tqdm(paths, disable=not progress, unit="img", desc="evaluating"):
        image = read_rgb(path)
        image_size[path.stem] = f"{image.shape[1]}x{image.shape[0]}"
        first_of_size.setdefault(image_size[path.stem], image)
        labels = _read_labels(path.stem, image.shape[1], image.shape[0], labels_dir, ripe_classes, ignore_dir)
        boxes, ripe = labels.boxes, labels.ripe
        small = np.minimum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]) < min_box_px
        ripe_truth[path.stem] = boxes[ripe & ~small]
        ripe_ignore[path.stem] = np.concatenate([boxes[ripe & small], labels.ripe_regions])
        if visibility_dir is not None:
            visible = read_visibility(visibility_dir / f"{path.stem}.txt", len(boxes))
            ripe_visible[path.stem] = visible[ripe & ~small]
        all_truth[path.stem], all_ignore[path.stem] = boxes[~small], np.concatenate([boxes[small], labels.regions])
        unripe_truth[path.stem] = boxes[~ripe]
        n_ignore += len(labels.regions)
        preds[path.stem] = detector.detect(image, threshold=floor)
    ripe_preds = {k: by_label(v, "ripe") for k, v in preds.items()}
    all_preds = {k: by_label(v, None) for k, v in preds.items()}
    ripe_ap = average_precision(ripe_preds, ripe_truth, ignore=ripe_ignore)
    all_ap = average_precision(all_preds, all_truth, ignore=all_ignore)
    ripe_ap30 = average_precision(ripe_preds, ripe_truth, iou=0.3, ignore=ripe_ignore)
    unripe_as_ignore = {k: np.concatenate([v, unripe_truth[k]]) for k, v in ripe_ignore.items()}
    ripe_ap_unripe_ignored = average_precision(ripe_preds, ripe_truth, ignore=unripe_as_ignore)
    precision, recall = precision_recall(ripe_preds, ripe_truth, operating_threshold, ignore=ripe_ignore)

    def visible_between(lo: float, hi: float) -> Breakdown:
        """The ripe fruit this visible demanded, the others ignore boxes."""
        inside = {k: (v >= lo) & (v < hi) for k, v in ripe_visible.items()}
        truth_in = {k: v[inside[k]] for k, v in ripe_truth.items()}
        ignore_in = {k: np.concatenate([v, ripe_truth[k][~inside[k]]]) for k, v in ripe_ignore.items()}
        return _breakdown(ripe_preds, truth_in, ignore_in)

    by_visibility = {}
    half_visible = None
    if visibility_dir is not None:
        by_visibility = {name: visible_between(lo, hi) for name, (lo, hi) in VISIBILITY_BINS.items()}
        half_visible = visible_between(HARVESTABLE_VISIBILITY, np.inf).ripe_ap50
    by_fruit = {}
    for name, size_range in SIZE_BINS_PX.items():
        by_fruit[name] = _breakdown(ripe_preds, ripe_truth, ripe_ignore, size_range)
    by_image = {}
    sizes = sorted(first_of_size, key=lambda size: [int(v) for v in size.split("x")])
    for size in sizes:
        stems = [k for k, v in image_size.items() if v == size]
        by_image[size] = _breakdown({k: ripe_preds[k] for k in stems}, {k: ripe_truth[k] for k in stems}, ripe_ignore)
    if gallery_dir is not None:
        from perception.gallery import write_error_gallery, write_small_fruit_sheet

        any_box = {k: np.concatenate([all_truth[k], all_ignore[k]]) for k in all_truth}
        by_stem = {p.stem: p for p in paths}
        write_error_gallery(gallery_dir, by_stem, ripe_truth, any_box, ripe_preds, operating_threshold)
        smallest = list(SIZE_BINS_PX.values())[:2]
        write_small_fruit_sheet(
            gallery_dir / "small.png", by_stem, ripe_truth, ripe_preds, operating_threshold, smallest
        )
    scores = _score_kind(detector)
    if reliability_png is not None:
        from perception.gallery import reliability_bins, write_reliability_diagram

        bins = reliability_bins(ripe_preds, ripe_truth, ripe_ignore)
        write_reliability_diagram(reliability_png, bins, f"{images_dir.parent.name}: ripe boxes, {scores}")
    latency = {size: _latency(detector, first_of_size[size]) for size in sizes}
    largest = max(sizes, key=lambda size: first_of_size[size].shape[0] * first_of_size[size].shape[1])
    return EvalReport(
        detector=detector.name, scores=scores, images=len(paths), ripe_ap50=ripe_ap.ap, all_ap50=all_ap.ap,
        ripe_ap30=ripe_ap30.ap, ripe_ap50_unripe_ignored=ripe_ap_unripe_ignored.ap,
        ripe_precision=precision, ripe_recall=recall, ripe_recall_ceiling=_found(ripe_ap),
        ripe_ap50_half_visible=half_visible, operating_threshold=operating_threshold, min_box_px=min_box_px,
        ignore_regions=n_ignore,
        ripe_boxes=ripe_ap.n_ground_truth, all_boxes=all_ap.n_ground_truth,
        latency_median_ms=latency[largest].median_ms, latency_p95_ms=latency[largest].p95_ms,
        latency_image_size=largest, latency_by_image_size=latency, by_fruit_size=by_fruit, by_image_size=by_image,
        by_visibility=by_visibility,
    )  # fmt: skip


@dataclass(frozen=True)
class ComparedDetector:
    """One detector of a ``compare``: its ripe AP50 on the images, and against the first detector on the same
    resampled images."""

    name: str
    scores: str
    ripe_ap50: float
    ripe_ap50_ci95: tuple[float, float]
    """2.5th and 97.5th percentiles of ripe AP50 over the resampled image sets: how far another draw of as many
    images of this kind could put it."""
    difference: float | None
    """``ripe_ap50`` minus the first detector's; None for the first."""
    difference_ci95: tuple[float, float] | None
    """The same percentiles of the difference, drawn on the same images for both (a paired bootstrap): an interval
    that holds 0 says these images cannot tell the two apart."""
    share_not_better: float | None
    """Share of the resampled sets where this detector's ripe AP50 is at most the first's."""


@dataclass(frozen=True)
class CompareReport:
    images: int
    ripe_boxes: int
    resamples: int
    seed: int
    detectors: list[ComparedDetector]

    def as_dict(self) -> dict[str, object]:
        return asdict(self)

    def lines(self) -> list[str]:
        out = [f"{self.images} images, {self.ripe_boxes} ripe boxes, {self.resamples} resamples of the images (seed "
               f"{self.seed}); ripe AP50 with its 95% interval, and against {self.detectors[0].name}:"]  # fmt: skip
        width = max(len(d.name) for d in self.detectors)
        for d in self.detectors:
            line = f"  {d.name:{width}s} {d.ripe_ap50:.4f} [{d.ripe_ap50_ci95[0]:.4f}, {d.ripe_ap50_ci95[1]:.4f}]"
            if d.difference is not None and d.difference_ci95 is not None and d.share_not_better is not None:
                low, high = d.difference_ci95
                line += f"  {d.difference:+.4f} [{low:+.4f}, {high:+.4f}], not better in {d.share_not_better:.1%}"
            out.append(line + f"  ({d.scores})")
        return out


def compare(
    detectors: dict[str, Detector],
    images_dir: Path,
    labels_dir: Path,
    ripe_classes: Collection[int] = (0,),
    ignore_dir: Path | None = None,
    resamples: int = 2000,
    seed: int = 0,
    progress: bool = True,
) -> CompareReport:
    """Ripe AP50 of several detectors on one labelled folder, each with a bootstrap interval (the images drawn
    with replacement ``resamples`` times), and each against the first on the same draws. On a small real set
    (79 photos, 95 ripe fruit) AP moves by several hundredths with the images alone; this says which differences
    the set can resolve. Boxes are ranked and matched as in ``evaluate``."""
    if not detectors:
        raise ValueError("compare needs at least one detector")
    if resamples < 1:
        raise ValueError(f"resamples must be at least 1, not {resamples}")
    if ignore_dir is not None and not ignore_dir.is_dir():
        raise FileNotFoundError(f"no ignore folder at {ignore_dir}")
    paths = _labelled_images(images_dir, labels_dir)
    truth: dict[str, np.ndarray] = {}
    ignore: dict[str, np.ndarray] = {}
    matched: list[dict[str, list[tuple[float, bool]]]] = [{} for _ in detectors]
    floors = [_ranking_floor(detector) for detector in detectors.values()]
    with tqdm(total=len(paths) * len(detectors), disable=not progress, unit="img", desc="detecting") as bar:
        for path in paths:
            image = read_rgb(path)
            labels = _read_labels(path.stem, image.shape[1], image.shape[0], labels_dir, ripe_classes, ignore_dir)
            truth[path.stem], ignore[path.stem] = labels.boxes[labels.ripe], labels.ripe_regions
            for k, detector in enumerate(detectors.values()):
                found = by_label(detector.detect(image, threshold=floors[k]), "ripe")
                matched[k][path.stem] = match(found, truth[path.stem], 0.5, ignore[path.stem])
                bar.update(1)
    n_gt = {stem: len(boxes) for stem, boxes in truth.items()}
    full = [ap_over_images(m, sorted(n_gt), n_gt) for m in matched]
    with tqdm(total=resamples, disable=not progress, unit="draw", desc="resampling") as bar:
        draws = bootstrap_ap(matched, n_gt, resamples, seed, progress=bar.update)
    out = []
    for k, (name, detector) in enumerate(detectors.items()):
        low, high = np.nanpercentile(draws[k], [2.5, 97.5])
        diff: float | None = None
        diff_ci: tuple[float, float] | None = None
        not_better: float | None = None
        if k > 0:
            d = draws[k] - draws[0]
            d_low, d_high = np.nanpercentile(d, [2.5, 97.5])
            diff, diff_ci = full[k] - full[0], (float(d_low), float(d_high))
            not_better = float(np.mean(d[~np.isnan(d)] <= 0))
        out.append(
            ComparedDetector(name, _score_kind(detector), full[k], (float(low), float(high)), diff, diff_ci, not_better)
        )
    return CompareReport(len(paths), sum(n_gt.values()), resamples, seed, out)

"""Score calibration: a heatmap peak, and what its box looks like, turned into the chance that the box is right.

BerryNet's score is its heatmap's peak. At the same peak a small box is wrong more often than a large one: a fruit
a few pixels across rarely pins its box down to IoU 0.5, and most boxes on no fruit are small. A logistic model of
terms of the box (``TERMS``: the peak's logit, the box's size in the network's input pixels, whether the input was
a small one such as the tip camera's, how far the box is from square, whether it touches the image's edge) and of
their products (``FEATURES``), fitted per label on renders the network never trained on, gives each box the chance
that it matches a labelled fruit at IoU 0.5. It ranks boxes against each other better than the peak does, and its
0.3 means about three right boxes in ten.

The fit is stored beside the weights (``calibration_path``) as JSON, written by ``detect2grasp detector
calibrate``; ``LearnedDetector`` applies it when the file is there. A file names its features, so files of the
first format (the peak and the size alone, ``FEATURES_V1``) still load and apply as they were fitted.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from perception.detection import Letterbox
from perception.metrics import box_size_px

FORMAT = "berrynet-score-calibration-v2"
FORMATS_READ = ("berrynet-score-calibration-v1", FORMAT)
SMALL_INPUT_PX = 320
"""An input whose long side is at most this is "small": the tip camera's 320x240 frames (the base camera's and
photos run at 640). Its boxes are right at other rates than a base view's at the same peak and size."""
EDGE_PX = 1.0
"""A box this close to the image's edge "touches" it: a fruit cut by the frame, its box a sliver of it."""
TERMS = ("logit(score)", "log(size)", "small input", "|log(aspect)|", "at edge")
"""The terms ``box_terms`` computes: size is the side of a square of the box's area in the network's input pixels,
aspect its width over its height; "small input" and "at edge" are 0 or 1."""
_BINARY = ("small input", "at edge")
FEATURES = (
    "1",
    *TERMS,
    *(
        f"{a}^2" if a == b else f"{a} * {b}"
        for a, b in itertools.combinations_with_replacement(TERMS, 2)
        if not (a == b and a in _BINARY)  # a 0-or-1 term's square is the term again
    ),
)
"""Inputs of the logistic model that ``detect2grasp detector calibrate`` fits: a constant, the terms, and every
product of two of them (19 in all). Measured on the default weights (fitted on seeds 905 / 906): ripe AP50 0.839
on the mean of the eleven held-out render sets, against 0.833 with ``FEATURES_V1``."""
FEATURES_V1 = ("1", "logit(score)", "log(size)", "logit(score) * log(size)", "log(size)^2")
"""The first format's features: the peak and the box's size alone."""
RIDGE = 1e-3
"""L2 penalty of the fit, so that a label with few boxes still gives finite coefficients."""


def box_terms(
    scores: NDArray[np.floating], boxes_px: NDArray[np.floating], image_wh: tuple[int, int], box: Letterbox
) -> dict[str, NDArray[np.float64]]:
    """Each of ``TERMS`` for boxes (N, 4) in the image's own pixels, their peaks ``scores``, in an image of size
    ``image_wh`` that ``box`` letterboxed into the network's input."""
    s = np.clip(np.asarray(scores, float), 1e-4, 1 - 1e-4)
    b = np.asarray(boxes_px, float).reshape(-1, 4)
    w, h = np.maximum(b[:, 2] - b[:, 0], 1e-3), np.maximum(b[:, 3] - b[:, 1], 1e-3)
    edge = np.minimum.reduce([b[:, 0], b[:, 1], image_wh[0] - b[:, 2], image_wh[1] - b[:, 3]])
    small = max(box.input_width_px, box.input_height_px) <= SMALL_INPUT_PX
    return {
        "logit(score)": np.log(s / (1 - s)),
        "log(size)": np.log(np.maximum(box_size_px(b) * box.scale, 1.0)),
        "small input": np.full(len(s), float(small)),
        "|log(aspect)|": np.abs(np.log(w / h)),
        "at edge": (edge < EDGE_PX).astype(float),
    }


@functools.cache
def _factors(name: str) -> tuple[str, ...]:
    """The terms a feature multiplies: () for "1", (A,) for a term, (A, B) for "A * B", (A, A) for "A^2"."""
    parts = (name[:-2], name[:-2]) if name.endswith("^2") else tuple(name.split(" * "))
    if name == "1":
        return ()
    if len(parts) > 2 or any(part not in TERMS for part in parts):
        raise ValueError(f"unknown calibration feature {name!r}: features are '1', {', '.join(TERMS)} and products")
    return parts


def feature_matrix(names: Sequence[str], terms: dict[str, NDArray[np.float64]]) -> NDArray[np.float64]:
    """(N, len(names)): each feature by name, "1", a term of ``TERMS``, "A * B" or "A^2"."""
    n = len(next(iter(terms.values())))
    x = np.ones((n, len(names)))
    for i, name in enumerate(names):
        for factor in _factors(name):
            x[:, i] *= terms[factor]
    return x


def fit_logistic(x: NDArray[np.float64], correct: NDArray[np.bool_], iterations: int = 50) -> NDArray[np.float64]:
    """Coefficients of P(correct | x) by Newton's method on the penalised log-likelihood."""
    y = np.asarray(correct, float)
    w = np.zeros(x.shape[1])
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-np.clip(x @ w, -30, 30)))
        grad = x.T @ (p - y) + RIDGE * w
        hess = (x * (p * (1 - p))[:, None]).T @ x + RIDGE * np.eye(len(w))
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return w


@dataclass(frozen=True)
class ScoreCalibration:
    coefficients: dict[str, list[float]]
    """Per label, one coefficient per entry of ``features``; a label without any keeps its raw score."""
    fitted_on: dict[str, object] = field(default_factory=dict)
    """What the fit saw: weights, data, numbers of boxes (written into the file, for the model card)."""
    features: tuple[str, ...] = FEATURES

    def __post_init__(self) -> None:
        for name in self.features:
            _factors(name)  # raises on a name it does not know
        for label, w in self.coefficients.items():
            if len(w) != len(self.features):
                raise ValueError(f"{label}: {len(w)} coefficients for {len(self.features)} features")

    def apply(
        self, scores: NDArray[np.floating], boxes_px: NDArray[np.floating], labels: Sequence[str],
        image_wh: tuple[int, int], box: Letterbox,
    ) -> NDArray[np.float64]:  # fmt: skip
        """Calibrated scores of boxes (N, 4) in the image's own pixels with peaks ``scores`` and ``labels``, in an
        image of ``image_wh`` that ``box`` letterboxed into the network's input."""
        out = np.asarray(scores, float).copy()
        if not len(out):
            return out
        x = feature_matrix(self.features, box_terms(out, boxes_px, image_wh, box))
        for label, w in self.coefficients.items():
            rows = np.array([lab == label for lab in labels])
            if rows.any():
                out[rows] = 1.0 / (1.0 + np.exp(-np.clip(x[rows] @ np.asarray(w), -30, 30)))
        return out

    def fits(self, weights: Path) -> bool:
        """Whether this calibration was fitted on these weights (same bytes); one that names none fits any."""
        digest = self.fitted_on.get("weights_sha256")
        return digest is None or digest == weights_digest(weights)

    def save(self, path: Path) -> None:
        body = {"format": FORMAT, "features": list(self.features), "coefficients": self.coefficients}
        path.write_text(json.dumps(body | {"fitted_on": self.fitted_on}, indent=1) + "\n")

    @classmethod
    def load(cls, path: Path) -> ScoreCalibration:
        body = json.loads(Path(path).read_text())
        if body.get("format") not in FORMATS_READ or not isinstance(body.get("features"), list):
            raise ValueError(f"{path} is not a score calibration ({' or '.join(FORMATS_READ)}) naming its features")
        coefficients = {str(k): [float(c) for c in v] for k, v in body["coefficients"].items()}
        try:
            return cls(coefficients, body.get("fitted_on", {}), tuple(str(f) for f in body["features"]))
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None


def weights_digest(weights: Path) -> str:
    """SHA-256 of the weights file's bytes: a calibration names the weights it was fitted on by it."""
    return hashlib.sha256(Path(weights).read_bytes()).hexdigest()


def calibration_path(weights: Path) -> Path:
    """Where a weights file's calibration lives: ``berrynet.pt`` -> ``berrynet.calibration.json``."""
    return Path(weights).with_suffix(".calibration.json")


def fit_calibration(
    weights: Path,
    data_dirs: Sequence[Path],
    class_labels: dict[int, str],
    progress: bool = True,
) -> ScoreCalibration:
    """Run the weights, uncalibrated, over YOLO datasets (``DIR/images``, ``DIR/labels``, optional ``DIR/ignore``)
    and fit each label's calibration: a box is right when it matches a labelled fruit of its label at IoU 0.5,
    wrong when it matches none, and left out when it matches only an ignore region. ``class_labels`` maps the
    datasets' class ids to labels ("ripe", "unripe"); use renders the weights were not trained on."""
    from tqdm import tqdm

    from perception.data import labelled_images, read_rgb, read_yolo_labels
    from perception.learned import RAW_SCORE_FLOOR, LearnedDetector
    from perception.metrics import match_flags

    detector = LearnedDetector(weights, calibrate=False)
    rows: dict[str, list[tuple[NDArray[np.float64], bool]]] = {label: [] for label in set(class_labels.values())}
    paths = [(d, p) for d in data_dirs for p in labelled_images(Path(d) / "images", Path(d) / "labels")]
    if not paths:
        raise ValueError(f"no images in {', '.join(str(Path(d) / 'images') for d in data_dirs)}")
    for folder, path in tqdm(paths, disable=not progress, unit="img", desc="calibrating"):
        image = read_rgb(path)
        h, w = image.shape[:2]
        boxes, classes = read_yolo_labels(Path(folder) / "labels" / f"{path.stem}.txt", w, h)
        ignore_file = Path(folder) / "ignore" / f"{path.stem}.txt"
        regions, region_classes = (
            read_yolo_labels(ignore_file, w, h) if ignore_file.is_file() else (boxes[:0], classes[:0])
        )
        box = detector.input_letterbox(w, h)
        dets = detector.detect(image, threshold=RAW_SCORE_FLOOR)
        for label in rows:
            ids = [c for c, lab in class_labels.items() if lab == label]
            mine = [d for d in dets if d.label == label]
            preds = [(d.score, np.array([d.x1_px, d.y1_px, d.x2_px, d.y2_px])) for d in mine]
            flags = match_flags(preds, boxes[np.isin(classes, ids)], 0.5, regions[np.isin(region_classes, ids)])
            if not preds:
                continue
            x = feature_matrix(
                FEATURES, box_terms(np.array([s for s, _ in preds]), np.array([b for _, b in preds]), (w, h), box)
            )
            rows[label] += [(xi, flag) for xi, flag in zip(x, flags, strict=True) if flag is not None]
    coefficients = {}
    counts = {}
    for label, r in sorted(rows.items()):
        counts[label] = {"boxes": len(r), "right": int(sum(f for _, f in r))}
        if len(r) < 20 or counts[label]["right"] in (0, len(r)):
            continue  # too few, or all one kind, to fit: this label keeps its raw scores
        x = np.stack([xi for xi, _ in r])
        coefficients[label] = [float(c) for c in fit_logistic(x, np.array([f for _, f in r]))]
    fitted_on = {
        "weights": Path(weights).name,
        "weights_sha256": weights_digest(weights),
        "data": [Path(d).name for d in data_dirs],
        "images": len(paths),
        "boxes": counts,
    }
    return ScoreCalibration(coefficients, fitted_on, FEATURES)

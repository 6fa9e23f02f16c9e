"""Score calibration: a heatmap peak, and the size of its box, turned into the chance that the box is right.

BerryNet's score is its heatmap's peak. At the same peak a small box is wrong more often than a large one: a fruit
a few pixels across rarely pins its box down to IoU 0.5, and most boxes on no fruit are small. A logistic model of
the peak's logit and the box's size in the network's input pixels (``FEATURES``), fitted per label on renders the
network never trained on, gives each box the chance that it matches a labelled fruit at IoU 0.5. It ranks boxes
of different sizes against each other better than the peak does, and its 0.3 means about three right boxes in ten.

The fit is stored beside the weights (``calibration_path``) as JSON, written by ``detect2grasp detector
calibrate``; ``LearnedDetector`` applies it when the file is there.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

FORMAT = "berrynet-score-calibration-v1"
FEATURES = ("1", "logit(score)", "log(size)", "logit(score) * log(size)", "log(size)^2")
"""Inputs of the logistic model; size is the side of a square of the box's area, in the network's input pixels."""
RIDGE = 1e-3
"""L2 penalty of the fit, so that a label with few boxes still gives finite coefficients."""


def features(scores: NDArray[np.floating], sizes_px: NDArray[np.floating]) -> NDArray[np.float64]:
    s = np.clip(np.asarray(scores, float), 1e-4, 1 - 1e-4)
    logit = np.log(s / (1 - s))
    log_size = np.log(np.maximum(np.asarray(sizes_px, float), 1.0))
    return np.stack([np.ones_like(logit), logit, log_size, logit * log_size, log_size**2], axis=1)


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
    """Per label, one coefficient per entry of ``FEATURES``; a label without any keeps its raw score."""
    fitted_on: dict[str, object] = field(default_factory=dict)
    """What the fit saw: weights, data, numbers of boxes (written into the file, for the model card)."""

    def apply(self, scores: NDArray[np.floating], sizes_px: NDArray[np.floating], labels: Sequence[str]) -> NDArray:
        out = np.asarray(scores, float).copy()
        if not len(out):
            return out
        x = features(out, sizes_px)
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
        body = {"format": FORMAT, "features": list(FEATURES), "coefficients": self.coefficients}
        path.write_text(json.dumps(body | {"fitted_on": self.fitted_on}, indent=1) + "\n")

    @classmethod
    def load(cls, path: Path) -> ScoreCalibration:
        body = json.loads(Path(path).read_text())
        if body.get("format") != FORMAT or body.get("features") != list(FEATURES):
            raise ValueError(f"{path} is not a {FORMAT} file with features {list(FEATURES)}")
        coefficients = {str(k): [float(c) for c in v] for k, v in body["coefficients"].items()}
        if any(len(v) != len(FEATURES) for v in coefficients.values()):
            raise ValueError(f"{path}: each label needs {len(FEATURES)} coefficients")
        return cls(coefficients, body.get("fitted_on", {}))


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

    from perception.data import list_images, read_rgb, read_yolo_labels
    from perception.learned import RAW_SCORE_FLOOR, LearnedDetector
    from perception.metrics import box_size_px, match_flags

    detector = LearnedDetector(weights, calibrate=False)
    rows: dict[str, list[tuple[float, float, bool]]] = {label: [] for label in set(class_labels.values())}
    paths = [(d, p) for d in data_dirs for p in list_images(Path(d) / "images")]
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
        scale = detector.input_scale(w, h)
        dets = detector.detect(image, threshold=RAW_SCORE_FLOOR)
        for label in rows:
            ids = [c for c, lab in class_labels.items() if lab == label]
            mine = [d for d in dets if d.label == label]
            preds = [(d.score, np.array([d.x1_px, d.y1_px, d.x2_px, d.y2_px])) for d in mine]
            flags = match_flags(preds, boxes[np.isin(classes, ids)], 0.5, regions[np.isin(region_classes, ids)])
            for (score, b), flag in zip(preds, flags, strict=True):
                if flag is not None:
                    rows[label].append((score, float(box_size_px(b)[0]) * scale, flag))
    coefficients = {}
    counts = {}
    for label, r in sorted(rows.items()):
        counts[label] = {"boxes": len(r), "right": int(sum(f for *_, f in r))}
        if len(r) < 20 or counts[label]["right"] in (0, len(r)):
            continue  # too few, or all one kind, to fit: this label keeps its raw scores
        arr = np.array([(s, z) for s, z, _ in r])
        coefficients[label] = [
            float(c) for c in fit_logistic(features(arr[:, 0], arr[:, 1]), np.array([f for *_, f in r]))
        ]
    fitted_on = {
        "weights": Path(weights).name,
        "weights_sha256": weights_digest(weights),
        "data": [Path(d).name for d in data_dirs],
        "images": len(paths),
        "boxes": counts,
    }
    return ScoreCalibration(coefficients, fitted_on)

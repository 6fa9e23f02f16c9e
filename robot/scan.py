"""Scan: sweep the base camera over the plant, detect and localise berries, merge them across views.

Each view's detections are localised with the aligned depth (perception/localize.py) and put in a
``BerryMap``: a detection within ``merge_distance_m`` of a known berry updates it (inverse-variance mean
of the positions, the best of the scores, a score-weighted vote on ripeness); anything else is a new
berry with the next id. Ids are stable for the life of the map, so an operator's choice stays valid.
The best score, not a noisy-or: the views of one berry see the same fruit from nearby, so their scores
are not independent chances, and multiplying them out made two views at 0.7 read 0.91.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from perception.detection import Detection, Detector
from perception.localize import LocalizationConfig, localize
from robot.interfaces import RGBDFrame, RobotBackend
from robot.transforms import FloatArray


@dataclass(frozen=True)
class ScanConfig:
    views_rad: tuple[tuple[float, float], ...] = (
        (-0.45, 0.30), (0.0, 0.30), (0.45, 0.30), (0.45, -0.15), (0.0, -0.15), (-0.45, -0.15),
    )  # fmt: skip
    """(pan, tilt) of each view, in order (a serpentine). Pan 0 looks at the row; positive tilt looks down.
    With the D435i's 55 x 42 deg at 640x480 these cover about +-55 deg across and -35..+30 deg up."""
    settle_s: float = 0.1
    """Wait after the pan-tilt unit stops, so the image is not blurred by its motion."""
    move_timeout_s: float = 3.0
    merge_distance_m: float = 0.012
    """Detections closer than this are one berry. Less than a berry's diameter: neighbours on a truss touch."""
    min_score: float = 0.3
    localization: LocalizationConfig = field(default_factory=LocalizationConfig)


@dataclass
class BerryEstimate:
    id: str
    p_base_m: FloatArray
    confidence: float
    """The best score among the detections merged into this berry (with calibrated scores: the chance, by the
    surest view, that the berry is a fruit)."""
    ripe: bool
    sigma_m: float
    radius_m: float
    n_views: int = 1
    ripe_votes: float = 0.0  # score-weighted: positive says ripe

    def as_dict(self) -> dict:
        return {
            "id": self.id,
            "p_base_m": [round(float(v), 5) for v in self.p_base_m],
            "confidence": round(float(self.confidence), 4),
            "ripe": bool(self.ripe),
            "sigma_m": round(float(self.sigma_m), 5),
            "radius_m": round(float(self.radius_m), 5),
            "n_views": self.n_views,
        }


class BerryMap:
    """Berries found so far, merged across views. Thread-safe: the console reads while a scan writes."""

    def __init__(self, merge_distance_m: float = ScanConfig.merge_distance_m) -> None:
        self.merge_distance_m = merge_distance_m
        self._berries: dict[str, BerryEstimate] = {}
        self._next = 1
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._berries)

    def __contains__(self, berry_id: object) -> bool:
        return berry_id in self._berries

    def get(self, berry_id: str) -> BerryEstimate:
        try:
            return self._berries[berry_id]
        except KeyError:
            raise KeyError(f"no berry {berry_id!r}; known: {', '.join(self._berries) or 'none (scan first)'}") from None

    def all(self) -> list[BerryEstimate]:
        with self._lock:
            return list(self._berries.values())

    def clear(self) -> None:
        with self._lock:
            self._berries.clear()

    def add(self, p_base_m: FloatArray, sigma_m: float, score: float, ripe: bool, radius_m: float) -> BerryEstimate:
        p = np.asarray(p_base_m, float)
        vote = score if ripe else -score
        with self._lock:
            nearest: BerryEstimate | None = None
            best = self.merge_distance_m
            for b in self._berries.values():
                d = float(np.linalg.norm(b.p_base_m - p))
                if d < best:
                    nearest, best = b, d
            if nearest is None:
                berry = BerryEstimate(f"b{self._next}", p, score, ripe, sigma_m, radius_m, 1, vote)
                self._next += 1
                self._berries[berry.id] = berry
                return berry
            w_old, w_new = 1.0 / nearest.sigma_m**2, 1.0 / sigma_m**2
            nearest.p_base_m = (w_old * nearest.p_base_m + w_new * p) / (w_old + w_new)
            nearest.sigma_m = float(np.sqrt(1.0 / (w_old + w_new)))
            nearest.radius_m = (nearest.radius_m * nearest.n_views + radius_m) / (nearest.n_views + 1)
            nearest.confidence = max(nearest.confidence, score)
            nearest.ripe_votes += vote
            nearest.ripe = nearest.ripe_votes > 0
            nearest.n_views += 1
            return nearest


@dataclass(frozen=True)
class ScanView:
    index: int
    pan_rad: float
    tilt_rad: float
    frame: RGBDFrame
    detections: list[Detection]
    localized: list[str]  # berry ids the view's detections were merged into
    failures: dict[str, int]  # localisation failure reason -> count


def scan(
    backend: RobotBackend,
    detector: Detector,
    config: ScanConfig = ScanConfig(),
    berries: BerryMap | None = None,
    on_view: Callable[[ScanView], None] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
) -> BerryMap:
    """Visit each view, detect, localise and merge. Returns the (possibly given) map."""
    berries = berries if berries is not None else BerryMap(config.merge_distance_m)
    clock, pan_tilt, camera = backend.clock, backend.pan_tilt, backend.base_camera
    for i, (pan, tilt) in enumerate(config.views_rad):
        if should_stop():
            break
        pan_tilt.move_to(pan, tilt)
        waited = 0.0
        while pan_tilt.is_moving() and waited < config.move_timeout_s:
            clock.sleep(0.02)
            waited += 0.02
        clock.sleep(config.settle_s)
        frame = camera.capture()
        detections = [d for d in detector.detect(frame.color) if d.score >= config.min_score]
        ids: list[str] = []
        failures: dict[str, int] = {}
        for det in detections:
            loc = localize(det, frame.depth_m, frame.intrinsics, frame.T_base_camera, config.localization)
            if loc.p_base_m is None:
                key = loc.failure.value if loc.failure is not None else "unknown"
                failures[key] = failures.get(key, 0) + 1
                continue
            ids.append(berries.add(loc.p_base_m, loc.sigma_m, det.score, det.label == "ripe", loc.radius_m).id)
        if on_view is not None:
            on_view(ScanView(i, pan, tilt, frame, detections, ids, failures))
    return berries

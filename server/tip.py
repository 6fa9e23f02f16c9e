"""The tip camera as people see it: the live view's newest JPEG with the detector's boxes drawn, and each trial's
keyframes written to the store, on a thread of their own so that the robot's loop never waits for them."""

from __future__ import annotations

import functools
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from perception.overlay import draw_detections
from server.store import StorageError, Store

log = logging.getLogger(__name__)

KEYFRAME_EVERY = 5
"""Keep every fifth tip frame of a trial (6 per second) as a JPEG keyframe where the detector ran on it, and the
last frame it ran on."""


@dataclass
class TipStream:
    """The newest tip-camera frame as JPEG, with a condition for streams that wait for the next one."""

    jpeg: bytes = b""
    index: int = -1
    cond: threading.Condition = field(default_factory=threading.Condition)
    closed: bool = False
    """The server is going down: streams end instead of waiting for frames."""

    def put(self, jpeg: bytes) -> None:
        with self.cond:
            self.jpeg, self.index = jpeg, self.index + 1
            self.cond.notify_all()

    def wait_newer(self, index: int, timeout_s: float = 1.0) -> tuple[int, bytes]:
        with self.cond:
            self.cond.wait_for(lambda: self.index > index or self.closed, timeout=timeout_s)
            return self.index, self.jpeg

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify_all()


@functools.cache
def placeholder_jpeg(text: str = "no tip-camera frame yet", size: tuple[int, int] = (320, 240)) -> bytes:
    """A dark picture that says ``text``, for a live view while the tip camera sends nothing (it keeps the page's
    <img> from waiting for ever, and tells the operator why it is empty)."""
    w, h = size
    image = np.full((h, w, 3), 24, np.uint8)
    scale = 0.5
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.putText(
        image, text, ((w - tw) // 2, (h + th) // 2), cv2.FONT_HERSHEY_SIMPLEX, scale, (200, 200, 200), 1, cv2.LINE_AA
    )
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 80])
    return buf.tobytes() if ok else b""


def encode_tip_jpeg(image: np.ndarray, detections: list[list[Any]], quality: int = 80) -> bytes:
    """The tip image with its detection boxes drawn (``perception.overlay.draw_detections``), as JPEG."""
    ok, buf = cv2.imencode(".jpg", draw_detections(image, detections), [cv2.IMWRITE_JPEG_QUALITY, quality])
    return buf.tobytes() if ok else b""


@dataclass
class Keyframe:
    trial_id: int
    index: int
    time_s: float
    image: np.ndarray
    detections: list[list[Any]]


class TipPublisher:
    """Turns tip frames into what people see, on a thread of its own so the robot's loop never waits for it.

    The live view gets the newest frame as JPEG with its boxes (older ones are dropped when encoding falls
    behind); trial keyframes are all written to the store, in order. Between trials frames come without boxes
    and every ``idle_detect_every``-th is run through the detector here (the arm is still; torch and the JPEG
    encoder release the GIL, so this overlaps with the next render).
    """

    idle_detect_every = 3

    def __init__(
        self,
        tip: TipStream,
        store: Store,
        detect: Callable[[np.ndarray], list[list[Any]]],
        on_image: Callable[[np.ndarray], None] | None = None,
    ) -> None:
        self.tip, self.store, self.detect, self.on_image = tip, store, detect, on_image
        self._cond = threading.Condition()
        self._frame: tuple[np.ndarray, list[list[Any]] | None, int] | None = None
        self._keyframes: list[Keyframe] = []
        self._idle_boxes: list[list[Any]] = []
        self._busy = False
        self._closed = False
        self._storage_error: str | None = None
        self._thread = threading.Thread(target=self._run, name="tip-publisher", daemon=True)
        self._thread.start()

    def submit(self, image: np.ndarray, detections: list[list[Any]] | None, index: int) -> None:
        """A new frame; ``detections`` None: an idle frame (boxes from the last idle detection)."""
        with self._cond:
            self._frame = (image, detections, index)
            self._cond.notify_all()  # flush() may wait on the same condition: wake the worker too

    def keyframe(self, keyframe: Keyframe) -> None:
        with self._cond:
            self._keyframes.append(keyframe)
            self._cond.notify_all()

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until every submitted frame and keyframe is handled."""
        with self._cond:
            return self._cond.wait_for(
                lambda: self._frame is None and not self._keyframes and not self._busy, timeout=timeout_s
            )

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._closed or self._frame is not None or bool(self._keyframes))
                if self._closed:
                    return
                frame, self._frame = self._frame, None
                keyframes, self._keyframes = self._keyframes, []
                self._busy = True
            try:
                if frame is not None:
                    self._publish(*frame)
                for k in keyframes:  # training data: the plain image, no boxes drawn
                    jpeg = encode_tip_jpeg(k.image, [], quality=90)
                    self.store.add_keyframe(k.trial_id, k.index, jpeg, k.time_s, k.detections)
            except StorageError as exc:  # the disk full: said once (the page shows it), not at every keyframe
                if str(exc) != self._storage_error:
                    log.error("%s", exc)
                self._storage_error = str(exc)
            except Exception:  # a viewer-side failure must never stop the stream for good
                log.exception("publishing a tip frame failed")
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    def _publish(self, image: np.ndarray, detections: list[list[Any]] | None, index: int) -> None:
        if detections is None:
            if index % self.idle_detect_every == 0 or not self._idle_boxes:
                self._idle_boxes = self.detect(image)
            detections = self._idle_boxes
        self.tip.put(encode_tip_jpeg(image, detections))
        if self.on_image is not None:
            self.on_image(image)

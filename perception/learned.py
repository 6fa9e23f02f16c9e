"""The learned berry detector: BerryNet weights behind the ``Detector`` interface."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

from perception.detection import LABELS, Detection, Letterbox, input_size_for, letterbox, letterbox_geometry
from perception.model import decode, fold_batchnorm, model_for
from perception.scores import ScoreCalibration, calibration_path
from perception.train import load_weights

DEFAULT_WEIGHTS = Path(__file__).with_name("weights") / "berrynet.pt"
DEFAULT_MAX_SIDE_PX = 640
"""Images larger than this are letterboxed down to it; camera frames (320x240, 640x480) run at their own size."""
TIP_MAX_SIDE_PX = 160
"""The tip camera's frames are letterboxed to this for the servo: close up a berry spans 20 px or more even at
half size, and the detector costs a quarter (measured over 20 simulated harvest trials: no trial lost, 3 more
reached; bench/detector.py times both sizes)."""
LOOP_THREADS = 1
"""Torch's intra-op threads once a servo detector exists (``for_tip_camera``). One: when another process holds a
core, a multi-threaded forward pass waits at every layer's barrier for a thread the scheduler has parked.
Measured on this 2-core machine while a training run held both cores: the wide net (now the default) took 450 ms
per tip frame with two threads and 9 ms with one; over 8 harvest trials wall/sim was 4.3 against 1.5 (the small
net, ``berrynet_small.pt``: 3.3 against 1.1), with the same outcomes."""
FROZEN_SHAPES = 8
"""Input sizes per detector run by a traced, frozen graph (``torch.jit.freeze``), made the second time a size is
seen (a camera stream; a one-off photo stays eager). Freezing pre-packs the convolutions' weights for oneDNN and
fuses each ReLU and sum into its convolution; the eager model re-packs weights on every call. ``bench/detector.py``
side by side on a 2-core AMD EPYC (no AVX-512), three runs: 7.0-7.5 ms against 8.4-9.6 at 320x240, 4.0-4.1
against 5.2-5.8 at the servo's 160 px on one thread, 14.8-17.5 against 16.6-20.8 at 640x480; the boxes are the
same. Tracing and freezing take 0.3-1.4 s per size, once per process (``prepare`` does it ahead of a stream).
TorchScript is deprecated in favour of ``torch.compile``, which here took 21 s to compile and gained nothing."""
DEFAULT_THRESHOLD = 0.3
"""Operating threshold on the score (the model card reports precision and recall there): the calibrated score where
the weights have a calibration (``perception.scores``), else the heatmap's peak."""
RAW_SCORE_FLOOR = 0.05
"""With a calibration, the heatmap's peaks down to this are decoded and calibrated, then the threshold applies to
the calibrated scores (calibration can raise a large box's score above its peak's). The evaluation ranks all of
them (``ranking_floor``), as it ranks an uncalibrated detector's peaks down to the same 0.05."""


class LearnedDetector:
    def __init__(
        self,
        weights: Path = DEFAULT_WEIGHTS,
        threshold: float = DEFAULT_THRESHOLD,
        threads: int | None = None,
        max_side_px: int = DEFAULT_MAX_SIDE_PX,
        freeze: bool = True,
        calibrate: bool = True,
    ) -> None:
        """``freeze``: run camera streams' sizes as frozen graphs (``FROZEN_SHAPES``); off, always the eager model
        (the benchmark's baseline). ``calibrate``: score boxes with the weights' calibration when there is one
        (``perception.scores.calibration_path``) and it was fitted on these weights; off, the heatmap's peaks."""
        self.max_side_px = max_side_px
        self.freeze = freeze
        self.name = Path(weights).name
        """The weights file's name, for what the console and logs report."""
        state, self.meta = load_weights(weights)
        model = model_for(self.meta)
        model.load_state_dict(state)
        # Folded batch norm and channels-last memory: about 4x faster than the plain model on this CPU.
        self.model = fold_batchnorm(model.eval()).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self.threshold = threshold
        path = calibration_path(weights)
        self.calibration = ScoreCalibration.load(path) if calibrate and path.is_file() else None
        if self.calibration is not None and not self.calibration.fits(weights):
            warnings.warn(
                f"{path.name} was fitted on other weights than {self.name} (their SHA-256 differs): scoring by the "
                "heatmap's peaks; fit it again with `detect2grasp detector calibrate`",
                stacklevel=2,
            )
            self.calibration = None
        self._frozen: dict[tuple[int, int], Callable[[torch.Tensor], tuple[torch.Tensor, ...]]] = {}
        self._seen: set[tuple[int, int]] = set()
        if threads is not None:
            torch.set_num_threads(threads)

    @classmethod
    def for_tip_camera(cls, weights: Path = DEFAULT_WEIGHTS) -> LearnedDetector:
        """The same weights at the servo's input size (``TIP_MAX_SIDE_PX``); sets torch's process-wide thread
        count to ``LOOP_THREADS``, for the control loop's sake. Scored by the heatmap's peaks: the calibration was
        fitted on frames at their own size, and at 160 px a berry has half the pixels (with it, `base` seed 1's
        trial 3 took 219 servo frames instead of 142)."""
        return cls(weights, max_side_px=TIP_MAX_SIDE_PX, threads=LOOP_THREADS, calibrate=False)

    def prepare(self, width_px: int, height_px: int) -> None:
        """Trace and freeze the graph for images of this size now, not at the stream's second frame."""
        w, h = input_size_for(width_px, height_px, self.max_side_px)
        if not self.freeze or (h, w) in self._frozen:  # nothing to do, as when each new pipeline asks again
            return
        x = torch.zeros((1, 3, h, w)).contiguous(memory_format=torch.channels_last)
        self._seen.add((h, w))
        with torch.inference_mode():
            self._forward(x)
            self._forward(x)  # the frozen graph's first runs also optimise it

    def _forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The model on one letterboxed batch: frozen for a size seen before (``FROZEN_SHAPES``), else eager."""
        key = (int(x.shape[-2]), int(x.shape[-1]))
        frozen = self._frozen.get(key)
        if frozen is not None:
            return frozen(x)
        if not self.freeze or key not in self._seen or len(self._frozen) >= FROZEN_SHAPES:
            self._seen.add(key)
            return self.model(x)
        try:
            with warnings.catch_warnings():  # trace and freeze announce their deprecation (see FROZEN_SHAPES)
                warnings.simplefilter("ignore", DeprecationWarning)
                graph = torch.jit.freeze(torch.jit.trace(self.model, x))
        except (AttributeError, RuntimeError) as exc:  # a torch without TorchScript: eager from now on
            warnings.warn(f"BerryNet runs eagerly: this torch could not freeze its graph ({exc})", stacklevel=2)
            self.freeze = False
            return self.model(x)
        self._frozen[key] = graph
        return graph(x)

    def detect(self, image_rgb: NDArray[np.uint8], threshold: float | None = None) -> list[Detection]:
        """Boxes in the image's own pixels; any size of image (letterboxed to at most ``max_side_px``)."""
        if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
            raise ValueError(f"expected an H x W x 3 RGB image, got shape {image_rgb.shape}")
        h, w = image_rgb.shape[:2]
        inp, box = letterbox(image_rgb, input_size_for(w, h, self.max_side_px))
        x = torch.from_numpy(inp).permute(2, 0, 1).unsqueeze(0).float().div_(255.0)
        x = x.contiguous(memory_format=torch.channels_last)
        floor = self.threshold if threshold is None else threshold
        with torch.inference_mode():
            heat, size, offset = self._forward(x)
            raw_floor = floor if self.calibration is None else RAW_SCORE_FLOOR
            out = decode(heat, size, offset, raw_floor)[0].numpy()
        if len(out) == 0:
            return []
        boxes = box.to_image(out[:, :4])
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, w)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, h)
        labels = [LABELS[int(c)] for c in out[:, 5]]
        scores = out[:, 4].astype(float)
        if self.calibration is not None:
            scores = self.calibration.apply(scores, boxes, labels, (w, h), box)
        return [
            Detection(float(b[0]), float(b[1]), float(b[2]), float(b[3]), float(s), label)
            for b, s, label in zip(boxes, scores, labels, strict=True)
            if s >= floor
        ]

    @property
    def score_kind(self) -> str:
        """What ``Detection.score`` is, in words (``detector eval`` reports it)."""
        if self.calibration is None:
            return "heatmap peaks"
        return f"calibrated ({calibration_path(Path(self.name)).name})"

    @property
    def ranking_floor(self) -> float:
        """The threshold the evaluation asks for to rank every box down to a peak of 0.05 (``RAW_SCORE_FLOOR``)."""
        return 0.0 if self.calibration is not None else RAW_SCORE_FLOOR

    def input_letterbox(self, width_px: int, height_px: int) -> Letterbox:
        """How an image of this size is letterboxed into the network's input."""
        return letterbox_geometry(width_px, height_px, input_size_for(width_px, height_px, self.max_side_px))

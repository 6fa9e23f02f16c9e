"""Visual servoing on the tip camera (paper, "Visual Servoing"), as a controller without I/O.

Every tip frame (30 Hz) the pipeline hands the detections to ``Servo.step``, which returns the tip twist
to command and the phase it is in:

- CENTER: the tracked berry is off centre: move sideways (PID on the image error, with a dead band and
  anti-windup), no forward motion.
- ADVANCE: the berry is inside the centre region: move along the line of sight, faster when the berry
  looks small (far), slower as it grows, still correcting sideways; back to CENTER if it leaves the region.
- CREEP: the berry is lost (occluded): move forward slowly for at most ``creep_timeout_s``.
- REACHED: the box is large enough that the berry is between the fingers: stop.
- LOST: it stayed lost past the creep budget: stop; the pipeline calls that an occlusion.

The tracked detection is the one nearest the image centre, as in the paper, among those close to where the
tracked berry was in the previous frame (so the loop does not jump to a neighbour). Tip frame: the optical frame
of the tip camera (x right, y down, z forward along the fingers).
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from perception.detection import Detection
from perception.metrics import iou_matrix
from robot.servo_control import PID, PIDGains, image_error
from robot.transforms import FloatArray


class ServoPhase(str, enum.Enum):
    CENTER = "center"
    ADVANCE = "advance"
    CREEP = "creep"
    REACHED = "reached"
    LOST = "lost"


@dataclass(frozen=True)
class ServoConfig:
    """Every gain, speed and threshold of the servo loop, in one place (documented in the README)."""

    gains: PIDGains = field(default_factory=PIDGains)
    center_region: float = 0.15
    """Normalised image error beyond which the loop stops advancing and re-centres (dead band is in gains)."""
    advance_region: float = 0.07
    """Centring is done, and advancing starts, once the error is inside this (hysteresis with center_region)."""
    advance_speed_max_m_s: float = 0.05
    advance_speed_min_m_s: float = 0.015
    advance_gain_per_s: float = 1.2
    """Forward speed = gain x estimated distance still to go, clipped to [min, max]."""
    creep_speed_m_s: float = 0.01
    creep_timeout_s: float = 1.2
    stop_box_fraction: float = 0.30
    """Stop when the box's larger side spans this share of the image width (for a berry of the typical size;
    scaled by ``measured_diameter_range_m``): a 25 mm berry is then ~35 mm in front of the camera, between the
    40 mm fingers (they reach 10-50 mm ahead of it). Going no deeper than needed keeps the finger tips off what
    hangs behind the fruit: over 40 simulated trials 0.34 (the grasp centre) reached 72.5%, 0.30 77.5%."""
    near_box_fraction: float = 0.22
    """A berry lost after growing past this share is taken to be just ahead: creeping on reaches it."""
    typical_berry_diameter_m: float = 0.025
    measured_diameter_range_m: tuple[float, float] | None = (0.018, 0.032)
    """The stop and near fractions are scaled to the berry's diameter as the base camera measured it (clipped
    to this range: the measurement is within 4% for most berries but off by a third for one in ten), so every
    berry stops at the same distance from the camera (the paper re-calibrates its thresholds per fruit size);
    None: all berries are taken to be ``typical_berry_diameter_m``. 40 simulated trials: 77.5% -> 80%."""
    min_score: float = 0.3
    keep_score: float = 0.15
    """Once locked on, the tracked berry's own detection (overlapping the last one it matched by at least
    ``keep_iou``) still counts down to this score; any other detection needs ``min_score``. A close berry in bright
    light can score just above ``min_score`` (0.30-0.46 over one ``light_20x`` servo), and a single frame under it
    handed the track to a smaller neighbour within the gate, which the servo then reached instead."""
    keep_iou: float = 0.5
    track_labels: tuple[str, ...] = ("ripe",)
    track_gate: float = 0.6
    """Once locked on, a detection counts as the tracked berry only if its centre is within this many box sizes
    of the last tracked centre (a neighbour appearing while the target is occluded is not followed)."""
    track_min_size: float = 0.5
    """... and only if its box's larger side is at least this share of the last tracked detection's: the camera
    closes in, so the berry does not shrink to half between frames, while a berry farther back that shows up in
    the gate when the target drops out is smaller (``light_20x`` seed 1: 61 px to 17 px, and the servo then
    reached that berry instead)."""
    acquire_radius: float = 0.3
    """Before servoing, the selected berry is the ripe detection nearest to where its estimate projects in the
    tip image, if within this share of the image width (the estimate is off by the base camera's error)."""
    skip_known_neighbours: bool = True
    """Before servoing, a detection that is another scanned berry (``is_known_neighbour``: it sits on that berry's
    projection, apart from the target's) is not taken for the target. 40-trial runs (2026-12-15): `base` 33 / 29 /
    30 of 40 on seeds 1-3 against 32 / 29 / 30, `corrupted_depth` 8 against 6."""
    neighbour_margin_m: float = 0.008
    """A scanned neighbour covers its projected radius plus this margin (its estimate is off by the base camera's
    error, as the target's is: ``reacquire_margin_m``), both for a detection sitting on it and for the overlap with
    the target's projection that leaves it out."""
    reacquire_margin_m: float = 0.008
    """While the berry is lost (a leaf in front, the view shifted as it was pushed aside), a ripe detection counts
    as the berry again if its centre lies within the berry's radius plus this margin of where the base camera's
    estimate projects from the current pose (see ``Expectation``); the track gate alone cannot re-find a berry
    whose image moved while it was hidden."""
    max_travel_m: float = 0.25
    """Forward travel allowed in one servo run (beyond it the berry is not where it seemed)."""


@dataclass(frozen=True)
class Expectation:
    """Where the selected berry should appear in the tip image now, from its 3D estimate and the arm's pose."""

    center_px: tuple[float, float]
    radius_px: float
    """How far from ``center_px`` a detection's centre may lie and still be taken for the berry."""


@dataclass(frozen=True)
class ServoCommand:
    twist_tip: FloatArray  # (vx, vy, vz, wx, wy, wz) in the tip camera frame
    phase: ServoPhase
    target: Detection | None
    error: FloatArray | None  # normalised image error of the tracked box
    box_fraction: float  # larger box side / image width, 0 when nothing is tracked


def nearest_to_center(detections: list[Detection], width_px: int, height_px: int) -> Detection | None:
    if not detections:
        return None
    return min(detections, key=lambda d: float(np.hypot(*image_error(d.center_px, width_px, height_px))))


def continuations(detections: list[Detection], last: Detection, c: ServoConfig) -> list[Detection]:
    """The tracked berry's own detections scoring under ``min_score`` but at least ``keep_score``: those of a
    tracked label overlapping ``last`` (its previous detection) by at least ``keep_iou``."""
    weak = [d for d in detections if c.keep_score <= d.score < c.min_score and d.label in c.track_labels]
    if not weak:
        return []
    boxes = np.array([[d.x1_px, d.y1_px, d.x2_px, d.y2_px] for d in [last, *weak]])
    iou = iou_matrix(boxes[:1], boxes[1:])[0]
    return [d for d, i in zip(weak, iou, strict=True) if i >= c.keep_iou]


def reacquire(detections: list[Detection], expected: Expectation) -> Detection | None:
    """The detection nearest to where the berry is expected, if within the expectation's radius."""
    eu, ev = expected.center_px
    near = [(float(np.hypot(d.center_px[0] - eu, d.center_px[1] - ev)), d) for d in detections]
    near = [(dist, d) for dist, d in near if dist <= expected.radius_px]
    return min(near, key=lambda x: x[0])[1] if near else None


def is_known_neighbour(det: Detection, target: Expectation, neighbours: list[Expectation]) -> bool:
    """Whether a tip detection is one of the other berries the scan found rather than the target. ``target`` and
    ``neighbours``: where each estimate projects now, with its projected radius. The detection is that neighbour
    when its centre lies within the neighbour's radius of the neighbour's projection and nearer to it than to the
    target's; a neighbour whose projection overlaps the target's (behind or in front of it along the line of
    sight) cannot be told apart in the image and is left out."""
    center = np.asarray(det.center_px, float)
    expected = np.asarray(target.center_px, float)
    to_target = float(np.hypot(*(center - expected)))
    for other in neighbours:
        uv = np.asarray(other.center_px, float)
        if float(np.hypot(*(uv - expected))) < other.radius_px + target.radius_px:
            continue
        d = float(np.hypot(*(center - uv)))
        if d <= other.radius_px and d < to_target:
            return True
    return False


@dataclass
class Servo:
    config: ServoConfig = field(default_factory=ServoConfig)
    focal_px: float = 134.0
    """Horizontal focal length of the tip camera in pixels (for the distance estimate)."""
    diameter_m: float | None = None
    """The tracked berry's diameter as the base camera measured it (used per ``measured_diameter_range_m``)."""
    phase: ServoPhase = field(init=False, default=ServoPhase.CENTER)
    travel_m: float = field(init=False, default=0.0)
    lost_s: float = field(init=False, default=0.0)
    last_fraction: float = field(init=False, default=0.0)
    last_target: Detection | None = field(init=False, default=None)
    last_raw: Detection | None = field(init=False, default=None)  # last_target as detected, before refinement
    _pid: PID = field(init=False)

    def __post_init__(self) -> None:
        self._pid = PID(self.config.gains)

    @property
    def size_scale(self) -> float:
        """The berry's diameter over the typical one (1 unless a measured diameter is used)."""
        c = self.config
        if c.measured_diameter_range_m is None or self.diameter_m is None:
            return 1.0
        lo, hi = c.measured_diameter_range_m
        return float(np.clip(self.diameter_m, lo, hi)) / c.typical_berry_diameter_m

    def lock(self, target: Detection) -> None:
        """Start tracking ``target`` (the detection the pipeline identified as the selected berry)."""
        self.last_target = self.last_raw = target

    def reset(self) -> None:
        self._pid.reset()
        self.phase, self.travel_m, self.lost_s, self.last_fraction = ServoPhase.CENTER, 0.0, 0.0, 0.0
        self.last_target = self.last_raw = None

    @property
    def finished(self) -> bool:
        return self.phase in (ServoPhase.REACHED, ServoPhase.LOST)

    def distance_to_go_m(self, box_fraction: float, width_px: int) -> float:
        """Distance from the tracked berry to where the loop stops, from its apparent size."""
        c = self.config
        if box_fraction <= 0:
            return 0.0
        d = c.typical_berry_diameter_m * self.size_scale
        z = self.focal_px * d / (box_fraction * width_px)
        z_stop = self.focal_px * c.typical_berry_diameter_m / (c.stop_box_fraction * width_px)
        return max(z - z_stop, 0.0)

    def step(
        self,
        detections: list[Detection],
        width_px: int,
        height_px: int,
        dt_s: float,
        refine: Callable[[Detection], Detection] | None = None,
        expected: Expectation | None = None,
    ) -> ServoCommand:
        """One tick. ``refine`` (optional) corrects the tracked box's extent (perception/refine.py); ``expected``
        (optional) is where the berry should be, used to find it again after it was lost."""
        c = self.config
        zero = np.zeros(6)
        if self.finished:
            return ServoCommand(zero, self.phase, None, None, self.last_fraction)
        ripe = [d for d in detections if d.score >= c.min_score and d.label in c.track_labels]
        candidates = ripe
        if self.last_target is not None and self.last_raw is not None:  # set together (lock, step, reset)
            (u0, v0), size = self.last_target.center_px, max(self.last_target.size_px)
            gate = c.track_gate * max(size, 0.05 * width_px)
            least = c.track_min_size * max(self.last_raw.size_px)
            candidates = [
                d
                for d in ripe
                if np.hypot(d.center_px[0] - u0, d.center_px[1] - v0) <= gate and max(d.size_px) >= least
            ]
            candidates += continuations(detections, self.last_raw, c)
        target = nearest_to_center(candidates, width_px, height_px)
        if target is None and self.lost_s > 0 and expected is not None:
            target = reacquire(ripe, expected)
        if target is None:
            self.lost_s += dt_s
            if self.lost_s > c.creep_timeout_s or self.travel_m > c.max_travel_m:
                near = c.near_box_fraction * self.size_scale
                self.phase = ServoPhase.REACHED if self.last_fraction >= near else ServoPhase.LOST
                return ServoCommand(zero, self.phase, None, None, self.last_fraction)
            self.phase = ServoPhase.CREEP
            self._pid.reset()
            self.travel_m += c.creep_speed_m_s * dt_s
            return ServoCommand(np.array([0, 0, c.creep_speed_m_s, 0, 0, 0.0]), self.phase, None, None, 0.0)
        self.last_raw = target
        if refine is not None:
            target = refine(target)
        self.last_target = target
        self.lost_s = 0.0
        fraction = max(target.size_px) / width_px
        self.last_fraction = fraction
        error = image_error(target.center_px, width_px, height_px)
        if fraction >= c.stop_box_fraction * self.size_scale:
            self.phase = ServoPhase.REACHED
            return ServoCommand(zero, self.phase, target, error, fraction)
        lateral = self._pid.update(error, dt_s)
        off_center = float(np.max(np.abs(error))) > c.center_region
        centred = float(np.max(np.abs(error))) < c.advance_region
        if self.phase in (ServoPhase.CENTER, ServoPhase.CREEP):
            # Stay (or go back) to centring until inside the dead band, then advance (paper: centre, then go).
            self.phase = ServoPhase.ADVANCE if centred else ServoPhase.CENTER
        elif off_center:
            self.phase = ServoPhase.CENTER
        forward = 0.0
        if self.phase == ServoPhase.ADVANCE:
            go = self.distance_to_go_m(fraction, width_px)
            forward = float(np.clip(c.advance_gain_per_s * go, c.advance_speed_min_m_s, c.advance_speed_max_m_s))
            if self.travel_m > c.max_travel_m:
                self.phase = ServoPhase.LOST
                return ServoCommand(zero, self.phase, target, error, fraction)
        self.travel_m += forward * dt_s
        twist = np.array([lateral[0], lateral[1], forward, 0.0, 0.0, 0.0])
        return ServoCommand(twist, self.phase, target, error, fraction)

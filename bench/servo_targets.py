"""How large the target berry is in the tip camera's image while the servo tracks it, and how well the tracked box
fits the berry, in harvest trials.

Run: ``.venv/bin/python bench/servo_targets.py [--scenario base] [--trials 40] [--seeds 1 2] [--weights W]
[--picture FILE]``. Runs the harvest experiment's trials (as ``detect2grasp harvest`` does) and reads the servo's
frames from the pipeline's events: for every trial that servoed, the tracked box at the first servo frame (the berry
as the tip camera first locks on it, from the approach pose) and the smallest tracked box over the servo. A box's
size is the side of a square of its area (``perception.metrics.box_size_px``, as the evaluation's size bins measure
it), in the tip image's own pixels. Prints the distribution per seed and pooled, with the counts under 8, 16 and 24
px: the sizes the tip camera's detector has to find in use, against the few-pixel fruit its held-out renders also
label.

The fit: at each servo frame the simulator's segmentation of that same frame gives the true visible box of the
berry under the tracked box's centre. The bench prints the median IoU of the tracked box (the detector's box after
the servo's colour-disc refinement, ``perception/refine.py``) with it and of the detector's own box (the ripe
detection that overlaps the tracked box most), the share of frames under IoU 0.5, the median of tracked width over
true width, how many trials tracked a box under 0.8 of the true width at their median, and how many frames the box
sat on a berry other than the trial's target or on no berry at all. The truth is read only here, never by the
pipeline. ``--picture FILE`` draws, for the trials where the refinement lost most, the frame where the tracked box
fits worst while the detector's own box fits (IoU 0.5 or more): true box green, the detector's magenta, the tracked
box yellow.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from dataclasses import dataclass, field
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p).resolve() != Path(__file__).resolve().parent]

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from perception.detection import Detector  # noqa: E402
from perception.learned import DEFAULT_WEIGHTS, LearnedDetector  # noqa: E402
from perception.metrics import box_size_px, iou_matrix  # noqa: E402
from robot.events import Event  # noqa: E402
from robot.servo import ServoConfig  # noqa: E402
from sim.backend import SimTipCamera  # noqa: E402
from sim.config import get_scene  # noqa: E402
from sim.harvest import Harvester, TrialRecord, get_scenario, placements_for  # noqa: E402
from sim.truth import visible_box  # noqa: E402

FLOORS_PX = (8, 16, 24)
NARROW = 0.8  # a trial whose tracked box is under this share of the true width at its median


@dataclass
class ServoFrame:
    side_px: float
    berry: str | None = None  # the true berry under the tracked box's centre; None on no berry
    iou: float | None = None  # tracked box against that berry's true visible box
    raw_iou: float | None = None  # the detector's own box against it
    width: float | None = None  # tracked width over true width


@dataclass
class Worst:
    """A trial's frame where the detector's own box fits and the tracked box falls furthest short of it."""

    loss: float  # the detector's box's IoU minus the tracked box's
    image: np.ndarray
    truth: np.ndarray
    own: np.ndarray
    tracked: np.ndarray
    caption: str


@dataclass
class Trial:
    target: str
    ran: bool
    frames: list[ServoFrame] = field(default_factory=list)
    worst: Worst | None = None


class ServoTap:
    """Hears the pipeline's events; at each servo frame measures the tracked box against the simulator's
    segmentation of the same frame. A trial's frames end at its record (``on_record``)."""

    def __init__(self, harvester: Harvester, tip_detector: Detector) -> None:
        self.harvester = harvester
        self.tip_detector = tip_detector
        self.min_score = ServoConfig().min_score
        self.trials: list[Trial] = []
        self._frames: list[ServoFrame] = []
        self._worst: Worst | None = None
        self._ran = False

    def __call__(self, event: Event) -> None:
        if event.kind == "outcome":
            self._ran = True
        if event.kind != "servo" or event.data.get("target") is None:
            return
        box = np.asarray(event.data["target"][:4], float)
        frame = ServoFrame(float(box_size_px(box)[0]))
        self._frames.append(frame)
        assert self.harvester.current_row is not None
        backend, world = self.harvester.current_row
        tip = backend.tip_camera
        assert isinstance(tip, SimTipCamera)
        # The frame the servo just used: the simulated clock has not moved since it was published.
        tip_frame, render = tip.latest_with_render()
        h, w = render.body.shape
        u, v = int(np.clip((box[0] + box[2]) / 2, 0, w - 1)), int(np.clip((box[1] + box[3]) / 2, 0, h - 1))
        body = int(render.body[v, u])
        frame.berry = world.truth.berry_bodies.get(body)
        if frame.berry is None:
            return
        truth = np.array([visible_box(render.body, body)], float)  # the body is under the box's centre: it shows
        frame.iou = float(iou_matrix(truth, box)[0, 0])
        frame.width = float((box[2] - box[0]) / (truth[0, 2] - truth[0, 0]))
        raw = [d for d in self.tip_detector.detect(tip_frame.image) if d.label == "ripe" and d.score >= self.min_score]
        if raw:
            boxes = np.array([[d.x1_px, d.y1_px, d.x2_px, d.y2_px] for d in raw])
            own = boxes[int(np.argmax(iou_matrix(box, boxes)[0]))]
            frame.raw_iou = float(iou_matrix(truth, own)[0, 0])
            loss = frame.raw_iou - frame.iou
            if frame.raw_iou >= 0.5 and (self._worst is None or loss > self._worst.loss):
                caption = f"IoU {frame.iou:.2f} / {frame.raw_iou:.2f}"
                self._worst = Worst(loss, tip_frame.image.copy(), truth[0], own, box, caption)

    def on_record(self, record: TrialRecord) -> None:
        self.trials.append(Trial(record.berry_id, self._ran, self._frames, self._worst))
        self._frames, self._worst, self._ran = [], None, False


def describe(name: str, values: list[float]) -> str:
    if not values:
        return f"{name:28s} no trial servoed"
    v = sorted(values)
    under = "  ".join(f"<{f}: {sum(x < f for x in v):2d}" for f in FLOORS_PX)
    return (
        f"{name:28s} n {len(v):3d}  min {v[0]:5.1f}  p10 {v[len(v) // 10]:5.1f}  median {statistics.median(v):5.1f}"
        f"  max {v[-1]:5.1f}  {under}"
    )


def describe_fit(trials: list[Trial]) -> list[str]:
    frames = [f for t in trials for f in t.frames]
    fitted = [(f.iou, f.width) for f in frames if f.iou is not None and f.width is not None]
    if not fitted:
        return ["  fit: no servo frame on a berry"]
    ious, widths = [i for i, _ in fitted], [w for _, w in fitted]
    raw = [f.raw_iou if f.raw_iou is not None else 0.0 for f in frames if f.iou is not None]
    per_trial = [[f.width for f in t.frames if f.width is not None] for t in trials]
    narrow = sum(statistics.median(w) < NARROW for w in per_trial if w)
    other = sum(f.berry is not None and f.berry != t.target for t in trials for f in t.frames)
    return [
        f"  fit over {len(frames)} servo frames: tracked box IoU median {statistics.median(ious):.2f}"
        f" ({sum(i < 0.5 for i in ious) / len(ious):.1%} under 0.5), the detector's own box"
        f" {statistics.median(raw):.2f} ({sum(r < 0.5 for r in raw) / len(raw):.1%} under 0.5)",
        f"  tracked width over true width median {statistics.median(widths):.2f};"
        f" {narrow} trials under {NARROW} at their median; frames on another berry {other}, on no berry"
        f" {len(frames) - len(fitted)}",
    ]


TILE_PX, COLUMNS, TILES = 200, 4, 8


def write_picture(path: Path, trials: list[tuple[str, Trial]]) -> None:
    """Crops (2.4 times the true box) of the trials' worst frames, the largest losses first."""
    worst = sorted(((name, t.worst) for name, t in trials if t.worst is not None), key=lambda x: -x[1].loss)
    tiles = []
    for name, w in worst[:TILES]:
        (x1, y1, x2, y2), half = w.truth, 1.2 * max(w.truth[2] - w.truth[0], w.truth[3] - w.truth[1], 20.0)
        x0, y0, scale = (x1 + x2) / 2 - half, (y1 + y2) / 2 - half, TILE_PX / (2 * half)
        m = np.array([[scale, 0, -x0 * scale], [0, scale, -y0 * scale]], np.float32)
        tile = cv2.warpAffine(w.image, m, (TILE_PX, TILE_PX), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))
        for b, color, width in ((w.truth, (0, 255, 0), 2), (w.own, (255, 0, 255), 1), (w.tracked, (255, 255, 0), 1)):
            p1 = (int((b[0] - x0) * scale), int((b[1] - y0) * scale))
            p2 = (int((b[2] - x0) * scale), int((b[3] - y0) * scale))
            cv2.rectangle(tile, p1, p2, color, width)
        text = f"{name}: {w.caption}"
        cv2.putText(tile, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    if not tiles:
        print(f"no frame to draw in {path}")
        return
    rows = -(-len(tiles) // COLUMNS)
    sheet = np.zeros((rows * TILE_PX, COLUMNS * TILE_PX, 3), np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, COLUMNS)
        sheet[r * TILE_PX : (r + 1) * TILE_PX, c * TILE_PX : (c + 1) * TILE_PX] = tile
    cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
    print(f"wrote {path} ({len(tiles)} trials; caption: tracked box IoU / the detector's own)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="base")
    parser.add_argument("--trials", type=int, default=40)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS, help="BerryNet weights (default: shipped)")
    parser.add_argument("--picture", type=Path, default=None, help="draw the worst-fitted tracked boxes here (.jpg)")
    args = parser.parse_args()
    from tqdm import tqdm

    scenario = get_scenario(args.scenario)
    tip = get_scene(scenario.scene).tip_camera
    detector, tip_detector = LearnedDetector(args.weights), LearnedDetector.for_tip_camera(args.weights)
    harvester = Harvester(scenario, detector, tip_detector)
    first_all: list[float] = []
    smallest_all: list[float] = []
    trials_all: list[Trial] = []
    named: list[tuple[str, Trial]] = []
    lines = []
    for seed in args.seeds:
        tap = ServoTap(harvester, tip_detector)  # the servo's own detector: its boxes before refinement
        harvester.on_event = tap
        records: list[TrialRecord] = []
        for row, placement in enumerate(tqdm(placements_for(args.trials, seed), desc=f"seed {seed}", unit="trial")):
            for record in harvester.run_row(seed, row, [placement]):  # as ``run_experiment`` runs them
                records.append(record)
                tap.on_record(record)
        servoed = [t.frames for t in tap.trials if t.frames]
        first, smallest = [t[0].side_px for t in servoed], [min(f.side_px for f in t) for t in servoed]
        first_all += first
        smallest_all += smallest
        trials_all += tap.trials
        named += [(f"s{seed} t{i}", t) for i, t in enumerate(tap.trials)]
        rate = sum(r.success for r in records) / len(records) * 100
        ran = sum(t.ran for t in tap.trials)
        lines.append(
            f"seed {seed}: {rate:.1f}% reached; {len(servoed)} of the {ran} trials the pipeline ran servoed"
            f" ({len(records) - ran} never ran: the scan missed the target)"
        )
        lines.append(describe("  at the first servo frame", first))
        lines.append(describe("  smallest over the servo", smallest))
        lines += describe_fit(tap.trials)
    print(f"{args.scenario}, tip image {tip.width_px}x{tip.height_px}; box side in px (square of its area)")
    print("\n".join(lines))
    if len(args.seeds) > 1:
        print("pooled:")
        print(describe("  at the first servo frame", first_all))
        print(describe("  smallest over the servo", smallest_all))
        print("\n".join(describe_fit(trials_all)))
    if args.picture is not None:
        write_picture(args.picture, named)


if __name__ == "__main__":
    main()

"""How large the target berry is in the tip camera's image while the servo tracks it, in harvest trials.

Run: ``.venv/bin/python bench/servo_targets.py [--scenario base] [--trials 40] [--seeds 1 2] [--weights W]``. Runs
the harvest experiment (``detect2grasp harvest``) and reads the servo's frames from the pipeline's events: for every
trial that servoed, the tracked box at the first servo frame (the berry as the tip camera first locks on it, from
the approach pose) and the smallest tracked box over the servo. These are the boxes the detector and the servo's
refinement made, not the berries' true extents. A box's size is the side of a square of its area
(``perception.metrics.box_size_px``, as the evaluation's size bins measure it), in the tip image's own pixels.
Prints the distribution per seed and pooled, with the counts under 8, 16 and 24 px: the sizes the tip camera's
detector has to find in use, against the few-pixel fruit its held-out renders also label.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p).resolve() != Path(__file__).resolve().parent]

from perception.learned import LearnedDetector  # noqa: E402
from perception.metrics import box_size_px  # noqa: E402
from robot.events import Event  # noqa: E402
from sim.config import get_scene  # noqa: E402
from sim.harvest import get_scenario, run_experiment  # noqa: E402

FLOORS_PX = (8, 16, 24)


class ServoTap:
    """Collects, per trial, the tracked box's side at each servo frame; a trial ends at its ``outcome`` event."""

    def __init__(self) -> None:
        self.trials: list[list[float]] = []
        self._current: list[float] = []

    def __call__(self, event: Event) -> None:
        if event.kind == "servo" and event.data.get("target") is not None:
            self._current.append(float(box_size_px(event.data["target"][:4])[0]))
        elif event.kind == "outcome":
            self.trials.append(self._current)
            self._current = []


def describe(name: str, values: list[float]) -> str:
    if not values:
        return f"{name:28s} no trial servoed"
    v = sorted(values)
    under = "  ".join(f"<{f}: {sum(x < f for x in v):2d}" for f in FLOORS_PX)
    return (
        f"{name:28s} n {len(v):3d}  min {v[0]:5.1f}  p10 {v[len(v) // 10]:5.1f}  median {statistics.median(v):5.1f}"
        f"  max {v[-1]:5.1f}  {under}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="base")
    parser.add_argument("--trials", type=int, default=40)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--weights", type=Path, default=None, help="BerryNet weights (default: the shipped ones)")
    args = parser.parse_args()
    scenario = get_scenario(args.scenario)
    tip = get_scene(scenario.scene).tip_camera
    detector = tip_detector = None
    if args.weights is not None:
        detector, tip_detector = LearnedDetector(args.weights), LearnedDetector.for_tip_camera(args.weights)
    first_all: list[float] = []
    smallest_all: list[float] = []
    lines = []
    for seed in args.seeds:
        tap = ServoTap()
        result = run_experiment(args.scenario, args.trials, seed, None, detector, tip_detector, on_event=tap)
        servoed = [t for t in tap.trials if t]
        first, smallest = [t[0] for t in servoed], [min(t) for t in servoed]
        first_all += first
        smallest_all += smallest
        rate = result["summary"]["success_rate"] * 100
        never = args.trials - len(tap.trials)  # the scan missed the target: the pipeline never ran
        lines.append(
            f"seed {seed}: {rate:.1f}% reached; {len(servoed)} of the {len(tap.trials)} trials the pipeline ran"
            f" servoed ({never} never ran)"
        )
        lines.append(describe("  at the first servo frame", first))
        lines.append(describe("  smallest over the servo", smallest))
    print(f"{args.scenario}, tip image {tip.width_px}x{tip.height_px}; box side in px (square of its area)")
    print("\n".join(lines))
    if len(args.seeds) > 1:
        print("pooled:")
        print(describe("  at the first servo frame", first_all))
        print(describe("  smallest over the servo", smallest_all))


if __name__ == "__main__":
    main()

"""Measure the base camera's calibration in simulation: how well, how fast, and what the arm touched.

Run: ``.venv/bin/python bench/calibration.py [--seeds 1-3] [--modes open,row] [--weights W]``. For each seed's
world (the ``base`` scene, its pan-tilt and mount errors on) the ball is put between the fingers and the full
calibration runs (``robot.base_calibration``, default poses) facing open space (``open``: the plants taken away, as
``calibrate base-camera`` does) and in front of the row (``row``: ``--keep-plants``). Per run: whether it fitted,
the poses the ball was seen at, refused for the plants and out of reach, the camera's pose error before and after
(``sim.calibration.pose_error``: points 40 cm ahead, over the scan's views, from the simulator's truth), the plant
parts the robot touched (deeper than 2 mm, and at all; the simulator's contact log) and the wall time. Then the
medians per mode. The simulation runs as fast as it can; the console's realtime runs add the robot's own time.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import Counter
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p).resolve() != Path(__file__).resolve().parent]

from perception.detection import Detector  # noqa: E402
from perception.learned import DEFAULT_WEIGHTS, LearnedDetector  # noqa: E402
from robot.errors import CalibrationFailed  # noqa: E402
from sim.backend import GroundTruth, make_sim_backend  # noqa: E402
from sim.calibration import calibrate_with_ball, pose_error  # noqa: E402

DEEP_M = 0.002
"""A contact deeper than this is counted as the arm pushing into the part, not brushing it."""


def seeds(text: str) -> list[int]:
    """ "1-3,7" -> [1, 2, 3, 7]."""
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out.extend(range(int(a), int(b or a) + 1))
    return out


def run_one(seed: int, mode: str, detector: Detector) -> dict:
    backend, world = make_sim_backend("base", seed)
    truth = GroundTruth(world)
    try:
        t0, w0 = world.time_s, time.perf_counter()
        outcomes: Counter[str] = Counter()
        row: dict = {"seed": seed, "mode": mode}
        try:
            calibration, _ = calibrate_with_ball(
                backend, truth, detector, on_pose=lambda r: outcomes.update([r.outcome]), open_space=mode == "open"
            )
            before, after = pose_error(backend, truth.T_base_camera_true, calibration)
            row.update(fitted=True, before_mm=before * 1000, after_mm=after * 1000)
        except CalibrationFailed:
            row.update(fitted=False, before_mm=None, after_mm=None)
        row["wall_s"] = time.perf_counter() - w0
        touched = [c for c in world.contacts if c.time_s >= t0 and c.kind not in ("ground", "other")]
        row["deep"] = sorted({f"{c.kind} {c.object_id}" for c in touched if c.penetration_m > DEEP_M})
        row["grazed"] = len({c.object_id for c in touched}) - len(row["deep"])
        row.update(seen=outcomes["seen"], plants=outcomes["plants"], unreachable=outcomes["unreachable"])
        row["not_seen"] = outcomes["not seen"]
        return row
    finally:
        world.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=seeds, default=seeds("1-3"), help="worlds, e.g. 1-8 or 1,4,7")
    parser.add_argument("--modes", default="open,row", help="open (plants taken away), row (in front of it)")
    parser.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    args = parser.parse_args()
    modes = [m.strip() for m in args.modes.split(",")]
    if not set(modes) <= {"open", "row"}:
        parser.error(f"--modes takes open and row, got {args.modes!r}")
    detector = LearnedDetector(args.weights)
    header = f"{'seed':>4s} {'mode':5s} {'fit':4s} {'seen':>4s} {'plants':>6s} {'reach':>5s} {'other':>5s} "
    header += f"{'before mm':>9s} {'after mm':>8s} {'wall s':>6s}  touched (> 2 mm; grazed)"
    print(header)
    print("-" * len(header))
    rows = []
    for seed in args.seeds:
        for mode in modes:  # each seed's modes side by side: a busy host slows them alike
            r = run_one(seed, mode, detector)
            rows.append(r)
            fmt = lambda v: "-" if v is None else f"{v:.1f}"  # noqa: E731
            print(
                f"{seed:4d} {mode:5s} {'yes' if r['fitted'] else 'NO':4s} {r['seen']:4d} {r['plants']:6d} "
                f"{r['unreachable']:5d} {r['not_seen']:5d} {fmt(r['before_mm']):>9s} {fmt(r['after_mm']):>8s} "
                f"{r['wall_s']:6.1f}  {', '.join(r['deep']) or 'nothing'}; {r['grazed']}",
                flush=True,
            )
    print()
    for mode in modes:
        mine = [r for r in rows if r["mode"] == mode]
        fitted = [r for r in mine if r["fitted"]]
        after = statistics.median(r["after_mm"] for r in fitted) if fitted else float("nan")
        deep = sum(len(r["deep"]) for r in mine)
        print(
            f"{mode}: fitted {len(fitted)} of {len(mine)}; median {statistics.median(r['seen'] for r in mine):g} poses "
            f"seen, pose error after {after:.2f} mm at 40 cm, {statistics.median(r['wall_s'] for r in mine):.1f} s; "
            f"plant parts pushed into (> 2 mm) {deep}, grazed {sum(r['grazed'] for r in mine)}"
        )


if __name__ == "__main__":
    main()

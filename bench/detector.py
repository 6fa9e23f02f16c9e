"""Benchmark the detectors: per-frame latency at the tip camera's 320x240 and the base camera's 640x480.

Run: ``.venv/bin/python bench/detector.py [--repeats 5] [--frames 40]``. The learned detector (as shipped:
camera sizes run as frozen graphs, boxes scored by the calibration beside the weights), the same scored by the
heatmap's peaks ("peaks": what the calibration costs), the same weights run eagerly (the frozen graphs' baseline) and
the colour baseline run side by side on the same simulator frames, each repeat timing every detector of a row in
turn; medians over repeats of each statistic, and of each detector's ratio to the row's last one (the colour
baseline; for the servo's row the eager graph) within a repeat, which a busy host changes less. The tip
frame is also timed as the servo runs it: at its input size (``TIP_MAX_SIDE_PX``) on ``LOOP_THREADS`` threads.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p).resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402
import torch  # noqa: E402

from perception.color import ColorDetector  # noqa: E402
from perception.learned import DEFAULT_WEIGHTS, LOOP_THREADS, TIP_MAX_SIDE_PX, LearnedDetector  # noqa: E402
from perception.metrics import latency_ms  # noqa: E402


def frames() -> dict[str, np.ndarray]:
    """One base and one tip frame from the simulator (the images the detectors will really see)."""
    from sim.backend import make_sim_backend
    from sim.snapshot import park_tip_before_berry

    backend, world = make_sim_backend("base", seed=1)
    try:
        base = backend.base_camera.capture().color
        park_tip_before_berry(world)
        tip = backend.tip_camera.latest().image
    finally:
        world.close()
    return {"320x240 (tip)": tip, "640x480 (base)": base}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    learned, color = LearnedDetector(args.weights), ColorDetector()
    peaks = LearnedDetector(args.weights, calibrate=False)  # perception.scores' cost
    eager = LearnedDetector(args.weights, freeze=False)  # the baseline of the frozen graphs (FROZEN_SHAPES)
    servo = LearnedDetector.for_tip_camera(args.weights)  # its threads are set per row below
    servo_eager = LearnedDetector(args.weights, max_side_px=TIP_MAX_SIDE_PX, freeze=False, calibrate=False)
    images = frames()
    servo_row = f"320x240 at {TIP_MAX_SIDE_PX}"  # what the servo runs (perception.learned)
    named = [("berrynet", learned), ("peaks", peaks), ("eager", eager), ("color", color)]
    rows = [
        ("320x240 (tip)", named),
        (servo_row, [("berrynet", servo), ("eager", servo_eager)]),
        ("640x480 (base)", named),
    ]
    print(f"{'resolution':16s} {'detector':10s} {'median ms':>10s} {'p95 ms':>8s} {'x last':>7s} {'boxes':>6s}")
    print("-" * 62)
    for res, detectors in rows:
        image = images["320x240 (tip)" if res.startswith("320") else "640x480 (base)"]
        torch.set_num_threads(LOOP_THREADS if res == servo_row else args.threads)
        runs: dict[str, list[tuple[float, float]]] = {label: [] for label, _ in detectors}
        for _ in range(args.repeats):  # each repeat times every detector of the row in turn: noise hits them alike
            for label, det in detectors:
                runs[label].append(latency_ms(lambda d=det, im=image: d.detect(im), repeats=args.frames))
        baseline = runs[detectors[-1][0]]
        for label, det in detectors:
            med = statistics.median(r[0] for r in runs[label])
            p95 = statistics.median(r[1] for r in runs[label])
            ratio = statistics.median(r[0] / b[0] for r, b in zip(runs[label], baseline, strict=True))
            print(f"{res:16s} {label:10s} {med:10.2f} {p95:8.2f} {ratio:7.2f} {len(det.detect(image)):6d}")
    threads = f"torch threads {args.threads}, {LOOP_THREADS} for the servo's row"
    print(f"({args.repeats} repeats of {args.frames} frames, {threads}; the repeats of a row interleaved;")
    print(" 'x last': the median over repeats of each median's ratio to the row's last detector's in the same repeat)")


if __name__ == "__main__":
    main()

"""Benchmark the simulator: camera frame rates and the real-time factor while the arm moves.

Run: ``.venv/bin/python bench/sim.py [--repeats 5] [--seed 1]``. Prints a table of medians over repeats, for the
cameras with glossy berries (every scene's default) beside the renderer's flat ones, the two in turn in each repeat.
The real-time factor is simulated seconds per wall second (above 1: faster than real time).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and its name would shadow the sim package.
sys.path[:] = [p for p in sys.path if Path(p).resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402

from perception.metrics import latency_ms  # noqa: E402
from sim.backend import SimBaseCamera, SimTipCamera, make_sim_backend  # noqa: E402
from sim.config import get_scene  # noqa: E402
from sim.world import HOME_Q  # noqa: E402


def measure(surfaces: bool, seed: int, frames: int) -> dict[str, float]:
    """One repeat of every measure, in a fresh world whose berries are glossy or flat (``berry_surfaces``)."""
    backend, world = make_sim_backend(replace(get_scene("base"), berry_surfaces=surfaces), seed=seed)
    base = backend.base_camera
    tip = backend.tip_camera
    assert isinstance(base, SimBaseCamera) and isinstance(tip, SimTipCamera)
    goal_a = HOME_Q
    goal_b = HOME_Q + np.array([-0.5, 0.3, 0.4, 0.2, -0.3, 0.5])

    def tip_frame() -> None:
        world.step(8)  # one 30 Hz frame period of physics, so a new frame is due
        tip.latest()

    def moving(seconds: float, with_tip: bool) -> float:
        backend.arm.move_to_joints(goal_b if np.allclose(world.arm.joints.q, goal_a) else goal_a)
        t0, w0 = world.time_s, time.perf_counter()
        while world.time_s - t0 < seconds:
            if with_tip:
                backend.clock.sleep(1.0 / tip.rate_hz)
                tip.latest()
            else:
                world.step()
        return (world.time_s - t0) / (time.perf_counter() - w0)

    out = {"base": latency_ms(base.capture, frames, warmup=1)[0]}
    physics_ms = latency_ms(lambda: world.step(8), frames, warmup=1)[0]
    out["tip"] = latency_ms(tip_frame, frames, warmup=1)[0] - physics_ms
    out["rtf_physics"] = moving(2.0, with_tip=False)
    out["rtf_tip"] = moving(2.0, with_tip=True)
    world.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()

    runs: dict[bool, list[dict[str, float]]] = {True: [], False: []}
    for _ in range(args.repeats):  # glossy and flat berries in turn, so both see the same machine
        for surfaces in (True, False):
            runs[surfaces].append(measure(surfaces, args.seed, args.frames))

    def median(surfaces: bool, key: str) -> float:
        return statistics.median(r[key] for r in runs[surfaces])

    print(f"{'measure':52s} {'glossy':>9s} {'flat':>9s}  unit")
    print("-" * 80)
    for key, name in (("base", "base camera RGB-D 640x480 (render + noise)"), ("tip", "tip camera RGB 320x240")):
        print(f"{name:52s} {median(True, key):9.1f} {median(False, key):9.1f}  ms/frame")
        print(f"{'  = frames per second':52s} {1000 / median(True, key):9.1f} {1000 / median(False, key):9.1f}  fps")
    for key, name in (("rtf_physics", "physics only"), ("rtf_tip", "tip camera at 30 Hz")):
        label = f"real-time factor, arm moving, {name}"
        print(f"{label:52s} {median(True, key):9.2f} {median(False, key):9.2f}  sim s / wall s")
    print(f"(medians of {args.repeats} repeats of {args.frames} frames; physics at 240 Hz; glossy: the cameras' berry")
    print(" surfaces, SceneConfig.berry_surfaces, as in every scene; flat: the renderer's facets, as before)")


if __name__ == "__main__":
    main()

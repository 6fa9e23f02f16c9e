"""Benchmark the planner's array solvers against their one-at-a-time baselines, side by side.

Run: ``.venv/bin/python bench/planning.py [--repeats 5] [--targets 28] [--samples 40]``. Inverse kinematics for
a batch of tip poses (reachable and not, as a planner's candidates are) with ``ArmKinematics.ik`` one by one and
with ``ik_many``; collision distances along a joint-space path with ``CollisionModel.check`` per sample and with
``distances_many``. Medians over repeats; the answers are compared too.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p).resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402

from robot.collision import CollisionModel  # noqa: E402
from robot.kinematics import ArmKinematics, IKOptions  # noqa: E402
from robot.planning import PlanningConfig  # noqa: E402


def seconds(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--targets", type=int, default=28, help="tip poses per batch (a planner's candidates)")
    parser.add_argument("--samples", type=int, default=40, help="configurations along the path")
    args = parser.parse_args()
    kin, collisions = ArmKinematics.default(), CollisionModel.from_urdf()
    rng = np.random.default_rng(0)
    seed = np.array([np.pi / 2, -0.7, 0.6, 0.0, 1.3, 0.0])
    opts = PlanningConfig().ik
    quick = replace(opts, diagnose=False)
    rows = []
    agree = []

    def one_by_one(targets: np.ndarray, o: IKOptions) -> list:
        return [kin.ik(T, seed, o) for T in targets]

    # Poses from joints within the limits (mostly reachable) or beyond them (mostly not), as candidates are.
    for scale in (0.7, 1.6):
        targets = np.array([kin.fk(q) for q in rng.uniform(kin.lower, kin.upper, (args.targets, 6)) * scale])
        one, many = one_by_one(targets, opts), kin.ik_many(targets, seed, opts)
        agree.append(
            sum(a.reason == b.reason and np.allclose(a.q, b.q, atol=1e-6) for a, b in zip(one, many, strict=True))
        )
        reachable = f"IK, {args.targets} poses ({sum(r.ok for r in one)} reachable)"
        for name, o in ((f"{reachable}, diagnosed", opts), (f"{reachable}, undiagnosed", quick)):
            t_one = seconds(lambda: one_by_one(targets, o), args.repeats)  # noqa: B023 (called at once)
            t_many = seconds(lambda: kin.ik_many(targets, seed, o), args.repeats)  # noqa: B023
            rows.append((name, t_one, t_many))

    q0, q1 = seed, np.array([0.4, 0.9, 1.6, -1.2, 1.0, 0.8])
    path = q0 + np.linspace(0.0, 1.0, args.samples)[:, None] * (q1 - q0)
    singles = [collisions.check(q) for q in path]
    distances, pairs = collisions.distances_many(path)
    gap = float(np.max(np.abs(distances - [r.min_distance_m for r in singles])))
    pairs_same = sum(p == r.pair for p, r in zip(pairs, singles, strict=True))
    t_check = seconds(lambda: [collisions.check(q) for q in path], args.repeats)
    t_check_many = seconds(lambda: collisions.distances_many(path), args.repeats)

    print(f"{'work':44s} {'one by one':>11s} {'as arrays':>10s} {'ratio':>6s}")
    print("-" * 74)
    rows.append((f"collision distances, {args.samples} path samples", t_check, t_check_many))
    for name, a, b in rows:
        print(f"{name:44s} {a * 1000:9.1f}ms {b * 1000:8.1f}ms {a / b:6.1f}")
    same = " and ".join(str(n) for n in agree)
    print(f"(medians of {args.repeats}; IK answers the same in {same} of {args.targets};", end=" ")
    print(f"path pairs the same in {pairs_same} of {args.samples}, distances within {gap * 1e6:.1f} um)")


if __name__ == "__main__":
    main()

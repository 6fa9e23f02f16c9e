"""How well the servo's boxes fit close berries in the tip camera: the detector at the servo's input size, then the
colour-disc refinement, against each berry's true visible box, for glossy and flat-lit berries side by side.

Run: ``.venv/bin/python bench/tip_boxes.py [--seeds 1 2 3] [--berries 10] [--weights W] [--scene base]``. For each
of the first ripe berries of each world of the scene, the arm puts the tip camera 4, 6, 9 and 13 cm in front of it
(looking along +y, as the servo approaches), in the same pose for a world with glossy berries and one with the
renderer's flat ones. The servo's box is the ripe detection (score >= 0.3) that overlaps the true box most, refined
as the servo refines it. Prints, per distance, the median IoU, how many boxes miss the berry (IoU < 0.5, or no box),
and the median of box width over true width, for the raw and the refined boxes.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from dataclasses import replace
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p).resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402

from perception.learned import DEFAULT_WEIGHTS, LearnedDetector  # noqa: E402
from perception.metrics import iou_matrix  # noqa: E402
from perception.refine import refine_to_disc  # noqa: E402
from robot.kinematics import IKOptions  # noqa: E402
from robot.transforms import look_at  # noqa: E402
from sim.backend import SimTipCamera, make_sim_backend  # noqa: E402
from sim.config import get_scene  # noqa: E402

DISTANCES_M = (0.04, 0.06, 0.09, 0.13)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--berries", type=int, default=10, help="ripe berries per world")
    parser.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    parser.add_argument("--scene", default="base", help="the scene's light and plants (light_13x, light_20x, ...)")
    args = parser.parse_args()
    detector = LearnedDetector.for_tip_camera(args.weights)
    # (glossy, refined, distance) -> list of (IoU, width ratio); IoU 0 and no ratio where no box overlaps
    fits: dict[tuple[bool, bool, float], list[tuple[float, float | None]]] = {}
    for seed in args.seeds:
        sims = {
            gloss: make_sim_backend(replace(get_scene(args.scene), berry_surfaces=gloss), seed=seed)
            for gloss in (True, False)
        }
        world0 = sims[True][1]
        for berry in [b for b in world0.truth.layout.berries if b.ripe][: args.berries]:
            for d in DISTANCES_M:
                T = look_at(berry.center_m + np.array([0.0, -d, 0.005]), berry.center_m, np.array([0.0, 0.0, 1.0]))
                views = {}
                for gloss, (backend, world) in sims.items():
                    ik = world.kinematics.ik(
                        T, q_seed=world.arm.joints.q, opts=IKOptions(restarts=3, max_iterations=150)
                    )
                    if not ik.ok:
                        break
                    world.teleport(arm_q=ik.q)
                    world.time_s += 1.0  # a new frame is due
                    tip = backend.tip_camera
                    assert isinstance(tip, SimTipCamera)
                    frame, result = tip.latest_with_render()
                    body = next(k for k, v in world.truth.berry_bodies.items() if v == berry.id)
                    ys, xs = np.nonzero(result.body == body)
                    if len(xs) < 30:
                        break  # hidden behind a leaf from here
                    views[gloss] = (frame.image, np.array([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]], float))
                if len(views) < 2:
                    continue  # out of reach or hidden in one of the two: keep the pairs only
                for gloss, (image, truth) in views.items():
                    raw = [x for x in detector.detect(image) if x.label == "ripe" and x.score >= 0.3]
                    for refined in (False, True):
                        dets = [refine_to_disc(image, x) for x in raw] if refined else raw
                        fit: tuple[float, float | None] = (0.0, None)
                        if dets:
                            boxes = np.array([[x.x1_px, x.y1_px, x.x2_px, x.y2_px] for x in dets])
                            iou = iou_matrix(truth, boxes)[0]
                            j = int(np.argmax(iou))
                            width = (boxes[j, 2] - boxes[j, 0]) / (truth[0, 2] - truth[0, 0])
                            fit = (float(iou[j]), float(width) if iou[j] > 0 else None)
                        fits.setdefault((gloss, refined, d), []).append(fit)
        for _, world in sims.values():
            world.close()
    print(f"{'berries':8s} {'boxes':8s} {'distance':>8s} {'n':>4s} {'IoU':>6s} {'missed':>7s} {'width':>6s}")
    for gloss in (True, False):
        for refined in (False, True):
            for d in DISTANCES_M:
                rows = fits.get((gloss, refined, d), [])
                if not rows:
                    continue
                widths = [w for _, w in rows if w is not None]
                kind = f"{'glossy' if gloss else 'flat':8s} {'refined' if refined else 'raw':8s}"
                print(
                    f"{kind} {d * 100:6.0f} cm {len(rows):4d}"
                    f" {statistics.median(i for i, _ in rows):6.2f} {sum(i < 0.5 for i, _ in rows):7d}"
                    f" {statistics.median(widths) if widths else float('nan'):6.2f}"
                )


if __name__ == "__main__":
    main()

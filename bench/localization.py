"""Measure RGB-D localisation error in simulation: detected berries' centres against the truth.

Run: ``.venv/bin/python bench/localization.py [--worlds 8] [--boxes detector|truth] [--weights W] [--worst N]``.
Default depth noise, calibration error off (the issue's condition), base camera at several pan/tilt angles.
``--calibration-error`` keeps the simulated pan-tilt and mount errors of the harvest scenes; ``--calibrate`` then
first calibrates the base camera in each world with a ball between the fingers (``robot/base_calibration.py``). With
``--boxes detector`` the learned detector's boxes are matched to true boxes (IoU >= 0.5) first. ``--flat-berries``
renders the berries flat-lit, as the cameras did before 2026-12-18. ``--worst N`` lists the N largest errors, split
into the part along the camera ray (depth, radius) and across it (box centre).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p).resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402

from perception.detection import Detection  # noqa: E402
from perception.learned import LearnedDetector  # noqa: E402
from perception.localize import Localization, localize  # noqa: E402
from perception.metrics import iou_matrix  # noqa: E402
from robot.base_calibration import BaseCameraCalibration  # noqa: E402
from sim.backend import SimBaseCamera, make_sim_backend  # noqa: E402
from sim.calibration import calibrate_with_ball  # noqa: E402
from sim.config import CalibrationError, get_scene  # noqa: E402
from sim.truth import BerryView, berry_views  # noqa: E402

VIEWS = [(0.0, 0.0), (0.3, 0.15), (-0.3, 0.15), (0.0, 0.35)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=int, default=8)
    parser.add_argument("--boxes", choices=["detector", "truth"], default="detector")
    parser.add_argument("--min-visible", type=float, default=0.5)
    parser.add_argument("--weights", type=Path, default=None, help="BerryNet weights (default: the shipped ones)")
    parser.add_argument("--worst", type=int, default=0, help="list this many of the largest errors")
    parser.add_argument("--calibration-error", action="store_true", help="the base camera's calibration error on")
    parser.add_argument("--calibrate", action="store_true", help="calibrate the base camera in each world first")
    parser.add_argument(
        "--flat-berries",
        action="store_true",
        help="the renderer's flat-lit berries, without the cameras' glossy surfaces",
    )
    args = parser.parse_args()
    detector = None
    if args.boxes == "detector":
        from perception.learned import DEFAULT_WEIGHTS

        detector = LearnedDetector(args.weights or DEFAULT_WEIGHTS)
    base = get_scene("base")
    scene = replace(
        base,
        base_camera=replace(base.base_camera, calibration=CalibrationError(enabled=args.calibration_error)),
        berry_surfaces=not args.flat_berries,
    )
    errors, failures, missed = [], {}, 0
    cases: list[tuple[float, str]] = []
    for seed in range(100, 100 + args.worlds):
        backend, world = make_sim_backend(scene, seed)
        cam = backend.base_camera
        assert isinstance(cam, SimBaseCamera)
        calibration = BaseCameraCalibration()
        if args.calibrate:
            calibration, _ = calibrate_with_ball(backend, world, detector or LearnedDetector())
            rms = f"{calibration.rms_before_m * 1000:.1f} -> {calibration.rms_m * 1000:.1f} mm"
            print(f"world {seed}: calibrated on {calibration.n_used} views of the ball, residual RMS {rms}", flush=True)
        by_id = {b.id: b for b in world.truth.layout.berries}
        for pan, tilt in VIEWS:
            backend.pan_tilt.move_to(pan, tilt)
            backend.clock.sleep(1.0)
            frame, result = cam.capture_with_render()
            frame = replace(frame, T_base_camera=calibration.apply(frame.T_base_camera))
            views = [v for v in berry_views(world, result, world.T_base_camera_true(), frame.intrinsics)
                     if v.box_px is not None and v.visible_fraction >= args.min_visible]  # fmt: skip
            if detector is not None:
                dets = detector.detect(frame.color)
                boxes = np.array([[d.x1_px, d.y1_px, d.x2_px, d.y2_px] for d in dets]).reshape(-1, 4)
            for v in views:
                if detector is not None:
                    if len(boxes) == 0:
                        missed += 1
                        continue
                    ious = iou_matrix(np.array([v.box_px]), boxes)[0]
                    if ious.max() < 0.5:
                        missed += 1
                        continue
                    det = dets[int(np.argmax(ious))]
                else:
                    det = Detection(*v.box_px, 1.0, "ripe" if v.ripe else "unripe")
                loc = localize(det, frame.depth_m, frame.intrinsics, frame.T_base_camera)
                if not loc.ok:
                    failures[loc.failure.value] = failures.get(loc.failure.value, 0) + 1
                    continue
                berry = by_id[v.berry_id]
                errors.append(float(np.linalg.norm(loc.p_base_m - berry.center_m)))
                if args.worst:
                    cases.append((errors[-1], _case(seed, pan, tilt, v, det, loc, berry.radius_m)))
        world.close()
    e = np.array(errors) * 100
    print(f"boxes: {args.boxes}; berries >= {args.min_visible:.0%} visible; {args.worlds} worlds x {len(VIEWS)} views")
    print(f"localised {len(e)}, failed {sum(failures.values())} {failures}, not detected {missed}")
    if len(e):
        med, mean, p90 = np.median(e), e.mean(), np.percentile(e, 90)
        print(f"centre error: median {med:.2f} cm, mean {mean:.2f} cm, 90th percentile {p90:.2f} cm")
    if cases:
        print(f"the {min(args.worst, len(cases))} largest errors:")
        print("error cm  along/across ray cm  world  pan/tilt  berry  visible  box px  radius est/true mm")
        for _, line in sorted(cases, reverse=True)[: args.worst]:
            print(line)


def _case(seed: int, pan: float, tilt: float, v: BerryView, det: Detection, loc: Localization, radius_m: float) -> str:
    """One line: the error split along and across the camera's ray to the true centre, and what may explain it."""
    assert loc.p_camera_m is not None
    err = loc.p_camera_m - v.p_camera_m
    ray = v.p_camera_m / np.linalg.norm(v.p_camera_m)
    along = float(err @ ray)
    across = float(np.linalg.norm(err - along * ray))
    w, h = det.size_px
    return (
        f"{np.linalg.norm(err) * 100:8.2f}  {along * 100:+6.2f} / {across * 100:5.2f}       {seed:5d}  "
        f"{pan:+.2f}/{tilt:.2f}  {v.berry_id:>6s}  {v.visible_fraction:6.0%}  {w:3.0f}x{h:<3.0f}  "
        f"{loc.radius_m * 1000:4.1f} / {radius_m * 1000:4.1f}"
    )


if __name__ == "__main__":
    main()

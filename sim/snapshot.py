"""``detect2grasp sim snapshot``: both cameras' images of a scene and the ground truth behind them."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from perception.camera import depth_millimetres
from robot.transforms import look_at
from sim.backend import SimBaseCamera, SimTipCamera, make_sim_backend
from sim.truth import BerryView, berry_views
from sim.world import SimWorld

TIP_VIEW_DISTANCE_M = 0.10
"""How far in front of the chosen berry the snapshot parks the tip camera."""


@dataclass(frozen=True)
class Snapshot:
    base_rgb: np.ndarray
    base_depth_m: np.ndarray
    tip_rgb: np.ndarray
    truth: dict


def park_tip_before_berry(world: SimWorld, distance_m: float = TIP_VIEW_DISTANCE_M) -> str | None:
    """Move the arm (in simulated time) so the tip camera faces a ripe berry; returns its id, or None."""
    shoulder = world.kinematics.shoulder_base
    candidates = sorted(
        (b for b in world.truth.layout.berries if b.ripe),
        key=lambda b: abs(np.linalg.norm(b.center_m - shoulder) - 0.42),
    )
    for berry in candidates[:12]:
        approach = berry.center_m - shoulder
        approach[2] *= 0.3  # mostly horizontal, a little from above or below
        approach /= np.linalg.norm(approach)
        eye = berry.center_m - approach * distance_m
        T = look_at(eye, berry.center_m, np.array([0.0, 0.0, 1.0]))
        result = world.kinematics.ik(T, q_seed=world.arm.joints.q)
        if result.ok:
            world.arm.move_to(result.q)
            for _ in range(int(10.0 / world.dt)):
                world.step()
                if not world.arm.joints.moving:
                    break
            return berry.id
    return None


def _by_berry(views: list[BerryView]) -> dict[str, BerryView]:
    return {v.berry_id: v for v in views}


def take_snapshot(scene: str, seed: int) -> Snapshot:
    backend, world = make_sim_backend(scene, seed)
    try:
        base_cam = backend.base_camera
        tip_cam = backend.tip_camera
        assert isinstance(base_cam, SimBaseCamera) and isinstance(tip_cam, SimTipCamera)
        # As the pipeline does: scan with the arm parked, then bring the tip camera to a berry.
        frame, base_render = base_cam.capture_with_render()
        target = park_tip_before_berry(world)
        world.advance(0.3)  # let brushed leaves settle
        tip_frame, tip_render = tip_cam.latest_with_render()
        T_base_cam_true = world.T_base_camera_true()
        base_views = _by_berry(berry_views(world, base_render, T_base_cam_true, base_cam.intrinsics))
        tip_views = _by_berry(
            berry_views(world, tip_render, world.T_base_frame("tip_camera_optical"), tip_cam.intrinsics)
        )
        berries = []
        for b in world.truth.layout.berries:
            bv, tv = base_views.get(b.id), tip_views.get(b.id)
            p_cam = np.linalg.inv(T_base_cam_true) @ np.append(b.center_m, 1.0)
            berries.append(
                {
                    "id": b.id,
                    "ripe": b.ripe,
                    "placement": b.placement,
                    "radius_m": round(b.radius_m, 5),
                    "p_camera_m": [round(float(v), 5) for v in p_cam[:3]],
                    "boxes": {
                        "base": list(bv.box_px) if bv and bv.box_px else None,
                        "tip": list(tv.box_px) if tv and tv.box_px else None,
                    },
                    "visible_fraction": {
                        "base": round(bv.visible_fraction, 4) if bv else 0.0,
                        "tip": round(tv.visible_fraction, 4) if tv else 0.0,
                    },
                }
            )
        truth = {
            "scene": scene,
            "seed": seed,
            "tip_target": target,
            "base_intrinsics": base_cam.intrinsics.__dict__,
            "tip_intrinsics": tip_cam.intrinsics.__dict__,
            "berries": berries,
        }
        return Snapshot(frame.color, frame.depth_m, tip_frame.image, truth)
    finally:
        world.close()


def write_snapshot(snap: Snapshot, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "base_rgb.png", out / "base_depth.png", out / "tip_rgb.png", out / "truth.json"]
    cv2.imwrite(str(paths[0]), cv2.cvtColor(snap.base_rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(paths[1]), depth_millimetres(snap.base_depth_m))
    cv2.imwrite(str(paths[2]), cv2.cvtColor(snap.tip_rgb, cv2.COLOR_RGB2BGR))
    paths[3].write_text(json.dumps(snap.truth, indent=1))
    for camera, image in (("base", snap.base_rgb), ("tip", snap.tip_rgb)):
        path = out / f"{camera}_annotated.png"
        cv2.imwrite(str(path), cv2.cvtColor(annotate(image, snap.truth, camera), cv2.COLOR_RGB2BGR))
        paths.append(path)
    return paths


def annotate(image: np.ndarray, truth: dict, camera: str) -> np.ndarray:
    """A copy of ``image`` with every berry's box drawn: white for ripe, yellow for unripe."""
    out = image.copy()
    for b in truth["berries"]:
        box = b["boxes"][camera]
        if box is None:
            continue
        x1, y1, x2, y2 = (round(v) for v in box)
        color = (255, 255, 255) if b["ripe"] else (255, 220, 0)
        cv2.rectangle(out, (x1, y1), (x2 - 1, y2 - 1), color, 1)
    return out

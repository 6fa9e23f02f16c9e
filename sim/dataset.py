"""Synthetic detector training data from the simulator, written as a YOLO dataset.

Domain randomisation, per world: plant layout, berry size, calyces on half to all berries, leaf, stem,
ground and berry colours (within each ripeness class); per image: camera (base camera at random pan and
tilt, or the tip camera anywhere from 3 to 30 cm of a berry, fingers in view when the arm can get there),
light from dim to beyond 20x, its direction, how the camera exposes for it (optionally, ``exposed_share``),
colour temperature, a random background where the render is empty, glossy berry surfaces (smooth shading,
mottling, specular highlights), distractors painted where no berry is (flowers, leaf blotches, clips and debris
of any colour, soil grit), motion blur, sensor noise and JPEG artefacts. Labels are the visible parts of berries
from the segmentation mask.

Layout written: ``DIR/images/NAME.jpg``, ``DIR/labels/NAME.txt`` (``class cx cy w h``, normalised; class 0
ripe, 1 unripe), ``DIR/classes.txt`` and ``DIR/data.yaml`` for tools that read the YOLO format. Berries in
view but too hidden or too small to label go to ``DIR/ignore/NAME.txt`` in the same format: ignore regions,
where a detection is neither right nor wrong (training does not punish it, evaluation does not count it).
``DIR/visibility/NAME.txt`` holds, line for line beside the labels, the share of each labelled berry's disc that is
visible (0.3 to 1), for the evaluation's breakdown by occlusion (``detector eval --visibility``). Tools that know
only the YOLO layout skip both folders.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pybullet as pb
from numpy.typing import NDArray

from perception.camera import Intrinsics
from perception.data import IGNORE_DIR, VISIBILITY_DIR
from robot.kinematics import IKOptions
from robot.transforms import FloatArray, look_at
from sim.config import CalibrationError, Lighting, SceneConfig, get_scene
from sim.plants import hsv_color
from sim.render import render
from sim.sensors import auto_exposure
from sim.surfaces import berry_discs, berry_stretches, texture_berries
from sim.truth import berry_views
from sim.world import SimWorld

CLASSES = ("ripe", "unripe")
TURNING_SHARE = 0.25
"""Share of unripe berries coloured as turning fruit (yellow-orange, labelled unripe): a truss ripens through
these, and without them a detector calls every orange fruit ripe (half-ripe photos were its false positives)."""
MIN_VISIBLE_FRACTION = 0.3
MIN_BOX_PX = 4.0
"""A berry is labelled when at least this share of its disc and this many pixels across are visible; one with
any visible pixel that falls short is an ignore region."""


@dataclass(frozen=True)
class DatasetConfig:
    views_per_world: int = 16
    tip_fraction: float = 0.5
    """Share of images taken with the tip camera (the rest with the base camera)."""
    light_range: tuple[float, float] = (0.3, 25.0)
    jpeg_quality: tuple[int, int] = (55, 95)
    calyces: bool = True
    """Draw calyces on half to all berries of each world; False renders the same worlds and views without them."""
    distractors: bool = True
    """Paint things that are not berries (flowers, blotches, clips, soil grit) on leaves, ground and background;
    drawn from a side stream, so False renders the same images without them."""
    berry_surfaces: bool = True
    """Give berries smooth shading, mottling and glossy highlights in place of the renderer's flat facets; drawn
    from a side stream, so False renders the same images (and the same labels) without them."""
    exposed_share: float = 0.0
    """Share of renders whose camera exposes for the key light before its pixels clip (``Lighting.exposes_first``,
    drawn from 0.3 to 1): strong light then deepens the shade instead of washing the lit side white. Drawn from a
    side stream, so 0 renders the same images as before and any share the same labels; at 1x light or less it
    changes nothing."""
    berry_shapes: bool = False
    """Draw each berry's height over width from ``BERRY_ELONGATION`` (``RowConfig.berry_elongation``) instead of
    spheres; drawn from a stream of each world's own, so the worlds, views and lights are the same either way (the
    labels follow the new outlines)."""


BERRY_ELONGATION = (0.8, 1.35)
"""Height over width of the berries with ``berry_shapes``: from slightly flattened round fruit to the oval plum and
grape types of cherry tomato."""


def _hsv(h: float, s: float, v: float) -> list[float]:
    return [*hsv_color(h, s, v), 1.0]


def randomized_scene(rng: np.random.Generator, calyces: bool = True, berry_shapes: bool = False) -> SceneConfig:
    base = get_scene("dense" if rng.random() < 0.3 else "base")
    lo = rng.uniform(0.016, 0.03)
    hi = lo * rng.uniform(1.1, 1.6)
    ripe = rng.uniform(0.3, 0.9)
    calyx_share = rng.uniform(0.5, 1.0)  # drawn either way, so that the rest of the world stays the same
    row = replace(
        base.row,
        berry_diameter_m=(lo, hi),
        ripe_probability=ripe,
        calyx_probability=calyx_share if calyces else 0.0,
        plant_x_offset_m=rng.uniform(-0.25, 0.05),
        stem_offset_from_camera_m=rng.uniform(0.38, 0.5),
        berry_elongation=BERRY_ELONGATION if berry_shapes else (1.0, 1.0),
    )
    return replace(base, row=row, base_camera=replace(base.base_camera, calibration=CalibrationError(enabled=False)))


def randomize_colors(world: SimWorld, rng: np.random.Generator) -> None:
    """Re-colour leaves, stems, ground and berries (berries stay within their ripeness class)."""
    c = world.client
    by_id = {b.id: b for b in world.truth.layout.berries}
    leaf_h, leaf_s, leaf_v = rng.uniform(65, 130), rng.uniform(0.3, 0.85), rng.uniform(0.2, 0.65)
    for body, kind in world.truth.kinds.items():
        if kind == "leaf":
            color = _hsv(leaf_h + rng.normal(0, 8), leaf_s + rng.normal(0, 0.08), leaf_v + rng.normal(0, 0.08))
            pb.changeVisualShape(body, -1, rgbaColor=color, physicsClientId=c)
        elif kind == "stem":
            color = _hsv(rng.uniform(60, 110), rng.uniform(0.25, 0.7), rng.uniform(0.25, 0.7))
            pb.changeVisualShape(body, -1, rgbaColor=color, physicsClientId=c)
    for body, berry_id in world.truth.berry_bodies.items():
        if by_id[berry_id].ripe:  # from pinkish red through red to orange-red
            color = _hsv(rng.uniform(-12, 20), rng.uniform(0.55, 0.97), rng.uniform(0.45, 1.0))
        elif rng.random() < TURNING_SHARE:  # breaker to turning: yellow-orange, not ripe yet
            color = _hsv(rng.uniform(24, 50), rng.uniform(0.45, 0.9), rng.uniform(0.55, 0.95))
        else:  # green to yellow-green, pale or dark
            color = _hsv(rng.uniform(55, 115), rng.uniform(0.3, 0.85), rng.uniform(0.35, 0.85))
        pb.changeVisualShape(body, -1, rgbaColor=color, specularColor=[rng.uniform(0.2, 1.0)] * 3, physicsClientId=c)
    ground = _hsv(rng.uniform(0, 60), rng.uniform(0.0, 0.6), rng.uniform(0.15, 0.8))
    pb.changeVisualShape(world.ground, -1, rgbaColor=ground, physicsClientId=c)


def random_lighting(rng: np.random.Generator, light_range: tuple[float, float]) -> Lighting:
    lo, hi = light_range
    intensity = lo if lo == hi else float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    direction = (rng.uniform(-1, 1), rng.uniform(-1.2, 0.3), rng.uniform(0.2, 1.5))
    return Lighting(
        intensity=intensity, direction=direction, ambient=rng.uniform(0.35, 0.7), diffuse=rng.uniform(0.3, 0.6),
        specular=rng.uniform(0.02, 0.2),
    )  # fmt: skip


def random_background(rng: np.random.Generator, h: int, w: int) -> NDArray[np.uint8]:
    """Greenhouse-like clutter: smooth colour fields, film-like bright patches, leaf-like blobs, stripes."""
    palette = [(0.35, 0.5, 0.2), (0.8, 0.82, 0.8), (0.55, 0.6, 0.62), (0.3, 0.25, 0.18), (0.6, 0.75, 0.9)]
    shape = (h // 32 + 2, w // 32 + 2)
    base = np.array(palette[rng.integers(len(palette))], dtype=np.float32)
    small = base + rng.normal(0, 0.15, (*shape, 1)) + rng.normal(0, 0.03, (*shape, 3))
    bg = cv2.resize(small.astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    for _ in range(int(rng.integers(5, 40))):
        center = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(8, max(9, w // 5))), int(rng.integers(4, max(5, h // 8))))
        col = _hsv(rng.uniform(60, 140), rng.uniform(0.2, 0.8), rng.uniform(0.15, 0.8))[:3]
        cv2.ellipse(bg, center, axes, float(rng.uniform(0, 180)), 0, 360, col, -1)
    for _ in range(int(rng.integers(0, 6))):
        x = int(rng.integers(0, w))
        col = [float(rng.uniform(0.4, 0.95))] * 3
        cv2.line(bg, (x, 0), (x + int(rng.integers(-w // 3, w // 3)), h), col, int(rng.integers(1, 6)))
    bg = cv2.GaussianBlur(bg, (0, 0), float(rng.uniform(0.5, 3.0)))
    return np.clip(bg * 255, 0, 255).astype(np.uint8)


def world_foliage(world: SimWorld) -> list[int]:
    return [body for body, kind in world.truth.kinds.items() if kind in ("leaf", "stem")]


def texture_foliage(rgb: NDArray[np.uint8], mask: NDArray[np.bool_], rng: np.random.Generator) -> NDArray[np.uint8]:
    """Flat-shaded leaves look nothing like real ones: give them mottling, veins and glints."""
    if not mask.any():
        return rgb.copy()
    h, w = mask.shape
    field = np.zeros((h, w), np.float32)
    for cells, amp in (
        (int(rng.integers(6, 20)), rng.uniform(0.08, 0.3)),
        (int(rng.integers(30, 90)), rng.uniform(0.04, 0.15)),
    ):
        coarse = rng.standard_normal((max(2, h * cells // w), cells), dtype=np.float32)
        field += amp * cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    veins = np.zeros((h, w), np.float32)
    for _ in range(int(rng.integers(10, 60))):
        p0 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        p1 = (p0[0] + int(rng.integers(-w // 6, w // 6)), p0[1] + int(rng.integers(-h // 6, h // 6)))
        cv2.line(veins, p0, p1, float(rng.uniform(0.1, 0.35)), 1)
    glints = (rng.random((h, w)) < rng.uniform(0.0, 0.0015)).astype(np.float32)
    glints = cv2.GaussianBlur(glints, (0, 0), float(rng.uniform(0.8, 2.5))) * rng.uniform(2, 6)
    gain = (1.0 + field + veins)[..., None]
    out = rgb.astype(np.float32)
    out[mask] = np.clip(out[mask] * gain[mask] + 255 * np.clip(glints[mask], 0, 0.8)[:, None], 0, 255)
    return out.astype(np.uint8)


def _side_stream(rng: np.random.Generator, salt: int) -> np.random.Generator:
    """A generator seeded from ``rng``'s state without drawing from it: drawing from it leaves the main stream,
    and so the rest of the dataset, unchanged."""
    state = rng.bit_generator.state["state"]
    return np.random.default_rng([int(state["state"]) % 2**63, int(state["inc"]) % 2**63, salt])


def _lit(color: list[float], under: NDArray[np.uint8]) -> NDArray[np.float32]:
    """A painted surface of albedo ``color`` lit as the pixels it covers: brightness taken from theirs, assuming
    an albedo of about 0.45 under them; saturates as they do under strong light."""
    lum = float(under.reshape(-1, 3).mean()) / 255.0 if under.size else 0.5
    return np.asarray(color, np.float32)[:3] * 255.0 * float(np.clip(lum / 0.45, 0.15, 3.0))


def _flower(layer: NDArray[np.float32], alpha: NDArray[np.float32], center: tuple[int, int], r: float,
            rng: np.random.Generator, under: NDArray[np.uint8]) -> None:  # fmt: skip
    """A tomato flower seen from anywhere: five to six narrow yellow petals and a yellow-green cone."""
    petal = _lit(_hsv(rng.uniform(45, 62), rng.uniform(0.55, 1.0), rng.uniform(0.75, 1.0)), under)
    squash = rng.uniform(0.35, 1.0)  # seen from the side the petals foreshorten
    tilt = rng.uniform(0, 180)
    for k in range(int(rng.integers(5, 7))):
        a = np.radians(tilt + k * 360 / 6 + rng.normal(0, 8))
        dx, dy = np.cos(a) * r * 0.55, np.sin(a) * r * 0.55 * squash
        c = (int(center[0] + dx), int(center[1] + dy))
        axes = (max(1, int(r * 0.5)), max(1, int(r * 0.16)))
        angle = float(np.degrees(np.arctan2(dy, dx)))
        cv2.ellipse(layer, c, axes, angle, 0, 360, petal.tolist(), -1, cv2.LINE_AA)
        cv2.ellipse(alpha, c, axes, angle, 0, 360, 1.0, -1, cv2.LINE_AA)
    cone = _lit(_hsv(rng.uniform(50, 80), rng.uniform(0.5, 0.9), rng.uniform(0.5, 0.85)), under)
    cv2.circle(layer, center, max(1, int(r * 0.22)), cone.tolist(), -1, cv2.LINE_AA)
    cv2.circle(alpha, center, max(1, int(r * 0.22)), 1.0, -1, cv2.LINE_AA)


def _sliver(layer: NDArray[np.float32], alpha: NDArray[np.float32], center: tuple[int, int], r: float,
            rng: np.random.Generator, under: NDArray[np.uint8]) -> None:  # fmt: skip
    """Clips, tags, twine, dead leaf bits: an irregular elongated polygon of any colour, reds included, so that
    colour alone never makes a berry."""
    n = int(rng.integers(3, 8))
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    aspect = rng.uniform(2.5, 6.0)
    rad = r * rng.uniform(0.5, 1.0, n)
    pts = np.stack([np.cos(ang) * rad, np.sin(ang) * rad / aspect], 1)
    rot = rng.uniform(0, np.pi)
    rot_m = np.array([[np.cos(rot), -np.sin(rot)], [np.sin(rot), np.cos(rot)]])
    poly = (pts @ rot_m.T + np.asarray(center)).astype(np.int32)
    color = _lit(_hsv(rng.uniform(0, 360), rng.uniform(0.15, 0.95), rng.uniform(0.2, 1.0)), under)
    cv2.fillPoly(layer, [poly], color.tolist(), cv2.LINE_AA)
    cv2.fillPoly(alpha, [poly], 1.0, cv2.LINE_AA)


def add_distractors(
    rgb: NDArray[np.uint8], body: NDArray[np.integer], berry_bodies: list[int], foliage: list[int],
    robot: int, rng: np.random.Generator,
) -> NDArray[np.uint8]:  # fmt: skip
    """Things in a tunnel that are not fruit, painted where no berry and no part of the robot is (those stay in
    front of them): flowers and blotches on the leaves, elongated clips, tags and debris of any colour, grit on
    the soil and mulch."""
    h, w = body.shape
    berry = np.isin(body, berry_bodies) | (body == robot)
    leaf = np.isin(body, foliage)
    ground = (body >= 0) & ~berry & ~leaf
    layer = np.zeros((h, w, 3), np.float32)
    alpha = np.zeros((h, w), np.float32)
    scale = w / 320.0

    def spot(mask: NDArray[np.bool_]) -> tuple[int, int] | None:
        ys, xs = np.nonzero(mask[::4, ::4])
        if not len(ys):
            return None
        i = int(rng.integers(len(ys)))
        return int(xs[i] * 4), int(ys[i] * 4)

    def under(c: tuple[int, int], r: float) -> NDArray[np.uint8]:
        x0, y0, rr = max(0, int(c[0] - r)), max(0, int(c[1] - r)), int(r) + 1
        return rgb[y0 : c[1] + rr, x0 : c[0] + rr]

    anywhere = ~berry
    for _ in range(int(rng.integers(0, 9))):
        c = spot(leaf if rng.random() < 0.8 else anywhere)
        if c is not None:
            r = float(np.exp(rng.uniform(np.log(2.0), np.log(16.0)))) * scale
            _flower(layer, alpha, c, r, rng, under(c, r))
    for _ in range(int(rng.integers(0, 10))):
        c = spot(anywhere)
        if c is not None:
            r = float(np.exp(rng.uniform(np.log(3.0), np.log(20.0)))) * scale
            _sliver(layer, alpha, c, r, rng, under(c, r))
    for _ in range(int(rng.integers(0, 12))):  # necrotic or sun-scald blotches on leaves
        c = spot(leaf)
        if c is not None:
            r = float(rng.uniform(1.5, 8.0)) * scale
            color = _lit(_hsv(rng.uniform(15, 55), rng.uniform(0.3, 0.8), rng.uniform(0.25, 0.8)), under(c, r))
            axes = (max(1, int(r)), max(1, int(r * rng.uniform(0.4, 1.0))))
            angle = float(rng.uniform(0, 180))
            cv2.ellipse(layer, c, axes, angle, 0, 360, color.tolist(), -1, cv2.LINE_AA)
            cv2.ellipse(alpha, c, axes, angle, 0, 360, float(rng.uniform(0.4, 0.9)), -1, cv2.LINE_AA)
    if ground.any() and rng.random() < 0.8:  # grit, stones and crumbs on the soil and mulch, 1-7 px
        dots = (ground & (rng.random((h, w), dtype=np.float32) < rng.uniform(0.0005, 0.006))).astype(np.uint8)
        hsv = np.stack([rng.uniform(0, 45, (h, w)), rng.uniform(0.0, 0.7, (h, w)), rng.uniform(0.1, 0.95, (h, w))], -1)
        grit = cv2.cvtColor(hsv.astype(np.float32), cv2.COLOR_HSV2RGB) * 255.0
        shade = cv2.blur(rgb.astype(np.float32).mean(axis=2), (9, 9)) / (255.0 * 0.45)
        grit *= np.clip(shade, 0.15, 3.0)[..., None]
        size = int(rng.integers(1, 4)) * 2 + 1
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
        big = cv2.dilate(dots * (rng.random((h, w)) < 0.3), disc)
        grit_alpha = np.maximum(dots, big).astype(np.float32) * float(rng.uniform(0.5, 1.0))
        grit = np.where(big[..., None] > 0, cv2.dilate(grit, disc), grit)
        fresh = grit_alpha > alpha
        layer[fresh] = grit[fresh]
        alpha[fresh] = grit_alpha[fresh]
    a = (np.clip(alpha, 0, 1) * anywhere)[..., None]
    out = rgb.astype(np.float32) * (1 - a) + np.clip(layer, 0, 255) * a
    return np.clip(out, 0, 255).astype(np.uint8)


def degrade(rgb: NDArray[np.uint8], rng: np.random.Generator) -> NDArray[np.uint8]:
    """Colour temperature, motion or focus blur, sensor noise."""
    img = rgb.astype(np.float32)
    kelvin_shift = rng.normal(0, 0.08)
    img *= np.array([1 + kelvin_shift, 1.0, 1 - kelvin_shift], dtype=np.float32) * rng.uniform(0.8, 1.15)
    if rng.random() < 0.35:
        k = int(rng.integers(3, 12))
        kernel = np.zeros((k, k), np.float32)
        angle = rng.uniform(0, np.pi)
        c = (k - 1) / 2
        cv2.line(kernel, (int(c - np.cos(angle) * c), int(c - np.sin(angle) * c)),
                 (int(c + np.cos(angle) * c), int(c + np.sin(angle) * c)), 1.0, 1)  # fmt: skip
        img = np.asarray(cv2.filter2D(img, -1, kernel / max(kernel.sum(), 1.0)), dtype=np.float32)
    elif rng.random() < 0.4:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.4, 1.8))), dtype=np.float32)
    img += rng.standard_normal(img.shape, dtype=np.float32) * float(rng.uniform(0, 10))
    return np.clip(img, 0, 255).astype(np.uint8)


def _tip_pose(world: SimWorld, rng: np.random.Generator) -> FloatArray:
    berries = world.truth.layout.berries
    ripe = [b for b in berries if b.ripe]
    pool = ripe if ripe and rng.random() < 0.6 else berries
    berry = pool[int(rng.integers(len(pool)))]
    d = rng.uniform(0.03, 0.30)
    az = rng.uniform(-0.9, 0.9)
    el = rng.uniform(-0.6, 0.6)
    direction = np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])  # towards the plants
    target = berry.center_m + rng.normal(0, 0.3 * d * 0.3, 3)
    eye = berry.center_m - direction * d
    up = np.array([rng.normal(0, 0.4), rng.normal(0, 0.4), 1.0])
    return look_at(eye, target, up)


def _place_arm(world: SimWorld, T_base_tip: FloatArray) -> None:
    """Put the tip camera at the pose when the arm can reach it (fingers in view); else leave the arm be."""
    result = world.kinematics.ik(T_base_tip, q_seed=world.arm.joints.q, opts=IKOptions(restarts=2, max_iterations=120))
    if result.ok:
        world.teleport(arm_q=result.q)


YoloBox = tuple[int, float, float, float, float]
"""class, centre x, centre y, width, height; normalised to the image."""


def render_view(
    world: SimWorld, rng: np.random.Generator, cfg: DatasetConfig
) -> tuple[NDArray[np.uint8], list[YoloBox], list[YoloBox], str, list[float]]:
    """One randomised image, its YOLO labels, its ignore regions, the camera ("tip" or "base") and the visible
    share of each labelled berry."""
    lighting = random_lighting(rng, cfg.light_range)
    if rng.random() < cfg.tip_fraction:
        camera = "tip"
        T = _tip_pose(world, rng)
        _place_arm(world, T)  # out of reach: photograph from there anyway, with the arm elsewhere
        tip_cfg = world.scene.tip_camera
        K = Intrinsics.from_horizontal_fov(tip_cfg.width_px, tip_cfg.height_px, math.radians(rng.uniform(80, 115)))
        near, far = tip_cfg.near_m, tip_cfg.far_m
    else:
        camera = "base"
        pan, tilt = rng.uniform(-0.5, 0.5), rng.uniform(-0.35, 0.5)
        world.teleport(pan_tilt_q=np.array([pan, tilt]))
        T = world.T_base_camera_true()
        bc = world.scene.base_camera
        K = Intrinsics.from_vertical_fov(bc.width_px, bc.height_px, math.radians(bc.vfov_deg))
        near, far = bc.near_m, bc.far_m
    seen = lighting
    if cfg.exposed_share > 0:
        exposure = _side_stream(rng, 13)  # draws nothing from rng, so share 0 renders the same bytes
        if exposure.random() < cfg.exposed_share:
            seen = replace(lighting, exposes_first=float(exposure.uniform(0.3, 1.0)))
    result = render(world.client, T, K, near, far, seen)
    rgb = texture_foliage(result.rgb, np.isin(result.body, world_foliage(world)), rng)
    empty = result.body < 0
    rgb[empty] = random_background(rng, K.height_px, K.width_px)[empty]
    if cfg.berry_surfaces:
        stretches = berry_stretches(world, T, K)
        rgb = texture_berries(rgb, result.body, berry_discs(world, T, K), _side_stream(rng, 11), stretches=stretches)
    if cfg.distractors:
        berries = list(world.truth.berry_bodies)
        rgb = add_distractors(rgb, result.body, berries, world_foliage(world), world.robot, _side_stream(rng, 7))
    rgb = degrade(auto_exposure(rgb, lighting), rng)
    labels: list[YoloBox] = []
    ignore: list[YoloBox] = []
    visibility: list[float] = []
    w, h = K.width_px, K.height_px
    for view in berry_views(world, result, T, K):
        if view.box_px is None:
            continue
        x1, y1, x2, y2 = view.box_px
        box = (0 if view.ripe else 1, (x1 + x2) / 2 / w, (y1 + y2) / 2 / h, (x2 - x1) / w, (y2 - y1) / h)
        labelled = view.visible_fraction >= MIN_VISIBLE_FRACTION and min(x2 - x1, y2 - y1) >= MIN_BOX_PX
        (labels if labelled else ignore).append(box)
        if labelled:
            visibility.append(float(view.visible_fraction))
    return rgb, labels, ignore, camera, visibility


def iter_views(
    n_images: int, seed: int, cfg: DatasetConfig = DatasetConfig()
) -> Iterator[tuple[str, NDArray[np.uint8], list[YoloBox], list[YoloBox], list[float]]]:
    rng = np.random.default_rng(seed)
    made = 0
    world_index = 0
    while made < n_images:
        scene = randomized_scene(rng, cfg.calyces, cfg.berry_shapes)
        world = SimWorld(scene, seed=int(rng.integers(2**31)))
        try:
            randomize_colors(world, rng)
            for _ in range(min(cfg.views_per_world, n_images - made)):
                rgb, labels, ignore, camera, visibility = render_view(world, rng, cfg)
                yield f"s{seed}_w{world_index:04d}_{made:06d}_{camera}", rgb, labels, ignore, visibility
                made += 1
        finally:
            world.close()
        world_index += 1


def write_dataset(
    out: Path, n_images: int, seed: int, progress: bool = True, cfg: DatasetConfig = DatasetConfig()
) -> int:
    """Write ``n_images`` randomised images with labels; returns the number of boxes written."""
    from tqdm import tqdm

    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    (out / IGNORE_DIR).mkdir(parents=True, exist_ok=True)
    (out / VISIBILITY_DIR).mkdir(parents=True, exist_ok=True)
    (out / "classes.txt").write_text("\n".join(CLASSES) + "\n")
    (out / "data.yaml").write_text(
        f"path: {out.resolve()}\ntrain: images\nval: images\nnames:\n  0: ripe\n  1: unripe\n"
        f"# {IGNORE_DIR}/: berries too hidden or too small to label (detect2grasp's ignore regions)\n"
    )
    rng = np.random.default_rng([seed, 99])
    boxes = 0
    views = iter_views(n_images, seed, cfg)
    for name, rgb, labels, ignore, visibility in tqdm(views, total=n_images, disable=not progress, unit="img"):
        quality = int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
        cv2.imwrite(str(out / "images" / f"{name}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, quality])  # fmt: skip
        (out / "labels" / f"{name}.txt").write_text(_yolo_lines(labels))
        (out / IGNORE_DIR / f"{name}.txt").write_text(_yolo_lines(ignore))
        (out / VISIBILITY_DIR / f"{name}.txt").write_text("".join(f"{v:.4f}\n" for v in visibility))
        boxes += len(labels)
    return boxes


def _yolo_lines(boxes: list[YoloBox]) -> str:
    lines = [f"{c} {cx:.6f} {cy:.6f} {w:.6f} {h:.6f}" for c, cx, cy, w, h in boxes]
    return "\n".join(lines) + ("\n" if lines else "")

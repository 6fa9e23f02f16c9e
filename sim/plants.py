"""Procedural tomato plants as plain data (no pybullet here): stems, leaves, trusses and berries.

A layout is a pure function of the row settings, the base camera's position and a seeded generator,
so the same seed always grows the same row. Frames: base_link (x along the row, y towards the plants,
z up), metres.
"""

from __future__ import annotations

import colorsys
import itertools
from dataclasses import dataclass, field

import numpy as np

from robot.transforms import FloatArray, rot_z
from sim.config import RowConfig


@dataclass(frozen=True)
class Stem:
    """A rigid cylinder from ``p0_m`` to ``p1_m``. Kinds: main, petiole, peduncle, pedicel."""

    p0_m: FloatArray
    p1_m: FloatArray
    radius_m: float
    kind: str
    color: tuple[float, float, float]
    plant: int = 0


@dataclass(frozen=True)
class Leaflet:
    """A flat ellipse whose base sits at ``base_m`` and whose long axis points along ``R[:, 0]``; normal ``R[:, 2]``."""

    base_m: FloatArray
    R: FloatArray
    length_m: float
    width_m: float
    color: tuple[float, float, float]

    @property
    def center_m(self) -> FloatArray:
        return self.base_m + self.R[:, 0] * self.length_m / 2


@dataclass(frozen=True)
class Leaf:
    """A compound tomato leaf: a petiole attached to the main stem at ``attach_m`` carrying leaflets."""

    attach_m: FloatArray
    petiole: Stem
    leaflets: list[Leaflet]


@dataclass(frozen=True)
class Berry:
    id: str
    center_m: FloatArray
    radius_m: float
    ripe: bool
    color: tuple[float, float, float]
    placement: str  # "periphery" (in front of the foliage) or "canopy" (recessed, among leaves)
    plant: int
    truss: int
    elongation: float = 1.0
    """Height over width as drawn (``RowConfig.berry_elongation``); 1: a sphere."""


@dataclass
class PlantLayout:
    stems: list[Stem] = field(default_factory=list)
    leaves: list[Leaf] = field(default_factory=list)
    berries: list[Berry] = field(default_factory=list)

    def berry(self, berry_id: str) -> Berry:
        for b in self.berries:
            if b.id == berry_id:
                return b
        raise KeyError(f"no berry {berry_id!r} in this layout")


STEM_GREEN = (0.30, 0.45, 0.18)


def hsv_color(h_deg: float, s: float, v: float) -> tuple[float, float, float]:
    """RGB in [0, 1] from hue in degrees (wrapping), saturation and value (clipped to [0, 1])."""
    r, g, b = colorsys.hsv_to_rgb((h_deg % 360.0) / 360.0, min(max(s, 0.0), 1.0), min(max(v, 0.0), 1.0))
    return (r, g, b)


def berry_color(rng: np.random.Generator, ripe: bool) -> tuple[float, float, float]:
    if ripe:
        return hsv_color(rng.uniform(-4.0, 14.0), rng.uniform(0.78, 0.95), rng.uniform(0.62, 0.92))
    return hsv_color(rng.uniform(68.0, 100.0), rng.uniform(0.45, 0.75), rng.uniform(0.45, 0.72))


def _leaf_color(rng: np.random.Generator) -> tuple[float, float, float]:
    return hsv_color(rng.uniform(85.0, 115.0), rng.uniform(0.45, 0.75), rng.uniform(0.28, 0.55))


def _frame_from_x(x_dir: FloatArray, up_hint: FloatArray) -> FloatArray:
    x = x_dir / np.linalg.norm(x_dir)
    z = up_hint - np.dot(up_hint, x) * x
    if np.linalg.norm(z) < 1e-6:
        z = np.array([0.0, 0.0, 1.0]) - x[2] * x
    z /= np.linalg.norm(z)
    return np.column_stack([x, np.cross(z, x), z])


def grow_row(cfg: RowConfig, p_base_camera: FloatArray, rng: np.random.Generator) -> PlantLayout:
    """Grow ``cfg.n_plants`` plants along x in front of the camera at ``p_base_camera``."""
    layout = PlantLayout()
    cam = np.asarray(p_base_camera, float)
    stem_y = cam[1] + cfg.stem_offset_from_camera_m
    n = cfg.n_plants
    xs = cam[0] + cfg.plant_x_offset_m + (np.arange(n) - (n - 1) / 2) * cfg.plant_spacing_m
    for i, sx in enumerate(xs):
        sx = float(sx + rng.uniform(-0.03, 0.03))
        sy = float(stem_y + rng.uniform(-0.02, 0.02))
        _grow_plant(layout, cfg, i, np.array([sx, sy, 0.0]), cam, rng)
    return layout


def _grow_plant(
    layout: PlantLayout, cfg: RowConfig, plant: int, root: FloatArray, cam: FloatArray, rng: np.random.Generator
) -> None:
    # Main stem: three slightly leaning segments.
    pts = [root]
    for _ in range(3):
        step = np.array([rng.normal(0, 0.02), rng.normal(0, 0.015), cfg.stem_height_m / 3])
        pts.append(pts[-1] + step)
    for a, b in itertools.pairwise(pts):
        layout.stems.append(Stem(a, b, float(rng.uniform(0.0055, 0.0075)), "main", STEM_GREEN, plant))

    def stem_at(z: float) -> FloatArray:
        seg = min(int(z / (cfg.stem_height_m / 3)), 2)
        a, b = pts[seg], pts[seg + 1]
        t = (z - a[2]) / (b[2] - a[2])
        return a + t * (b - a)

    # Trusses: cluster centres sampled until they sit at the tested distances from the camera.
    n_trusses = int(rng.integers(cfg.trusses_per_plant[0], cfg.trusses_per_plant[1] + 1))
    for t in range(n_trusses):
        placement = "periphery" if rng.random() < cfg.periphery_fraction else "canopy"
        for _ in range(200):
            depth = rng.uniform(0.10, 0.16) if placement == "periphery" else rng.uniform(0.015, 0.06)
            c = np.array([root[0] + rng.uniform(-0.13, 0.13), root[1] - depth, cam[2] + rng.uniform(-0.24, 0.14)])
            d = float(np.linalg.norm(c - cam))
            if cfg.target_distance_m[0] <= d <= cfg.target_distance_m[1] and c[2] > 0.2:
                break
        # Plants out of the camera's range keep their last sample: background fruit.
        _grow_truss(layout, cfg, plant, t, c, stem_at(float(c[2]) + rng.uniform(0.05, 0.09)), placement, rng)

    # Leaves: alternate around the stem (phyllotaxis ~137 deg), drooping compound leaves.
    n_leaves = int(rng.integers(cfg.leaves_per_plant[0], cfg.leaves_per_plant[1] + 1))
    heights = np.sort(rng.uniform(0.25, cfg.stem_height_m - 0.05, n_leaves))
    phase = rng.uniform(0, 2 * np.pi)
    periphery = [b for b in layout.berries if b.plant == plant and b.placement == "periphery"]
    for k, z in enumerate(heights):
        angle = phase + k * np.radians(137.5)
        attach = stem_at(float(z))
        _grow_leaf(layout, cfg, attach, float(angle), periphery, cam, rng)


def _grow_truss(
    layout: PlantLayout,
    cfg: RowConfig,
    plant: int,
    truss: int,
    center: FloatArray,
    attach: FloatArray,
    placement: str,
    rng: np.random.Generator,
) -> None:
    n = int(rng.integers(cfg.berries_per_truss[0], cfg.berries_per_truss[1] + 1))
    diameter = rng.uniform(*cfg.berry_diameter_m)
    # The rachis runs roughly along the row, sloping down; berries alternate on either side of it.
    along = rot_z(rng.uniform(-0.6, 0.6)) @ np.array([1.0 if rng.random() < 0.5 else -1.0, 0.0, 0.0])
    along = along + np.array([0.0, 0.0, -rng.uniform(0.2, 0.6)])
    along /= np.linalg.norm(along)
    # Berries alternate left and right of the rachis (horizontally) and hang below it on their pedicels.
    side = np.cross(along, np.array([0.0, 0.0, 1.0]))
    side /= np.linalg.norm(side)
    spacing = diameter * cfg.berry_spacing_diameters
    ripe_until = n * rng.uniform(0.0, 1.0) if rng.random() < cfg.ripe_probability else n * rng.uniform(0.0, 0.3)
    lift = np.array([0.0, 0.0, diameter / 2 + rng.uniform(*cfg.pedicel_length_m)])
    rachis_start = center - along * spacing * (n - 1) / 2 + lift
    rachis_end = center + along * spacing * (n - 1) / 2 + lift
    layout.stems.append(Stem(attach, rachis_start, 0.0022, "peduncle", STEM_GREEN, plant))
    layout.stems.append(Stem(rachis_start, rachis_end, 0.0018, "peduncle", STEM_GREEN, plant))
    for j in range(n):
        r = diameter / 2 * rng.uniform(0.9, 1.1)
        offset = (j - (n - 1) / 2) * spacing
        lateral = (1.0 if j % 2 == 0 else -1.0) * cfg.berry_side_offset_diameters * diameter
        p = center + along * offset + side * lateral + rng.normal(0, 0.0015, 3)
        ripe = bool(j < ripe_until)
        color = berry_color(rng, ripe)  # drawn before the berry may be dropped: the rest of the row stays the same
        placed = clear_of_berries(p, float(r), layout.berries, side)
        if placed is None:
            continue
        berry = Berry(
            id=f"p{plant}t{truss}b{j}", center_m=placed, radius_m=float(r), ripe=ripe,
            color=color, placement=placement, plant=plant, truss=truss,
        )  # fmt: skip
        layout.berries.append(berry)
        top = placed + np.array([0.0, 0.0, r * 0.95])
        on_rachis = rachis_start + (rachis_end - rachis_start) * (j + 0.5) / n
        layout.stems.append(Stem(on_rachis, top, 0.0010, "pedicel", STEM_GREEN, plant))


BERRY_GAP_M = 0.0005
"""Fruit of different trusses (or plants) grown into the same space are moved apart until this gap is left."""


def clear_of_berries(
    p: FloatArray, radius_m: float, grown: list[Berry], away: FloatArray, pushes: int = 8
) -> FloatArray | None:
    """``p`` moved as little as needed, along the line from the centre of the fruit it enters, so that a berry of
    ``radius_m`` there touches no fruit already grown but does not pass into it (trusses are sampled independently
    and can overlap; real fruit push each other aside). ``away``: the direction for a coincident centre. None
    when it still overlaps after ``pushes`` moves (it is squeezed between others and is not grown)."""
    if not grown:
        return p
    centers = np.array([b.center_m for b in grown])
    radii = np.array([b.radius_m for b in grown])
    for k in range(pushes + 1):
        gaps = np.linalg.norm(centers - p, axis=1) - radii - radius_m
        worst = int(np.argmin(gaps))
        if gaps[worst] >= 0.0:
            return p
        if k == pushes:
            break
        d = p - centers[worst]
        n = float(np.linalg.norm(d))
        u = d / n if n > 1e-6 else away
        p = centers[worst] + u * (radii[worst] + radius_m + BERRY_GAP_M)
    return None


def _grow_leaf(
    layout: PlantLayout,
    cfg: RowConfig,
    attach: FloatArray,
    angle: float,
    keep_clear: list[Berry],
    cam: FloatArray,
    rng: np.random.Generator,
) -> None:
    length = rng.uniform(0.22, 0.38)
    direction = np.array([np.cos(angle), np.sin(angle), rng.uniform(0.1, 0.5)])
    direction /= np.linalg.norm(direction)
    droop = np.array([0.0, 0.0, -rng.uniform(0.15, 0.35)])
    tip = attach + direction * length + droop * length
    petiole = Stem(attach, tip, 0.0028, "petiole", STEM_GREEN)
    leaflets: list[Leaflet] = []
    n = int(rng.integers(cfg.leaflets_per_leaf[0], cfg.leaflets_per_leaf[1] + 1))
    axis = (tip - attach) / np.linalg.norm(tip - attach)
    color = _leaf_color(rng)
    for k in range(n):
        t = 0.35 + 0.65 * (k // 2) / max(1, (n - 1) // 2) if k < n - 1 else 1.0
        base = attach + (tip - attach) * t
        if k == n - 1:
            out = axis
        else:
            side = np.cross(axis, np.array([0.0, 0.0, 1.0]))
            side /= max(np.linalg.norm(side), 1e-9)
            out = side * (1 if k % 2 == 0 else -1) + 0.4 * axis + np.array([0.0, 0.0, -0.3])
        out = out + rng.normal(0, 0.15, 3)
        R = _frame_from_x(out, np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.35, 3))
        leaflet = Leaflet(base, R, float(rng.uniform(0.06, 0.11)), float(rng.uniform(0.03, 0.055)), color)
        # Peripheral berries stay exposed: no leaflet touches them or hides them from the base camera.
        clear = all(
            np.linalg.norm(leaflet.center_m - b.center_m) > leaflet.length_m / 2 + b.radius_m + 0.012
            and distance_to_segment(leaflet.center_m, cam, b.center_m) > leaflet.length_m / 2 + b.radius_m
            for b in keep_clear
        )
        if clear:
            leaflets.append(leaflet)
    if leaflets:
        layout.leaves.append(Leaf(attach, petiole, leaflets))


def distance_to_segment(p: FloatArray, a: FloatArray, b: FloatArray) -> float:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))

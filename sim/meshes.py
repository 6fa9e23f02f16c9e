"""Low-poly meshes for the renderer, merged so that each plant part costs one draw.

pybullet's CPU renderer pays a fixed price per visual shape, so the many thin stems of a plant are
drawn as one mesh and each compound leaf as one mesh. Arrays are lists, as pybullet wants them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from robot.transforms import FloatArray


@dataclass
class Mesh:
    vertices: list[list[float]] = field(default_factory=list)
    normals: list[list[float]] = field(default_factory=list)
    indices: list[int] = field(default_factory=list)

    def extend(self, other: Mesh) -> None:
        offset = len(self.vertices)
        self.vertices += other.vertices
        self.normals += other.normals
        self.indices += [i + offset for i in other.indices]

    def as_kwargs(self) -> dict[str, list]:
        return {"vertices": self.vertices, "normals": self.normals, "indices": self.indices}

    def transformed(self, T: FloatArray) -> Mesh:
        R, t = T[:3, :3], T[:3, 3]
        v = np.asarray(self.vertices) @ R.T + t
        n = np.asarray(self.normals) @ R.T
        return Mesh(v.tolist(), n.tolist(), list(self.indices))


SEGMENT_M = 0.02
"""Longest piece of a stem mesh. The CPU renderer scans each triangle's screen bounding box, so a long
thin triangle across the image costs as much as filling it; short pieces keep the boxes tight."""


def prism(p0: FloatArray, p1: FloatArray, radius: float, sides: int = 6, segment_m: float = SEGMENT_M) -> Mesh:
    """A prism from p0 to p1 with smooth radial normals, cut into short pieces (no caps: stems are thin)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    pieces = max(1, math.ceil(float(np.linalg.norm(p1 - p0)) / segment_m))
    mesh = Mesh()
    for i in range(pieces):
        mesh.extend(_prism_piece(p0 + (p1 - p0) * i / pieces, p0 + (p1 - p0) * (i + 1) / pieces, radius, sides))
    return mesh


def _prism_piece(p0: FloatArray, p1: FloatArray, radius: float, sides: int) -> Mesh:
    axis = np.asarray(p1, float) - np.asarray(p0, float)
    length = float(np.linalg.norm(axis))
    z = axis / max(length, 1e-12)
    x = np.cross(z, [0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    mesh = Mesh()
    for k in range(sides):
        a = 2 * math.pi * k / sides
        n = math.cos(a) * x + math.sin(a) * y
        for p in (p0, p1):
            mesh.vertices.append((np.asarray(p, float) + radius * n).tolist())
            mesh.normals.append(n.tolist())
    for k in range(sides):
        a0, a1 = 2 * k, 2 * k + 1
        b0, b1 = (2 * k + 2) % (2 * sides), (2 * k + 3) % (2 * sides)
        mesh.indices += [a0, b0, b1, a0, b1, a1]
    return mesh


def ellipse(length: float, width: float, n: int = 12) -> Mesh:
    """A leaflet: ellipse from x=0 to x=length in the xy plane, two faces with their own normals."""
    ring = [
        [length / 2 * (1 + math.cos(2 * math.pi * k / n)), width / 2 * math.sin(2 * math.pi * k / n), 0.0]
        for k in range(n)
    ]
    mesh = Mesh([[length / 2, 0.0, 0.0], *ring] * 2, [[0.0, 0.0, 1.0]] * (n + 1) + [[0.0, 0.0, -1.0]] * (n + 1))
    for k in range(n):
        a, b = 1 + k, 1 + (k + 1) % n
        mesh.indices += [0, a, b, n + 1, n + 1 + b, n + 1 + a]
    return mesh


def ellipsoid(radius: float, elongation: float, rings: int = 10, sectors: int = 16) -> Mesh:
    """A berry drawn as a spheroid about the origin: ``radius`` across, ``radius * elongation`` along z, with its
    surface normals (a UV sphere of ``rings`` bands and ``sectors`` slices, as fine as pybullet's own sphere)."""
    mesh = Mesh()
    scale = np.array([radius, radius, radius * elongation])
    for i in range(rings + 1):
        polar = math.pi * i / rings
        for j in range(sectors + 1):
            az = 2 * math.pi * j / sectors
            d = np.array([math.sin(polar) * math.cos(az), math.sin(polar) * math.sin(az), math.cos(polar)])
            n = d / scale  # the spheroid's normal: the gradient of its implicit form
            mesh.vertices.append((d * scale).tolist())
            mesh.normals.append((n / np.linalg.norm(n)).tolist())
    for i in range(rings):
        for j in range(sectors):
            a, b = i * (sectors + 1) + j, (i + 1) * (sectors + 1) + j
            mesh.indices += [a, b, a + 1, a + 1, b, b + 1]
    return mesh


def calyx(
    center: FloatArray, radius: float, n_sepals: int, reach_rad: float, width_rad: float, turn_rad: float = 0.0,
    elongation: float = 1.0,
) -> Mesh:  # fmt: skip
    """A tomato's calyx: ``n_sepals`` narrow sepals from the top of a hanging berry (where its pedicel joins),
    lying on the fruit's surface down to ``reach_rad`` from the top; two faces each, slightly above the skin
    (``elongation``: the berry's height over its width, as ``ellipsoid`` draws it)."""
    c = np.asarray(center, float)
    lift = radius * 1.04 * np.array([1.0, 1.0, elongation])

    def on_sphere(polar: float, azimuth: float) -> list[float]:
        d = np.array([math.sin(polar) * math.cos(azimuth), math.sin(polar) * math.sin(azimuth), math.cos(polar)])
        return (c + lift * d).tolist()

    mesh = Mesh()
    for k in range(n_sepals):
        az = turn_rad + 2 * math.pi * k / n_sepals
        quad = [on_sphere(0.0, az), on_sphere(reach_rad * 0.35, az - width_rad), on_sphere(reach_rad, az),
                on_sphere(reach_rad * 0.35, az + width_rad)]  # fmt: skip
        normal = (np.asarray(quad[1]) + np.asarray(quad[3])) / 2 - c
        normal = (normal / np.linalg.norm(normal)).tolist()
        base = len(mesh.vertices)
        mesh.vertices += quad * 2
        mesh.normals += [normal] * 4 + [[-v for v in normal]] * 4
        mesh.indices += [base, base + 1, base + 2, base, base + 2, base + 3]
        mesh.indices += [base + 4, base + 6, base + 5, base + 4, base + 7, base + 6]
    return mesh


def tiled_rectangle(x_range: tuple[float, float], y_range: tuple[float, float], z: float, tile_m: float = 0.1) -> Mesh:
    """A horizontal rectangle facing up, cut into tiles so no triangle spans the whole image."""
    nx = max(1, math.ceil((x_range[1] - x_range[0]) / tile_m))
    ny = max(1, math.ceil((y_range[1] - y_range[0]) / tile_m))
    xs = np.linspace(*x_range, nx + 1)
    ys = np.linspace(*y_range, ny + 1)
    mesh = Mesh()
    for x in xs:
        for y in ys:
            mesh.vertices.append([float(x), float(y), z])
            mesh.normals.append([0.0, 0.0, 1.0])
    for i in range(nx):
        for j in range(ny):
            a = i * (ny + 1) + j
            b, c, d = a + 1, a + ny + 1, a + ny + 2
            mesh.indices += [a, c, d, a, d, b]
    return mesh

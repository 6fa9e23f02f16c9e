"""Rendering a pinhole camera in a pybullet world: colour, metric depth and segmentation."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pybullet as pb
from numpy.typing import NDArray

from perception.camera import Intrinsics
from robot.transforms import FloatArray
from sim.config import Lighting
from sim.sensors import exposed_lighting


@dataclass(frozen=True)
class RenderResult:
    rgb: NDArray[np.uint8]  # H x W x 3, before any sensor model
    depth_m: NDArray[np.float32]  # H x W, metric depth along the optical axis (far plane where empty)
    body: NDArray[np.int32]  # H x W, pybullet body id (-1 where empty)
    link: NDArray[np.int32]  # H x W, link index (-1 for a body's base)


def view_matrix(T_world_optical: FloatArray) -> list[float]:
    """OpenGL view matrix (column-major) of an optical frame (z forward, x right, y down)."""
    T_world_gl = T_world_optical.copy()
    T_world_gl[:3, 1] *= -1.0  # OpenGL cameras look along -z with y up
    T_world_gl[:3, 2] *= -1.0
    R, t = T_world_gl[:3, :3], T_world_gl[:3, 3]
    V = np.eye(4)
    V[:3, :3] = R.T
    V[:3, 3] = -R.T @ t
    return [float(v) for v in V.T.reshape(-1)]


def projection_matrix(K: Intrinsics, near_m: float, far_m: float) -> list[float]:
    """OpenGL projection (column-major) matching pinhole intrinsics, principal point included."""
    w, h = K.width_px, K.height_px
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * K.fx_px / w
    P[1, 1] = 2.0 * K.fy_px / h
    P[0, 2] = 1.0 - 2.0 * K.cx_px / w
    P[1, 2] = 2.0 * K.cy_px / h - 1.0
    P[2, 2] = -(far_m + near_m) / (far_m - near_m)
    P[2, 3] = -2.0 * far_m * near_m / (far_m - near_m)
    P[3, 2] = -1.0
    return [float(v) for v in P.T.reshape(-1)]


def render(
    client: int,
    T_world_optical: FloatArray,
    K: Intrinsics,
    near_m: float,
    far_m: float,
    lighting: Lighting,
) -> RenderResult:
    """Render with pybullet's CPU (tiny) renderer; the key light is scaled by ``lighting.intensity``, as the camera
    takes it (``Lighting.exposes_first``)."""
    lighting = exposed_lighting(lighting)
    w, h, rgba, depth_buf, seg = pb.getCameraImage(
        K.width_px,
        K.height_px,
        viewMatrix=view_matrix(T_world_optical),
        projectionMatrix=projection_matrix(K, near_m, far_m),
        lightDirection=list(lighting.direction),
        lightColor=[1.0, 1.0, 1.0],
        lightAmbientCoeff=lighting.ambient,
        lightDiffuseCoeff=lighting.diffuse * lighting.intensity,
        lightSpecularCoeff=lighting.specular * lighting.intensity,
        shadow=0,  # shadows triple the tiny renderer's cost
        renderer=pb.ER_TINY_RENDERER,
        flags=pb.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
        physicsClientId=client,
    )
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[:, :, :3].copy()
    d = np.asarray(depth_buf, dtype=np.float64).reshape(h, w)
    depth = (far_m * near_m / (far_m - (far_m - near_m) * d)).astype(np.float32)
    seg = np.asarray(seg, dtype=np.int64).reshape(h, w)
    body = np.where(seg >= 0, seg & ((1 << 24) - 1), -1).astype(np.int32)
    link = np.where(seg >= 0, (seg >> 24) - 1, -1).astype(np.int32)
    return RenderResult(rgb, depth, body, link)


def render_scaled(
    client: int,
    T_world_optical: FloatArray,
    K: Intrinsics,
    near_m: float,
    far_m: float,
    lighting: Lighting,
    scale: float,
) -> RenderResult:
    """Render at ``scale`` of ``K``'s size and resize back: colour bilinearly, depth and ids by nearest pixel."""
    if scale >= 1.0:
        return render(client, T_world_optical, K, near_m, far_m, lighting)
    w, h = max(8, round(K.width_px * scale)), max(8, round(K.height_px * scale))
    sx, sy = w / K.width_px, h / K.height_px
    small = Intrinsics(w, h, K.fx_px * sx, K.fy_px * sy, K.cx_px * sx, K.cy_px * sy)
    r = render(client, T_world_optical, small, near_m, far_m, lighting)
    size = (K.width_px, K.height_px)
    return RenderResult(
        np.asarray(cv2.resize(r.rgb, size, interpolation=cv2.INTER_LINEAR), dtype=np.uint8),
        np.asarray(cv2.resize(r.depth_m, size, interpolation=cv2.INTER_NEAREST), dtype=np.float32),
        np.asarray(cv2.resize(r.body, size, interpolation=cv2.INTER_NEAREST), dtype=np.int32),
        np.asarray(cv2.resize(r.link, size, interpolation=cv2.INTER_NEAREST), dtype=np.int32),
    )

"""The live viser scene: the robot at its joint states, the base camera's point cloud, simulator layers."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import trimesh
import viser
import viser.transforms as vtf
from viser.extras import ViserUrdf

from perception.camera import depth_to_points, voxel_downsample
from robot.description import URDF_PATH
from robot.interfaces import RGBDFrame
from robot.transforms import FloatArray, transform_points
from sim.plants import PlantLayout

POINT_CLOUD_STRIDE = 2
"""Keep every second pixel in each direction (a quarter of the points)."""
POINT_SIZE_M = 0.003
"""Drawn smaller than the thinning's cube (``Settings.cloud_voxel_m``), so that in a close view the berry markers show
between the points."""
STATE_COLORS: dict[str, tuple[int, int, int]] = {
    "candidate": (255, 140, 0),  # orange, as the paper marks berries the base camera found
    "selected": (40, 140, 255),
    "reached": (40, 200, 80),
    "failed": (200, 40, 40),
}
UNRIPE_COLOR = (130, 136, 142)
"""An unripe candidate's sphere: grey, as the berry list greys its row (it is not one to pick); selected, it is blue."""
PASSED_OVER_COLOR = (150, 90, 40)
"""A candidate Next berry passed over since the last scan (unreachable, or rejected): a dark orange."""


def berry_color(berry: dict[str, Any]) -> tuple[int, int, int]:
    """The sphere's colour for a berry of ``ConsoleService.berries``: by its state; a candidate grey when unripe,
    dark orange when passed over."""
    state = berry["state"]
    if state == "candidate" and not berry.get("ripe", True):
        return UNRIPE_COLOR
    if state == "candidate" and berry.get("passed_over"):
        return PASSED_OVER_COLOR
    return STATE_COLORS.get(state, STATE_COLORS["candidate"])


BALL_COLORS: dict[str, tuple[int, int, int]] = {
    "seen": (85, 210, 122),  # green, as the side panel's calibrated bars
    "not seen": (255, 200, 60),
    "plants": (230, 60, 60),
    "unreachable": (150, 150, 150),
}
"""The base camera calibration's ball positions by outcome (``robot.base_calibration.PoseReport.outcome``)."""
BALL_MARKER_M = 0.025
"""The calibration's ball markers are the ball's own size (about 25 mm)."""
FOCUS_OFFSET_M = (0.0, -0.45, 0.12)
"""Where the camera goes to point at a berry, from it: in front of the row (the robot's side), a little above."""
FOCUS_NEAR_M = 0.15
"""The near clipping plane while pointed at a berry: leaves and fruit within 15 cm of the camera would hide the berry
(0.47 m away) and, drawn as points that big, cost a software renderer seconds a frame."""
VIEWER_NEAR_M = 0.01
"""The near plane otherwise (viser's own), for close looks with the mouse."""
OVERVIEW_POSITION = (-0.75, -0.55, 1.15)
OVERVIEW_LOOK_AT = (0.05, 0.35, 0.5)
"""The initial view: from behind, beside and above the robot, looking at the row and the approach planes."""
BERRY_MARKER_RADIUS_M = 0.016
"""A little larger than a berry, so the marker is easy to click and shows through the point cloud."""
BERRY_LABEL_HEIGHT_M = 0.014
"""Berry labels are this tall in the scene, so neighbours' labels do not run into each other at any zoom; the
table beside the view gives each id's confidence."""


def _joint_motion(kind: str, axis: FloatArray, value: float) -> FloatArray:
    """The motion of a revolute, continuous or prismatic joint about/along its unit ``axis``."""
    T = np.eye(4)
    if kind == "prismatic":
        T[:3, 3] = axis * value
    else:
        T[:3, :3] = vtf.SO3.exp(axis * value).as_matrix()
    return T


class ConsoleScene:
    def __init__(self, server: viser.ViserServer, cloud_voxel_m: float | None) -> None:
        """``cloud_voxel_m``: the point cloud's thinning (``Settings.cloud_voxel_m``; None: every point)."""
        self.server = server
        self.cloud_voxel_m = cloud_voxel_m
        self.cloud_points = 0
        """How many points the cloud drawn last has (``cloud_points`` in GET /api/state)."""
        server.scene.set_up_direction("+z")
        server.gui.configure_theme(show_share_button=False)
        # No shadow pass and no image-based lighting: they add nothing to judging an approach and cost most of
        # a frame on weak or software-rendered GPUs (headless Chromium's SwiftShader: 5 fps with them, 12
        # without, and a button click there waits for frames). The default lights still shade the meshes.
        server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        server.scene.configure_environment_map(None)
        server.gui.main_panel.minimize()  # the page has its own panels; the scene tree stays one click away
        server.scene.add_grid("/ground", width=2.5, height=2.0, cell_size=0.1, position=(0.0, 0.3, 0.0))
        self.urdf = ViserUrdf(server, URDF_PATH, root_node_name="/robot")
        self._joint_names = list(self.urdf.get_actuated_joint_names())
        server.initial_camera.position = OVERVIEW_POSITION
        server.initial_camera.look_at = OVERVIEW_LOOK_AT

        self._last_q: dict[int, float] = {}
        self._fixed_done: set[int] = set()
        self._berry_handles: dict[str, Any] = {}
        self._ghost: ViserUrdf | None = None
        self.on_berry_click: Callable[[str], None] | None = None

    def update_joints(self, q: dict[str, float]) -> None:
        """Move the robot to joint values ``q`` (by joint name; missing joints at 0).

        Each joint's frame in the scene holds the joint's own transform (parent link to child link), so only
        the frames of joints whose value changed are sent, each from its URDF origin and axis, and only the part
        that moves (a revolute joint's orientation, a prismatic one's position): about half of viser's
        ``update_cfg``, which runs forward kinematics of the whole tree and sets every frame (kept as the
        fallback should its frame list change shape).
        """
        frames = getattr(self.urdf, "_joint_frames", None)
        joints = getattr(self.urdf, "_joint_map_values", None)
        if frames is None or joints is None or len(frames) != len(joints):
            self.urdf.update_cfg(np.array([q.get(name, 0.0) for name in self._joint_names]))
            return
        for joint, frame in zip(joints, frames, strict=True):
            if joint.type == "fixed":
                if id(frame) not in self._fixed_done:
                    self._set_frame(frame, joint.origin)
                    self._fixed_done.add(id(frame))
                continue
            value = q.get(joint.mimic.joint, 0.0) * joint.mimic.multiplier + joint.mimic.offset if joint.mimic else (
                q.get(joint.name, 0.0)
            )  # fmt: skip
            first = id(frame) not in self._last_q
            if not first and self._last_q[id(frame)] == value:
                continue
            self._last_q[id(frame)] = value
            T = (np.eye(4) if joint.origin is None else joint.origin) @ _joint_motion(
                joint.type, np.asarray(joint.axis, float), value
            )
            prismatic = joint.type == "prismatic"
            self._set_frame(frame, T, rotation=first or not prismatic, translation=first or prismatic)

    def _set_frame(self, frame: Any, T: FloatArray | None, rotation: bool = True, translation: bool = True) -> None:
        T = np.eye(4) if T is None else T
        if rotation:
            frame.wxyz = vtf.SO3.from_matrix(T[:3, :3]).wxyz
        if translation:
            frame.position = T[:3, 3]

    # ----------------------------------------------------------------- berries and plans
    def show_berries(self, berries: list[dict[str, Any]]) -> None:
        """One clickable sphere per berry, coloured by its state (``berry_color``), labelled with its id."""
        seen = set()
        for b in berries:
            seen.add(b["id"])
            color = berry_color(b)
            handle = self._berry_handles.get(b["id"])
            if handle is None:
                handle = self.server.scene.add_icosphere(
                    f"/berries/{b['id']}", radius=BERRY_MARKER_RADIUS_M, color=color, subdivisions=2,
                    position=tuple(b["p_base_m"]), opacity=0.85,
                )  # fmt: skip
                self._attach_click(handle, b["id"])
                self.server.scene.add_label(  # the id only, sized in the scene: neighbours' labels stay apart
                    f"/berries/{b['id']}/label",
                    b["id"],
                    position=(0.0, 0.0, BERRY_MARKER_RADIUS_M),
                    anchor="bottom-center",
                    font_size_mode="scene",
                    font_scene_height=BERRY_LABEL_HEIGHT_M,
                )
                self._berry_handles[b["id"]] = handle
            else:
                handle.color = color
                handle.position = tuple(b["p_base_m"])
        for berry_id in list(self._berry_handles):
            if berry_id not in seen:
                self._berry_handles.pop(berry_id).remove()

    def _attach_click(self, handle: Any, berry_id: str) -> None:
        @handle.on_click
        def _(_event: Any) -> None:
            if self.on_berry_click is not None:
                self.on_berry_click(berry_id)

    def show_plan(self, plan: dict[str, Any], q_named: dict[str, float] | None) -> None:
        """The approach plane (translucent), the approach line, and a ghost of the arm at the proposed pose."""
        scene = self.server.scene
        poly = plan.get("plane_polygon_m")
        if poly is not None:
            verts = np.asarray(poly, np.float32)
            faces = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)
            color = (60, 170, 255) if plan["status"] == "proposed" else (230, 80, 80)
            scene.add_mesh_simple("/plan/plane", verts, faces, color=color, opacity=0.45, side="double")
            # Its outline, so the plane reads from any angle (edge-on a translucent polygon all but vanishes).
            edges = np.stack([verts, np.roll(verts, -1, axis=0)], axis=1)
            scene.add_line_segments("/plan/plane_edge", edges, colors=color, thickness=0.003)
        line = plan.get("approach_line_m")
        if line is not None:
            scene.add_line_segments(
                "/plan/line", np.asarray(line, np.float32)[None], colors=(255, 230, 60), thickness=0.004
            )
        stalks = plan.get("stalks_m")
        if stalks:
            # The stalks the planner kept the arm off (robot/stalks.py): magenta (the cloud is green), or orange
            # when every candidate passed one and this plan is the usual first.
            color = (220, 60, 200) if plan.get("clear_of_stalks") else (255, 140, 30)
            scene.add_line_segments("/plan/stalks", np.asarray(stalks, np.float32), colors=color, thickness=0.004)
        else:
            scene.remove_by_name("/plan/stalks")
        if q_named is not None:
            if self._ghost is None:
                self._ghost = ViserUrdf(
                    self.server, URDF_PATH, root_node_name="/plan/ghost", mesh_color_override=(0.4, 0.8, 1.0, 0.35)
                )
            self._ghost.update_cfg(np.array([q_named.get(name, 0.0) for name in self._joint_names]))

    def clear_plan(self) -> None:
        # Removing the ghost's root takes all under it (ViserUrdf.remove() would leave its root frames behind).
        self._ghost = None
        for name in ("/plan/ghost", "/plan/plane", "/plan/plane_edge", "/plan/line", "/plan/stalks"):
            self.server.scene.remove_by_name(name)

    # ----------------------------------------------------------------- the base camera's calibration
    def show_calibration_targets(self, targets: list[dict[str, Any]]) -> int:
        """The calibration's ball positions so far (``server.service.ball_target``), coloured by outcome
        (``BALL_COLORS``); none clears them. Returns how many were drawn."""
        placed = [t for t in targets if t.get("p_base_m") is not None]
        if not placed:
            self.server.scene.remove_by_name("/calibration/balls")
            return 0
        points = np.array([t["p_base_m"] for t in placed], np.float32)
        colors = np.array([BALL_COLORS.get(t["outcome"], BALL_COLORS["not seen"]) for t in placed], np.uint8)
        self.server.scene.add_point_cloud(
            "/calibration/balls", points=points, colors=colors, point_size=BALL_MARKER_M, point_shape="circle",
            precision="float32",
        )  # fmt: skip
        return len(points)

    def show_tip_frustum(self, T_base_tip: FloatArray, image: np.ndarray, hfov_rad: float) -> None:
        """The tip camera's frustum at its pose, showing its latest frame."""
        h, w = image.shape[:2]
        vfov = 2 * np.arctan(np.tan(hfov_rad / 2) * h / w)
        wxyz = tuple(vtf.SO3.from_matrix(T_base_tip[:3, :3]).wxyz)
        self.server.scene.add_camera_frustum(
            "/tip_camera", fov=float(vfov), aspect=w / h, scale=0.05, image=image, format="jpeg", jpeg_quality=70,
            wxyz=wxyz, position=tuple(T_base_tip[:3, 3]), color=(255, 255, 255),
        )  # fmt: skip

    def overview(self) -> None:
        for client in self.server.get_clients().values():
            client.camera.position = OVERVIEW_POSITION
            client.camera.look_at = OVERVIEW_LOOK_AT
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.near = VIEWER_NEAR_M

    def focus(self, p_base: FloatArray) -> None:
        """Point every viewer's camera at a point from in front of the row (the robot's side), with what lies within
        ``FOCUS_NEAR_M`` of the camera left out (Overview brings it back)."""
        p = np.asarray(p_base, float)
        for client in self.server.get_clients().values():
            client.camera.position = tuple(p + np.array(FOCUS_OFFSET_M))
            client.camera.look_at = tuple(p)
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.near = FOCUS_NEAR_M

    def show_point_cloud(self, frames: RGBDFrame | list[RGBDFrame], stride: int = POINT_CLOUD_STRIDE) -> int:
        """Coloured points of RGB-D frames (a scan's views) in the base frame, one in each cube of side
        ``cloud_voxel_m``; returns how many were drawn."""
        all_points, all_colors = [], []
        for frame in frames if isinstance(frames, list) else [frames]:
            pts, valid = depth_to_points(frame.intrinsics, frame.depth_m, stride)
            all_colors.append(frame.color[::stride, ::stride].reshape(-1, 3)[valid])
            all_points.append(transform_points(frame.T_base_camera, pts[valid]))
        points, colors = np.concatenate(all_points), np.concatenate(all_colors)
        voxel_m = self.cloud_voxel_m
        keep = np.arange(len(points)) if voxel_m is None else voxel_downsample(points, voxel_m)
        self.server.scene.add_point_cloud(
            "/base_camera/points", points=points[keep].astype(np.float32), colors=colors[keep], point_size=POINT_SIZE_M
        )
        self.cloud_points = len(keep)
        return self.cloud_points

    def show_plants(self, layout: PlantLayout, visible: bool = False) -> None:
        """The simulator's own plant geometry (ground truth), as a layer an operator can toggle."""
        parts: list[trimesh.Trimesh] = []
        for stem in layout.stems:
            seg = np.stack([stem.p0_m, stem.p1_m])
            parts.append(_colored(trimesh.creation.cylinder(radius=stem.radius_m, segment=seg, sections=6), stem.color))
        for berry in layout.berries:
            mesh = trimesh.creation.icosphere(subdivisions=1, radius=berry.radius_m)
            mesh.apply_translation(berry.center_m)
            parts.append(_colored(mesh, berry.color))
        for leaf in layout.leaves:
            for lf in leaf.leaflets:
                n = 10
                ring = [
                    lf.base_m + lf.R @ np.array([lf.length_m / 2 * (1 + np.cos(a)), lf.width_m / 2 * np.sin(a), 0.0])
                    for a in np.linspace(0, 2 * np.pi, n, endpoint=False)
                ]
                verts = np.array([lf.center_m, *ring])
                faces = [[0, 1 + k, 1 + (k + 1) % n] for k in range(n)]
                faces += [[0, 1 + (k + 1) % n, 1 + k] for k in range(n)]
                parts.append(_colored(trimesh.Trimesh(verts, faces, process=False), lf.color))
        merged = trimesh.util.concatenate(parts)
        assert isinstance(merged, trimesh.Trimesh)
        handle = self.server.scene.add_mesh_trimesh("/sim_truth/plants", merged)
        handle.visible = visible


def _colored(mesh: trimesh.Trimesh, rgb: tuple[float, float, float]) -> trimesh.Trimesh:
    color = (np.array([*rgb, 1.0]) * 255).astype(np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile(color, (len(mesh.vertices), 1)))
    return mesh

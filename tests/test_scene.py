"""The 3D scene: its own joint updates put every robot frame where viser's full forward kinematics would; a
plan's nodes come and go."""

from __future__ import annotations

import contextlib
import io
import warnings

import numpy as np
import viser
from viser.extras import ViserUrdf

from robot.description import URDF_PATH
from server.scene import ConsoleScene
from server.settings import Settings


def test_joint_updates_match_viser_forward_kinematics() -> None:
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = ConsoleScene(server, Settings().cloud_voxel_m)
        reference = ViserUrdf(server, URDF_PATH, root_node_name="/reference")
        names = list(reference.get_actuated_joint_names())
        rng = np.random.default_rng(0)
        for _ in range(3):  # several updates: later ones send only what moved
            q = {n: 0.006 if "finger" in n else float(rng.uniform(-0.6, 0.6)) for n in names}
            scene.update_joints(q)
            reference.update_cfg(np.array([q[n] for n in names]))
            ours, theirs = scene.urdf._joint_frames, reference._joint_frames
            assert len(ours) == len(theirs) > 6
            for a, b in zip(ours, theirs, strict=True):
                assert np.allclose(a.position, b.position, atol=1e-9)
                wa, wb = np.asarray(a.wxyz), np.asarray(b.wxyz)
                assert np.allclose(wa, wb, atol=1e-9) or np.allclose(wa, -wb, atol=1e-9)
    finally:
        server.stop()


def test_a_plan_shows_its_plane_line_and_ghost_until_cleared() -> None:
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = ConsoleScene(server, Settings().cloud_voxel_m)
        plan = {
            "status": "proposed",
            "plane_polygon_m": [[0.3, -0.1, 0.2], [0.3, 0.1, 0.2], [0.3, 0.1, 0.5], [0.3, -0.1, 0.5]],
            "approach_line_m": [[0.2, 0.0, 0.3], [0.3, 0.0, 0.35]],
            "stalks_m": [[[0.1, 0.4, 0.5], [0.1, 0.4, 0.535]]],
            "clear_of_stalks": True,
        }
        names = server.scene._handle_from_node_name
        scene.show_plan(plan, dict.fromkeys(scene._joint_names, 0.0))
        assert {"/plan/plane", "/plan/plane_edge", "/plan/line", "/plan/stalks"} <= set(names)
        scene.show_plan({**plan, "stalks_m": None}, None)  # a plan without stalks leaves none from the last
        assert "/plan/stalks" not in names
        scene.show_plan(plan, None)
        assert any(n.startswith("/plan/ghost/") for n in names)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # viser warns when a node is removed twice
            scene.clear_plan()
        assert not [n for n in names if n.startswith("/plan/")]
        scene.show_plan(plan, dict.fromkeys(scene._joint_names, 0.0))  # and a new plan gets a new ghost
        assert any(n.startswith("/plan/ghost/") for n in names)
        scene.clear_plan()
        scene.clear_plan()  # with nothing shown: harmless
    finally:
        server.stop()


def test_the_calibrations_ball_positions_are_drawn_by_outcome_until_cleared() -> None:
    from server.scene import BALL_COLORS

    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = ConsoleScene(server, Settings().cloud_voxel_m)
        targets = [
            {"p_base_m": [0.3, 0.1, 0.5], "outcome": "seen"},
            {"p_base_m": [0.3, 0.2, 0.5], "outcome": "plants"},
            {"p_base_m": None, "outcome": "unreachable"},  # outside the image: nothing to draw
            {"p_base_m": [0.3, 0.3, 0.5], "outcome": "unreachable"},
        ]
        assert scene.show_calibration_targets(targets) == 3
        handle = server.scene._handle_from_node_name["/calibration/balls"]
        assert np.allclose(handle.points, [t["p_base_m"] for t in targets if t["p_base_m"]], atol=1e-6)
        colors = [BALL_COLORS["seen"], BALL_COLORS["plants"], BALL_COLORS["unreachable"]]
        assert np.array_equal(handle.colors, np.array(colors, np.uint8))
        assert scene.show_calibration_targets([]) == 0
        assert "/calibration/balls" not in server.scene._handle_from_node_name
    finally:
        server.stop()


def test_berry_spheres_say_unripe_and_passed_over_apart_from_candidates() -> None:
    from server.scene import PASSED_OVER_COLOR, STATE_COLORS, UNRIPE_COLOR, berry_color

    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = ConsoleScene(server, Settings().cloud_voxel_m)
        berry = {"p_base_m": [0.3, 0.1, 0.5], "ripe": True, "passed_over": False}
        berries = [
            {**berry, "id": "b1", "state": "candidate"},
            {**berry, "id": "b2", "state": "candidate", "ripe": False},
            {**berry, "id": "b3", "state": "candidate", "passed_over": True},
            {**berry, "id": "b4", "state": "selected", "ripe": False},  # the operator's pick shows as picked
            {**berry, "id": "b5", "state": "reached", "passed_over": True},
        ]
        scene.show_berries(berries)
        colors = [tuple(scene._berry_handles[b["id"]].color) for b in berries]
        candidate, selected, reached = (STATE_COLORS[k] for k in ("candidate", "selected", "reached"))
        assert colors == [candidate, UNRIPE_COLOR, PASSED_OVER_COLOR, selected, reached]
        assert len(set(colors)) == 5 and berry_color({"state": "failed"}) == STATE_COLORS["failed"]
        scene.show_berries([{**berries[2], "passed_over": False}])  # a new scan offers it again; the rest are gone
        assert tuple(scene._berry_handles["b3"].color) == STATE_COLORS["candidate"] and len(scene._berry_handles) == 1
    finally:
        server.stop()


def test_pointing_at_a_berry_leaves_out_what_is_near_the_camera_until_the_overview() -> None:
    """Focus puts each viewer's camera in front of the berry with the near plane at ``FOCUS_NEAR_M``: leaves just in
    front of the camera would hide the berry and, as huge points, cost a software renderer 20-40 s a frame (measured
    in headless Chromium; 5-7 s with the plane). Overview gives the close range back."""
    from types import SimpleNamespace

    from server.scene import FOCUS_NEAR_M, FOCUS_OFFSET_M, OVERVIEW_POSITION, VIEWER_NEAR_M

    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = ConsoleScene(server, Settings().cloud_voxel_m)
        viewers = {i: SimpleNamespace(camera=SimpleNamespace(near=VIEWER_NEAR_M)) for i in range(2)}
        server.get_clients = lambda: viewers  # type: ignore[method-assign]
        berry = np.array([0.1, 0.42, 0.63])
        scene.focus(berry)
        for v in viewers.values():
            assert np.allclose(v.camera.position, berry + FOCUS_OFFSET_M) and np.allclose(v.camera.look_at, berry)
            assert v.camera.near == FOCUS_NEAR_M < 0.5 * float(np.linalg.norm(FOCUS_OFFSET_M))  # the berry stays
        scene.overview()
        for v in viewers.values():
            assert v.camera.position == OVERVIEW_POSITION and v.camera.near == VIEWER_NEAR_M
    finally:
        server.stop()

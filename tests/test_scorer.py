"""The simulator's scorer judges from ground truth: berry between the fingers, obstructions, stem contacts."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import pytest

from robot.approach import approach_plane, initial_tip_pose
from robot.kinematics import GRASP_FRAME, TIP_FRAME
from sim.config import get_scene
from sim.plants import Berry
from sim.scorer import grip_space, obstructions, score
from sim.world import HOME_Q, SimWorld


@pytest.fixture
def bare_world() -> Iterator[SimWorld]:
    """A row without leaves, so the gripper can be put around a berry with nothing else in the way."""
    base = get_scene("base")
    scene = replace(base, row=replace(base.row, leaves_per_plant=(0, 0)))
    w = SimWorld(scene, seed=4)
    yield w
    w.close()


def put_gripper_at(world: SimWorld, p_base: np.ndarray, lateral_m: float = 0.0) -> bool:
    """Teleport the arm so that the grasp centre sits at ``p_base`` (shifted along the finger axis)."""
    p_cam = world.T_base_camera_true()[:3, 3]
    plane = approach_plane(p_cam, p_base)
    back = float(world.model.relative({}, TIP_FRAME, GRASP_FRAME)[2, 3])
    target = p_base + plane.normal * lateral_m
    for flipped in (True, False):
        for angle in (0.0, -0.2, 0.2, -0.4):
            r = world.kinematics.ik(initial_tip_pose(plane, target, angle, back, flipped), HOME_Q)
            if r.ok:
                world.teleport(arm_q=r.q)
                return True
    return False


def clear_berry(world: SimWorld) -> Berry:
    space = grip_space(world)
    for b in world.truth.layout.berries:
        if put_gripper_at(world, b.center_m) and not obstructions(world, b.id, space):
            return b
    raise AssertionError("no berry the gripper can surround")


def test_grip_space_comes_from_the_urdf(bare_world: SimWorld) -> None:
    space = grip_space(bare_world)
    assert space.half_gap_m == pytest.approx(0.020)  # 40 mm open gap
    assert space.z_max_m - space.z_min_m == pytest.approx(0.040)  # 40 mm fingers


def test_berry_between_the_fingers_is_a_success(bare_world: SimWorld) -> None:
    berry = clear_berry(bare_world)
    s = score(bare_world, berry.id, since_s=0.0, pipeline_cause=None)
    assert s.success, s.detail
    assert s.final_error_m < 1e-3
    assert s.cause is None


def test_berry_beside_the_fingers_is_not(bare_world: SimWorld) -> None:
    berry = clear_berry(bare_world)
    assert put_gripper_at(bare_world, berry.center_m, lateral_m=0.035)
    s = score(bare_world, berry.id, since_s=0.0, pipeline_cause="occlusion")
    assert not s.success
    assert s.cause in ("occlusion", "wrong_target")  # the pipeline's cause, unless a neighbour is in the grip
    assert s.final_error_m == pytest.approx(0.035, abs=2e-3)


def test_touching_a_stem_is_a_collision(bare_world: SimWorld) -> None:
    berry = clear_berry(bare_world)
    # The rachis this berry hangs from runs just above it: put a finger on it.
    rachis = [s for s in bare_world.truth.layout.stems if s.kind == "peduncle" and s.plant == berry.plant]
    points = [s.p0_m + t * (s.p1_m - s.p0_m) for s in rachis for t in np.linspace(0, 1, 21)]
    p = min(points, key=lambda q: float(np.linalg.norm(q - berry.center_m)))
    assert np.linalg.norm(p - berry.center_m) < 0.05
    assert put_gripper_at(bare_world, p, lateral_m=0.023)
    bare_world.step(2)  # contacts are recorded as the world steps
    result = score(bare_world, berry.id, since_s=0.0, pipeline_cause=None)
    assert not result.success and result.cause == "collision"
    assert "peduncle" in result.detail
    assert "first by finger_" in result.detail and "after selection" in result.detail  # which part, and when
    # Contacts before the target was selected do not count.
    later = score(bare_world, berry.id, since_s=bare_world.time_s + 1.0, pipeline_cause=None)
    assert later.cause != "collision"

"""The simulated world: reproducible, well-formed, and the robot kept to the Lite 6's limits."""

from __future__ import annotations

import numpy as np
import pybullet as pb
import pytest

from perception.camera import Intrinsics
from robot.interfaces import RobotBackend
from robot.limits import LITE6_LIMITS
from sim.backend import make_sim_backend
from sim.config import SCENES, get_scene
from sim.plants import BERRY_GAP_M, Berry, clear_of_berries, grow_row
from sim.scorer import plucked_berry
from sim.snapshot import park_tip_before_berry
from sim.world import SimWorld


@pytest.mark.parametrize("scene", sorted(SCENES))
def test_every_scene_loads_and_steps_without_warnings(scene: str, capfd: pytest.CaptureFixture[str]) -> None:
    with SimWorld(get_scene(scene), seed=5) as world:
        world.step(60)
        assert world.time_s == pytest.approx(60 * world.dt)
    out, err = capfd.readouterr()
    assert "warning" not in (out + err).lower(), out + err


def test_same_seed_same_world() -> None:
    with SimWorld(get_scene("base"), seed=11) as a, SimWorld(get_scene("base"), seed=11) as b:
        ca = [x.center_m for x in a.truth.layout.berries]
        cb = [x.center_m for x in b.truth.layout.berries]
        np.testing.assert_array_equal(np.array(ca), np.array(cb))
        assert [x.ripe for x in a.truth.layout.berries] == [x.ripe for x in b.truth.layout.berries]
        np.testing.assert_array_equal(a.truth.T_camera_error, b.truth.T_camera_error)
    with SimWorld(get_scene("base"), seed=12) as c:
        assert len(c.truth.layout.berries) != len(ca) or not np.allclose(
            np.array([x.center_m for x in c.truth.layout.berries]), np.array(ca)
        )


def test_calyces_are_drawn_on_top_of_berries_without_changing_the_world() -> None:
    import math
    from dataclasses import replace

    from robot.transforms import look_at
    from sim.render import render

    plain = get_scene("base")
    with_calyx = replace(plain, row=replace(plain.row, calyx_probability=1.0))
    K = Intrinsics.from_horizontal_fov(160, 120, math.radians(60))
    seen = []
    for scene in (plain, with_calyx):
        with SimWorld(scene, seed=11) as w:
            berry = w.truth.layout.berries[0]
            body = next(b for b, i in w.truth.berry_bodies.items() if i == berry.id)
            eye = berry.center_m + np.array([0.0, -0.04, 0.06])  # from the front and above: the calyx is on top
            r = render(w.client, look_at(eye, berry.center_m, np.array([0.0, 0.0, 1.0])), K, 0.01, 2.0, scene.lighting)
            centers = np.array([b.center_m for b in w.truth.layout.berries])
            seen.append((centers, w.truth.T_camera_error, r.body == body))
    (c0, e0, fruit0), (c1, e1, fruit1) = seen
    np.testing.assert_array_equal(c0, c1)  # the same layout and calibration error: only the drawing differs
    np.testing.assert_array_equal(e0, e1)
    assert fruit1.sum() < 0.97 * fruit0.sum()  # sepals cover part of the fruit
    assert not (fruit1 & ~fruit0).any()


def test_berries_in_range_and_placements(world: SimWorld) -> None:
    cam = world.T_base_camera_true()[:3, 3]
    berries = world.truth.layout.berries
    assert {b.placement for b in berries} <= {"periphery", "canopy"}
    for b in berries:
        assert 0.009 <= b.radius_m <= 0.0166  # 2-3 cm fruit (with +-10 % per berry)
    # Fruit of the plant in front of the camera sits 30-45 cm away, give or take the truss's spread.
    middle = [b for b in berries if b.plant == 1]
    assert middle
    d = np.array([np.linalg.norm(b.center_m - cam) for b in middle])
    assert np.all((d > 0.25) & (d < 0.52)), d


def test_periphery_share_over_many_seeds() -> None:
    counts = {"periphery": 0, "canopy": 0}
    for seed in range(6):
        with SimWorld(get_scene("base"), seed=seed) as w:
            for b in w.truth.layout.berries:
                counts[b.placement] += 1
    share = counts["periphery"] / sum(counts.values())
    assert 0.4 < share < 0.8, counts


def _run(world: SimWorld, seconds: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    qs, qds, tcp = [], [], []
    for _ in range(int(seconds / world.dt)):
        world.step()
        qs.append(world.arm.joints.q.copy())
        qds.append(world.arm.joints.qd.copy())
        tcp.append(world.kinematics.fk(world.arm.joints.q)[:3, 3])
    return np.array(qs), np.array(qds), np.array(tcp)


def test_joint_motion_within_speed_acceleration_and_tcp_limits(world: SimWorld) -> None:
    goal = np.array([0.2, 0.9, 1.6, 0.5, 0.4, -0.8])
    world.arm.move_to(goal)
    qs, qds, tcp = _run(world, 4.0)
    vmax = world.model.velocity_limits([f"joint{i}" for i in range(1, 7)])
    assert np.all(np.abs(qds) <= vmax + 1e-9)
    acc = np.diff(qds, axis=0) / world.dt
    assert np.all(np.abs(acc) <= LITE6_LIMITS.joint_acceleration_rad_s2 * 1.001)
    speed = np.linalg.norm(np.diff(tcp, axis=0), axis=1) / world.dt
    assert speed.max() <= LITE6_LIMITS.tcp_speed_m_s * 1.02
    np.testing.assert_allclose(qs[-1], goal, atol=1e-9)
    # No teleporting: every step moves a bounded amount.
    assert np.abs(np.diff(qs, axis=0)).max() <= vmax.max() * world.dt + 1e-9


def test_velocity_command_stops_at_joint_limit(world: SimWorld) -> None:
    joints = world.arm.joints
    qd = np.zeros(6)
    qd[4] = 3.0  # drive joint5 into its upper limit
    for _ in range(int(3.0 / world.dt)):
        joints.set_velocity(qd)  # keep the watchdog fed
        world.step()
        assert np.all(joints.q <= joints.upper + 1e-12) and np.all(joints.q >= joints.lower - 1e-12)
        assert np.all(np.abs(joints.qd) <= joints.max_velocity + 1e-9)
    assert joints.q[4] == pytest.approx(joints.upper[4], abs=1e-3)
    assert abs(joints.qd[4]) < 1e-6
    assert joints.limit_hits > 0


def test_tip_twist_moves_along_the_tip_axis(world: SimWorld) -> None:
    T0 = world.kinematics.fk(world.arm.joints.q)
    for _ in range(int(0.5 / world.dt)):
        world.arm.set_tip_twist(np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.0]))
        world.step()
    d = world.kinematics.fk(world.arm.joints.q)[:3, 3] - T0[:3, 3]
    along = float(d @ T0[:3, 2])
    assert 0.045 < along <= 0.05 + 1e-9  # 0.1 m/s for 0.5 s, less the acceleration ramp
    assert np.linalg.norm(d - along * T0[:3, 2]) < 1e-3


def test_tip_twist_is_capped_by_tcp_and_joint_speed(world: SimWorld) -> None:
    prev = world.kinematics.fk(world.arm.joints.q)[:3, 3]
    for _ in range(int(0.5 / world.dt)):
        world.arm.set_tip_twist(np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0]))  # asks for 2 m/s
        world.step()
        p = world.kinematics.fk(world.arm.joints.q)[:3, 3]
        assert np.linalg.norm(p - prev) / world.dt <= LITE6_LIMITS.tcp_speed_m_s * 1.01
        assert np.all(np.abs(world.arm.joints.qd) <= world.arm.joints.max_velocity + 1e-9)
        prev = p


def test_stop_halts_and_watchdog_expires(world: SimWorld) -> None:
    world.arm.set_tip_twist(np.array([0.0, 0.0, 0.2, 0.0, 0.0, 0.0]))
    world.advance(0.2)
    world.arm.stop()
    world.advance(0.3)
    assert not world.arm.joints.moving
    world.arm.set_tip_twist(np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.0]))
    world.advance(1.0)  # no new command: the watchdog brakes the arm
    assert not world.arm.joints.moving


def test_contact_with_a_stem_is_reported(world: SimWorld) -> None:
    # Drive the gripper straight at the middle plant's main stem.
    stem = next(s for s in world.truth.layout.stems if s.kind == "main" and s.p0_m[0] > -0.3)
    target = stem.p0_m + (stem.p1_m - stem.p0_m) * (0.55 / np.linalg.norm(stem.p1_m - stem.p0_m))
    from robot.transforms import look_at

    tip_start = target + np.array([0.0, -0.12, 0.0])
    result = world.kinematics.ik(look_at(tip_start, target, np.array([0.0, 0.0, 1.0])), q_seed=world.arm.joints.q)
    assert result.ok, result.detail
    world.arm.move_to(result.q)
    world.advance(6.0)
    for _ in range(int(1.0 / world.dt)):
        world.arm.set_tip_twist(np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.0]))
        world.step()
    kinds = {c.kind for c in world.contacts}
    assert kinds & {"main", "peduncle", "petiole", "pedicel", "leaf", "berry"}, kinds


def test_nearest_stem_is_the_closest_axis_of_the_plant(world: SimWorld) -> None:
    from sim.plants import distance_to_segment

    rng = np.random.default_rng(3)
    body = next(b for b, kind in world.truth.kinds.items() if kind == "stem")
    stems = world.stems_of(body)
    for stem in stems[:: max(1, len(stems) // 25)]:
        p = stem.p0_m + rng.uniform() * (stem.p1_m - stem.p0_m) + rng.normal(0.0, 0.003, 3)
        assert world.nearest_stem(body, p) is min(stems, key=lambda s: distance_to_segment(p, s.p0_m, s.p1_m))
    # On an axis, that stem itself.
    assert world.nearest_stem(body, (stems[0].p0_m + stems[0].p1_m) / 2) is stems[0]


def test_old_contacts_are_dropped_in_a_long_session(world: SimWorld, monkeypatch: pytest.MonkeyPatch) -> None:
    import sim.world as sim_world
    from sim.world import CONTACT_HORIZON_S, Contact

    monkeypatch.setattr(sim_world, "CONTACT_PRUNE_AT", 10)
    start = world.time_s
    old = [Contact(start - CONTACT_HORIZON_S - 1.0 + 0.01 * i, "link6", "leaf", "leaf:1", 0.1) for i in range(8)]
    recent = [Contact(start - 1.0 + 0.01 * i, "link6", "leaf", "leaf:1", 0.1) for i in range(5)]
    world.contacts[:] = old + recent
    world._record_contacts()
    assert world.contacts[: len(recent)] == recent  # the old ones are gone, the recent ones kept in order
    assert all(c.time_s >= start - CONTACT_HORIZON_S for c in world.contacts)


def test_a_sleeping_leaf_wakes_when_the_gripper_pushes_it(world: SimWorld) -> None:
    # Resting leaves fall asleep (the physics skips them); the robot's touch must still be seen and move them.
    import pybullet as pb

    from robot.transforms import look_at

    world.advance(3.0)  # long enough for Bullet to put resting leaves to sleep
    leaflets = [
        (body, lf)
        for body, leaf in zip(world._leaf_bodies, world.truth.layout.leaves, strict=True)
        for lf in leaf.leaflets
    ]
    up = np.array([0.0, 0.0, 1.0])
    poses = np.array([look_at(lf.center_m + np.array([0.0, -0.10, 0.0]), lf.center_m, up) for _, lf in leaflets])
    solved = world.kinematics.ik_many(poses, world.arm.joints.q)  # all leaflets at once (one by one: about 45 s)
    reach = [(float(lf.center_m[1]), body, r.q) for (body, lf), r in zip(leaflets, solved, strict=True) if r.ok]
    assert reach, "no leaflet in reach of the arm in this layout"
    _, body, q = min(reach, key=lambda r: r[0])
    p0 = np.asarray(pb.getBasePositionAndOrientation(body, physicsClientId=world.client)[0])
    world.arm.move_to(q)
    world.advance(6.0)
    for _ in range(int(1.5 / world.dt)):
        world.arm.set_tip_twist(np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.0]))
        world.step()
    world.advance(0.5)
    p1 = np.asarray(pb.getBasePositionAndOrientation(body, physicsClientId=world.client)[0])
    assert any(c.kind == "leaf" for c in world.contacts)
    assert np.linalg.norm(p1 - p0) > 1e-3  # pushed aside, not passed through


def test_hiding_leaves_outside_the_view_leaves_the_tip_image_unchanged(world: SimWorld) -> None:
    from sim.render import render

    cfg = world.scene.tip_camera
    K = Intrinsics.from_horizontal_fov(cfg.width_px, cfg.height_px, np.radians(cfg.hfov_deg))
    T = world.T_base_frame("tip_camera_optical")
    plain = render(world.client, T, K, cfg.near_m, cfg.far_m, world.scene.lighting)
    with world.leaves_outside_hidden(T, K, cfg.near_m, cfg.far_m) as n_hidden:
        culled = render(world.client, T, K, cfg.near_m, cfg.far_m, world.scene.lighting)
    after = render(world.client, T, K, cfg.near_m, cfg.far_m, world.scene.lighting)
    assert n_hidden > 0  # the test means something: some leaves were out of view
    assert np.array_equal(plain.rgb, culled.rgb) and np.array_equal(plain.body, culled.body)
    assert np.array_equal(plain.rgb, after.rgb)  # colours restored


def _close_fingers(backend: RobotBackend, world: SimWorld) -> None:
    backend.arm.close_gripper()
    for _ in range(480):
        world.step()
        if backend.arm.gripper_closed():
            return
    pytest.fail("the fingers did not close")


def test_a_clean_grasp_plucks_the_berry_and_the_open_fingers_drop_it_out_of_the_world() -> None:
    backend, world = make_sim_backend("base", seed=1)
    try:
        _close_fingers(backend, world)  # at the rest pose: nothing between the fingers, nothing held
        assert world.held_berry() is None
        backend.arm.open_gripper()
        world.advance(0.3)
        berry_id = park_tip_before_berry(world, distance_m=0.03)  # the grasp centre is 3 cm before the tip camera
        assert berry_id is not None and plucked_berry(world) == berry_id
        _close_fingers(backend, world)
        assert world.held_berry() == berry_id
        body = next(b for b, name in world.truth.berry_bodies.items() if name == berry_id)
        q = world.arm.joints.q.copy()
        q[0] -= 0.3
        backend.arm.move_to_joints(q)
        world.advance(2.0)
        p_berry = np.array(pb.getBasePositionAndOrientation(body, physicsClientId=world.client)[0])
        grasp = world.T_base_frame("grasp_center")[:3, 3]
        assert np.linalg.norm(p_berry - world.truth.layout.berry(berry_id).center_m) > 0.05  # off the plant ...
        assert np.linalg.norm(p_berry - grasp) < 0.01  # ... and still between the fingers
        backend.arm.open_gripper()
        assert world.truth.picked == [berry_id] and berry_id not in world.truth.berry_bodies.values()
        assert world.held_berry() is None
        world.advance(0.3)  # the world steps on without it
    finally:
        world.close()


def test_no_two_berries_of_a_row_share_space() -> None:
    """Trusses are sampled independently; where two would grow fruit into each other, the later fruit is moved
    aside to touch, not enter (sim/plants.py). Before that, 57 of 120 harvest worlds held such a pair."""
    cam = np.array([0.0, 0.0, 0.45])
    pushed = 0
    for seed in range(40):
        layout = grow_row(get_scene("base").row, cam, np.random.default_rng(seed))
        c = np.array([b.center_m for b in layout.berries])
        r = np.array([b.radius_m for b in layout.berries])
        gap = np.linalg.norm(c[:, None] - c[None], axis=-1) - r[:, None] - r[None]
        np.fill_diagonal(gap, np.inf)
        assert gap.min() >= -1e-9, (seed, gap.min())
        pushed += int(np.sum(np.isclose(gap, BERRY_GAP_M, atol=1e-7)) // 2)
    assert pushed > 0  # the rule was exercised, not vacuous


def test_a_berry_grown_into_another_is_pushed_out_along_their_centres() -> None:
    other = Berry("a", np.array([0.0, 0.0, 0.5]), 0.012, True, (1.0, 0.0, 0.0), "periphery", 0, 0)
    away = np.array([1.0, 0.0, 0.0])
    p = clear_of_berries(np.array([0.0, 0.01, 0.5]), 0.010, [other], away)
    assert p is not None
    np.testing.assert_allclose(p, [0.0, 0.022 + BERRY_GAP_M, 0.5])
    free = np.array([0.1, 0.0, 0.5])
    assert clear_of_berries(free, 0.010, [other], away) is free  # untouched when clear
    coincident = clear_of_berries(other.center_m.copy(), 0.010, [other], away)
    assert coincident is not None
    np.testing.assert_allclose(coincident, [0.022 + BERRY_GAP_M, 0.0, 0.5])
    # Squeezed between two fruit on either side with no room: not grown.
    left = Berry("l", np.array([-0.0125, 0.0, 0.5]), 0.012, True, (1.0, 0.0, 0.0), "periphery", 0, 0)
    right = Berry("r", np.array([0.0125, 0.0, 0.5]), 0.012, True, (1.0, 0.0, 0.0), "periphery", 0, 0)
    assert clear_of_berries(np.array([0.0, 0.0, 0.5]), 0.010, [left, right], np.array([1.0, 0.0, 0.0]), 3) is None

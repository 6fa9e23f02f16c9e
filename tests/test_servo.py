"""The servo controller in a closed loop with a simulated camera: centre, advance, re-centre, creep, stop."""

from __future__ import annotations

import math

import numpy as np

from perception.detection import Detection
from robot.servo import Expectation, Servo, ServoConfig, ServoPhase, is_known_neighbour, reacquire

W, H, F = 320, 240, 134.0


def view(p_cam: np.ndarray, radius: float = 0.0125, label: str = "ripe") -> Detection | None:
    """The box a perfect detector gives for a sphere at ``p_cam`` in the camera frame."""
    if p_cam[2] <= radius:
        return None
    u, v = F * p_cam[0] / p_cam[2] + W / 2, F * p_cam[1] / p_cam[2] + H / 2
    r = F * radius / math.sqrt(p_cam[2] ** 2 - radius**2)
    return Detection(u - r, v - r, u + r, v + r, 0.9, label)


def run(servo: Servo, p0: np.ndarray, hidden=lambda t: False, others=(), steps: int = 900, radius: float = 0.0125):  # type: ignore[no-untyped-def]
    """Integrate the commanded twist (translation only): the berry moves opposite to the camera."""
    p = p0.astype(float).copy()
    phases = []
    dt = 1 / 30
    for k in range(steps):
        t = k * dt
        det = view(p, radius)
        dets = [] if det is None or hidden(t) else [det]
        dets += [d for d in (view(p + o) for o in others) if d is not None]
        cmd = servo.step(dets, W, H, dt)
        phases.append(cmd.phase)
        if servo.finished:
            break
        p -= cmd.twist_tip[:3] * dt
    return p, phases


def test_centres_first_then_advances_and_stops_with_the_berry_between_the_fingers() -> None:
    servo = Servo(ServoConfig(), focal_px=F)
    p, phases = run(servo, np.array([0.03, -0.02, 0.10]))
    assert phases[0] == ServoPhase.CENTER
    first_advance = phases.index(ServoPhase.ADVANCE)
    assert all(ph == ServoPhase.CENTER for ph in phases[:first_advance])
    assert phases[-1] == ServoPhase.REACHED
    assert abs(p[0]) < 0.004 and abs(p[1]) < 0.004
    assert 0.025 < p[2] < 0.045  # ~33 mm ahead of the camera: mid-finger


def test_recentres_when_the_berry_drifts() -> None:
    servo = Servo(ServoConfig(), focal_px=F)
    p = np.array([0.0, 0.0, 0.12])
    for _ in range(30):  # centred: advancing
        cmd = servo.step([view(p)], W, H, 1 / 30)  # type: ignore[list-item]
        p -= cmd.twist_tip[:3] / 30
    assert servo.phase == ServoPhase.ADVANCE
    recentring = []
    for _ in range(15):  # the plant sways sideways, 12 cm/s
        p[0] += 0.004
        cmd = servo.step([view(p)], W, H, 1 / 30)  # type: ignore[list-item]
        p -= cmd.twist_tip[:3] / 30
        if servo.phase == ServoPhase.CENTER:
            recentring.append(cmd)
    assert recentring, "never went back to centring"
    assert all(c.twist_tip[2] == 0.0 and c.twist_tip[0] > 0 for c in recentring)


def test_creeps_when_occluded_and_gives_up_after_the_timeout() -> None:
    cfg = ServoConfig()
    servo = Servo(cfg, focal_px=F)
    _p, phases = run(servo, np.array([0.0, 0.0, 0.15]), hidden=lambda t: t > 0.5)
    assert ServoPhase.CREEP in phases
    assert phases[-1] == ServoPhase.LOST
    creeping = phases.count(ServoPhase.CREEP)
    assert abs(creeping / 30 - cfg.creep_timeout_s) < 0.1


def test_a_berry_lost_when_already_close_counts_as_reached() -> None:
    servo = Servo(ServoConfig(), focal_px=F)
    # Hide it once it looks big (the detector often misses fruit that fills the view).
    state = {"hide": False}

    def hidden(t: float) -> bool:
        return state["hide"] or (servo.last_fraction > 0.25 and state.update(hide=True) is None)

    _, phases = run(servo, np.array([0.0, 0.0, 0.10]), hidden=hidden)
    assert phases[-1] == ServoPhase.REACHED


def test_the_detection_nearest_the_centre_wins_and_a_neighbour_does_not_capture_the_track() -> None:
    servo = Servo(ServoConfig(), focal_px=F)
    p, phases = run(servo, np.array([0.004, 0.0, 0.10]), others=[np.array([0.035, 0.0, 0.0])])
    assert phases[-1] == ServoPhase.REACHED
    assert abs(p[0]) < 0.004  # ended on the central berry, not its neighbour


def test_a_weak_frame_of_the_tracked_berry_does_not_hand_the_track_to_a_smaller_neighbour() -> None:
    """The tracked berry scores under ``min_score`` for a third of a second (a close berry in bright light scores
    near it) while a berry 10 cm behind lies within the gate. Either rule keeps the track: the berry's own weak
    detections count while they overlap the last one (``keep_score``), and a detection under half the tracked
    box's size is not the tracked berry (``track_min_size``). Without both the servo follows the neighbour."""
    behind = np.array([0.02, 0.0, 0.10])

    def approach(cfg: ServoConfig) -> tuple[np.ndarray, Servo]:
        servo = Servo(cfg, focal_px=F)
        p = np.array([0.0, 0.0, 0.08])
        for k in range(900):
            det, other = view(p), view(p + behind)
            weak = 0.3 < k / 30 < 0.65
            dets = [] if other is None else [other]
            if det is not None:
                dets.append(Detection(det.x1_px, det.y1_px, det.x2_px, det.y2_px, 0.2 if weak else 0.9, "ripe"))
            cmd = servo.step(dets, W, H, 1 / 30)
            if servo.finished:
                break
            p -= cmd.twist_tip[:3] / 30
        return p, servo

    for cfg in (ServoConfig(), ServoConfig(keep_score=0.3), ServoConfig(track_min_size=0.0)):
        p, servo = approach(cfg)
        assert servo.phase == ServoPhase.REACHED and abs(p[0]) < 0.004 and 0.025 < p[2] < 0.045
    p, servo = approach(ServoConfig(keep_score=0.3, track_min_size=0.0))
    assert abs((p + behind)[0]) < 0.004  # centred on the neighbour instead


def test_a_measured_diameter_makes_small_and_large_berries_stop_at_the_same_distance() -> None:
    sized = ServoConfig(measured_diameter_range_m=(0.018, 0.032))
    typical_only = ServoConfig(measured_diameter_range_m=None)
    stops = {}
    for config in (typical_only, sized):
        for radius in (0.010, 0.015):
            servo = Servo(config, focal_px=F, diameter_m=2 * radius)
            p, phases = run(servo, np.array([0.0, 0.0, 0.12]), radius=radius)
            assert phases[-1] == ServoPhase.REACHED
            stops[(config.measured_diameter_range_m is not None, radius)] = float(p[2])
    assert abs(stops[(True, 0.010)] - stops[(True, 0.015)]) < 0.004
    assert abs(stops[(False, 0.010)] - stops[(False, 0.015)]) > 0.01  # the typical size alone cannot


def test_a_berry_whose_image_jumped_while_hidden_is_found_again_near_its_expected_place() -> None:
    """Hidden behind a leaf for a few frames, the berry reappears 40 px from where it was tracked (the view
    shifted as the leaf was pushed aside): the track gate alone rejects it; near where its estimate projects
    it is taken again, and a detection far from that place is not."""
    first = Detection(150, 110, 170, 130, 0.9, "ripe")  # tracked at (160, 120), 20 px
    moved = Detection(190, 110, 210, 130, 0.9, "ripe")  # reappears at (200, 120)

    def lost_then(expected: Expectation | None, seen: Detection) -> ServoPhase:
        servo = Servo(ServoConfig(), focal_px=F)
        servo.lock(first)
        servo.step([first], W, H, 1 / 30)
        for _ in range(5):
            assert servo.step([], W, H, 1 / 30).phase == ServoPhase.CREEP
        return servo.step([seen], W, H, 1 / 30, expected=expected).phase

    assert lost_then(None, moved) == ServoPhase.CREEP  # the gate: 0.6 x 20 px
    assert lost_then(Expectation((196.0, 122.0), 12.0), moved) != ServoPhase.CREEP
    assert lost_then(Expectation((120.0, 122.0), 12.0), moved) == ServoPhase.CREEP  # far from where it should be
    assert reacquire([first, moved], Expectation((196.0, 122.0), 50.0)) is moved  # the nearest of several


def _box_at(u: float, v: float, half: float = 12.0) -> Detection:
    return Detection(u - half, v - half, u + half, v + half, 0.9, "ripe")


def test_a_detection_on_a_scanned_neighbour_is_not_the_target() -> None:
    target = Expectation((160.0, 120.0), 20.0)
    neighbour = Expectation((230.0, 120.0), 18.0)
    assert is_known_neighbour(_box_at(228.0, 118.0), target, [neighbour])  # sits on the neighbour
    assert not is_known_neighbour(_box_at(165.0, 121.0), target, [neighbour])  # sits on the target
    assert not is_known_neighbour(_box_at(200.0, 60.0), target, [neighbour])  # on neither: may be the target
    assert not is_known_neighbour(_box_at(228.0, 118.0), target, [])  # no neighbour known


def test_a_neighbour_along_the_line_of_sight_is_left_out() -> None:
    """A berry behind the target projects onto it: the image cannot tell which detection is which."""
    target = Expectation((160.0, 120.0), 20.0)
    behind = Expectation((172.0, 124.0), 14.0)
    assert not is_known_neighbour(_box_at(172.0, 124.0), target, [behind])


def test_the_nearer_projection_wins_when_a_detection_lies_between() -> None:
    """With the target's estimate far off (corrupted depth), a detection is the neighbour only if nearer to it."""
    target = Expectation((60.0, 60.0), 15.0)
    neighbour = Expectation((200.0, 150.0), 30.0)
    assert is_known_neighbour(_box_at(190.0, 140.0), target, [neighbour])
    assert not is_known_neighbour(_box_at(175.0, 125.0), target, [neighbour])  # outside the neighbour's radius

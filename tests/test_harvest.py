"""A short end-to-end trial on the simulated robot, and the experiment runner's output format."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from perception.learned import LearnedDetector
from robot.base_calibration import BaseCalibrationConfig
from robot.events import Event
from robot.outcomes import CAUSES
from sim.backend import SimTipCamera
from sim.harvest import (
    SCENARIOS,
    HarvestConfig,
    Harvester,
    get_scenario,
    placements_for,
    run_experiment,
    target_noise,
)


def test_placements_follow_the_papers_split() -> None:
    p = placements_for(40, seed=1)
    assert p.count("periphery") == 24 and p.count("canopy") == 16
    assert placements_for(40, seed=1) == p  # seeded


def test_unknown_scenario_names_the_known_ones() -> None:
    with pytest.raises(ValueError, match="base_depth_only"):
        get_scenario("nope")
    assert {"base", "base_depth_only", "corrupted_depth"} <= set(SCENARIOS)


def test_depth_only_noise_is_the_per_axis_noise_along_the_line_of_sight() -> None:
    """``corrupted_depth_ray`` keeps the per-axis draw's component along the camera's ray to the berry: parallel
    to the ray, the same draws (so its trials compare one by one with ``corrupted_depth``'s), 7.5 cm of spread."""
    camera, berry = np.array([0.05, 0.02, 0.6]), np.array([0.35, 0.45, 0.5])
    ray = (berry - camera) / np.linalg.norm(berry - camera)
    along = []
    for i in range(2000):
        full = target_noise(np.random.default_rng(i), 0.075, berry)
        depth = target_noise(np.random.default_rng(i), 0.075, berry, camera)
        assert np.allclose(np.cross(depth, ray), 0.0, atol=1e-12)  # on the line of sight
        assert float(depth @ ray) == pytest.approx(float(full @ ray))
        along.append(float(depth @ ray))
    assert np.std(along) == pytest.approx(0.075, rel=0.06) and abs(np.mean(along)) < 0.006
    assert SCENARIOS["corrupted_depth_ray"].noise_along_ray and not SCENARIOS["corrupted_depth"].noise_along_ray
    assert SCENARIOS["corrupted_depth_ray"].target_noise_std_m == SCENARIOS["corrupted_depth"].target_noise_std_m


@pytest.mark.slow
def test_two_trials_end_to_end_write_results(tmp_path: Path) -> None:
    events: list[Event] = []
    result = run_experiment("base", trials=2, seed=1, out=tmp_path, progress=False, on_event=events.append)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["scenario"] == "base"
    assert len(on_disk["trials"]) == 2
    for t in on_disk["trials"]:
        assert set(t) >= {"berry_id", "placement", "success", "time_to_reach_s", "failure_cause", "final_error_m"}
        assert t["placement"] in ("periphery", "canopy")
        assert t["success"] == (t["failure_cause"] is None)
        assert t["failure_cause"] is None or t["failure_cause"] in CAUSES
        if t["success"]:
            assert t["final_error_m"] < 0.02 and 0 < t["time_to_reach_s"] < 45
        assert t["wall_s"] > 0 and t["sim_s"] > 0
        assert t["plan_detail"].startswith("angle ")  # the candidate the executed plan took
        assert not t["pipeline_cause"] or t["pipeline_detail"]  # a stop says why
    s = on_disk["summary"]
    assert s["trials"] == 2 and 0.0 <= s["success_rate"] <= 1.0
    assert sum(s["failures"].values()) == sum(not t["success"] for t in on_disk["trials"])
    assert result["summary"] == s
    # The tap heard both trials: one outcome each, and a servo event for every servo frame they counted.
    kinds = [e.kind for e in events]
    assert kinds[0] == "state" and kinds.count("outcome") == 2 and "berries" in kinds
    assert kinds.count("servo") == sum(t["servo_frames"] for t in on_disk["trials"]) > 0


@pytest.mark.slow
def test_a_row_can_calibrate_its_base_camera_before_the_scan(tmp_path: Path) -> None:
    """Four views of the ball, three points each, then one trial without the tip camera: the record says how the
    fit went, and the berry's estimate lands within a few millimetres (seed 1's first row is off by about 1 cm
    uncalibrated, ``bench/localization.py --calibration-error``)."""
    short = BaseCalibrationConfig(
        views_rad=((0.0, 0.30), (0.45, 0.30), (0.45, -0.15), (0.0, -0.15)),
        image_points=BaseCalibrationConfig().image_points[:3],
    )
    cfg = HarvestConfig(base_calibration=short)
    result = run_experiment("base_depth_only", trials=1, seed=1, out=tmp_path, progress=False, cfg=cfg)
    assert result["calibrate_base_camera"] is True
    (trial,) = result["trials"]
    assert re.fullmatch(r"residual [\d.]+ mm on \d+ views of the ball", trial["base_calibration"])
    assert trial["selected_estimate_error_m"] < 0.005


@pytest.mark.slow
def test_the_harvester_shows_its_row_to_benches_while_a_trial_runs() -> None:
    """``bench/servo_targets.py`` reads the simulator's segmentation of the frame each servo event reports: the row's
    backend and world are there while the trial runs, the tip camera's latest frame is the one the servo used (the
    tracked box sits on the target berry in it), and the row is gone once the trial ends."""
    harvester = Harvester(get_scenario("base"), LearnedDetector(), LearnedDetector.for_tip_camera())
    under_box: list[str | None] = []

    def on_event(event: Event) -> None:
        if event.kind != "servo" or event.data.get("target") is None:
            return
        assert harvester.current_row is not None
        backend, world = harvester.current_row
        assert isinstance(backend.tip_camera, SimTipCamera)
        _, render = backend.tip_camera.latest_with_render()
        x1, y1, x2, y2 = event.data["target"][:4]
        u = int(np.clip((x1 + x2) / 2, 0, render.body.shape[1] - 1))
        v = int(np.clip((y1 + y2) / 2, 0, render.body.shape[0] - 1))
        under_box.append(world.truth.berry_bodies.get(int(render.body[v, u])))

    harvester.on_event = on_event
    record = harvester.run_trial(seed=1, index=0, placement=placements_for(40, seed=1)[0])
    assert harvester.current_row is None
    assert record.success and len(under_box) == record.servo_frames > 0
    assert under_box.count(record.berry_id) >= 0.9 * len(under_box)


@pytest.mark.slow
def test_several_targets_in_one_row_retreat_between_them(tmp_path: Path) -> None:
    """Three trials, two rows: the first row serves two distinct targets with a retreat to the ready pose between
    them; the second, what is left. With one target per row the first trial is the same as on its own."""
    result = run_experiment("base", trials=3, seed=1, out=tmp_path, progress=False, targets_per_row=2)
    trials = result["trials"]
    assert [t["row"] for t in trials] == [0, 0, 1]
    first, second, third = trials
    assert first["world_seed"] == second["world_seed"] != third["world_seed"]
    assert first["berry_id"] != second["berry_id"]
    assert first["retreat"] == "ready", first["retreat"]  # a retreat from this trial's end reached the ready pose
    assert second["retreat"] is not None  # every trial of a row retreats, the last one too ...
    assert third["retreat"] is None and third["picked"] is None  # ... but a row of one is a plain trial
    for t in (first, second):  # a clean grasp is plucked and dropped in the bin at the ready pose
        assert isinstance(t["picked"], bool) and (t["picked"] or not t["success"])
    assert isinstance(first["retreat_stem_contacts"], int) and first["retreat_stem_contacts"] >= 0
    assert second["sim_s"] > 0 and second["wall_s"] > 0
    assert second["time_to_reach_s"] is None or second["time_to_reach_s"] > 0
    s = result["summary"]
    assert s["targets_per_row"] == 2 and s["retreats"]["attempted"] == 2 and s["retreats"]["reached_ready"] >= 1
    assert s["retreats"]["picked"] == first["picked"] + second["picked"]
    alone = run_experiment("base", trials=1, seed=1, out=None, progress=False)["trials"][0]
    for key in ("berry_id", "success", "failure_cause", "time_to_reach_s", "world_seed"):
        assert alone[key] == first[key], key
    with pytest.raises(ValueError, match="targets_per_row"):
        run_experiment("base", trials=1, seed=1, out=None, progress=False, targets_per_row=0)


def test_no_retreat_after_a_trial_that_never_moved_the_arm() -> None:
    """The scan missed the target (a detection failure): the pipeline is still selecting, the arm at rest."""
    from types import SimpleNamespace

    from robot.states import State
    from sim.harvest import Harvester, TrialRecord

    record = TrialRecord("b", "canopy", False, None, "detection_failure", 0.1)
    idle = SimpleNamespace(state=State.SELECT, retreat=lambda: pytest.fail("retreated from SELECT"))
    Harvester._retreat(idle, None, record)  # type: ignore[arg-type]
    assert record.retreat is None and record.retreat_stem_contacts == 0

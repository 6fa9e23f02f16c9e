"""A short end-to-end trial on the simulated robot, and the experiment runner's output format."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from robot.outcomes import CAUSES
from sim.harvest import SCENARIOS, get_scenario, placements_for, run_experiment


def test_placements_follow_the_papers_split() -> None:
    p = placements_for(40, seed=1)
    assert p.count("periphery") == 24 and p.count("canopy") == 16
    assert placements_for(40, seed=1) == p  # seeded


def test_unknown_scenario_names_the_known_ones() -> None:
    with pytest.raises(ValueError, match="base_depth_only"):
        get_scenario("nope")
    assert {"base", "base_depth_only", "corrupted_depth"} <= set(SCENARIOS)


@pytest.mark.slow
def test_two_trials_end_to_end_write_results(tmp_path: Path) -> None:
    result = run_experiment("base", trials=2, seed=1, out=tmp_path, progress=False)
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
    s = on_disk["summary"]
    assert s["trials"] == 2 and 0.0 <= s["success_rate"] <= 1.0
    assert sum(s["failures"].values()) == sum(not t["success"] for t in on_disk["trials"])
    assert result["summary"] == s

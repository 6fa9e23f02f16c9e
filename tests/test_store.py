"""The trial store on its own: a store made by an older schema opens and gains the newer columns, nothing lost; a
full disk refuses writes with the reason, nothing lost either."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from server.store import StorageError, Store
from tests.doubles import FullDisk


def test_a_store_made_before_the_calibration_column_keeps_its_trials_and_gains_it(tmp_path: Path) -> None:
    db = sqlite3.connect(tmp_path / "detect2grasp.sqlite")
    db.executescript(
        """
        CREATE TABLE runs (id INTEGER PRIMARY KEY AUTOINCREMENT, started_at TEXT NOT NULL, backend TEXT NOT NULL,
            scene TEXT NOT NULL, seed INTEGER NOT NULL);
        CREATE TABLE trials (id INTEGER PRIMARY KEY AUTOINCREMENT, run_id INTEGER NOT NULL REFERENCES runs(id),
            berry_id TEXT NOT NULL, plan_id TEXT NOT NULL, scene TEXT NOT NULL, status TEXT NOT NULL,
            started_at TEXT NOT NULL, finished_at TEXT, time_to_reach_s REAL, final_error_m REAL, detail TEXT);
        INSERT INTO runs VALUES (1, '2026-12-15T00:00:00', 'sim', 'base', 1);
        INSERT INTO trials VALUES (1, 1, 'b3', 'p1', 'base', 'succeeded', '2026-12-15T00:00:01',
            '2026-12-15T00:00:05', 3.2, 0.004, 'grasped');
        """
    )
    db.commit()
    db.close()
    store = Store(tmp_path)
    old = store.trial(1)
    assert (old["berry_id"], old["status"], old["time_to_reach_s"]) == ("b3", "succeeded", 3.2)
    assert old["base_calibration"] is None
    calibration = {"file": "data/base_camera.json", "rms_m": 0.0005, "n_used": 23, "pan_offset_rad": -0.016}
    new = store.start_trial(1, "b4", "p2", "base", base_calibration=calibration)
    assert store.trial(new)["base_calibration"] == calibration
    assert Store(tmp_path).trial(new)["base_calibration"] == calibration  # opening it again changes nothing
    assert store.runs()[0]["detector"] is None  # the runs gained their detector's column too, empty for old ones


def test_the_operators_verdict_decides_the_outcome_and_the_summary_both_ways(tmp_path: Path) -> None:
    store = Store(tmp_path)
    run = store.new_run("sim", "base", 1)
    grasped = store.start_trial(run, "b1", "p1", "base")
    store.finish_trial(grasped, "succeeded", 3.0, 0.004, "selected berry between the fingers", None)
    missed = store.start_trial(run, "b2", "p2", "base")
    store.finish_trial(missed, "failed", None, None, "the servo lost the berry", "occlusion")
    timed = store.start_trial(run, "b3", "p3", "base")
    store.finish_trial(timed, "succeeded", 4.0, 0.005, "selected berry between the fingers", None)
    robot = {t["id"]: (t["status"], t["outcome"], t["outcome_source"]) for t in store.trials()}
    assert robot == {
        1: ("succeeded", "succeeded", "robot"),
        2: ("failed", "failed", "robot"),
        3: ("succeeded", "succeeded", "robot"),
    }
    assert store.summary()["rows"][0]["succeeded"] == 2

    # The robot's success was a leaf between the fingers; the robot's failure had the berry in the fingers after all.
    leaf = store.tag_failure(grasped, "obstruction_in_gripper", "leaf with the berry")
    assert (leaf["status"], leaf["outcome"], leaf["outcome_source"]) == ("succeeded", "failed", "operator")
    assert leaf["failure"] == {"cause": "obstruction_in_gripper", "note": "leaf with the berry", "source": "operator"}
    fine = store.tag_failure(missed, None, "it was between the fingers")
    assert (fine["status"], fine["outcome"], fine["failure"]) == ("failed", "succeeded", None)
    assert fine["auto_cause"] == "occlusion"  # the robot's own cause is kept
    assert [h["cause"] for h in fine["failure_history"]] == ["occlusion", None]
    row = store.summary()["rows"][0]
    assert (row["trials"], row["succeeded"]) == (3, 2)
    assert row["time_mean_s"] == 4.0  # the operator's success adds no time: the robot never reached the berry
    assert store.summary()["failures"] == {"obstruction_in_gripper": 1}

    # A verdict can be taken back: the newest tag counts, and it survives opening the store again.
    store.tag_failure(grasped, None, "no: the leaf fell away, the berry was held")
    again = Store(tmp_path).trial(grasped)
    assert (again["outcome"], again["outcome_source"], again["failure"]) == ("succeeded", "operator", None)
    assert Store(tmp_path).summary()["rows"][0]["succeeded"] == 3
    aborted = store.tag_failure(timed, "aborted", "I stopped it, it only looked done")
    assert aborted["outcome"] == "aborted"


def test_trials_left_running_by_a_console_that_stopped_are_ended_as_aborted_at_the_next_start(tmp_path: Path) -> None:
    """A console killed mid-trial (or the power gone) leaves its trial running in the store, where it could be
    neither tagged nor counted; the next console ends it as aborted, with the reason, and keeps the others."""
    store = Store(tmp_path)
    run = store.new_run("sim", "base", 1)
    done = store.start_trial(run, "b1", "p1", "base")
    store.finish_trial(done, "succeeded", 3.0, 0.004, "selected berry between the fingers", None)
    orphan = store.start_trial(run, "b2", "p2", "base")
    assert store.end_unfinished_trials("the console stopped") == [orphan]
    ended = store.trial(orphan)
    assert (ended["status"], ended["outcome"], ended["auto_cause"], ended["detail"]) == (
        "aborted", "aborted", "aborted", "the console stopped",
    )  # fmt: skip
    assert ended["finished_at"] is not None and store.trial(done)["status"] == "succeeded"
    assert store.summary()["rows"][0]["trials"] == 2
    assert store.end_unfinished_trials("again") == []
    another = store.start_trial(run, "b3", "p3", "base")
    assert Store(tmp_path).trial(another)["status"] == "running"  # opening the store alone changes nothing


def test_a_full_disk_refuses_each_write_with_the_reason_and_loses_nothing_written_before(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = Store(tmp_path)
    run = store.new_run("sim", "base", 1)
    trial = store.start_trial(run, "b1", "p1", "base")
    store.add_keyframe(trial, 0, b"\xff\xd8 a picture", 0.5, [])
    disk = FullDisk(monkeypatch, tmp_path)
    with pytest.raises(StorageError, match="took no write: database or disk is full"):
        store.finish_trial(trial, "succeeded", 3.0, 0.004, "grasped", None)
    assert store.write_error is not None and "database or disk is full" in store.write_error
    with pytest.raises(StorageError, match=f"trial {trial}'s keyframes are not written .*: No space left on device"):
        store.add_keyframe(trial, 1, b"\xff\xd8 another", 1.0, [])
    assert not (tmp_path / "keyframes" / str(trial) / "00001.jpg").exists()  # no half-written picture
    assert store.trial(trial)["status"] == "running"  # reads go on, and what was written is there
    assert [k["idx"] for k in store.keyframes(trial)] == [0]
    with pytest.raises(StorageError, match="database or disk is full"):
        Store(tmp_path).new_run("sim", "base", 1)  # a console started on the full disk is told why
    disk.full = False  # space freed: writes go through again, and the error is over
    store.finish_trial(trial, "succeeded", 3.0, 0.004, "grasped", None)
    assert store.write_error is None and store.trial(trial)["status"] == "succeeded"


def test_trials_come_whole_by_pages_or_the_failures_to_review(tmp_path: Path) -> None:
    store = Store(tmp_path)
    run = store.new_run("sim", "base", 1)
    ids = []
    for i in range(1203):  # more than one chunk of SQLite parameters
        t = store.start_trial(run, f"b{i % 7}", f"p{i}", "base")
        if i < 1200:
            store.finish_trial(
                t, "failed" if i % 3 == 0 else "succeeded", 2.0, 0.004, "d", "occlusion" if i % 3 == 0 else None
            )
        ids.append(t)
    store.add_keyframe(ids[5], 0, b"\xff\xd8", 0.0, [])
    store.add_keyframe(ids[5], 1, b"\xff\xd8", 0.2, [])
    every = store.trials()
    assert [t["id"] for t in every] == ids and store.count_trials() == 1203
    assert every[5]["keyframes"] == 2 and every[6]["keyframes"] == 0
    assert every[0]["failure"] == {"cause": "occlusion", "note": "d", "source": "auto"} and every[1]["failure"] is None
    assert every[5] == store.trial(ids[5])  # one at a time reads the same
    assert [t["id"] for t in store.trials(limit=10)] == ids[-10:]  # the newest, oldest first
    assert [t["id"] for t in store.trials(limit=10, before=ids[-10])] == ids[-20:-10]  # the page before
    review = store.trials(to_review=True)
    assert [t["id"] for t in review] == [ids[i] for i in range(0, 1200, 3)]  # the running ones are not
    store.tag_failure(ids[0], "collision", "")  # a verdict either way takes a trial off the list
    store.tag_failure(ids[3], None, "it held the berry")
    store.tag_failure(ids[1], "occlusion", "")  # the robot's success the operator calls a failure: reviewed
    left = [t["id"] for t in store.trials(to_review=True)]
    assert left == [ids[i] for i in range(6, 1200, 3)]
    assert [t["id"] for t in store.trials(to_review=True, limit=2)] == left[-2:]
    assert store.latest_trial(run, "b0") == max(i for n, i in enumerate(ids) if n % 7 == 0)
    assert store.latest_trial(run, "b99") is None


def test_each_console_run_is_listed_and_has_a_summary_of_its_own(tmp_path: Path) -> None:
    store = Store(tmp_path)
    first = store.new_run("sim", "base", 1, "berrynet.pt")
    second = store.new_run("sim", "light_20x", 2, "berrynet_exposed.pt")
    store.finish_trial(store.start_trial(first, "b1", "p1", "base"), "succeeded", 3.0, 0.004, "grasped", None)
    for berry in ("b1", "b2"):
        store.finish_trial(store.start_trial(second, berry, "p1", "light_20x"), "failed", None, None, "lost", "timeout")
    runs = store.runs()
    assert [(r["id"], r["scene"], r["detector"], r["trials"]) for r in runs] == [
        (first, "base", "berrynet.pt", 1),
        (second, "light_20x", "berrynet_exposed.pt", 2),
    ]
    every = store.summary()
    assert [(r["scenario"], r["trials"]) for r in every["rows"]] == [("base", 1), ("light_20x", 2)]
    one = store.summary(second)
    assert [(r["scenario"], r["trials"], r["success_rate"]) for r in one["rows"]] == [("light_20x", 2, 0.0)]
    assert one["failures"] == {"timeout": 2}
    assert store.summary(second + 1) == {"rows": [], "failures": {}}
    assert [t["berry_id"] for t in store.trials(run_id=second)] == ["b1", "b2"]
    assert store.count_trials(run_id=second) == 2 and store.count_trials(to_review=True, run_id=first) == 0
    assert [t["berry_id"] for t in store.trials(run_id=second, to_review=True, limit=1)] == ["b2"]

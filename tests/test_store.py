"""The trial store on its own: a store made by an older schema opens and gains the newer columns, nothing lost."""

from __future__ import annotations

import sqlite3
from pathlib import Path

from server.store import Store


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

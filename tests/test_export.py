"""`detect2grasp export dataset`: the console's kept tip frames as a YOLO dataset that training reads back."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
from typer.testing import CliRunner

from perception.data import load_dataset
from server.cli import app
from server.store import Store


def jpeg(seed: int) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def store_with_three_trials(data_dir: Path) -> Store:
    """Trial 1 succeeded, 2 failed (occlusion), 3 the robot's success that the operator tagged as a failure; two
    kept frames each, the last with a ripe and an unripe box."""
    store = Store(data_dir)
    run = store.new_run("sim", "base", 1)
    for i, (status, cause) in enumerate([("succeeded", None), ("failed", "occlusion"), ("succeeded", None)], start=1):
        trial = store.start_trial(run, f"b{i}", f"p{i}", "base")
        store.add_keyframe(trial, 10, jpeg(10 * i), 1.0, [])
        store.add_keyframe(
            trial, 20, jpeg(10 * i + 1), 2.0, [[40, 60, 80, 100, 0.9, "ripe"], [200, 10, 230, 50, 0.6, "unripe"]]
        )
        store.finish_trial(trial, status, 3.0 if status == "succeeded" else None, None, "", cause)
    store.tag_failure(3, "obstruction_in_gripper", "leaf")
    return store


def test_the_export_is_a_yolo_dataset_training_reads_with_a_manifest_per_image(tmp_path: Path) -> None:
    store_with_three_trials(tmp_path / "data")
    out = tmp_path / "all"
    result = CliRunner().invoke(app, ["export", "dataset", "--data-dir", str(tmp_path / "data"), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "wrote 6 images with 6 boxes" in result.output
    samples = load_dataset(out)
    assert len(samples) == 6
    last = next(s for s in samples if s.name.startswith("trial0001_00020"))
    np.testing.assert_allclose(last.boxes_px, [[40, 60, 80, 100], [200, 10, 230, 50]], atol=0.01)
    assert list(last.classes) == [0, 1]  # ripe, unripe
    with (out / "manifest.csv").open() as f:
        rows = {r["image"]: r for r in csv.DictReader(f)}
    assert rows["trial0003_00020.jpg"] == {
        "image": "trial0003_00020.jpg", "trial_id": "3", "berry_id": "b3", "frame": "20", "time_s": "2.0",
        "outcome": "failed", "failure_cause": "obstruction_in_gripper", "boxes": "2",
    }  # fmt: skip
    assert rows["trial0001_00010.jpg"]["outcome"] == "succeeded" and rows["trial0001_00010.jpg"]["boxes"] == "0"


def test_the_export_takes_the_trials_by_their_outcome_and_refuses_an_unknown_one(tmp_path: Path) -> None:
    store_with_three_trials(tmp_path / "data")
    runner = CliRunner()
    base = ["export", "dataset", "--data-dir", str(tmp_path / "data")]
    failed = runner.invoke(app, [*base, "--out", str(tmp_path / "failed"), "--outcome", "failed"])
    assert failed.exit_code == 0, failed.output
    names = sorted(p.name for p in (tmp_path / "failed" / "images").iterdir())
    assert names == ["trial0002_00010.jpg", "trial0002_00020.jpg", "trial0003_00010.jpg", "trial0003_00020.jpg"]
    ok = runner.invoke(app, [*base, "--out", str(tmp_path / "ok"), "--outcome", "succeeded"])
    assert (
        ok.exit_code == 0 and sorted(p.name for p in (tmp_path / "ok" / "images").iterdir())[0] == "trial0001_00010.jpg"
    )
    assert len(list((tmp_path / "ok" / "images").iterdir())) == 2
    bad = runner.invoke(app, [*base, "--out", str(tmp_path / "bad"), "--outcome", "maybe"])
    assert bad.exit_code == 2 and "unknown outcome 'maybe'" in bad.output and not (tmp_path / "bad").exists()
    missing = runner.invoke(app, [*base[:2], "--data-dir", str(tmp_path / "nope"), "--out", str(tmp_path / "x")])
    assert isinstance(missing.exception, FileNotFoundError) and "no trial store" in str(missing.exception)

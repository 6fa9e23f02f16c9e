"""Export the console's tip-camera keyframes, with the detector's boxes, as a YOLO dataset."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import cv2

from perception.detection import LABELS
from server.store import Store

OUTCOMES = ("all", "succeeded", "failed")
"""Which trials' frames to export, by their outcome (the operator's verdict where there is one); "failed" takes
the aborted ones too: the frames where the detector or the servo may have gone wrong, worth labelling first."""


def export_yolo(data_dir: Path, out: Path, outcome: str = "all") -> tuple[int, int]:
    """(images, boxes) written. Class ids follow perception's labels (0 ripe, 1 unripe). ``manifest.csv`` says
    which trial and moment each image comes from, with the trial's outcome and failure cause, for whoever labels."""
    if outcome not in OUTCOMES:
        raise ValueError(f"unknown outcome {outcome!r}; use one of: {', '.join(OUTCOMES)}")
    if not (Path(data_dir) / "detect2grasp.sqlite").is_file():
        raise FileNotFoundError(f"no trial store in {data_dir}; start the console with --data-dir {data_dir} first")
    store = Store(data_dir)
    trials = {t["id"]: t for t in store.trials()}

    def wanted(trial_id: int) -> bool:
        t = trials.get(trial_id)
        if t is None:
            return False
        if outcome == "all":
            return True
        return t["outcome"] != "running" and (t["outcome"] == "succeeded") == (outcome == "succeeded")

    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    n_images = n_boxes = 0
    rows: list[list[object]] = []
    for kf in store.keyframes():
        if not wanted(kf["trial_id"]):
            continue
        img = cv2.imread(str(kf["path"]))
        if img is None:
            continue
        h, w = img.shape[:2]
        name = f"trial{kf['trial_id']:04d}_{kf['idx']:05d}"
        shutil.copyfile(kf["path"], out / "images" / f"{name}.jpg")
        lines = []
        for x1, y1, x2, y2, _score, label in kf["boxes"]:
            cx, cy, bw, bh = (x1 + x2) / 2 / w, (y1 + y2) / 2 / h, (x2 - x1) / w, (y2 - y1) / h
            lines.append(f"{LABELS.index(label)} {cx:.6f} {cy:.6f} {bw:.6f} {bh:.6f}")
        (out / "labels" / f"{name}.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
        t = trials[kf["trial_id"]]
        cause = (t["failure"] or {}).get("cause")
        rows.append([f"{name}.jpg", t["id"], t["berry_id"], kf["idx"], kf["time_s"], t["outcome"], cause, len(lines)])
        n_images += 1
        n_boxes += len(lines)
    with (out / "manifest.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["image", "trial_id", "berry_id", "frame", "time_s", "outcome", "failure_cause", "boxes"])
        writer.writerows(rows)
    (out / "classes.txt").write_text("\n".join(LABELS) + "\n")
    (out / "data.yaml").write_text(
        f"path: {out.resolve()}\ntrain: images\nval: images\nnames:\n"
        + "".join(f"  {i}: {name}\n" for i, name in enumerate(LABELS))
    )
    return n_images, n_boxes

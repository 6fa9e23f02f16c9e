"""Export the console's tip-camera keyframes, with the detector's boxes, as a YOLO dataset."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2

from perception.detection import LABELS
from server.store import Store


def export_yolo(data_dir: Path, out: Path) -> tuple[int, int]:
    """(images, boxes) written. Class ids follow perception's labels (0 ripe, 1 unripe)."""
    if not (Path(data_dir) / "detect2grasp.sqlite").is_file():
        raise FileNotFoundError(f"no trial store in {data_dir}; start the console with --data-dir {data_dir} first")
    store = Store(data_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    n_images = n_boxes = 0
    for kf in store.keyframes():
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
        n_images += 1
        n_boxes += len(lines)
    (out / "classes.txt").write_text("\n".join(LABELS) + "\n")
    (out / "data.yaml").write_text(
        f"path: {out.resolve()}\ntrain: images\nval: images\nnames:\n"
        + "".join(f"  {i}: {name}\n" for i, name in enumerate(LABELS))
    )
    return n_images, n_boxes

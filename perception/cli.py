"""The detector's commands: ``detect2grasp detector ...``."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from perception.detection import Detector

if TYPE_CHECKING:
    from perception.evaluate import CompareReport, EvalReport

app = typer.Typer(help="The berry detector: train, predict, evaluate.", no_args_is_help=True)

DETECTORS = ("berrynet", "color")

MaxSide = Annotated[
    int, typer.Option(help="Shrink larger images to this many pixels on the long side (either detector).")
]
RawScores = Annotated[
    bool, typer.Option(help="BerryNet: score boxes by the heatmap's peaks, not by the calibration beside the weights.")
]


def make_detector(name: str, weights: Path | None, max_side_px: int = 640, raw_scores: bool = False) -> Detector:
    if name == "color":
        from perception.color import ColorDetector

        return ColorDetector(max_side_px=max_side_px)
    if name == "berrynet":
        from perception.learned import DEFAULT_WEIGHTS, LearnedDetector

        return LearnedDetector(weights or DEFAULT_WEIGHTS, max_side_px=max_side_px, calibrate=not raw_scores)
    raise typer.BadParameter(
        f"unknown detector {name!r}; choose one of: {', '.join(DETECTORS)}", param_hint="--detector"
    )


def output_folder(path: Path, option: str) -> Path:
    """``path`` as a folder to write into, made now: a long run finds out at its start, not at its end, that what it
    makes cannot be written (a path that is a file, a folder it may not write in)."""
    if path.exists() and not path.is_dir():
        raise typer.BadParameter(f"{path} is a file, not a folder", param_hint=option)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise typer.BadParameter(f"cannot make the folder {path}: {exc.strerror or exc}", param_hint=option) from None
    if not os.access(path, os.W_OK):
        raise typer.BadParameter(f"cannot write in {path}", param_hint=option)
    return path


def output_file(path: Path, option: str) -> Path:
    """``path`` as a file that a long run writes at its end, checked now (and its folder made)."""
    if path.is_dir():
        raise typer.BadParameter(f"{path} is a folder; give the name of a file", param_hint=option)
    output_folder(path.parent, option)
    return path


def _class_ids(text: str) -> set[int]:
    """Class ids from a comma-separated option such as ``--ripe-classes 0,2``."""
    return {int(c) for c in text.split(",") if c.strip()}


def _class_map(ripe: str, unripe: str) -> dict[int, int]:
    return {c: 0 for c in _class_ids(ripe)} | {c: 1 for c in _class_ids(unripe)}


def _show_report(report: EvalReport | CompareReport, json_out: Path | None) -> None:
    """Print a report's lines, and write it as JSON to ``json_out`` when given."""
    for line in report.lines():
        typer.echo(line)
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(report.as_dict(), indent=1))


@app.command()
def train(
    data: Annotated[list[Path], typer.Option(help="YOLO dataset folder (images/, labels/); repeat for several.")],
    out: Annotated[Path, typer.Option(help="Where to write the weights; OUT.ckpt beside it makes the run resumable.")],
    init: Annotated[Path | None, typer.Option(help="Start from these weights (fine-tuning).")] = None,
    epochs: Annotated[int, typer.Option(min=1)] = 14,
    batch_size: Annotated[int, typer.Option(min=1)] = 24,
    lr: Annotated[float, typer.Option(help="Peak learning rate (cosine schedule).")] = 3e-3,
    seed: Annotated[int, typer.Option()] = 0,
    ripe_classes: Annotated[str, typer.Option(help="Dataset class ids that are ripe fruit.")] = "0",
    unripe_classes: Annotated[str, typer.Option(help="Dataset class ids that are unripe fruit.")] = "1",
    max_minutes: Annotated[float | None, typer.Option(help="Stop after the epoch that passes this wall time.")] = None,
    zoom: Annotated[
        float, typer.Option(min=0.0, max=1.0, help="Share of crops enlarged around one fruit (50-150 px across).")
    ] = 0.0,
    threads: Annotated[
        int, typer.Option(min=1, help="Torch threads; 1 when other work shares the CPU (more wait at every layer).")
    ] = 2,
    reg_radius: Annotated[
        int, typer.Option(min=0, max=3, help="Cells around each centre that also learn its box (0: the centre only).")
    ] = 0,
    native: Annotated[
        float,
        typer.Option(min=0.0, max=1.0, help="Share of the other crops kept at the image's own scale (0.8-1.25x)."),
    ] = 0.0,
    arch: Annotated[
        str, typer.Option(help="Network size for training from scratch: small, medium or wide (see the model card).")
    ] = "small",
    box_iou: Annotated[
        float, typer.Option(min=0.0, help="Weight of a GIoU loss on each fruit's box, beside the L1 size and offset.")
    ] = 0.0,
    offset_relative: Annotated[
        float,
        typer.Option(
            min=0.0, help="Weigh each box's centre error by this many cells over its size (0.5-4x; 0: all alike)."
        ),
    ] = 0.0,
    ema: Annotated[
        float,
        typer.Option(
            min=0.0, max=0.99999, help="Write a moving average of the weights over the steps with this decay (0: off)."
        ),
    ] = 0.0,
) -> None:
    """Train BerryNet on YOLO datasets (ours or yours); resumes from OUT.ckpt when it exists."""
    from perception.train import TrainConfig
    from perception.train import train as run

    for d in data:
        if not (d / "images").is_dir():
            raise typer.BadParameter(f"{d} has no images/ folder", param_hint="--data")
    output_file(out, "--out")  # its checkpoint is first written after an epoch, the weights at the end
    from perception.model import ARCHITECTURES

    if arch not in ARCHITECTURES:
        raise typer.BadParameter(f"unknown architecture {arch!r}; choose one of: {', '.join(ARCHITECTURES)}")
    cfg = TrainConfig(
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        seed=seed,
        max_minutes=max_minutes,
        zoom_prob=zoom,
        native_prob=native,
        reg_radius=reg_radius,
        threads=threads,
        arch=arch,
        box_iou_weight=box_iou,
        offset_relative=offset_relative,
        ema_decay=ema,
    )
    path = run(list(data), out, cfg, init=init, class_map=_class_map(ripe_classes, unripe_classes))
    typer.echo(f"weights written to {path}")
    from perception.scores import ScoreCalibration, calibration_path

    stale = calibration_path(path)
    if stale.is_file() and not ScoreCalibration.load(stale).fits(path):
        typer.echo(f"{stale} was fitted on the earlier weights and is not applied: refit with `detector calibrate`")


@app.command()
def predict(
    images: Annotated[Path, typer.Option(help="Folder of images.")],
    out: Annotated[Path, typer.Option(help="JSON lines file: one line per image with its boxes.")],
    weights: Annotated[Path | None, typer.Option(help="BerryNet weights (default: the shipped ones).")] = None,
    detector: Annotated[str, typer.Option(help=f"One of: {', '.join(DETECTORS)}.")] = "berrynet",
    max_side: MaxSide = 640,
    raw_scores: RawScores = False,
    threshold: Annotated[
        float | None,
        typer.Option(
            min=0.0,
            max=1.0,
            help="Write boxes scored at least this (default: the detector's operating threshold). For AP with other "
            "tools: 0 with calibrated weights writes every box `detector eval` ranks; by the peaks, or with the "
            "colour baseline, eval ranks from 0.05.",
        ),
    ] = None,
    draw: Annotated[
        Path | None,
        typer.Option(
            help="Also write each image with its boxes drawn into this folder, as NAME.jpg (ripe red, unripe "
            "yellow, with scores), to look at."
        ),
    ] = None,
) -> None:
    """Detect berries in every image: one JSON line each, boxes as x1, y1, x2, y2, score, label in its pixels.
    An image that cannot be read gets no line: the others are still written, the unreadable ones are named at the
    end, and the command then exits with status 1."""
    import cv2
    from tqdm import tqdm

    from perception.data import IMAGE_SUFFIXES, list_images, read_rgb
    from perception.overlay import draw_detections

    det = make_detector(detector, weights, max_side, raw_scores)
    paths = list_images(images)
    if not paths:
        inner = images / "images"
        hint = f" (a YOLO dataset? its images are in {inner})" if inner.is_dir() and list_images(inner) else ""
        raise ValueError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {images}{hint}")
    if draw is not None and draw.resolve() == images.resolve():
        raise typer.BadParameter("the images' own folder: drawing would overwrite them", param_hint="--draw")
    output_file(out, "--out")
    if draw is not None:
        output_folder(draw, "--draw")
    # Full-resolution colour (no 4:2:0 subsampling): a 1 px coloured outline stays its colour.
    jpeg = [cv2.IMWRITE_JPEG_QUALITY, 90]
    if hasattr(cv2, "IMWRITE_JPEG_SAMPLING_FACTOR"):
        jpeg += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
    unreadable: list[str] = []
    with out.open("w") as f:
        for path in tqdm(paths, unit="img"):
            try:
                image = read_rgb(path)
            except ValueError:
                unreadable.append(path.name)
                continue
            boxes = [d.as_list() for d in det.detect(image, threshold=threshold)]
            f.write(json.dumps({"image": path.name, "boxes": boxes}) + "\n")
            if draw is not None:
                cv2.imwrite(str(draw / f"{path.stem}.jpg"), draw_detections(image, boxes), jpeg)
    typer.echo(f"{len(paths) - len(unreadable)} images -> {out}" + ("" if draw is None else f", drawn in {draw}"))
    if unreadable:
        shown = ", ".join(unreadable[:10]) + (f" and {len(unreadable) - 10} more" if len(unreadable) > 10 else "")
        message = f"{len(unreadable)} of {len(paths)} images could not be read, so they have no line: {shown}"
        typer.echo(f"Error: {message}", err=True)
        raise typer.Exit(1)


@app.command()
def calibrate(
    data: Annotated[
        list[Path], typer.Option(help="YOLO dataset folder (images/, labels/, ignore/); repeat for several.")
    ],
    weights: Annotated[Path | None, typer.Option(help="BerryNet weights (default: the shipped ones).")] = None,
    out: Annotated[
        Path | None,
        typer.Option(help="Where to write the calibration (default: beside the weights, NAME.calibration.json)."),
    ] = None,
    ripe_classes: Annotated[str, typer.Option(help="Dataset class ids that are ripe fruit.")] = "0",
    unripe_classes: Annotated[str, typer.Option(help="Dataset class ids that are unripe fruit.")] = "1",
) -> None:
    """Fit the weights' score calibration on labelled images they were not trained on (perception/scores.py): each
    box's score becomes the chance that it matches a fruit at IoU 0.5, given its peak and its size."""
    from perception.learned import DEFAULT_WEIGHTS
    from perception.scores import calibration_path, fit_calibration

    weights = weights or DEFAULT_WEIGHTS
    labels = {c: ("ripe" if k == 0 else "unripe") for c, k in _class_map(ripe_classes, unripe_classes).items()}
    calibration = fit_calibration(weights, data, labels)
    target = out or calibration_path(weights)
    target.parent.mkdir(parents=True, exist_ok=True)
    calibration.save(target)
    boxes: dict[str, dict[str, int]] = calibration.fitted_on["boxes"]  # type: ignore[assignment]
    for label, counts in boxes.items():
        fitted = "fitted" if label in calibration.coefficients else "too few boxes, raw scores kept"
        typer.echo(f"{label}: {counts['boxes']} boxes, {counts['right']} right ({fitted})")
    typer.echo(f"calibration: {target}")


@app.command("eval")
def evaluate_cmd(
    images: Annotated[Path, typer.Option(help="Folder of images.")],
    labels: Annotated[Path, typer.Option(help="Folder of YOLO label files with the same stems.")],
    ripe_classes: Annotated[str, typer.Option(help="Label class ids that count as ripe, comma separated.")] = "0",
    json_out: Annotated[Path | None, typer.Option("--json", help="Also write the report as JSON here.")] = None,
    weights: Annotated[Path | None, typer.Option(help="BerryNet weights (default: the shipped ones).")] = None,
    detector: Annotated[str, typer.Option(help=f"One of: {', '.join(DETECTORS)}.")] = "berrynet",
    min_box_px: Annotated[
        float, typer.Option(help="Ignore labelled boxes with a side shorter than this (neither missed nor false).")
    ] = 0.0,
    max_side: MaxSide = 640,
    raw_scores: RawScores = False,
    ignore: Annotated[
        Path | None,
        typer.Option(
            help="Folder of YOLO files of ignore regions (our synthetic sets have DIR/ignore): fruit too hidden or "
            "small to label, where a detection is neither right nor wrong."
        ),
    ] = None,
    visibility: Annotated[
        Path | None,
        typer.Option(
            help="Folder of the labels' visible shares (our synthetic sets have DIR/visibility): adds ripe AP50 "
            "on the fruit at least half visible and a breakdown by occlusion."
        ),
    ] = None,
    gallery: Annotated[
        Path | None,
        typer.Option(
            help="Also write DIR/misses.png (missed ripe fruit, largest first) and DIR/false_positives.png "
            "(ripe boxes at the operating threshold on no fruit, highest score first): 40 crops each; and "
            "DIR/small.png, 16 ripe fruit drawn at random under 8 px and 16 at 8-16 px, found or missed."
        ),
    ] = None,
    reliability: Annotated[
        Path | None,
        typer.Option(
            help="Also draw the ripe boxes' reliability diagram to this PNG: per score bin, the share that match "
            "a ripe label at IoU 0.5 (a calibrated score sits on the diagonal)."
        ),
    ] = None,
) -> None:
    """Report ripe AP50, all-fruit AP50, precision and recall at the operating threshold, and latency (per image
    size, on the first image of each; the headline figure is the largest size's)."""
    from perception.evaluate import evaluate

    if json_out is not None:
        output_file(json_out, "--json")

    det = make_detector(detector, weights, max_side, raw_scores)
    ripe = _class_ids(ripe_classes)
    threshold = getattr(det, "threshold", 0.0)
    report = evaluate(
        det, images, labels, ripe_classes=ripe, operating_threshold=threshold, min_box_px=min_box_px,
        ignore_dir=ignore, gallery_dir=gallery, reliability_png=reliability, visibility_dir=visibility,
    )  # fmt: skip
    _show_report(report, json_out)
    if gallery is not None:
        shown = ", ".join(str(gallery / name) for name in ("misses.png", "false_positives.png", "small.png"))
        typer.echo(f"error gallery: {shown}")


@app.command()
def compare(
    images: Annotated[Path, typer.Option(help="Folder of images.")],
    labels: Annotated[Path, typer.Option(help="Folder of YOLO label files with the same stems.")],
    weights: Annotated[
        list[Path] | None,
        typer.Option(help="BerryNet weights; repeat for several. The first is what the others are measured against."),
    ] = None,
    color: Annotated[bool, typer.Option(help="Also compare the colour baseline (after the weights).")] = False,
    ripe_classes: Annotated[str, typer.Option(help="Label class ids that count as ripe, comma separated.")] = "0",
    ignore: Annotated[
        Path | None, typer.Option(help="Folder of YOLO files of ignore regions (our synthetic sets have DIR/ignore).")
    ] = None,
    max_side: MaxSide = 640,
    raw_scores: RawScores = False,
    resamples: Annotated[int, typer.Option(min=1, help="Draws of the images with replacement.")] = 2000,
    seed: Annotated[int, typer.Option(help="Seed of the draws.")] = 0,
    json_out: Annotated[Path | None, typer.Option("--json", help="Also write the report as JSON here.")] = None,
) -> None:
    """Ripe AP50 of several detectors on the same labelled images, each with a 95% bootstrap interval (the images
    drawn with replacement), and each against the first on the same draws: which differences the images can tell
    apart from the luck of which images were taken."""
    from perception.evaluate import compare as compare_detectors

    if json_out is not None:
        output_file(json_out, "--json")

    entries = [(str(w), make_detector("berrynet", w, max_side, raw_scores)) for w in weights or []]
    if color:
        entries.append(("color", make_detector("color", None, max_side)))
    if not entries:
        raise typer.BadParameter("name at least one --weights file, or --color", param_hint="--weights")
    names = [name for name, _ in entries]
    if len(set(names)) < len(names):
        raise typer.BadParameter(f"a detector is named twice: {', '.join(names)}", param_hint="--weights")
    ripe = _class_ids(ripe_classes)
    report = compare_detectors(dict(entries), images, labels, ripe, ignore, resamples, seed)
    _show_report(report, json_out)

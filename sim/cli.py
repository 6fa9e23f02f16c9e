"""The simulator's commands: ``detect2grasp sim ...``."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer

from perception.cli import output_folder
from sim.config import SCENES

app = typer.Typer(help="The simulated world: scenes, snapshots of both cameras.", no_args_is_help=True)


@app.command()
def scenes() -> None:
    """List the scenes the simulator can build, with a line on each."""
    width = max(map(len, SCENES))
    for name, scene in SCENES.items():
        typer.echo(f"{name:{width}s} {scene.description}")


@app.command()
def snapshot(
    out: Annotated[Path, typer.Option(help="Folder to write the images and truth.json into (created if missing).")],
    scene: Annotated[str, typer.Option(help=f"Scene name: {', '.join(SCENES)}.")] = "base",
    seed: Annotated[int, typer.Option(help="Seed of the plant layout and sensor noise.")] = 1,
) -> None:
    """Write base_rgb.png, base_depth.png (16-bit mm), tip_rgb.png and truth.json for one scene."""
    if scene not in SCENES:
        raise typer.BadParameter(f"unknown scene {scene!r}; choose one of: {', '.join(SCENES)}", param_hint="--scene")
    from sim.snapshot import take_snapshot, write_snapshot

    snap = take_snapshot(scene, seed)
    for path in write_snapshot(snap, out):
        typer.echo(str(path))
    n_base = sum(1 for b in snap.truth["berries"] if b["boxes"]["base"])
    n_tip = sum(1 for b in snap.truth["berries"] if b["boxes"]["tip"])
    n_all = len(snap.truth["berries"])
    typer.echo(f"{n_all} berries in the scene, {n_base} seen by the base camera, {n_tip} by the tip camera")


def dataset(
    out: Annotated[
        Path, typer.Option(help="Folder for the YOLO dataset (images/, labels/, ignore/, classes.txt, data.yaml).")
    ],
    images: Annotated[int, typer.Option(min=1, help="How many images to render.")] = 2000,
    seed: Annotated[int, typer.Option(help="Seed of worlds, cameras and randomisation; new seeds give new data.")] = 0,
    light: Annotated[
        float | None, typer.Option(help="Fix the light intensity (e.g. 1, 13, 20) instead of randomising 0.3-25x.")
    ] = None,
    light_range: Annotated[
        tuple[float, float] | None,
        typer.Option(help="Randomise the light intensity between these two (log-uniform), e.g. 10 25 for bright sets."),
    ] = None,
    calyces: Annotated[
        bool, typer.Option(help="Draw calyces (sepals) on the berries; --no-calyces: the same images without them.")
    ] = True,
    tip_fraction: Annotated[
        float, typer.Option(min=0.0, max=1.0, help="Share of images taken with the tip camera (the rest: base camera).")
    ] = 0.5,
    distractors: Annotated[
        bool,
        typer.Option(
            help="Paint flowers, blotches, clips and soil grit where no berry is; --no-distractors: the same images "
            "without them, as the generator made them before it had distractors."
        ),
    ] = True,
    berry_surfaces: Annotated[
        bool,
        typer.Option(
            help="Shade berries as glossy spheres with mottling and highlights; --no-berry-surfaces: the same "
            "images with the renderer's flat facets, as the generator made them before."
        ),
    ] = True,
    exposed_share: Annotated[
        float,
        typer.Option(
            min=0.0,
            max=1.0,
            help="Share of renders whose camera exposes for bright light before its pixels clip: the lit side keeps "
            "its colour and the shade darkens, where the others wash the lit side white (0: as before).",
        ),
    ] = 0.0,
    berry_shapes: Annotated[
        bool,
        typer.Option(
            help="Draw berries 0.8 to 1.35 times as tall as wide (flattened round to oval plum and grape types); "
            "without it spheres, as before. The worlds, views and light are the same either way."
        ),
    ] = False,
) -> None:
    """Render a synthetic, domain-randomised training set of ripe and unripe berries from the simulator."""
    from sim.dataset import DatasetConfig, write_dataset

    cfg = DatasetConfig(
        calyces=calyces, tip_fraction=tip_fraction, distractors=distractors, berry_surfaces=berry_surfaces,
        exposed_share=exposed_share, berry_shapes=berry_shapes,
    )  # fmt: skip
    if light is not None and light_range is not None:
        raise typer.BadParameter("give --light or --light-range, not both")
    if light_range is not None:
        lo, hi = light_range
        if not 0 < lo <= hi:
            raise typer.BadParameter(f"--light-range needs 0 < LO <= HI, got {lo} {hi}")
        cfg = replace(cfg, light_range=(lo, hi))
    if light is not None:
        cfg = replace(cfg, light_range=(light, light))
    boxes = write_dataset(out, images, seed, cfg=cfg)
    typer.echo(f"wrote {images} images with {boxes} boxes to {out}")


def harvest(
    out: Annotated[Path, typer.Option(help="Folder for results.json (created if missing).")],
    scenario: Annotated[str, typer.Option(help="Experiment scenario (see `detect2grasp sim scenarios`).")] = "base",
    trials: Annotated[
        int,
        typer.Option(min=1, help="Number of trials (one target each; a fresh row for each unless --targets-per-row)."),
    ] = 40,
    seed: Annotated[int, typer.Option(help="Seed of the rows, the targets and the noise.")] = 1,
    targets_per_row: Annotated[
        int,
        typer.Option(
            min=1,
            help="Trials per row: after each one the arm retreats (a grasped berry carried out to the bin), then "
            "the next target in the same row (1: a fresh row for every trial, as in the paper).",
        ),
    ] = 1,
    weights: Annotated[
        Path | None, typer.Option(help="BerryNet weights for both cameras (default: the shipped ones).")
    ] = None,
    calibrate_base_camera: Annotated[
        bool,
        typer.Option(
            "--calibrate-base-camera",
            help="Calibrate the base camera in each row first, with a ball between the fingers and the plants "
            "taken away (about 5 s a row here; `detect2grasp calibrate base-camera`).",
        ),
    ] = False,
) -> None:
    """Run autonomous Detect2Grasp trials on the simulated robot and write DIR/results.json (Table I style)."""
    from sim.harvest import SCENARIOS, HarvestConfig, run_experiment

    if scenario not in SCENARIOS:
        raise typer.BadParameter(
            f"unknown scenario {scenario!r}; choose one of: {', '.join(SCENARIOS)}", param_hint="--scenario"
        )
    output_folder(out, "--out")  # results.json is written at the end: find out now that it can be
    detector = tip_detector = None
    if weights is not None:
        from perception.learned import LearnedDetector

        if not weights.is_file():
            raise typer.BadParameter(f"no weights file at {weights}", param_hint="--weights")
        detector, tip_detector = LearnedDetector(weights), LearnedDetector.for_tip_camera(weights)
    from robot.base_calibration import BaseCalibrationConfig

    cfg = HarvestConfig(base_calibration=BaseCalibrationConfig() if calibrate_base_camera else None)
    result = run_experiment(
        scenario, trials, seed, out, detector, tip_detector, cfg=cfg, targets_per_row=targets_per_row
    )
    s = result["summary"]
    time_text = "n/a" if s["time_mean_s"] is None else f"{s['time_mean_s']:.2f} +- {s['time_std_s']:.2f} s"
    typer.echo(
        f"{scenario}: {s['success_rate'] * 100:.1f}% of {s['trials']} trials reached, time to reach {time_text}, "
        f"failures {s['failures'] or 'none'} -> {out / 'results.json'}"
    )
    if "retreats" in s:
        r = s["retreats"]
        typer.echo(
            f"retreats between targets: {r['reached_ready']} of {r['attempted']} back at the ready pose, "
            f"{r['with_stem_contact']} touched a stem on the way out, {r['picked']} berries in the bin"
        )


@app.command("scenarios")
def scenarios_command() -> None:
    """List the harvest experiment scenarios."""
    from sim.harvest import SCENARIOS

    width = max(map(len, SCENARIOS))
    for name, s in SCENARIOS.items():
        typer.echo(f"{name:{width}s} {s.description}")

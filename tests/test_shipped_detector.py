"""The shipped weights: small, documented, and they find berries in simulator images and real photos."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from perception.color import ColorDetector
from perception.learned import DEFAULT_WEIGHTS, LearnedDetector
from perception.metrics import iou_matrix

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real-tomatoes-large"


@pytest.fixture(scope="module")
def detector() -> LearnedDetector:
    return LearnedDetector()


def _recipe(config: dict) -> tuple:
    """The training flags the model card's recipes differ in: box radius, native crops, zoom, epochs, peak lr."""
    return config["reg_radius"], config["native_prob"], config["zoom_prob"], config["epochs"], config["lr"]


def test_weights_are_small_and_have_a_model_card() -> None:
    assert DEFAULT_WEIGHTS.is_file()
    assert DEFAULT_WEIGHTS.stat().st_size < 5 * 2**20
    card = DEFAULT_WEIGHTS.with_name("MODEL_CARD.md").read_text()
    assert "detect2grasp detector train" in card and "real-tomatoes-large" in card


def test_default_weights_are_the_wide_net() -> None:
    detector = LearnedDetector()
    assert detector.meta["arch"] == "wide" and detector.meta["layers"]["channels"] == [16, 32, 96, 192, 320]
    assert detector.detect(np.zeros((240, 320, 3), np.uint8)) == []


def test_default_weights_are_the_documented_fine_tune_of_the_kept_wide_net(detector: LearnedDetector) -> None:
    """The model card's recipe: the tenth session's wide net (kept beside it as berrynet_wide_v1.pt) fine-tuned once,
    12 epochs at a peak learning rate of 3e-3 on 9,600 renders, half of them lit 10-25x, with box targets around each
    centre, native-scale crops and centre errors weighed by box size, on two threads. berrynet_s7.pt, the
    twentieth session's default, is the same wide net fine-tuned 14 epochs at 3e-3 on 4,800 renders."""
    config = detector.meta["config"]
    recipe = _recipe(config)
    assert recipe == (1, 0.5, 0.4, 12, 0.003) and config["seed"] == 16 and detector.meta["images"] == 9600
    assert config["offset_relative"] == 3.0 and config["threads"] == 2
    card = DEFAULT_WEIGHTS.with_name("MODEL_CARD.md").read_text()
    assert (
        "--init perception/weights/berrynet_wide_v1.pt \\\n"
        "    --out perception/weights/berrynet.pt --epochs 12 --lr 0.003 --zoom 0.4 --native 0.5 --reg-radius 1 "
        "--offset-relative 3 --seed 16 --threads 2" in card
    )
    previous = LearnedDetector(DEFAULT_WEIGHTS.with_name("berrynet_s7.pt"))
    config = previous.meta["config"]
    recipe = _recipe(config)
    assert recipe == (1, 0.5, 0.4, 14, 0.003) and config["seed"] == 7 and previous.meta["images"] == 4800
    assert "--out perception/weights/berrynet_s7.pt --epochs 14 --lr 0.003 --zoom 0.4 --native 0.5" in card
    base = DEFAULT_WEIGHTS.with_name("berrynet_wide_v1.pt")
    assert base.name in card
    assert LearnedDetector(base).meta["layers"] == detector.meta["layers"] == previous.meta["layers"]


def test_one_stage_candidate_is_the_documented_run_from_scratch_with_its_own_calibration() -> None:
    """berrynet_onestage.pt (twenty-fifth session): the wide net trained once from scratch, 21 epochs at 3e-3 on
    16,000 of today's renders (half lit 10-25x) with the fine-tune's flags; its calibration fits these bytes."""
    path = DEFAULT_WEIGHTS.with_name("berrynet_onestage.pt")
    assert path.stat().st_size < 5 * 2**20
    candidate = LearnedDetector(path)
    config = candidate.meta["config"]
    recipe = _recipe(config)
    assert recipe == (1, 0.5, 0.4, 21, 0.003) and config["seed"] == 0 and candidate.meta["images"] == 16000
    assert config["offset_relative"] == 3.0 and config["arch"] == "wide"
    assert candidate.calibration is not None
    card = DEFAULT_WEIGHTS.with_name("MODEL_CARD.md").read_text()
    assert (
        "--out perception/weights/berrynet_onestage.pt --arch wide --epochs 21 --lr 0.003 --zoom 0.4 --native 0.5 "
        "--reg-radius 1 --offset-relative 3 --seed 0 --threads 2" in card
    )


def test_bright_light_candidate_is_the_default_recipe_on_exposed_renders_with_its_own_calibration() -> None:
    """berrynet_exposed.pt (thirty-third session): the default's fine-tune, same flags, seed and render seeds, on
    renders half of whose views come through a camera that exposes before it clips; its calibration fits these
    bytes, and the card gives the commands that make it."""
    path = DEFAULT_WEIGHTS.with_name("berrynet_exposed.pt")
    assert path.stat().st_size < 5 * 2**20
    candidate, default = LearnedDetector(path), LearnedDetector()
    assert candidate.calibration is not None
    assert _recipe(candidate.meta["config"]) == _recipe(default.meta["config"]) == (1, 0.5, 0.4, 12, 0.003)
    assert candidate.meta["config"]["seed"] == 16 and candidate.meta["images"] == 9600
    assert candidate.meta["layers"] == default.meta["layers"]
    card = DEFAULT_WEIGHTS.with_name("MODEL_CARD.md").read_text()
    assert "--light-range 10 25 --exposed-share 0.5" in card
    assert (
        "--out perception/weights/berrynet_exposed.pt --epochs 12 --lr 0.003 --zoom 0.4 --native 0.5 --reg-radius 1 "
        "--offset-relative 3 --seed 16 --threads 2" in card
    )


def test_earlier_small_weights_load_are_small_and_documented() -> None:
    small = DEFAULT_WEIGHTS.with_name("berrynet_small.pt")
    assert small.stat().st_size < 5 * 2**20
    assert small.name in DEFAULT_WEIGHTS.with_name("MODEL_CARD.md").read_text()
    detector = LearnedDetector(small)
    assert "arch" not in detector.meta  # trained before --arch existed: the "small" layout
    assert detector.detect(np.zeros((240, 320, 3), np.uint8)) == []


def test_finds_the_ripe_berries_of_a_simulated_scene(detector: LearnedDetector, tmp_path: Path) -> None:
    from sim.snapshot import take_snapshot

    snap = take_snapshot("base", seed=21)
    truth = [
        b for b in snap.truth["berries"] if b["ripe"] and b["boxes"]["base"] and b["visible_fraction"]["base"] > 0.7
    ]
    assert truth
    found = [d for d in detector.detect(snap.base_rgb) if d.label == "ripe"]
    boxes = np.array([[d.x1_px, d.y1_px, d.x2_px, d.y2_px] for d in found]).reshape(-1, 4)
    ious = iou_matrix(np.array([b["boxes"]["base"] for b in truth]), boxes)
    recall = float((ious.max(axis=1, initial=0.0) >= 0.5).mean())
    assert recall >= 0.8, recall


@pytest.mark.skipif(not REAL.is_dir(), reason="the real validation photos are not beside this checkout")
def test_beats_the_colour_baseline_on_real_photos(detector: LearnedDetector) -> None:
    from perception.evaluate import evaluate

    # Both at 640 px on the long side: the same input size for both (the baseline does best at 1280, 0.34).
    learned = evaluate(detector, REAL / "images", REAL / "labels", {0}, progress=False)
    baseline = evaluate(ColorDetector(max_side_px=640), REAL / "images", REAL / "labels", {0}, progress=False)
    assert learned.ripe_ap50 > baseline.ripe_ap50, json.dumps([learned.as_dict(), baseline.as_dict()])

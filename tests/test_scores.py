"""Score calibration: the logistic fit recovers a known model, the file round-trips, the detector applies it, and
the command fits one on rendered images."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from perception.detection import Letterbox
from perception.learned import DEFAULT_WEIGHTS, LearnedDetector
from perception.scores import (
    FEATURES,
    FEATURES_V1,
    TERMS,
    ScoreCalibration,
    box_terms,
    calibration_path,
    feature_matrix,
    fit_logistic,
    weights_digest,
)

TIP = Letterbox(1.0, 0.0, 0.0, 320, 240)
"""A 320x240 frame as the network's input: a small input."""
BASE = Letterbox(1.0, 0.0, 0.0, 640, 480)


def _square(size: float, x: float = 100.0, y: float = 100.0) -> list[float]:
    return [x, y, x + size, y + size]


def test_box_terms_and_the_features_built_from_them() -> None:
    boxes = np.array([_square(20.0), [0.0, 50, 10, 90], [300, 220, 320, 240]])
    terms = box_terms(np.array([0.5, 0.8, 0.2]), boxes, (320, 240), TIP)
    assert set(terms) == set(TERMS)
    assert terms["logit(score)"] == pytest.approx([0.0, np.log(4.0), -np.log(4.0)])
    assert terms["log(size)"] == pytest.approx(np.log([20.0, 20.0, 20.0]))
    assert list(terms["small input"]) == [1.0, 1.0, 1.0]
    assert terms["|log(aspect)|"] == pytest.approx([0.0, np.log(4.0), 0.0])  # 10 px wide, 40 tall
    assert list(terms["at edge"]) == [0.0, 1.0, 1.0]  # the left edge; the bottom-right corner
    assert list(box_terms(np.array([0.5]), boxes[:1], (640, 480), BASE)["small input"]) == [0.0]
    halved = Letterbox(0.5, 0.0, 0.0, 640, 480)  # a 1280x960 photo: sizes as the network saw them
    assert box_terms(np.array([0.5]), boxes[:1], (1280, 960), halved)["log(size)"] == pytest.approx([np.log(10.0)])
    x = feature_matrix(FEATURES, terms)
    assert x.shape == (3, len(FEATURES)) == (3, 19) and list(x[:, 0]) == [1.0, 1.0, 1.0]
    column = {name: x[:, i] for i, name in enumerate(FEATURES)}
    assert column["logit(score) * log(size)"] == pytest.approx(terms["logit(score)"] * terms["log(size)"])
    assert column["log(size)^2"] == pytest.approx(terms["log(size)"] ** 2)
    assert "small input^2" not in column and "at edge^2" not in column  # a 0-or-1 term squared is itself
    with pytest.raises(ValueError, match="unknown calibration feature"):
        feature_matrix(["1", "log(colour)"], terms)


def test_the_fit_recovers_the_coefficients_that_drew_the_outcomes() -> None:
    rng = np.random.default_rng(0)
    n = 40_000
    scores, sizes = rng.uniform(0.05, 0.95, n), np.exp(rng.uniform(np.log(4), np.log(200), n))
    terms = {"logit(score)": np.log(scores / (1 - scores)), "log(size)": np.log(sizes)}
    truth = np.array([-3.0, 1.5, 1.2, 0.3, -0.1])
    x = feature_matrix(FEATURES_V1, terms)
    correct = rng.random(len(x)) < 1 / (1 + np.exp(-x @ truth))
    assert fit_logistic(x, correct) == pytest.approx(truth, abs=0.12)


def test_apply_save_and_load(tmp_path: Path) -> None:
    """A calibration of the first format (the peak and the size alone) applies as it was fitted, and saves and
    loads with its features; one that names a feature nobody computes does not load."""
    cal = ScoreCalibration({"ripe": [-4.9, 1.5, 2.5, 0.5, -0.26]}, {"weights": "x.pt"}, FEATURES_V1)
    scores = np.array([0.5, 0.5, 0.5, 0.2, 0.8])
    boxes = np.array([_square(5.0), _square(20.0), _square(60.0), _square(20.0), _square(20.0)])
    out = cal.apply(scores, boxes, ["ripe", "ripe", "ripe", "ripe", "unripe"], (640, 480), BASE)
    assert out[0] < out[1] < out[2]  # at one peak, larger boxes are likelier right
    assert out[3] < out[1]  # at one size, higher peaks are
    assert out[4] == 0.8  # a label without coefficients keeps its raw score
    logit = np.array([-4.9, 1.5, 2.5, 0.5, -0.26]) @ [1, 0, np.log(20), 0, np.log(20) ** 2]  # a peak of 0.5: logit 0
    assert out[1] == pytest.approx(1 / (1 + np.exp(-logit)))
    path = tmp_path / "c.calibration.json"
    cal.save(path)
    assert ScoreCalibration.load(path) == cal
    body = json.loads(path.read_text())
    body["features"] = ["1", "logit(score)", "log(size)", "logit(score) * log(size)", "log(colour)"]
    path.write_text(json.dumps(body))
    with pytest.raises(ValueError, match="unknown calibration feature 'log\\(colour\\)'"):
        ScoreCalibration.load(path)
    body["features"] = ["1", "logit(score)"]
    path.write_text(json.dumps(body))
    with pytest.raises(ValueError, match="5 coefficients for 2 features"):
        ScoreCalibration.load(path)
    assert calibration_path(Path("w/berrynet.pt")) == Path("w/berrynet.calibration.json")


def test_the_new_terms_tell_a_tip_view_and_a_sliver_at_the_edge_apart() -> None:
    """With a weight on "small input" and one on "at edge", the same peak and size score lower in a tip frame and
    lower again for a box against the frame's edge."""
    w = [0.0] * len(FEATURES)
    w[FEATURES.index("logit(score)")] = 1.0
    w[FEATURES.index("small input")] = -0.5
    w[FEATURES.index("at edge")] = -1.0
    cal = ScoreCalibration({"ripe": w})
    boxes = np.array([_square(20.0), _square(20.0, x=0.0)])
    base = cal.apply(np.array([0.5, 0.5]), boxes, ["ripe", "ripe"], (640, 480), BASE)
    tip = cal.apply(np.array([0.5, 0.5]), boxes, ["ripe", "ripe"], (320, 240), TIP)
    assert base[0] == pytest.approx(0.5) and tip[0] == pytest.approx(1 / (1 + np.exp(0.5)))
    assert tip[1] == pytest.approx(1 / (1 + np.exp(1.5))) and base[1] == pytest.approx(1 / (1 + np.exp(1.0)))


def test_the_detector_scores_with_the_calibration_beside_its_weights(tmp_path: Path) -> None:
    from sim.snapshot import take_snapshot

    weights = tmp_path / "net.pt"
    shutil.copy(DEFAULT_WEIGHTS, weights)
    image = take_snapshot("base", seed=21).base_rgb
    raw = LearnedDetector(weights).detect(image, threshold=0.05)
    assert raw and LearnedDetector(weights).calibration is None
    constant = [float(np.log(0.9 / 0.1))] + [0.0] * (len(FEATURES) - 1)  # every ripe box: 0.9
    ScoreCalibration({"ripe": constant}).save(calibration_path(weights))
    calibrated = LearnedDetector(weights).detect(image, threshold=0.05)
    ripe = [d for d in calibrated if d.label == "ripe"]
    assert ripe and all(d.score == pytest.approx(0.9) for d in ripe)
    assert [d for d in calibrated if d.label == "unripe"] == [d for d in raw if d.label == "unripe"]
    assert LearnedDetector(weights, calibrate=False).detect(image, threshold=0.05) == raw
    # A calibration fitted on other weights (their bytes' digest differs) is not applied, and says so.
    ScoreCalibration({"ripe": constant}, {"weights_sha256": "0" * 64}).save(calibration_path(weights))
    with pytest.warns(UserWarning, match="fitted on other weights"):
        stale = LearnedDetector(weights)
    assert stale.calibration is None and stale.detect(image, threshold=0.05) == raw
    ScoreCalibration({"ripe": constant}, {"weights_sha256": weights_digest(weights)}).save(calibration_path(weights))
    assert LearnedDetector(weights).calibration is not None


def test_the_shipped_weights_have_their_calibration() -> None:
    cal = ScoreCalibration.load(calibration_path(DEFAULT_WEIGHTS))
    assert set(cal.coefficients) == {"ripe", "unripe"} and cal.fitted_on["weights"] == DEFAULT_WEIGHTS.name
    assert LearnedDetector().calibration == cal and cal.fits(DEFAULT_WEIGHTS)
    card = DEFAULT_WEIGHTS.with_name("MODEL_CARD.md").read_text()
    assert "detect2grasp detector calibrate" in card
    # Fitted on 600 renders: at the same peak a larger box is likelier right, in either camera.
    boxes = np.array([_square(6.0), _square(40.0)])
    for image_wh, box in (((640, 480), BASE), ((320, 240), TIP)):
        small, large = cal.apply(np.array([0.5, 0.5]), boxes, ["ripe", "ripe"], image_wh, box)
        assert large > small


@pytest.mark.slow
def test_calibrate_command_fits_on_rendered_images(tmp_path: Path) -> None:
    from server.cli import app

    runner = CliRunner()
    data = tmp_path / "renders"
    done = runner.invoke(app, ["detector", "dataset", "--out", str(data), "--images", "24", "--seed", "905"])
    assert done.exit_code == 0, done.output
    out = tmp_path / "cal.json"
    done = runner.invoke(app, ["detector", "calibrate", "--data", str(data), "--out", str(out)])
    assert done.exit_code == 0, done.output
    assert "ripe:" in done.output and "right" in done.output
    cal = ScoreCalibration.load(out)
    assert "ripe" in cal.coefficients and cal.fitted_on["images"] == 24
    assert cal.features == FEATURES
    # 24 renders fix the coefficients too loosely for claims about them (the shipped calibration's test makes
    # those); the fit must still give every box a probability.
    boxes = np.array([_square(6.0), _square(40.0), [0.0, 50, 10, 90]])
    scores = cal.apply(np.array([0.2, 0.5, 0.9]), boxes, ["ripe", "ripe", "ripe"], (640, 480), BASE)
    assert np.all((scores > 0) & (scores < 1))


def test_predict_and_eval_can_ask_for_the_peaks(tmp_path: Path) -> None:
    from PIL import Image

    from perception.cli import make_detector
    from server.cli import app
    from sim.snapshot import take_snapshot

    calibrated, raw = make_detector("berrynet", None), make_detector("berrynet", None, raw_scores=True)
    assert getattr(calibrated, "calibration", None) is not None and getattr(raw, "calibration", "x") is None
    (tmp_path / "images").mkdir()
    (tmp_path / "labels").mkdir()
    Image.fromarray(take_snapshot("base", seed=21).base_rgb).save(tmp_path / "images" / "a.png")
    (tmp_path / "labels" / "a.txt").write_text("")
    reports = []
    for extra in (["--reliability", str(tmp_path / "rel.png")], ["--raw-scores"]):
        args = ["detector", "eval", "--images", str(tmp_path / "images"), "--labels", str(tmp_path / "labels")]
        done = CliRunner().invoke(app, [*args, "--json", str(tmp_path / "r.json"), *extra])
        assert done.exit_code == 0, done.output
        reports.append(json.loads((tmp_path / "r.json").read_text()))
    assert [r["scores"] for r in reports] == ["calibrated (berrynet.calibration.json)", "heatmap peaks"]
    assert (tmp_path / "rel.png").is_file()


def test_reliability_bins_count_right_boxes_as_ap_matches_them(tmp_path: Path) -> None:
    from perception.gallery import reliability_bins, write_reliability_diagram

    truth = {"a": np.array([[0.0, 0, 10, 10], [20, 20, 30, 30]])}
    ignore = {"a": np.array([[40.0, 40, 50, 50]])}
    preds = {
        "a": [
            (0.95, np.array([0.0, 0, 10, 10])),  # right
            (0.91, np.array([0.0, 0, 10, 9])),  # the same fruit again: wrong
            (0.15, np.array([20.0, 20, 30, 30])),  # right
            (0.12, np.array([60.0, 60, 70, 70])),  # on nothing: wrong
            (0.5, np.array([40.0, 40, 50, 50])),  # on an ignore region only: left out
        ]
    }
    bins = reliability_bins(preds, truth, ignore)
    assert [n for n, _, _ in bins] == [0, 2, 0, 0, 0, 0, 0, 0, 0, 2]
    assert bins[1][2] == pytest.approx(0.5) and bins[9][2] == pytest.approx(0.5)
    assert bins[9][1] == pytest.approx(0.93)
    out = tmp_path / "r.png"
    write_reliability_diagram(out, bins, "hand-made")
    assert out.is_file() and out.stat().st_size > 1000

"""Score calibration: the logistic fit recovers a known model, the file round-trips, the detector applies it, and
the command fits one on rendered images."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from perception.learned import DEFAULT_WEIGHTS, LearnedDetector
from perception.scores import (
    FEATURES,
    ScoreCalibration,
    calibration_path,
    features,
    fit_logistic,
    weights_digest,
)


def test_the_fit_recovers_the_coefficients_that_drew_the_outcomes() -> None:
    rng = np.random.default_rng(0)
    scores, sizes = rng.uniform(0.05, 0.95, 40_000), np.exp(rng.uniform(np.log(4), np.log(200), 40_000))
    truth = np.array([-3.0, 1.5, 1.2, 0.3, -0.1])
    x = features(scores, sizes)
    correct = rng.random(len(x)) < 1 / (1 + np.exp(-x @ truth))
    assert fit_logistic(x, correct) == pytest.approx(truth, abs=0.12)


def test_apply_save_and_load(tmp_path: Path) -> None:
    cal = ScoreCalibration({"ripe": [-4.9, 1.5, 2.5, 0.5, -0.26]}, {"weights": "x.pt"})
    scores = np.array([0.5, 0.5, 0.5, 0.2, 0.8])
    sizes = np.array([5.0, 20.0, 60.0, 20.0, 20.0])
    out = cal.apply(scores, sizes, ["ripe", "ripe", "ripe", "ripe", "unripe"])
    assert out[0] < out[1] < out[2]  # at one peak, larger boxes are likelier right
    assert out[3] < out[1]  # at one size, higher peaks are
    assert out[4] == 0.8  # a label without coefficients keeps its raw score
    path = tmp_path / "c.calibration.json"
    cal.save(path)
    assert ScoreCalibration.load(path) == cal
    body = json.loads(path.read_text())
    body["features"] = ["1", "logit(score)"]
    path.write_text(json.dumps(body))
    with pytest.raises(ValueError, match="features"):
        ScoreCalibration.load(path)
    assert calibration_path(Path("w/berrynet.pt")) == Path("w/berrynet.calibration.json")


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
    # A larger box at the same peak is likelier right, as on the shipped calibration's 600 renders.
    small, large = cal.apply(np.array([0.5, 0.5]), np.array([6.0, 40.0]), ["ripe", "ripe"])
    assert large > small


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

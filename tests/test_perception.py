"""The detector's plumbing: letterboxing, targets and decoding, AP on hand-made cases, the CLI, localisation."""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from perception.camera import Intrinsics, project
from perception.color import ColorDetector
from perception.data import Sample, augment, ignore_weights, load_dataset, make_targets
from perception.detection import Detection, input_size_for, letterbox
from perception.learned import LearnedDetector
from perception.localize import LocalizationFailure, localize, uncut_center_px
from perception.metrics import average_precision, bootstrap_ap, iou_matrix, precision_recall
from perception.model import STRIDE, BerryNet, decode, focal_loss, fold_batchnorm, local_maxima
from perception.train import save_weights


@settings(max_examples=100, deadline=None)
@given(
    st.integers(16, 1500),
    st.integers(16, 1500),
    st.floats(0, 1),
    st.floats(0, 1),
    st.floats(0.01, 1),
    st.floats(0.01, 1),
)
def test_letterbox_round_trip(w: int, h: int, fx: float, fy: float, fw: float, fh: float) -> None:
    image = np.zeros((h, w, 3), np.uint8)
    size = input_size_for(w, h)
    inp, box = letterbox(image, size)
    assert inp.shape == (size[1], size[0], 3)
    assert size[0] % 16 == 0 and size[1] % 16 == 0
    b = np.array([[fx * w, fy * h, min(w, fx * w + fw * w), min(h, fy * h + fh * h)]])
    np.testing.assert_allclose(box.to_image(box.to_input(b)), b, atol=1e-6)
    inside = box.to_input(np.array([[0, 0, w, h]]))[0]
    assert inside[0] >= -0.5 and inside[1] >= -0.5 and inside[2] <= size[0] + 0.5 and inside[3] <= size[1] + 0.5


def test_input_sizes_for_both_cameras_and_photos() -> None:
    assert input_size_for(320, 240) == (320, 240)
    assert input_size_for(640, 480) == (640, 480)
    assert input_size_for(1280, 960) == (640, 480)
    assert input_size_for(960, 1280) == (480, 640)
    assert input_size_for(320, 240, max_side_px=160) == (160, 128)  # the servo's, as the harvest rows ran it
    assert input_size_for(1000, 667) == (640, 432)  # a 3:2 photo: 427 rows rounded up to 16


@pytest.mark.parametrize("h", [240, 120, 428, 64])
def test_the_network_takes_any_multiple_of_its_stride(h: int) -> None:
    """Stages halve rounding up; the pyramid's nearest upsampling to the finer map's size is then each coarse cell
    repeated twice, so the levels line up cell for cell whatever the input's size."""
    for n in (8, 15, 30, 4, 7):
        coarse = torch.arange(float((n + 1) // 2)).reshape(1, 1, -1, 1)
        up = torch.nn.functional.interpolate(coarse, size=(n, 1), mode="nearest")
        assert torch.equal(up, coarse.repeat_interleave(2, dim=2)[:, :, :n])
    net = BerryNet().eval()
    with torch.inference_mode():
        heat, size, offset = net(torch.rand(1, 3, h, 160))
    assert heat.shape == (1, 2, h // STRIDE, 160 // STRIDE) and size.shape[-2:] == offset.shape[-2:] == heat.shape[-2:]


def test_letterbox_places_content_by_scale_and_pad() -> None:
    image = np.zeros((100, 200, 3), np.uint8)
    image[40:60, 90:110] = 255
    inp, box = letterbox(image, (100, 100))
    assert box.scale == 0.5 and box.pad_y_px == 25 and box.pad_x_px == 0
    ys, xs = np.nonzero(inp[..., 0] > 128)
    assert xs.min() == 45 and ys.min() == 45


def test_iou_matrix() -> None:
    a = np.array([[0, 0, 10, 10]])
    b = np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30]])
    np.testing.assert_allclose(iou_matrix(a, b), [[1.0, 50 / 150, 0.0]])


def _boxes(*bs: tuple[float, float, float, float]) -> np.ndarray:
    return np.array(bs, float)


def test_ap_hand_made_cases() -> None:
    truth = {"a": _boxes((0, 0, 10, 10), (20, 20, 30, 30))}
    perfect = {"a": [(0.9, _boxes((0, 0, 10, 10))[0]), (0.8, _boxes((20, 20, 30, 30))[0])]}
    assert average_precision(perfect, truth).ap == pytest.approx(1.0)
    # A false positive ranked first: precision 1/2 at recall 1/2, then 2/3 at recall 1.
    fp_first = {"a": [(0.95, _boxes((50, 50, 60, 60))[0]), *perfect["a"]]}
    assert average_precision(fp_first, truth).ap == pytest.approx(0.5 * (2 / 3) + 0.5 * (2 / 3))
    half = {"a": [(0.9, _boxes((0, 0, 10, 10))[0])]}
    assert average_precision(half, truth).ap == pytest.approx(0.5)
    assert average_precision({}, truth).ap == 0.0
    # A duplicate of a matched box is a false positive.
    dup = {"a": [(0.9, _boxes((0, 0, 10, 10))[0]), (0.85, _boxes((0, 0, 10, 10))[0])]}
    r = average_precision(dup, truth)
    assert r.ap == pytest.approx(0.5) and r.n_predictions == 2 and r.n_true_positives == 1
    p, rec = precision_recall(fp_first, truth, threshold=0.85)
    assert (p, rec) == (pytest.approx(0.5), pytest.approx(0.5))


def test_bootstrap_draws_the_same_images_for_every_detector() -> None:
    """Two images with one fruit each: A finds both, B only the first. On a draw of k copies of the first image and
    2 - k of the second, B's AP is k / 2 and A's is 1, so B's mean over the draws is 1/2 and it is never better."""
    n_gt = {"a": 1, "b": 1}
    a = {"a": [(0.9, True)], "b": [(0.8, True)]}
    b = {"a": [(0.9, True)], "b": []}
    draws = bootstrap_ap([a, b], n_gt, resamples=4000, seed=3)
    assert draws.shape == (2, 4000)
    assert np.all(draws[0] == 1.0)
    assert set(np.unique(draws[1])) <= {0.0, 0.5, 1.0} and np.all(draws[1] <= draws[0])
    assert abs(draws[1].mean() - 0.5) < 0.03
    assert np.array_equal(draws, bootstrap_ap([a, b], n_gt, resamples=4000, seed=3))
    calls = []
    bootstrap_ap([a], n_gt, resamples=5, progress=calls.append)
    assert calls == [1] * 5


def test_targets_and_decode_agree() -> None:
    size = (320, 256)
    boxes = np.array([[100, 80, 124, 106], [200, 40, 260, 100]], np.float32)
    classes = np.array([0, 1])
    heat, wh, off, mask = make_targets(boxes, classes, size)
    assert heat.shape == (2, 64, 80) and mask.sum() == 2
    assert heat[0].max() == 1.0 and heat[1].max() == 1.0
    # Turn the targets into "perfect" network outputs and decode them.
    logits = torch.from_numpy(np.log(np.clip(heat, 1e-6, 1 - 1e-6) / (1 - np.clip(heat, 1e-6, 1 - 1e-6))))[None]
    out = decode(logits, torch.from_numpy(wh)[None], torch.from_numpy(off)[None], threshold=0.5)[0].numpy()
    assert len(out) == 2
    for box, cls in zip(boxes, classes, strict=True):
        row = out[out[:, 5] == cls][0]
        np.testing.assert_allclose(row[:4], box, atol=1e-3)


@pytest.mark.parametrize("shape", [(1, 2, 60, 80), (2, 2, 120, 160), (1, 2, 1, 1), (1, 1, 7, 2)])
def test_local_maxima_match_torch_pooling(shape: tuple[int, int, int, int]) -> None:
    """The decoder's 3x3 maxima are torch's max pooling value for value, plateaus and edges included, in either
    memory layout (the frozen graph returns channels-last heatmaps)."""
    x = torch.randn(shape, generator=torch.Generator().manual_seed(sum(shape))).mul_(3).round_()  # many ties
    for layout in (torch.contiguous_format, torch.channels_last):
        heat = torch.sigmoid(x).contiguous(memory_format=layout)
        assert torch.equal(local_maxima(heat), torch.nn.functional.max_pool2d(heat, 3, 1, 1))


def test_box_targets_around_the_centre_decode_the_same_box() -> None:
    """With ``reg_radius`` 1 the 3x3 cells about each centre learn its box, offsets measured from each cell; a
    centre cell keeps its own fruit's box even inside a neighbour's ring."""
    size = (320, 256)
    boxes = np.array([[100, 80, 124, 106], [122, 80, 134, 92]], np.float32)  # a large berry touching a small one
    classes = np.array([0, 0])
    heat, wh, off, mask = make_targets(boxes, classes, size, reg_radius=1)
    plain = make_targets(boxes, classes, size)
    np.testing.assert_array_equal(heat, plain[0])
    centres = mask == 1.0
    assert centres.sum() == 2 and (mask > 0).sum() > 2 and mask.max() == 1.0
    np.testing.assert_array_equal(wh[:, centres], plain[1][:, centres])
    np.testing.assert_array_equal(off[:, centres], plain[2][:, centres])
    ys, xs = np.nonzero(mask)
    for y, x in zip(ys, xs, strict=True):
        cx, cy = (x + off[0, y, x]) * STRIDE, (y + off[1, y, x]) * STRIDE
        w, h = np.exp(wh[:, y, x]) * STRIDE
        decoded = np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])
        assert min(np.abs(decoded - b).max() for b in boxes) < 1e-3  # every supervised cell decodes a real box


def test_network_shapes_and_folding() -> None:
    model = BerryNet().eval()
    x = torch.rand(1, 3, 256, 320)
    heat, size, offset = model(x)
    assert heat.shape == (1, 2, 256 // STRIDE, 320 // STRIDE)
    assert size.shape == offset.shape == (1, 2, 64, 80)
    with torch.no_grad():
        ref = model(x)
    folded = fold_batchnorm(model)
    with torch.no_grad():
        for a, b in zip(ref, folded(x), strict=True):
            torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "random.pt"
    save_weights(BerryNet(), path, {"note": "untrained, for plumbing tests"})
    return path


@pytest.mark.parametrize("shape", [(240, 320), (480, 640), (700, 1000), (1280, 960)])
def test_predictor_boxes_lie_in_the_image(random_weights: Path, shape: tuple[int, int]) -> None:
    det = LearnedDetector(random_weights, threshold=0.05)
    image = np.random.default_rng(0).integers(0, 255, (*shape, 3), dtype=np.uint8)
    found = det.detect(image)
    for d in found:
        assert 0 <= d.x1_px <= d.x2_px <= shape[1] and 0 <= d.y1_px <= d.y2_px <= shape[0]
        assert d.label in ("ripe", "unripe") and 0 <= d.score <= 1
    with pytest.raises(ValueError, match="RGB"):
        det.detect(np.zeros((10, 10), np.uint8))


def test_a_size_seen_twice_runs_frozen_with_the_eager_answers(random_weights: Path) -> None:
    det = LearnedDetector(random_weights, threshold=0.05)
    image = np.random.default_rng(1).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    eager = det.detect(image)
    assert not det._frozen and len(eager) > 0  # a size seen once stays eager
    frozen, again = det.detect(image), det.detect(image)
    assert list(det._frozen) == [(240, 320)]
    for runs in (frozen, again):
        assert [d.label for d in runs] == [d.label for d in eager]
        got = np.array([[d.x1_px, d.y1_px, d.x2_px, d.y2_px, d.score] for d in runs])
        want = np.array([[d.x1_px, d.y1_px, d.x2_px, d.y2_px, d.score] for d in eager])
        np.testing.assert_allclose(got, want, atol=1e-3)
    eager_only = LearnedDetector(random_weights, threshold=0.05, freeze=False)
    eager_only.prepare(320, 240)
    for _ in range(3):
        eager_only.detect(image)
    assert not eager_only._frozen
    det.prepare(640, 480)  # ahead of a stream: frozen before its first frame
    assert (480, 640) in det._frozen


def test_the_servo_detector_keeps_torch_to_the_loop_threads(random_weights: Path) -> None:
    from perception.learned import LOOP_THREADS

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        det = LearnedDetector.for_tip_camera(random_weights)
        assert torch.get_num_threads() == LOOP_THREADS == 1
        assert det.max_side_px < 320
    finally:
        torch.set_num_threads(before)


def test_color_detector_finds_a_red_berry() -> None:
    image = np.full((240, 320, 3), (40, 110, 40), np.uint8)
    cv2.circle(image, (100, 120), 18, (200, 20, 20), -1)
    cv2.circle(image, (220, 100), 14, (190, 220, 60), -1)
    found = ColorDetector().detect(image)
    ripe = [d for d in found if d.label == "ripe"]
    assert len(ripe) == 1
    assert ripe[0].center_px == pytest.approx((100.5, 120.5), abs=2)
    assert ripe[0].size_px == pytest.approx((37, 37), abs=3)


def _yolo_folder(root: Path) -> Path:
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    for i in range(3):
        image = np.full((240, 320, 3), (40, 110, 40), np.uint8)
        cv2.circle(image, (80 + 40 * i, 120), 15, (200, 20, 20), -1)
        cv2.imwrite(str(root / "images" / f"im{i}.jpg"), image[:, :, ::-1])
        (root / "labels" / f"im{i}.txt").write_text(
            f"0 {(80 + 40 * i + 0.5) / 320} {120.5 / 240} {31 / 320} {31 / 240}\n"
        )
    return root


def test_predict_writes_every_readable_image_and_names_the_unreadable(tmp_path: Path) -> None:
    """A broken file among the images costs its own line only: the rest are written, then it is named and the
    command fails (status 1), so a script notices."""
    from server.cli import app

    data = _yolo_folder(tmp_path / "data")
    (data / "images" / "im1b.jpg").write_bytes(b"not a JPEG")  # sorts between im1 and im2
    out = tmp_path / "pred.jsonl"
    result = CliRunner().invoke(
        app, ["detector", "predict", "--images", str(data / "images"), "--out", str(out), "--detector", "color"]
    )
    assert result.exit_code == 1
    assert "1 of 4 images could not be read" in result.output and "im1b.jpg" in result.output
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [line["image"] for line in lines] == ["im0.jpg", "im1.jpg", "im2.jpg"]
    assert all(line["boxes"] for line in lines)
    # A dataset's root instead of its images/ folder: no images there, and the message says where they are.
    result = CliRunner().invoke(app, ["detector", "predict", "--images", str(data), "--out", str(tmp_path / "x.jsonl")])
    assert isinstance(result.exception, ValueError) and f"its images are in {data / 'images'}" in str(result.exception)


def test_predict_and_eval_commands(tmp_path: Path) -> None:
    from server.cli import app

    data = _yolo_folder(tmp_path / "data")
    out = tmp_path / "pred.jsonl"
    runner = CliRunner()
    result = runner.invoke(
        app, ["detector", "predict", "--images", str(data / "images"), "--out", str(out), "--detector", "color"]
    )
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [line["image"] for line in lines] == ["im0.jpg", "im1.jpg", "im2.jpg"]
    box = lines[0]["boxes"][0]
    assert len(box) == 6 and box[5] == "ripe" and abs((box[0] + box[2]) / 2 - 80.5) < 3
    # --draw: each image again with its boxes, to look at; the box's outline is drawn red where it was found.
    drawn = tmp_path / "drawn"
    result = runner.invoke(app, ["detector", "predict", "--images", str(data / "images"), "--out", str(out),
                                 "--detector", "color", "--draw", str(drawn)])  # fmt: skip
    assert result.exit_code == 0 and f"drawn in {drawn}" in result.output, result.output
    assert sorted(p.name for p in drawn.iterdir()) == ["im0.jpg", "im1.jpg", "im2.jpg"]
    picture, original = cv2.imread(str(drawn / "im0.jpg")), cv2.imread(str(data / "images" / "im0.jpg"))
    x1, y1 = int(box[0]), int(box[1])  # the box's corner lies off the round fruit, on the green background
    assert picture.shape == (240, 320, 3) and picture[y1, x1, 2] > 180 > picture[y1, x1, 1], picture[y1, x1]
    assert original[y1, x1, 2] < 100  # green there before it was drawn
    assert np.abs(picture[5:15, 250:300].astype(int) - original[5:15, 250:300]).max() < 12  # away from boxes: as it was
    refused = runner.invoke(app, ["detector", "predict", "--images", str(data / "images"), "--out", str(out),
                                  "--detector", "color", "--draw", str(data / "images")])  # fmt: skip
    assert refused.exit_code == 2 and "would overwrite" in refused.output, refused.output
    strict = tmp_path / "strict.jsonl"
    result = runner.invoke(app, ["detector", "predict", "--images", str(data / "images"), "--out", str(strict),
                                 "--detector", "color", "--threshold", "0.99"])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert all(line["boxes"] == [] for line in map(json.loads, strict.read_text().splitlines()))  # fill < 0.99
    report_path = tmp_path / "report.json"
    result = runner.invoke(app, ["detector", "eval", "--images", str(data / "images"), "--labels", str(data / "labels"),
                                 "--detector", "color", "--json", str(report_path)])  # fmt: skip
    assert result.exit_code == 0, result.output
    report = json.loads(report_path.read_text())
    assert report["ripe_ap50"] == pytest.approx(1.0) and report["ripe_boxes"] == 3
    parts = report["by_fruit_size"]
    assert sum(part["ripe_boxes"] for part in parts.values()) == 3
    assert all(part["ripe_ap50"] == pytest.approx(1.0) for part in parts.values() if part["ripe_boxes"])
    assert {size: part["ripe_boxes"] for size, part in report["by_image_size"].items()} == {"320x240": 3}
    assert "by_fruit_size:" in result.output


class _SizedDelay:
    """No boxes; a 640x480 frame takes 5 ms more than a 320x240 one, so each size's timing shows which image it used."""

    name = "sized-delay"

    def detect(self, image: np.ndarray, threshold: float | None = None) -> list[Detection]:
        if image.shape[1] == 640:
            time.sleep(0.005)
        return []


def test_eval_times_each_image_size_on_an_image_of_that_size(tmp_path: Path) -> None:
    """A folder of tip-sized frames with one base-sized frame among them: the report times each size on one of its
    own images, and its headline latency is the largest size's, whichever image comes first."""
    from perception.evaluate import evaluate

    data = _yolo_folder(tmp_path / "data")
    cv2.imwrite(str(data / "images" / "im3.jpg"), np.full((480, 640, 3), 90, np.uint8))
    (data / "labels" / "im3.txt").write_text("")  # a frame without fruit, labelled so
    report = evaluate(_SizedDelay(), data / "images", data / "labels", progress=False)
    assert list(report.latency_by_image_size) == ["320x240", "640x480"]
    assert report.latency_image_size == "640x480"
    assert report.latency_by_image_size["640x480"].median_ms >= 5.0 > report.latency_by_image_size["320x240"].median_ms
    assert report.latency_median_ms == report.latency_by_image_size["640x480"].median_ms
    assert any(line.strip().startswith("640x480") and "ms" in line for line in report.lines())


def test_train_runs_resumes_and_fine_tunes(tmp_path: Path) -> None:
    from perception.train import TrainConfig, train

    data = _yolo_folder(tmp_path / "data")
    out = tmp_path / "w.pt"
    cfg = TrainConfig(epochs=1, batch_size=2, input_size=(128, 96))
    train([data], out, cfg, progress=False)
    assert out.is_file() and out.with_suffix(".pt.ckpt").is_file()
    # Resume: a second epoch continues from the checkpoint.
    train([data], out, TrainConfig(epochs=2, batch_size=2, input_size=(128, 96)), progress=False)
    assert json.loads(out.with_suffix(".json").read_text())["history"][-1]["epoch"] == 2
    tuned = tmp_path / "tuned.pt"
    train([data], tuned, cfg, init=out, progress=False)
    LearnedDetector(tuned).detect(np.zeros((240, 320, 3), np.uint8))


def test_train_builds_ahead_the_very_batches_a_plain_loop_builds(tmp_path: Path) -> None:
    """Batches built in the worker thread, one step ahead, equal those of plain calls in order on the same seed."""
    from perception.train import TrainConfig, _batch, _batches

    samples = load_dataset(_yolo_folder(tmp_path / "data"))
    cfg = TrainConfig(batch_size=1, input_size=(128, 96), zoom_prob=0.5, native_prob=0.5)
    order = np.array([2, 0, 1])
    rng = np.random.default_rng(7)
    plain = [_batch([samples[i]], cfg, rng) for i in order]
    ahead = list(_batches(samples, order, len(order), cfg, np.random.default_rng(7)))
    assert len(ahead) == len(plain) == 3
    for a, b in zip(ahead, plain, strict=True):
        assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not torch.equal(ahead[0][0], ahead[1][0])  # three different crops
    assert list(_batches(samples, order, 0, cfg, rng)) == []


def test_train_writes_the_moving_average_and_resumes_it(tmp_path: Path) -> None:
    """Three images in a batch of three: one step an epoch, so the average after step n is, by its ramp,
    d * (the average before) + (1 - d) * (the step's weights) with d = (1 + n) / (10 + n) below the decay."""
    from perception.train import TrainConfig, load_weights, train

    data = _yolo_folder(tmp_path / "data")
    base = tmp_path / "base.pt"
    train([data], base, TrainConfig(epochs=1, batch_size=3, input_size=(128, 96)), progress=False)
    init = {k: v.float() for k, v in load_weights(base)[0].items()}
    out = tmp_path / "ema.pt"
    ckpt_path = out.with_suffix(".pt.ckpt")
    before = init
    for epochs in (1, 2):  # the second call resumes from the checkpoint, average included
        cfg = TrainConfig(epochs=epochs, batch_size=3, input_size=(128, 96), ema_decay=0.5)
        train([data], out, cfg, init=base, progress=False)
        ckpt = torch.load(ckpt_path, weights_only=False)
        assert ckpt["ema_updates"] == epochs
        d = (1 + epochs) / (10 + epochs)
        written = load_weights(out)[0]
        moved = 0.0
        for k, v in ckpt["ema"].items():
            if not v.is_floating_point() or k.endswith("num_batches_tracked"):
                continue
            expected = d * before[k] + (1 - d) * ckpt["model"][k]
            assert torch.allclose(v, expected, atol=1e-6), k
            assert torch.equal(written[k], v.half()), k
            moved = max(moved, (ckpt["model"][k] - v).abs().max().item())
        assert moved > 0  # the average trails the weights
        before = {k: v.clone() for k, v in ckpt["ema"].items()}
    plain = tmp_path / "plain.pt"
    train([data], plain, TrainConfig(epochs=1, batch_size=3, input_size=(128, 96)), progress=False)
    with pytest.raises(ValueError, match="without --ema"):
        cfg = TrainConfig(epochs=2, batch_size=3, input_size=(128, 96), ema_decay=0.5)
        train([data], plain, cfg, progress=False)


@pytest.mark.parametrize(
    "command",
    [
        "train",
        "train without labels",
        "train, labels of other images",
        "eval",
        "eval without labels",
        "eval, labels of other images",
        "missing weights",
    ],
)
def test_detector_commands_say_what_is_wrong_without_a_traceback(
    command: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from server.cli import TRACEBACK_ENV, main

    empty = tmp_path / "empty"
    (empty / "images").mkdir(parents=True)
    (empty / "labels").mkdir()
    (empty / "labels" / "other.txt").write_text("0 0.5 0.5 0.1 0.1\n")
    photos = tmp_path / "images"  # tmp_path is then a dataset without labels/
    photos.mkdir()
    cv2.imwrite(str(photos / "a.jpg"), np.zeros((48, 64, 3), np.uint8))
    other = tmp_path / "other"  # a dataset whose label files name other images
    (other / "labels").mkdir(parents=True)
    shutil.copytree(photos, other / "images")
    (other / "labels" / "b.txt").write_text("0 0.5 0.5 0.1 0.1\n")
    args = {
        "train": (["train", "--data", str(empty), "--out", str(tmp_path / "w.pt")], "no images found"),
        "train without labels": (
            ["train", "--data", str(tmp_path), "--out", str(tmp_path / "w.pt")], "no labels folder at"
        ),
        "train, labels of other images": (
            ["train", "--data", str(other), "--out", str(tmp_path / "w.pt")], "none of the 1 images"
        ),
        "eval": (["eval", "--images", str(empty / "images"), "--labels", str(empty / "labels")], "no images in"),
        "eval without labels": (
            ["eval", "--images", str(photos), "--labels", str(tmp_path / "nowhere")], "no labels folder at"
        ),
        "eval, labels of other images": (
            ["eval", "--images", str(photos), "--labels", str(empty / "labels")], "none of the 1 images"
        ),
        "missing weights": (
            ["predict", "--images", str(empty / "images"), "--out", str(tmp_path / "p.jsonl"), "--weights",
             str(tmp_path / "none.pt")],
            "no detector weights at",
        ),
    }  # fmt: skip
    argv, message = args[command]
    monkeypatch.delenv(TRACEBACK_ENV, raising=False)
    monkeypatch.setattr(sys, "argv", ["detect2grasp", "detector", *argv])
    with pytest.raises(SystemExit) as exit_info:
        main()
    err = capsys.readouterr().err
    flat = " ".join(err.replace("│", " ").split())  # a usage error comes in a box, its lines wrapped
    assert exit_info.value.code == 2 and message in flat and "Traceback" not in err
    assert not (tmp_path / "w.pt").exists()
    monkeypatch.setenv(TRACEBACK_ENV, "1")  # asked for, the exception itself comes through
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        main()


def test_a_set_where_some_images_lack_a_label_file_is_scored_with_a_one_line_warning(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Our writers give every image a label file, so a set where some lack one may have lost them: it is still
    scored (those images as without fruit, YOLO's convention), and the command line says how many, in one line."""
    import warnings

    from perception.data import MissingLabelsWarning, labelled_images
    from server.cli import TRACEBACK_ENV, main

    data = tmp_path / "set"
    (data / "images").mkdir(parents=True)
    (data / "labels").mkdir()
    for name in "abcde":
        cv2.imwrite(str(data / "images" / f"{name}.png"), np.zeros((48, 64, 3), np.uint8))
    (data / "labels" / "a.txt").write_text("0 0.5 0.5 0.2 0.2\n")
    with pytest.warns(MissingLabelsWarning, match=r"4 of the 5 images .* \(b.png, c.png, d.png and others\)"):
        assert [p.name for p in labelled_images(data / "images", data / "labels")] == [f"{n}.png" for n in "abcde"]
    for name in "bcde":  # every image labelled (empty files included): no warning
        (data / "labels" / f"{name}.txt").write_text("")
    with warnings.catch_warnings():
        warnings.simplefilter("error", MissingLabelsWarning)
        assert len(labelled_images(data / "images", data / "labels")) == 5
    (data / "labels" / "e.txt").unlink()
    monkeypatch.delenv(TRACEBACK_ENV, raising=False)
    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)  # main() sets its own; put it back after
    out = tmp_path / "report.json"
    argv = ["eval", "--images", str(data / "images"), "--labels", str(data / "labels"), "--detector", "color"]
    monkeypatch.setattr(sys, "argv", ["detect2grasp", "detector", *argv, "--json", str(out)])
    with warnings.catch_warnings():
        warnings.simplefilter("always", MissingLabelsWarning)
        with pytest.raises(SystemExit) as exit_info:
            main()
    assert exit_info.value.code == 0
    err = capsys.readouterr().err
    warning = [line for line in err.splitlines() if line.startswith("Warning:")]
    assert warning == [
        f"Warning: 1 of the 5 images in {data / 'images'} has no label file in {data / 'labels'} (e.png); "
        "they count as images without fruit"
    ]
    assert json.loads(out.read_text())["images"] == 5


def test_giou_loss_on_hand_made_boxes() -> None:
    from perception.train import giou_loss

    def maps(w: float, h: float, ox: float, oy: float) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.tensor([math.log(w), math.log(h)]).view(1, 2, 1, 1), torch.tensor([ox, oy]).view(1, 2, 1, 1)

    same = giou_loss(*maps(3, 2, 0.5, 0.5), *maps(3, 2, 0.5, 0.5))
    assert same.shape == (1, 1, 1) and same.item() == pytest.approx(0.0, abs=1e-6)
    # Half the width, same centre: IoU 0.5, the hull is the larger box, so GIoU = IoU.
    assert giou_loss(*maps(1, 2, 0, 0), *maps(2, 2, 0, 0)).item() == pytest.approx(0.5)
    # Two unit boxes a gap of 1 apart: IoU 0, hull 3 x 1 with 1 of it empty, GIoU = -1/3.
    assert giou_loss(*maps(1, 1, 0, 0), *maps(1, 1, 2, 0)).item() == pytest.approx(1 + 1 / 3)


def test_relative_offset_weighs_a_small_box_centre_error_more() -> None:
    """The same 0.2-cell centre error on a 1-cell and a 10-cell box: alike by default; with
    ``offset_relative=3`` the small box's weighs 3 / 1 = 3 and the large one's 3 / 10, raised to the floor 0.5."""
    from perception.train import TrainConfig, loss_terms

    wh = torch.log(torch.tensor([1.0, 10.0])).view(1, 1, 1, 2).expand(1, 2, 1, 2).contiguous()
    off = torch.full((1, 2, 1, 2), 0.5)
    mask = torch.ones(1, 1, 2)

    def model(x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return torch.zeros(1, 2, 1, 2), wh, off + 0.2

    batch = (torch.zeros(1, 3, 4, 8), torch.zeros(1, 2, 1, 2), wh, off, mask, torch.ones(1, 1, 2))
    plain = loss_terms(model, batch, TrainConfig())[1]["offset"]  # type: ignore[arg-type]
    relative = loss_terms(model, batch, TrainConfig(offset_relative=3.0))[1]["offset"]  # type: ignore[arg-type]
    assert plain == pytest.approx(2 * 0.2 * 2 / 2)
    assert relative == pytest.approx(2 * 0.2 * (3.0 + 0.5) / 2)


def test_train_with_the_box_loss_reports_it(tmp_path: Path) -> None:
    from perception.train import TrainConfig, load_weights, train

    out = tmp_path / "g.pt"
    cfg = TrainConfig(epochs=1, batch_size=2, input_size=(128, 96), box_iou_weight=1.0)
    train([_yolo_folder(tmp_path / "data")], out, cfg, progress=False)
    last = load_weights(out)[1]["history"][-1]
    assert 0.0 <= last["box"] <= 2.0 and last["loss"] > last["heat"]


def test_architecture_travels_with_the_weights(tmp_path: Path) -> None:
    from perception.model import ARCHITECTURES, build_model
    from perception.train import TrainConfig, load_weights, train

    small, medium = build_model("small"), build_model("medium")
    assert sum(p.numel() for p in medium.parameters()) > 3 * sum(p.numel() for p in small.parameters())
    with pytest.raises(ValueError, match="small, medium"):
        build_model("huge")
    data = _yolo_folder(tmp_path / "data")
    out = tmp_path / "m.pt"
    train([data], out, TrainConfig(epochs=1, batch_size=2, input_size=(128, 96), arch="medium"), progress=False)
    assert load_weights(out)[1]["arch"] == "medium"
    det = LearnedDetector(out)
    assert det.model.s32[0][1][0].out_channels == ARCHITECTURES["medium"]["channels"][4]
    det.detect(np.zeros((240, 320, 3), np.uint8))
    # Fine-tuning keeps the architecture of the weights it starts from, whatever the config says.
    tuned = tmp_path / "tuned.pt"
    train([data], tuned, TrainConfig(epochs=1, batch_size=2, input_size=(128, 96)), init=out, progress=False)
    assert load_weights(tuned)[1]["arch"] == "medium"


def test_augment_keeps_boxes_on_the_berry() -> None:
    image = np.full((240, 320, 3), (40, 110, 40), np.uint8)
    cv2.circle(image, (160, 120), 20, (200, 20, 20), -1)
    sample = Sample("x", image, np.array([[140, 100, 181, 141]], np.float32), np.array([0]))
    rng = np.random.default_rng(0)
    for _ in range(20):
        img, boxes, _, _ = augment(sample, (160, 128), rng)
        assert img.shape == (128, 160, 3)
        for b in boxes:
            patch = img[int(b[1]) + 2 : int(b[3]) - 2, int(b[0]) + 2 : int(b[2]) - 2].astype(int)
            if patch.size:
                assert (patch[..., 0] > patch[..., 1]).mean() > 0.5


def _red_berry_on_green(size: tuple[int, int], centre: tuple[int, int], radius: int) -> Sample:
    """One red disc on a green field, labelled ripe, its box the disc's extent."""
    image = np.full((size[1], size[0], 3), (40, 110, 40), np.uint8)
    cv2.circle(image, centre, radius, (200, 20, 20), -1)
    (x, y), r = centre, radius
    return Sample("x", image, np.array([[x - r, y - r, x + r, y + r]], np.float32), np.array([0]))


def test_zoomed_crops_enlarge_a_fruit_and_keep_it_in_view() -> None:
    """A small berry (12 px) in a wide image: a zoomed crop shows it 50-150 px across, its box still on it."""
    sample = _red_berry_on_green((640, 480), (500, 90), 6)
    rng = np.random.default_rng(1)
    sides = []
    for _ in range(20):
        img, boxes, _, _ = augment(sample, (192, 160), rng, zoom_prob=1.0)
        assert len(boxes) == 1  # the zoomed fruit is never cropped away
        b = boxes[0]
        sides.append(max(b[2] - b[0], b[3] - b[1]))
        patch = img[int(b[1]) + 4 : int(b[3]) - 4, int(b[0]) + 4 : int(b[2]) - 4].astype(int)
        assert (patch[..., 0] > patch[..., 1]).mean() > 0.5
    assert min(sides) >= 45 and max(sides) <= 155 and max(sides) - min(sides) > 30


def test_native_scale_crops_keep_the_cameras_pixels() -> None:
    """``native_prob`` 1: every crop shows the image at 0.8-1.25 of its own scale (a 12 px berry stays 10-15 px)."""
    sample = _red_berry_on_green((320, 240), (160, 120), 6)
    rng = np.random.default_rng(2)
    sides = []
    for _ in range(30):
        _, boxes, _, _ = augment(sample, (192, 160), rng, native_prob=1.0)
        sides += [max(b[2] - b[0], b[3] - b[1]) for b in boxes]
    assert sides and min(sides) >= 12 * 0.8 - 0.5 and max(sides) <= 12 * 1.25 + 0.5


def test_load_dataset_maps_classes(tmp_path: Path) -> None:
    data = _yolo_folder(tmp_path / "data")
    assert all(len(s.classes) == 1 for s in load_dataset(data))
    assert all(len(s.classes) == 0 for s in load_dataset(data, class_map={1: 0}))
    assert all(len(s.ignore_px) == 0 for s in load_dataset(data))  # no ignore folder: no ignore regions


def test_ignore_regions_are_read_carried_through_crops_and_spare_the_loss(tmp_path: Path) -> None:
    """A berry too hidden to label is an ignore region: loaded from ignore/, moved with the image by the
    augmentation, joined by labels a crop cuts, and a detection firing there costs the loss nothing."""
    data = _yolo_folder(tmp_path / "data")
    (data / "ignore").mkdir()
    (data / "ignore" / "im0.txt").write_text(f"1 {250 / 320} {60 / 240} {20 / 320} {20 / 240}\n")
    sample = next(s for s in load_dataset(data) if s.name == "im0")
    np.testing.assert_allclose(sample.ignore_px, [[240, 50, 260, 70]], atol=1e-3)
    rng = np.random.default_rng(0)
    cut_to_ignore = 0
    for _ in range(40):
        _, boxes, classes, ignore = augment(sample, (160, 128), rng)
        assert len(boxes) == len(classes) and ignore.shape[1] == 4
        for b in ignore:  # at least partly inside the crop
            assert b[0] < 160 and b[1] < 128 and b[2] > 0 and b[3] > 0
        cut_to_ignore += len(boxes) == 0 and len(ignore) > 0
    assert cut_to_ignore > 0  # some crops cut the labelled berry to less than half: it became an ignore region
    # The heatmap cells an ignore region touches weigh nothing among the negatives.
    w = ignore_weights(np.array([[40, 20, 52, 30]], np.float32), (160, 128))
    assert w.shape == (32, 40) and w[5:8, 10:13].max() == 0.0 and w.sum() == 32 * 40 - 9
    target = torch.zeros(1, 2, 32, 40)
    logits = torch.full((1, 2, 32, 40), -6.0)
    firing = logits.clone()
    firing[0, 0, 6, 11] = 3.0  # a confident peak inside the ignore region
    weight = torch.from_numpy(w)[None]
    assert focal_loss(firing, target, weight).item() == pytest.approx(focal_loss(logits, target, weight).item())
    assert focal_loss(firing, target).item() > 10 * focal_loss(logits, target).item()


def test_eval_counts_a_detection_on_an_ignore_region_as_neither_right_nor_wrong(tmp_path: Path) -> None:
    """Three labelled berries and a fourth drawn but listed as an ignore region: without --ignore its detection
    is a false positive, with it the colour detector's ripe AP is perfect."""
    from server.cli import app

    data = _yolo_folder(tmp_path / "data")
    image = cv2.imread(str(data / "images" / "im0.jpg"))
    cv2.circle(image, (260, 60), 15, (20, 20, 200), -1)  # BGR: a red berry, unlabelled
    cv2.imwrite(str(data / "images" / "im0.jpg"), image)
    (data / "ignore").mkdir()
    (data / "ignore" / "im0.txt").write_text(f"0 {260.5 / 320} {60.5 / 240} {31 / 320} {31 / 240}\n")
    runner = CliRunner()
    reports = []
    for extra in ([], ["--ignore", str(data / "ignore")]):
        out = tmp_path / f"r{len(extra)}.json"
        args = ["detector", "eval", "--images", str(data / "images"), "--labels", str(data / "labels"),
                "--detector", "color", "--json", str(out), *extra]  # fmt: skip
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
        reports.append(json.loads(out.read_text()))
    assert reports[0]["ignore_regions"] == 0 and reports[1]["ignore_regions"] == 1
    assert reports[0]["ripe_precision"] < 1.0 and reports[0]["ripe_ap50"] < 1.0
    assert reports[1]["ripe_precision"] == pytest.approx(1.0) and reports[1]["ripe_ap50"] == pytest.approx(1.0)
    result = runner.invoke(app, ["detector", "eval", "--images", str(data / "images"), "--labels",
                                 str(data / "labels"), "--ignore", str(tmp_path / "nowhere")])  # fmt: skip
    assert result.exit_code != 0 and "no ignore folder" in str(result.exception or result.output)


def _with_unripe_fruit(root: Path) -> Path:
    """``_yolo_folder`` with an unripe fruit labelled beside the first image's berry."""
    data = _yolo_folder(root)
    label = data / "labels" / "im0.txt"
    label.write_text(label.read_text() + f"1 {260.5 / 320} {60.5 / 240} {31 / 320} {31 / 240}\n")
    return data


class _Scripted:
    """Boxes each image's berry, the second image's 13 px off (IoU 0.41), and puts a ripe box on the unripe fruit;
    ``extra``: more boxes on the third image."""

    name = "scripted"

    def __init__(self, extra: tuple[Detection, ...] = ()) -> None:
        self.extra = list(extra)

    def detect(self, image: np.ndarray, threshold: float | None = None) -> list[Detection]:
        xs = np.nonzero(image[:, :, 0] > 150)[1]
        u = round((xs.mean() - 80) / 40)  # which image: its berry is at x = 80 + 40 i
        cx = 80.5 + 40 * u + (13 if u == 1 else 0)
        out = [Detection(cx - 15.5, 105, cx + 15.5, 136, 0.9 - 0.1 * u, "ripe")]
        if u == 0:
            out.append(Detection(245, 45, 276, 76, 0.95, "ripe"))
        return out + (self.extra if u == 2 else [])


def test_eval_says_what_localisation_and_ripeness_calls_cost(tmp_path: Path) -> None:
    """Three ripe berries, one unripe fruit labelled beside the first. A scripted detector puts its top box, ripe,
    on the unripe fruit, boxes the first and third berries exactly and the second 13 px off (IoU 0.41): AP50 1/3,
    at IoU 0.3 the shifted box counts (3/4), and with ripe boxes on unripe fruit left out, 1/3 + 1/3 * 2/3."""
    from perception.evaluate import evaluate

    data = _with_unripe_fruit(tmp_path / "data")
    report = evaluate(_Scripted(), data / "images", data / "labels", progress=False)
    assert report.ripe_ap50 == pytest.approx(1 / 3)
    assert report.ripe_ap30 == pytest.approx(3 / 4)
    assert report.ripe_ap50_unripe_ignored == pytest.approx(1 / 3 + 2 / 9)
    assert report.ripe_boxes == 3 and report.all_boxes == 4


def test_compare_ranks_like_eval_and_measures_each_detector_against_the_first(tmp_path: Path) -> None:
    """The colour detector boxes the three berries (AP 1 on every draw); the scripted one gets eval's 1/3, so it is
    2/3 under the colour detector and never better on any draw."""
    from perception.evaluate import compare

    data = _with_unripe_fruit(tmp_path / "data")
    report = compare({"color": ColorDetector(), "scripted": _Scripted()}, data / "images", data / "labels",
                     resamples=300, progress=False)  # fmt: skip
    first, second = report.detectors
    assert (report.images, report.ripe_boxes, report.resamples) == (3, 3, 300)
    assert first.ripe_ap50 == pytest.approx(1.0) and first.ripe_ap50_ci95 == (pytest.approx(1.0), pytest.approx(1.0))
    assert first.difference is None and first.share_not_better is None
    assert second.ripe_ap50 == pytest.approx(1 / 3) and second.difference == pytest.approx(-2 / 3)
    assert second.share_not_better == 1.0 and second.difference_ci95 is not None and second.difference_ci95[1] <= 0
    assert second.ripe_ap50_ci95[0] <= 1 / 3 <= second.ripe_ap50_ci95[1]
    assert any("scripted" in line and "not better in 100.0%" in line for line in report.lines())


def test_compare_command(tmp_path: Path, random_weights: Path) -> None:
    from server.cli import app

    data = _yolo_folder(tmp_path / "data")
    out = tmp_path / "compare.json"
    runner = CliRunner()
    base = ["detector", "compare", "--images", str(data / "images"), "--labels", str(data / "labels")]
    result = runner.invoke(app, [*base, "--weights", str(random_weights), "--color", "--resamples", "50",
                                 "--json", str(out)])  # fmt: skip
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert [d["name"] for d in report["detectors"]] == [str(random_weights), "color"]
    assert report["detectors"][1]["ripe_ap50"] == pytest.approx(1.0) and report["resamples"] == 50
    result = runner.invoke(app, base)
    assert result.exit_code != 0 and "at least one --weights" in result.output
    result = runner.invoke(app, [*base, "--weights", str(random_weights), "--weights", str(random_weights)])
    assert result.exit_code != 0 and "named twice" in result.output


def test_eval_breaks_ripe_ap_down_by_how_visible_the_fruit_are(tmp_path: Path) -> None:
    """The scripted detector again (its top ripe box on the unripe fruit, the second berry 13 px off). With the
    second berry 40% visible and the others whole, the fruit at least half visible are the first and the third, both
    found (as are 2/3 of all the fruit, by image size too). The box on the unripe fruit still ranks first and the
    shifted box, matching nothing at IoU 0.5, is still a false positive: AP 1/2. Every ripe box counted, recall is
    2/3: the ceiling of AP50 1/3. A visibility file with the wrong number of lines is an error."""
    from perception.evaluate import evaluate

    data = _with_unripe_fruit(tmp_path / "data")
    (data / "visibility").mkdir()
    for stem, lines in (("im0", "1.0\n0.7\n"), ("im1", "0.4\n"), ("im2", "0.95\n")):
        (data / "visibility" / f"{stem}.txt").write_text(lines)
    plain = evaluate(_Scripted(), data / "images", data / "labels", progress=False)
    assert plain.ripe_ap50_half_visible is None and plain.by_visibility == {}
    assert plain.ripe_recall_ceiling == pytest.approx(2 / 3)
    report = evaluate(_Scripted(), data / "images", data / "labels", progress=False, visibility_dir=data / "visibility")
    assert report.ripe_ap50 == pytest.approx(1 / 3)
    assert report.ripe_ap50_half_visible == pytest.approx(1 / 2)
    parts = {k: (v.ripe_ap50, v.ripe_boxes, v.ripe_found) for k, v in report.by_visibility.items()}
    assert parts["under half visible"] == (0.0, 1, 0.0)
    assert parts["half to 80% visible"][1] == 0
    assert parts["80% visible and more"] == (pytest.approx(1 / 2), 2, 1.0)
    assert report.by_image_size["320x240"].ripe_found == pytest.approx(2 / 3)
    assert any("ripe_ap50_half_visible" in line for line in report.lines())
    (data / "visibility" / "im1.txt").write_text("0.4\n0.5\n")
    with pytest.raises(ValueError, match="2 visible shares for 1 labelled boxes"):
        evaluate(_Scripted(), data / "images", data / "labels", progress=False, visibility_dir=data / "visibility")


def test_eval_gallery_shows_the_missed_fruit_and_the_boxes_on_no_fruit(tmp_path: Path) -> None:
    """The scripted detector misses the second berry at IoU 0.5. Its ripe box on the unripe fruit is a wrong
    ripeness call, not a box "on no fruit"; one more on bare leaves is, and one there under the operating threshold
    is not shown."""
    from perception.evaluate import evaluate
    from perception.gallery import TILE_PX, write_error_gallery

    data = _with_unripe_fruit(tmp_path / "data")
    scripted = _Scripted((Detection(20, 200, 40, 220, 0.8, "ripe"), Detection(280, 200, 300, 220, 0.1, "ripe")))
    gallery = tmp_path / "gallery"
    evaluate(scripted, data / "images", data / "labels", progress=False, gallery_dir=gallery)
    misses = cv2.imread(str(gallery / "misses.png"))
    false = cv2.imread(str(gallery / "false_positives.png"))
    assert misses.shape[0] == TILE_PX and false.shape[0] == TILE_PX  # one row each
    assert misses[:, TILE_PX:].max() == 0 and misses[:, :TILE_PX].max() > 0  # one tile: the shifted berry
    assert false[:, TILE_PX:].max() == 0 and false[:, :TILE_PX].max() > 0  # one tile: the box on leaves
    truth = {"a": np.array([[10.0, 10, 30, 30]])}
    counts = write_error_gallery(
        tmp_path / "g2", {"a": data / "images" / "im0.jpg"}, truth, truth, {"a": []}, threshold=0.3
    )
    assert counts == {"misses": 1, "false_positives": 0}
    from server.cli import app

    args = ["detector", "eval", "--images", str(data / "images"), "--labels", str(data / "labels"),
            "--detector", "color", "--gallery", str(tmp_path / "g3")]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "error gallery" in result.output and (tmp_path / "g3" / "false_positives.png").is_file()
    assert (tmp_path / "g3" / "small.png").is_file()


def test_small_fruit_sheet_draws_each_small_size_in_rows_of_its_own(tmp_path: Path) -> None:
    """Three ripe labels of about 5, 12 and 24 px; a ripe box at the threshold on the 12 px one, another under it
    on the 5 px one. The sheet shows the first two only, each bin in a row of its own, each label as a bare
    crop then one with its boxes; only the 12 px one counts as found."""
    from perception.gallery import COLUMNS, TILE_PX, write_small_fruit_sheet

    image = np.full((120, 160, 3), 90, np.uint8)
    truth = np.array([[20.0, 20, 25, 25], [60, 20, 72, 32], [100, 40, 124, 64]])
    for x1, y1, x2, y2 in truth:
        cv2.circle(image, (int((x1 + x2) / 2), int((y1 + y2) / 2)), int((x2 - x1) / 2), (200, 30, 20), -1)
    cv2.imwrite(str(tmp_path / "a.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    preds = {"a": [(0.9, np.array([60.0, 21, 72, 32])), (0.1, np.array([20.0, 20, 25, 25]))]}
    sheet_path = tmp_path / "small.png"
    bins = [(0.0, 8.0), (8.0, 16.0)]  # the evaluation's two smallest
    counts = write_small_fruit_sheet(sheet_path, {"a": tmp_path / "a.png"}, {"a": truth}, preds, 0.3, bins)
    assert counts == {"0-8 px": (1, 0), "8-16 px": (1, 1)}
    sheet = cv2.cvtColor(cv2.imread(str(sheet_path)), cv2.COLOR_BGR2RGB)
    assert sheet.shape == (2 * TILE_PX, COLUMNS * TILE_PX, 3)  # one row a bin

    def drawn(tile: np.ndarray, full: tuple[bool, bool, bool]) -> int:
        """How many pixels of ``tile`` have exactly the channels ``full`` says bright: green or magenta lines."""
        return int(np.all((tile > 200) == np.array(full), axis=-1).sum())

    for row in range(2):
        bare, boxed, empty = (
            sheet[row * TILE_PX : (row + 1) * TILE_PX, c * TILE_PX : (c + 1) * TILE_PX] for c in range(3)
        )
        assert drawn(bare, (False, True, False)) == 0 and drawn(boxed, (False, True, False)) > 0
        assert empty.max() == 0
        assert (drawn(boxed, (True, False, True)) > 0) == (row == 1)  # the box under the threshold is not drawn
        assert (bare[..., 0] > 150).sum() > 0  # the berry itself, red, in the bare crop


# ----------------------------------------------------------------------------- localisation

K = Intrinsics.from_vertical_fov(640, 480, math.radians(42.5))


def _sphere_depth(center: np.ndarray, radius: float, background_m: float = 0.9) -> np.ndarray:
    vs, us = np.mgrid[0:480, 0:640] + 0.5
    rays = np.stack([(us - K.cx_px) / K.fx_px, (vs - K.cy_px) / K.fy_px, np.ones_like(us)], axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    b = rays @ center
    disc = b**2 - (center @ center - radius**2)
    t = b - np.sqrt(np.clip(disc, 0, None))
    depth = np.where(disc > 0, t * rays[..., 2], background_m)
    return depth.astype(np.float32)


def _box_of(center: np.ndarray, radius: float) -> Detection:
    u, v = project(K, center[None])[0]
    r = K.fx_px * radius / center[2]
    return Detection(u - r, v - r, u + r, v + r, 0.9, "ripe")


@pytest.mark.parametrize(
    "center", [np.array([0.0, 0.0, 0.35]), np.array([0.08, -0.05, 0.42]), np.array([-0.1, 0.06, 0.3])]
)
def test_localize_sphere_on_clean_depth(center: np.ndarray) -> None:
    depth = _sphere_depth(center, 0.012)
    loc = localize(_box_of(center, 0.012), depth, K, np.eye(4))
    assert loc.ok, loc.detail
    assert np.linalg.norm(loc.p_camera_m - center) < 0.002
    assert loc.radius_m == pytest.approx(0.012, abs=0.002)
    np.testing.assert_allclose(loc.p_base_m, loc.p_camera_m)


@pytest.mark.parametrize("side", ["left", "right", "top", "bottom"])
def test_localize_a_berry_cut_by_the_image_border(side: str) -> None:
    """The box is the visible part; its middle is not the berry's centre, the uncut extent gives the diameter."""
    r, z = 0.013, 0.36
    u_edge = {"left": 3.0, "right": 637.0, "top": 320.0, "bottom": 320.0}[side]
    v_edge = {"left": 240.0, "right": 240.0, "top": 3.0, "bottom": 477.0}[side]
    center = np.array([(u_edge - K.cx_px) / K.fx_px * z, (v_edge - K.cy_px) / K.fy_px * z, z])
    full = _box_of(center, r)
    cut = Detection(max(full.x1_px, 0), max(full.y1_px, 0), min(full.x2_px, 640), min(full.y2_px, 480), 0.9, "ripe")
    assert min(cut.size_px) < 0.7 * max(cut.size_px)  # about half the berry is outside the image
    loc = localize(cut, _sphere_depth(center, r), K, np.eye(4))
    assert loc.ok, loc.detail
    assert np.linalg.norm(loc.p_camera_m - center) < 0.003
    middle = np.array([(cut.center_px[0] - K.cx_px) / K.fx_px, (cut.center_px[1] - K.cy_px) / K.fy_px, 1.0])
    lateral_of_middle = np.linalg.norm(np.cross(middle / np.linalg.norm(middle), center))
    assert lateral_of_middle > 0.004  # the box's middle would have been this far off to the side


def test_a_box_cut_on_two_sides_keeps_its_middle() -> None:
    assert uncut_center_px((0.0, 0.0, 10.0, 30.0), 640, 480, K) == (5.0, 15.0)
    assert uncut_center_px((0.0, 100.0, 640.0, 130.0), 640, 480, K) == (320.0, 115.0)


def test_localize_survives_missing_and_flying_pixels() -> None:
    center, r = np.array([0.02, 0.01, 0.38]), 0.013
    depth = _sphere_depth(center, r)
    rng = np.random.default_rng(0)
    depth[rng.random(depth.shape) < 0.3] = 0.0
    box = _box_of(center, r)
    edge = np.zeros_like(depth, bool)
    y, x = int(box.center_px[1]), int(box.center_px[0])
    edge[y - 3 : y + 3, x - 3 : x + 3] = rng.random((6, 6)) < 0.5
    depth[edge] = rng.uniform(0.2, 0.9, int(edge.sum()))
    depth += rng.normal(0, 0.0008, depth.shape).astype(np.float32) * (depth > 0)
    loc = localize(box, depth, K, np.eye(4))
    assert loc.ok, loc.detail
    assert np.linalg.norm(loc.p_camera_m - center) < 0.004


def test_localize_reports_why_it_fails() -> None:
    center = np.array([0.0, 0.0, 0.4])
    box = _box_of(center, 0.012)
    assert localize(box, np.zeros((480, 640), np.float32), K, np.eye(4)).failure is LocalizationFailure.NO_DEPTH
    noisy = np.random.default_rng(1).uniform(0.2, 1.5, (480, 640)).astype(np.float32)
    assert localize(box, noisy, K, np.eye(4)).failure is LocalizationFailure.INCONSISTENT_DEPTH
    off = Detection(700, 500, 720, 520, 0.9, "ripe")
    assert localize(off, _sphere_depth(center, 0.012), K, np.eye(4)).failure is LocalizationFailure.BOX_OUTSIDE_IMAGE


def test_ignored_boxes_are_neither_missed_nor_false() -> None:
    truth = {"a": _boxes((0, 0, 10, 10))}
    ignore = {"a": _boxes((50, 50, 53, 53))}
    preds = {"a": [(0.9, _boxes((50, 50, 53, 53))[0]), (0.8, _boxes((0, 0, 10, 10))[0])]}
    assert average_precision(preds, truth).ap == pytest.approx(0.5)
    assert average_precision(preds, truth, ignore=ignore).ap == pytest.approx(1.0)


def test_ap_by_fruit_size_demands_only_the_fruit_of_that_size() -> None:
    truth = {"a": _boxes((0, 0, 40, 40), (100, 100, 106, 106))}
    # The large fruit found; the small one missed; a small false positive ranked first; a large one last.
    preds = {"a": [(0.95, _boxes((200, 200, 205, 205))[0]), (0.9, _boxes((0, 0, 40, 40))[0]),
                   (0.2, _boxes((300, 300, 340, 340))[0])]}  # fmt: skip
    large = average_precision(preds, truth, size_range=(32.0, float("inf")))
    # The small fruit and the small false positive are left out: the large fruit first, then a large error.
    assert large.n_ground_truth == 1 and large.n_predictions == 2 and large.ap == pytest.approx(1.0)
    small = average_precision(preds, truth, size_range=(0.0, 8.0))
    assert small.n_ground_truth == 1 and small.ap == 0.0
    # A prediction matching the small fruit counts for the small bin, however large the box it draws.
    hit = {"a": [(0.9, _boxes((100, 100, 106, 106))[0])]}
    assert average_precision(hit, truth, size_range=(0.0, 8.0)).ap == pytest.approx(1.0)
    assert average_precision(hit, truth, size_range=(32.0, float("inf"))).ap == 0.0


def test_a_torch_that_cannot_freeze_runs_the_net_eagerly(random_weights: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def no_trace(*args: object, **kwargs: object) -> None:
        raise RuntimeError("no TorchScript here")

    monkeypatch.setattr(torch.jit, "trace", no_trace)
    det = LearnedDetector(random_weights, threshold=0.05)
    image = np.random.default_rng(1).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    first = det.detect(image)
    with pytest.warns(UserWarning, match="eagerly"):
        second = det.detect(image)
    assert not det.freeze and not det._frozen
    assert [d.score for d in second] == pytest.approx([d.score for d in first])

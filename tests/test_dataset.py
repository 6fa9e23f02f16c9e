"""The synthetic training set: YOLO layout, valid labels, boxes on berries of the right class."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from server.cli import app


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    result = CliRunner().invoke(app, ["detector", "dataset", "--out", str(out), "--images", "6", "--seed", "3"])
    assert result.exit_code == 0, result.output
    return out


def test_yolo_layout(dataset: Path) -> None:
    images = sorted((dataset / "images").glob("*.jpg"))
    labels = sorted((dataset / "labels").glob("*.txt"))
    assert len(images) == 6 and [p.stem for p in images] == [p.stem for p in labels]
    assert (dataset / "classes.txt").read_text().split() == ["ripe", "unripe"]
    assert "names:" in (dataset / "data.yaml").read_text()
    shapes = {cv2.imread(str(p)).shape for p in images}
    assert shapes <= {(480, 640, 3), (240, 320, 3)}


def test_labels_are_valid(dataset: Path) -> None:
    n_boxes = 0
    for label in (dataset / "labels").glob("*.txt"):
        assert (dataset / "images" / f"{label.stem}.jpg").is_file()
        for line in label.read_text().splitlines():
            c, cx, cy, bw, bh = line.split()
            assert c in ("0", "1")
            cx, cy, bw, bh = map(float, (cx, cy, bw, bh))
            assert 0 <= cx <= 1 and 0 <= cy <= 1 and 0 < bw <= 1 and 0 < bh <= 1
            n_boxes += 1
    assert n_boxes >= 6


def test_each_label_has_its_visible_share_line_for_line(dataset: Path) -> None:
    """visibility/NAME.txt has one share per label line, each at least the labelling floor; over six dense views some
    labelled berries are partly hidden."""
    from perception.data import read_visibility
    from sim.dataset import MIN_VISIBLE_FRACTION

    shares = []
    for label in sorted((dataset / "labels").glob("*.txt")):
        n = len(label.read_text().splitlines())
        shares += read_visibility(dataset / "visibility" / label.name, n).tolist()
    assert len(shares) >= 6 and min(shares) >= MIN_VISIBLE_FRACTION and max(shares) <= 1.0
    assert min(shares) < 0.9 < max(shares)


def test_berries_too_hidden_to_label_are_written_as_ignore_regions(dataset: Path) -> None:
    """Every image has an ignore file (YOLO lines, valid boxes); over six dense views some berries are too
    hidden or too small to label, and none of them repeats a label."""
    from perception.data import read_yolo_labels

    n_regions = 0
    for image in (dataset / "images").glob("*.jpg"):
        h, w = cv2.imread(str(image)).shape[:2]
        regions, classes = read_yolo_labels(dataset / "ignore" / f"{image.stem}.txt", w, h)
        labels, _ = read_yolo_labels(dataset / "labels" / f"{image.stem}.txt", w, h)
        assert (dataset / "ignore" / f"{image.stem}.txt").is_file() and set(classes.tolist()) <= {0, 1}
        assert np.all(regions[:, 2] > regions[:, 0]) and np.all(regions[:, 3] > regions[:, 1])
        for r in regions:
            assert not any(np.allclose(r, b, atol=0.5) for b in labels)
        n_regions += len(regions)
    assert n_regions >= 1


def test_same_seed_same_images(dataset: Path, tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["detector", "dataset", "--out", str(tmp_path), "--images", "2", "--seed", "3"])
    assert result.exit_code == 0, result.output
    for p in sorted((tmp_path / "labels").glob("*.txt")):
        assert p.read_text() == (dataset / "labels" / p.name).read_text()
    a = cv2.imread(str(sorted((tmp_path / "images").glob("*.jpg"))[0]))
    b = cv2.imread(str(sorted((dataset / "images").glob("*.jpg"))[0]))
    assert np.array_equal(a, b)


def test_no_calyces_renders_the_same_views_without_them(dataset: Path, tmp_path: Path) -> None:
    """`--no-calyces` (the calyx ablation): the same worlds, cameras and light, so the same image names; only the
    sepals are missing, which shows in the pixels."""
    result = CliRunner().invoke(
        app, ["detector", "dataset", "--out", str(tmp_path), "--images", "2", "--seed", "3", "--no-calyces"]
    )
    assert result.exit_code == 0, result.output
    plain = sorted((tmp_path / "images").glob("*.jpg"))
    assert [p.name for p in plain] == [p.name for p in sorted((dataset / "images").glob("*.jpg"))[:2]]
    differ = [
        float(np.abs(cv2.imread(str(p)).astype(int) - cv2.imread(str(dataset / "images" / p.name)).astype(int)).mean())
        for p in plain
    ]
    assert max(differ) > 0.0 and min(differ) < 20.0, differ  # a few sepals, not another scene


def test_berry_shapes_render_the_same_views_with_taller_or_flatter_berries(dataset: Path, tmp_path: Path) -> None:
    """`--berry-shapes`: the same worlds, cameras and light (the same image names and label counts near the
    spheres'), the berries 0.8 to 1.35 times as tall as wide, so their boxes' height over width moves while the
    rest of the image stays close."""
    result = CliRunner().invoke(
        app, ["detector", "dataset", "--out", str(tmp_path), "--images", "3", "--seed", "3", "--berry-shapes"]
    )
    assert result.exit_code == 0, result.output
    shaped = sorted((tmp_path / "images").glob("*.jpg"))
    assert [p.name for p in shaped] == [p.name for p in sorted((dataset / "images").glob("*.jpg"))[:3]]
    aspect: dict[str, list[float]] = {"spheres": [], "shapes": []}
    for p in shaped:
        a, b = (cv2.imread(str(d / "images" / p.name)).astype(int) for d in (dataset, tmp_path))
        assert 0.0 < float(np.abs(a - b).mean()) < 20.0  # the fruit changed, not the scene
        for name, d in (("spheres", dataset), ("shapes", tmp_path)):
            rows = [line.split() for line in (d / "labels" / f"{p.stem}.txt").read_text().splitlines()]
            aspect[name] += [float(r[4]) * b.shape[0] / (float(r[3]) * b.shape[1]) for r in rows]  # h / w, px
        assert len(aspect["shapes"]) == pytest.approx(len(aspect["spheres"]), rel=0.25)
    # The elongation averages 1.075: the boxes come out taller for their width, as drawn.
    assert np.median(aspect["shapes"]) > np.median(aspect["spheres"]) + 0.02, aspect


@pytest.mark.parametrize(("share", "camera"), [("1", "tip"), ("0", "base")])
def test_tip_fraction_picks_the_camera(tmp_path: Path, share: str, camera: str) -> None:
    args = ["detector", "dataset", "--out", str(tmp_path), "--images", "3", "--seed", "5", "--tip-fraction", share]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    images = sorted((tmp_path / "images").glob("*.jpg"))
    assert len(images) == 3 and all(p.stem.endswith(f"_{camera}") for p in images)
    assert {cv2.imread(str(p)).shape[1] for p in images} == {320 if camera == "tip" else 640}
    bad = CliRunner().invoke(app, ["detector", "dataset", "--out", str(tmp_path / "x"), "--tip-fraction", "1.5"])
    assert bad.exit_code != 0 and not (tmp_path / "x").exists()


def test_recolouring_keeps_ripe_red_and_gives_some_unripe_berries_turning_colours() -> None:
    """Ripe berries stay pinkish to orange-red; unripe ones are green or turning (yellow-orange, hue 24-50 deg),
    so that a detector learns that an orange fruit is not ripe yet."""
    import colorsys

    import pybullet as pb

    from sim.config import get_scene
    from sim.dataset import randomize_colors
    from sim.world import SimWorld

    world = SimWorld(get_scene("high_tunnel"), seed=3)
    try:
        by_id = {b.id: b for b in world.truth.layout.berries}
        hues: dict[bool, list[float]] = {True: [], False: []}
        for seed in range(4):
            randomize_colors(world, np.random.default_rng(seed))
            for body, berry_id in world.truth.berry_bodies.items():
                r, g, b, _ = pb.getVisualShapeData(body, physicsClientId=world.client)[0][7]
                h = colorsys.rgb_to_hsv(r, g, b)[0] * 360.0
                hues[by_id[berry_id].ripe].append(h if h < 180.0 else h - 360.0)
    finally:
        world.close()
    ripe, unripe = np.array(hues[True]), np.array(hues[False])
    assert len(ripe) > 10 and len(unripe) > 10
    assert np.all((ripe >= -12.5) & (ripe <= 20.5))
    turning = (unripe >= 23.5) & (unripe <= 50.5)
    assert 0.1 < turning.mean() < 0.45
    assert np.all(turning | (unripe >= 54.5))  # the rest green to yellow-green


@pytest.mark.parametrize("flag", ["--no-distractors", "--no-berry-surfaces"])
def test_side_stream_passes_can_be_left_out_with_the_same_views_and_labels(
    dataset: Path, tmp_path: Path, flag: str
) -> None:
    """`--no-distractors`, `--no-berry-surfaces`: the painted distractors and the berries' shading and highlights
    come from side streams, so the same worlds, cameras, light and labels; only those pixels change."""
    result = CliRunner().invoke(
        app, ["detector", "dataset", "--out", str(tmp_path), "--images", "3", "--seed", "3", flag]
    )
    assert result.exit_code == 0, result.output
    plain = sorted((tmp_path / "images").glob("*.jpg"))
    assert [p.name for p in plain] == [p.name for p in sorted((dataset / "images").glob("*.jpg"))[:3]]
    for folder in ("labels", "ignore", "visibility"):
        for p in sorted((tmp_path / folder).glob("*.txt")):
            assert p.read_text() == (dataset / folder / p.name).read_text()
    differ = [
        float(np.abs(cv2.imread(str(p)).astype(int) - cv2.imread(str(dataset / "images" / p.name)).astype(int)).mean())
        for p in plain
    ]
    assert max(differ) > 0.0 and min(differ) < 20.0, differ


def test_distractors_leave_berries_and_the_robot_alone_and_land_on_leaves_and_ground() -> None:
    from sim.dataset import add_distractors

    h, w = 240, 320
    body = np.full((h, w), -1, np.int32)
    body[:, :100] = 5  # a leaf
    body[:, 100:200] = 9  # ground
    body[100:140, 140:180] = 2  # a berry on the ground
    body[:, 280:] = 1  # the robot
    rgb = np.full((h, w, 3), 120, np.uint8)
    changed = np.zeros((h, w), bool)
    for seed in range(20):
        out = add_distractors(rgb, body, [2], [5], 1, np.random.default_rng(seed))
        changed |= np.any(out != rgb, axis=2)
    assert not changed[body == 2].any() and not changed[body == 1].any()
    assert changed[body == 5].mean() > 0.01 and changed[body == 9].mean() > 0.01


def test_berry_surfaces_shade_only_the_berry_as_a_lit_sphere_with_highlights() -> None:
    """A flat red disc comes out shaded (its pixels no longer one colour), brighter towards some side than the
    other and, over a few draws, with highlights near white; nothing outside the berry's own pixels changes, not
    even a second berry's that lies inside its disc."""
    from sim.surfaces import texture_berries

    h, w = 120, 160
    yy, xx = np.mgrid[:h, :w]
    body = np.full((h, w), 4, np.int32)  # a leaf
    disc = (xx - 80.5) ** 2 + (yy - 60.5) ** 2 < 40**2
    body[disc] = 2
    body[55:65, 75:85] = 3  # another berry in front of it
    rgb = np.full((h, w, 3), 90, np.uint8)
    rgb[disc] = (190, 30, 25)
    rgb[body == 3] = (30, 160, 40)
    brightest = 0
    for seed in range(12):
        out = texture_berries(rgb, body, [(2, 80.5, 60.5, 40.0)], np.random.default_rng(seed))
        assert (out[body != 2] == rgb[body != 2]).all()
        red = out[body == 2].astype(float)
        assert red[:, 0].std() > 3.0  # shaded, not flat
        brightest = max(brightest, int(red.min(axis=1).max()))  # a highlight raises all three channels
    assert brightest > 150
    small = texture_berries(rgb, body, [(2, 80.5, 60.5, 2.0)], np.random.default_rng(0))
    assert (small == rgb).all()  # a berry a few pixels across is left as it is


def test_light_range_randomises_between_its_bounds_and_rejects_bad_ones(tmp_path: Path) -> None:
    """`--light-range 20 20` renders what `--light 20` does, byte for byte; reversed bounds, or both options, are
    refused before anything is written."""
    runner = CliRunner()
    for name, extra in (("fixed", ["--light", "20"]), ("range", ["--light-range", "20", "20"])):
        args = ["detector", "dataset", "--out", str(tmp_path / name), "--images", "2", "--seed", "5", *extra]
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
    fixed = sorted((tmp_path / "fixed" / "images").glob("*.jpg"))
    assert len(fixed) == 2
    for p in fixed:
        assert p.read_bytes() == (tmp_path / "range" / "images" / p.name).read_bytes()
    for bad in (["--light-range", "25", "10"], ["--light", "3", "--light-range", "1", "2"]):
        result = runner.invoke(app, ["detector", "dataset", "--out", str(tmp_path / "bad"), "--images", "1", *bad])
        assert result.exit_code != 0
        assert not (tmp_path / "bad").exists()


def test_exposed_lighting_brings_the_lit_side_back_to_1x_and_leaves_dim_light_alone() -> None:
    from dataclasses import replace

    from sim.config import Lighting
    from sim.sensors import exposed_lighting

    dim = Lighting(intensity=0.8, ambient=0.5, diffuse=0.4, exposes_first=1.0)
    assert exposed_lighting(dim) == dim
    bright = Lighting(intensity=20.0, ambient=0.5, diffuse=0.4)
    assert exposed_lighting(bright) == bright  # the scenes' cameras clip first
    seen = exposed_lighting(replace(bright, exposes_first=1.0))
    assert seen.ambient + seen.diffuse * seen.intensity == pytest.approx(0.5 + 0.4)  # the lit side, as at 1x
    g = (0.5 + 0.4 * 20.0) / 0.9
    assert seen.ambient == pytest.approx(0.5 / g)  # the shade darkens by as much
    half = exposed_lighting(replace(bright, exposes_first=0.5))
    assert half.ambient == pytest.approx(0.5 / np.sqrt(g))


def test_exposed_share_keeps_ripe_berries_red_under_20x_light_with_the_same_labels(tmp_path: Path) -> None:
    """Under 20x light the renderer clips the lit side of a red berry towards white; a camera that exposes for the
    light first keeps it red. Same worlds, views and labels either way (the draw is a side stream)."""

    def render(name: str, share: str) -> Path:
        out = tmp_path / name
        args = ["detector", "dataset", "--out", str(out), "--images", "4", "--seed", "5", "--light", "20"]
        result = CliRunner().invoke(app, [*args, "--tip-fraction", "1", "--exposed-share", share])
        assert result.exit_code == 0, result.output
        return out

    clipped, exposed = render("clipped", "0"), render("exposed", "1")

    def ripe_saturation(root: Path) -> float:
        values = []
        for label in sorted((root / "labels").glob("*.txt")):
            hsv = cv2.cvtColor(cv2.imread(str(root / "images" / f"{label.stem}.jpg")), cv2.COLOR_BGR2HSV)
            h, w = hsv.shape[:2]
            for line in label.read_text().splitlines():
                c, cx, cy, bw, bh = line.split()
                x1, x2 = int((float(cx) - float(bw) / 2) * w), int((float(cx) + float(bw) / 2) * w)
                y1, y2 = int((float(cy) - float(bh) / 2) * h), int((float(cy) + float(bh) / 2) * h)
                if c == "0" and x2 - x1 >= 8:
                    values.append(float(hsv[y1:y2, x1:x2, 1].mean()))
        assert len(values) >= 3
        return float(np.median(values))

    for folder in ("labels", "ignore", "visibility"):
        for p in sorted((clipped / folder).glob("*.txt")):
            assert p.read_text() == (exposed / folder / p.name).read_text()
    assert ripe_saturation(exposed) > ripe_saturation(clipped) + 20
    result = CliRunner().invoke(app, ["detector", "dataset", "--out", str(tmp_path / "x"), "--exposed-share", "2"])
    assert result.exit_code != 0

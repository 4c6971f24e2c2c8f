"""``prago detect``: selective-search proposals, filtered, deterministic, independent of the worker count,
and the two-line recipe ``prago detect`` + ``prago run`` on the shipped example."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from prago_cli.cli import main
from prago_cli.detect import DetectConfig, _greedy_nms, detect_boxes
from prago_cli.errors import EXIT_INPUT, EXIT_OUTPUT_EXISTS, EXIT_USAGE, InputError
from prago_cli.io.boxes import load_boxes, save_boxes
from prago_cli.io.images import list_images

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "tum_fr3_office"
INTRINSICS = ["--camera-model", "PINHOLE", "--camera-params", "535.4,539.2,320.1,247.6"]
SINGLE = DetectConfig(method="single")  # 4-6x faster than Fast: most tests use it


@pytest.fixture(scope="module")
def two_images(tmp_path_factory) -> list:
    folder = tmp_path_factory.mktemp("two")
    for name in sorted(p.name for p in (EXAMPLE / "images").iterdir())[:2]:
        shutil.copy(EXAMPLE / "images" / name, folder / name)
    return list_images(folder)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def test_boxes_are_object_like_ranked_and_thinned(two_images):
    cfg = SINGLE
    for image, boxes in zip(two_images, detect_boxes(two_images, cfg)):
        assert 0 < len(boxes) <= cfg.top_n
        xyxy = boxes.xyxy
        assert np.all(xyxy[:, 0] >= 0) and np.all(xyxy[:, 1] >= 0)
        assert np.all(xyxy[:, 2] <= image.width) and np.all(xyxy[:, 3] <= image.height)
        w, h = xyxy[:, 2] - xyxy[:, 0], xyxy[:, 3] - xyxy[:, 1]
        area = w * h / (image.width * image.height)
        assert np.all(area >= cfg.min_area_frac - 1e-9) and np.all(area <= cfg.max_area_frac + 1e-9)
        assert np.all(np.maximum(w / h, h / w) <= cfg.max_aspect + 1e-9)
        for i in range(len(xyxy)):
            for j in range(i):
                assert _iou(xyxy[i], xyxy[j]) <= cfg.nms_iou + 1e-9
        # scores monotone in rank: (top_n - k) / top_n
        np.testing.assert_allclose(boxes.scores, (cfg.top_n - np.arange(len(boxes))) / cfg.top_n)
        assert boxes.labels == [None] * len(boxes) and boxes.instances == [None] * len(boxes)


def test_deterministic_and_independent_of_workers_and_of_the_other_images(two_images):
    one = detect_boxes(two_images, SINGLE)
    again = detect_boxes(two_images, SINGLE)
    parallel = detect_boxes(two_images, DetectConfig(method="single", workers=2))
    alone = detect_boxes(two_images[1:], SINGLE)
    for a, b, c in zip(one, again, parallel):
        np.testing.assert_array_equal(a.xyxy, b.xyxy)
        np.testing.assert_array_equal(a.xyxy, c.xyxy)
        np.testing.assert_array_equal(a.scores, c.scores)
    np.testing.assert_array_equal(alone[0].xyxy, one[1].xyxy)


def test_the_seed_changes_the_ranking(two_images):
    a = detect_boxes(two_images[:1], DetectConfig(method="single", seed=0))[0]
    b = detect_boxes(two_images[:1], DetectConfig(method="single", seed=7))[0]
    assert not np.array_equal(a.xyxy, b.xyxy)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the ranking uses the C library's rand(): glibc's sequence")
def test_defaults_reproduce_the_shipped_recipe(two_images):
    """The example's boxes were made with the top-30 recipe from a fresh rand() state: the first image's boxes agree."""
    shipped = json.loads((EXAMPLE / "boxes.json").read_text())["images"][two_images[0].name]
    ours = detect_boxes(two_images[:1], DetectConfig(top_n=30))[0]
    np.testing.assert_allclose(ours.xyxy, np.array(shipped)[:, :4])
    np.testing.assert_allclose(ours.scores, np.array(shipped)[:, 4], atol=1e-3)
    # the default keeps 50, of which the first 30 are these
    default = detect_boxes(two_images[:1], DetectConfig())[0]
    assert len(default) == 50
    np.testing.assert_array_equal(default.xyxy[:30], ours.xyxy)


def test_a_featureless_image_has_no_boxes_and_a_corrupt_one_fails(tmp_path):
    cv2.imwrite(str(tmp_path / "flat.png"), np.full((120, 160, 3), 128, np.uint8))
    boxes = detect_boxes(list_images(tmp_path), SINGLE)
    assert len(boxes) == 1 and len(boxes[0]) == 0
    ok, png = cv2.imencode(".png", np.full((120, 160, 3), 50, np.uint8))
    (tmp_path / "truncated.png").write_bytes(png.tobytes()[:60])  # a valid header, no pixels
    images = list_images(tmp_path)
    for cfg in (SINGLE, DetectConfig(method="single", workers=2)):
        with pytest.raises(InputError, match="truncated.png"):
            detect_boxes(images, cfg)


def test_nms_keeps_rank_order_and_limit():
    xyxy = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [20, 20, 30, 30], [0, 0, 10, 10.5], [40, 40, 50, 50]], float)
    np.testing.assert_array_equal(_greedy_nms(xyxy, 0.5, 10), [0, 2, 4])
    np.testing.assert_array_equal(_greedy_nms(xyxy, 0.5, 2), [0, 2])


def test_config_is_checked():
    for bad in ({"method": "edge"}, {"min_area_frac": 0.7}, {"top_n": 0}, {"workers": 0}, {"nms_iou": 0.0}, {"max_aspect": 0.5}, {"seed": -1}):
        with pytest.raises(ValueError):
            DetectConfig(**bad)


def test_saved_boxes_load_back(two_images, tmp_path):
    boxes = detect_boxes(two_images, SINGLE)
    path = tmp_path / "boxes.json"
    save_boxes(path, [im.name for im in two_images], boxes)
    loaded, warnings = load_boxes(path, two_images)
    assert not warnings
    for k, b in enumerate(boxes):
        np.testing.assert_allclose(loaded[k].xyxy, b.xyxy)
        np.testing.assert_allclose(loaded[k].scores, b.scores)


# ------------------------------------------------------------------------------------------------ CLI


def test_cli_detect_exit_codes(two_images, tmp_path):
    folder = two_images[0].path.parent
    out = tmp_path / "boxes.json"
    runner = CliRunner()
    res = runner.invoke(main, ["detect", str(folder), "-o", str(out), "--method", "single", "--workers", "1", "--json"])
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["num_images"] == 2 and summary["config"]["method"] == "single"
    assert json.loads(out.read_text())["format"] == "prago-boxes/1"
    again = runner.invoke(main, ["detect", str(folder), "-o", str(out), "--method", "single"])
    assert again.exit_code == EXIT_OUTPUT_EXISTS
    lines = [l for l in again.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:")
    assert runner.invoke(main, ["detect", str(folder), "-o", str(out), "--method", "single", "--overwrite", "-q"]).exit_code == 0
    missing = runner.invoke(main, ["detect", str(tmp_path / "nope"), "-o", str(tmp_path / "b.json")])
    assert missing.exit_code == EXIT_INPUT and "does not exist" in missing.stderr
    assert runner.invoke(main, ["detect", str(folder), "-o", str(tmp_path / "b.json"), "--min-area", "0.7"]).exit_code == EXIT_USAGE
    nodir = runner.invoke(main, ["detect", str(folder), "-o", str(tmp_path / "no" / "b.json")])
    assert nodir.exit_code == EXIT_INPUT


def test_recipe_detect_then_run_on_the_example(tmp_path):
    """The README's two lines: prago detect IMAGES -o boxes.json; prago run IMAGES boxes.json -o sparse."""
    runner = CliRunner()
    boxes = tmp_path / "boxes.json"
    res = runner.invoke(main, ["detect", str(EXAMPLE / "images"), "-o", str(boxes), "-q"])
    assert res.exit_code == 0, res.stderr
    res = runner.invoke(main, ["run", str(EXAMPLE / "images"), str(boxes), "-o", str(tmp_path / "sparse"), *INTRINSICS, "-q", "--json"])
    assert res.exit_code == 0, res.stderr
    assert json.loads(res.stdout)["num_registered"] >= 6
    res = runner.invoke(main, ["eval", "--gt", str(EXAMPLE / "gt"), str(tmp_path / "sparse"), "--json"])
    assert res.exit_code == 0
    assert json.loads(res.stdout)["rot_median_deg"] < 5.0

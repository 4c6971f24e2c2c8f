"""Tests for prago_cli.io.boxes: formats, name matching, validation, clipping, warnings, writing."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from prago_cli.errors import InputError
from prago_cli.io.boxes import BoxesConfig, load_boxes, save_boxes
from prago_cli.types import ImageBoxes, ImageInfo


def make_images(tmp_path: Path, *names: str, width: int = 100, height: int = 50) -> list[ImageInfo]:
    """ImageInfo entries (the boxes loader never opens the images)."""
    return [ImageInfo(name=n, path=tmp_path / "images" / n, width=width, height=height) for n in sorted(names)]


def write_json(tmp_path: Path, document: Any, name: str = "boxes.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(document), encoding="utf-8")
    return path


def prago(images: dict[str, list]) -> dict:
    return {"format": "prago-boxes/1", "images": images}


def load_error(path: Path, images: list[ImageInfo], cfg: BoxesConfig = BoxesConfig()) -> str:
    """The one-line message of the InputError that load_boxes raises; it must name the file."""
    with pytest.raises(InputError) as err:
        load_boxes(path, images, cfg)
    text = str(err.value)
    assert "\n" not in text
    assert err.value.path == str(path) and text.startswith(str(path))
    return text


# ---------------------------------------------------------------------------------------------- formats


def test_prago_lists_and_objects(tmp_path: Path) -> None:
    images = make_images(tmp_path, "a.png", "b.png")
    path = write_json(tmp_path, prago({
        "a.png": [
            [1, 2, 30, 40, 0.5],
            [10, 10, 20, 20],
            {"bbox": [5, 5, 50, 45], "score": 0.9, "label": "cup", "instance": 7},
            {"bbox": [0, 0, 10, 10], "instance": "mug-1"},
        ],
        "b.png": [[0, 0, 100, 50, 0.1]],
    }))

    boxes, warnings = load_boxes(path, images)

    assert warnings == []
    assert sorted(boxes) == [0, 1]
    a = boxes[0]
    # Descending score, stable: the two boxes without a score (1.0) keep their file order.
    np.testing.assert_array_equal(a.xyxy, [[10, 10, 20, 20], [0, 0, 10, 10], [5, 5, 50, 45], [1, 2, 30, 40]])
    np.testing.assert_array_equal(a.scores, [1.0, 1.0, 0.9, 0.5])
    assert a.labels == [None, None, "cup", None]
    assert a.instances == [None, "mug-1", "7", None]
    assert a.xyxy.dtype == np.float64 and a.xyxy.shape == (4, 4)
    np.testing.assert_array_equal(boxes[1].xyxy, [[0, 0, 100, 50]])


def test_sort_by_score_is_stable_for_many_ties(tmp_path: Path) -> None:
    scores = [0.5, 0.9, 0.7] * 20
    path = write_json(tmp_path, prago({"a.png": [[k, 0, k + 10, 10, s] for k, s in enumerate(scores)]}))

    boxes, _ = load_boxes(path, make_images(tmp_path, "a.png"))

    x_min = boxes[0].xyxy[:, 0].tolist()
    assert x_min == [k for s in (0.9, 0.7, 0.5) for k, t in enumerate(scores) if t == s]
    assert boxes[0].scores.tolist() == sorted(scores, reverse=True)


def test_coco_dataset(tmp_path: Path) -> None:
    images = make_images(tmp_path, "x/1.jpg", "x/2.jpg", "x/3.jpg")
    path = write_json(tmp_path, {
        "images": [{"id": 10, "file_name": "x/1.jpg"}, {"id": 11, "file_name": "x/2.jpg"},
                   {"id": 12, "file_name": "x/3.jpg"}],
        "annotations": [
            {"image_id": 10, "bbox": [10, 5, 20, 30], "category_id": 3},
            {"image_id": 10, "bbox": [0, 0, 50, 50], "score": 2.0, "category_id": 1, "instance_id": 4},
            {"image_id": 11, "bbox": [1, 1, 5, 5], "track_id": "t9"},
        ],
        "categories": [{"id": 1, "name": "cup"}, {"id": 3, "name": "plate"}],
    })

    boxes, warnings = load_boxes(path, images)

    np.testing.assert_array_equal(boxes[0].xyxy, [[0, 0, 50, 50], [10, 5, 30, 35]])
    np.testing.assert_array_equal(boxes[0].scores, [2.0, 1.0])
    assert boxes[0].labels == ["1", "3"]
    assert boxes[0].instances == ["4", None]
    np.testing.assert_array_equal(boxes[1].xyxy, [[1, 1, 6, 6]])
    assert boxes[1].instances == ["t9"] and boxes[1].labels == [None]
    assert len(boxes[2]) == 0  # listed in 'images' without annotations: an empty list
    assert any("empty list" in w and "x/3.jpg" in w for w in warnings)


def test_coco_results_with_integer_ids_matched_to_stems(tmp_path: Path) -> None:
    images = make_images(tmp_path, "000000000042.jpg", "000000000007.jpg", "cat.jpg")
    path = write_json(tmp_path, [
        {"image_id": 42, "bbox": [1, 2, 3, 4], "score": 0.3, "category_id": 5},
        {"image_id": 7, "bbox": [0, 0, 10, 10], "score": 0.8, "category_id": 1},
        {"image_id": 42, "bbox": [10, 20, 30, 20], "score": 0.6, "category_id": 2},
        {"image_id": "cat.jpg", "bbox": [0, 0, 4, 4], "score": 0.5, "category_id": 2},
    ])

    boxes, warnings = load_boxes(path, images)

    names = [im.name for im in images]
    i42, i7, icat = names.index("000000000042.jpg"), names.index("000000000007.jpg"), names.index("cat.jpg")
    np.testing.assert_array_equal(boxes[i42].xyxy, [[10, 20, 40, 40], [1, 2, 4, 6]])
    np.testing.assert_array_equal(boxes[i42].scores, [0.6, 0.3])
    assert boxes[i42].labels == ["2", "5"]
    np.testing.assert_array_equal(boxes[i7].xyxy, [[0, 0, 10, 10]])
    np.testing.assert_array_equal(boxes[icat].xyxy, [[0, 0, 4, 4]])
    assert warnings == []


def test_coco_results_integer_id_without_matching_stem(tmp_path: Path) -> None:
    images = make_images(tmp_path, "000000000042.jpg")
    path = write_json(tmp_path, [{"image_id": 43, "bbox": [1, 2, 3, 4], "score": 0.3, "category_id": 5}])

    text = load_error(path, images)
    assert "image_id 43" in text and "matches no image file stem" in text


def test_coco_results_integer_id_matching_several_stems(tmp_path: Path) -> None:
    images = make_images(tmp_path, "a/42.jpg", "b/0042.png")
    path = write_json(tmp_path, [{"image_id": 42, "bbox": [1, 2, 3, 4], "score": 0.3, "category_id": 5}])

    text = load_error(path, images)
    assert "several images" in text and "a/42.jpg" in text and "b/0042.png" in text


def test_coco_dataset_annotation_with_unknown_image_id(tmp_path: Path) -> None:
    images = make_images(tmp_path, "a.jpg")
    path = write_json(tmp_path, {"images": [{"id": 1, "file_name": "a.jpg"}],
                                 "annotations": [{"image_id": 2, "bbox": [0, 0, 5, 5]}]})

    text = load_error(path, images)
    assert "annotation 0" in text and "image_id 2" in text


# ------------------------------------------------------------------------------------- file-level errors


def test_missing_file(tmp_path: Path) -> None:
    assert "does not exist" in load_error(tmp_path / "nope.json", make_images(tmp_path, "a.png"))


def test_directory_instead_of_file(tmp_path: Path) -> None:
    (tmp_path / "dir.json").mkdir()
    assert "directory" in load_error(tmp_path / "dir.json", make_images(tmp_path, "a.png"))


def test_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "boxes.json"
    path.write_bytes(b'{"format": "prago-boxes/1", "images": {"caf\xe9.png": []}}')
    assert "not UTF-8" in load_error(path, make_images(tmp_path, "a.png"))


def test_malformed_json_reports_line_and_column(tmp_path: Path) -> None:
    path = tmp_path / "boxes.json"
    path.write_text('{\n  "format": "prago-boxes/1",\n  "images": {"a.png": [[1, 2, 3, 4],]}\n}\n')
    text = load_error(path, make_images(tmp_path, "a.png"))
    assert "malformed JSON" in text and "line 3" in text and "column" in text


@pytest.mark.parametrize(
    ("document", "expected"),
    [
        ("just a string", "top-level JSON must be an object or a list"),
        ({"images": {"a.png": []}}, "no 'format'"),
        ({"format": "prago-boxes/2", "images": {}}, "unknown format 'prago-boxes/2'"),
        ({"format": "prago-boxes/1", "images": [["a.png"]]}, "'images' must be an object"),
        ({"format": "prago-boxes/1", "images": {"a.png": {"bbox": [0, 0, 5, 5]}}}, "image 'a.png': expected a list"),
        ({"images": {}, "annotations": []}, "COCO dataset needs 'images' and 'annotations' lists"),
        ({"images": [{"file_name": "a.png"}], "annotations": []}, "needs an 'id' and a 'file_name'"),
        ({"images": [{"id": 1, "file_name": "a.png"}, {"id": 1, "file_name": "b.png"}], "annotations": []},
         "repeats image id 1"),
        ([17], "COCO detection 0: expected an object"),
        ([{"image_id": 4.5, "bbox": [0, 0, 1, 1]}], "'image_id' must be an image name or an integer"),
    ],
)
def test_wrong_structure(tmp_path: Path, document: Any, expected: str) -> None:
    path = write_json(tmp_path, document)
    assert expected in load_error(path, make_images(tmp_path, "a.png"))


@pytest.mark.parametrize(
    ("box", "expected"),
    [
        ([1, 2, 3], "box 1: expected 4 or 5 numbers"),
        ([1, 2, 3, 4, 5, 6], "box 1: expected 4 or 5 numbers"),
        ([1, 2, "3", 4], "box 1: expected 4 or 5 numbers"),
        ([1, 2, True, 4], "box 1: expected 4 or 5 numbers"),
        ("1 2 3 4", "box 1: expected a list of numbers or an object"),
        ({"score": 0.5}, "box 1: 'bbox' must be 4 numbers"),
        ({"bbox": [1, 2, 3]}, "box 1: 'bbox' must be 4 numbers"),
        ({"bbox": [1, 2, 30, 40], "socre": 0.5}, "box 1: unknown key 'socre'"),
        ({"bbox": [1, 2, 30, 40], "label": 3}, "box 1: 'label' must be a string"),
        ({"bbox": [1, 2, 30, 40], "instance": 1.5}, "box 1: instance must be a string or an integer"),
        ({"bbox": [1, 2, 30, 40], "score": "high"}, "box 1: score must be a finite number"),
    ],
)
def test_invalid_box(tmp_path: Path, box: Any, expected: str) -> None:
    path = write_json(tmp_path, prago({"a.png": [[0, 0, 10, 10], box]}))
    text = load_error(path, make_images(tmp_path, "a.png"))
    assert "image 'a.png'" in text and expected in text


def test_coco_box_must_be_xywh(tmp_path: Path) -> None:
    path = write_json(tmp_path, [{"image_id": "a.png", "bbox": [1, 2, 3], "score": 0.3}])
    text = load_error(path, make_images(tmp_path, "a.png"))
    assert "image 'a.png' box 0 (detection 0)" in text and "[x, y, width, height]" in text


# ------------------------------------------------------------------------------------------- degenerate


@pytest.mark.parametrize(
    ("box", "reason"),
    [
        ([10, 5, 10, 20], "x_max <= x_min"),
        ([20, 5, 10, 20], "x_max <= x_min"),
        ([10, 20, 30, 5], "y_max <= y_min"),
        ([10, 10, 11.5, 30], "smaller than 2 px"),
        ([10, 10, 30, 11], "smaller than 2 px"),
    ],
)
def test_degenerate_box(tmp_path: Path, box: list[float], reason: str) -> None:
    path = write_json(tmp_path, prago({"a.png": [[0, 0, 10, 10], [0, 0, 20, 20], [1, 1, 9, 9], box]}))
    text = load_error(path, make_images(tmp_path, "a.png"))
    assert f"image 'a.png' box 3 is degenerate ({reason})" in text


def test_non_finite_box_is_degenerate(tmp_path: Path) -> None:
    path = tmp_path / "boxes.json"
    path.write_text('{"format": "prago-boxes/1", "images": {"a.png": [[0, 0, NaN, 10], [0, 0, Infinity, 10]]}}')
    text = load_error(path, make_images(tmp_path, "a.png"))
    assert "image 'a.png' box 0 is degenerate (non-finite coordinate)" in text


def test_coco_zero_width_is_degenerate(tmp_path: Path) -> None:
    path = write_json(tmp_path, [{"image_id": "a.png", "bbox": [5, 5, 0, 10], "score": 0.3}])
    assert "box 0 (detection 0) is degenerate (x_max <= x_min)" in load_error(path, make_images(tmp_path, "a.png"))


def test_min_size_is_configurable(tmp_path: Path) -> None:
    images = make_images(tmp_path, "a.png")
    path = write_json(tmp_path, prago({"a.png": [[10, 10, 15, 30]]}))

    boxes, _ = load_boxes(path, images)
    assert len(boxes[0]) == 1
    assert "smaller than 6 px" in load_error(path, images, BoxesConfig(min_size_px=6.0))


# -------------------------------------------------------------------------------------- outside / clipping


def test_box_outside_image_fails_with_hint(tmp_path: Path) -> None:
    path = write_json(tmp_path, prago({"a.png": [[0, 0, 10, 10], [90, 10, 105, 20]]}))  # image is 100 x 50
    text = load_error(path, make_images(tmp_path, "a.png"))
    assert "image 'a.png' box 1" in text and "100x50" in text and "use --clip-boxes to clip them" in text


def test_box_within_tolerance_is_clipped_silently(tmp_path: Path) -> None:
    path = write_json(tmp_path, prago({"a.png": [[-0.5, -1.0, 100.8, 51.0]]}))

    boxes, warnings = load_boxes(path, make_images(tmp_path, "a.png"))

    np.testing.assert_array_equal(boxes[0].xyxy, [[0, 0, 100, 50]])
    assert warnings == []


def test_tolerance_is_configurable(tmp_path: Path) -> None:
    path = write_json(tmp_path, prago({"a.png": [[-0.5, 0, 10, 10]]}))
    assert "sticks out" in load_error(path, make_images(tmp_path, "a.png"), BoxesConfig(tolerance_px=0.25))


def test_clip_option_clips_and_warns(tmp_path: Path) -> None:
    path = write_json(tmp_path, prago({"a.png": [[-20, 10, 30, 70, 0.9], [10, 10, 20, 20, 0.5]]}))

    boxes, warnings = load_boxes(path, make_images(tmp_path, "a.png"), BoxesConfig(clip=True))

    np.testing.assert_array_equal(boxes[0].xyxy, [[0, 10, 30, 50], [10, 10, 20, 20]])
    assert len(warnings) == 1 and "clipped 1 boxes" in warnings[0] and "image 'a.png' box 0" in warnings[0]


def test_clip_option_drops_boxes_that_become_degenerate(tmp_path: Path) -> None:
    path = write_json(tmp_path, prago({"a.png": [[120, 10, 150, 20], [10, 10, 20, 20], [99, 0, 130, 10]]}))

    boxes, warnings = load_boxes(path, make_images(tmp_path, "a.png"), BoxesConfig(clip=True))

    np.testing.assert_array_equal(boxes[0].xyxy, [[10, 10, 20, 20]])
    [dropped] = [w for w in warnings if w.startswith("dropped")]
    assert "dropped 2 boxes" in dropped and "box 0" in dropped and "box 2" in dropped
    assert not any(w.startswith("clipped") for w in warnings)


def test_within_tolerance_but_degenerate_after_clipping_fails_without_clip(tmp_path: Path) -> None:
    path = write_json(tmp_path, prago({"a.png": [[98.5, 0, 100.5, 10]]}))  # 2 px wide, 1.5 px once clipped
    text = load_error(path, make_images(tmp_path, "a.png"))
    assert "image 'a.png' box 0 is degenerate after clipping" in text


# ------------------------------------------------------------------------------------------ name matching


def test_basename_matching_warns_once(tmp_path: Path) -> None:
    images = make_images(tmp_path, "scene/a.png", "scene/b.png", "c.png")
    path = write_json(tmp_path, prago({"a.png": [[0, 0, 5, 5]], "/abs/elsewhere/b.png": [[1, 1, 6, 6]],
                                       "c.png": [[2, 2, 7, 7]]}))

    boxes, warnings = load_boxes(path, images)

    names = [im.name for im in images]
    np.testing.assert_array_equal(boxes[names.index("scene/a.png")].xyxy, [[0, 0, 5, 5]])
    np.testing.assert_array_equal(boxes[names.index("scene/b.png")].xyxy, [[1, 1, 6, 6]])
    np.testing.assert_array_equal(boxes[names.index("c.png")].xyxy, [[2, 2, 7, 7]])
    assert len(warnings) == 1 and "matched 2 names" in warnings[0] and "file name only" in warnings[0]


def test_basename_matching_requires_a_unique_basename(tmp_path: Path) -> None:
    images = make_images(tmp_path, "left/a.png", "right/a.png", "b.png")
    path = write_json(tmp_path, prago({"a.png": [[0, 0, 5, 5]], "b.png": []}))

    boxes, warnings = load_boxes(path, images)

    assert list(boxes) == [0]  # only b.png
    assert any("not images in the folder" in w and "'a.png'" in w for w in warnings)


def test_two_names_matching_one_image_fail(tmp_path: Path) -> None:
    images = make_images(tmp_path, "scene/a.png")
    path = write_json(tmp_path, prago({"scene/a.png": [[0, 0, 5, 5]], "a.png": [[0, 0, 5, 5]]}))
    assert "both match image 'scene/a.png'" in load_error(path, images)


def test_names_none_of_the_images(tmp_path: Path) -> None:
    images = make_images(tmp_path, "a.png", "b.png")
    path = write_json(tmp_path, prago({"x.png": [[0, 0, 5, 5]], "y.png": []}))

    text = load_error(path, images)

    assert "names none of the 2 images in the folder" in text
    assert "first names in the file: 'x.png', 'y.png'" in text
    assert "first image names: 'a.png', 'b.png'" in text


def test_warnings_for_missing_unknown_and_empty(tmp_path: Path) -> None:
    images = make_images(tmp_path, *[f"img{k}.png" for k in range(8)])
    path = write_json(tmp_path, prago({"img0.png": [[0, 0, 5, 5]], "img1.png": [], "ghost.png": [[0, 0, 5, 5]]}))

    boxes, warnings = load_boxes(path, images)

    assert sorted(boxes) == [0, 1]
    assert len(boxes[1]) == 0 and boxes[1].xyxy.shape == (0, 4)
    [missing] = [w for w in warnings if "no entry" in w]
    assert missing.startswith("6 of 8 images") and "'img2.png'" in missing and "and 1 more" in missing
    assert "'img7.png'" not in missing
    [unknown] = [w for w in warnings if "not images in the folder" in w]
    assert unknown.startswith("1 names") and "'ghost.png'" in unknown
    [empty] = [w for w in warnings if "empty list" in w]
    assert "'img1.png'" in empty


# ------------------------------------------------------------------------------------------------ writing


def test_save_then_load_round_trip(tmp_path: Path) -> None:
    images = make_images(tmp_path, "a.png", "sub/b.png", "c.png")
    original = [
        ImageBoxes(np.array([[1.5, 2.0, 30.25, 40.0], [0.0, 0.0, 10.0, 10.0]]), np.array([0.9, 0.4]),
                   ["cup", None], [None, "7"]),
        ImageBoxes(np.array([[5.0, 5.0, 50.0, 45.0]]), np.array([0.3]), [None], [None]),
        ImageBoxes.empty(),
    ]
    path = tmp_path / "out" / "boxes.json"
    path.parent.mkdir()

    save_boxes(path, [im.name for im in images], original)
    loaded, warnings = load_boxes(path, images)

    assert sorted(loaded) == [0, 1, 2]
    for k, expected in enumerate(original):
        np.testing.assert_array_equal(loaded[k].xyxy.reshape(-1, 4), expected.xyxy.reshape(-1, 4))
        np.testing.assert_array_equal(loaded[k].scores, expected.scores)
        assert loaded[k].labels == expected.labels and loaded[k].instances == expected.instances
    assert warnings == [f"1 images have an empty list of boxes: {images[2].name!r}"]
    assert list(path.parent.iterdir()) == [path]  # no temporary file left behind


def test_save_writes_lists_without_labels_and_objects_with_them(tmp_path: Path) -> None:
    path = tmp_path / "boxes.json"
    boxes = [ImageBoxes(np.array([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]]), np.array([0.5, 0.25]),
                        [None, "cup"], [None, None])]

    save_boxes(path, ["a.png"], boxes)

    document = json.loads(path.read_text(encoding="utf-8"))
    assert document == {"format": "prago-boxes/1", "images": {
        "a.png": [[1.0, 2.0, 3.0, 4.0, 0.5], {"bbox": [5.0, 6.0, 7.0, 8.0], "score": 0.25, "label": "cup"}]}}


def test_save_replaces_an_existing_file(tmp_path: Path) -> None:
    path = tmp_path / "boxes.json"
    path.write_text("old content")

    save_boxes(path, ["a.png"], [ImageBoxes(np.array([[1.0, 2.0, 3.0, 4.0]]), np.array([1.0]))])

    assert json.loads(path.read_text())["images"] == {"a.png": [[1.0, 2.0, 3.0, 4.0, 1.0]]}
    assert [p.name for p in tmp_path.iterdir()] == ["boxes.json"]


def test_save_keeps_the_old_file_when_replacing_fails(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "boxes.json"
    path.write_text("old content")
    written: list[str] = []

    def failing_replace(src: str, dst: str) -> None:
        written.append(Path(src).read_text(encoding="utf-8"))
        raise OSError("disk full")

    monkeypatch.setattr("prago_cli.io.boxes.os.replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        save_boxes(path, ["a.png"], [ImageBoxes(np.array([[1.0, 2.0, 3.0, 4.0]]), np.array([1.0]))])

    assert json.loads(written[0])["format"] == "prago-boxes/1"  # the full content went to a temporary file
    assert path.read_text() == "old content"
    assert [p.name for p in tmp_path.iterdir()] == ["boxes.json"]

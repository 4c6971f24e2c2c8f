"""Objectness boxes: loading, validation against the images, and writing.

Accepted files (JSON, UTF-8):

* ``prago-boxes/1``::

      {"format": "prago-boxes/1",
       "images": {"<image name>": [[x_min, y_min, x_max, y_max, score], ...]}}

  The score is optional (4 or 5 numbers). A box may also be an object
  ``{"bbox": [x_min, y_min, x_max, y_max], "score": s, "label": "...", "instance": "..."}``, where all
  keys but ``bbox`` are optional and ``instance`` may be a string or an integer.
* A COCO dataset: ``{"images": [{"id", "file_name"}], "annotations": [{"image_id", "bbox", ...}]}``.
* COCO results: ``[{"image_id", "bbox", "score", "category_id"}, ...]``, where ``image_id`` is an image
  name, or an integer matched to the image whose file stem is that number (``000000000042.jpg``).

COCO boxes are ``[x, y, width, height]`` and become ``[x_min, y_min, x_max, y_max]``; ``category_id``
becomes the label and ``instance_id`` (or ``track_id``) the instance. All boxes use prago's corner-origin
pixels (see :mod:`prago_cli.io.conventions`), so no shift is applied. Box indices in messages are
0-based positions in the image's list in the file.

The reader is strict about the JSON itself: a key that appears twice in one object (``json`` would
silently keep the last one) is an error, and so are nesting too deep to read and integers of more than
4,300 digits. Coordinates and scores are numbers (``true`` is not one) that fit a float: an integer too
large for a float is an error, and a coordinate that is NaN or infinite makes the box degenerate; a score
must be finite. COCO ``category_id``, ``instance_id`` and ``track_id`` are integers or strings. Every
problem is one :class:`~prago_cli.errors.InputError` line naming the file; the values it quotes are cut
to their start and size (``image 'aaaa...' (52,428,800 characters)``), so no message runs past a few
hundred characters.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from prago_cli.errors import InputError
from prago_cli.io.untrusted import (
    decode_utf8,
    finite_float,
    input_error,
    is_number,
    kind,
    one_line,
    parse_json,
    show_str,
    show_value,
)
from prago_cli.types import ImageBoxes, ImageInfo

BOXES_FORMAT = "prago-boxes/1"
_BOX_OBJECT_KEYS = ("bbox", "score", "label", "instance")
_PREVIEW_COUNT = 5


@dataclass(frozen=True)
class BoxesConfig:
    """How strictly boxes are checked against their image."""

    clip: bool = False  # clip boxes that stick out of the image instead of failing
    tolerance_px: float = 1.0  # how far a box may stick out before it counts as outside
    min_size_px: float = 2.0  # boxes narrower or lower than this are degenerate


@dataclass(frozen=True)
class _RawBox:
    """A box as read from the file, before it is checked against its image."""

    xyxy: tuple[float, float, float, float]
    score: float | None
    label: str | None
    instance: str | None
    where: str  # "image 'a.png' box 3", for messages


class _FileError(ValueError):
    """A problem with the content of the boxes file; becomes an InputError naming the file."""


def load_boxes(
    path: Path, images: list[ImageInfo], cfg: BoxesConfig = BoxesConfig()
) -> tuple[dict[int, ImageBoxes], list[str]]:
    """Boxes per image index (into ``images``), sorted by descending score, plus warnings.

    File names are matched to image names exactly, else by a unique base name. Images without an entry
    in the file are absent from the result; images with an empty list get :meth:`ImageBoxes.empty`.
    Raises :class:`InputError` (naming the file) for an unreadable or malformed file, an invalid or
    degenerate box, a box outside its image (unless ``cfg.clip``), or a file that names none of the images.
    """
    path = Path(path)
    document = _read_json(path)
    try:
        raw = _parse_document(document, images)
        index_of, warnings = _match_names(list(raw), images)
        result: dict[int, ImageBoxes] = {}
        clipped: list[str] = []
        dropped: list[str] = []
        for name, index in sorted(index_of.items(), key=lambda item: item[1]):
            result[index] = _fit_boxes(raw[name], images[index], cfg, clipped, dropped)
    except _FileError as err:
        raise input_error(str(err), path=path) from None
    empty = sorted(images[index].name for name, index in index_of.items() if not raw[name])
    if empty:
        warnings.append(f"{len(empty)} images have an empty list of boxes: {_preview(empty)}")
    if clipped:
        warnings.append(
            f"clipped {len(clipped)} boxes that stuck out of their image by more than {cfg.tolerance_px:g} px: "
            f"{_preview(clipped, quote=False)}"
        )
    if dropped:
        warnings.append(
            f"dropped {len(dropped)} boxes that were degenerate after clipping: {_preview(dropped, quote=False)}"
        )
    return result, [one_line(warning, 600) for warning in warnings]


def save_boxes(path: Path, names: list[str], boxes: list[ImageBoxes]) -> None:
    """Write ``prago-boxes/1`` atomically (a temporary file in the same folder, then ``os.replace``).

    A box is written as ``[x_min, y_min, x_max, y_max, score]``, or as an object when it has a label or
    an instance.
    """
    if len(names) != len(boxes):
        raise ValueError(f"save_boxes: {len(names)} names but {len(boxes)} box lists")
    blocks = []
    for name, image_boxes in zip(names, boxes):
        items = [json.dumps(item, ensure_ascii=False) for item in _boxes_to_json(image_boxes)]
        body = "[\n" + ",\n".join(f"      {item}" for item in items) + "\n    ]" if items else "[]"
        blocks.append(f"    {json.dumps(name, ensure_ascii=False)}: {body}")
    text = (
        "{\n"
        f'  "format": {json.dumps(BOXES_FORMAT)},\n'
        '  "images": {' + ("\n" + ",\n".join(blocks) + "\n  " if blocks else "") + "}\n"
        "}\n"
    )
    path = Path(path)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.chmod(tmp_name, 0o644)  # mkstemp creates the file readable by its owner only
        os.replace(tmp_name, path)
    except BaseException:
        os.unlink(tmp_name)
        raise


# ------------------------------------------------------------------------------------------------ reading


def _read_json(path: Path) -> Any:
    if not path.exists():
        raise InputError("boxes file does not exist", path=path)
    if path.is_dir():
        raise InputError("is a directory, expected a JSON boxes file", path=path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise InputError(f"cannot read boxes file: {err.strerror or err}", path=path) from err
    return parse_json(decode_utf8(data, path, "boxes file"), path, "the boxes file")


def _parse_document(document: Any, images: list[ImageInfo]) -> dict[str, list[_RawBox]]:
    """Boxes per name in the file, whatever the format."""
    if isinstance(document, list):
        return _parse_coco_results(document, images)
    if not isinstance(document, dict):
        raise _FileError(f"top-level JSON must be an object or a list, got {_kind(document)}")
    if "format" in document:
        return _parse_prago(document)
    if "annotations" in document:
        return _parse_coco_dataset(document)
    raise _FileError(
        f"JSON object has no 'format' (expected {BOXES_FORMAT!r}) and no 'annotations' (a COCO dataset)"
    )


def _parse_prago(document: dict) -> dict[str, list[_RawBox]]:
    if document["format"] != BOXES_FORMAT:
        raise _FileError(f"unknown format {show_value(document['format'])} (expected {BOXES_FORMAT!r})")
    entries = document.get("images")
    if not isinstance(entries, dict):
        raise _FileError(f"'images' must be an object mapping image names to lists of boxes, got {_kind(entries)}")
    parsed = {}
    for name, boxes in entries.items():
        shown = show_str(name)
        if not isinstance(boxes, list):
            raise _FileError(f"image {shown}: expected a list of boxes, got {_kind(boxes)}")
        parsed[name] = [_parse_prago_box(box, f"image {shown} box {k}") for k, box in enumerate(boxes)]
    return parsed


def _parse_prago_box(box: Any, where: str) -> _RawBox:
    if isinstance(box, list):
        if len(box) not in (4, 5) or not all(_is_number(v) for v in box):
            raise _FileError(
                f"{where}: expected 4 or 5 numbers [x_min, y_min, x_max, y_max, score] or an object with "
                f"'bbox', got {_short_json(box)}"
            )
        return _make_box(_coordinates(box[:4], where), box[4] if len(box) == 5 else None, None, None, where)
    if not isinstance(box, dict):
        raise _FileError(f"{where}: expected a list of numbers or an object with 'bbox', got {_kind(box)}")
    unknown = sorted(set(box) - set(_BOX_OBJECT_KEYS))
    if unknown:
        raise _FileError(f"{where}: unknown key {show_str(unknown[0])} (expected {', '.join(_BOX_OBJECT_KEYS)})")
    bbox = box.get("bbox")
    if not (isinstance(bbox, list) and len(bbox) == 4 and all(_is_number(v) for v in bbox)):
        raise _FileError(f"{where}: 'bbox' must be 4 numbers [x_min, y_min, x_max, y_max], got {_short_json(bbox)}")
    label = box.get("label")
    if label is not None and not isinstance(label, str):
        raise _FileError(f"{where}: 'label' must be a string, got {_kind(label)}")
    return _make_box(_coordinates(bbox, where), box.get("score"), label, _instance(box.get("instance"), where), where)


def _parse_coco_dataset(document: dict) -> dict[str, list[_RawBox]]:
    image_entries, annotations = document.get("images"), document.get("annotations")
    if not isinstance(image_entries, list) or not isinstance(annotations, list):
        raise _FileError("a COCO dataset needs 'images' and 'annotations' lists")
    name_of: dict[Any, str] = {}
    for k, entry in enumerate(image_entries):
        if not (isinstance(entry, dict) and isinstance(entry.get("file_name"), str) and _is_id(entry.get("id"))):
            raise _FileError(f"COCO 'images' entry {k} needs an 'id' and a 'file_name'")
        if entry["id"] in name_of:
            raise _FileError(f"COCO 'images' entry {k} repeats image id {show_value(entry['id'])}")
        name_of[entry["id"]] = entry["file_name"]
    parsed: dict[str, list[_RawBox]] = {name: [] for name in name_of.values()}
    for a, annotation in enumerate(annotations):
        if not isinstance(annotation, dict):
            raise _FileError(f"COCO annotation {a}: expected an object with 'image_id' and 'bbox', got {_kind(annotation)}")
        image_id = annotation.get("image_id")
        if not _is_id(image_id) or image_id not in name_of:
            raise _FileError(
                f"COCO annotation {a} refers to image_id {show_value(image_id)}, which is not in 'images'"
            )
        boxes = parsed[name_of[image_id]]
        where = f"image {show_str(name_of[image_id])} box {len(boxes)} (annotation {a})"
        boxes.append(_parse_coco_box(annotation, where))
    return parsed


def _parse_coco_results(detections: list, images: list[ImageInfo]) -> dict[str, list[_RawBox]]:
    names_by_stem: dict[int, list[str]] = {}
    for image in images:
        stem = PurePosixPath(image.name).stem
        if stem.isascii() and stem.isdigit():
            names_by_stem.setdefault(int(stem), []).append(image.name)
    parsed: dict[str, list[_RawBox]] = {}
    for d, detection in enumerate(detections):
        if not isinstance(detection, dict):
            raise _FileError(
                f"COCO detection {d}: expected an object with 'image_id' and 'bbox', got {_kind(detection)}"
            )
        image_id = detection.get("image_id")
        if isinstance(image_id, str):
            name = image_id
        elif isinstance(image_id, int) and not isinstance(image_id, bool):
            matches = names_by_stem.get(image_id, [])
            if not matches:
                example = f"{image_id:012d}.jpg" if 0 <= image_id < 10**15 else "000000000042.jpg"
                raise _FileError(
                    f"COCO detection {d} has image_id {show_value(image_id)}, which matches no image file stem "
                    f"(integer ids are matched to names like {example})"
                )
            if len(matches) > 1:
                raise _FileError(
                    f"COCO detection {d} has image_id {image_id}, which matches several images: {_preview(matches)}"
                )
            name = matches[0]
        else:
            raise _FileError(
                f"COCO detection {d}: 'image_id' must be an image name or an integer, got {_kind(image_id)}"
            )
        boxes = parsed.setdefault(name, [])
        boxes.append(_parse_coco_box(detection, f"image {show_str(name)} box {len(boxes)} (detection {d})"))
    return parsed


def _parse_coco_box(record: dict, where: str) -> _RawBox:
    bbox = record.get("bbox")
    if not (isinstance(bbox, list) and len(bbox) == 4 and all(_is_number(v) for v in bbox)):
        raise _FileError(f"{where}: 'bbox' must be 4 numbers [x, y, width, height], got {_short_json(bbox)}")
    x, y, w, h = _coordinates(bbox, where)
    category = record.get("category_id")
    if category is not None and not _is_id(category):
        raise _FileError(f"{where}: 'category_id' must be an integer or a string, got {_short_json(category)}")
    instance = record.get("instance_id", record.get("track_id"))
    return _make_box(
        (x, y, x + w, y + h), record.get("score"), None if category is None else str(category),
        _instance(instance, where), where,
    )


def _coordinates(values: Iterable[Any], where: str) -> tuple[float, ...]:
    """Numbers as floats: NaN and infinities stay (the box is then degenerate); an int too large is an error."""
    out = []
    for value in values:
        try:
            out.append(float(value))
        except OverflowError:
            raise _FileError(f"{where}: coordinate {show_value(value)} is too large for a float") from None
    return tuple(out)


def _make_box(coords: tuple[float, ...], score: Any, label: str | None, instance: str | None, where: str) -> _RawBox:
    score_value = None if score is None else finite_float(score)
    if score is not None and score_value is None:
        raise _FileError(f"{where}: score must be a finite number, got {_short_json(score)}")
    x_min, y_min, x_max, y_max = coords
    return _RawBox((x_min, y_min, x_max, y_max), score_value, label, instance, where)


def _instance(value: Any, where: str) -> str | None:
    if value is None:
        return None
    if _is_id(value):
        return str(value)
    raise _FileError(f"{where}: instance must be a string or an integer, got {_short_json(value)}")


# ------------------------------------------------------------------------------------------------ checking


def _match_names(names: list[str], images: list[ImageInfo]) -> tuple[dict[str, int], list[str]]:
    """Image index per name in the file (exact name, else unique base name), plus warnings."""
    index_by_name = {image.name: i for i, image in enumerate(images)}
    indices_by_basename: dict[str, list[int]] = {}
    for i, image in enumerate(images):
        indices_by_basename.setdefault(_basename(image.name), []).append(i)
    index_of: dict[str, int] = {}
    name_of_index: dict[int, str] = {}
    by_basename: list[str] = []
    unknown: list[str] = []
    for name in names:
        candidates = [index_by_name[name]] if name in index_by_name else indices_by_basename.get(_basename(name), [])
        if len(candidates) != 1:
            unknown.append(name)
            continue
        index = candidates[0]
        if index in name_of_index:
            raise _FileError(
                f"names {show_str(name_of_index[index])} and {show_str(name)} both match image "
                f"{show_str(images[index].name)}"
            )
        if name not in index_by_name:
            by_basename.append(name)
        index_of[name] = index
        name_of_index[index] = name
    if not index_of:
        raise _FileError(
            f"names none of the {len(images)} images in the folder; first names in the file: {_preview(names)}; "
            f"first image names: {_preview([image.name for image in images])}"
        )
    warnings = []
    if by_basename:
        example = by_basename[0]
        warnings.append(
            f"matched {len(by_basename)} names in the boxes file to images by file name only "
            f"(e.g. {show_str(example)} -> {show_str(images[index_of[example]].name)})"
        )
    if unknown:
        warnings.append(
            f"{len(unknown)} names in the boxes file are not images in the folder (ignored): {_preview(unknown)}"
        )
    missing = [image.name for i, image in enumerate(images) if i not in name_of_index]
    if missing:
        warnings.append(
            f"{len(missing)} of {len(images)} images have no entry in the boxes file (no boxes): {_preview(missing)}"
        )
    return index_of, warnings


def _fit_boxes(raw: list[_RawBox], image: ImageInfo, cfg: BoxesConfig, clipped: list[str],
               dropped: list[str]) -> ImageBoxes:
    """Check and clip the boxes of one image; appends to ``clipped`` and ``dropped`` what it did."""
    kept = []
    for box in raw:
        xyxy = _fit_box(box, image, cfg, clipped)
        if xyxy is None:
            dropped.append(box.where)
        else:
            kept.append((xyxy, box))
    if not kept:
        return ImageBoxes.empty()
    scores = np.array([1.0 if box.score is None else box.score for _, box in kept])
    order = np.argsort(-scores, kind="stable")
    return ImageBoxes(
        xyxy=np.array([kept[k][0] for k in order], dtype=np.float64).reshape(-1, 4),
        scores=scores[order],
        labels=[kept[k][1].label for k in order],
        instances=[kept[k][1].instance for k in order],
    )


def _fit_box(box: _RawBox, image: ImageInfo, cfg: BoxesConfig, clipped: list[str]) -> tuple[float, ...] | None:
    """The box inside ``[0, W] x [0, H]``, or None when clipping (``cfg.clip``) leaves it degenerate.

    Boxes within ``cfg.tolerance_px`` of the image are clipped silently; those further out are clipped
    (and listed in ``clipped``) only with ``cfg.clip``.
    """
    problem = _degeneracy(box.xyxy, cfg.min_size_px)
    if problem:
        raise _FileError(f"{box.where} is degenerate ({problem})")
    width, height = image.width, image.height
    x_min, y_min, x_max, y_max = box.xyxy
    overshoot = max(-x_min, -y_min, x_max - width, y_max - height)
    if overshoot <= 0:
        return box.xyxy
    if overshoot > cfg.tolerance_px and not cfg.clip:
        raise _FileError(
            f"{box.where} [{x_min:g}, {y_min:g}, {x_max:g}, {y_max:g}] sticks out of the {width}x{height} image "
            f"by {overshoot:.3g} px; use --clip-boxes to clip them"
        )
    inside = (min(max(x_min, 0.0), width), min(max(y_min, 0.0), height),
              min(max(x_max, 0.0), width), min(max(y_max, 0.0), height))
    problem = _degeneracy(inside, cfg.min_size_px)
    if problem is not None:
        if cfg.clip:
            return None
        raise _FileError(f"{box.where} is degenerate after clipping to the {width}x{height} image ({problem})")
    if overshoot > cfg.tolerance_px:
        clipped.append(box.where)
    return inside


def _degeneracy(xyxy: tuple[float, ...], min_size_px: float) -> str | None:
    """Why the box is degenerate, or None."""
    x_min, y_min, x_max, y_max = xyxy
    if not all(math.isfinite(v) for v in xyxy):
        return "non-finite coordinate"
    if x_max <= x_min:
        return "x_max <= x_min"
    if y_max <= y_min:
        return "y_max <= y_min"
    if x_max - x_min < min_size_px or y_max - y_min < min_size_px:
        return f"smaller than {min_size_px:g} px"
    return None


# ------------------------------------------------------------------------------------------------ writing


def _boxes_to_json(boxes: ImageBoxes) -> list[list[float] | dict[str, Any]]:
    labels = boxes.labels or [None] * len(boxes)  # ImageBoxes built without labels or instances
    instances = boxes.instances or [None] * len(boxes)
    items: list[list[float] | dict[str, Any]] = []
    for xyxy, score, label, instance in zip(boxes.xyxy, boxes.scores, labels, instances, strict=True):
        coords = [float(v) for v in xyxy]
        if label is None and instance is None:
            items.append([*coords, float(score)])
            continue
        item: dict[str, Any] = {"bbox": coords, "score": float(score)}
        if label is not None:
            item["label"] = label
        if instance is not None:
            item["instance"] = instance
        items.append(item)
    return items


# ------------------------------------------------------------------------------------------------ helpers


def _is_number(value: Any) -> bool:
    return is_number(value)


def _is_id(value: Any) -> bool:
    """A COCO id: a string or an integer."""
    return isinstance(value, str) or (isinstance(value, int) and not isinstance(value, bool))


def _basename(name: str) -> str:
    return name.replace("\\", "/").rsplit("/", 1)[-1]


def _kind(value: Any) -> str:
    return kind(value)


def _short_json(value: Any, limit: int = 60) -> str:
    """The value as JSON, cut to about ``limit`` characters (never recursing deep, never huge)."""
    return show_value(value, limit)


def _preview(items: list[str], quote: bool = True) -> str:
    if not items:
        return "(none)"
    shown = [show_str(item) if quote else one_line(item, 120) for item in items[:_PREVIEW_COUNT]]
    more = len(items) - _PREVIEW_COUNT
    return ", ".join(shown) + (f" and {more} more" if more > 0 else "")

"""Intrinsics of every image, from the most to the least trusted source.

1. A cameras file (``CamerasConfig.cameras_file``): a JSON object
   ``{"<image name>": {"model": "PINHOLE", "params": [fx, fy, cx, cy]}, "*": {...}}`` where the optional
   ``"*"`` entry applies to images that are not listed and an entry may give ``"width"`` and ``"height"``
   to be checked against the image; or a COLMAP model (a folder with ``cameras`` + ``images`` in ``.bin``
   or ``.txt``, or the path of its ``cameras.txt``), matched by image name. Source ``"file"``.
2. ``--camera-model`` / ``--camera-params``: one camera for all remaining images. Source ``"user"``.
3. The EXIF focal length, with ``CamerasConfig.default_model`` (or ``--camera-model`` when it is given
   without parameters), a centred principal point and zero distortion. Source ``"exif"``.
4. ``f = default_focal_factor * max(width, height)``, otherwise as in 3. Source ``"default"``.

Model names and parameter orders are COLMAP's; so is the pixel convention, in which the principal point
of a centred camera is ``(width / 2, height / 2)``.

A JSON cameras file is read strictly: a key that appears twice in one object is an error (``json`` would
keep the last one), and so are nesting too deep to read, integers of more than 4,300 digits, and
parameters that are not finite numbers within float range. Every problem is one
:class:`~prago_cli.errors.InputError` line naming the file, with long names cut to their start and size.
"""

from __future__ import annotations

import math
import re
import shutil
import struct
import tempfile
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from prago_cli.errors import InputError
from prago_cli.io.images import read_exif_focal_px
from prago_cli.io.untrusted import decode_utf8, finite_float, first_line, input_error, parse_json, show_str, show_value
from prago_cli.types import CameraSpec, ImageInfo

# COLMAP camera models prago supports, with their parameters in COLMAP's order.
CAMERA_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "OPENCV_FISHEYE": ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
    "FULL_OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
}
# The model that parameters given without a model name stand for, by their count.
MODEL_BY_PARAM_COUNT = {3: "SIMPLE_PINHOLE", 4: "PINHOLE", 8: "OPENCV"}
_FOCAL_PARAMS = frozenset({"f", "fx", "fy"})
_DEFAULT_ENTRY = "*"
_PREVIEW_COUNT = 5


@dataclass(frozen=True)
class CamerasConfig:
    """Where the intrinsics come from (see the module docstring for the priority)."""

    camera_model: str | None = None  # COLMAP model name for all images (--camera-model)
    camera_params: tuple[float, ...] | None = None  # its parameters, COLMAP order (--camera-params)
    cameras_file: Path | None = None  # JSON per image name, or a COLMAP model
    default_focal_factor: float = 1.2  # f = factor * max(width, height) when nothing else is known
    default_model: str = "SIMPLE_RADIAL"  # model for EXIF and default intrinsics


@dataclass(frozen=True)
class _FileCamera:
    """One camera as given in a cameras file."""

    model: str
    params: tuple[float, ...]
    size: tuple[int, int] | None  # (width, height) when the file gives it


def resolve_cameras(images: list[ImageInfo], cfg: CamerasConfig) -> tuple[list[CameraSpec], list[str]]:
    """One :class:`CameraSpec` per image (same order as ``images``), plus warnings.

    Raises :class:`InputError` for an unknown model, a wrong parameter count, a focal length that is not
    positive, an unreadable cameras file, or a camera in the file whose size disagrees with its image.
    """
    if not cfg.default_focal_factor > 0:
        raise InputError(f"the default focal factor must be > 0, got {cfg.default_focal_factor:g}")
    warnings: list[str] = []
    cameras: dict[int, CameraSpec] = {}
    if cfg.cameras_file is not None:
        cameras, file_warnings = _cameras_from_file(Path(cfg.cameras_file), images)
        warnings += file_warnings
        uncovered = [image.name for i, image in enumerate(images) if i not in cameras]
        if uncovered:
            warnings.append(
                f"{len(uncovered)} images are not in the cameras file {cfg.cameras_file} (their intrinsics come "
                f"from --camera-params, EXIF or the default): {_preview(uncovered)}"
            )

    if cfg.camera_params is not None:
        model = _normalise_model(cfg.camera_model) if cfg.camera_model else _infer_model(cfg.camera_params)
        params = tuple(float(v) for v in cfg.camera_params)
        _check_camera(model, params)
        remaining = [i for i in range(len(images)) if i not in cameras]
        for i in remaining:
            cameras[i] = CameraSpec(model, images[i].width, images[i].height, params, source="user")
        warnings += _size_mismatch_warnings([images[i] for i in remaining])

    warnings += _check_principal_points(images, cameras, cfg)
    fallback_model = _normalise_model(cfg.camera_model or cfg.default_model)
    defaulted = 0
    for i, image in enumerate(images):
        if i in cameras:
            continue
        focal = read_exif_focal_px(image.path, image.width, image.height)
        source = "exif"
        if focal is None:
            focal, source = cfg.default_focal_factor * max(image.width, image.height), "default"
            defaulted += 1
        params = _centred_params(fallback_model, focal, image.width, image.height)
        cameras[i] = CameraSpec(fallback_model, image.width, image.height, params, source=source)
    if defaulted:
        warnings.append(
            f"no intrinsics for {defaulted} images: using f = {cfg.default_focal_factor:g} x max(width, height); "
            "pass --camera-model/--camera-params for better results"
        )
    return [cameras[i] for i in range(len(images))], warnings


def parse_camera_params(text: str) -> tuple[float, ...]:
    """Parse ``"f,cx,cy"`` (commas and/or spaces) into finite floats; InputError otherwise."""
    tokens = [token for token in re.split(r"[,\s]+", text.strip()) if token]
    if not tokens:
        raise InputError("camera parameters are empty; expected numbers such as '1000,320,240'")
    values = []
    for token in tokens:
        try:
            value = float(token)
        except ValueError:
            raise input_error(f"camera parameter {show_str(token)} is not a number (in {show_str(text)})") from None
        if not math.isfinite(value):
            raise input_error(f"camera parameter {show_str(token)} is not a finite number (in {show_str(text)})")
        values.append(value)
    return tuple(values)


# ------------------------------------------------------------------------------------------- validation


def _normalise_model(model: str) -> str:
    name = model.strip().upper()
    if name not in CAMERA_MODELS:
        raise input_error(f"unknown camera model {show_str(model)} (supported: {', '.join(CAMERA_MODELS)})")
    return name


def _infer_model(params: Sequence[float]) -> str:
    model = MODEL_BY_PARAM_COUNT.get(len(params))
    if model is None:
        choices = ", ".join(f"{count} -> {name}" for count, name in MODEL_BY_PARAM_COUNT.items())
        raise InputError(
            f"cannot tell the camera model from {len(params)} parameters; pass --camera-model ({choices})"
        )
    return model


def _camera_problem(model: str, params: Sequence[float]) -> str | None:
    """Why ``params`` are not valid for ``model`` (a supported model name), or None."""
    names = CAMERA_MODELS[model]
    if len(params) != len(names):
        return f"{model} takes {len(names)} parameters ({', '.join(names)}), got {len(params)}"
    if not all(math.isfinite(v) for v in params):
        return f"{model} parameters must be finite numbers"
    for name, value in zip(names, params):
        if name in _FOCAL_PARAMS and not value > 0:
            return f"{model} focal length {name} must be > 0, got {value:g}"
    return None


def _check_camera(model: str, params: Sequence[float]) -> None:
    problem = _camera_problem(model, params)
    if problem:
        raise InputError(problem)


# A principal point further outside its image than this share of the image's size is a mistake (parameters in
# the wrong order, intrinsics of another resolution): an input error. One outside the image but within it (a
# crop of a larger sensor) is only warned about.
PRINCIPAL_POINT_MAX_OUTSIDE = 0.5


def _check_principal_points(images: list[ImageInfo], cameras: dict[int, CameraSpec], cfg: CamerasConfig) -> list[str]:
    """Given intrinsics (``--camera-params``, a cameras file) whose principal point lies outside the image."""
    outside: list[str] = []
    for i, cam in sorted(cameras.items()):
        names = CAMERA_MODELS[cam.model]
        if "cx" not in names:  # a single "c" would be unusual; every supported model names cx, cy
            continue
        cx, cy = cam.params[names.index("cx")], cam.params[names.index("cy")]
        w, h = cam.width, cam.height
        dx = max(-cx, cx - w, 0.0) / max(w, 1)
        dy = max(-cy, cy - h, 0.0) / max(h, 1)
        if max(dx, dy) > PRINCIPAL_POINT_MAX_OUTSIDE:
            from_file = cam.source == "file" and cfg.cameras_file is not None
            what = (f"the principal point ({cx:g}, {cy:g}) of {show_str(images[i].name)} lies far outside its {w}x{h} image "
                    f"(parameters in the wrong order? COLMAP's order for {cam.model}: {', '.join(names)})")
            raise input_error(what, path=cfg.cameras_file) if from_file else input_error(f"--camera-params: {what}")
        if dx > 0 or dy > 0:
            outside.append(images[i].name)
    if outside:
        return [f"the principal point lies outside the image for {len(outside)} images: {_preview(outside)}"]
    return []


def _centred_params(model: str, focal: float, width: int, height: int) -> tuple[float, ...]:
    """``model`` parameters with focal ``focal``, principal point at the image centre, no distortion."""
    centre = {"cx": width / 2.0, "cy": height / 2.0}
    return tuple(focal if name in _FOCAL_PARAMS else centre.get(name, 0.0) for name in CAMERA_MODELS[model])


def _size_mismatch_warnings(images: list[ImageInfo]) -> list[str]:
    sizes = Counter((image.width, image.height) for image in images)
    if len(sizes) <= 1:
        return []
    (width, height), _ = sizes.most_common(1)[0]
    odd = [f"{im.name} ({im.width}x{im.height})" for im in images if (im.width, im.height) != (width, height)]
    return [
        f"--camera-params are applied to images of different sizes: {len(odd)} images are not {width}x{height} "
        f"(the most common size): {_preview(odd, quote=False)}"
    ]


# ------------------------------------------------------------------------------------------- cameras file


def _cameras_from_file(path: Path, images: list[ImageInfo]) -> tuple[dict[int, CameraSpec], list[str]]:
    """Cameras of the images the file covers, by image index, plus warnings."""
    if not path.exists():
        raise InputError("cameras file does not exist", path=path)
    warnings: list[str] = []
    if path.is_dir():
        by_name, default = _read_colmap_model(path), None
    elif path.name == "cameras.txt":
        by_name, default = _read_colmap_model(path.parent), None
    else:
        by_name, default = _read_cameras_json(path)
        image_names = {image.name for image in images}
        unknown = [name for name in by_name if name not in image_names]
        if unknown:
            warnings.append(
                f"{len(unknown)} names in the cameras file are not images in the folder (ignored): {_preview(unknown)}"
            )
    cameras = {}
    for i, image in enumerate(images):
        entry = by_name.get(image.name, default)
        if entry is None:
            continue
        if entry.size is not None and entry.size != (image.width, image.height):
            raise input_error(
                f"the camera of image {show_str(image.name)} is {show_value(entry.size[0])}x{show_value(entry.size[1])} "
                f"but the image is {image.width}x{image.height}",
                path=path,
            )
        cameras[i] = CameraSpec(entry.model, image.width, image.height, entry.params, source="file")
    return cameras, warnings


def _read_cameras_json(path: Path) -> tuple[dict[str, _FileCamera], _FileCamera | None]:
    """Cameras per image name, and the ``"*"`` default (or None)."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise InputError(f"cannot read cameras file: {err.strerror or err}", path=path) from err
    document = parse_json(decode_utf8(data, path, "cameras file"), path, "the cameras file")
    if not isinstance(document, dict):
        raise InputError(
            "a JSON cameras file must be an object mapping image names (or '*') to {'model', 'params'}", path=path
        )
    by_name = {name: _parse_json_camera(entry, name, path) for name, entry in document.items()}
    return by_name, by_name.pop(_DEFAULT_ENTRY, None)


def _parse_json_camera(entry: Any, name: str, path: Path) -> _FileCamera:
    where = "the default camera '*'" if name == _DEFAULT_ENTRY else f"the camera of {show_str(name)}"
    if not isinstance(entry, dict) or not isinstance(entry.get("model"), str):
        raise input_error(f"{where} must be an object with a 'model' name and 'params'", path=path)
    params = entry.get("params")
    if not (isinstance(params, list) and all(_is_number(v) for v in params)):
        raise input_error(f"{where}: 'params' must be a list of numbers, got {show_value(params)}", path=path)
    values = tuple(finite_float(v) for v in params)
    if any(v is None for v in values):
        bad = next(p for p, v in zip(params, values) if v is None)
        raise input_error(f"{where}: 'params' must be finite numbers, got {show_value(bad)}", path=path)
    has_width, has_height = "width" in entry, "height" in entry
    if has_width != has_height:
        raise input_error(f"{where}: give both 'width' and 'height' or neither", path=path)
    size = None
    if has_width:
        if not all(_is_positive_int(entry[key]) for key in ("width", "height")):
            raise input_error(f"{where}: 'width' and 'height' must be positive integers", path=path)
        size = (entry["width"], entry["height"])
    try:
        model = _normalise_model(entry["model"])
    except InputError as err:
        raise input_error(f"{where}: {err.message}", path=path) from None
    problem = _camera_problem(model, values)
    if problem:
        raise input_error(f"{where}: {problem}", path=path)
    return _FileCamera(model, values, size)


def _read_colmap_model(folder: Path) -> dict[str, _FileCamera]:
    """Cameras per image name of a COLMAP model (``cameras`` + ``images``; ``points3D`` is not needed)."""
    import pycolmap  # imported on first use: only COLMAP cameras files need it

    for ext in (".bin", ".txt"):
        if (folder / f"cameras{ext}").is_file() and (folder / f"images{ext}").is_file():
            break
    else:
        raise InputError("a COLMAP model needs cameras.bin + images.bin or cameras.txt + images.txt", path=folder)
    # pycolmap reads a model only with its points3D file: read cameras and images next to an empty one.
    with tempfile.TemporaryDirectory(prefix="prago-cameras-") as tmp:
        for part in ("cameras", "images"):
            shutil.copyfile(folder / f"{part}{ext}", Path(tmp) / f"{part}{ext}")
        (Path(tmp) / f"points3D{ext}").write_bytes(b"" if ext == ".txt" else struct.pack("<Q", 0))
        try:
            reconstruction = pycolmap.Reconstruction(tmp)
        except Exception as err:  # pycolmap reports bad files as ValueError, IndexError, RuntimeError, ...
            raise input_error(f"cannot read COLMAP model: {first_line(str(err)) or type(err).__name__}", path=folder) from None
    by_name = {}
    for image in reconstruction.images.values():
        camera = reconstruction.cameras[image.camera_id]
        model = camera.model.name
        try:
            name = image.name
        except UnicodeDecodeError as err:  # pycolmap hands names over as UTF-8
            raise InputError(f"image {image.image_id}: its name is not UTF-8 text (invalid byte at offset {err.start})",
                             path=folder) from None
        where = f"image {show_str(name)} (COLMAP camera {image.camera_id})"
        if model not in CAMERA_MODELS:
            raise InputError(
                f"{where} uses camera model {model}, which prago does not support "
                f"(supported: {', '.join(CAMERA_MODELS)})",
                path=folder,
            )
        params = tuple(float(v) for v in camera.params)
        problem = _camera_problem(model, params)
        if problem:
            raise input_error(f"{where}: {problem}", path=folder)
        by_name[name] = _FileCamera(model, params, (int(camera.width), int(camera.height)))
    return by_name


# ------------------------------------------------------------------------------------------------ helpers


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _is_positive_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value > 0


def _preview(items: list[str], quote: bool = True) -> str:
    shown = [show_str(item) if quote else item for item in items[:_PREVIEW_COUNT]]
    more = len(items) - _PREVIEW_COUNT
    return ", ".join(shown) + (f" and {more} more" if more > 0 else "")

"""``prago export``: the camera poses of a COLMAP model in the conventions other tools read.

Formats (``FORMATS``), each naming its convention inside the file:

``colmap-txt``
    A COLMAP text model folder (``cameras.txt``, ``images.txt``, ``points3D.txt``, ``rigs.txt``,
    ``frames.txt``) written by pycolmap, with a comment line at the top of each file: poses are
    ``cam_from_world`` (world-to-camera, OpenCV camera axes), quaternions ``QW QX QY QZ``, COLMAP pixels.
``transforms-json``
    nerfstudio's / instant-ngp's ``transforms.json``: ``camera_model`` (``OPENCV`` or ``OPENCV_FISHEYE``),
    ``fl_x``, ``fl_y``, ``cx``, ``cy``, ``w``, ``h``, the distortion keys the COLMAP model has (``k1`` ...
    ``k4``, ``p1``, ``p2``), and ``frames: [{file_path, transform_matrix, colmap_im_id}]`` where
    ``transform_matrix`` is the 4x4 camera-to-world matrix with OpenGL camera axes (x right, y up, the
    camera looks down -z), and ``confidence`` (prago's probability that the image's rotation error is
    under 5 degrees) where the run's ``prago_run.json`` has it. The world frame is the model's own: no
    axis reordering, hence no ``applied_transform``. Intrinsics are top-level when all cameras agree, else per frame (nerfstudio
    reads both). ``cx``/``cy`` are COLMAP's values unchanged: nerfstudio and instant-ngp put pixel
    centres at +0.5 from the image corner as COLMAP does (nerfstudio's ``colmap_to_json`` copies them
    too; see :data:`prago_cli.io.conventions.COLMAP_TO_NERFSTUDIO_PIXEL_SHIFT`). The key ``prago``
    records the convention in words.
``tum``
    A TUM RGB-D trajectory: ``timestamp tx ty tz qx qy qz qw`` per line, the pose ``world_from_cam``
    (t is the camera centre; camera axes x right, y down, z forward as TUM's optical frame), quaternion in
    x, y, z, w order with ``qw >= 0``. The timestamp is the image file's stem when every registered image's
    stem is a decimal number (TUM's ``1341847981.726650.png``), written as in the name; otherwise the
    image's index in name order. Lines are sorted by timestamp; ``#`` lines are comments.
``csv``
    One row per image: ``image_id, image_name, camera_id``, then ``cam_from_world`` and ``world_from_cam``
    as ``qw, qx, qy, qz, tx, ty, tz`` each (``world_from_cam`` t is the camera centre), then ``confidence``
    (empty where unknown); ``#`` comment lines first name the convention.

Confidences come from the ``prago_run.json`` in the model folder or its parent (a ``prago run`` output);
a model from elsewhere, or a run from before confidences, has none.

The ``*_text`` / ``transforms_json`` functions are pure (model in, text or dict out);
:func:`export_model` reads a model and writes a file or folder atomically.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
import shutil
import tempfile
from pathlib import Path, PurePosixPath
from typing import Any

from prago_cli import __version__
from prago_cli.errors import InputError, OutputExistsError
from prago_cli.geometry.rotations import matrix_to_quat
from prago_cli.io.conventions import (
    COLMAP_TO_NERFSTUDIO_PIXEL_SHIFT,
    cam_from_world_to_opengl_c2w,
    cam_from_world_to_tum,
    cam_from_world_to_world_from_cam,
    rigid_from_pycolmap,
)
from prago_cli.report import run_confidences

FORMATS = ("colmap-txt", "transforms-json", "tum", "csv")

POSE_CONVENTION = (
    "cam_from_world: world-to-camera, x_cam = R x_world + t; camera axes x right, y down, z forward (OpenCV, "
    "COLMAP); quaternions Hamilton, unit norm"
)
PIXEL_CONVENTION = "pixels: the upper-left image corner is (0, 0), the centre of the upper-left pixel (0.5, 0.5) (COLMAP)"

# COLMAP model -> (nerfstudio camera_model, COLMAP parameter name -> transforms.json key). COLMAP's single
# focal length f becomes fl_x and fl_y; the OpenCV distortion names agree.
_NERFSTUDIO_MODELS: dict[str, tuple[str, dict[str, str]]] = {
    "SIMPLE_PINHOLE": ("OPENCV", {"f": "fl", "cx": "cx", "cy": "cy"}),
    "PINHOLE": ("OPENCV", {"fx": "fl_x", "fy": "fl_y", "cx": "cx", "cy": "cy"}),
    "SIMPLE_RADIAL": ("OPENCV", {"f": "fl", "cx": "cx", "cy": "cy", "k": "k1"}),
    "RADIAL": ("OPENCV", {"f": "fl", "cx": "cx", "cy": "cy", "k1": "k1", "k2": "k2"}),
    "OPENCV": ("OPENCV", {"fx": "fl_x", "fy": "fl_y", "cx": "cx", "cy": "cy", "k1": "k1", "k2": "k2", "p1": "p1", "p2": "p2"}),
    "OPENCV_FISHEYE": ("OPENCV_FISHEYE", {"fx": "fl_x", "fy": "fl_y", "cx": "cx", "cy": "cy", "k1": "k1", "k2": "k2", "k3": "k3", "k4": "k4"}),
    # FULL_OPENCV's k4..k6 are the rational model's denominator, which nerfstudio lacks: only exported when 0.
    "FULL_OPENCV": ("OPENCV", {"fx": "fl_x", "fy": "fl_y", "cx": "cx", "cy": "cy", "k1": "k1", "k2": "k2", "p1": "p1", "p2": "p2", "k3": "k3"}),
}
_INTRINSIC_KEYS = ("camera_model", "fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "k3", "k4", "p1", "p2")
_NUMBER_STEM = re.compile(r"^[0-9]+(\.[0-9]+)?$")


# ------------------------------------------------------------------------------------------------ reading


def resolve_model_dir(path: Path, model_index: int | None = None) -> Path:
    """A COLMAP model folder: ``path`` itself, or sub-model ``model_index`` (default 0, the largest) of a
    ``prago run`` / ``colmap mapper`` output."""
    from prago_cli.evaluation import find_models, is_model_dir

    path = Path(path)
    if is_model_dir(path):
        if model_index not in (None, 0):
            raise InputError(f"is a single COLMAP model: there is no sub-model {model_index}", path=path)
        return path
    models = find_models(path)
    k = 0 if model_index is None else model_index
    by_name = {int(p.name): p for p in models}
    if k not in by_name:
        raise InputError(f"no sub-model {k} (found {', '.join(str(i) for i in sorted(by_name))})", path=path)
    return by_name[k]


def read_reconstruction(model_dir: Path):
    """``pycolmap.Reconstruction`` of a model folder (text or binary); InputError when unreadable or empty."""
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as err:  # pycolmap raises ValueError/RuntimeError with a C++ message
        raise InputError(f"cannot read COLMAP model: {err}", path=model_dir) from err
    if not _registered(rec):
        raise InputError("the COLMAP model has no registered image", path=model_dir)
    return rec


def _registered(rec) -> list:
    """Registered images, sorted by name."""
    return sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)


# ------------------------------------------------------------------------------------------------ formats


def transforms_json(rec, image_prefix: str = "images", source: str | None = None,
                    confidences: dict[str, float] | None = None) -> dict[str, Any]:
    """nerfstudio / instant-ngp ``transforms.json`` content (see the module docstring); ``confidences``:
    image name -> confidence, a frame's ``confidence`` key where known."""
    confidences = confidences or {}
    images = _registered(rec)
    intrinsics = {im.image_id: _nerfstudio_intrinsics(rec.cameras[im.camera_id]) for im in images}
    shared = len({json.dumps(v, sort_keys=True) for v in intrinsics.values()}) == 1
    models = {v["camera_model"] for v in intrinsics.values()}
    if len(models) > 1:
        raise InputError(f"cameras mix {' and '.join(sorted(models))} models, which one transforms.json cannot hold")
    frames = []
    for im in images:
        frame: dict[str, Any] = {
            "file_path": str(PurePosixPath(image_prefix) / im.name) if image_prefix else im.name,
            "transform_matrix": cam_from_world_to_opengl_c2w(rigid_from_pycolmap(im.cam_from_world())).tolist(),
            "colmap_im_id": int(im.image_id),
        }
        if im.name in confidences:
            frame["confidence"] = float(confidences[im.name])
        if not shared:
            frame.update({k: v for k, v in intrinsics[im.image_id].items() if k != "camera_model"})
        frames.append(frame)
    out: dict[str, Any] = {}
    if shared:
        out.update(next(iter(intrinsics.values())))
    else:
        out["camera_model"] = models.pop()
    out["frames"] = frames
    out["prago"] = {
        "exported_by": f"prago {__version__} export --format transforms-json",
        "source": source,
        "transform_matrix": "camera-to-world (world_from_cam), 4x4, rows of the matrix",
        "camera_axes": "OpenGL: x right, y up, z backward (the camera looks down -z); COLMAP's cameras flipped in y and z",
        "world_axes": "the COLMAP model's world frame, unchanged (no axis reordering: no applied_transform)",
        "pixels": "cx, cy as in COLMAP (upper-left image corner at (0, 0), pixel centres at +0.5, as nerfstudio's rays)",
        "file_path": f"image name prefixed with {image_prefix!r}" if image_prefix else "image name (relative to the image folder)",
    }
    if confidences:
        out["prago"]["confidence"] = "per frame where known: prago's probability that the image's rotation error is under 5 degrees"
    return out


def _nerfstudio_intrinsics(camera) -> dict[str, Any]:
    name = camera.model.name
    if name not in _NERFSTUDIO_MODELS:
        raise InputError(f"camera model {name} has no transforms.json equivalent (supported: {', '.join(_NERFSTUDIO_MODELS)})")
    model, mapping = _NERFSTUDIO_MODELS[name]
    names = [s.strip() for s in camera.params_info.split(",")]
    values = dict(zip(names, (float(v) for v in camera.params)))
    if name == "FULL_OPENCV" and any(abs(values[k]) > 0 for k in ("k4", "k5", "k6")):
        raise InputError("FULL_OPENCV camera with nonzero k4, k5 or k6 (rational distortion) has no transforms.json equivalent")
    out: dict[str, Any] = {"camera_model": model}
    for src, dst in mapping.items():
        if dst == "fl":
            out["fl_x"] = out["fl_y"] = values[src]
        else:
            out[dst] = values[src]
    out["cx"] += COLMAP_TO_NERFSTUDIO_PIXEL_SHIFT
    out["cy"] += COLMAP_TO_NERFSTUDIO_PIXEL_SHIFT
    out["w"], out["h"] = int(camera.width), int(camera.height)
    return {k: out[k] for k in _INTRINSIC_KEYS if k in out}


def tum_timestamps(names: list[str]) -> tuple[list[str], str]:
    """TUM timestamps for image names (in name order), as written, and how they were made."""
    stems = [PurePosixPath(n).stem for n in names]
    if stems and all(_NUMBER_STEM.match(s) for s in stems) and len({float(s) for s in stems}) == len(stems):
        return stems, "the image file name's stem (a number), as written in the name"
    return [str(k) for k in range(len(names))], "the image's index in name order (file names are not all numbers)"


def tum_text(rec, source: str | None = None) -> str:
    """A TUM RGB-D trajectory of the registered images (see the module docstring)."""
    images = _registered(rec)
    stamps, how = tum_timestamps([im.name for im in images])
    lines = [
        f"# prago {__version__} export --format tum" + (f" of {source}" if source else ""),
        "# timestamp tx ty tz qx qy qz qw",
        "# pose: world_from_cam (camera-to-world): t is the camera centre in world coordinates, q (Hamilton, "
        "x y z w order, qw >= 0) rotates camera axes into world axes; camera axes x right, y down, z forward (OpenCV)",
        f"# timestamp: {how}",
    ]
    rows = []
    for stamp, im in zip(stamps, images):
        pose = cam_from_world_to_tum(rigid_from_pycolmap(im.cam_from_world()))
        rows.append((float(stamp), " ".join([stamp, *(_num(v) for v in pose)])))
    lines += [r for _, r in sorted(rows, key=lambda r: r[0])]
    return "\n".join(lines) + "\n"


CSV_COLUMNS = (
    "image_id", "image_name", "camera_id",
    *(f"cam_from_world_{k}" for k in ("qw", "qx", "qy", "qz", "tx", "ty", "tz")),
    *(f"world_from_cam_{k}" for k in ("qw", "qx", "qy", "qz", "tx", "ty", "tz")),
    "confidence",
)


def csv_text(rec, source: str | None = None, confidences: dict[str, float] | None = None) -> str:
    """Poses as CSV (see the module docstring); ``#`` comment lines first; ``confidences``: image name ->
    confidence (the column is empty for the others)."""
    confidences = confidences or {}
    buf = io.StringIO()
    buf.write(f"# prago {__version__} export --format csv" + (f" of {source}" if source else "") + "\n")
    buf.write(f"# {POSE_CONVENTION}; R from (qw, qx, qy, qz)\n")
    buf.write("# world_from_cam: the inverse (camera-to-world): world_from_cam_t is the camera centre in world coordinates\n")
    buf.write("# confidence: prago's probability that the image's rotation error is under 5 degrees (empty: unknown)\n")
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for im in _registered(rec):
        cam_from_world = rigid_from_pycolmap(im.cam_from_world())
        row: list[Any] = [int(im.image_id), im.name, int(im.camera_id)]
        for pose in (cam_from_world, cam_from_world_to_world_from_cam(cam_from_world)):
            row += [_num(v) for v in (*matrix_to_quat(pose.R), *pose.t)]
        row.append(_num(confidences[im.name]) if im.name in confidences else "")
        writer.writerow(row)
    return buf.getvalue()


def colmap_text_files(rec, source: str | None = None) -> dict[str, str]:
    """The files of a COLMAP text model (pycolmap's writer), each with a convention comment on top."""
    header = (
        f"# prago {__version__} export --format colmap-txt" + (f" of {source}" if source else "") + "\n"
        f"# convention: {POSE_CONVENTION}, written QW QX QY QZ (rigs/frames: sensor_from_rig, rig_from_world); "
        f"{PIXEL_CONVENTION}\n"
    )
    with tempfile.TemporaryDirectory(prefix="prago-export-") as tmp:
        rec.write_text(tmp)
        return {p.name: header + p.read_text() for p in sorted(Path(tmp).iterdir()) if p.suffix == ".txt"}


def _num(v: float) -> str:
    """Shortest text that reads back as the same float."""
    return repr(float(v))


# ------------------------------------------------------------------------------------------------ writing


def export_model(model: Path, fmt: str, out: Path, overwrite: bool = False, model_index: int | None = None,
                 image_prefix: str = "images") -> dict[str, Any]:
    """Read the model at ``model`` (a model folder or a run output) and write ``fmt`` to ``out`` atomically.

    Raises :class:`OutputExistsError` when ``out`` exists and ``overwrite`` is False, :class:`InputError`
    for an unreadable model or one the format cannot represent. Returns a JSON-ready summary.
    """
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r} ({' | '.join(FORMATS)})")
    out = Path(out)
    if out.exists() and not overwrite:
        raise OutputExistsError("output already exists (pass --overwrite to replace it)", path=out)
    model_dir = resolve_model_dir(model, model_index)
    rec = read_reconstruction(model_dir)
    source = str(model_dir)
    registered = {im.name for im in _registered(rec)}
    confidences = {n: c for n, c in run_confidences(model_dir).items() if n in registered}
    if fmt == "colmap-txt":
        _write_folder(out, colmap_text_files(rec, source), overwrite)
    elif fmt == "transforms-json":
        _write_file(out, json.dumps(transforms_json(rec, image_prefix, source, confidences), indent=1) + "\n", overwrite)
    elif fmt == "tum":
        _write_file(out, tum_text(rec, source), overwrite)
    else:
        _write_file(out, csv_text(rec, source, confidences), overwrite)
    summary: dict[str, Any] = {"format": fmt, "model": source, "output": str(out), "num_images": len(registered)}
    if fmt in ("transforms-json", "csv"):
        summary["num_with_confidence"] = len(confidences)
    return summary


def _write_file(path: Path, text: str, overwrite: bool) -> None:
    path = Path(path)
    if path.exists() and path.is_dir():
        raise InputError("output exists and is a folder, expected a file", path=path)
    parent = path.absolute().parent
    if not parent.is_dir():
        raise InputError("the parent folder of the output does not exist", path=parent)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
        if path.exists() and not overwrite:
            raise OutputExistsError("output already exists (pass --overwrite to replace it)", path=path)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _write_folder(path: Path, files: dict[str, str], overwrite: bool) -> None:
    from prago_cli.io.colmap_model import commit_output_dir, prepare_output_dir

    tmp = prepare_output_dir(path, overwrite)
    try:
        for name, text in files.items():
            (tmp / name).write_text(text, encoding="utf-8")
        commit_output_dir(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise

"""COLMAP sparse models: build ``pycolmap.Reconstruction`` objects from prago's results and write them.

Layout, as ``colmap mapper`` writes it: ``OUT/0``, ``OUT/1``, ... one sub-model per connected
component, largest first, plus ``OUT/prago_run.json``. Writing is atomic: everything goes to a
temporary sibling folder that replaces ``OUT`` only once complete, so an interrupted or failed run
leaves no half-written output and an existing output is untouched unless ``overwrite`` is set.

Every image of a model carries all its keypoints as ``points2D`` (prago pixels, which are COLMAP's);
those in a track reference their ``point3D``, and each point carries its mean reprojection error. Cameras are written one per image, with the model and
parameters prago used.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from prago_cli.errors import InputError, OutputExistsError
from prago_cli.io.conventions import rigid_from_pycolmap, rigid_to_pycolmap
from prago_cli.types import CameraSpec, ImageFeatures, ImageInfo, ModelResult

# COLMAP 3.8 (Debian's colmap, used for the bundle_adjuster hand-off) reads these models; newer ones it does not.
COLMAP38_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "OPENCV_FISHEYE", "FULL_OPENCV")


def model_to_reconstruction(
    model: ModelResult, images: list[ImageInfo], cameras: list[CameraSpec], features: list[ImageFeatures]
):
    """One :class:`ModelResult` -> ``pycolmap.Reconstruction``; image and camera ids are ``index + 1``."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    for k in model.image_ids:
        rec.add_camera_with_trivial_rig(cameras[k].to_pycolmap(camera_id=k + 1))
    for k in model.image_ids:
        points2D = pycolmap.Point2DList([pycolmap.Point2D(np.asarray(xy, dtype=np.float64)) for xy in features[k].keypoints])
        image = pycolmap.Image(name=images[k].name, points2D=points2D, camera_id=k + 1, image_id=k + 1)
        rec.add_image_with_trivial_frame(image, rigid_to_pycolmap(model.cam_from_world[k]))
    for xyz, rgb, track in zip(model.points_xyz, model.points_rgb, model.tracks):
        elements = [pycolmap.TrackElement(int(img) + 1, int(kp)) for img, kp in track]
        rec.add_point3D(np.asarray(xyz, dtype=np.float64), pycolmap.Track(elements), np.asarray(rgb, dtype=np.uint8))
    # each point's ERROR (points3D.txt/.bin): its mean reprojection error over its track, computed by COLMAP
    # itself (what ``colmap model_analyzer`` averages; equal to prago's own to 1e-12); left at -1 otherwise
    rec.update_point_3d_errors()
    return rec


def reconstruction_to_model(rec, template: ModelResult) -> ModelResult:
    """Read poses and points back from a (bundle-adjusted) reconstruction built by :func:`model_to_reconstruction`."""
    cam_from_world = {img_id - 1: rigid_from_pycolmap(rec.image(img_id).cam_from_world()) for img_id in rec.reg_image_ids()}
    xyz, rgb, err, tracks = [], [], [], []
    for pid in sorted(rec.points3D):
        p = rec.points3D[pid]
        elems = [(e.image_id - 1, e.point2D_idx) for e in p.track.elements]
        if len(elems) < 2:
            continue
        xyz.append(np.array(p.xyz))
        rgb.append(np.array(p.color, dtype=np.uint8))
        err.append(float(p.error))
        tracks.append(np.array(sorted(elems), dtype=np.int64))
    return ModelResult(
        image_ids=sorted(cam_from_world), cam_from_world=cam_from_world,
        points_xyz=np.array(xyz).reshape(-1, 3), points_rgb=np.array(rgb, dtype=np.uint8).reshape(-1, 3),
        points_error=np.array(err), tracks=tracks, edges=template.edges, stats=dict(template.stats),
    )


def update_camera_specs(rec, cameras: list[CameraSpec]) -> list[CameraSpec]:
    """Cameras refined by bundle adjustment, back as :class:`CameraSpec` (others unchanged)."""
    out = list(cameras)
    for cam_id, cam in rec.cameras.items():
        k = cam_id - 1
        out[k] = CameraSpec(cameras[k].model, cameras[k].width, cameras[k].height, tuple(float(x) for x in cam.params), cameras[k].source)
    return out


def prepare_output_dir(out: Path, overwrite: bool) -> Path:
    """Check the output path and return a fresh temporary sibling folder to write into."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise OutputExistsError("output already exists (pass --overwrite to replace it)", path=out)
    if out.exists() and not out.is_dir():
        raise InputError("output path exists and is not a folder", path=out)
    parent = out.absolute().parent
    if not parent.exists():
        raise InputError("the parent folder of the output does not exist", path=parent)
    return Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=parent))


def commit_output_dir(tmp: Path, out: Path) -> None:
    """Move a completed temporary folder into place (replacing an old output only now)."""
    out = Path(out)
    if out.exists():
        trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.absolute().parent))
        os.replace(out, trash / "old")
        os.replace(tmp, out)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(tmp, out)


def write_models(
    out: Path,
    reconstructions: list[Any],
    run_summary: dict[str, Any],
    output_format: str = "bin",
    overwrite: bool = False,
) -> list[Path]:
    """Write ``OUT/<k>/`` per reconstruction and ``OUT/prago_run.json``, atomically. Returns the model folders."""
    if output_format not in ("bin", "txt"):
        raise ValueError(f"unknown output format {output_format!r} (bin | txt)")
    tmp = prepare_output_dir(out, overwrite)
    try:
        paths = []
        for k, rec in enumerate(reconstructions):
            sub = tmp / str(k)
            sub.mkdir()
            if output_format == "txt":
                rec.write_text(str(sub))
            else:
                rec.write_binary(str(sub))
            paths.append(Path(out) / str(k))
        with open(tmp / "prago_run.json", "w") as f:
            json.dump(run_summary, f, indent=1, default=_json_default)
            f.write("\n")
        commit_output_dir(tmp, Path(out))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return paths


def _json_default(obj: Any) -> Any:
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj)}")

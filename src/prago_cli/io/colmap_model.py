"""COLMAP sparse models: build ``pycolmap.Reconstruction`` objects from prago's results and write them.

Layout, as ``colmap mapper`` writes it: ``OUT/0``, ``OUT/1``, ... one sub-model per connected
component, largest first, plus ``OUT/prago_run.json``. Writing is atomic: everything goes to a
temporary sibling folder that replaces ``OUT`` only once complete (:func:`commit_output_dir`: on Linux
one exchange of the two folders), so an interrupted or failed run leaves no half-written output and an
existing output is untouched unless ``overwrite`` is set.

Every image of a model carries all its keypoints as ``points2D`` (prago pixels, which are COLMAP's);
those in a track reference their ``point3D``, and each point carries its mean reprojection error. Cameras are written one per image, with the model and
parameters prago used.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import sys
import tempfile
import threading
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
        confidence=dict(template.confidence),
    )


def update_camera_specs(rec, cameras: list[CameraSpec]) -> list[CameraSpec]:
    """Cameras refined by bundle adjustment, back as :class:`CameraSpec` (others unchanged)."""
    out = list(cameras)
    for cam_id, cam in rec.cameras.items():
        k = cam_id - 1
        out[k] = CameraSpec(cameras[k].model, cameras[k].width, cameras[k].height, tuple(float(x) for x in cam.params), cameras[k].source)
    return out


def check_output_dir(out: Path, overwrite: bool, what: str = "output") -> None:
    """Fail at once, before any work, where ``out`` cannot become a model folder: it exists and ``overwrite``
    is not set (:class:`OutputExistsError`), it exists and is not a folder, or its parent is missing, not a
    folder or not writable (:class:`InputError`)."""
    out = Path(out)
    if out.exists() or out.is_symlink():
        if not overwrite:
            raise OutputExistsError(f"{what} already exists (pass --overwrite to replace it)", path=out)
        if not out.is_dir():
            raise InputError(f"{what} path exists and is not a folder", path=out)
    _check_parent(out, what)


def check_output_file(path: Path, overwrite: bool, what: str) -> None:
    """As :func:`check_output_dir` for a file output (``--database``, ``--plot``, a boxes file)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{what} path is a folder, expected a file name", path=path)
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{what} already exists (pass --overwrite to replace it)", path=path)
    _check_parent(path, what)


def _check_parent(path: Path, what: str) -> None:
    parent = path.absolute().parent
    if not parent.exists():
        raise InputError(f"the folder of the {what} does not exist", path=parent)
    if not parent.is_dir():
        raise InputError(f"the parent of the {what} is not a folder", path=parent)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"the folder of the {what} is not writable", path=parent)


# Seconds to pause inside :func:`commit_output_dir`, after the new output is complete and before it replaces
# the old one: lets the kill tests (tests/cli/test_outputs.py, bench/bench_kill.py) hit the commit itself.
COMMIT_PAUSE_ENV = "PRAGO_TEST_COMMIT_PAUSE_S"

# Temporary siblings of an output folder: ``.OUT.tmp-<pid>-<random>`` (being written), ``.OUT.old-<pid>-<random>``
# (the previous output, being removed). The pid says whether the run that made one is still alive.
_TMP_KINDS = ("tmp", "old")


def remove_stale_temporaries(out: Path) -> list[str]:
    """Remove the temporary siblings of ``out`` left by runs that were killed (their process is gone).
    Returns what was removed, for the run's warnings."""
    out = Path(out)
    parent = out.absolute().parent
    removed = []
    if not parent.is_dir():
        return removed
    for kind in _TMP_KINDS:
        for path in parent.glob(f".{glob.escape(out.name)}.{kind}-*"):
            pid = _owner_pid(path.name.rsplit(f".{kind}-", 1)[-1])
            if pid is None or pid == os.getpid() or _alive(pid):
                continue
            shutil.rmtree(path, ignore_errors=True)
            if not path.exists():
                removed.append(str(path))
    return removed


def _owner_pid(suffix: str) -> int | None:
    head = suffix.split("-", 1)[0]
    return int(head) if head.isdigit() else None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def prepare_output_dir(out: Path, overwrite: bool) -> Path:
    """Check the output path and return a fresh temporary sibling folder to write into."""
    out = Path(out)
    check_output_dir(out, overwrite)
    return Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-{os.getpid()}-", dir=out.absolute().parent))


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux ``renameat2(RENAME_EXCHANGE)``); False where the system or the file
    system does not offer it."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes
    import errno

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def commit_output_dir(tmp: Path, out: Path) -> None:
    """Move a completed temporary folder into place, replacing an old output only now.

    On Linux the new and the old folder are exchanged in one step (``renameat2`` with ``RENAME_EXCHANGE``):
    at every moment ``out`` is either the whole old output or the whole new one, and a kill at any point
    leaves at most a temporary sibling, which the next run on ``out`` removes. Elsewhere (or on a file
    system without the exchange) the old output is first renamed aside, then the new one renamed in: a kill
    between the two leaves ``out`` missing, with the old copy in ``.OUT.old-*``. SIGINT and SIGTERM wait
    until the commit is done.
    """
    out = Path(out)
    blocked = _block_signals()
    try:
        if os.environ.get(COMMIT_PAUSE_ENV):  # tests only: hold the commit open so that a kill lands inside it
            import time

            time.sleep(float(os.environ[COMMIT_PAUSE_ENV]))
        if not out.exists():
            os.replace(tmp, out)
            return
        if _exchange(tmp, out):
            trash = tmp  # now holds the previous output
        else:
            trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-{os.getpid()}-", dir=out.absolute().parent))
            os.replace(out, trash / "old")
            os.replace(tmp, out)
        shutil.rmtree(trash, ignore_errors=True)
    finally:
        _restore_signals(blocked)


def _block_signals():
    import signal

    if not hasattr(signal, "pthread_sigmask") or threading.current_thread() is not threading.main_thread():
        return None
    return signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})


def _restore_signals(previous) -> None:
    import signal

    if previous is not None:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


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

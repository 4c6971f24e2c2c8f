"""COLMAP ``database.db`` from a prago run, so that COLMAP tools can pick up where prago stopped.

Why: ``colmap point_triangulator`` / ``pycolmap.triangulate_points``, ``colmap mapper`` (incremental
or global) and the dense tools all read a COLMAP database, not a sparse model. Writing prago's
features and verified matches into one lets a user re-triangulate prago's poses, or run COLMAP's own
mapper on prago's features, without extracting and matching again.

What is written (all through ``pycolmap.Database``, never by hand-written SQL):

* **cameras**: one per image, ``camera_id = image index + 1`` (the same ids as
  :mod:`prago_cli.io.colmap_model`), prago's model and parameters, and ``prior_focal_length`` set when
  the intrinsics were given or read from EXIF (:attr:`CameraSpec.known`). The flag means "this focal is
  good enough for calibrated estimation"; it does not freeze the focal in bundle adjustment.
* **rigs and frames**: a trivial rig per camera (``rig_id = camera_id``) and a trivial frame per image
  (``frame_id = image_id``), as COLMAP 4's feature extractor writes them and as
  ``Reconstruction.add_camera_with_trivial_rig`` / ``add_image_with_trivial_frame`` number them.
  pycolmap 4.2.1's ``Database.write_image`` does not create them by itself.
* **images**: every input image, ``image_id = index + 1`` and its COLMAP ``NAME``, including images that
  were left out of every model (they still have features and may be matched).
* **keypoints**: float32 ``(N, 4)`` rows ``x, y, scale, orientation``. prago's keypoints are already
  in COLMAP's pixel convention (pixel centres at +0.5), so they are written unchanged.
* **descriptors**: prago keeps RootSIFT as unit-norm float32; COLMAP stores SIFT as ``uint8`` (type
  ``SIFT``). COLMAP's default SIFT normalisation is also L1-root followed by L2 normalisation, and it
  quantises such a unit-norm vector by ``round(512 * d)`` clipped to ``[0, 255]``
  (:func:`rootsift_to_uint8`), so the same transform makes prago's descriptors comparable with COLMAP's.
* **matches**: prago does not keep the putative matches in :class:`RunResult` (a
  :class:`PairGeometry` holds only ``inlier_matches``). For every pair with ``num_matches > 0`` and at
  least one inlier, the inlier matches are written as the pair's ``matches``.
* **two-view geometries**: for such a pair that also has a relative pose, ``config = CALIBRATED`` (2),
  the same inlier matches, ``E`` (prago's, or ``[t]x R`` from the pose when the pair has none) and
  ``cam2_from_cam1`` (camera ``i`` into camera ``j``; ``image_id1 = i + 1``). Pairs without a pose get
  no geometry: COLMAP reads an absent geometry as "not verified", whereas an identity pose would be
  read as a pose. pycolmap swaps pairs whose first id is the larger one; prago's pairs have ``i < j``.

Writing is atomic: the database is built in a temporary file next to ``path`` and moved into place
with :func:`os.replace` only when complete, so an existing database is untouched unless the new one
is fully written (and ``overwrite`` is set).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from prago_cli.errors import InputError, OutputExistsError
from prago_cli.io.conventions import rigid_to_pycolmap
from prago_cli.types import ImageFeatures, PairGeometry, RunResult

# COLMAP's TwoViewGeometry::ConfigurationType value for a calibrated (essential-matrix) pair.
CALIBRATED = 2
# COLMAP quantises unit-norm (Root)SIFT to bytes by this factor (FeatureDescriptorsToUnsignedByte).
SIFT_UINT8_SCALE = 512.0
# SQLite side files that may sit next to the database while it is open.
_SQLITE_SIDE_SUFFIXES = ("-journal", "-wal", "-shm")


def rootsift_to_uint8(descriptors: np.ndarray) -> np.ndarray:
    """Unit-norm RootSIFT float descriptors ``(N, 128)`` -> COLMAP's ``uint8`` SIFT: ``clip(round(512 d), 0, 255)``."""
    d = np.asarray(descriptors, dtype=np.float32).reshape(-1, 128)
    return np.clip(np.round(SIFT_UINT8_SCALE * d), 0, 255).astype(np.uint8)


def keypoints_for_colmap(features: ImageFeatures) -> np.ndarray:
    """Keypoint rows ``x, y, scale, orientation`` as float32 ``(N, 4)``; x, y unchanged (already COLMAP pixels)."""
    n = len(features)
    out = np.zeros((n, 4), dtype=np.float32)
    if n:
        out[:, :2] = np.asarray(features.keypoints, dtype=np.float64).reshape(n, 2)
        out[:, 2] = np.asarray(features.scales, dtype=np.float32).reshape(n) if len(features.scales) else 1.0
        out[:, 3] = np.asarray(features.orientations, dtype=np.float32).reshape(n) if len(features.orientations) else 0.0
    return out


def _essential_from_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``E = [t]x R`` for ``x2 = R x1 + t`` (so that ``x2^T E x1 = 0``)."""
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return tx @ np.asarray(R, dtype=np.float64)


def _two_view_geometry(pair: PairGeometry, matches: np.ndarray):
    import pycolmap

    pose = pair.cam2_from_cam1
    E = pair.E if pair.E is not None else _essential_from_pose(pose.R, np.asarray(pose.t, dtype=np.float64))
    tvg = pycolmap.TwoViewGeometry()
    tvg.config = CALIBRATED
    tvg.E = np.asarray(E, dtype=np.float64).reshape(3, 3)
    tvg.cam2_from_cam1 = rigid_to_pycolmap(pose)
    tvg.inlier_matches = matches
    return tvg


def _check_path(path: Path, overwrite: bool) -> Path:
    parent = path.absolute().parent
    if not parent.is_dir():
        raise InputError("the parent folder of the database does not exist", path=parent)
    if path.exists() or path.is_symlink():
        if path.is_dir():
            raise InputError("database path exists and is a folder", path=path)
        if not overwrite:
            raise OutputExistsError("database already exists (pass --overwrite to replace it)", path=path)
    return parent


def _remove_temp(tmp: Path) -> None:
    for p in [tmp] + [Path(str(tmp) + s) for s in _SQLITE_SIDE_SUFFIXES]:
        try:
            p.unlink()
        except FileNotFoundError:
            pass


def _fill(db, result: RunResult) -> dict:
    import pycolmap

    n = len(result.images)
    if len(result.cameras) != n:
        raise ValueError(f"{len(result.cameras)} cameras for {n} images")
    counts = dict(num_cameras=0, num_images=0, num_keypoints=0, num_descriptors=0, num_matched_pairs=0, num_two_view_geometries=0)

    for k, (info, spec) in enumerate(zip(result.images, result.cameras)):
        cam = spec.to_pycolmap(camera_id=k + 1)
        cam.has_prior_focal_length = bool(spec.known)
        db.write_camera(cam, use_camera_id=True)
        counts["num_cameras"] += 1

        rig = pycolmap.Rig()
        rig.rig_id = k + 1
        rig.add_ref_sensor(cam.sensor_id)
        db.write_rig(rig, use_rig_id=True)

        image = pycolmap.Image(name=info.name, camera_id=k + 1, image_id=k + 1)
        db.write_image(image, use_image_id=True)
        counts["num_images"] += 1

        frame = pycolmap.Frame()
        frame.frame_id = k + 1
        frame.rig_id = k + 1
        frame.add_data_id(image.data_id)
        db.write_frame(frame, use_frame_id=True)

        if k < len(result.features):
            feats = result.features[k]
            db.write_keypoints(k + 1, keypoints_for_colmap(feats))
            counts["num_keypoints"] += len(feats)
            desc = np.asarray(feats.descriptors)
            if desc.size and desc.shape[0] == len(feats):
                db.write_descriptors(k + 1, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, rootsift_to_uint8(desc)))
                counts["num_descriptors"] += int(desc.shape[0])

    for (i, j), pair in sorted(result.pairs.items()):
        if pair.num_matches <= 0 or len(pair.inlier_matches) == 0:
            # No putative matches are kept in RunResult, and an empty row adds nothing for COLMAP.
            continue
        if not (0 <= i < n and 0 <= j < n and i != j):
            raise ValueError(f"pair ({i}, {j}) refers to images outside 0..{n - 1}")
        matches = np.ascontiguousarray(np.asarray(pair.inlier_matches).reshape(-1, 2), dtype=np.uint32)
        db.write_matches(i + 1, j + 1, matches)
        counts["num_matched_pairs"] += 1
        if pair.cam2_from_cam1 is not None:
            db.write_two_view_geometry(i + 1, j + 1, _two_view_geometry(pair, matches))
            counts["num_two_view_geometries"] += 1
    return counts


def write_database(path: Path, result: RunResult, overwrite: bool = False) -> dict:
    """Write ``result`` as a COLMAP database at ``path``, atomically. Returns counts of what was written.

    Raises :class:`OutputExistsError` if ``path`` exists and ``overwrite`` is not set, and
    :class:`InputError` if its parent folder does not exist (or ``path`` is a folder).
    """
    import pycolmap

    path = Path(path)
    parent = _check_path(path, overwrite)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.tmp-", suffix=".db", dir=parent)
    os.close(fd)  # an empty file is a valid, empty SQLite database
    tmp = Path(name)
    try:
        db = pycolmap.Database.open(str(tmp))
        try:
            with pycolmap.DatabaseTransaction(db):
                counts = _fill(db, result)
        finally:
            db.close()
        os.replace(tmp, path)
    except BaseException:
        _remove_temp(tmp)
        raise
    return counts

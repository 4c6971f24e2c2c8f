"""Tests for prago_cli.io.colmap_db: what the database holds, read back with pycolmap, and atomic writing."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from prago_cli.errors import InputError, OutputExistsError
from prago_cli.geometry.rigid import Rigid3, relative_pose
from prago_cli.io.colmap_db import rootsift_to_uint8, write_database
from prago_cli.io.colmap_model import model_to_reconstruction
from prago_cli.types import (
    BoxMatches,
    CameraSpec,
    ImageFeatures,
    ImageInfo,
    ModelResult,
    PairGeometry,
    RunResult,
)

W, H, F = 640, 480, 500.0


def rot_y(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])


def skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def project(cam: CameraSpec, pose: Rigid3, xyz: np.ndarray) -> np.ndarray:
    """PINHOLE projection in COLMAP pixels (pixel centres at +0.5, as prago keeps them)."""
    fx, fy, cx, cy = cam.params
    xc = pose.apply(xyz)
    return np.stack([fx * xc[:, 0] / xc[:, 2] + cx, fy * xc[:, 1] / xc[:, 2] + cy], axis=1)


def rootsift(rng: np.random.Generator, n: int) -> np.ndarray:
    d = np.sqrt(rng.random((n, 128)).astype(np.float32))
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


class Scene:
    """Posed cameras looking at random points; every point is observed in every posed image."""

    def __init__(self, num_posed: int = 3, num_points: int = 60, extra: list[int] | None = None, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.points = np.column_stack([rng.uniform(-2, 2, num_points), rng.uniform(-1.5, 1.5, num_points), rng.uniform(6, 9, num_points)])
        self.poses: dict[int, Rigid3] = {}
        for k in range(num_posed):
            R = rot_y(-8.0 * (k - 1))
            centre = np.array([1.5 * (k - 1), 0.1 * k, 0.0])
            self.poses[k] = Rigid3(R, -R @ centre)
        extra = extra or []  # keypoint counts of images that have no pose (left out of every model)
        n = num_posed + len(extra)
        sources = ["user", "exif", "default", "file", "default"]
        self.images = [ImageInfo(name=f"sub/img_{k:02d}.jpg", path=Path(f"/nowhere/img_{k:02d}.jpg"), width=W, height=H) for k in range(n)]
        self.cameras = [CameraSpec("PINHOLE", W, H, (F + 3 * k, F + 3 * k, W / 2 + k, H / 2 - k), sources[k % len(sources)]) for k in range(n)]
        # obs[k][p] = keypoint index of point p in image k (posed images: shuffled, plus distractors)
        self.obs: dict[int, np.ndarray] = {}
        self.features: list[ImageFeatures] = []
        for k in range(n):
            if k in self.poses:
                uv = project(self.cameras[k], self.poses[k], self.points)
                distract = rng.uniform([0, 0], [W, H], (7, 2))
                allkp = np.vstack([uv, distract])
                perm = rng.permutation(len(allkp))
                kp = allkp[perm]
                self.obs[k] = np.argsort(perm)[:num_points]
            else:
                kp = rng.uniform([0, 0], [W, H], (extra[k - num_posed], 2))
            m = len(kp)
            self.features.append(ImageFeatures(
                keypoints=kp.astype(np.float64), descriptors=rootsift(rng, m),
                scales=rng.uniform(1, 8, m).astype(np.float32), orientations=rng.uniform(-np.pi, np.pi, m).astype(np.float32),
                colors=rng.integers(0, 256, (m, 3), dtype=np.uint8),
            ))

    def pair(self, i: int, j: int, with_pose: bool = True, status: str = "ok") -> PairGeometry:
        inl = np.column_stack([self.obs[i], self.obs[j]]).astype(np.int64)
        rel = relative_pose(self.poses[i], self.poses[j])
        t = rel.t / np.linalg.norm(rel.t)
        pose = Rigid3(rel.R, t)
        return PairGeometry(
            i=i, j=j, num_matches=len(inl) + 5, box_matches=BoxMatches.empty(), status=status,
            cam2_from_cam1=pose if with_pose else None, E=skew(t) @ rel.R if with_pose else None,
            inlier_matches=inl, num_used=len(inl) + 5, num_inliers=len(inl),
        )

    def run_result(self, pairs: dict, model_ids: list[int]) -> RunResult:
        model = ModelResult(
            image_ids=sorted(model_ids), cam_from_world={k: self.poses[k] for k in model_ids},
            points_xyz=np.zeros((0, 3)), points_rgb=np.zeros((0, 3), np.uint8), points_error=np.zeros(0),
            tracks=[], edges=sorted(p for p, g in pairs.items() if g.cam2_from_cam1 is not None),
        )
        left = {im.name: "not connected" for k, im in enumerate(self.images) if k not in model_ids}
        return RunResult(images=self.images, cameras=self.cameras, features=self.features, pairs=pairs, models=[model],
                         left_out=left, stats={}, timings={}, config={})


@pytest.fixture
def scene_and_result():
    """Images 0, 1 posed (one model); image 2 posed but left out; image 3 has features only, image 4 none."""
    sc = Scene(num_posed=3, extra=[25, 0])
    pairs = {
        (0, 1): sc.pair(0, 1),
        (1, 2): sc.pair(1, 2, with_pose=False, status="few_inliers"),  # inliers but no pose: matches only
        (0, 2): PairGeometry(i=0, j=2, num_matches=30, box_matches=BoxMatches.empty(), status="ransac_failed"),
        (2, 3): PairGeometry(i=2, j=3, num_matches=0, box_matches=BoxMatches.empty(), status="few_matches"),
    }
    return sc, sc.run_result(pairs, model_ids=[0, 1])


def leftovers(folder: Path, keep: set[str]) -> list[str]:
    return sorted(p for p in os.listdir(folder) if p not in keep)


def test_cameras_images_keypoints_descriptors(tmp_path, scene_and_result):
    sc, result = scene_and_result
    path = tmp_path / "database.db"
    counts = write_database(path, result)
    assert counts["num_cameras"] == counts["num_images"] == 5
    assert counts["num_keypoints"] == sum(len(f) for f in sc.features)
    assert leftovers(tmp_path, {"database.db"}) == []

    with pycolmap.Database.open(str(path)) as db:
        assert db.num_cameras() == 5 and db.num_images() == 5
        assert db.num_keypoints() == counts["num_keypoints"]
        assert db.num_rigs() == 5 and db.num_frames() == 5
        images = {im.image_id: im for im in db.read_all_images()}
        assert sorted(images) == [1, 2, 3, 4, 5]
        for k, info in enumerate(sc.images):
            im = images[k + 1]
            assert im.name == info.name and im.camera_id == k + 1
            assert db.read_image_with_name(info.name).image_id == k + 1

            cam = db.read_camera(k + 1)
            spec = sc.cameras[k]
            assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (W, H)
            np.testing.assert_array_equal(np.array(cam.params), np.array(spec.params))
            assert cam.has_prior_focal_length == spec.known
            assert cam.has_prior_focal_length == (spec.source != "default")

            kp = db.read_keypoints(k + 1)
            f = sc.features[k]
            assert kp.dtype == np.float32 and kp.shape[0] == len(f)
            if len(f):
                assert kp.shape[1] == 4
                np.testing.assert_array_equal(kp[:, :2], f.keypoints.astype(np.float32))  # no pixel shift
                np.testing.assert_array_equal(kp[:, 2], f.scales)
                np.testing.assert_array_equal(kp[:, 3], f.orientations)

                desc = db.read_descriptors(k + 1)
                assert desc.type == pycolmap.FeatureExtractorType.SIFT
                assert desc.data.dtype == np.uint8 and desc.data.shape == (len(f), 128)
                np.testing.assert_array_equal(desc.data, rootsift_to_uint8(f.descriptors))
        # image 3 is in no model and no pair with inliers, but is in the database
        assert images[4].name == sc.images[3].name


def test_rootsift_to_uint8():
    d = np.zeros((2, 128), np.float32)
    d[0, :4] = 0.5  # unit norm
    d[1, 0] = 1.0
    q = rootsift_to_uint8(d)
    assert q.dtype == np.uint8
    assert list(q[0, :5]) == [255, 255, 255, 255, 0]  # 256 clips to 255
    assert q[1, 0] == 255 and q[1, 1:].sum() == 0
    assert rootsift_to_uint8(np.full((1, 128), 0.1, np.float32))[0, 0] == 51  # round(51.2)


def test_matches_and_two_view_geometry(tmp_path, scene_and_result):
    sc, result = scene_and_result
    path = tmp_path / "database.db"
    counts = write_database(path, result)
    assert counts["num_matched_pairs"] == 2  # (0,1) and (1,2); (0,2) has no inliers, (2,3) no matches
    assert counts["num_two_view_geometries"] == 1

    g01 = result.pairs[(0, 1)]
    with pycolmap.Database.open(str(path)) as db:
        assert db.num_matched_image_pairs() == 2
        assert db.num_verified_image_pairs() == 1
        m = db.read_matches(1, 2)
        assert m.dtype == np.uint32
        np.testing.assert_array_equal(m, g01.inlier_matches)
        np.testing.assert_array_equal(db.read_matches(2, 3), result.pairs[(1, 2)].inlier_matches)
        assert not db.exists_matches(1, 3) and not db.exists_matches(3, 4)
        assert not db.exists_two_view_geometry(2, 3) and not db.exists_two_view_geometry(1, 3)

        tvg = db.read_two_view_geometry(1, 2)
        assert int(tvg.config) == 2 == int(pycolmap.TwoViewGeometryConfiguration.CALIBRATED.value)
        np.testing.assert_array_equal(tvg.inlier_matches, g01.inlier_matches)
        np.testing.assert_allclose(tvg.E, g01.E, atol=1e-12)
        np.testing.assert_allclose(tvg.cam2_from_cam1.rotation.matrix(), g01.cam2_from_cam1.R, atol=1e-12)
        np.testing.assert_allclose(tvg.cam2_from_cam1.translation, g01.cam2_from_cam1.t, atol=1e-12)

        # the stored direction is camera i -> camera j: the ground-truth relative pose, and pycolmap
        # inverts it (and swaps the matches) when asked for the pair the other way round
        rel = relative_pose(sc.poses[0], sc.poses[1])
        np.testing.assert_allclose(tvg.cam2_from_cam1.rotation.matrix(), rel.R, atol=1e-12)
        back = db.read_two_view_geometry(2, 1)
        np.testing.assert_allclose(back.cam2_from_cam1.rotation.matrix(), rel.R.T, atol=1e-12)
        np.testing.assert_array_equal(db.read_matches(2, 1), g01.inlier_matches[:, ::-1])

    # the inlier matches satisfy x_j^T E x_i = 0 in normalised coordinates of the written cameras
    kp1 = sc.features[0].keypoints[g01.inlier_matches[:, 0]]
    kp2 = sc.features[1].keypoints[g01.inlier_matches[:, 1]]
    K1 = np.linalg.inv(sc.cameras[0].to_pycolmap().calibration_matrix())
    K2 = np.linalg.inv(sc.cameras[1].to_pycolmap().calibration_matrix())
    x1 = np.column_stack([kp1, np.ones(len(kp1))]) @ K1.T
    x2 = np.column_stack([kp2, np.ones(len(kp2))]) @ K2.T
    assert np.abs(np.einsum("ni,ij,nj->n", x2, g01.E, x1)).max() < 1e-9


def test_essential_from_pose_when_missing(tmp_path):
    sc = Scene(num_posed=2)
    g = sc.pair(0, 1)
    expected = g.E
    g.E = None
    write_database(tmp_path / "d.db", sc.run_result({(0, 1): g}, [0, 1]))
    with pycolmap.Database.open(str(tmp_path / "d.db")) as db:
        np.testing.assert_allclose(db.read_two_view_geometry(1, 2).E, expected, atol=1e-12)


def test_overwrite_semantics(tmp_path, scene_and_result):
    sc, result = scene_and_result
    path = tmp_path / "database.db"
    path.write_bytes(b"old")
    with pytest.raises(OutputExistsError):
        write_database(path, result)
    assert path.read_bytes() == b"old"
    assert leftovers(tmp_path, {"database.db"}) == []

    write_database(path, result, overwrite=True)
    with pycolmap.Database.open(str(path)) as db:
        assert db.num_images() == 5
    # overwriting a database replaces it rather than adding to it
    small = Scene(num_posed=2).run_result({}, [0, 1])
    counts = write_database(path, small, overwrite=True)
    assert counts["num_images"] == 2 and counts["num_matched_pairs"] == 0
    with pycolmap.Database.open(str(path)) as db:
        assert db.num_images() == 2 and db.num_cameras() == 2 and db.num_matched_image_pairs() == 0
    assert leftovers(tmp_path, {"database.db"}) == []


def test_bad_paths(tmp_path, scene_and_result):
    _, result = scene_and_result
    with pytest.raises(InputError):
        write_database(tmp_path / "missing" / "database.db", result)
    (tmp_path / "adir").mkdir()
    with pytest.raises(InputError):
        write_database(tmp_path / "adir", result, overwrite=True)
    assert leftovers(tmp_path, {"adir"}) == []


def test_failure_leaves_no_temp_and_keeps_old(tmp_path, scene_and_result):
    sc, result = scene_and_result
    path = tmp_path / "database.db"
    write_database(path, result)
    before = path.read_bytes()
    bad = sc.pair(0, 1)
    bad.j = 9  # provoke a failure half-way: a pair that refers to a missing image
    result.pairs[(0, 9)] = bad
    with pytest.raises(ValueError):
        write_database(path, result, overwrite=True)
    assert path.read_bytes() == before
    assert leftovers(tmp_path, {"database.db"}) == []

    fresh = tmp_path / "fresh.db"
    with pytest.raises(ValueError):
        write_database(fresh, result)
    assert not fresh.exists()
    assert leftovers(tmp_path, {"database.db"}) == []


def test_triangulate_points_end_to_end(tmp_path):
    """Poses-only model + database -> pycolmap.triangulate_points recovers the synthetic points."""
    pycolmap.logging.minloglevel = 2
    sc = Scene(num_posed=3, num_points=60, extra=[10])
    pairs = {(i, j): sc.pair(i, j) for i in range(3) for j in range(i + 1, 3)}
    result = sc.run_result(pairs, model_ids=[0, 1, 2])
    rec = model_to_reconstruction(result.models[0], result.images, result.cameras, result.features)
    assert rec.num_points3D() == 0 and rec.num_reg_images() == 3

    db_path = tmp_path / "database.db"
    write_database(db_path, result)
    model_dir = tmp_path / "model"
    model_dir.mkdir()
    rec.write(str(model_dir))
    images_dir = tmp_path / "images"
    images_dir.mkdir()
    out_dir = tmp_path / "triangulated"
    out_dir.mkdir()

    tri = pycolmap.triangulate_points(pycolmap.Reconstruction(str(model_dir)), str(db_path), str(images_dir), str(out_dir))
    assert tri.num_points3D() > 0.9 * len(sc.points)
    # exact observations and poses: each point lands on a ground-truth point, reprojection error ~0
    for p in tri.points3D.values():
        assert np.linalg.norm(sc.points - np.array(p.xyz), axis=1).min() < 1e-5
        assert p.error < 1e-3
        assert p.track.length() == 3
    # and the points refer to the keypoints of the written images (ids index + 1)
    p = next(iter(tri.points3D.values()))
    for e in p.track.elements:
        k = e.image_id - 1
        xyz = np.array(p.xyz)
        np.testing.assert_allclose(project(sc.cameras[k], sc.poses[k], xyz[None])[0], sc.features[k].keypoints[e.point2D_idx], atol=1e-4)

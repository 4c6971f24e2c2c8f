"""COLMAP models from prago's results: ids, poses, tracks, per-point errors, atomic writing."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from model_fixtures import exact_model
from prago_cli.errors import OutputExistsError
from prago_cli.geometry.rigid import Rigid3
from prago_cli.io.colmap_model import model_to_reconstruction, reconstruction_to_model, write_models


def test_reconstruction_holds_the_model_and_reads_back():
    scene, images, features, model = exact_model()
    rec = model_to_reconstruction(model, images, scene.cameras, features)
    assert rec.num_reg_images() == len(images) and rec.num_points3D() == len(model.tracks)
    for k in model.image_ids:
        img = rec.image(k + 1)
        assert img.name == images[k].name and img.camera_id == k + 1 and img.num_points2D() == len(features[k])
        np.testing.assert_allclose(img.cam_from_world().matrix(), model.cam_from_world[k].matrix()[:3], atol=1e-12)
    back = reconstruction_to_model(rec, model)
    assert back.image_ids == model.image_ids
    assert sorted(map(lambda t: tuple(map(tuple, t)), back.tracks)) == sorted(map(lambda t: tuple(map(tuple, t)), model.tracks))
    for k in model.image_ids:
        np.testing.assert_allclose(back.cam_from_world[k].R, model.cam_from_world[k].R, atol=1e-12)


def test_every_point_carries_its_mean_reprojection_error():
    scene, images, features, model = exact_model(noise_px=0.5)
    rec = model_to_reconstruction(model, images, scene.cameras, features)
    errors = {}
    for pid, p in rec.points3D.items():
        obs = []
        for e in p.track.elements:
            img = rec.image(e.image_id)
            uv = rec.camera(img.camera_id).img_from_cam(img.cam_from_world() * p.xyz)
            obs.append(np.linalg.norm(np.asarray(uv) - np.asarray(img.points2D[e.point2D_idx].xy)))
        errors[pid] = float(np.mean(obs))
    got = {pid: p.error for pid, p in rec.points3D.items()}
    assert min(got.values()) >= 0.0  # none left at COLMAP's "no error" -1
    np.testing.assert_allclose([got[k] for k in sorted(got)], [errors[k] for k in sorted(errors)], rtol=1e-9)
    assert 0.2 < np.mean(list(got.values())) < 1.0  # the 0.5 px noise, seen through the true points


@pytest.mark.parametrize("fmt, files", [("bin", ("cameras.bin", "images.bin", "points3D.bin")), ("txt", ("cameras.txt", "images.txt", "points3D.txt"))])
def test_write_models_is_complete_and_refuses_to_overwrite(tmp_path, fmt, files):
    scene, images, features, model = exact_model()
    rec = model_to_reconstruction(model, images, scene.cameras, features)
    out = tmp_path / "sparse"
    paths = write_models(out, [rec], {"format": "prago-run/1"}, output_format=fmt)
    assert paths == [out / "0"] and all((out / "0" / f).is_file() for f in files)
    assert json.loads((out / "prago_run.json").read_text()) == {"format": "prago-run/1"}
    read = pycolmap.Reconstruction(str(out / "0"))
    assert read.num_points3D() == rec.num_points3D()
    np.testing.assert_allclose(sorted(p.error for p in read.points3D.values()), sorted(p.error for p in rec.points3D.values()), atol=1e-9)
    with pytest.raises(OutputExistsError):
        write_models(out, [rec], {"second": True}, output_format=fmt)
    assert json.loads((out / "prago_run.json").read_text()) == {"format": "prago-run/1"}
    write_models(out, [rec, rec], {"second": True}, output_format=fmt, overwrite=True)
    assert (out / "1").is_dir() and json.loads((out / "prago_run.json").read_text()) == {"second": True}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sparse"]  # no temporary folder left


def test_write_models_leaves_nothing_when_writing_fails(tmp_path):
    scene, images, features, model = exact_model()
    rec = model_to_reconstruction(model, images, scene.cameras, features)
    out = tmp_path / "sparse"
    with pytest.raises(TypeError):
        write_models(out, [rec], {"not json": object()})
    assert list(tmp_path.iterdir()) == []


def test_a_moved_pose_shows_in_the_errors():
    scene, images, features, model = exact_model()
    good = model_to_reconstruction(model, images, scene.cameras, features)
    moved = dict(model.cam_from_world)
    moved[2] = Rigid3(moved[2].R, moved[2].t + np.array([0.05, 0.0, 0.0]))
    model.cam_from_world.update(moved)
    bad = model_to_reconstruction(model, images, scene.cameras, features)
    assert np.mean([p.error for p in good.points3D.values()]) < 1e-6
    assert np.mean([p.error for p in bad.points3D.values()]) > 1.0

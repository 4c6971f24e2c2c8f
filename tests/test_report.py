"""``prago_run.json``'s account of a run: per-model numbers and each image's fate."""

from __future__ import annotations

import json

import numpy as np

from model_fixtures import exact_model
from prago_cli.report import image_status, run_summary
from prago_cli.types import RunResult


def _result():
    scene, images, features, model = exact_model(n_cams=5)
    model.points_error = np.linspace(0.2, 0.8, len(model.tracks))
    registered = [0, 1, 2, 3]
    model.image_ids = registered
    model.cam_from_world = {k: model.cam_from_world[k] for k in registered}
    return RunResult(images=images, cameras=scene.cameras, features=features, pairs={}, models=[model],
                     left_out={images[4].name: "no boxes"}, stats={"num_images": 5}, timings={"total": 1.23456}, config={"seed": 0},
                     warnings=["w"])


def test_image_status_names_the_model_or_the_reason():
    result = _result()
    status = image_status(result)
    assert status["im00.png"] == {"model": 0, "camera": "PINHOLE", "intrinsics": "user"}
    assert status["im04.png"] == {"model": None, "reason": "no boxes"}


def test_a_camera_placed_again_is_marked_and_has_no_confidence():
    result = _result()
    model = result.models[0]
    model.confidence = {0: 0.9, 1: 0.8, 3: 0.7}  # image 2 was placed again: its confidence went with its old pose
    model.stats["reregistered"] = [{"image": "im02.png", "inliers_before": 3, "inliers_after": 90, "correspondences": 120}]
    status = image_status(result)
    assert status["im02.png"] == {"model": 0, "camera": "PINHOLE", "intrinsics": "user", "reregistered": True}
    assert status["im01.png"]["confidence"] == 0.8 and "reregistered" not in status["im01.png"]


def test_run_summary_is_json_ready_and_consistent(tmp_path):
    result = _result()
    out = run_summary(result, [tmp_path / "0"], argv=["prago", "run"])
    json.dumps(out)
    assert out["format"] == "prago-run/1" and out["command"] == ["prago", "run"]
    assert out["num_images"] == 5 and out["num_registered"] == 4 and out["num_models"] == 1
    m = out["models"][0]
    assert m["path"] == str(tmp_path / "0") and m["images"] == ["im00.png", "im01.png", "im02.png", "im03.png"]
    assert m["num_points3D"] == len(result.models[0].tracks)
    assert abs(m["mean_reprojection_error_px"] - 0.5) < 1e-12
    assert abs(m["mean_track_length"] - np.mean([len(t) for t in result.models[0].tracks])) < 1e-12
    assert out["timings_s"] == {"total": 1.2346} and out["warnings"] == ["w"] and out["config"] == {"seed": 0}
    assert set(out["versions"]) >= {"prago", "numpy", "pycolmap", "torch"}

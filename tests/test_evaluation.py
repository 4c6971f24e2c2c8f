"""Tests of prago_cli.evaluation on synthetic poses with exact ground truth."""

from __future__ import annotations

import json
from itertools import combinations
from pathlib import Path

import numpy as np
import pytest

from prago_cli.errors import InputError
from prago_cli.evaluation import (
    EvalConfig,
    evaluate,
    evaluate_model_dir,
    find_models,
    format_threshold,
    load_poses,
    pose_auc,
    summarize,
    umeyama_sim3,
)
from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import random_rotation, so3_exp

REQUIRED_KEYS = {
    "n_images", "n_registered", "rot_mean_deg", "rot_median_deg", "pos_mean_m", "pos_median_m",
    "per_image", "rra", "rta", "auc_max", "gt_extent_m", "sim3", "definitions", "n_pred_not_in_gt",
}


def pose_from_centre(R: np.ndarray, c: np.ndarray) -> Rigid3:
    return Rigid3(np.asarray(R, float), -np.asarray(R, float) @ np.asarray(c, float))


def make_gt(n: int = 8, seed: int = 0, centres: np.ndarray | None = None) -> dict[str, Rigid3]:
    rng = np.random.default_rng(seed)
    Rs = random_rotation(rng, n)
    cs = rng.normal(scale=2.0, size=(n, 3)) if centres is None else np.asarray(centres, float)
    return {f"img_{k:02d}.jpg": pose_from_centre(Rs[k], cs[k]) for k in range(n)}


def similarity_of(gt: dict[str, Rigid3], Q: np.ndarray, s: float, u: np.ndarray) -> dict[str, Rigid3]:
    """The same cameras in a world ``x_pred = s Q x_gt + u`` (cam_from_predworld = R_gt Q^T, scaled)."""
    out = {}
    for name, p in gt.items():
        R = p.R @ Q.T
        out[name] = pose_from_centre(R, s * Q @ p.centre() + u)
    return out


def errs(res: dict, key: str) -> np.ndarray:
    return np.array([v[key] for v in res["per_image"].values()])


def test_identity_gives_zero_errors():
    gt = make_gt()
    res = evaluate(gt, gt)
    assert REQUIRED_KEYS <= res.keys()
    assert res["n_images"] == res["n_registered"] == 8
    assert res["rot_mean_deg"] < 1e-6 and res["pos_mean_m"] < 1e-9
    assert res["rot_median_deg"] < 1e-6 and res["pos_median_m"] < 1e-9
    assert all(v == 1.0 for v in res["rra"].values()) and all(v == 1.0 for v in res["rta"].values())
    assert all(v > 0.999 for v in res["auc_max"].values())
    assert res["sim3"]["method"] == "umeyama" and abs(res["sim3"]["scale"] - 1) < 1e-9
    assert set(res["rra"]) == {"5", "10", "15", "30"} and set(res["auc_max"]) == {"5", "10", "20"}
    json.dumps(res, allow_nan=False)


def test_similarity_transform_aligns_to_zero():
    gt = make_gt(10, seed=1)
    rng = np.random.default_rng(5)
    Q = random_rotation(rng)
    pred = similarity_of(gt, Q, 3.7, np.array([4.0, -2.0, 11.0]))
    res = evaluate(gt, pred)
    assert res["rot_mean_deg"] < 1e-5
    assert res["pos_mean_m"] < 1e-8
    assert res["sim3"]["scale"] == pytest.approx(1 / 3.7, rel=1e-9)
    np.testing.assert_allclose(res["sim3"]["R"], Q.T, atol=1e-9)  # gtworld_from_predworld
    np.testing.assert_allclose(res["rot_alignment_R"], Q.T, atol=1e-6)
    assert res["rel_rot_mean_deg"] < 1e-5 and res["rel_trans_mean_deg"] < 1e-5


def test_single_rotation_outlier_is_not_smeared():
    gt = make_gt(8, seed=2)
    Q = random_rotation(np.random.default_rng(9))
    pred = similarity_of(gt, Q, 0.5, np.array([1.0, 2.0, 3.0]))
    bad = "img_03.jpg"
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    E = so3_exp(np.radians(10.0) * axis)
    pred[bad] = pose_from_centre(E @ pred[bad].R, pred[bad].centre())
    res = evaluate(gt, pred)
    rot = res["per_image"]
    assert rot[bad]["rot_err_deg"] == pytest.approx(10.0, abs=0.5)
    others = [v["rot_err_deg"] for k, v in rot.items() if k != bad]
    assert max(others) < 0.5
    assert res["rot_median_deg"] < 0.5
    assert res["pos_mean_m"] < 1e-8  # centres untouched


def test_mirrored_reconstruction_does_not_align():
    gt = make_gt(8, seed=3)
    M = np.diag([-1.0, 1.0, 1.0])
    # Mirror the world and the camera frames (M R M is a proper rotation): a valid but mirrored scene.
    pred = {k: pose_from_centre(M @ p.R @ M, M @ p.centre()) for k, p in gt.items()}
    res = evaluate(gt, pred)
    assert res["sim3"]["method"] == "umeyama"
    assert res["sim3"]["scale"] > 0
    assert np.linalg.det(np.array(res["sim3"]["R"])) == pytest.approx(1.0)
    assert res["pos_mean_m"] > 0.05 * res["gt_extent_m"]


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(20, 3))
    Q = random_rotation(rng)
    dst = 3.7 * src @ Q.T + np.array([1.0, -2.0, 0.5])
    s, R, t = umeyama_sim3(src, dst)
    assert s == pytest.approx(3.7)
    np.testing.assert_allclose(R, Q, atol=1e-10)
    np.testing.assert_allclose(t, [1.0, -2.0, 0.5], atol=1e-10)
    with pytest.raises(ValueError):
        umeyama_sim3(np.ones((4, 3)), dst[:4])


def test_unregistered_images_count_as_failures():
    gt = make_gt(10, seed=6)
    names = sorted(gt)
    dropped = names[2], names[5], names[9]
    pred = {k: v for k, v in gt.items() if k not in dropped}
    pred["extra.jpg"] = Rigid3.identity()
    res = evaluate(gt, pred, names)
    cs = np.array([gt[k].centre() for k in names])
    extent = max(np.linalg.norm(a - b) for a, b in combinations(cs, 2))
    assert res["gt_extent_m"] == pytest.approx(extent)
    assert res["n_images"] == 10 and res["n_registered"] == 7 and res["n_pred_not_in_gt"] == 1
    for k in dropped:
        assert res["per_image"][k] == {"registered": False, "rot_err_deg": 180.0, "pos_err_m": pytest.approx(extent)}
    assert res["rot_mean_deg"] == pytest.approx(3 * 180.0 / 10, abs=1e-5)
    assert res["pos_mean_m"] == pytest.approx(3 * extent / 10)
    assert res["rot_median_deg"] < 1e-5
    # 21 of the 45 pairs involve no dropped image
    assert res["n_pairs"] == 45
    assert res["rra"]["30"] == pytest.approx(21 / 45) and res["rta"]["5"] == pytest.approx(21 / 45)
    # the default image list is every GT image
    assert evaluate(gt, pred)["n_images"] == 10


def test_unknown_image_name_and_empty_list_are_input_errors():
    gt = make_gt(3)
    with pytest.raises(InputError):
        evaluate(gt, gt, ["nope.jpg"])
    with pytest.raises(InputError):
        evaluate(gt, gt, [])


def test_two_registered_images_use_rotation_fallback():
    gt = make_gt(6, seed=7)
    Q = random_rotation(np.random.default_rng(8))
    full = similarity_of(gt, Q, 3.7, np.array([0.0, 5.0, -1.0]))
    names = sorted(gt)
    pred = {k: full[k] for k in names[:2]}
    res = evaluate(gt, pred, names)
    assert res["sim3"]["method"] == "rotation_fallback"
    np.testing.assert_allclose(res["sim3"]["R"], Q.T, atol=1e-6)
    assert res["sim3"]["scale"] == pytest.approx(1 / 3.7, rel=1e-6)
    for k in names[:2]:
        assert res["per_image"][k]["pos_err_m"] < 1e-6  # wrong rotation direction would not fit
        assert res["per_image"][k]["rot_err_deg"] < 1e-5
    assert res["n_registered"] == 2


def test_collinear_centres_use_rotation_fallback():
    line = np.outer(np.arange(5.0), [1.0, 2.0, -0.5]) + np.array([0.3, 0.0, 1.0])
    gt = make_gt(5, seed=10, centres=line)
    Q = random_rotation(np.random.default_rng(11))
    pred = similarity_of(gt, Q, 0.2, np.array([1.0, 1.0, 1.0]))
    res = evaluate(gt, pred)
    assert res["sim3"]["method"] == "rotation_fallback"
    assert res["pos_mean_m"] < 1e-8 and res["rot_mean_deg"] < 1e-5


def test_one_registered_image_has_zero_position_error():
    gt = make_gt(4, seed=12)
    name = sorted(gt)[1]
    pred = {name: pose_from_centre(gt[name].R, gt[name].centre() + 7.0)}
    res = evaluate(gt, pred)
    assert res["per_image"][name]["pos_err_m"] == pytest.approx(0.0, abs=1e-12)
    assert res["per_image"][name]["rot_err_deg"] == pytest.approx(0.0, abs=1e-6)
    assert res["sim3"]["scale"] == 1.0
    res0 = evaluate(gt, {})
    assert res0["n_registered"] == 0 and res0["rot_mean_deg"] == 180.0 and res0["sim3"]["method"] == "none"
    assert res0["auc_max"]["20"] == 0.0


def test_pose_auc_hand_computed():
    # recall points (0,0) (1,.25) (2,.5) (3,.75), then flat: the 30-degree error is above every threshold
    auc = pose_auc([3.0, 1.0, 30.0, 2.0], [5, 10, 20, 40])
    assert auc["5"] == pytest.approx(2.625 / 5)
    assert auc["10"] == pytest.approx(6.375 / 10)
    assert auc["20"] == pytest.approx(13.875 / 20)
    # up to 40 the last point (30, 1) is reached: the trapezoid (3, .75)-(30, 1), then flat to 40
    assert auc["40"] == pytest.approx((0.125 + 0.375 + 0.625 + 27 * 0.875 + 10.0) / 40)
    assert pose_auc([0.0, 0.0], [5])["5"] == pytest.approx(1.0)
    assert pose_auc([], [5]) == {"5": None}
    with pytest.raises(ValueError):
        pose_auc([1.0], [0.0])


def planar_scene() -> dict[str, Rigid3]:
    """Camera 3 at the origin with R = I, the others in its z = 0 plane."""
    cs = np.array([[2.0, 0.0, 0.0], [0.0, 3.0, 0.0], [-1.0, -1.0, 0.0], [0.0, 0.0, 0.0]])
    rng = np.random.default_rng(13)
    Rs = list(random_rotation(rng, 3)) + [np.eye(3)]
    return {f"c{k}": pose_from_centre(Rs[k], cs[k]) for k in range(4)}


def test_rra_rta_on_constructed_case():
    gt = planar_scene()
    pred = dict(gt)
    E = so3_exp(np.radians(10.0) * np.array([0.0, 0.0, 1.0]))  # about camera 3's z axis
    pred["c3"] = pose_from_centre(E @ gt["c3"].R, gt["c3"].centre())
    cfg = EvalConfig(rra_thresholds_deg=(5.0, 15.0), rta_thresholds_deg=(5.0, 15.0), auc_thresholds_deg=(20.0,))
    res = evaluate(gt, pred, ["c0", "c1", "c2", "c3"], cfg)
    # pairs (0,3), (1,3), (2,3): relative rotation off by 10; t_i3 = R_3 (c_i - c_3) lies in the
    # plane z = 0, orthogonal to the perturbation axis, so its direction turns by exactly 10 degrees.
    assert res["n_pairs"] == 6
    assert res["rra"] == {"5": pytest.approx(0.5), "15": pytest.approx(1.0)}
    assert res["rta"] == {"5": pytest.approx(0.5), "15": pytest.approx(1.0)}
    assert res["rel_rot_median_deg"] == pytest.approx(5.0, abs=1e-6)  # median of 0,0,0,10,10,10
    # AUC@20 of the sorted errors [0, 0, 0, 10, 10, 10]: points (0,0) (0,1/6) (0,2/6) (0,3/6) (10,4/6)
    # (10,5/6) (10,1) (20,1); only (0,3/6)-(10,4/6) and (10,1)-(20,1) have width.
    assert res["auc_max"]["20"] == pytest.approx((10 * (3 / 6 + 4 / 6) / 2 + 10 * 1.0) / 20)
    # one unregistered camera: the three pairs with it fail
    res2 = evaluate(gt, {k: v for k, v in gt.items() if k != "c1"}, ["c0", "c1", "c2", "c3"], cfg)
    assert res2["rra"]["15"] == pytest.approx(0.5) and res2["rta"]["15"] == pytest.approx(0.5)


def test_translation_folding_and_degenerate_translation():
    gt = {"a": pose_from_centre(np.eye(3), [0.0, 0.0, 0.0]), "b": pose_from_centre(np.eye(3), [1.0, 0.0, 0.0])}
    flipped = {"a": gt["a"], "b": pose_from_centre(np.eye(3), [-1.0, 0.0, 0.0])}
    unfolded = evaluate(gt, flipped)
    assert unfolded["rel_trans_mean_deg"] == pytest.approx(180.0) and unfolded["rta"]["30"] == 0.0
    assert unfolded["rel_rot_mean_deg"] == pytest.approx(0.0, abs=1e-6)
    folded = evaluate(gt, flipped, cfg=EvalConfig(fold_translation=True))
    assert folded["rel_trans_mean_deg"] == pytest.approx(0.0, abs=1e-6) and folded["rta"]["5"] == 1.0
    same_centre = {"a": gt["a"], "b": pose_from_centre(np.eye(3), [0.0, 0.0, 0.0])}
    for fold in (False, True):
        degenerate = evaluate(gt, same_centre, cfg=EvalConfig(fold_translation=fold))
        assert degenerate["rel_trans_mean_deg"] == 180.0


def test_summarize_hand_made():
    results = [
        {"rot_mean_deg": 1.0, "pos_mean_m": 0.01, "n_images": 5, "n_registered": 5},
        {"rot_mean_deg": 4.0, "pos_mean_m": 0.2, "n_images": 5, "n_registered": 4},
        {"rot_mean_deg": 20.0, "pos_mean_m": 0.6, "n_images": 6, "n_registered": 6},
        {"rot_mean_deg": 50.0, "pos_mean_m": 1.0, "n_images": 3, "n_registered": 3},
    ]
    s = summarize(results)
    assert s["n_graphs"] == 4
    assert s["rot_median_graph_mean_deg"] == pytest.approx(12.0)
    assert s["rot_mean_graph_mean_deg"] == pytest.approx(18.75)
    assert s["pos_median_graph_mean_m"] == pytest.approx(0.4)
    assert s["rot_pct_below"] == {"3": 25.0, "5": 50.0, "10": 50.0, "30": 75.0, "45": 75.0}
    assert s["pos_pct_below"] == {"0.05": 25.0, "0.1": 25.0, "0.25": 50.0, "0.5": 50.0, "0.75": 75.0}
    assert s["registration_rate"] == pytest.approx(0.75)
    assert "rot_pct_below" in s["definitions"]
    assert summarize([])["n_graphs"] == 0


def test_format_threshold():
    assert [format_threshold(x) for x in (3, 5.0, 0.05, 0.1, 2.5, 0.75)] == ["3", "5", "0.05", "0.1", "2.5", "0.75"]


def test_definitions_cover_metrics():
    res = evaluate(make_gt(3), make_gt(3))
    for key in ("rot_mean_deg", "pos_mean_m", "rra", "rta", "auc_max", "gt_extent_m", "sim3"):
        assert isinstance(res["definitions"][key], str) and res["definitions"][key]


# ----------------------------------------------------------------------------- pycolmap round trip


def write_model(folder: Path, poses: dict[str, Rigid3], binary: bool, ids: dict[str, int]) -> None:
    import pycolmap

    from prago_cli.io.conventions import rigid_to_pycolmap

    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 500.0, 640, 480))
    for name, pose in poses.items():
        image = pycolmap.Image(name=name, camera_id=1, image_id=ids[name])
        rec.add_image_with_trivial_frame(image, rigid_to_pycolmap(pose))
    folder.mkdir(parents=True, exist_ok=True)
    (rec.write_binary if binary else rec.write_text)(str(folder))


def test_model_dir_round_trip(tmp_path: Path):
    gt = make_gt(7, seed=14)
    names = sorted(gt)
    ids = {name: k + 1 for k, name in enumerate(names)}
    write_model(tmp_path / "gt", gt, binary=False, ids=ids)
    loaded = load_poses(tmp_path / "gt")
    assert sorted(loaded) == names
    for k in names:
        np.testing.assert_allclose(loaded[k].R, gt[k].R, atol=1e-12)
        np.testing.assert_allclose(loaded[k].t, gt[k].t, atol=1e-12)

    Q0, Q1 = random_rotation(np.random.default_rng(15), 2)
    part0 = similarity_of({k: gt[k] for k in names[2:]}, Q0, 3.7, np.array([1.0, 0.0, 0.0]))  # 5 images
    part1 = similarity_of({k: gt[k] for k in names[:2]}, Q1, 0.3, np.array([0.0, 9.0, 0.0]))  # 2 images
    write_model(tmp_path / "pred" / "0", part1, binary=True, ids=ids)
    write_model(tmp_path / "pred" / "1", part0, binary=False, ids=ids)
    (tmp_path / "pred" / "notes").mkdir()
    assert find_models(tmp_path / "pred") == [tmp_path / "pred" / "0", tmp_path / "pred" / "1"]
    assert find_models(tmp_path / "pred" / "1") == [tmp_path / "pred" / "1"]

    res = evaluate_model_dir(tmp_path / "gt", tmp_path / "pred")
    assert res["n_models"] == 2 and len(res["models"]) == 2
    assert [m["n_registered"] for m in res["models"]] == [2, 5]
    assert res["best_model"] == 1 and res["path"] == str(tmp_path / "pred" / "1")
    assert res["n_images"] == 7 and res["n_registered"] == 5 and res["n_registered_any_model"] == 7
    for k in names[:2]:  # registered in the other sub-model: unregistered here
        assert res["per_image"][k]["registered"] is False and res["per_image"][k]["rot_err_deg"] == 180.0
    for k in names[2:]:
        assert res["per_image"][k]["rot_err_deg"] < 1e-5 and res["per_image"][k]["pos_err_m"] < 1e-8
    assert res["models"][0]["rot_median_deg"] == 180.0
    assert "definitions" in res and "definitions" not in res["models"][0]
    json.dumps(res, allow_nan=False)


def test_find_models_numeric_order(tmp_path: Path):
    gt = make_gt(3)
    ids = {name: k + 1 for k, name in enumerate(sorted(gt))}
    for sub in ("10", "2"):
        write_model(tmp_path / sub, gt, binary=True, ids=ids)
    assert [p.name for p in find_models(tmp_path)] == ["2", "10"]


def test_bad_model_folders_raise_input_error(tmp_path: Path):
    with pytest.raises(InputError) as err:
        load_poses(tmp_path / "missing")
    assert err.value.path == str(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError):
        load_poses(tmp_path / "empty")
    with pytest.raises(InputError):
        find_models(tmp_path / "empty")
    with pytest.raises(InputError):
        find_models(tmp_path / "missing")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "cameras.txt").write_text("1 garbage\n")
    (bad / "images.txt").write_text("")
    (bad / "points3D.txt").write_text("")
    with pytest.raises(InputError) as err:
        load_poses(bad)
    assert err.value.path == str(bad)


def test_images_without_ground_truth_are_an_error_naming_the_ground_truth_model(tmp_path: Path):
    gt = make_gt(4, seed=21)
    names = sorted(gt)
    ids = {name: k + 1 for k, name in enumerate(names)}
    write_model(tmp_path / "gt", gt, binary=False, ids=ids)
    write_model(tmp_path / "pred", gt, binary=True, ids=ids)
    long_name = "x" * 5000 + ".png"
    evaluated = names + ["extra.png", long_name] + [f"more{k}.png" for k in range(6)]
    with pytest.raises(InputError) as err:
        evaluate_model_dir(tmp_path / "gt", tmp_path / "pred", evaluated)
    text = str(err.value)
    assert err.value.path == str(tmp_path / "gt") and text.startswith(str(tmp_path / "gt") + ": ")
    assert "8 of the 12 evaluated images have no ground-truth pose in this ground-truth model" in text
    assert "'extra.png'" in text and "(5,004 characters)" in text and "and 3 more" in text
    assert "\n" not in text and len(text) < 400
    # an empty list of images names the run
    with pytest.raises(InputError) as err:
        evaluate_model_dir(tmp_path / "gt", tmp_path / "pred", [])
    assert err.value.path == str(tmp_path / "pred") and "empty" in str(err.value)
    # evaluate() alone knows no file, but its message is as short
    with pytest.raises(InputError) as err:
        evaluate(gt, gt, evaluated)
    assert "no ground-truth pose" in str(err.value) and len(str(err.value)) < 400


def test_an_unreadable_model_is_one_short_line(tmp_path: Path):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "cameras.txt").write_text("1 PINHOLE 640 480 " + "9" * 2000 + " 1 2 3\n")
    (bad / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n")
    (bad / "points3D.txt").write_text("")
    with pytest.raises(InputError) as err:
        load_poses(bad)
    text = str(err.value)
    assert err.value.path == str(bad) and "cannot read COLMAP model" in text
    assert "\n" not in text and len(text) < 400

"""``prago graphs`` on the shipped example (8 TUM images with ground truth and boxes): deterministic, cached,
readable as PoserNet graphs, and holding the run's own poses."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from prago_cli.cli.app import main
from prago_cli.lab.posernet_json import read_posernet_json
from prago_cli.lab.real_graphs import covisibility, load_scene, raw_from_json, sample_subsets
from prago_cli.stages.confidence import confidence_inputs

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "tum_fr3_office"


def _graphs(tmp_path, out, *extra):
    res = CliRunner().invoke(main, ["graphs", str(EXAMPLE), "--num-graphs", "3", "--size", "6", "-o", str(out),
                                    "--cache", str(tmp_path / "cache"), "-q", *extra])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("graphs")
    report = _graphs(tmp, tmp / "a.json", "--workers", "1")
    return tmp, report


def test_same_file_twice_and_with_workers(built):
    tmp, report = built
    assert report["graphs"] == {"train": 3}
    _graphs(tmp, tmp / "b.json", "--workers", "2")  # from the cache, in two processes
    assert (tmp / "a.json").read_bytes() == (tmp / "b.json").read_bytes()
    _graphs(tmp, tmp / "c.json", "--workers", "1", "--seed", "1")
    assert (tmp / "a.json").read_bytes() != (tmp / "c.json").read_bytes()


def test_graphs_hold_the_edges_and_the_run(built):
    tmp, _ = built
    graphs = read_posernet_json(tmp / "a.json")["train"]
    scene = load_scene(EXAMPLE)
    for g in graphs:
        assert g.num_cameras == 6 and g.meta["scene"] == "tum_fr3_office"
        names = g.meta["images"]
        assert sorted(names) == names and set(names) <= {im.name for im in scene.images}
        assert g.edges, "the example's pairs have matched boxes"
        for e in g.edges:
            assert e.num_matched_boxes > 0 and e.support["num_matched_boxes"] == e.num_matched_boxes
            if e.status["feature_5pt"] == "ok" and e.support["num_inliers"] >= 30:  # strong pairs: close to the truth here
                R = e.estimates["feature_5pt"].R @ e.ground_truth.R.T
                assert np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))) < 10.0
        run = g.meta["run"]
        assert len(run["rot_err_deg"]) == 6
        for m in run["models"]:
            assert len(m["node_x"]) == len(m["images"]) and all(run["model"][i] is not None for i in m["images"])
            # the recorded raw arguments give the recorded inputs again (what train-confidence recomputes), within
            # the file's rounding (6 significant digits of rotation vectors, inputs kept to 5 decimals)
            ci = confidence_inputs(**raw_from_json(m["raw"]))
            np.testing.assert_allclose(ci.node_x, np.asarray(m["node_x"]), atol=5e-4)
            np.testing.assert_allclose(ci.edge_x, np.asarray(m["edge_x"]).reshape(-1, ci.edge_x.shape[1]), atol=5e-4)
            assert ci.edge_index.tolist() == m["edge_index"]
        registered = [e for e in run["rot_err_deg"] if e is not None]
        assert registered and np.median(registered) < 5.0


@pytest.mark.parametrize("overrides", [(), ("view_graph.strong_min_inliers=200",)], ids=["default", "affine-pass"])
def test_the_run_matches_prago_run_on_the_whole_example(tmp_path, overrides):
    """All 8 images as one subset: the same view graph and rotations as ``prago run`` (its defaults, the affine
    pass included, classical averaging), whose pair seeds then use the same indices. With the defaults the
    example needs no affine pass; with fewer strong pairs its parts are apart and the pass re-matches 12 pairs
    (8 of them kept), which the lab takes from its scene-wide cache."""
    from prago_cli.api import run as api_run
    from prago_cli.lab.real_graphs import EvidenceCache, GraphsConfig, run_subset

    cfg = GraphsConfig(sizes=(8,), overrides=GraphsConfig().overrides + overrides)
    # the scene-wide cache holds full two-view runs: prago run's below two_view.probe_min_images (16) images
    assert cfg.run_config().two_view.probe_confidence == 0.0 and cfg.run_config().two_view.probe_min_images > 8
    assert cfg.run_config().features.method == "auto"
    scene = load_scene(EXAMPLE)
    cache = EvidenceCache(scene, cfg.run_config(), tmp_path)
    subset = tuple(range(8))
    cache.ensure([(a, b) for a in subset for b in subset if a < b], subsets=[subset])
    ev, affine = cache.evidence_and_affine(subset)
    mine = run_subset(ev, scene.cam_from_world, cfg.run_config())
    rc = cfg.run_config().replace(cameras={"camera_model": "PINHOLE", "camera_params": list(scene.cameras[0].params)}, networks={"confidence": "off"})
    out = api_run(EXAMPLE / "images", EXAMPLE / "boxes.json", rc)
    assert affine == out.result.stats["affine_pass"]
    assert (affine["pairs"] > 0) == bool(overrides)
    theirs = out.result.pairs  # every pair as prago run holds it after the pass, pose for pose
    assert sorted(theirs) == sorted(ev.pairs)
    for p, g in ev.pairs.items():
        assert (g.status, g.num_inliers, g.num_matches) == (theirs[p].status, theirs[p].num_inliers, theirs[p].num_matches), p
        if g.cam2_from_cam1 is not None:
            np.testing.assert_allclose(g.cam2_from_cam1.R, theirs[p].cam2_from_cam1.R, atol=1e-9)
    sift = cache.evidence(subset, affine=False)
    replaced = [p for p in ev.pairs if not np.array_equal(ev.matches[p], sift.matches[p])]
    assert len(replaced) == affine["pairs_improved"]
    model = out.result.models[0]
    from prago_cli.evaluation import evaluate

    gt = {im.name: p for im, p in zip(scene.images, scene.cam_from_world)}
    pred = {scene.images[k].name: model.cam_from_world[k] for k in model.image_ids}
    theirs = evaluate(gt, pred, [im.name for im in scene.images])["per_image"]
    for k, im in enumerate(scene.images):
        if mine["model"][k] is None:
            assert not theirs[im.name]["registered"]
        else:
            assert theirs[im.name]["registered"]
            assert abs(mine["rot_err_deg"][k] - theirs[im.name]["rot_err_deg"]) < 1e-3


def test_sampling_follows_covisibility():
    scene = load_scene(EXAMPLE)
    cov = covisibility(scene.cam_from_world, 60.0)
    assert cov.shape == (8, 8) and not cov.diagonal().any() and (cov == cov.T).all()
    subs = sample_subsets(cov, 5, 10, seed=3)
    assert len(subs) == len(set(subs)) == 10 and subs == sample_subsets(cov, 5, 10, seed=3)
    none = np.zeros_like(cov)
    assert sample_subsets(none, 5, 3, seed=0) == []


def test_test_scenes_split_and_train_refuses_an_empty_split(built):
    tmp, _ = built
    report = _graphs(tmp, tmp / "t.json", "--workers", "1", "--test-scenes", "tum_fr3_office")
    assert report["graphs"] == {"test": 3}
    res = CliRunner().invoke(main, ["train", "--train-data", str(tmp / "t.json"), "--val-data", str(tmp / "t.json"),
                                    "--workdir", str(tmp / "w"), "-q"])
    assert res.exit_code == 3 and "no usable graph in its 'train' split" in res.stderr
    bad = CliRunner().invoke(main, ["graphs", str(EXAMPLE), "-o", str(tmp / "x.json"), "--scene-graphs", "nosuch=3", "-q"])
    assert bad.exit_code == 2 and "not among the scenes" in bad.stderr and not (tmp / "x.json").exists()


def test_set_reaches_the_run_config_and_a_bad_field_fails_first(built):
    """``--set`` changes the run's configuration as ``prago run --set`` does: the planar stage off gives the same
    graphs on the example (none of its pairs is planar); an unknown field is an error before any work."""
    tmp, _ = built
    _graphs(tmp, tmp / "p.json", "--workers", "1", "--set", "planar.enabled=false")
    a, p = (json.loads((tmp / f).read_text()) for f in ("a.json", "p.json"))
    assert p["prago"]["config"]["overrides"][-1] == "planar.enabled=false" and p["prago"]["run_config"]["planar"]["enabled"] is False
    assert a["prago"]["run_config"]["planar"]["enabled"] is True
    for d in (a, p):
        del d["prago"]["config"], d["prago"]["run_config"]
    assert a == p
    bad = CliRunner().invoke(main, ["graphs", str(EXAMPLE), "-o", str(tmp / "y.json"), "--cache", str(tmp / "cache"), "--set", "planar.nosuch=1", "-q"])
    assert bad.exit_code != 0 and "nosuch" in bad.stderr and not (tmp / "y.json").exists()


def test_several_sizes_in_one_file(built):
    tmp, _ = built
    report = _graphs(tmp, tmp / "m.json", "--workers", "1", "--size", "5")  # with _graphs' --size 6: sizes 6 and 5
    assert report["graphs"] == {"train": 6}
    graphs = read_posernet_json(tmp / "m.json")["train"]
    sizes = [g.num_cameras for g in graphs]
    assert sizes == [6, 6, 6, 5, 5, 5]
    assert [g.meta["subset"] for g in graphs][:4] == ["n06s00000", "n06s00001", "n06s00002", "n05s00000"]
    # a size's subsets are the ones a single-size call draws
    single = read_posernet_json(tmp / "a.json")["train"]
    assert [g.meta["images"] for g in graphs[:3]] == [g.meta["images"] for g in single]


def test_options_added_off_keep_the_cache_key():
    from prago_cli.lab.real_graphs import GraphsConfig, _config_key

    base = GraphsConfig().run_config()
    assert base.features.affine_max_images == 0 and base.features.affine_min_gain == 0.0
    key = _config_key(base)
    # what the key was before those options existed: the same configuration without them
    import hashlib

    d = base.to_dict()
    used = {"seed": d["seed"]} | {k: dict(d[k]) for k in ("features", "matching", "box_association", "two_view")}
    used["features"] = {k: v for k, v in used["features"].items() if k not in ("affine_max_images", "affine_min_gain")}
    used["features"]["method"] = "sift"
    assert key == hashlib.sha256(json.dumps(used, sort_keys=True, default=str).encode()).hexdigest()[:12]
    on = GraphsConfig(overrides=GraphsConfig().overrides + ("features.affine_min_gain=1.3",)).run_config()
    assert _config_key(on) != key


def test_train_confidence_pools_several_graphs_files(built, tmp_path):
    pytest.importorskip("torch")
    tmp, _ = built
    if not (tmp / "m.json").exists():
        _graphs(tmp, tmp / "m.json", "--workers", "1", "--size", "5")
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"hidden": 4, "rounds": 1, "epochs": 1, "members": 1, "calibration_folds": 0, "platt": False}))
    res = CliRunner().invoke(main, ["train-confidence", str(tmp / "a.json"), str(tmp / "m.json"), "-o", str(tmp_path / "w"),
                                    "--config", str(cfg), "--no-loso", "-q"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    from prago_cli.lab.confidence_train import load_samples

    one, two = load_samples(tmp / "a.json"), load_samples(tmp / "m.json")
    assert info["data"]["num_models"] == len(one) + len(two) and info["data"]["graphs_file"] == "a.json`, `m.json"
    assert {s.graph_size for s in one} == {6} and {s.graph_size for s in two} == {5, 6}
    assert "Trained on `a.json`, `m.json`" in (tmp_path / "w" / "CONFIDENCE.md").read_text()

"""Graph generation: shape of the graphs, determinism under the seed, independence from the worker count, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from prago_cli.errors import EXIT_INPUT, EXIT_OUTPUT_EXISTS
from prago_cli.geometry.rotations import angle_between
from prago_cli.lab.posernet_json import graph_to_json, read_posernet_json
from prago_cli.lab.synth.commands import synth
from prago_cli.lab.synth.graphs import SynthConfig, generate_graph, generate_graphs


@pytest.fixture(scope="module")
def sample():
    return list(generate_graphs(12, seed=7, split="test", cfg=SynthConfig(), workers=1))


def test_graphs_have_eight_connected_cameras(sample):
    for g in sample:
        assert g.num_cameras == 8 and len(g.detections) == 8
        assert np.array_equal(g.covisibility, g.covisibility.T)
        assert len(g.edges) == int(g.covisibility.sum() // 2)
        # single component
        seen, todo = {0}, [0]
        while todo:
            a = todo.pop()
            for b in np.flatnonzero(g.covisibility[a]):
                if int(b) not in seen:
                    seen.add(int(b))
                    todo.append(int(b))
        assert len(seen) == 8
        for e in g.edges:
            assert e.num_matched_boxes >= 3  # covisibility: at least three matched detections
            assert 0 <= e.pairs[:, 0].max() < len(g.detections[e.i]) and 0 <= e.pairs[:, 1].max() < len(g.detections[e.j])
            for src in ("feature_5pt", "bb_centre_5pt"):
                assert (src in e.estimates) == (e.status[src] == "ok")  # failures recorded, never dropped
            assert {"num_inliers", "num_keypoints", "num_matched_boxes"} <= set(e.support)
            if "feature_5pt" in e.estimates:
                assert np.isclose(np.linalg.norm(e.estimates["feature_5pt"].t), 1.0)
            gt = g.cameras[e.j].cam_from_world * g.cameras[e.i].cam_from_world.inverse()
            assert np.allclose(gt.R, e.ground_truth.R, atol=1e-9)


def test_edge_count_near_the_papers_figure(sample):
    mean = np.mean([len(g.edges) for g in sample])
    assert 10.0 <= mean <= 21.0  # 15.5 on average over many graphs (bench/bench_synth.py: 1000 graphs)


def test_errors_have_a_core_and_a_tail(sample):
    err = [np.degrees(float(angle_between(e.estimates["feature_5pt"].R, e.ground_truth.R)))
           for g in sample for e in g.edges if "feature_5pt" in e.estimates]
    err = np.array(err)
    assert 1.0 < np.median(err) < 15.0
    assert 0.03 < np.mean(err > 30.0) < 0.5


def test_deterministic_under_seed_and_split():
    cfg = SynthConfig()
    a = graph_to_json(generate_graph(5, seed=3, split="train", cfg=cfg))
    b = graph_to_json(generate_graph(5, seed=3, split="train", cfg=cfg))
    c = graph_to_json(generate_graph(5, seed=4, split="train", cfg=cfg))
    d = graph_to_json(generate_graph(5, seed=3, split="test", cfg=cfg))
    assert a == b and a != c and a != d


def test_output_does_not_depend_on_the_worker_count():
    cfg = SynthConfig(graphs_per_scene=2)
    one = [graph_to_json(g) for g in generate_graphs(5, seed=1, split="train", cfg=cfg, workers=1)]
    two = [graph_to_json(g) for g in generate_graphs(5, seed=1, split="train", cfg=cfg, workers=2)]
    assert one == two
    # graph k is graph k whatever the batch it is generated in
    alone = graph_to_json(generate_graph(3, seed=1, split="train", cfg=cfg))
    assert alone == one[3]


def test_regimes_and_families():
    clean = generate_graph(0, seed=2, split="test", cfg=SynthConfig(regime="clean", families=("corridor",)))
    assert clean.meta["regime"] == "clean" and clean.meta["family"] == "corridor"
    assert clean.meta["params"]["solver"]["method"] == "magsac"
    with pytest.raises(ValueError, match="unknown scene families"):
        SynthConfig(families=("garage",))
    with pytest.raises(ValueError, match="regime"):
        SynthConfig(regime="easy")


def _invoke(args):
    return CliRunner().invoke(synth, [str(a) for a in args], catch_exceptions=False)


def test_cli_graphs_and_stats(tmp_path):
    out = tmp_path / "g.json"
    r = _invoke(["graphs", "-o", out, "--num-graphs", 2, "--num-test", 2, "--seed", 3, "--holdout", "stairs",
                 "--families", "office,stairs", "--workers", 1, "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    assert summary["num_graphs"] == {"train": 2, "test": 2}
    d = read_posernet_json(out)
    assert {g.meta["family"] for g in d["train"]} == {"office"}  # the held-out family is not trained on
    assert {g.meta["family"] for g in d["test"]} == {"stairs"}
    # the file exists: exit 4; with --overwrite it is replaced
    r = _invoke(["graphs", "-o", out, "--num-graphs", 1, "--workers", 1])
    assert r.exit_code == EXIT_OUTPUT_EXISTS and r.stderr.strip().startswith("error:")
    r = _invoke(["stats", out, "--json"])
    assert r.exit_code == 0, r.output
    st = json.loads(r.stdout)
    assert st["num_graphs"] == 4 and st["cameras_per_graph"]["mean"] == 8.0
    r = _invoke(["stats", out, "--split", "test"])
    assert r.exit_code == 0 and "feature_5pt" in r.stderr


def test_cli_errors(tmp_path):
    r = _invoke(["stats", tmp_path / "missing.json"])
    assert r.exit_code == EXIT_INPUT and len(r.stderr.strip().splitlines()) == 1
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert _invoke(["stats", bad]).exit_code == EXIT_INPUT
    r = CliRunner().invoke(synth, ["graphs", "-o", str(tmp_path / "x.json"), "--families", "garage"])
    assert r.exit_code == 2
    r = CliRunner().invoke(synth, ["graphs", "-o", str(tmp_path / "x.json"), "--families", "office", "--holdout", "office"])
    assert r.exit_code == 2

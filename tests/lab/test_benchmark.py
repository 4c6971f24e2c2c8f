"""``prago bench``: the pipelines and the ground-truth bounds on graphs whose edge errors are set by hand, and the CLI's JSON."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from click.testing import CliRunner

from prago_cli.errors import EXIT_INPUT
from prago_cli.geometry.rigid import Rigid3
from prago_cli.lab.posernet_json import write_posernet_json
from prago_cli.lab.benchmark import ORACLE_PIPELINES, PIPELINES, _average, _parts_by_inliers, bench_graph, box_evidence
from prago_cli.lab.commands import bench_cmd
from prago_cli.lab.synth.graphs import SynthConfig, generate_graphs


def _rot(axis, deg: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    a = np.asarray(axis, float)
    return Rotation.from_rotvec(np.radians(deg) * a / np.linalg.norm(a)).as_matrix()


def _with_errors(graph, deg_of_edge) -> object:
    """The graph with every ``feature_5pt`` pose set to the truth rotated by ``deg_of_edge(k)`` degrees
    (unit true translation direction), so the raw edge errors are known exactly."""
    rng = np.random.default_rng(0)
    edges = []
    for k, e in enumerate(graph.edges):
        t = e.ground_truth.t / max(np.linalg.norm(e.ground_truth.t), 1e-12)
        R = _rot(rng.normal(size=3), deg_of_edge(k)) @ e.ground_truth.R
        edges.append(dataclasses.replace(e, estimates={**e.estimates, "feature_5pt": Rigid3(R, t)}))
    return dataclasses.replace(graph, edges=edges)


@pytest.fixture(scope="module")
def graph():
    return next(iter(generate_graphs(1, seed=5, split="test", cfg=SynthConfig(), workers=1)))


def test_raw_edge_errors_are_the_ones_set(graph):
    g = _with_errors(graph, lambda k: 20.0)
    res = bench_graph(g, {}, oracles=True)
    assert np.allclose(res["edges"]["raw"], 20.0, atol=1e-6)
    assert set(res["pipelines"]) == {"raw+eig", "raw+irls", "raw+glomap", *ORACLE_PIPELINES}


def test_oracles_fix_only_the_edges_above_their_threshold(graph):
    g = _with_errors(graph, lambda k: 20.0)  # nothing above 30 degrees: every bound is the raw pipeline
    out = bench_graph(g, {}, oracles=True)
    res = out["pipelines"]
    for name in ORACLE_PIPELINES:
        assert res[name]["rot_mean_deg"] == pytest.approx(res["raw+irls"]["rot_mean_deg"], abs=1e-9)
    assert out["needs_bad_edge"] is False


def test_a_camera_reached_only_by_bad_edges_is_counted(graph):
    assert bench_graph(_with_errors(graph, lambda k: 40.0), {}, oracles=True)["needs_bad_edge"] is True


def test_fixing_the_flipped_edges_recovers_the_truth(graph):
    flipped = {0, 3}
    g = _with_errors(graph, lambda k: 175.0 if k in flipped else 0.0)
    res = bench_graph(g, {}, oracles=True)["pipelines"]
    assert res["oracle_fix150+irls"]["rot_mean_deg"] < 1e-4
    assert res["oracle_fix30+irls"]["rot_mean_deg"] < 1e-4
    assert res["oracle_drop30+irls"]["rot_mean_deg"] < 1e-3  # flipped edges left in with weight 1e-6
    # EIG-SE3 (not robust) is pulled away by the two flips; the bound is not
    assert res["raw+eig"]["rot_mean_deg"] > 1.0


def test_the_box_oracle_takes_the_box_estimate_only_on_the_bad_edges(graph):
    bad = {0, 3}
    g = _with_errors(graph, lambda k: 60.0 if k in bad else 0.0)
    # the box-centre estimate: exact on the bad edges, 90 degrees off on one good edge (which must stay raw)
    edges = []
    for k, e in enumerate(g.edges):
        est = {key: v for key, v in e.estimates.items() if key != "bb_centre_5pt"}
        t = e.ground_truth.t / np.linalg.norm(e.ground_truth.t)
        if k in bad:
            est["bb_centre_5pt"] = Rigid3(e.ground_truth.R, t)
        elif k == 1:
            est["bb_centre_5pt"] = Rigid3(_rot([0, 0, 1], 90.0) @ e.ground_truth.R, t)
        edges.append(dataclasses.replace(e, estimates=est))
    g = dataclasses.replace(g, edges=edges)
    out = bench_graph(g, {}, oracles=True)
    assert out["pipelines"]["oracle_box30+irls"]["rot_mean_deg"] < 1e-4
    assert sorted(round(r) for r, _ in out["box_edges"]) == [60, 60]
    assert np.allclose([b for _, b in out["box_edges"]], 0.0, atol=1e-4)
    # without box estimates the bound is the raw pipeline
    bare = dataclasses.replace(g, edges=[dataclasses.replace(e, estimates={"feature_5pt": e.estimates["feature_5pt"]}) for e in g.edges])
    res = bench_graph(bare, {}, oracles=True)
    assert res["pipelines"]["oracle_box30+irls"]["rot_mean_deg"] == pytest.approx(res["pipelines"]["raw+irls"]["rot_mean_deg"], abs=1e-9)
    assert all(np.isnan(b) for _, b in res["box_edges"])


def test_box_evidence_counts_edges_without_an_estimate():
    got = box_evidence([[40.0, 5.0], [50.0, 80.0], [60.0, float("nan")], [170.0, float("nan")]])
    assert got == {"num_edges": 4, "with_estimate_pct": 50.0, "median_error_deg": 42.5, "under_10_deg_pct_of_edges": 25.0}
    assert box_evidence([])["num_edges"] == 0


def _weak_camera_zero(graph):
    """Camera 0 joined to the rest only by pairs with too few inliers for a ``prago run`` edge."""
    edges = [dataclasses.replace(e, support={**e.support, "num_inliers": 5 if 0 in (e.i, e.j) else 100}) for e in graph.edges]
    return dataclasses.replace(graph, edges=edges)


def test_parts_by_inliers_split_where_only_weak_edges_join(graph):
    g = _weak_camera_zero(graph)
    idx = np.array([[e.i, e.j] for e in g.edges])
    ids = np.arange(len(g.edges))
    parts = sorted(_parts_by_inliers(g, ids, idx, len(g.cameras)))
    assert parts == [[0], list(range(1, len(g.cameras)))]
    # a file without inlier counts says nothing about weak edges: one part
    bare = dataclasses.replace(g, edges=[dataclasses.replace(e, support={}) for e in g.edges])
    assert len(_parts_by_inliers(bare, ids, idx, len(g.cameras))) == 1


def test_the_averaging_network_places_weakly_joined_parts_as_in_prago_run(graph):
    from prago_cli.geometry.rotations import quat_to_matrix
    from prago_cli.networks.apply import rago_rotations
    from prago_cli.networks.inputs import graph_from_poser
    from prago_cli.networks.weights import load_modules
    from prago_cli.stages.rotation_averaging import arrange_parts

    nets = load_modules(None)
    g, _, _ = graph_from_poser(_with_errors(graph, lambda k: 3.0), "feature_5pt")
    n, idx = len(graph.cameras), g.pair_index.astype(np.int64)
    rel = quat_to_matrix(g.pair_pose[:, :4].astype(np.float64))
    w = np.full(len(idx), 50.0)
    feat = g.pair_feat
    parts = [[0], list(range(1, n))]
    got = _average("rago", n, idx, rel, w, feat, nets["rago"], 4, parts)
    init = _average("irls", n, idx, rel, w, feat)
    want = arrange_parts(init, rago_rotations(nets["rago"], n, idx, rel, feat, init, 4), parts)
    assert np.allclose(got, want, atol=1e-12)
    for i in parts[1]:  # IRLS's rotations within the big part
        assert np.allclose(got[i] @ got[1].T, init[i] @ init[1].T, atol=1e-12)


def test_cli_json_has_every_pipeline_and_the_edge_statistics(tmp_path):
    graphs = list(generate_graphs(3, seed=2, split="test", cfg=SynthConfig(), workers=1))
    path = tmp_path / "graphs.json"
    write_posernet_json(path, {"test": graphs})
    res = CliRunner().invoke(bench_cmd, [str(path), "--json", "--oracle", "--workers", "1"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert out["n_graphs"] == 3
    assert set(out["pipelines"]) == set(PIPELINES) | set(ORACLE_PIPELINES)
    for s in out["pipelines"].values():
        assert s["n_graphs"] == 3 and 0.0 <= s["rot_median_graph_mean_deg"] <= 180.0
    assert set(out["edges_over_150_deg_pct"]) == {"raw", "refined"}
    num_edges = sum(len(g.edge_arrays("feature_5pt")[0]) for g in graphs)
    assert int(np.sum(out["transfer_matrix"]["counts"])) == num_edges
    assert 0.0 <= out["oracle_graphs_needing_an_edge_over_30_deg_pct"] <= 100.0
    assert set(out["oracle_box_estimates_on_edges_over_30_deg"]) == {"num_edges", "with_estimate_pct", "median_error_deg", "under_10_deg_pct_of_edges"}


def test_spawned_workers_give_what_one_process_gives(tmp_path):
    """--workers 2 spawns its workers, which load the networks again from their saved bytes: the same numbers."""
    path = tmp_path / "graphs.json"
    write_posernet_json(path, {"test": list(generate_graphs(3, seed=3, split="test", cfg=SynthConfig(), workers=1))})
    one = CliRunner().invoke(bench_cmd, [str(path), "--json", "--workers", "1"])
    two = CliRunner().invoke(bench_cmd, [str(path), "--json", "--workers", "2"])
    assert one.exit_code == 0 and two.exit_code == 0, one.output + two.output
    assert json.loads(one.output) == json.loads(two.output)


def test_cli_table_names_every_pipeline_in_full(tmp_path):
    path = tmp_path / "graphs.json"
    write_posernet_json(path, {"test": list(generate_graphs(2, seed=4, split="test", cfg=SynthConfig(), workers=1))})
    res = CliRunner().invoke(bench_cmd, [str(path), "--oracle", "--workers", "1"])
    assert res.exit_code == 0, res.output
    for name in PIPELINES + ORACLE_PIPELINES:
        assert f" {name} " in res.output
    assert "edges above 150°" in res.output


def test_cli_missing_file_is_one_line(tmp_path):
    res = CliRunner().invoke(bench_cmd, [str(tmp_path / "nope.json")])
    assert res.exit_code == EXIT_INPUT
    assert "nope.json" in res.output and len(res.output.strip().splitlines()) == 1


def test_cli_a_split_with_no_graphs_is_an_input_error(tmp_path):
    path = tmp_path / "graphs.json"
    write_posernet_json(path, {"train": list(generate_graphs(1, seed=4, split="train", cfg=SynthConfig(), workers=1))})
    res = CliRunner().invoke(bench_cmd, [str(path), "--workers", "1"])  # --split test by default
    assert res.exit_code == EXIT_INPUT
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and "no graphs in the 'test' split" in lines[0] and "graphs.json" in lines[0]

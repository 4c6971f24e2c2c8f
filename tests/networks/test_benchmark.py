"""``prago bench``: the pipelines and the ground-truth bounds on graphs whose edge errors are set by hand, and the CLI's JSON."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from click.testing import CliRunner

from prago_cli.errors import EXIT_INPUT
from prago_cli.geometry.rigid import Rigid3
from prago_cli.io.posernet_json import write_posernet_json
from prago_cli.networks.benchmark import ORACLE_PIPELINES, PIPELINES, bench_graph
from prago_cli.networks.commands import bench_cmd
from prago_cli.synth.graphs import SynthConfig, generate_graphs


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

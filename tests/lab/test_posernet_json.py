"""PoserNet graph JSON: conventions checked with ground-truth round trips, inverted files, missing entries."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from prago_cli.errors import InputError, OutputExistsError
from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import angle_between, random_rotation, so3_exp
from prago_cli.lab.posernet_json import (
    PoserCamera,
    PoserEdge,
    PoserGraph,
    graph_from_json,
    graph_to_json,
    iter_posernet_json,
    read_header,
    read_posernet_json,
    relative_from_c2w,
    write_posernet_json,
)

K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])


def _cams(rng: np.random.Generator, n: int) -> list[PoserCamera]:
    ids = ["10", "2", "seq-01/frame-000007", "a", "7", "b", "0", "zz"][:n]  # deliberately not sorted
    cams = []
    for k in range(n):
        T = np.eye(4)
        T[:3, :3] = random_rotation(rng)
        T[:3, 3] = rng.uniform(-2, 2, 3)
        cams.append(PoserCamera(ids[k], T, K.copy(), image_path=f"chess/seq-01/frame-{k:06d}.color.png"))
    return cams


def _graph(rng: np.random.Generator, n: int = 5, estimate: str = "gt", noise_deg: float = 0.0) -> PoserGraph:
    """A graph whose feature_5pt is the GT (unit translation), optionally perturbed."""
    cams = _cams(rng, n)
    dets = [np.round(rng.uniform(0, 300, (6, 2)), 1) for _ in range(n)]
    dets = [np.c_[d, d + np.round(rng.uniform(20, 200, (6, 2)), 1)] for d in dets]
    cov = np.zeros((n, n), dtype=np.int64)
    edges = []
    for i in range(n):
        for j in range(i + 1, n):
            if (i + j) % 3 == 0 and j != i + 1:
                continue
            cov[i, j] = cov[j, i] = 1
            gt = relative_from_c2w(cams[i].world_from_cam, cams[j].world_from_cam)
            R = so3_exp(rng.normal(0, np.deg2rad(noise_deg), 3)) @ gt.R if noise_deg else gt.R
            est = Rigid3(R, gt.t / np.linalg.norm(gt.t))
            pairs = np.array([[0, 1], [2, 2], [3, 5]])
            edges.append(PoserEdge(i, j, pairs, gt, {"feature_5pt": est, "bb_centre_5pt": est},
                                   support={"num_inliers": 40 + i, "num_keypoints": 60}, status={"feature_5pt": "ok"}))
    return PoserGraph(cams, dets, cov, edges, detection_seq=[1] * n, origin={"file": "x", "id": 3}, meta={"family": "office"})


def _write(tmp_path: Path, graphs: dict, name: str = "g.json") -> Path:
    p = tmp_path / name
    write_posernet_json(p, graphs, header={"generator": "test"})
    return p


def test_gt_round_trip_gives_cam2_from_cam1(tmp_path, rng):
    g = _graph(rng)
    p = _write(tmp_path, {"train": [g]})
    back = read_posernet_json(p)["train"][0]
    assert [c.cam_id for c in back.cameras] == [c.cam_id for c in g.cameras]  # JSON order, not sorted
    assert len(back.edges) == len(g.edges)
    for e in back.edges:
        cw_i, cw_j = back.cameras[e.i].cam_from_world, back.cameras[e.j].cam_from_world
        expected = cw_j * cw_i.inverse()  # cam2_from_cam1 = cam_j_from_world * cam_i_from_world^-1
        assert np.allclose(e.ground_truth.R, expected.R, atol=1e-6)
        assert np.allclose(e.ground_truth.t, expected.t, atol=1e-5)
        f = e.estimates["feature_5pt"]
        assert np.allclose(f.R, expected.R, atol=1e-6)
        assert np.allclose(f.t, expected.t / np.linalg.norm(expected.t), atol=1e-5)
        # x_j = R x_i + t for a point in camera i
        X_world = np.array([0.3, -0.2, 1.5])
        x_i = cw_i.apply(X_world)
        assert np.allclose(expected.apply(x_i), cw_j.apply(X_world), atol=1e-9)
    assert back.missing == {} and back.inverted_fallbacks == {}
    assert back.edges[0].support["num_inliers"] == 40
    assert back.meta == {"family": "office"} and back.origin == {"file": "x", "id": 3}


def test_written_file_reads_back_identically(tmp_path, rng):
    g = [_graph(rng), _graph(rng, n=8)]
    p1 = _write(tmp_path, {"train": g[:1], "test": g[1:]}, "a.json")
    d = read_posernet_json(p1)
    p2 = _write(tmp_path, d, "b.json")
    assert p1.read_bytes() == p2.read_bytes()
    assert read_header(p1)["generator"] == "test"
    # a plain json.load sees PoserNet's layout, extra keys aside
    doc = json.loads(p1.read_text())
    assert set(doc) == {"prago", "train", "test"}
    cam0 = next(iter(doc["train"][0]["cameras"].values()))
    assert {"camera_to_world", "K", "K_i", "matches"} <= set(cam0)
    assert np.allclose(np.array(cam0["K_i"]) @ np.array(cam0["K"]), np.eye(3), atol=1e-6)


def test_streamed_and_whole_file_reading_agree(tmp_path, rng):
    g = [_graph(rng) for _ in range(3)]
    p = _write(tmp_path, {"train": g[:2], "test": g[2:]})
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps(json.loads(p.read_text())))  # one line, no prago layout: parsed whole
    a = [(s, k, graph_to_json(x)) for s, k, x in iter_posernet_json(p)]
    b = [(s, k, graph_to_json(x)) for s, k, x in iter_posernet_json(plain)]
    assert a == b
    assert [s for s, _k, _g in iter_posernet_json(p, ["test"])] == ["test"]


def test_inverted_ground_truth_fails_loudly(tmp_path, rng):
    g = graph_to_json(_graph(rng))
    for i_id, row in g["relative_poses"].items():
        for j_id, entry in row.items():
            entry["ground_truth"] = Rigid3.from_matrix(np.array(entry["ground_truth"])).inverse().matrix().tolist()
    p = tmp_path / "inv.json"
    p.write_text(json.dumps({"train": [g]}))
    with pytest.raises(InputError, match="inverse of PoserNet's convention"):
        read_posernet_json(p)


def test_ground_truth_disagreeing_with_cameras_fails(tmp_path, rng):
    g = graph_to_json(_graph(rng))
    first = next(iter(g["relative_poses"].values()))
    entry = next(iter(first.values()))
    entry["ground_truth"] = Rigid3(so3_exp(np.array([0.3, 0.0, 0.0])), np.zeros(3)).matrix().tolist()
    with pytest.raises(InputError, match="disagrees"):
        graph_from_json(g)


def test_inverted_feature_5pt_file_fails(tmp_path, rng):
    graphs = [_graph(rng, n=8, noise_deg=2.0) for _ in range(3)]
    docs = [graph_to_json(g) for g in graphs]
    for d in docs:
        for row in d["relative_poses"].values():
            for entry in row.values():
                M = Rigid3.from_matrix(np.array(entry["feature_5pt"])).inverse()
                entry["feature_5pt"] = Rigid3(M.R, M.t).matrix().tolist()
    p = tmp_path / "inv5.json"
    p.write_text(json.dumps({"test": docs}))
    with pytest.raises(InputError, match="better inverted"):
        read_posernet_json(p)
    assert len(read_posernet_json(p, check_estimates=False)["test"]) == 3


def test_fallback_to_the_inverted_reverse_entry(rng):
    g = graph_to_json(_graph(rng))
    ids = list(g["cameras"])
    i_id, j_id = ids[0], ids[1]
    entry = g["relative_poses"][i_id].pop(j_id)
    rev = {k: Rigid3.from_matrix(np.array(v)).inverse().matrix().tolist() for k, v in entry.items() if k in ("ground_truth", "feature_5pt")}
    g["relative_poses"].setdefault(j_id, {})[i_id] = rev
    back = graph_from_json(g)
    e = next(e for e in back.edges if (e.i, e.j) == (0, 1))
    assert np.allclose(e.estimates["feature_5pt"].R, e.ground_truth.R, atol=1e-6)
    assert np.isclose(np.linalg.norm(e.estimates["feature_5pt"].t), 1.0)
    assert back.inverted_fallbacks == {"ground_truth": 1, "feature_5pt": 1}
    assert back.missing == {"bb_centre_5pt": 1}  # not in the reverse entry: counted, the edge stays


def test_missing_estimates_are_counted_not_dropped(rng):
    g = graph_to_json(_graph(rng))
    n_edges = sum(len(r) for r in g["relative_poses"].values())
    for row in g["relative_poses"].values():
        for entry in row.values():
            entry.pop("feature_5pt")
    first = next(iter(g["relative_poses"]))
    g["relative_poses"].pop(first)  # a whole row gone: ground truth still recomputed from the cameras
    back = graph_from_json(g)
    assert len(back.edges) == n_edges
    assert back.missing["feature_5pt"] == n_edges
    assert all("feature_5pt" not in e.estimates for e in back.edges)


def test_covisibility_selects_edges_and_order_is_json_order(rng):
    g = graph_to_json(_graph(rng))
    ids = list(g["cameras"])
    g["detections"]["covisibility"] = [[0] * len(ids) for _ in ids]
    assert graph_from_json(g).edges == []
    g2 = graph_to_json(_graph(rng))
    # reorder the cameras object: node indices follow the new order, edges are recomputed i < j
    ids2 = list(g2["cameras"])
    perm = ids2[::-1]
    g2["cameras"] = {k: g2["cameras"][k] for k in perm}
    cov = np.array(g2["detections"]["covisibility"])
    idx = [ids2.index(k) for k in perm]
    g2["detections"]["covisibility"] = cov[np.ix_(idx, idx)].tolist()
    back = graph_from_json(g2)
    assert [c.cam_id for c in back.cameras] == perm
    for e in back.edges:
        assert e.i < e.j
        exp = back.cameras[e.j].cam_from_world * back.cameras[e.i].cam_from_world.inverse()
        assert np.allclose(e.ground_truth.R, exp.R, atol=1e-6)
        # the stored i->j estimate of the original order became j->i: read through the fallback
        assert np.allclose(e.estimates["feature_5pt"].R, exp.R, atol=1e-6)


def test_matched_detections_and_detection_lists(tmp_path, rng):
    g = _graph(rng)
    back = graph_from_json(graph_to_json(g))
    for a, b in zip(g.edges, back.edges):
        assert np.array_equal(a.pairs, b.pairs)
        assert np.allclose(back.detections[b.i][b.pairs[:, 0]], np.round(g.detections[a.i][a.pairs[:, 0]], 1))
    doc = graph_to_json(g)
    ci, cj = g.cameras[g.edges[0].i].cam_id, g.cameras[g.edges[0].j].cam_id
    fwd = doc["cameras"][ci]["matches"][cj]
    rev = doc["cameras"][cj]["matches"][ci]
    assert [m["bb_i"] for m in fwd] == [m["bb_f"] for m in rev]  # bb_i in the listing camera, bb_f in the other
    assert len(doc["detections"]["box_matches_sparse"]) == sum(len(e.pairs) for e in g.edges)


def test_malformed_inputs(tmp_path, rng):
    with pytest.raises(InputError, match="does not exist"):
        read_posernet_json(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="malformed JSON"):
        read_posernet_json(bad)
    bad.write_text(json.dumps({"train": [{"cameras": {"a": {"K": K.tolist()}}}]}))
    with pytest.raises(InputError, match="camera_to_world"):
        read_posernet_json(bad)
    bad.write_text(json.dumps([1, 2]))
    with pytest.raises(InputError, match="train"):
        read_posernet_json(bad)
    p = _write(tmp_path, {"train": [_graph(rng)]})
    with pytest.raises(OutputExistsError):
        write_posernet_json(p, {"train": []})

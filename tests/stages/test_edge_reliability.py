"""Edge reliability: its inputs on exact synthetic pairs, the bridge rule, the stage's weights and safety, and the
shipped weights' golden outputs (numpy against the TorchScript module)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from prago_cli.geometry.rigid import Rigid3
from prago_cli.stages.edge_reliability import (PAIR_FEATURES, UNRELIABLE, ReliabilityParams, choose_alternatives, drop_unreliable, features_from_arrays,
                                               judge_pairs, load_params, pair_features, predict)
from prago_cli.types import BoxMatches, PairGeometry

WEIGHTS = Path(__file__).resolve().parents[2] / "weights"


def _pairs(n=4, wrong=None, status=None, inliers=100, seed=0):
    """Every pair of ``n`` cameras with its exact relative rotation; ``wrong`` pairs rotated 40 deg off."""
    R = Rotation.random(n, random_state=seed).as_matrix()
    out = {}
    for i in range(n):
        for j in range(i + 1, n):
            rel = R[j] @ R[i].T
            if wrong and (i, j) in wrong:
                rel = Rotation.from_rotvec([0.0, np.radians(40.0), 0.0]).as_matrix() @ rel
            bm = BoxMatches(np.zeros((3, 2), dtype=np.int64), np.full(3, 10, dtype=np.int64))
            st = (status or {}).get((i, j), "ok")
            out[(i, j)] = PairGeometry(i=i, j=j, num_matches=inliers + 50, box_matches=bm, status=st, cam2_from_cam1=Rigid3(rel, np.array([1.0, 0, 0])),
                                       num_used=inliers + 50, num_inliers=inliers, median_tri_angle_deg=5.0)
    return out


def test_features_see_the_wrong_pair_in_its_triangles():
    pairs = _pairs(4, wrong={(0, 1)})
    keys, x = pair_features(4, pairs)
    assert keys == sorted(pairs) and x.shape == (6, PAIR_FEATURES) and x.dtype == np.float32
    k = keys.index((0, 1))
    others = [keys.index(p) for p in keys if 0 not in p or 1 not in p]
    # (0, 1) closes every triangle through it 40 deg off; (2, 3)'s triangles through 0 and 1 with (0, 2), (1, 2)... hold
    assert x[k, 6] > np.log1p(39.0) / 3.0 and x[k, 7] == 0.0
    assert min(x[o, 6] for o in others) < 1e-3 and x[keys.index((2, 3)), 9] == 1.0
    assert np.allclose(x[:, 5], 0.0) and np.allclose(x[:, 1], 100 / 150)  # the same inliers everywhere
    # pairs without a pose, or with a status the view graph never uses, are not judged
    pairs[(0, 1)] = PairGeometry(i=0, j=1, num_matches=3, box_matches=BoxMatches.empty(), status="few_matches")
    assert (0, 1) not in pair_features(4, pairs)[0]


def test_features_from_arrays_is_what_pair_features_computes():
    pairs = _pairs(5, wrong={(1, 3)}, seed=2)
    keys, x = pair_features(5, pairs)
    gs = [pairs[p] for p in keys]
    sup = np.array([[g.num_inliers, g.num_used, g.num_matches, len(g.box_matches), g.median_tri_angle_deg] for g in gs], dtype=float)
    assert np.array_equal(features_from_arrays(5, np.array(keys), np.array([g.cam2_from_cam1.R for g in gs]), sup), x)


def test_bridges_are_cut_and_parts_are_never_thinned():
    # two triangles {0, 1, 2} and {3, 4, 5} held by reliable pairs, joined by (2, 3) and (1, 4)
    keys = [(0, 1), (0, 2), (1, 2), (3, 4), (3, 5), (4, 5), (2, 3), (1, 4)]
    pairs = {p: PairGeometry(i=p[0], j=p[1], num_matches=50, box_matches=BoxMatches.empty(), status="ok",
                             cam2_from_cam1=Rigid3(np.eye(3), np.array([1.0, 0, 0])), num_inliers=40) for p in keys}
    prob = np.array([0.9, 0.9, 0.2, 0.9, 0.9, 0.9, 0.05, 0.3])
    out, dropped = drop_unreliable(pairs, keys, prob, threshold=0.5, bridge_threshold=0.1)
    assert dropped == [(2, 3)] and out[(2, 3)].status == UNRELIABLE
    assert out[(1, 2)].status == "ok"  # under the threshold, but inside a part: the averaging judges it
    assert out[(1, 4)].status == "ok"  # a bridge above the bridge threshold stays
    assert pairs[(2, 3)].status == "ok"  # the input is not changed
    assert drop_unreliable(pairs, keys, prob, 0.5, 0.0)[1] == []


def _params(seed=0, bias=0.0):
    rng = np.random.default_rng(seed)
    h = 6
    a = {"mean": np.zeros(PAIR_FEATURES), "std": np.ones(PAIR_FEATURES)}
    for m in range(2):
        a.update({f"m{m}.w0": rng.normal(size=(PAIR_FEATURES, h)), f"m{m}.b0": rng.normal(size=h), f"m{m}.w1": rng.normal(size=(h, h)),
                  f"m{m}.b1": rng.normal(size=h), f"m{m}.w2": rng.normal(size=h), f"m{m}.b2": np.float64(bias)})
    return ReliabilityParams(a)


def test_judge_pairs_weights_and_never_leaves_no_verified_pair():
    pairs = _pairs(4, wrong={(0, 1)})
    low = _params(bias=-50.0)  # every probability ~0: everything is under both thresholds
    out, rep = judge_pairs(4, pairs, low, 0.5, 0.1, weight_floor=0.02)
    # every pair a bridge under 0.1 would go: the stage keeps them all, with the floor as their weight
    assert rep["kept_all"] and rep["num_dropped"] == 0 and rep["num_judged"] == 6
    assert all(g.status == "ok" and g.reliability == pytest.approx(0.02) for g in out.values())
    high = _params(bias=50.0)
    out, rep = judge_pairs(4, pairs, high, 0.5, 0.1)
    assert rep["num_dropped"] == 0 and all(g.reliability == 1.0 for g in out.values())  # reliable pairs keep their weight


def test_the_averaging_weight_is_inliers_times_reliability():
    import dataclasses

    from prago_cli.stages.view_graph import edge_arrays

    pairs = _pairs(3)
    pairs[(0, 1)] = dataclasses.replace(pairs[(0, 1)], reliability=0.25)
    _, _, _, w = edge_arrays([0, 1, 2], sorted(pairs), pairs)
    assert w.tolist() == [25.0, 100.0, 100.0]


def test_predict_matches_the_torch_ensemble():
    torch = pytest.importorskip("torch")
    from prago_cli.lab.edge_train import EdgeEnsemble, EdgeNet, export_arrays

    torch.manual_seed(3)
    nets = [EdgeNet(8), EdgeNet(8)]
    mean, std = np.linspace(-1, 1, PAIR_FEATURES), np.linspace(0.5, 2, PAIR_FEATURES)
    ens = EdgeEnsemble(nets, mean, std).eval()
    x = np.random.default_rng(1).normal(size=(7, PAIR_FEATURES)).astype(np.float32)
    with torch.no_grad():
        ref = ens(torch.from_numpy(x)).numpy()
        scripted = torch.jit.script(ens)(torch.from_numpy(x)).numpy()
    got = predict(ReliabilityParams(export_arrays(ens)), x)
    assert np.allclose(got, ref, atol=1e-6) and np.allclose(scripted, ref, atol=1e-7)


@pytest.mark.skipif(not (WEIGHTS / "edge_reliability_v1.npz").is_file(), reason="no shipped edge-reliability weights")
def test_shipped_weights_golden_outputs():
    from prago_cli.networks.weights import sha256

    info = json.loads((WEIGHTS / "edge_reliability_v1.json").read_text())
    assert sha256(WEIGHTS / "edge_reliability_v1.npz") == info["sha256"]["edge_reliability_v1.npz"]
    params = load_params(WEIGHTS / "edge_reliability_v1.npz")
    a = params.arrays
    x = (a["mean"] + a["std"] * np.random.default_rng(7).normal(size=(4, PAIR_FEATURES))).astype(np.float32)  # lab.edge_train.golden_inputs
    got = predict(params, x)
    assert np.allclose(got, info["golden_output"], atol=2e-6)
    torch = pytest.importorskip("torch")
    module = torch.jit.load(str(WEIGHTS / "edge_reliability_v1.pt"))
    with torch.no_grad():
        ref = module(torch.from_numpy(x)).numpy()
    assert np.allclose(got, ref, atol=1e-6)


@pytest.mark.skipif(not (WEIGHTS / "edge_reliability_v1.npz").is_file(), reason="no shipped edge-reliability weights")
def test_choose_alternatives_takes_the_pose_that_closes_the_triangles():
    import dataclasses

    params = load_params(WEIGHTS / "edge_reliability_v1.npz")
    pairs = _pairs(5, wrong={(0, 1)}, seed=4)
    right = _pairs(5, seed=4)[(0, 1)]
    worse = dataclasses.replace(right, cam2_from_cam1=Rigid3(Rotation.from_rotvec([0.0, 0.0, 1.2]).as_matrix() @ right.cam2_from_cam1.R, right.cam2_from_cam1.t))
    alts = {(0, 1): [("loose", worse), ("in_boxes", right)]}
    out, rep = choose_alternatives(5, pairs, params, alts)
    assert np.allclose(out[(0, 1)].cam2_from_cam1.R, right.cam2_from_cam1.R)
    assert [c["kind"] for c in rep["changed"]] == ["in_boxes"] and rep["changed"][0]["after"] > rep["changed"][0]["before"]
    assert not np.allclose(pairs[(0, 1)].cam2_from_cam1.R, right.cam2_from_cam1.R)  # the input is not changed
    assert all(out[p] is pairs[p] for p in pairs if p != (0, 1))
    # a candidate must beat the pair's own probability by more than the margin
    assert choose_alternatives(5, pairs, params, alts, margin=1.0)[1]["changed"] == []

    def prob(g):
        keys, x = pair_features(5, {**pairs, (0, 1): g})
        return float(predict(params, x)[keys.index((0, 1))])

    own, p_worse, p_right = prob(pairs[(0, 1)]), prob(worse), prob(right)
    assert p_right > max(own, p_worse)
    assert rep["changed"][0]["before"] == round(own, 4) and rep["changed"][0]["after"] == round(p_right, 4)
    margin = 0.5 * (p_worse - own) if p_worse > own else 0.0
    got = choose_alternatives(5, pairs, params, {(0, 1): [("loose", worse)]}, margin=margin)[1]["changed"]
    assert [c["kind"] for c in got] == (["loose"] if p_worse > own else [])

"""The per-camera confidence: its inputs on exact synthetic graphs, the numpy forward pass against the torch
module, and the shipped weights' golden outputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from prago_cli.stages.confidence import EDGE_FEATURES, NODE_FEATURES, ConfidenceInputs, ConfidenceParams, confidence_inputs, load_params, predict, start_agreement

WEIGHTS = Path(__file__).resolve().parents[2] / "weights"


def _graph(n=5, wrong_edge=None, seed=0):
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    edges = np.array([(i, j) for i in range(n) for j in range(i + 1, n)], dtype=np.int64)
    rel = np.array([R[j] @ R[i].T for i, j in edges])
    if wrong_edge is not None:
        rel[wrong_edge] = Rotation.from_rotvec([0.0, 0.0, np.radians(40.0)]).as_matrix() @ rel[wrong_edge]
    # the last column: the pose is the affine pass's (here the pairs of camera 0)
    support = np.c_[rng.integers(50, 500, len(edges)), np.full(len(edges), 1000), rng.integers(3, 20, len(edges)), rng.uniform(2, 20, len(edges)),
                    (np.asarray(edges)[:, 0] == 0).astype(float)]
    centres = rng.normal(size=(n, 3))
    dirs = centres[edges[:, 0]] - centres[edges[:, 1]]
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return edges, rel, support.astype(float), R, centres, dirs


def test_inputs_of_an_exact_graph():
    edges, rel, support, R, centres, dirs = _graph()
    ci = confidence_inputs(5, edges, rel, support, np.ones(len(edges), int), R, centres, edges, dirs, np.zeros(5, bool), np.zeros(5, bool))
    assert ci.node_x.shape == (5, NODE_FEATURES) and ci.edge_x.shape == (len(edges), EDGE_FEATURES)
    assert np.isfinite(ci.node_x).all() and np.isfinite(ci.edge_x).all()
    assert np.allclose(ci.edge_x[:, 3], 0.0, atol=1e-3)  # rotation residuals
    assert np.allclose(ci.edge_x[:, 7], 0.0, atol=1e-3) and (ci.edge_x[:, 8] == 1).all()  # direction residuals
    assert np.allclose(ci.node_x[:, 7], 1.0)  # all support consistent
    assert np.allclose(ci.node_x[:, 14], 0.0, atol=1e-3) and (ci.node_x[:, 15] == 1).all()  # exact cycles
    assert np.allclose(ci.edge_x[:, 9], 0.0, atol=1e-3) and (ci.edge_x[:, 11] == 1).all()  # every edge in an exact triangle
    assert np.allclose(ci.edge_x[:, 10], np.log1p(3) / 3.0)  # 3 triangles through each edge of 5 cameras
    assert (ci.edge_x[:, 12] == (edges[:, 0] == 0)).all()  # the affine pass's poses
    assert ci.node_x[0, 24] == 1.0 and np.allclose(ci.node_x[1:, 24], 0.25)  # camera 0's 4 pairs; 1 of each other's 4


def test_a_wrong_edge_shows_in_its_cameras_inputs():
    edges, rel, support, R, centres, dirs = _graph(wrong_edge=0)  # edge (0, 1) off by 40 degrees
    ci = confidence_inputs(5, edges, rel, support, np.ones(len(edges), int), R, centres, edges, dirs, np.zeros(5, bool), np.zeros(5, bool))
    assert ci.edge_x[0, 3] > np.log1p(30.0) / 3.0 and np.allclose(ci.edge_x[1:, 3], 0.0, atol=1e-3)
    assert ci.node_x[0, 7] < 1.0 and ci.node_x[1, 7] < 1.0 and np.allclose(ci.node_x[2:, 7], 1.0)
    # every triangle through (0, 1) is off; an edge away from it has exact triangles
    assert ci.edge_x[0, 9] > np.log1p(30.0) / 3.0 and ci.edge_x[0, 10] == 0.0
    k = [tuple(e) for e in edges.tolist()].index((2, 3))
    assert ci.edge_x[k, 9] < 1e-3 and ci.node_x[0, 18] < 1.0 and ci.node_x[2, 18] < 1.0


def test_every_start_agrees_on_an_exact_graph():
    edges, rel, support, R, centres, dirs = _graph(n=6)
    a = start_agreement(6, edges, rel, support[:, 0], R)
    assert a.shape == (6, 4)
    assert np.allclose(a[:, 0], 1.0) and np.allclose(a[:, 1], 0.0, atol=1e-3)  # every start finds R, gauge aside
    assert np.allclose(a[:, 2], np.log1p(1) / 3.0)  # one distinct solution
    assert (a[:, 3] > np.log1p(1) / 3.0).all()  # a complete graph has many spanning trees


def test_a_camera_the_starts_disagree_on():
    """Camera 5 hangs on two pairs that put it in two places 90 degrees apart, the weaker one of them
    confirmed by nothing: starts through the one or the other pair place it differently."""
    n = 6
    R = Rotation.random(n, random_state=3).as_matrix()
    edges = [(i, j) for i in range(5) for j in range(i + 1, 5)] + [(0, 5), (1, 5)]
    rel = [R[j] @ R[i].T for i, j in edges]
    off = Rotation.from_rotvec([0.0, np.radians(90.0), 0.0]).as_matrix()
    rel[-1] = R[5] @ off @ R[1].T  # (1, 5) puts camera 5 90 deg away from where (0, 5) does
    inl = np.r_[np.full(10, 400.0), 60.0, 50.0]
    a = start_agreement(n, np.array(edges), np.array(rel), inl, R)
    assert np.allclose(a[:5, 0], 1.0)  # the five well-held cameras agree under every start
    assert a[5, 0] < 1.0 and a[5, 1] > np.log1p(45.0) / 3.0  # camera 5 does not
    assert a[0, 2] > np.log1p(1) / 3.0  # more than one distinct solution


def test_start_agreement_of_tiny_or_unconnected_components():
    edges, rel, support, R, centres, dirs = _graph(n=4)
    two = start_agreement(2, edges[:1], rel[:1], support[:1, 0], R[:2])
    assert np.allclose(two[:, 0], 1.0) and np.allclose(two[:, 1], 0.0)
    keep = [0, 1]  # (0, 1), (0, 2): camera 3 unconnected
    loose = start_agreement(4, edges[keep], rel[keep], support[keep, 0], R)
    assert np.allclose(loose[:, 0], 1.0) and np.allclose(loose[:, 2], np.log1p(1) / 3.0)


def test_start_agreement_takes_fewer_starts_on_large_components():
    from prago_cli.stages.confidence import SPREAD_LARGE_ABOVE, SPREAD_STARTS, SPREAD_STARTS_LARGE

    rng = np.random.default_rng(1)
    n = SPREAD_LARGE_ABOVE + 1
    R = Rotation.random(n, random_state=2).as_matrix()
    edges = np.array(sorted({(i, i + 1) for i in range(n - 1)} | {(i, (i + 5) % n) if i + 5 < n else (i + 5 - n, i) for i in range(n)}))
    rel = np.array([R[j] @ R[i].T for i, j in edges])
    inl = rng.integers(50, 500, len(edges)).astype(float)
    large = start_agreement(n, edges, rel, inl, R)
    small = start_agreement(n - 1, edges[(edges < n - 1).all(1)], rel[(edges < n - 1).all(1)], inl[(edges < n - 1).all(1)], R[:-1])
    assert np.allclose(large[:, 3], np.log1p(SPREAD_STARTS_LARGE) / 3.0)
    assert np.allclose(small[:, 3], np.log1p(SPREAD_STARTS) / 3.0)
    assert np.allclose(large[:, 0], 1.0)


def test_start_agreement_is_deterministic():
    edges, rel, support, R, centres, dirs = _graph(n=7, wrong_edge=2, seed=4)
    a = start_agreement(7, edges, rel, support[:, 0], R)
    b = start_agreement(7, edges, rel, support[:, 0], R)
    assert np.array_equal(a, b)


def test_a_camera_without_edges():
    edges, rel, support, R, centres, dirs = _graph(n=3)
    keep = [0]  # only (0, 1): camera 2 has no edge
    ci = confidence_inputs(3, edges[keep], rel[keep], support[keep], np.ones(1, int), R, None, None, None, np.zeros(3, bool), np.zeros(3, bool))
    assert ci.node_x[2, 0] == 0.0 and np.isfinite(ci.node_x).all()


def test_numpy_forward_equals_torch():
    torch = pytest.importorskip("torch")
    from prago_cli.lab.confidence_train import ConfidenceTrainConfig, export_arrays, golden_inputs, make_net

    rng = np.random.default_rng(3)
    net = make_net(ConfidenceTrainConfig(hidden=8, rounds=2), rng.normal(size=NODE_FEATURES), rng.uniform(0.5, 2, NODE_FEATURES),
                   rng.normal(size=EDGE_FEATURES), rng.uniform(0.5, 2, EDGE_FEATURES)).eval()
    x, ei, ex = (torch.from_numpy(a) for a in golden_inputs(export_arrays(net)))
    with torch.no_grad():
        ref = net(x, ei, ex).numpy()
    got = predict(ConfidenceParams(export_arrays(net)), ConfidenceInputs(x.numpy(), ei.numpy(), ex.numpy()))
    assert np.allclose(got, ref, atol=1e-6)
    scripted = torch.jit.script(net)
    with torch.no_grad():
        assert np.allclose(scripted(x, ei, ex).numpy(), ref, atol=1e-7)


def test_numpy_forward_equals_torch_for_a_calibrated_ensemble():
    torch = pytest.importorskip("torch")
    from prago_cli.lab.confidence_train import ConfidenceEnsemble, ConfidenceTrainConfig, export_arrays, golden_inputs, make_net

    rng = np.random.default_rng(4)
    stats = (rng.normal(size=NODE_FEATURES), rng.uniform(0.5, 2, NODE_FEATURES), rng.normal(size=EDGE_FEATURES), rng.uniform(0.5, 2, EDGE_FEATURES))
    nets = [make_net(ConfidenceTrainConfig(hidden=8, rounds=r, seed=k), *stats) for k, r in enumerate((2, 1, 2))]
    ens = ConfidenceEnsemble(nets).eval()
    with torch.no_grad():
        ens.cal_a.fill_(0.7)
        ens.cal_b.fill_(-0.3)
    arrays = export_arrays(ens)
    assert {"m0.w_in", "m2.w_msg.1", "cal_a"} <= set(arrays) and "m1.w_msg.1" not in arrays
    x, ei, ex = (torch.from_numpy(a) for a in golden_inputs(arrays))
    with torch.no_grad():
        ref = ens(x, ei, ex).numpy()
        single = [torch.sigmoid(n.logits(x, ei, ex)).numpy() for n in nets]
    assert not np.allclose(ref, single[0], atol=1e-3)  # the members and the calibration count
    params = ConfidenceParams(arrays)
    assert params.members == ["m0.", "m1.", "m2."] and params.rounds("m1.") == 1
    assert np.allclose(predict(params, ConfidenceInputs(x.numpy(), ei.numpy(), ex.numpy())), ref, atol=1e-6)
    scripted = torch.jit.script(ens)
    with torch.no_grad():
        assert np.allclose(scripted(x, ei, ex).numpy(), ref, atol=1e-7)


@pytest.mark.skipif(not (WEIGHTS / "confidence_v1.npz").is_file(), reason="no shipped confidence weights")
def test_shipped_weights_golden_outputs():
    from prago_cli.networks.weights import sha256

    info = json.loads((WEIGHTS / "confidence_v1.json").read_text())
    assert sha256(WEIGHTS / "confidence_v1.npz") == info["sha256"]["confidence_v1.npz"]
    params = load_params(WEIGHTS / "confidence_v1.npz")
    a = params.arrays
    rng = np.random.default_rng(7)  # lab.confidence_train.golden_inputs, without torch
    x = (a["mean_x"] + a["std_x"] * rng.normal(size=(4, NODE_FEATURES))).astype(np.float32)
    ei = np.array([[0, 1], [0, 2], [1, 2], [2, 3]], dtype=np.int64)
    ex = (a["mean_e"] + a["std_e"] * rng.normal(size=(4, EDGE_FEATURES))).astype(np.float32)
    got = predict(params, ConfidenceInputs(x, ei, ex))
    assert np.allclose(got, info["golden_output"], atol=2e-6)
    torch = pytest.importorskip("torch")
    module = torch.jit.load(str(WEIGHTS / "confidence_v1.pt"))
    with torch.no_grad():
        ref = module(torch.from_numpy(x), torch.from_numpy(ei), torch.from_numpy(ex)).numpy()
    assert np.allclose(got, ref, atol=1e-6)


@pytest.mark.skipif(not (WEIGHTS / "confidence_v1.npz").is_file(), reason="no shipped confidence weights")
def test_prago_run_writes_confidences_without_importing_torch(tmp_path):
    import subprocess
    import sys

    example = Path(__file__).resolve().parents[2] / "examples" / "tum_fr3_office"
    script = ("import sys\nfrom prago_cli.cli import main\ntry:\n    main([*sys.argv[1:]], standalone_mode=False)\nfinally:\n"
              "    print('TORCH' if 'torch' in sys.modules else 'NO_TORCH', file=sys.stderr)\n")
    args = [str(example / "images"), str(example / "boxes.json"), "--camera-model", "PINHOLE", "--camera-params", "535.4,539.2,320.1,247.6", "-q",
            "--no-refine", "--rotation-averaging", "irls"]
    proc = subprocess.run([sys.executable, "-c", script, "run", *args, "-o", str(tmp_path / "a")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "NO_TORCH" in proc.stderr  # the classical path with the confidence: numpy only
    summary = json.loads((tmp_path / "a" / "prago_run.json").read_text())
    confs = {n: v["confidence"] for n, v in summary["images"].items() if v["model"] is not None}
    assert len(confs) == summary["num_registered"] == 8 and all(0.0 <= c <= 1.0 for c in confs.values())
    assert summary["stats"]["networks"]["confidence"] is True and "confidence" in summary["timings_s"]
    proc = subprocess.run([sys.executable, "-m", "prago_cli", "run", *args, "-o", str(tmp_path / "b"), "--set", "networks.confidence=off"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    off = json.loads((tmp_path / "b" / "prago_run.json").read_text())
    assert all("confidence" not in v for v in off["images"].values()) and off["stats"]["networks"]["confidence"] is False
    for f in ("cameras.bin", "images.bin", "points3D.bin"):  # the confidence changes no pose
        assert (tmp_path / "a" / "0" / f).read_bytes() == (tmp_path / "b" / "0" / f).read_bytes()


@pytest.mark.skipif(not (WEIGHTS / "confidence_v1.npz").is_file(), reason="no shipped confidence weights")
def test_shipped_weights_clamp_a_large_component_to_the_training_range():
    """Trained on graphs of 5-30 images: a 60-camera component's size input is clamped to the largest trained (30 cameras)."""
    params = load_params(WEIGHTS / "confidence_v1.npz")
    a = params.arrays
    assert {"lo_x", "hi_x", "lo_e", "hi_e"} <= set(a) and abs(a["hi_x"][11] - 30 / 30) < 1e-6
    rng = np.random.default_rng(3)
    x = np.clip(a["mean_x"] + 0.3 * a["std_x"] * rng.normal(size=(4, NODE_FEATURES)), a["lo_x"], a["hi_x"])
    ei = np.array([[0, 1], [0, 2], [1, 2], [2, 3]], dtype=np.int64)
    ex = np.clip(a["mean_e"] + 0.3 * a["std_e"] * rng.normal(size=(4, EDGE_FEATURES)), a["lo_e"], a["hi_e"]).astype(np.float32)
    big, most = x.copy(), x.copy()  # most: the largest trained component
    big[:, 11], most[:, 11] = 60 / 30, 30 / 30
    p_big = predict(params, ConfidenceInputs(big.astype(np.float32), ei, ex))
    p_most = predict(params, ConfidenceInputs(most.astype(np.float32), ei, ex))
    assert np.allclose(p_big, p_most, atol=1e-7) and p_big.min() > 1e-3


def test_weights_for_other_inputs_are_refused(tmp_path):
    """Weights trained before the inputs changed (25 node inputs) are refused with a message that says so."""
    with np.load(WEIGHTS / "confidence_v1.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["mean_x"] = arrays["mean_x"][:25]
    np.savez(tmp_path / "old.npz", **arrays)
    with pytest.raises(ValueError, match=f"weights for 25 node and {EDGE_FEATURES} edge inputs, this code computes {NODE_FEATURES}"):
        load_params(tmp_path / "old.npz")

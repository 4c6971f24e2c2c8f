"""``prago train-confidence``'s training: Platt scaling on out-of-fold logits, the linear member and its blend,
ensembles, determinism."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from prago_cli.lab.confidence_train import (ConfidenceTrainConfig, Sample, calibration_split, choose_blend, export_arrays,  # noqa: E402
                                            fit_linear, fit_platt, leave_one_scene_out, linear_logits, train)
from prago_cli.stages.confidence import EDGE_FEATURES, NODE_FEATURES, ConfidenceInputs, ConfidenceParams, predict  # noqa: E402


def test_platt_scaling_recovers_a_known_link():
    rng = np.random.default_rng(0)
    z = rng.normal(scale=3.0, size=20000)
    y = rng.random(z.shape) < 1.0 / (1.0 + np.exp(-(0.5 * z + 1.0)))
    a, b = fit_platt(z, y)
    assert abs(a - 0.5) < 0.05 and abs(b - 1.0) < 0.08
    a2, b2 = fit_platt(z, y)
    assert (a, b) == (a2, b2)


def _samples(scenes=("a", "b", "c", "d"), per=12, seed=0):
    """Graphs of 5 cameras whose label follows node feature 0 (noisily), per scene a different offset."""
    rng = np.random.default_rng(seed)
    out = []
    ei = np.array([[0, 1], [0, 2], [1, 2], [2, 3], [3, 4]], dtype=np.int64)
    for k, sc in enumerate(scenes):
        for g in range(per):
            x = rng.normal(size=(5, NODE_FEATURES)).astype(np.float32)
            e = rng.normal(size=(len(ei), EDGE_FEATURES)).astype(np.float32)
            y = (x[:, 0] + 0.3 * k + rng.normal(scale=0.5, size=5) > 0).astype(np.float32)
            out.append(Sample(sc, f"{sc}{g}", x, ei, e, y, np.where(y > 0, 1.0, 10.0)))
    return out


def test_calibrated_ensemble_training_is_deterministic_and_exported():
    samples = _samples()
    cfg = ConfidenceTrainConfig(hidden=4, rounds=1, epochs=3, batch_graphs=8, members=2, calibration_folds=2)
    assert calibration_split(samples, cfg) == [["a", "c"], ["b", "d"]]
    net = train(samples, cfg)
    assert float(net.cal_a) != 1.0 or float(net.cal_b) != 0.0
    arrays = export_arrays(net)
    assert "cal_a" in arrays and "m1.w_in" in arrays
    again = export_arrays(train(samples, cfg))
    assert arrays.keys() == again.keys() and all(np.array_equal(arrays[k], again[k]) for k in arrays)
    s = samples[0]
    with torch.no_grad():
        ref = net(torch.from_numpy(s.node_x), torch.from_numpy(s.edge_index), torch.from_numpy(s.edge_x)).numpy()
    got = predict(ConfidenceParams(arrays), ConfidenceInputs(s.node_x, s.edge_index, s.edge_x))
    assert np.allclose(got, ref, atol=1e-6)


def test_leave_one_scene_out_never_trains_on_the_held_out_group():
    samples = _samples(scenes=("a", "b", "dinoRing", "dino"), per=4)
    cfg = ConfidenceTrainConfig(hidden=4, rounds=1, epochs=1, batch_graphs=8)
    seen = []
    folds = leave_one_scene_out(samples, cfg, log=seen.append)
    assert sorted(folds) == ["a", "b", "dino"]  # dinoRing is held out with dino
    test_s, pred = folds["dino"]
    assert {s.scene for s in test_s} == {"dino", "dinoRing"} and len(pred) == sum(len(s.label) for s in test_s)
    assert any("fold dino: 8 training models, 8 held out" in m for m in seen)


def test_linear_member_recovers_a_known_logistic_regression():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(4000, NODE_FEATURES)).astype(np.float32)
    w_true = np.zeros(NODE_FEATURES)
    w_true[[0, 3]] = [2.0, -1.0]
    y = (rng.random(len(x)) < 1.0 / (1.0 + np.exp(-(x @ w_true + 0.5)))).astype(np.float32)
    s = Sample("a", "g", x, np.zeros((0, 2), np.int64), np.zeros((0, EDGE_FEATURES), np.float32), y, np.where(y > 0, 1.0, 10.0))
    mean, std = np.zeros(NODE_FEATURES), np.ones(NODE_FEATURES)
    w, b = fit_linear([s], 1e-6, mean, std)
    assert np.abs(w - w_true).max() < 0.2 and abs(b - 0.5) < 0.15
    assert np.allclose(linear_logits([s], w, b, mean, std), x @ w + b)
    w2, b2 = fit_linear([s], 1e-6, mean, std)
    assert np.array_equal(w, w2) and b == b2
    w3, _ = fit_linear([s], 1.0, mean, std)  # the penalty shrinks the weights
    assert np.abs(w3).sum() < 0.5 * np.abs(w).sum()


def test_blend_goes_to_the_member_whose_logits_are_right():
    rng = np.random.default_rng(2)
    truth = [rng.normal(scale=2.0, size=3000) for _ in range(3)]
    y = [(rng.random(t.shape) < 1.0 / (1.0 + np.exp(-t))).astype(float) for t in truth]
    noise = [rng.normal(scale=2.0, size=t.shape) for t in truth]
    assert choose_blend(truth, noise, y) == 1.0
    assert choose_blend(noise, truth, y) == 0.0
    over = [3.0 * t for t in truth]  # both rank alike; the overconfident one gets the smaller share
    assert choose_blend(over, truth, y) < 0.5 < choose_blend(truth, over, y)


def test_linear_member_is_trained_blended_and_exported():
    samples = _samples()
    cfg = ConfidenceTrainConfig(hidden=4, rounds=1, epochs=3, batch_graphs=8, members=2, calibration_folds=2, linear_l2=1e-3,
                                platt=False)
    seen = []
    net = train(samples, cfg, log=seen.append)
    blend = float(net.blend)
    assert any(f"linear member: blend {blend:.1f}" in m for m in seen)
    assert float(net.cal_a) == 1.0 and float(net.cal_b) == 0.0  # no Platt scaling asked for
    if blend == 1.0:
        pytest.skip("the blend kept the network alone on this toy data")
    arrays = export_arrays(net)
    assert {"lin_w", "lin_b", "lin_mean", "lin_std", "blend"} <= set(arrays)
    again = export_arrays(train(samples, cfg))
    assert arrays.keys() == again.keys() and all(np.array_equal(arrays[k], again[k]) for k in arrays)
    s = samples[0]
    x, ei, ex = (torch.from_numpy(a) for a in (s.node_x, s.edge_index, s.edge_x))
    with torch.no_grad():
        ref = net(x, ei, ex).numpy()
        net_only = torch.sigmoid(sum(m.logits(x, ei, ex) for m in net.members) / 2.0).numpy()
        scripted = torch.jit.script(net)(x, ei, ex).numpy()
    assert not np.allclose(ref, net_only, atol=1e-4)  # the linear member counts
    assert np.allclose(scripted, ref, atol=1e-7)
    got = predict(ConfidenceParams(arrays), ConfidenceInputs(s.node_x, s.edge_index, s.edge_x))
    assert np.allclose(got, ref, atol=1e-6)


def test_linear_member_needs_folds_to_choose_its_blend():
    with pytest.raises(ValueError, match="calibration_folds"):
        train(_samples(per=2), ConfidenceTrainConfig(hidden=4, rounds=1, epochs=1, linear_l2=1e-3))


def test_inputs_outside_the_training_range_are_clamped_to_it():
    """A 30-image component's size and degrees lie far outside 8-image training graphs: the trained model clamps every
    input to the training extremes, in torch, TorchScript and numpy alike."""
    from prago_cli.lab.confidence_train import input_ranges

    samples = _samples()
    cfg = ConfidenceTrainConfig(hidden=4, rounds=1, epochs=2, batch_graphs=8, members=1, calibration_folds=2, linear_l2=1e-3)
    net = train(samples, cfg)
    lo_x, hi_x, lo_e, hi_e = input_ranges(samples)
    assert np.array_equal(net.lo_x.numpy(), lo_x.astype(np.float32)) and np.array_equal(net.hi_e.numpy(), hi_e.astype(np.float32))
    arrays = export_arrays(net)
    assert {"lo_x", "hi_x", "lo_e", "hi_e"} <= set(arrays)
    s = samples[0]
    far_x = s.node_x.copy()
    far_x[:, 11] = 1e3  # far above the range: the same as at its top
    far_e = s.edge_x.copy()
    far_e[:, 0] = -1e3
    at_x, at_e = s.node_x.copy(), s.edge_x.copy()
    at_x[:, 11], at_e[:, 0] = hi_x[11], lo_e[0]
    params = ConfidenceParams(arrays)
    got_far = predict(params, ConfidenceInputs(far_x, s.edge_index, far_e))
    got_at = predict(params, ConfidenceInputs(at_x.astype(np.float32), s.edge_index, at_e.astype(np.float32)))
    assert np.allclose(got_far, got_at, atol=1e-7)
    with torch.no_grad():
        ref = net(torch.from_numpy(far_x), torch.from_numpy(s.edge_index), torch.from_numpy(far_e)).numpy()
        scripted = torch.jit.script(net)(torch.from_numpy(far_x), torch.from_numpy(s.edge_index), torch.from_numpy(far_e)).numpy()
    assert np.allclose(got_far, ref, atol=1e-6) and np.allclose(scripted, ref, atol=1e-7)
    # without the ranges (older weights) nothing is clamped
    old = {k: v for k, v in arrays.items() if k not in ("lo_x", "hi_x", "lo_e", "hi_e")}
    assert not np.allclose(predict(ConfidenceParams(old), ConfidenceInputs(far_x, s.edge_index, far_e)), got_far, atol=1e-4)


def test_held_out_cameras_are_split_by_graph_size():
    from prago_cli.lab.confidence_train import _by_size

    samples = _samples(per=2)
    for k, s in enumerate(samples):
        s.graph_size = 5 if k % 2 else 8
    pred = np.arange(sum(len(s.label) for s in samples), dtype=float)
    parts = _by_size(samples, pred)
    assert sorted(parts) == [5, 8]
    assert list(parts[8][0]) == [p for k, s in enumerate(samples) for p in pred[5 * k : 5 * k + 5] if k % 2 == 0]
    assert all(len(p) == len(y) == 20 for p, y in parts.values())

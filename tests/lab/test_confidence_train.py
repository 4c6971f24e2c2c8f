"""``prago train-confidence``'s training: Platt scaling on out-of-fold logits, ensembles, determinism."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from prago_cli.lab.confidence_train import (ConfidenceTrainConfig, Sample, calibration_split, export_arrays, fit_platt,  # noqa: E402
                                            leave_one_scene_out, train)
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

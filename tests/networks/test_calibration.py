"""The keep gate's threshold is chosen on validation graphs under the documented constraints."""

import numpy as np
import torch

from prago_cli.lab.posernet_json import write_posernet_json
from prago_cli.lab.data import load_samples, make_batch
from prago_cli.networks.refine import RefineNet
from prago_cli.lab.train import calibrate_keep_threshold
from prago_cli.lab.synth.graphs import SynthConfig, generate_graphs


def test_calibration_respects_its_constraints_and_sets_the_module(tmp_path):
    path = tmp_path / "val.json"
    write_posernet_json(path, {"test": generate_graphs(4, seed=3, split="test", cfg=SynthConfig(), workers=1)})
    samples = load_samples(path, "test")
    assert samples
    torch.manual_seed(0)
    net = RefineNet(hidden=16).eval()
    out = calibrate_keep_threshold(net, samples)
    assert net.keep_threshold == out["keep_threshold"]
    assert len(out["grid"]) == 25 and out["num_edges"] == sum(len(s.graph.pair_index) for s in samples)
    if out["chosen"] is not None:
        ch = out["chosen"]
        assert ch["accurate_worsened_pct"] <= 1.0 and ch["median_deg"] <= out["input_median_deg"] + 1e-9
        assert all(ch["mean_deg"] <= g["mean_deg"] for g in out["grid"]
                   if g["accurate_worsened_pct"] <= 1.0 and g["median_deg"] <= out["input_median_deg"] + 1e-9)
    else:
        assert out["keep_threshold"] == -1e9
    # a threshold below every logit keeps every input pose exactly
    net.keep_threshold = -1e9
    b = make_batch(samples)
    with torch.no_grad():
        pose, _ = net(*b.refine)
    np.testing.assert_array_equal(pose.numpy(), b.refine[2].numpy())

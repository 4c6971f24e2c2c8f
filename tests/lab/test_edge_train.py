"""``prago train-edges``: the pairs it reads from a graphs file are the runtime's, and training is deterministic
and exported so that the numpy stage gives the TorchScript module's answers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from click.testing import CliRunner  # noqa: E402

from prago_cli.cli.app import main  # noqa: E402
from prago_cli.lab.edge_train import EdgeTrainConfig, PairSamples, graph_pairs, leave_one_scene_out, load_pair_samples, train  # noqa: E402
from prago_cli.stages.edge_reliability import PAIR_FEATURES, load_params, pair_features, predict  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "tum_fr3_office"


@pytest.fixture(scope="module")
def graphs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("edges")
    res = CliRunner().invoke(main, ["graphs", str(EXAMPLE), "--num-graphs", "3", "--size", "6", "-o", str(tmp / "g.json"),
                                    "--cache", str(tmp / "cache"), "-q", "--workers", "1"])
    assert res.exit_code == 0, res.output
    return tmp


def test_the_file_holds_the_pairs_the_runtime_judges(graphs):
    """The pairs and inputs read from the graphs file are those ``pair_features`` computes on the run's evidence
    (within the file's rounding of rotations and angles)."""
    from prago_cli.config import RunConfig
    from prago_cli.lab.posernet_json import iter_posernet_json
    from prago_cli.lab.real_graphs import EvidenceCache, GraphsConfig, load_scene

    scene = load_scene(EXAMPLE)
    cache = EvidenceCache(scene, GraphsConfig(sizes=(6,)).run_config(), graphs / "cache")
    assert isinstance(cache.cfg, RunConfig) and cache.pairs
    for _, _, g in iter_posernet_json(graphs / "g.json"):
        names = [c.image_path.split("/", 1)[1] for c in g.cameras]
        subset = tuple(next(k for k, im in enumerate(scene.images) if im.name == nm) for nm in names)
        keys, x = pair_features(len(subset), cache.evidence(subset).pairs)
        idx, R, sup, err = graph_pairs(g)
        assert [tuple(p) for p in idx.tolist()] == keys and len(err) == len(keys) and (err >= 0).all()
        from prago_cli.stages.edge_reliability import features_from_arrays

        assert np.allclose(features_from_arrays(len(subset), idx, R, sup), x, atol=5e-3)


def test_train_edges_is_deterministic_and_the_stage_gives_the_module_answers(graphs, tmp_path):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"hidden": 8, "epochs": 3, "members": 2, "threshold": 0.5, "commands": ["prago train-edges g.json -o w"]}))
    outs = []
    for name in ("a", "b"):
        res = CliRunner().invoke(main, ["train-edges", str(graphs / "g.json"), "--config", str(cfg), "--no-loso", "-o", str(tmp_path / name), "-q"])
        assert res.exit_code == 0, res.output
        outs.append(json.loads(res.stdout))
    assert (tmp_path / "a" / "edge_reliability_v1.npz").read_bytes() == (tmp_path / "b" / "edge_reliability_v1.npz").read_bytes()
    assert outs[0]["golden_output"] == outs[1]["golden_output"] and outs[0]["data"]["num_pairs"] > 0
    card = (tmp_path / "a" / "EDGES.md").read_text()
    assert "non-commercial" in card and "prago train-edges g.json -o w" in card
    params = load_params(tmp_path / "a" / "edge_reliability_v1.npz")
    x = np.concatenate([s.x for s in load_pair_samples(graphs / "g.json")])
    module = torch.jit.load(str(tmp_path / "a" / "edge_reliability_v1.pt"))
    with torch.no_grad():
        ref = module(torch.from_numpy(x)).numpy()
    assert np.allclose(predict(params, x), ref, atol=1e-6)
    # two files are pooled: the same file twice gives twice the pairs
    res = CliRunner().invoke(main, ["train-edges", str(graphs / "g.json"), str(graphs / "g.json"), "--config", str(cfg), "--no-loso",
                                    "-o", str(tmp_path / "c"), "-q"])
    assert res.exit_code == 0, res.output
    two = json.loads(res.stdout)["data"]
    assert two["num_pairs"] == 2 * outs[0]["data"]["num_pairs"] and two["graphs_file"] == "g.json`, `g.json"


def test_train_edges_refuses_a_bad_config(graphs, tmp_path):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"no_such_field": 1}))
    res = CliRunner().invoke(main, ["train-edges", str(graphs / "g.json"), "--config", str(cfg), "-o", str(tmp_path / "w"), "-q"])
    assert res.exit_code != 0 and not (tmp_path / "w" / "edge_reliability_v1.npz").exists()


def _samples(scenes=("a", "b", "c"), per=4, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for k, sc in enumerate(scenes):
        for _ in range(per):
            x = rng.normal(size=(20, PAIR_FEATURES)).astype(np.float32)
            err = np.where(x[:, 0] + 0.2 * k > 0, 1.0, 30.0)
            out.append(PairSamples(sc, x, err))
    return out


def test_leave_one_scene_out_never_trains_on_the_held_out_group():
    samples = _samples(("a", "b", "c"))
    cfg = EdgeTrainConfig(hidden=4, epochs=2, members=1, groups={"c": "b"})
    folds = leave_one_scene_out(samples, cfg)
    assert sorted(folds) == ["a", "b"]
    test_b, net_b = folds["b"]
    assert {s.scene for s in test_b} == {"b", "c"}
    # the fold's model is the one trained on "a" alone
    ref = train([s for s in samples if s.scene == "a"], cfg)
    with torch.no_grad():
        x = torch.from_numpy(samples[0].x)
        assert torch.equal(net_b(x), ref(x))

"""``prago train-edges``: the edge-reliability network, trained on real graphs from ``prago graphs``.

Data: every pair of every graph that has a 5-point pose and a status the view graph may use (``ok`` or
``few_inliers``), with the inputs :func:`prago_cli.stages.edge_reliability.features_from_arrays` computes from
the pair's support and the graph's rotation triangles; label ``relative rotation error < 5 deg`` against the
ground truth. The inputs depend on the two-view results only, never on the run's averaging, so the weights do
not depend on the weights ``prago graphs`` ran with.

Training: binary cross-entropy, Adam, a fixed number of epochs over shuffled batches of pairs, one CPU thread,
seeded members, so the weights are a function of the graphs file and the config. Leave-one-scene-out
(:func:`leave_one_scene_out`) trains one ensemble per held-out scene group on the others.

The ensemble (:class:`EdgeEnsemble`) is exported as TorchScript (``edge_reliability_v1.pt``, the golden
reference) and as numpy arrays (``edge_reliability_v1.npz``), which
:func:`prago_cli.stages.edge_reliability.predict` evaluates at run time without torch.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from prago_cli.stages.edge_reliability import PAIR_FEATURES, USABLE_STATUSES, features_from_arrays

ROT_OK_DEG = 5.0
STEM = "edge_reliability_v1"


@dataclass(frozen=True)
class EdgeTrainConfig:
    hidden: int = 32
    epochs: int = 40
    batch_pairs: int = 256
    lr: float = 3e-3
    weight_decay: float = 1e-3
    seed: int = 0
    members: int = 3  # seeds seed, seed + 1, ...; their logits averaged
    # scene groups that must stay on one side of a split (dinoRing's views are near-duplicates of dino's)
    groups: dict[str, str] = field(default_factory=lambda: {"dinoRing": "dino"})


@dataclass
class PairSamples:
    scene: str
    x: np.ndarray  # (E, PAIR_FEATURES) float32
    rot_err_deg: np.ndarray  # (E,)

    @property
    def label(self) -> np.ndarray:
        return (self.rot_err_deg < ROT_OK_DEG).astype(np.float32)


def graph_pairs(g) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One :class:`~prago_cli.lab.posernet_json.PoserGraph`'s judged pairs: ((E, 2) indices, (E, 3, 3) 5-point
    rotations, (E, 5) support as :func:`features_from_arrays` takes it, (E,) rotation errors in degrees)."""
    from prago_cli.geometry.rotations import angle_between

    rows = [e for e in g.edges if "feature_5pt" in e.estimates and e.status.get("feature_5pt") in USABLE_STATUSES]
    rows.sort(key=lambda e: (e.i, e.j))
    idx = np.array([[e.i, e.j] for e in rows], dtype=np.int64).reshape(-1, 2)
    R = np.array([e.estimates["feature_5pt"].R for e in rows], dtype=np.float64).reshape(-1, 3, 3)
    sup = np.array([[e.support["num_inliers"], e.support["num_keypoints"], e.support["num_matches"], e.support["num_matched_boxes"],
                     e.support["median_tri_angle_deg"]] for e in rows], dtype=np.float64).reshape(-1, 5)
    err = np.array([float(np.degrees(angle_between(e.estimates["feature_5pt"].R, e.ground_truth.R))) for e in rows], dtype=np.float64)
    return idx, R, sup, err


def load_pair_samples(path: Path, splits=None) -> list[PairSamples]:
    """One :class:`PairSamples` per graph with judged pairs."""
    from prago_cli.lab.posernet_json import iter_posernet_json

    out = []
    for _split, _k, g in iter_posernet_json(Path(path), splits):
        idx, R, sup, err = graph_pairs(g)
        if len(idx):
            out.append(PairSamples(g.meta.get("scene", "?"), features_from_arrays(g.num_cameras, idx, R, sup), err))
    return out


class EdgeNet(nn.Module):
    """P(relative rotation error < 5 deg) of a pair.

    forward(x (E, PAIR_FEATURES) float32) -> (E,) float32 (:func:`features_from_arrays`' inputs)."""

    def __init__(self, hidden: int):
        super().__init__()
        self.l0 = nn.Linear(PAIR_FEATURES, hidden)
        self.l1 = nn.Linear(hidden, hidden)
        self.l2 = nn.Linear(hidden, 1)

    def logits(self, z: torch.Tensor) -> torch.Tensor:
        return self.l2(torch.relu(self.l1(torch.relu(self.l0(z))))).squeeze(1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(z))


class EdgeEnsemble(nn.Module):
    """The exported model: inputs scaled by ``mean`` and ``std``, the members' logits averaged, a sigmoid.

    forward(x (E, PAIR_FEATURES) float32) -> (E,) float32."""

    def __init__(self, members: list[EdgeNet], mean: np.ndarray, std: np.ndarray):
        super().__init__()
        self.members = nn.ModuleList(members)
        self.register_buffer("mean", torch.as_tensor(np.asarray(mean, np.float32)))
        self.register_buffer("std", torch.as_tensor(np.asarray(std, np.float32)))

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        z = (x - self.mean) / self.std
        out = torch.zeros(x.shape[0], dtype=x.dtype)
        for m in self.members:
            out = out + m.logits(z)
        return out / float(len(self.members))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(x))


def _stats(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = x.astype(np.float64)
    sd = x.std(0)
    return x.mean(0), np.where(sd > 1e-6, sd, 1.0)


def train(samples: list[PairSamples], cfg: EdgeTrainConfig, log: Callable[[str], None] | None = None) -> EdgeEnsemble:
    """A trained :class:`EdgeEnsemble` (eval mode) on the pairs of ``samples``."""
    torch.set_num_threads(1)
    x = np.concatenate([s.x for s in samples])
    y = np.concatenate([s.label for s in samples])
    mean, std = _stats(x)
    z = torch.from_numpy(((x - mean) / std).astype(np.float32))
    yt = torch.from_numpy(y)
    members = []
    for k in range(cfg.members):
        seed = cfg.seed + k
        torch.manual_seed(seed)
        net = EdgeNet(cfg.hidden)
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        rng = np.random.default_rng(seed)
        loss_fn = nn.BCEWithLogitsLoss()
        for epoch in range(cfg.epochs):
            order = torch.from_numpy(rng.permutation(len(y)))
            total = 0.0
            for b in range(0, len(order), cfg.batch_pairs):
                i = order[b : b + cfg.batch_pairs]
                opt.zero_grad()
                loss = loss_fn(net.logits(z[i]), yt[i])
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(i)
            if log and (epoch + 1) % 10 == 0:
                log(f"seed {seed} epoch {epoch + 1}/{cfg.epochs}: loss {total / max(len(y), 1):.4f}")
        members.append(net.eval())
    return EdgeEnsemble(members, mean, std).eval()


def predict_samples(net: EdgeEnsemble, samples: list[PairSamples]) -> np.ndarray:
    with torch.no_grad():
        out = [net(torch.from_numpy(s.x)).numpy().astype(np.float64) for s in samples]
    return np.concatenate(out) if out else np.zeros(0)


def export_arrays(net: EdgeEnsemble) -> dict[str, np.ndarray]:
    """The ensemble as :class:`prago_cli.stages.edge_reliability.ReliabilityParams` arrays (``x @ w + b``)."""
    out: dict[str, np.ndarray] = {"mean": net.mean.numpy().astype(np.float64), "std": net.std.numpy().astype(np.float64)}
    for k, m in enumerate(net.members):
        sd = {key: v.detach().numpy().astype(np.float64) for key, v in m.state_dict().items()}
        p = f"m{k}."
        out.update({p + "w0": sd["l0.weight"].T, p + "b0": sd["l0.bias"], p + "w1": sd["l1.weight"].T, p + "b1": sd["l1.bias"],
                    p + "w2": sd["l2.weight"][0], p + "b2": sd["l2.bias"][0]})
    return out


def group_of(scene: str, cfg: EdgeTrainConfig) -> str:
    return cfg.groups.get(scene, scene)


def leave_one_scene_out(samples: list[PairSamples], cfg: EdgeTrainConfig, log=None) -> dict[str, tuple[list[PairSamples], EdgeEnsemble]]:
    """Per scene group: its samples and an ensemble trained on every other group."""
    out = {}
    for grp in sorted({group_of(s.scene, cfg) for s in samples}):
        train_s = [s for s in samples if group_of(s.scene, cfg) != grp]
        test_s = [s for s in samples if group_of(s.scene, cfg) == grp]
        if log:
            log(f"fold {grp}: {sum(len(s.x) for s in train_s)} training pairs, {sum(len(s.x) for s in test_s)} held out")
        out[grp] = (test_s, train(train_s, cfg))
    return out


def metrics(scores: np.ndarray, labels: np.ndarray, threshold: float) -> dict:
    """AUROC and, at ``threshold``, the share of pairs under it (key ``dropped``), of those the wrong share
    (``dropped_wrong``), and of the right pairs the share under it (``right_dropped``)."""
    from prago_cli.evaluation import auroc

    s, y = np.asarray(scores, float), np.asarray(labels, float) > 0.5
    drop = s < threshold
    return {"num_pairs": int(len(s)), "num_right": int(y.sum()), "auroc": auroc(s, y),
            "dropped": float(drop.mean()) if len(s) else 0.0,
            "dropped_wrong": float((~y[drop]).mean()) if drop.any() else None,
            "right_dropped": float(drop[y].mean()) if y.any() else None}


def golden_inputs(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """The golden test's fixed input: 4 pairs drawn (seed 7) around the weights' own feature means."""
    rng = np.random.default_rng(7)
    return (arrays["mean"] + arrays["std"] * rng.normal(size=(4, PAIR_FEATURES))).astype(np.float32)


def export(net: EdgeEnsemble, out_dir: Path, cfg: EdgeTrainConfig, extra: dict | None = None) -> dict:
    """``edge_reliability_v1.pt`` (TorchScript), ``.npz`` and ``.json`` (config, metrics, golden output, sha256)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.jit.script(net).save(str(out_dir / f"{STEM}.pt"))
    arrays = export_arrays(net)
    npz = out_dir / f"{STEM}.npz"
    with open(npz, "wb") as f:
        np.savez(f, **arrays)
    with torch.no_grad():
        golden = [round(float(v), 6) for v in net(torch.from_numpy(golden_inputs(arrays)))]
    info = {"format": "prago-edge-reliability/1", "config": asdict(cfg), **(extra or {}), "golden_output": golden,
            "sha256": {npz.name: hashlib.sha256(npz.read_bytes()).hexdigest()}}
    (out_dir / f"{STEM}.json").write_text(json.dumps(info, indent=1) + "\n")
    return info


def train_and_evaluate(graphs, out_dir: Path, cfg: EdgeTrainConfig, dev_graphs: Path | None = None, threshold: float = 0.5,
                       loso: bool = True, log: Callable[[str], None] | None = None, commands: list[str] | None = None) -> dict:
    """Leave-one-scene-out metrics on ``graphs`` (one file or several, pooled in the order given), the final ensemble
    trained on all of them, its metrics on ``dev_graphs``, exported to ``out_dir`` with its card (``EDGES.md``)."""
    from prago_cli.lab.confidence_train import files_label, graphs_files

    files = graphs_files(graphs)
    samples = [s for f in files for s in load_pair_samples(f)]
    if not samples:
        from prago_cli.errors import InputError

        raise InputError("no graph with a judged pair (a 5-point pose, status ok or few_inliers)", path=files[0])
    result: dict = {"commands": list(commands or []), "threshold": threshold,
                    "data": {"graphs_file": files_label(files), "num_graphs": len(samples), "num_pairs": int(sum(len(s.x) for s in samples)),
                             "scenes": sorted({s.scene for s in samples})}}
    if loso:
        per, pooled_p, pooled_y = {}, [], []
        for grp, (test_s, net) in leave_one_scene_out(samples, cfg, log).items():
            p = predict_samples(net, test_s)
            y = np.concatenate([s.label for s in test_s])
            for sc in sorted({s.scene for s in test_s}):
                m = np.concatenate([np.full(len(s.x), s.scene == sc) for s in test_s])
                per[sc] = metrics(p[m], y[m], threshold)
            pooled_p.append(p)
            pooled_y.append(y)
        result["leave_one_scene_out"] = {"per_scene": per, "pooled": metrics(np.concatenate(pooled_p), np.concatenate(pooled_y), threshold)}
    net = train(samples, cfg, log)
    if dev_graphs is not None:
        dev = load_pair_samples(dev_graphs)
        per = {sc: metrics(predict_samples(net, [s for s in dev if s.scene == sc]), np.concatenate([s.label for s in dev if s.scene == sc]), threshold)
               for sc in sorted({s.scene for s in dev})}
        result["dev_graphs"] = {"file": Path(dev_graphs).name, "per_scene": per}
    info = export(net, out_dir, cfg, result)
    (Path(out_dir) / "EDGES.md").write_text(card(info))
    return info


def _rows(rows: dict[str, dict], threshold: float) -> list[str]:
    out = [f"| pairs of | pairs | right (< 5 deg) | AUROC | under {threshold} | of those, wrong | of the right, under {threshold} |",
           "|---|---:|---:|---:|---:|---:|---:|"]
    f = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    for name, m in rows.items():
        out.append(f"| {name} | {m['num_pairs']} | {100.0 * m['num_right'] / max(m['num_pairs'], 1):.1f} % | {f(m['auroc'])} | "
                   f"{100 * m['dropped']:.1f} % | {f(m['dropped_wrong'])} | {f(m['right_dropped'])} |")
    return out


def card(info: dict) -> str:
    """The weights card (markdown) of an export's ``edge_reliability_v1.json``."""
    from prago_cli.lab.confidence_train import card_files, card_head

    d = info["data"]
    lines = card_head("Edge-reliability weights (edge_reliability_v1)",
                      ["P(relative rotation error < 5 deg) for every pair with a 5-point pose, from its support and the rotation triangles",
                       "through it (`prago_cli.stages.edge_reliability`; numpy at run time, the `.pt` file is the TorchScript reference).",
                       f"Under `--set networks.edges=auto` (off by default), `prago run` weighs the pairs under {info['threshold']} "
                       "(`networks.edge_threshold`) by their probability in the rotation averaging (see `docs/networks.md`)."],
                      info, f"{d['num_graphs']} graphs, {d['num_pairs']} pairs", "prago train-edges GRAPHS -o weights")
    if "leave_one_scene_out" in info:
        lo = info["leave_one_scene_out"]
        lines += [f"## Leave-one-scene-out (each scene scored by an ensemble trained on the other groups; threshold {info['threshold']})", "",
                  *_rows({**{f"{k} (held out)": v for k, v in lo["per_scene"].items()}, "pooled": lo["pooled"]}, info["threshold"]), ""]
    if "dev_graphs" in info:
        lines += ["## Dev sets (never trained on; graphs of their subsets.json, prago run's own runs)", "", *_rows(info["dev_graphs"]["per_scene"], info["threshold"]), ""]
    lines += card_files(info)
    return "\n".join(lines)


def config_from_json(raw: dict) -> tuple[EdgeTrainConfig, list[str], float]:
    """(the config, the card's commands, the threshold) of a config file's fields."""
    raw = dict(raw)
    commands = raw.pop("commands", [])
    threshold = float(raw.pop("threshold", 0.5))
    return replace(EdgeTrainConfig(), **raw), commands, threshold

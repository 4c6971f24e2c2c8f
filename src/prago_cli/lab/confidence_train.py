"""``prago train-confidence``: the per-camera confidence network, trained on real graphs from ``prago graphs``.

Data: every model of every graph's ``prago_meta.run`` (the run's own confidence inputs and each camera's
rotation error): one sample per registered camera, label ``rotation error < 5 deg``. Training: binary
cross-entropy, Adam, a fixed number of epochs, one CPU thread, batches of whole graphs in a seeded order,
so the weights are a function of the graphs file and the config. Leave-one-scene-out
(:func:`leave_one_scene_out`) trains one model per held-out scene group on the others.

The network (:class:`ConfidenceNet`) is exported as TorchScript (``confidence_v1.pt``, the golden
reference) and as numpy arrays (``confidence_v1.npz``), which :func:`prago_cli.stages.confidence.predict`
evaluates at run time without torch.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from prago_cli.stages.confidence import EDGE_FEATURES, NODE_FEATURES

ROT_OK_DEG = 5.0


@dataclass(frozen=True)
class ConfidenceTrainConfig:
    hidden: int = 32
    rounds: int = 2
    epochs: int = 60
    batch_graphs: int = 32
    lr: float = 3e-3
    weight_decay: float = 1e-4
    seed: int = 0
    members: int = 1  # an ensemble: members trained with seeds seed, seed + 1, ...; their logits averaged
    # Platt scaling of the ensemble's logit, fitted on out-of-fold logits: the training scene groups dealt into this
    # many folds, each predicted by a model trained on the others (0: none)
    calibration_folds: int = 0
    # a linear member: a logistic regression on the standardised node inputs (L2 penalty ``linear_l2``; 0: none),
    # blended with the networks' mean logit as ``blend * network + (1 - blend) * linear``. ``blend`` is chosen on
    # the out-of-fold logits of ``calibration_folds`` folds (the grid 0, 0.1, ..., 1; the lowest mean per-fold log
    # loss), so it needs ``calibration_folds`` >= 2. The network ranks cameras better inside a scene, the regression
    # carries its calibration to a new scene better (docs/benchmarks.md).
    linear_l2: float = 0.0
    # Platt scaling after the blend (with ``calibration_folds`` >= 2); without a linear member it is the only use
    # of the folds
    platt: bool = True
    # scene groups that must stay on one side of a split (dinoRing's views are near-duplicates of dino's)
    groups: dict[str, str] = field(default_factory=lambda: {"dinoRing": "dino"})


@dataclass
class Sample:
    scene: str
    graph: str
    node_x: np.ndarray  # (n, F) float32
    edge_index: np.ndarray  # (E, 2) int64
    edge_x: np.ndarray  # (E, G) float32
    label: np.ndarray  # (n,) float32, 1 = rotation error under 5 deg
    rot_err_deg: np.ndarray  # (n,)
    graph_size: int = 0  # images of the graph the model is from


def load_samples(path: Path, splits=None) -> list[Sample]:
    """One sample per model of every graph (cameras of models of one image carry no information: none)."""
    from prago_cli.lab.posernet_json import iter_posernet_json
    from prago_cli.lab.real_graphs import raw_from_json
    from prago_cli.stages.confidence import confidence_inputs

    out: list[Sample] = []
    for split, k, g in iter_posernet_json(Path(path), splits):
        run = g.meta.get("run")
        if not run:
            continue
        err = run["rot_err_deg"]
        for m in run["models"]:
            imgs = m["images"]
            e = np.array([err[i] for i in imgs], dtype=np.float64)
            if "raw" in m:  # the inputs recomputed by the current code from what the run recorded
                ci = confidence_inputs(**raw_from_json(m["raw"]))
                node_x, edge_index, edge_x = ci.node_x, ci.edge_index, ci.edge_x
            else:
                node_x, edge_index, edge_x = m["node_x"], m["edge_index"], m["edge_x"]
            out.append(Sample(g.meta.get("scene", "?"), f"{split}[{k}]", np.asarray(node_x, np.float32).reshape(len(imgs), NODE_FEATURES),
                              np.asarray(edge_index, np.int64).reshape(-1, 2), np.asarray(edge_x, np.float32).reshape(-1, EDGE_FEATURES),
                              (e < ROT_OK_DEG).astype(np.float32), e, g.num_cameras))
    return out


def graphs_files(graphs) -> list[Path]:
    """One graphs file or several (the training commands pool them, in the order given), as a list."""
    return [Path(graphs)] if isinstance(graphs, (str, Path)) else [Path(g) for g in graphs]


def files_label(files: list[Path]) -> str:
    """The files' names as the cards quote them: joined by a closing backtick, a comma and an opening one."""
    return "`, `".join(f.name for f in files)


def _by_size(samples: list[Sample], pred: np.ndarray) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per graph size: (predictions, labels) of ``samples``' cameras (``pred`` in their order)."""
    size = np.concatenate([np.full(len(s.label), s.graph_size) for s in samples])
    y = np.concatenate([s.label for s in samples])
    return {int(k): (pred[size == k], y[size == k]) for k in np.unique(size)}


def _torch():
    torch.set_num_threads(1)
    return torch


class ConfidenceNet(nn.Module):
    """Per-camera P(rotation error < 5 deg).

    forward(node_x (N, F) float32, edge_index (E, 2) int64 with i < j, edge_x (E, G) float32) -> (N,) float32,
    F = NODE_FEATURES, G = EDGE_FEATURES (:func:`prago_cli.stages.confidence.confidence_inputs`). Several
    graphs are one batch when their indices are offset (no edge between them)."""

    def __init__(self, hidden: int, rounds: int):
        super().__init__()
        self.inp = nn.Linear(NODE_FEATURES, hidden)
        self.msg = nn.ModuleList([nn.Linear(hidden + EDGE_FEATURES, hidden) for _ in range(rounds)])
        self.upd = nn.ModuleList([nn.Linear(2 * hidden, hidden) for _ in range(rounds)])
        self.out = nn.Linear(hidden, 1)
        self.register_buffer("mean_x", torch.zeros(NODE_FEATURES))
        self.register_buffer("std_x", torch.ones(NODE_FEATURES))
        self.register_buffer("mean_e", torch.zeros(EDGE_FEATURES))
        self.register_buffer("std_e", torch.ones(EDGE_FEATURES))

    def logits(self, node_x: torch.Tensor, edge_index: torch.Tensor, edge_x: torch.Tensor) -> torch.Tensor:
        x = (node_x - self.mean_x) / self.std_x
        e = (edge_x - self.mean_e) / self.std_e
        src = torch.cat([edge_index[:, 0], edge_index[:, 1]])
        dst = torch.cat([edge_index[:, 1], edge_index[:, 0]])
        ee = torch.cat([e, e], dim=0)
        n = x.shape[0]
        deg = torch.zeros(n, dtype=x.dtype).index_add_(0, dst, torch.ones(dst.shape[0], dtype=x.dtype)).clamp(min=1.0).unsqueeze(1)
        h = torch.relu(self.inp(x))
        for msg, upd in zip(self.msg, self.upd):
            m = torch.relu(msg(torch.cat([h[src], ee], dim=1)))
            agg = torch.zeros_like(h).index_add_(0, dst, m)
            h = torch.relu(upd(torch.cat([h, agg / deg], dim=1)))
        return self.out(h).squeeze(1)

    def forward(self, node_x: torch.Tensor, edge_index: torch.Tensor, edge_x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(node_x, edge_index, edge_x))


class ConfidenceEnsemble(nn.Module):
    """The exported model: the mean of its members' logits, blended with a linear member's logit
    (``blend * mean + (1 - blend) * linear``; ``blend`` 1 when there is none), then ``cal_a * logit + cal_b``,
    through a sigmoid.

    forward(node_x (N, F) float32, edge_index (E, 2) int64 with i < j, edge_x (E, G) float32) -> (N,) float32
    (the contract of :class:`ConfidenceNet`)."""

    def __init__(self, members: list[ConfidenceNet]):
        super().__init__()
        self.members = nn.ModuleList(members)
        self.register_buffer("cal_a", torch.ones(()))
        self.register_buffer("cal_b", torch.zeros(()))
        # the linear member: logit ((node_x - lin_mean) / lin_std) @ lin_w + lin_b, weighted 1 - blend
        self.register_buffer("lin_w", torch.zeros(NODE_FEATURES))
        self.register_buffer("lin_b", torch.zeros(()))
        self.register_buffer("lin_mean", torch.zeros(NODE_FEATURES))
        self.register_buffer("lin_std", torch.ones(NODE_FEATURES))
        self.register_buffer("blend", torch.ones(()))
        # the training inputs' range, per feature: inputs are clamped to it (a 30-image component's size and degrees
        # lie far outside what 8-image graphs teach, and both members would extrapolate; infinite: no clamp)
        self.register_buffer("lo_x", torch.full((NODE_FEATURES,), -float("inf")))
        self.register_buffer("hi_x", torch.full((NODE_FEATURES,), float("inf")))
        self.register_buffer("lo_e", torch.full((EDGE_FEATURES,), -float("inf")))
        self.register_buffer("hi_e", torch.full((EDGE_FEATURES,), float("inf")))

    def logits(self, node_x: torch.Tensor, edge_index: torch.Tensor, edge_x: torch.Tensor) -> torch.Tensor:
        node_x = torch.maximum(torch.minimum(node_x, self.hi_x), self.lo_x)
        edge_x = torch.maximum(torch.minimum(edge_x, self.hi_e), self.lo_e)
        out = torch.zeros(node_x.shape[0], dtype=node_x.dtype)
        for m in self.members:
            out = out + m.logits(node_x, edge_index, edge_x)
        z = out / float(len(self.members))
        lin = ((node_x - self.lin_mean) / self.lin_std) @ self.lin_w + self.lin_b
        z = self.blend * z + (1.0 - self.blend) * lin
        return self.cal_a * z + self.cal_b

    def forward(self, node_x: torch.Tensor, edge_index: torch.Tensor, edge_x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(node_x, edge_index, edge_x))


def make_net(cfg: ConfidenceTrainConfig, mean_x=None, std_x=None, mean_e=None, std_e=None) -> ConfidenceNet:
    torch.manual_seed(cfg.seed)
    net = ConfidenceNet(cfg.hidden, cfg.rounds)
    with torch.no_grad():
        for name, v in (("mean_x", mean_x), ("std_x", std_x), ("mean_e", mean_e), ("std_e", std_e)):
            if v is not None:
                getattr(net, name).copy_(torch.as_tensor(np.asarray(v, np.float32)))
    return net


def _batch(samples: list[Sample]):
    torch = _torch()
    offs = np.cumsum([0] + [len(s.node_x) for s in samples])
    x = torch.from_numpy(np.concatenate([s.node_x for s in samples]))
    ei = torch.from_numpy(np.concatenate([s.edge_index + o for s, o in zip(samples, offs)]).reshape(-1, 2))
    ex = torch.from_numpy(np.concatenate([s.edge_x for s in samples]).reshape(-1, EDGE_FEATURES))
    y = torch.from_numpy(np.concatenate([s.label for s in samples]))
    return x, ei, ex, y


def _stats(samples: list[Sample]):
    X = np.concatenate([s.node_x for s in samples]).astype(np.float64)
    Ex = np.concatenate([s.edge_x for s in samples]).astype(np.float64)
    sx, se = X.std(0), Ex.std(0)
    return X.mean(0), np.where(sx > 1e-6, sx, 1.0), Ex.mean(0), np.where(se > 1e-6, se, 1.0)


def _train_member(samples: list[Sample], cfg: ConfidenceTrainConfig, stats, log: Callable[[str], None] | None) -> ConfidenceNet:
    torch = _torch()
    net = make_net(cfg, *stats)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.seed)
    loss_fn = torch.nn.BCEWithLogitsLoss()
    for epoch in range(cfg.epochs):
        order = rng.permutation(len(samples))
        total = 0.0
        for b in range(0, len(order), cfg.batch_graphs):
            x, ei, ex, y = _batch([samples[k] for k in order[b : b + cfg.batch_graphs]])
            opt.zero_grad()
            loss = loss_fn(net.logits(x, ei, ex), y)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(y)
        if log and (epoch + 1) % 10 == 0:
            log(f"seed {cfg.seed} epoch {epoch + 1}/{cfg.epochs}: loss {total / max(sum(len(s.label) for s in samples), 1):.4f}")
    return net.eval()


def _train_ensemble(samples: list[Sample], cfg: ConfidenceTrainConfig, log: Callable[[str], None] | None) -> ConfidenceEnsemble:
    from dataclasses import replace

    stats = _stats(samples)
    members = [_train_member(samples, replace(cfg, seed=cfg.seed + k), stats, log) for k in range(cfg.members)]
    return ConfidenceEnsemble(members).eval()


def input_ranges(samples: list[Sample]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per feature, the smallest and largest node and edge inputs of ``samples``: ``(lo_x, hi_x, lo_e, hi_e)`` (edge
    bounds infinite where the samples hold no edge)."""
    X = np.concatenate([s.node_x for s in samples]).astype(np.float64)
    Ex = np.concatenate([s.edge_x for s in samples]).reshape(-1, EDGE_FEATURES).astype(np.float64)
    if len(Ex) == 0:
        return X.min(0), X.max(0), np.full(EDGE_FEATURES, -np.inf), np.full(EDGE_FEATURES, np.inf)
    return X.min(0), X.max(0), Ex.min(0), Ex.max(0)


def fit_linear(samples: list[Sample], l2: float, mean_x: np.ndarray, std_x: np.ndarray) -> tuple[np.ndarray, float]:
    """``(w (F,), b)`` of the L2-penalised logistic regression of the labels on ``(node_x - mean_x) / std_x``
    (Newton steps in float64 from zero, the bias unpenalised; deterministic)."""
    X = _standardised(samples, mean_x, std_x)
    y = np.concatenate([s.label for s in samples]).astype(np.float64)
    A = np.c_[X, np.ones(len(X))]
    pen = np.full(A.shape[1], l2)
    pen[-1] = 0.0
    w = np.zeros(A.shape[1])
    for _ in range(100):
        p = 1.0 / (1.0 + np.exp(-(A @ w)))
        grad = A.T @ (p - y) / len(y) + pen * w
        H = (A * (p * (1.0 - p))[:, None]).T @ A / len(y) + np.diag(pen) + 1e-12 * np.eye(A.shape[1])
        step = np.linalg.solve(H, grad)
        w -= step
        if np.max(np.abs(step)) < 1e-10:
            break
    return w[:-1], float(w[-1])


def _standardised(samples: list[Sample], mean_x: np.ndarray, std_x: np.ndarray) -> np.ndarray:
    """(N, F) float64: every camera's node inputs, ``(node_x - mean_x) / std_x``."""
    return (np.concatenate([s.node_x for s in samples]).astype(np.float64) - mean_x) / std_x


def linear_logits(samples: list[Sample], w: np.ndarray, b: float, mean_x: np.ndarray, std_x: np.ndarray) -> np.ndarray:
    """Per camera of ``samples`` (in order): the linear member's logit."""
    return _standardised(samples, mean_x, std_x) @ w + b


BLEND_GRID = tuple(k / 10.0 for k in range(11))


def choose_blend(z_net: list[np.ndarray], z_lin: list[np.ndarray], y: list[np.ndarray]) -> float:
    """The weight ``a`` of the network's logit in ``a * net + (1 - a) * linear`` (from :data:`BLEND_GRID`) with the
    lowest mean over folds of each fold's log loss, on out-of-fold logits (one array per fold); ties to the larger."""
    best, best_loss = 1.0, np.inf
    for a in sorted(BLEND_GRID, reverse=True):
        loss = float(np.mean([np.mean(np.logaddexp(0.0, t) - yy * t) for zn, zl, yy in zip(z_net, z_lin, y)
                              for t in [a * zn + (1.0 - a) * zl]]))
        if loss < best_loss - 1e-12:
            best, best_loss = a, loss
    return best


def fit_platt(logits: np.ndarray, labels: np.ndarray) -> tuple[float, float]:
    """``(a, b)`` minimising the cross-entropy of ``sigmoid(a * logit + b)`` (Platt scaling; deterministic)."""
    from scipy.optimize import minimize

    z, y = np.asarray(logits, np.float64), np.asarray(labels, np.float64)

    def loss(p):
        t = p[0] * z + p[1]
        sig = 1.0 / (1.0 + np.exp(-t))
        return float(np.mean(np.logaddexp(0.0, t) - y * t)), np.array([np.mean((sig - y) * z), np.mean(sig - y)])

    res = minimize(loss, np.array([1.0, 0.0]), jac=True, method="L-BFGS-B", bounds=[(0.05, 20.0), (-20.0, 20.0)])
    return float(res.x[0]), float(res.x[1])


def calibration_split(samples: list[Sample], cfg: ConfidenceTrainConfig) -> list[list[str]]:
    """The training scene groups dealt into ``cfg.calibration_folds`` folds (sorted, round robin)."""
    groups = sorted({group_of(s.scene, cfg) for s in samples})
    k = min(cfg.calibration_folds, len(groups))
    return [groups[f::k] for f in range(k)] if k >= 2 else []


def train(samples: list[Sample], cfg: ConfidenceTrainConfig, log: Callable[[str], None] | None = None) -> ConfidenceEnsemble:
    """A trained :class:`ConfidenceEnsemble` of ``cfg.members`` networks (eval mode). With ``cfg.calibration_folds``
    >= 2 and at least two scene groups, models trained on all folds but one give out-of-fold logits, on which the
    linear member's blend is chosen (``cfg.linear_l2`` > 0) and then Platt scaling fitted (``cfg.platt``)."""
    folds = calibration_split(samples, cfg) if cfg.calibration_folds else []
    if cfg.linear_l2 > 0 and not folds:
        raise ValueError("a linear member (linear_l2 > 0) needs calibration_folds >= 2 and two scene groups to choose its blend")
    z, zl, y = [], [], []
    for fold in folds:
        held = [s for s in samples if group_of(s.scene, cfg) in fold]
        rest = [s for s in samples if group_of(s.scene, cfg) not in fold]
        if log:
            log(f"calibration fold {'+'.join(fold)}: {len(rest)} training models")
        z.append(predict_samples(_train_ensemble(rest, cfg, None), held, logits=True))
        if cfg.linear_l2 > 0:
            mx, sx, _, _ = _stats(rest)
            zl.append(linear_logits(held, *fit_linear(rest, cfg.linear_l2, mx, sx), mx, sx))
        y.append(np.concatenate([s.label for s in held]))
    net = _train_ensemble(samples, cfg, log)
    if cfg.linear_l2 > 0:
        mx, sx, _, _ = _stats(samples)
        w, b0 = fit_linear(samples, cfg.linear_l2, mx, sx)
        blend = choose_blend(z, zl, y)
        z = [blend * zn + (1.0 - blend) * zz for zn, zz in zip(z, zl)]
        with torch.no_grad():
            net.lin_w.copy_(torch.from_numpy(w.astype(np.float32)))
            net.lin_b.fill_(b0)
            net.lin_mean.copy_(torch.from_numpy(mx.astype(np.float32)))
            net.lin_std.copy_(torch.from_numpy(sx.astype(np.float32)))
            net.blend.fill_(blend)
        if log:
            log(f"linear member: blend {blend:.1f} (the network's share)")
    with torch.no_grad():  # inputs outside the training range are clamped to it (the fold models above do not clamp)
        for name, v in zip(("lo_x", "hi_x", "lo_e", "hi_e"), input_ranges(samples)):
            getattr(net, name).copy_(torch.from_numpy(v.astype(np.float32)))
    if folds and cfg.platt:
        a, b = fit_platt(np.concatenate(z), np.concatenate(y))
        with torch.no_grad():
            net.cal_a.fill_(a)
            net.cal_b.fill_(b)
        if log:
            log(f"calibration: a {a:.4f}, b {b:.4f}")
    return net


def predict_samples(net, samples: list[Sample], logits: bool = False) -> np.ndarray:
    """Per camera of ``samples`` (in order): the model's probabilities, or its logits."""
    torch = _torch()
    with torch.no_grad():
        f = net.logits if logits else net
        out = [f(*_batch([s])[:3]).numpy().astype(np.float64) for s in samples]
    return np.concatenate(out) if out else np.zeros(0)


def export_arrays(net) -> dict[str, np.ndarray]:
    """The model (a :class:`ConfidenceEnsemble`, or one :class:`ConfidenceNet`) as
    :class:`prago_cli.stages.confidence.ConfidenceParams` arrays (``x @ w + b`` layout)."""
    members = list(net.members) if isinstance(net, ConfidenceEnsemble) else [net]
    out: dict[str, np.ndarray] = {}
    for k, m in enumerate(members):
        p = "" if len(members) == 1 else f"m{k}."
        sd = {key: v.detach().numpy().astype(np.float64) for key, v in m.state_dict().items()}
        out.update({p + "w_in": sd["inp.weight"].T, p + "b_in": sd["inp.bias"], p + "w_out": sd["out.weight"][0], p + "b_out": sd["out.bias"][0]})
        for r in range(len(m.msg)):
            out[f"{p}w_msg.{r}"], out[f"{p}b_msg.{r}"] = sd[f"msg.{r}.weight"].T, sd[f"msg.{r}.bias"]
            out[f"{p}w_upd.{r}"], out[f"{p}b_upd.{r}"] = sd[f"upd.{r}.weight"].T, sd[f"upd.{r}.bias"]
    for key in ("mean_x", "std_x", "mean_e", "std_e"):
        out[key] = members[0].state_dict()[key].numpy().astype(np.float64)
    if isinstance(net, ConfidenceEnsemble) and (float(net.cal_a) != 1.0 or float(net.cal_b) != 0.0):
        out["cal_a"], out["cal_b"] = np.float64(float(net.cal_a)), np.float64(float(net.cal_b))
    if isinstance(net, ConfidenceEnsemble) and float(net.blend) != 1.0:
        for key in ("lin_w", "lin_b", "lin_mean", "lin_std", "blend"):
            out[key] = getattr(net, key).detach().numpy().astype(np.float64)
    if isinstance(net, ConfidenceEnsemble) and bool(torch.isfinite(net.lo_x).all()):
        for key in ("lo_x", "hi_x", "lo_e", "hi_e"):
            out[key] = getattr(net, key).detach().numpy().astype(np.float64)
    return out


def group_of(scene: str, cfg: ConfidenceTrainConfig) -> str:
    return cfg.groups.get(scene, scene)


def leave_one_scene_out(samples: list[Sample], cfg: ConfidenceTrainConfig, log=None) -> dict[str, tuple[list[Sample], np.ndarray]]:
    """Per scene group: its samples and the predictions of a model trained on every other group."""
    out = {}
    for grp in sorted({group_of(s.scene, cfg) for s in samples}):
        train_s = [s for s in samples if group_of(s.scene, cfg) != grp]
        test_s = [s for s in samples if group_of(s.scene, cfg) == grp]
        if log:
            log(f"fold {grp}: {len(train_s)} training models, {len(test_s)} held out")
        out[grp] = (test_s, predict_samples(train(train_s, cfg), test_s))
    return out


def metrics(scores: np.ndarray, labels: np.ndarray, bins: int = 10) -> dict:
    """AUROC and expected calibration error (``prago eval``'s :func:`~prago_cli.evaluation.auroc` and
    :func:`~prago_cli.evaluation.calibration`) and the reliability diagram's non-empty bins."""
    from prago_cli.evaluation import auroc, calibration

    s, y = np.asarray(scores, float), np.asarray(labels, float) > 0.5
    cal = calibration(s, y, bins)
    table = [{"bin": [round(b["lo"], 2), round(b["hi"], 2)], "count": b["count"], "mean_confidence": round(b["mean_confidence"], 4),
              "fraction_under_5_deg": round(b["frequency"], 4)} for b in cal["bins"] if b["count"]]
    return {"num_cameras": int(len(s)), "num_under_5_deg": int(y.sum()), "auroc": auroc(s, y), "ece": cal["ece"], "reliability": table}


def export(net, out_dir: Path, cfg: ConfidenceTrainConfig, extra: dict | None = None) -> dict:
    """``confidence_v1.pt`` (TorchScript), ``confidence_v1.npz`` and ``confidence_v1.json`` (config, sha256)."""
    torch = _torch()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    scripted = torch.jit.script(net)
    pt = out_dir / "confidence_v1.pt"
    scripted.save(str(pt))
    arrays = export_arrays(net)
    npz = out_dir / "confidence_v1.npz"
    with open(npz, "wb") as f:
        np.savez(f, **arrays)
    info = {"format": "prago-confidence/1", "config": asdict(cfg), **(extra or {}),
            "sha256": {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in (npz,)}}
    (out_dir / "confidence_v1.json").write_text(json.dumps(info, indent=1) + "\n")
    return info


def train_and_evaluate(graphs, out_dir: Path, cfg: ConfidenceTrainConfig, dev_graphs: Path | None = None,
                       loso: bool = True, log: Callable[[str], None] | None = None, commands: list[str] | None = None) -> dict:
    """Leave-one-scene-out metrics on ``graphs`` (one file or several, pooled; per scene group, per graph size and
    pooled), the final model trained on all of them, exported to ``out_dir``, and its metrics on ``dev_graphs``
    (scenes never trained on). Returns the card's numbers (also written to ``confidence_v1.json``)."""
    files = graphs_files(graphs)
    samples = [s for f in files for s in load_samples(f)]
    if not samples:
        from prago_cli.errors import InputError

        raise InputError("no graph with a run (prago graphs writes prago_meta.run)", path=files[0])
    result: dict = {"commands": list(commands or []), "data": {"graphs_file": files_label(files), "num_models": len(samples),
                             "num_cameras": int(sum(len(s.label) for s in samples)),
                             "scenes": sorted({s.scene for s in samples})}}
    if loso:
        folds = leave_one_scene_out(samples, cfg, log)
        per = {}
        for grp, (test_s, pred) in folds.items():
            y = np.concatenate([s.label for s in test_s])
            per[grp] = metrics(pred, y)
            scenes = sorted({s.scene for s in test_s})
            if len(scenes) > 1:  # a group of several scenes: each on its own too
                for sc in scenes:
                    m = np.concatenate([np.full(len(s.label), s.scene == sc) for s in test_s])
                    per[sc] = metrics(pred[m], y[m])
        pooled_p = np.concatenate([p for _, p in folds.values()])
        pooled_y = np.concatenate([np.concatenate([s.label for s in t]) for t, _ in folds.values()])
        result["leave_one_scene_out"] = {"per_scene": per, "pooled": metrics(pooled_p, pooled_y)}
        sizes = _by_size([s for t, _ in folds.values() for s in t], pooled_p)
        if len(sizes) > 1:  # graphs of several sizes: the held-out cameras by graph size, and each scene on 8 images
            result["leave_one_scene_out"]["per_size"] = {str(k): metrics(p, y) for k, (p, y) in sizes.items()}
            at8 = {}
            for test_s, pred in folds.values():
                y = np.concatenate([s.label for s in test_s])
                for sc in sorted({s.scene for s in test_s}):
                    m = np.concatenate([np.full(len(s.label), s.scene == sc and s.graph_size == 8) for s in test_s])
                    if m.any():
                        at8[sc] = metrics(pred[m], y[m])
            result["leave_one_scene_out"]["per_scene_8_images"] = at8
    net = train(samples, cfg, log)
    if dev_graphs is not None:
        dev = load_samples(dev_graphs)
        per = {}
        for sc in sorted({s.scene for s in dev}):
            sub = [s for s in dev if s.scene == sc]
            per[sc] = metrics(predict_samples(net, sub), np.concatenate([s.label for s in sub]))
        result["dev_graphs"] = {"file": Path(dev_graphs).name, "per_scene": per,
                                "pooled": metrics(predict_samples(net, dev), np.concatenate([s.label for s in dev]))}
    if cfg.linear_l2 > 0:
        result["linear_blend"] = float(net.blend)  # the network's share of the logit
    x, ei, ex = golden_inputs(export_arrays(net))
    with torch.no_grad():
        result["golden_output"] = [round(float(v), 6) for v in net(torch.from_numpy(x), torch.from_numpy(ei), torch.from_numpy(ex))]
    info = export(net, out_dir, cfg, result)
    (Path(out_dir) / "CONFIDENCE.md").write_text(card(info))
    return info


def metrics_table(rows: dict[str, dict]) -> list[str]:
    """Markdown rows of :func:`metrics` results (the card's and ``bench/bench_confidence.py``'s table)."""
    out = ["| cameras of | cameras | under 5 deg | AUROC | ECE |", "|---|---:|---:|---:|---:|"]
    for name, m in rows.items():
        au = "-" if m["auroc"] is None else f"{m['auroc']:.3f}"
        ece = "-" if m["ece"] is None else f"{m['ece']:.3f}"
        out.append(f"| {name} | {m['num_cameras']} | {100.0 * m['num_under_5_deg'] / max(m['num_cameras'], 1):.1f} % | {au} | {ece} |")
    return out


def card_head(title: str, intro: list[str], info: dict, counts: str, default_command: str) -> list[str]:
    """The cards' first sections: title and intro, the training data and its terms, the commands, the config."""
    d = info["data"]
    terms = (f"Trained on `{d['graphs_file']}`: {counts}, from the real_train scenes {', '.join(d['scenes'])} of `../shared/data/real_train` "
             "(research and non-commercial terms: **these weights were trained on non-commercial data** and inherit its terms; "
             "the data is not in this repository).")
    return [f"# {title}", "", *intro, "", "## Data and terms", "", terms, "",
            "## Reproduce", "", "```bash", *info.get("commands", [default_command]), "```", "",
            "## Config", "", "```json", json.dumps(info["config"], indent=1), "```", ""]


def card_files(info: dict) -> list[str]:
    """The cards' last section: the weights' sha256 and golden output."""
    return ["## Files", "", *[f"- `{k}`: sha256 `{v}`" for k, v in info["sha256"].items()],
            f"- golden output (`golden_inputs`): {info['golden_output']}", ""]


def card(info: dict) -> str:
    """The weights card (markdown) of an export's ``confidence_v1.json``."""
    d = info["data"]
    intro = ["P(rotation error < 5 deg) for every registered image of `prago run`, a message-passing network over the view",
             "graph (`prago_cli.stages.confidence`; numpy at run time, `confidence_v1.pt` is the TorchScript reference)."]
    if "linear_blend" in info:
        b = info["linear_blend"]
        intro += ["", f"Its logit is blended with a logistic regression's on the same node inputs: {b:.1f} x the network's + {1 - b:.1f} x",
                  f"the regression's. The share was chosen on out-of-fold logits ({info['config']['calibration_folds']} folds of the training scene",
                  "groups, the lowest mean log loss over the folds); inside each leave-one-scene-out fold below it was chosen again,",
                  "without the held-out group."]
    lines = card_head("Per-camera confidence weights (confidence_v1)", intro,
                      info, f"{d['num_models']} models, {d['num_cameras']} cameras", "prago train-confidence GRAPHS -o weights --dev DEV")
    if "leave_one_scene_out" in info:
        lo = info["leave_one_scene_out"]
        lines += ["## Leave-one-scene-out (each group scored by a model trained on the others)", "",
                  *metrics_table({**{f"{k} (held out)": v for k, v in lo["per_scene"].items()}, "pooled": lo["pooled"]}), ""]
        lines += ["Reliability diagram, pooled held-out cameras:", "", "| confidence bin | cameras | mean confidence | fraction under 5 deg |", "|---|---:|---:|---:|"]
        lines += [f"| {b['bin'][0]:.1f}-{b['bin'][1]:.1f} | {b['count']} | {b['mean_confidence']:.3f} | {b['fraction_under_5_deg']:.3f} |" for b in lo["pooled"]["reliability"]]
        lines.append("")
        if "per_size" in lo:
            lines += ["Held-out cameras by the size of their graph:", "",
                      *metrics_table({f"{k}-image graphs": v for k, v in lo["per_size"].items()}), "",
                      "Each scene's held-out cameras of 8-image graphs only:", "",
                      *metrics_table({f"{k}, 8 images": v for k, v in lo["per_scene_8_images"].items()}), ""]
    if "dev_graphs" in info:
        dv = info["dev_graphs"]
        lines += ["## Dev sets (never trained on; graphs of their subsets.json, prago run's own runs)", "",
                  *metrics_table({**dv["per_scene"], "pooled": dv["pooled"]}), ""]
    lines += card_files(info)
    return "\n".join(lines)


def golden_inputs(arrays: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The golden test's fixed input for weights ``arrays`` (:func:`export_arrays`): 4 cameras, a triangle and a
    pendant camera, features drawn (seed 7) around the weights' own feature means, so the outputs are in range."""
    rng = np.random.default_rng(7)
    x = (arrays["mean_x"] + arrays["std_x"] * rng.normal(size=(4, NODE_FEATURES))).astype(np.float32)
    ei = np.array([[0, 1], [0, 2], [1, 2], [2, 3]], dtype=np.int64)
    ex = (arrays["mean_e"] + arrays["std_e"] * rng.normal(size=(4, EDGE_FEATURES))).astype(np.float32)
    return x, ei, ex

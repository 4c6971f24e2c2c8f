"""``prago train``: the refinement network alone, the averaging network alone, then both jointly
(``L = a L_ref + b L_avg``, paper Eq. 10), on synthetic PoserNet graphs, on the CPU, resumable.

Every stage keeps a checkpoint after each epoch (model, optimiser, scheduler, RNG state, epoch,
history) in ``WORKDIR/checkpoints``; rerunning the same command resumes where it stopped. The
model of the best validation epoch of the last stage is exported (TorchScript) with a manifest and
a card by :mod:`prago_cli.networks.weights`. Adam with a ReduceLROnPlateau schedule (factor 0.316,
patience 3, the paper's), gradient value clipping at 10 (PoserNet's).
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from prago_cli.lab.data import Batch, Sample, batches, load_samples

Log = Callable[[str], None]


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    train_graphs: int = 6000  # generated with `prago synth graphs` when no data file is given
    val_graphs: int = 500
    regime: str = "mixed"  # synthetic regime of the generated data (paper | clean | mixed)
    holdout: str = "stairs"  # scene family held out of training; validation and test come from it
    refine_hidden: int = 64
    rago_hidden: int = 48
    lr: float = 1e-3
    batch_graphs: int = 8  # graphs per step (a disjoint union; the paper uses 1)
    refine_epochs: int = 6
    rago_epochs: int = 4
    joint_epochs: int = 2
    rago_train_iterations: int = 3  # RAGO's t_g during training
    rago_iterations: int = 8  # at inference
    alpha: float = 1.0  # weight of L_ref in the joint loss (the paper's main result: a = b = 1)
    beta: float = 1.0  # weight of L_avg
    flip_weight: float = 0.5
    flip_pos_weight: float = 1.0  # weight of the positive (flip) labels in the flip cross-entropy: flips are rare
    refine_max_delta: float = 0.5  # radians: largest continuous rotation correction of the refinement network
    grad_clip: float = 10.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _set_seed(seed: int) -> None:
    import random

    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _rago_inputs(batch: Batch, pair_pose):
    import torch

    from prago_cli.networks.layers import quat_to_matrix

    R = quat_to_matrix(pair_pose[:, 0:4])
    P = R.shape[0]
    edge_rot = torch.cat([R, R.transpose(1, 2)], dim=0)
    edge_feat = torch.cat([batch.refine[3], batch.refine[3]], dim=0)
    assert edge_rot.shape[0] == 2 * P
    return edge_rot, edge_feat


def stage_loss(stage: str, nets: dict, batch: Batch, cfg: TrainConfig, iterations: int):
    """Loss of one batch for ``stage`` in refine | rago | joint; returns (loss, metrics dict)."""
    import torch

    from prago_cli.networks.rago import rago_loss
    from prago_cli.networks.refine import refine_loss

    metrics: dict[str, float] = {}
    loss = torch.zeros(())
    pair_pose = batch.refine[2]
    if stage in ("refine", "joint"):
        total, l_ref, err_out, err_in = refine_loss(nets["refine"], batch.refine, batch.gt_pose, cfg.flip_weight, cfg.flip_pos_weight)
        metrics.update(l_ref=float(l_ref.detach()), edge_err_deg=float(np.degrees(err_out.median())), edge_err_in_deg=float(np.degrees(err_in.median())))
        loss = loss + (cfg.alpha if stage == "joint" else 1.0) * total
        if stage == "joint":
            pair_pose, _ = nets["refine"](*batch.refine)
    if stage in ("rago", "joint"):
        if stage == "rago":
            pair_pose = pair_pose.detach()
        edge_rot, edge_feat = _rago_inputs(batch, pair_pose)
        nodes, edges = nets["rago"](batch.rago_edges, edge_rot, edge_feat, batch.init_rot, iterations)
        l_avg = rago_loss(nodes, edges, batch.rago_edges, batch.gt_rel)
        metrics["l_avg"] = float(l_avg.detach())
        loss = loss + (cfg.beta if stage == "joint" else 1.0) * l_avg
    return loss, metrics


def evaluate(stage: str, nets: dict, samples: list[Sample], cfg: TrainConfig) -> dict:
    import torch

    out: dict[str, list[float]] = {}
    with torch.no_grad():
        for batch in batches(samples, cfg.batch_graphs, None):
            loss, m = stage_loss(stage, nets, batch, cfg, cfg.rago_train_iterations)
            out.setdefault("loss", []).append(float(loss))
            for k, v in m.items():
                out.setdefault(k, []).append(v)
    return {k: float(np.mean(v)) for k, v in out.items()}


def run_training(
    cfg: TrainConfig, train_file: Path, val_file: Path, workdir: Path, log: Log = print, max_minutes: float | None = None,
) -> dict:
    """Train all stages (resuming from checkpoints in ``workdir``); returns the history."""
    import torch

    from prago_cli.networks.rago import RagoNet
    from prago_cli.networks.refine import RefineNet

    torch.set_num_threads(2)
    workdir = Path(workdir)
    ckpt_dir = workdir / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    log(f"loading {train_file} and {val_file}")
    train = load_samples(train_file, "train", cfg.train_graphs)
    val = load_samples(val_file, "test", cfg.val_graphs)
    log(f"{len(train)} training graphs, {len(val)} validation graphs ({time.time() - t0:.0f} s)")
    for data, split, path in ((train, "train", train_file), (val, "test", val_file)):
        if not data:  # training on nothing gives NaN losses, not an error
            from prago_cli.errors import InputError

            raise InputError(f"no usable graph in its {split!r} split (prago graphs --test-scenes puts scenes in 'test')", path=path)
    _set_seed(cfg.seed)
    nets = {"refine": RefineNet(cfg.refine_hidden, max_delta=cfg.refine_max_delta), "rago": RagoNet(cfg.rago_hidden)}
    history: dict = {"config": cfg.to_dict(), "stages": {}}
    for stage, epochs in (("refine", cfg.refine_epochs), ("rago", cfg.rago_epochs), ("joint", cfg.joint_epochs)):
        if epochs <= 0:
            continue
        history["stages"][stage] = _train_stage(stage, epochs, nets, train, val, cfg, ckpt_dir, log, t0, max_minutes)
    (workdir / "history.json").write_text(json.dumps(history, indent=1))
    return {"nets": nets, "history": history, "val": val}


def _train_stage(stage, epochs, nets, train, val, cfg, ckpt_dir: Path, log: Log, t0: float, max_minutes):
    import torch

    params = list(nets["refine"].parameters()) if stage == "refine" else list(nets["rago"].parameters()) if stage == "rago" else list(nets["refine"].parameters()) + list(nets["rago"].parameters())
    lr = cfg.lr if stage != "joint" else cfg.lr * 0.316
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.316, patience=3)
    path = ckpt_dir / f"{stage}.pt"
    best_path = ckpt_dir / f"{stage}_best.pt"
    state = {"epoch": 0, "history": [], "best": float("inf")}
    if path.exists():  # resume
        ck = torch.load(path, weights_only=False)
        nets["refine"].load_state_dict(ck["refine"])
        nets["rago"].load_state_dict(ck["rago"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        state = ck["state"]
        torch.set_rng_state(ck["torch_rng"])
        log(f"{stage}: resumed after epoch {state['epoch']}")
    if state["epoch"] >= epochs and best_path.exists():
        best = torch.load(best_path, weights_only=False)
        nets["refine"].load_state_dict(best["refine"])
        nets["rago"].load_state_dict(best["rago"])
        return state["history"]
    for epoch in range(state["epoch"], epochs):
        rng = np.random.default_rng(cfg.seed * 1000 + epoch + {"refine": 0, "rago": 100, "joint": 200}[stage])
        nets["refine"].train(stage != "rago")
        nets["rago"].train(stage != "refine")
        te = time.time()
        losses = []
        for batch in batches(train, cfg.batch_graphs, rng):
            loss, _ = stage_loss(stage, nets, batch, cfg, cfg.rago_train_iterations)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_value_(params, cfg.grad_clip)
            opt.step()
            losses.append(float(loss.detach()))  # float() of a grad-tracking tensor warns
        nets["refine"].eval()
        nets["rago"].eval()
        v = evaluate(stage, nets, val, cfg)
        sched.step(v["loss"])
        entry = {"epoch": epoch + 1, "train_loss": float(np.mean(losses)), **{f"val_{k}": x for k, x in v.items()},
                 "lr": opt.param_groups[0]["lr"], "seconds": time.time() - te}
        state["history"].append(entry)
        state["epoch"] = epoch + 1
        if v["loss"] < state["best"]:
            state["best"] = v["loss"]
            torch.save({"refine": nets["refine"].state_dict(), "rago": nets["rago"].state_dict(), "epoch": epoch + 1}, best_path)
        torch.save({"refine": nets["refine"].state_dict(), "rago": nets["rago"].state_dict(), "opt": opt.state_dict(),
                    "sched": sched.state_dict(), "state": state, "torch_rng": torch.get_rng_state()}, path)
        log(f"{stage} epoch {epoch + 1}/{epochs}: " + ", ".join(f"{k} {x:.4g}" for k, x in entry.items() if k != "epoch")
            + f" [{(time.time() - t0) / 60:.1f} min]")
        if max_minutes is not None and (time.time() - t0) / 60 > max_minutes:
            log(f"stopping: over {max_minutes} minutes (rerun the same command to resume)")
            break
    best = torch.load(best_path, weights_only=False)
    nets["refine"].load_state_dict(best["refine"])
    nets["rago"].load_state_dict(best["rago"])
    return state["history"]


def calibrate_keep_threshold(net, samples: list[Sample], max_worsened: float = 0.01) -> dict:
    """Choose the refinement network's keep threshold on the validation graphs (sets ``net.keep_threshold``).

    The gate's logit ranks the pairs by how likely the refinement is to make them worse; the threshold
    decides how many are refined. Over a grid from -4 to 2, the one with the lowest mean rotation error
    of the validation edges wins among those that (a) send at most ``max_worsened`` of the edges under
    1 degree above 2 degrees and (b) leave the median edge error no worse than the input's; when none
    does, the threshold is -inf-like (-1e9: every pair keeps its input, the refinement is off).
    Returns the choice and the grid's numbers (for the card).
    """
    import torch

    from prago_cli.networks.layers import quat_to_matrix, rotation_angle

    rows = []
    with torch.no_grad():
        for batch in batches(samples, 64, None):
            raw = net.head_outputs(*batch.refine)
            pp = batch.refine[2]
            R_in, t_in = quat_to_matrix(pp[:, 0:4]), pp[:, 4:7]
            R_gt = quat_to_matrix(batch.gt_pose[:, 0:4])
            ref = net.ungated_pose(raw, R_in, t_in)
            e_in = rotation_angle(R_in.transpose(1, 2) @ R_gt)
            e_ref = rotation_angle(quat_to_matrix(ref[:, 0:4]).transpose(1, 2) @ R_gt)
            rows.append(torch.stack([e_in, e_ref, raw[:, 8]], dim=1))
    a = torch.cat(rows).numpy().astype(np.float64)
    e_in, e_ref, keep = np.degrees(a[:, 0]), np.degrees(a[:, 1]), a[:, 2]
    good = e_in < 1.0
    grid = []
    best = None
    for th in np.arange(-4.0, 2.01, 0.25):
        e = np.where(keep > th, e_in, e_ref)
        row = {"threshold": float(th), "refined_pct": float(100 * np.mean(keep <= th)), "mean_deg": float(e.mean()),
               "median_deg": float(np.median(e)), "accurate_worsened_pct": float(100 * np.mean(e[good] > 2.0)) if good.any() else 0.0}
        grid.append(row)
        ok = row["accurate_worsened_pct"] <= 100 * max_worsened and row["median_deg"] <= float(np.median(e_in)) + 1e-9
        if ok and (best is None or row["mean_deg"] < best["mean_deg"]):
            best = row
    threshold = best["threshold"] if best is not None else -1e9
    net.keep_threshold = float(threshold)
    return {"keep_threshold": float(threshold), "chosen": best, "input_mean_deg": float(e_in.mean()),
            "input_median_deg": float(np.median(e_in)), "grid": grid, "num_edges": int(len(e_in))}

"""Training and evaluation samples from PoserNet graph files, and batching of several graphs.

A :class:`Sample` holds one graph's network inputs (:class:`~prago_cli.networks.inputs.NetGraph`), the
ground truth of its pairs, the directed edges for the averaging network, the robust IRLS rotations
of its raw edges (the averaging network's start), and the ground-truth ``cam_from_world`` poses.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from prago_cli.networks.inputs import NetGraph, graph_from_poser


@dataclass
class Sample:
    graph: NetGraph
    gt_pose: np.ndarray  # (P, 7) ground-truth [q, t] per pair (t metric)
    init_rot: np.ndarray  # (N, 3, 3) IRLS cam_from_world rotations from the raw pairs
    gt_rot: np.ndarray  # (N, 3, 3) ground-truth cam_from_world rotations
    gt_centres: np.ndarray  # (N, 3) ground-truth camera centres (metres)
    family: str = ""


def irls_start(n: int, pair_index: np.ndarray, pair_pose: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Robust IRLS rotations (one spanning-tree start) of a graph's pairs; cameras no pair reaches keep identity."""
    from prago_cli.geometry.rotations import quat_to_matrix
    from prago_cli.stages.rotation_averaging import RotationAveragingConfig, irls_rotation_averaging
    from prago_cli.stages.view_graph import connected_components as _components

    R = np.tile(np.eye(3), (n, 1, 1))
    if len(pair_index) == 0:
        return R
    rel = quat_to_matrix(pair_pose[:, :4].astype(np.float64))
    comps = _components(n, [tuple(map(int, p)) for p in pair_index])
    for comp in comps:
        if len(comp) < 2:
            continue
        local = {g: k for k, g in enumerate(comp)}
        sel = [k for k, (i, j) in enumerate(pair_index) if int(i) in local and int(j) in local]
        idx = np.array([[local[int(pair_index[k, 0])], local[int(pair_index[k, 1])]] for k in sel])
        Rc = irls_rotation_averaging(len(comp), idx, rel[sel], weights[sel], RotationAveragingConfig())
        for g, k in local.items():
            R[g] = Rc[k]
    return R


def sample_from_poser(graph, source: str = "feature_5pt") -> Sample | None:
    """One training sample, or None for a graph with no usable pair."""
    g, gt, _ = graph_from_poser(graph, source)
    if len(g.pair_index) == 0 or len(g.det_pair) == 0:
        return None
    n = len(graph.cameras)
    weights = np.expm1(g.pair_feat[:, 0].astype(np.float64) * 5.0) + 1.0
    poses = graph.cam_from_world()
    return Sample(
        graph=g, gt_pose=gt, init_rot=irls_start(n, g.pair_index, g.pair_pose, weights),
        gt_rot=np.array([p.R for p in poses]), gt_centres=np.array([p.centre() for p in poses]),
        family=str(graph.meta.get("family", "")),
    )


def load_samples(path: Path, split: str, limit: int | None = None, source: str = "feature_5pt") -> list[Sample]:
    from prago_cli.lab.posernet_json import iter_posernet_json

    out: list[Sample] = []
    for _, _, graph in iter_posernet_json(Path(path), splits=[split]):
        s = sample_from_poser(graph, source)
        if s is not None:
            out.append(s)
        if limit is not None and len(out) >= limit:
            break
    return out


@dataclass
class Batch:
    """Several graphs as one disjoint graph (indices offset)."""

    refine: list  # the seven RefineNet tensors
    gt_pose: object  # (P, 7) tensor
    rago_edges: object  # (2P, 2) directed edges, both directions
    rago_pair: object  # (2P,) pair of each directed edge
    rago_forward: object  # (2P,) bool, True for i -> j
    init_rot: object  # (N, 3, 3)
    gt_rel: object  # (2P, 3, 3) ground-truth R_ij for the directed edges
    num_graphs: int


def make_batch(samples: list[Sample]) -> Batch:
    import torch

    node_x, pi, pp, pf, dp, df, db, gt, init, gt_rot = [], [], [], [], [], [], [], [], [], []
    n_off = p_off = 0
    for s in samples:
        g = s.graph
        node_x.append(g.node_x)
        pi.append(g.pair_index + n_off)
        pp.append(g.pair_pose)
        pf.append(g.pair_feat)
        dp.append(g.det_pair + p_off)
        df.append(g.det_fwd)
        db.append(g.det_bwd)
        gt.append(s.gt_pose)
        init.append(s.init_rot)
        gt_rot.append(s.gt_rot)
        n_off += len(g.node_x)
        p_off += len(g.pair_index)
    t = lambda a, dt=torch.float32: torch.from_numpy(np.concatenate(a)).to(dt)  # noqa: E731
    pair_index = t(pi, torch.int64)
    P = pair_index.shape[0]
    rago_edges = torch.cat([pair_index, pair_index.flip(1)], dim=0)
    rago_pair = torch.cat([torch.arange(P), torch.arange(P)])
    forward = torch.cat([torch.ones(P, dtype=torch.bool), torch.zeros(P, dtype=torch.bool)])
    R_gt = torch.from_numpy(np.concatenate(gt_rot)).float()
    gt_rel = R_gt[rago_edges[:, 1]] @ R_gt[rago_edges[:, 0]].transpose(1, 2)
    return Batch(
        refine=[t(node_x), pair_index, t(pp), t(pf), t(dp, torch.int64), t(df), t(db)],
        gt_pose=t(gt), rago_edges=rago_edges, rago_pair=rago_pair, rago_forward=forward,
        init_rot=torch.from_numpy(np.concatenate(init)).float(), gt_rel=gt_rel, num_graphs=len(samples),
    )


def batches(samples: list[Sample], size: int, rng: np.random.Generator | None) -> Iterator[Batch]:
    order = np.arange(len(samples)) if rng is None else rng.permutation(len(samples))
    for k in range(0, len(order), size):
        yield make_batch([samples[i] for i in order[k : k + size]])

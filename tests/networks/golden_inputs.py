"""Fixed inputs for the golden-output tests of the shipped modules (see ``test_golden.py``).

Regenerate the expected outputs after retraining with ``python tests/networks/golden_inputs.py``
(and say so in the weights card): the tests then pin the new weights.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

GOLDEN = Path(__file__).resolve().parent / "golden"
WEIGHTS = Path(__file__).resolve().parents[2] / "weights"


def _rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)


def refine_inputs() -> tuple:
    """An 8-camera graph with 12 pairs and 40 detection pairs (the refine contract, weights/manifest.json)."""
    rng = np.random.default_rng(1234)
    n, p, m = 8, 12, 40
    node_x = torch.tensor(np.c_[rng.uniform(0.8, 1.0, n), np.full(n, 0.75), np.ones(n)], dtype=torch.float32)
    pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, n)])[rng.choice(28, p, replace=False)]
    q = rng.normal(size=(p, 4))
    q[:, 0] = np.abs(q[:, 0]) + 2.0
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    t = rng.normal(size=(p, 3))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    pair_pose = torch.tensor(np.c_[q, t], dtype=torch.float32)
    pair_feat = torch.tensor(rng.uniform(0, 1, (p, 5)), dtype=torch.float32)
    det_pair = torch.tensor(np.sort(rng.integers(0, p, m)), dtype=torch.int64)
    det_fwd = torch.tensor(rng.uniform(-1, 1, (m, 22)), dtype=torch.float32)
    det_bwd = torch.tensor(rng.uniform(-1, 1, (m, 22)), dtype=torch.float32)
    return node_x, torch.tensor(pairs, dtype=torch.int64), pair_pose, pair_feat, det_pair, det_fwd, det_bwd


def rago_inputs() -> tuple:
    """An 8-camera graph, 14 pairs in both directions, noisy relative rotations (the rago contract)."""
    rng = np.random.default_rng(4321)
    n = 8
    R_abs = _rotations(rng, n)
    pairs = np.array([(i, i + 1) for i in range(n - 1)] + [(0, 2), (1, 3), (2, 5), (3, 6), (4, 7), (0, 7), (1, 5)])
    noise = _rotations(rng, len(pairs))
    noise = np.array([np.eye(3) + 0.05 * (nz - nz.T) for nz in noise])  # small, roughly skew perturbations
    noise = np.array([np.linalg.svd(x)[0] @ np.linalg.svd(x)[2] for x in noise])
    R_ij = np.array([nz @ R_abs[j] @ R_abs[i].T for nz, (i, j) in zip(noise, pairs)])
    edge_index = np.r_[pairs, pairs[:, ::-1]]
    edge_rot = np.r_[R_ij, R_ij.transpose(0, 2, 1)]
    feat = rng.uniform(0, 1, (len(pairs), 5))
    edge_feat = np.r_[feat, feat]
    init = np.array([R_abs[k] if k % 3 else np.eye(3) for k in range(n)])  # a start wrong on three cameras
    f32 = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    return torch.tensor(edge_index, dtype=torch.int64), f32(edge_rot), f32(edge_feat), f32(init), 8


def outputs(modules: dict, optimised: bool = False) -> dict[str, np.ndarray]:
    """The modules' outputs on the fixed inputs, run as ``prago run`` runs them (plain interpreter) or,
    with ``optimised``, under TorchScript's profiling executor (the default elsewhere)."""
    from prago_cli.networks.apply import inference

    with (torch.no_grad() if optimised else inference()):
        pose, flip = modules["refine"](*refine_inputs())
        nodes, edges = modules["rago"](*rago_inputs())
    return {"refine_pose": pose.numpy(), "refine_flip_logits": flip.numpy(), "rago_nodes": nodes.numpy(), "rago_edges": edges.numpy()}


if __name__ == "__main__":
    from prago_cli.networks.weights import load_modules

    torch.set_num_threads(1)
    out = outputs(load_modules(WEIGHTS))
    GOLDEN.mkdir(exist_ok=True)
    np.savez(GOLDEN / "outputs.npz", **out)
    print(f"wrote {GOLDEN / 'outputs.npz'}: " + ", ".join(f"{k} {v.shape}" for k, v in out.items()))

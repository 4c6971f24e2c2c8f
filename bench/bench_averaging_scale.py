"""Rotation and translation averaging on large synthetic view graphs: time and accuracy against the truth.

    python bench/bench_averaging_scale.py [--cameras 100 300 1000] [--neighbours 10] [--outliers 0.05] [--seed 0]

A graph of N cameras on a noisy closed path around a scene (as an object-centric capture), each joined to its
``--neighbours`` nearest cameras along the path; relative rotations with 1 degree of noise and a share
``--outliers`` replaced by random rotations, translation directions with 1 degree of noise (outlier edges get
random directions too), edge weights as inlier counts (outliers weak). Runs ``average_rotations`` (the
``prago run`` configuration, its consensus score) and ``average_translations`` (BATA) as ``prago run`` calls
them, and prints their times and errors (mean rotation error after the global alignment, mean centre error
after Sim(3), as ``prago eval``). Needs only the repository.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from prago_cli.evaluation import evaluate  # noqa: E402
from prago_cli.geometry.rigid import Rigid3  # noqa: E402
from prago_cli.geometry.rotations import random_rotation, so3_exp  # noqa: E402
from prago_cli.stages.rotation_averaging import RotationAveragingConfig, average_rotations  # noqa: E402
from prago_cli.stages.translation_averaging import BataConfig, average_translations, edge_directions  # noqa: E402


def synthetic_graph(n: int, k: int, outliers: float, seed: int):
    """(R_true (n,3,3) cam_from_world, centres (n,3), edges (E,2), R_rel (E,3,3), t_rel (E,3), weights (E,))."""
    rng = np.random.default_rng(seed)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    centres = np.c_[5 * np.cos(ang), 5 * np.sin(ang), 1.0 + 0.5 * np.sin(3 * ang)] + rng.normal(0, 0.2, (n, 3))
    R = np.empty((n, 3, 3))
    for i, c in enumerate(centres):  # look at the middle, with some roll
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R[i] = so3_exp(rng.normal(0, 0.05, 3)) @ np.stack([x, y, z])
    edges = sorted({(min(i, (i + d) % n), max(i, (i + d) % n)) for i in range(n) for d in range(1, k // 2 + 1)})
    edges = np.array(edges, dtype=np.int64)
    E = len(edges)
    bad = rng.random(E) < outliers
    R_rel = np.empty((E, 3, 3))
    t_rel = np.empty((E, 3))
    for e, (i, j) in enumerate(edges):
        Rij = R[j] @ R[i].T
        tij = R[j] @ (centres[i] - centres[j])
        if bad[e]:
            R_rel[e] = random_rotation(rng)
            t = rng.normal(size=3)
        else:
            R_rel[e] = so3_exp(rng.normal(0, np.deg2rad(1.0) / np.sqrt(3), 3)) @ Rij
            t = tij / np.linalg.norm(tij) + rng.normal(0, np.deg2rad(1.0) / np.sqrt(3), 3)
        t_rel[e] = t / np.linalg.norm(t)
    weights = np.where(bad, rng.integers(15, 40, E), rng.integers(50, 400, E)).astype(float)
    return R, centres, edges, R_rel, t_rel, weights


def bench_one(n: int, k: int, outliers: float, seed: int) -> dict:
    R_true, c_true, edges, R_rel, t_rel, w = synthetic_graph(n, k, outliers, seed)
    t0 = time.perf_counter()
    R = average_rotations(n, edges, R_rel, w, RotationAveragingConfig(method="irls"), seed=seed)
    t_rot = time.perf_counter() - t0
    t0 = time.perf_counter()
    v = edge_directions(R, edges, t_rel)
    c = average_translations(n, edges, v, w, BataConfig(), seed=seed)
    t_trans = time.perf_counter() - t0
    names = [str(i) for i in range(n)]
    gt = {s: Rigid3(R_true[i], -R_true[i] @ c_true[i]) for i, s in enumerate(names)}
    pred = {s: Rigid3(R[i], -R[i] @ c[i]) for i, s in enumerate(names)}
    ev = evaluate(gt, pred, names)
    return {"n": n, "edges": len(edges), "rot_s": t_rot, "trans_s": t_trans, "rot_err_deg": ev["rot_mean_deg"],
            "pos_err_rel": ev["pos_mean_m"] / ev["gt_extent_m"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cameras", type=int, nargs="*", default=[100, 300, 1000])
    ap.add_argument("--neighbours", type=int, default=10)
    ap.add_argument("--outliers", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print("| cameras | edges | rotation averaging (s) | translation averaging (s) | together (s) | rotation error (deg, mean) | centre error (share of the extent, mean) |")
    print("|---|---|---|---|---|---|---|")
    for n in args.cameras:
        r = bench_one(n, args.neighbours, args.outliers, args.seed)
        print(f"| {r['n']} | {r['edges']} | {r['rot_s']:.2f} | {r['trans_s']:.2f} | {r['rot_s'] + r['trans_s']:.2f} | "
              f"{r['rot_err_deg']:.3f} | {r['pos_err_rel']:.4f} |", flush=True)


if __name__ == "__main__":
    main()

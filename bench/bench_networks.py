"""What the PRAGO networks cost in ``prago run``, and whether a large graph runs through them.

    python bench/bench_networks.py [--repeats 8] [--cameras 200] [--weights DIR] [--json FILE]

1. **The shipped example** (``examples/tum_fr3_office``, 8 images, in the repository): ``prago run`` with
   the networks (``--set networks.consult=always``: the default consults them only where the view graph needs
   them, which the example's does not) and with the classical path (``--no-refine --rotation-averaging irls``),
   each ``--repeats`` times, the two alternating, each run the real command line in a fresh process
   (``python -m prago_cli run``, nothing of the bench inside it). Reported: process wall time seen from
   outside (mean and median), CPU time (the process and its worker), the refinement stage, the
   rotation-averaging stage and the pipeline total (means, from ``prago_run.json``), and the
   differences, which are what the networks add (torch is imported by a worker process that starts before
   the pipeline's imports; what it costs the run shows in the wall time).
2. **A large graph**: ``--cameras`` cameras on a circle looking inwards, every camera paired with its 20
   nearest neighbours, ten matched detections per pair, noisy relative poses; the refinement module
   and the averaging module (as many iterations as it was trained for) run on it (one thread, as in ``prago run``),
   started as ``prago run`` starts it, from robust IRLS on the same edges. Reported: sizes, time, and the
   rotation error against the truth of IRLS's rotations and of the network's (a sanity check that the outputs
   are usable, not an accuracy benchmark: ``prago run`` takes the network's rotations only where they
   explain more image matches, or its placement of parts that only weak pairs join).

Needs nothing outside the repository (the weights in ``weights/`` or ``--weights``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, cli_run  # noqa: E402

EXAMPLE = ROOT / "examples" / "tum_fr3_office"
PARAMS = "535.4,539.2,320.1,247.6"


def example_runs(repeats: int, weights: Path | None, workdir: Path) -> dict:
    out = {}
    extra_w = ["--weights", str(weights)] if weights else []
    # the example's strong pairs hold every image, so by default its run does not consult the networks: ask for them
    paths = (("networks", ["--set", "networks.consult=always"]), ("classical", ["--no-refine", "--rotation-averaging", "irls"]))
    runs_of: dict[str, list[dict]] = {label: [] for label, _ in paths}
    for k in range(repeats):  # the two paths alternate, so that drift in the machine's load hits both alike
        for label, flags in paths:
            runs_of[label].append(cli_run([str(EXAMPLE / "images"), str(EXAMPLE / "boxes.json"),
                                           "--camera-model", "PINHOLE", "--camera-params", PARAMS, *flags, *extra_w],
                                          workdir / label))
    for label, runs in runs_of.items():
        out[label] = {
            "wall_s": statistics.mean(r["wall_s"] for r in runs),
            "wall_median_s": statistics.median(r["wall_s"] for r in runs),
            "cpu_s": statistics.mean(r["cpu_s"] for r in runs),
            "refinement_s": statistics.mean(r["timings"].get("refinement", 0.0) for r in runs),
            "rotation_averaging_s": statistics.mean(r["timings"].get("rotation_averaging", 0.0) for r in runs),
            "pipeline_s": statistics.mean(r["timings"]["total"] for r in runs),
            "networks": runs[0].get("networks"),
        }
    return out


def large_graph(n: int, weights: Path | None, seed: int = 0) -> dict:
    import torch

    from prago_cli.geometry.rotations import angle_between
    from prago_cli.networks.apply import inference
    from prago_cli.networks.weights import load_modules, trained_rago_iterations

    rng = np.random.default_rng(seed)
    nets = load_modules(weights)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    centres = np.c_[4 * np.cos(ang), 4 * np.sin(ang), rng.normal(0, 0.2, n)]
    R = []
    for c in centres:  # look at the origin
        z = -c / np.linalg.norm(c)
        x = np.cross([0.0, 0.0, 1.0], z)
        x /= np.linalg.norm(x)
        R.append(np.stack([x, np.cross(z, x), z]))
    R = np.array(R)  # cam_from_world
    d = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    pairs = sorted({(min(i, j), max(i, j)) for i in range(n) for j in np.argsort(d[i])[1:21]})
    P = len(pairs)
    idx = np.array(pairs)

    def noisy(Rm: np.ndarray, deg: float) -> np.ndarray:
        w = rng.normal(size=3)
        w *= np.radians(deg) * abs(rng.normal()) / np.linalg.norm(w)
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        th = np.linalg.norm(w)
        E = np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K
        return E @ Rm

    from prago_cli.geometry.rotations import canonical_quat, matrix_to_quat

    rel = np.array([noisy(R[j] @ R[i].T, 3.0) for i, j in pairs])
    t = np.array([R[j] @ (centres[i] - centres[j]) for i, j in pairs])
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    pose = np.c_[canonical_quat(matrix_to_quat(rel)), t].astype(np.float32)
    m_per = 10
    det_pair = np.repeat(np.arange(P), m_per)
    f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    inputs = (f32(np.c_[np.full(n, 0.85), np.full(n, 0.75), np.ones(n)]), torch.from_numpy(idx.astype(np.int64)), f32(pose),
              f32(rng.uniform(0.3, 0.9, (P, 5))), torch.from_numpy(det_pair.astype(np.int64)),
              f32(rng.uniform(-1, 1, (P * m_per, 22))), f32(rng.uniform(-1, 1, (P * m_per, 22))))
    with inference():
        t0 = time.perf_counter()
        refined, _ = nets["refine"](*inputs)
        t_ref = time.perf_counter() - t0
        ei = torch.from_numpy(np.r_[idx, idx[:, ::-1]].astype(np.int64))
        er = f32(np.r_[rel, np.swapaxes(rel, 1, 2)])
        ef = f32(np.r_[inputs[3].numpy(), inputs[3].numpy()])
        # started as prago run starts it: from robust IRLS on the same edges, in IRLS's gauge (the network
        # reads orientations in that frame; see prago_cli.networks.rago)
        from prago_cli.stages.rotation_averaging import RotationAveragingConfig, average_rotations

        t0 = time.perf_counter()
        init = average_rotations(n, idx, rel, np.expm1(inputs[3].numpy()[:, 0].astype(np.float64) * 5.0) + 1.0,
                                 RotationAveragingConfig(method="irls"))
        t_irls = time.perf_counter() - t0
        t0 = time.perf_counter()
        iters = trained_rago_iterations(nets)
        nodes, _ = nets["rago"](ei, er, ef, f32(init), iters)
        t_rago = time.perf_counter() - t0
    from prago_cli.geometry.rotations import project_to_so3

    Rout = project_to_so3(nodes[-1].numpy().astype(np.float64))
    # rotation error after the chordal best global alignment (the averager's frame is arbitrary)
    def aligned_error(Rs: np.ndarray) -> np.ndarray:
        G = project_to_so3(np.einsum("kba,kbc->ac", Rs, R)[None])[0]  # argmax sum tr((Rs_k G)^T R_k)
        return np.degrees(angle_between(Rs @ G, R))

    err, err0 = aligned_error(Rout), aligned_error(init)
    return {"cameras": n, "pairs": P, "detection_pairs": int(P * m_per), "refine_s": t_ref, "irls_s": t_irls, "rago_s": t_rago, "rago_iterations": iters,
            "refined_finite": bool(torch.isfinite(refined).all()), "rotation_error_init_median_deg": float(np.median(err0)),
            "rotation_error_out_median_deg": float(np.median(err))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=8)
    ap.add_argument("--cameras", type=int, default=200)
    ap.add_argument("--weights", type=Path, default=None)
    ap.add_argument("--workdir", type=Path, default=ROOT / ".bench_cache" / "networks")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    a.workdir.mkdir(parents=True, exist_ok=True)
    res = {"example": example_runs(a.repeats, a.weights, a.workdir), "large_graph": large_graph(a.cameras, a.weights)}
    ex = res["example"]
    print(f"\n## prago run on the shipped example (8 images, {a.repeats} fresh processes per path)\n")
    print("| path | process wall, mean (s) | process wall, median (s) | CPU, mean (s) | pipeline (s) | refinement (s) | rotation averaging (s) |")
    print("|---|---|---|---|---|---|---|")
    for k, v in ex.items():
        print(f"| {k} | {v['wall_s']:.2f} | {v['wall_median_s']:.2f} | {v['cpu_s']:.2f} | {v['pipeline_s']:.2f} | {v['refinement_s']:.3f} | {v['rotation_averaging_s']:.3f} |")
    print(f"\nadded by the networks: {ex['networks']['wall_s'] - ex['classical']['wall_s']:+.2f} s process wall "
          f"(median {ex['networks']['wall_median_s'] - ex['classical']['wall_median_s']:+.2f} s), "
          f"{ex['networks']['pipeline_s'] - ex['classical']['pipeline_s']:+.2f} s pipeline "
          f"(networks used: {ex['networks']['networks']})")
    g = res["large_graph"]
    print(f"\n## a {g['cameras']}-camera graph through the networks\n")
    print(f"{g['pairs']} pairs, {g['detection_pairs']} detection pairs: refinement {g['refine_s']:.2f} s, "
          f"{g['rago_iterations']} averaging iterations {g['rago_s']:.2f} s; outputs finite: {g['refined_finite']}; "
          f"median rotation error {g['rotation_error_init_median_deg']:.2f}° from IRLS ({g['irls_s']:.2f} s), {g['rotation_error_out_median_deg']:.2f}° after the network")
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()

"""The edge-reliability network through ``prago run``'s own path (the affine pass included), leave-one-scene-out.

    python bench/bench_edges_run.py --graphs real_graphs_run.json [--per-scene 10] [--variants ...] [--json FILE]

``bench/bench_edges.py`` replays the lab's runs from the cached evidence (the affine pass included, pair seeds by scene indices); this one runs the whole pipeline
(``pipeline.run``, in this process) on the same graphs' images, so ``--features auto``'s affine pass acts as it does
for a user. ``--graphs``: ``prago graphs``' file over ``../shared/data/real_train`` (the commands in
``weights/EDGES.md``); its first ``--per-scene`` graphs of each scene are run. For each scene group an ensemble is
trained on the other groups (``weights/edges_config.json``) and written, with the other shipped weights, to a
weights folder of its own, so no scene is judged by a network that saw it. The variants:

- ``classical``: ``--no-refine --rotation-averaging irls`` (the issue's baseline);
- ``edges``: the classical path with ``networks.edges=on`` (the pairs' probabilities as averaging weights);
- ``alternatives``: ``edges`` with ``networks.edge_alternatives=true`` (new poses for the pairs under the
  threshold, the network choosing);
- ``default``: ``prago run``'s defaults (the refinement and averaging networks where they are consulted).

Each graph is scored as ``prago eval`` scores ``sparse/0`` (``bench_edges.score``: the largest model, the other images
at 180 deg); the table gives per scene and pooled the mean, the median, graphs under 5 deg, and the graphs each
variant changed against ``classical`` (better / worse), with the median pipeline time. Scenes whose images are large
(co3d_apple) take about 20 s a graph; the rest 4-10 s.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import shutil
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, link_subset, require_lab_files, require_shared_data  # noqa: E402
from bench_edges import score, summary  # noqa: E402

VARIANTS = ("classical", "edges", "alternatives", "default")
CLASSICAL = ("networks.refine=off", "rotation.method=irls", "networks.confidence=off")
SETTINGS = {
    "classical": CLASSICAL,
    "edges": (*CLASSICAL, "networks.edges=on"),
    "alternatives": (*CLASSICAL, "networks.edges=on", "networks.edge_alternatives=true"),
    "default": ("networks.confidence=off", "networks.edges=off"),
}


def _scored(result, names: list[str], gt) -> dict:
    """``bench_edges.score`` of a run: per image its model index and rotation error after the model's best rotation."""
    from prago_cli.evaluation import _rotation_alignment
    from prago_cli.geometry.rotations import angle_between

    model: list = [None] * len(names)
    err: list = [None] * len(names)
    for m, mod in enumerate(result.models):
        ks = [k for k in mod.image_ids]
        local = [names.index(result.images[k].name) for k in ks]
        Rp = np.array([mod.cam_from_world[k].R for k in ks])
        Rg = np.array([gt[i].R for i in local])
        G = _rotation_alignment(Rp, Rg)
        e = np.degrees(angle_between(Rp @ G, Rg))
        for i, v in zip(local, e):
            model[i], err[i] = m, float(v)
    return score(err, model)


def work(task) -> dict:
    scene_dir, names, variants, weights_dir, workdir, boxes = task
    import cv2
    import pycolmap

    cv2.setNumThreads(1)
    pycolmap.logging.minloglevel = 2
    from prago_cli.config import RunConfig, apply_overrides
    from prago_cli.io.conventions import rigid_from_pycolmap
    from prago_cli.pipeline import run

    rec = pycolmap.Reconstruction(str(Path(scene_dir) / "gt"))
    by_name = {im.name: im for im in rec.images.values()}
    gt = [rigid_from_pycolmap(by_name[n].cam_from_world()) for n in names]
    images = link_subset(Path(scene_dir) / "images", names, Path(workdir) / "images")
    row = {"scene": Path(scene_dir).name, "images": names}
    for v in variants:
        cfg = apply_overrides(RunConfig(seed=0, num_threads=1), [*SETTINGS[v], f"cameras.cameras_file={Path(scene_dir) / 'gt'}",
                                                                  f"networks.weights_dir={weights_dir}"])
        t0 = time.perf_counter()
        try:
            res = run(images, Path(boxes), cfg)
            s = _scored(res, names, gt)
            rep = res.stats.get("edge_reliability") if isinstance(res.stats, dict) else None
            s["alternatives_changed"] = len((rep or {}).get("alternatives", {}).get("changed", [])) if rep else 0
        except Exception as err:  # noqa: BLE001 - a run that reconstructs nothing scores 180 deg everywhere
            s = score([None] * len(names), [None] * len(names))
            s["error"] = f"{type(err).__name__}: {err}"[:200]
        s["time_s"] = time.perf_counter() - t0
        row[v] = s
    shutil.rmtree(workdir, ignore_errors=True)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--graphs", type=Path, required=True)
    ap.add_argument("--boxes", type=Path, required=True, help="the boxes folder of the graphs (prago detect per scene, <scene>.json)")
    ap.add_argument("--real-train", type=Path, default=ROOT.parent / "shared" / "data" / "real_train")
    ap.add_argument("--config", type=Path, default=ROOT / "weights" / "edges_config.json")
    ap.add_argument("--per-scene", type=int, default=10)
    ap.add_argument("--variants", nargs="+", default=["classical", "edges", "alternatives"], choices=VARIANTS)
    ap.add_argument("--scenes", nargs="+", default=None, help="only these scenes (default: all)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    require_shared_data(args.real_train)
    require_lab_files(args.graphs, args.boxes)
    for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(v, "1")

    from prago_cli.lab.edge_train import config_from_json, export_arrays, leave_one_scene_out, load_pair_samples
    from prago_cli.lab.posernet_json import iter_posernet_json
    from prago_cli.networks.weights import EDGES_FILE

    cfg, _commands, _threshold = config_from_json(json.loads(args.config.read_text()))
    folds = leave_one_scene_out(load_pair_samples(args.graphs), cfg, log=lambda m: print(m, file=sys.stderr))
    tmp = Path(tempfile.mkdtemp(prefix="prago-bench-edges-run-"))
    weights_for: dict[str, Path] = {}
    for grp, (test_s, net) in folds.items():
        d = tmp / f"weights-{grp}"
        d.mkdir()
        for f in (ROOT / "weights").iterdir():
            if f.is_file() and f.name != EDGES_FILE:
                (d / f.name).symlink_to(f)
        np.savez(d / EDGES_FILE, **export_arrays(net))
        for s in {t.scene for t in test_s}:
            weights_for[s] = d
    graphs: dict[str, list] = {}
    for _, _, g in iter_posernet_json(args.graphs):
        graphs.setdefault(g.meta["scene"], []).append(g.meta["images"])
    tasks = []
    for scene in sorted(weights_for):
        if args.scenes and scene not in args.scenes:
            continue
        for k, names in enumerate(graphs[scene][: args.per_scene]):
            tasks.append((str(args.real_train / scene), list(names), list(args.variants), str(weights_for[scene]), str(tmp / f"{scene}-{k}"),
                          str(args.boxes / f"{scene}.json")))
    rows = []
    with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        for r in pool.map(work, tasks):
            rows.append(r)
            print(f"bench: {len(rows)}/{len(tasks)} {r['scene']} " + " ".join(f"{v} {r[v]['mean180']:.2f}" for v in args.variants),
                  file=sys.stderr, flush=True)
    shutil.rmtree(tmp, ignore_errors=True)

    print("| scene | variant | graphs | mean (deg) | median | graphs < 5 deg | registered | changed (better / worse) | alternatives taken | time (median s) |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    out: dict = {"per_scene": {}, "rows": rows}
    for scene in [*sorted({r["scene"] for r in rows}), "pooled"]:
        rs = [r for r in rows if scene in ("pooled", r["scene"])]
        out["per_scene"][scene] = {}
        for v in args.variants:
            s = summary([r[v] for r in rs], [r["classical"] for r in rs] if "classical" in args.variants else None)
            s["time_median_s"] = statistics.median(r[v]["time_s"] for r in rs)
            s["alternatives_taken"] = sum(r[v]["alternatives_changed"] for r in rs if "alternatives_changed" in r[v])
            out["per_scene"][scene][v] = s
            ch = f"{s['changed']} ({s['better']} / {s['worse']})" if "changed" in s else "-"
            print(f"| {scene} | {v} | {s['graphs']} | {s['mean']:.2f} | {s['median']:.3f} | {s['graphs_under_5']} | {100 * s['registered']:.1f} % | "
                  f"{ch} | {s['alternatives_taken']} | {s['time_median_s']:.2f} |", flush=True)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The edge-reliability network on real graphs, leave-one-scene-out: its pairs' AUROC and what it does to the poses.

    python bench/bench_edges.py --graphs real_graphs_run.json --cache graphs_cache --boxes boxes
                                [--per-scene 40] [--bridge 0.1] [--json FILE]

``--graphs``, ``--cache`` and ``--boxes``: the file, evidence cache and boxes of ``prago graphs`` over
``../shared/data/real_train`` (the commands in ``weights/EDGES.md``). For each scene group an ensemble is trained
(the shipped weights' recorded config, ``weights/edges_config.json``) on the other groups; on the held-out scene's
first ``--per-scene`` graphs the lab's run (``prago graphs``' own: ``prago run``'s evidence, its affine pass included, and the classical averaging) is repeated
three ways from the cached evidence:

- ``classical``: without the network (what ``prago graphs`` recorded);
- ``weights``: every judged pair under the threshold weighted by its probability in the rotation averaging;
- ``cut``: the weights, and the bridges under ``--bridge`` left out (``networks.edge_bridge_threshold``);
- with ``--alternatives`` (issue #17 item 2), also ``alternatives``: the weights, and each verified pair under the
  threshold given candidate poses (``stages.two_view.alternative_poses``) with the network choosing among them
  (``networks.edge_alternatives``, margin ``--margin``); and ``oracle``: no network, each verified pair whose rotation
  is more than 5 deg off the ground truth given its best candidate where one is within 5 deg (what a perfect choice
  among these candidates could reach).

Each graph is scored as ``prago eval`` scores a run's ``sparse/0``: the largest model, its images' rotation errors
after the best global rotation, the other images unregistered and counted at 180 deg in the mean. Also: the mean
over the registered images only, the share of all cameras registered and under 5 deg, graphs under 5 deg, and how
many graphs each variant changed against the classical runs (an image registered differently or a rotation error
moved by more than 0.1 deg), for the better and for the worse (prago eval's mean).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, require_lab_files, require_shared_data  # noqa: E402

VARIANTS = ("classical", "weights", "cut")
ALTERNATIVE_VARIANTS = ("alternatives", "oracle")


def oracle_pairs(ev, gt, kinds: tuple[str, ...]) -> dict:
    """``ev.pairs`` with each verified pair whose rotation is more than 5 deg off the ground truth ``gt`` (cam_from_world
    per local image) replaced by its candidate (``alternative_poses``) nearest the truth, where that one is within 5 deg."""
    from prago_cli.geometry.rotations import angle_between
    from prago_cli.stages.two_view import alternative_poses

    cfg = _rcfg()
    out = dict(ev.pairs)
    for (i, j), g in ev.pairs.items():
        if g.status != "ok" or g.cam2_from_cam1 is None:
            continue
        R_true = gt[j].R @ gt[i].R.T
        err = lambda c: float(np.degrees(angle_between(c.cam2_from_cam1.R[None], R_true[None])[0]))  # noqa: E731
        if err(g) <= 5.0:
            continue
        alts = alternative_poses(g, ev.cameras[i], ev.cameras[j], ev.features[i], ev.features[j], ev.matches[(i, j)], ev.boxes[i], ev.boxes[j],
                                 cfg.two_view, cfg.seed, kinds)
        best = min((c for _, c in alts), key=err, default=None)
        if best is not None and err(best) <= 5.0:
            out[(i, j)] = best
    return out


def _rcfg():
    from prago_cli.lab.real_graphs import GraphsConfig

    return GraphsConfig().run_config()


def score(rot_err: list, model: list) -> dict:
    """One graph as ``prago eval`` scores the largest model (ties: the lowest model index)."""
    ms = [m for m in model if m is not None]
    big = max(set(ms), key=lambda v: (ms.count(v), -v)) if ms else None
    e = [x if m == big and x is not None else None for x, m in zip(rot_err, model)]
    reg = [x for x in e if x is not None]
    return {"mean180": float(np.mean([180.0 if x is None else x for x in e])), "mean_registered": float(np.mean(reg)) if reg else None,
            "registered": len(reg), "under_5": sum(x < 5.0 for x in reg), "cameras": len(e), "errors": e}


def changed(a: dict, b: dict, tol_deg: float = 0.1) -> int:
    """0 when the two runs of a graph agree (the same images registered, every rotation error within ``tol_deg``),
    else -1 when ``b`` scores better than ``a`` (prago eval's mean), +1 when worse or equal."""
    same = all((x is None) == (y is None) and (x is None or abs(x - y) <= tol_deg) for x, y in zip(a["errors"], b["errors"]))
    return 0 if same else (-1 if b["mean180"] < a["mean180"] else 1)


def summary(rows: list[dict], base: list[dict] | None = None) -> dict:
    m = [r["mean180"] for r in rows]
    regm = [r["mean_registered"] for r in rows if r["mean_registered"] is not None]
    cams = sum(r["cameras"] for r in rows)
    return {"graphs": len(rows), "mean": float(np.mean(m)), "median": float(statistics.median(m)), "graphs_under_5": sum(x < 5.0 for x in m),
            "mean_registered_only": float(np.mean(regm)) if regm else None, "registered": sum(r["registered"] for r in rows) / cams,
            "cameras_under_5": sum(r["under_5"] for r in rows) / cams,
            # against the classical runs: graphs whose poses differ by more than 0.1 deg, and of those better / worse
            **({"changed": sum(changed(a, b) != 0 for a, b in zip(base, rows)), "better": sum(changed(a, b) < 0 for a, b in zip(base, rows)),
                "worse": sum(changed(a, b) > 0 for a, b in zip(base, rows))} if base is not None else {})}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--graphs", type=Path, required=True)
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--boxes", type=Path, required=True)
    ap.add_argument("--real-train", type=Path, default=ROOT.parent / "shared" / "data" / "real_train")
    ap.add_argument("--config", type=Path, default=ROOT / "weights" / "edges_config.json")
    ap.add_argument("--per-scene", type=int, default=40)
    ap.add_argument("--bridge", type=float, default=0.1)
    ap.add_argument("--alternatives", action="store_true", help="also the alternatives and oracle variants (about 2x the time)")
    ap.add_argument("--margin", type=float, default=0.2, help="networks.edge_alternatives_margin of the alternatives variant")
    ap.add_argument("--kinds", default="in_boxes,loose,second", help="networks.edge_alternative_kinds of both variants")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    variants = VARIANTS + (ALTERNATIVE_VARIANTS if args.alternatives else ())
    require_shared_data(args.real_train)
    require_lab_files(args.graphs, args.cache, args.boxes)

    import pycolmap

    from prago_cli.evaluation import auroc
    from prago_cli.lab.edge_train import config_from_json, export_arrays, leave_one_scene_out, load_pair_samples, predict_samples
    from prago_cli.lab.posernet_json import iter_posernet_json
    from prago_cli.lab.real_graphs import EvidenceCache, GraphsConfig, load_scene, run_subset
    from prago_cli.stages.edge_reliability import ReliabilityParams

    pycolmap.logging.minloglevel = 2
    cfg, _commands, threshold = config_from_json(json.loads(args.config.read_text()))
    samples = load_pair_samples(args.graphs)
    folds = leave_one_scene_out(samples, cfg, log=lambda m: print(m, file=sys.stderr))
    graphs_by_scene: dict[str, list] = {}
    for _, _, g in iter_posernet_json(args.graphs):
        graphs_by_scene.setdefault(g.meta["scene"], []).append(g.meta["images"])
    rcfg0 = GraphsConfig().run_config()
    out: dict = {"config": dataclasses.asdict(cfg), "threshold": threshold, "bridge": args.bridge, "per_scene": {}}
    pooled: dict[str, list] = {v: [] for v in variants}
    print("| scene | pairs | AUROC | variant | graphs | mean (deg) | median | graphs < 5 deg | mean of registered | registered | cameras < 5 deg | changed (better / worse) |")
    print("|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for grp, (test_s, net) in folds.items():
        params = ReliabilityParams(export_arrays(net))
        p = predict_samples(net, test_s)
        y = np.concatenate([s.label for s in test_s]) > 0.5
        for scene_name in sorted({s.scene for s in test_s}):
            sel = np.concatenate([np.full(len(s.x), s.scene == scene_name) for s in test_s])
            au = auroc(p[sel], y[sel])
            scene = load_scene(args.real_train / scene_name, args.boxes / f"{scene_name}.json", None)
            cache = EvidenceCache.load_light(scene, rcfg0, args.cache)
            index = {im.name: k for k, im in enumerate(scene.images)}
            rows: dict[str, list] = {v: [] for v in variants}
            for names in graphs_by_scene[scene_name][: args.per_scene]:
                subset = tuple(index[n] for n in names)
                ev = cache.evidence(subset)
                gt = [scene.cam_from_world[k] for k in subset]
                for v in variants:
                    net_cfg = {"edge_threshold": threshold, "edge_bridge_threshold": args.bridge if v == "cut" else 0.0,
                               "edge_alternatives": v == "alternatives", "edge_alternatives_margin": args.margin,
                               "edge_alternative_kinds": tuple(args.kinds.split(","))}
                    rc = rcfg0.replace(networks=net_cfg)
                    if v == "oracle":
                        r = run_subset(dataclasses.replace(ev, pairs=oracle_pairs(ev, gt, tuple(args.kinds.split(",")))), gt, rc)
                    else:
                        r = run_subset(ev, gt, rc, None if v == "classical" else params)
                    rows[v].append(score(r["rot_err_deg"], r["model"]))
            out["per_scene"][scene_name] = {"pairs": int(sel.sum()), "auroc": au, **{v: summary(rows[v], rows["classical"]) for v in variants}}
            for v in variants:
                pooled[v] += rows[v]
                s = out["per_scene"][scene_name][v]
                print(f"| {scene_name} | {int(sel.sum())} | {au:.3f} | {v} | {s['graphs']} | {s['mean']:.2f} | {s['median']:.3f} | {s['graphs_under_5']} | "
                      f"{s['mean_registered_only']:.2f} | {100 * s['registered']:.1f} % | {100 * s['cameras_under_5']:.1f} % | "
                      f"{s['changed']} ({s['better']} / {s['worse']}) |", flush=True)
    out["pooled"] = {v: summary(pooled[v], pooled["classical"]) for v in variants}
    for v in variants:
        s = out["pooled"][v]
        print(f"| pooled | | | {v} | {s['graphs']} | {s['mean']:.2f} | {s['median']:.3f} | {s['graphs_under_5']} | {s['mean_registered_only']:.2f} | "
              f"{100 * s['registered']:.1f} % | {100 * s['cameras_under_5']:.1f} % | {s['changed']} ({s['better']} / {s['worse']}) |")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

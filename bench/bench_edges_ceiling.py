"""How far judging the existing pairs can take the rotation error on real graphs (issue #17): the ground truth as judge.

    python bench/bench_edges_ceiling.py --graphs real_graphs_run.json --cache graphs_cache --boxes boxes
                                        [--dev-graphs dev_graphs.json] [--per-scene 40] [--json FILE]

``--graphs``, ``--cache`` and ``--boxes``: the file, evidence cache and boxes of ``prago graphs`` over
``../shared/data/real_train`` (the commands in ``weights/EDGES.md``); ``--dev-graphs``: its TUM and fountain subsets
(boxes from each set's ``boxes.json``). On each scene's first ``--per-scene`` graphs the lab's run (``prago run``'s
evidence, its affine pass included, and the classical averaging: what ``prago graphs`` recorded) is repeated with the
verified pairs judged by the ground truth instead of a network ("wrong": the pair's rotation more than 5 deg off):

- ``classical``: no judge;
- ``judge: weights``: every wrong pair at the weight floor (0.01), as ``networks.edges`` weights the pairs it judges
  unreliable; a perfect edge network with the shipped settings;
- ``judge: drop``: every wrong pair left out;
- ``judge: drop inside``: only the wrong pairs between cameras of the largest part that the right pairs hold
  together left out (the pairs that place the other cameras kept).

And where each graph's error lies: its cameras split by whether they belong to that largest part (the most cameras
any choice among the existing pairs can place right) and whether the classical run placed them under 5 deg; each
class's cameras, mean rotation error and share of the summed error (``prago eval``'s: the largest model after the
best global rotation, unregistered images at 180 deg).

Each graph is scored as in ``bench_edges.py``. No network is trained or run; what this bounds is what any judge of
these pairs can do with the averaging's weights and drops, not what new poses can (``bench_edges.py --alternatives``).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, SHARED_DATA, require_lab_files, require_shared_data  # noqa: E402
from bench_edges import score, summary  # noqa: E402

VARIANTS = ("classical", "judge: weights", "judge: drop", "judge: drop inside")
WRONG_DEG = 5.0
CLASSES = ("in the part, under 5 deg", "in the part, wrong", "outside, under 5 deg", "outside, wrong")


def judged(ev, gt) -> tuple[dict, list[int]]:
    """({variant: pairs}, each local camera's part id) for one graph: the verified pairs' errors against ``gt``
    (cam_from_world per local image); the part: the largest set of cameras that the right pairs join."""
    from prago_cli.geometry.rotations import angle_between
    from prago_cli.stages.edge_reliability import UNRELIABLE
    from prago_cli.stages.view_graph import UnionFind

    n = len(gt)
    uf = UnionFind(n)
    err = {}
    for (i, j), g in ev.pairs.items():
        if g.status != "ok" or g.cam2_from_cam1 is None:
            continue
        err[(i, j)] = float(np.degrees(angle_between(g.cam2_from_cam1.R[None], (gt[j].R @ gt[i].R.T)[None])[0]))
        if err[(i, j)] <= WRONG_DEG:
            uf.union(i, j)
    roots = [uf.find(k) for k in range(n)]
    big = max(sorted(set(roots)), key=roots.count)
    part = [int(r == big and roots.count(big) > 1) for r in roots]
    out = {v: dict(ev.pairs) for v in VARIANTS[1:]}
    for p, e in err.items():
        if e <= WRONG_DEG:
            continue
        g = ev.pairs[p]
        out["judge: weights"][p] = dataclasses.replace(g, reliability=0.01)
        out["judge: drop"][p] = dataclasses.replace(g, status=UNRELIABLE)
        if part[p[0]] and part[p[1]]:
            out["judge: drop inside"][p] = dataclasses.replace(g, status=UNRELIABLE)
    return out, part


def by_class(cls: dict[str, list[float]]) -> dict:
    """Per camera class: its cameras, their mean rotation error (deg) and their share of the summed error."""
    total = sum(sum(x) for x in cls.values())
    return {c: {"cameras": len(cls[c]), "mean_deg": float(np.mean(cls[c])) if cls[c] else None,
                "share_of_error": float(sum(cls[c]) / total) if total else 0.0} for c in CLASSES}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--graphs", type=Path, required=True)
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--boxes", type=Path, required=True)
    ap.add_argument("--dev-graphs", type=Path, default=None)
    ap.add_argument("--real-train", type=Path, default=SHARED_DATA / "real_train")
    ap.add_argument("--per-scene", type=int, default=40)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    require_shared_data(args.real_train)
    require_lab_files(args.graphs, args.cache, args.boxes, *([args.dev_graphs] if args.dev_graphs else []))

    import pycolmap

    from prago_cli.lab.posernet_json import iter_posernet_json
    from prago_cli.lab.real_graphs import EvidenceCache, GraphsConfig, load_scene, run_subset

    pycolmap.logging.minloglevel = 2
    rcfg = GraphsConfig().run_config()
    scenes: dict[str, tuple[Path, Path, list]] = {}
    for path, dev in ((args.graphs, False), (args.dev_graphs, True)):
        if path is None:
            continue
        for _, _, g in iter_posernet_json(path):
            name = g.meta["scene"]
            root = SHARED_DATA / name if dev else args.real_train / name
            boxes = root / "boxes.json" if dev else args.boxes / f"{name}.json"
            scenes.setdefault(name, (root, boxes, []))[2].append(g.meta["images"])
    out: dict = {"per_scene": {}, "wrong_deg": WRONG_DEG}
    pooled: dict[str, list] = {v: [] for v in VARIANTS}
    pooled_cls: dict[str, list] = collections.defaultdict(list)
    print("| scene | variant | graphs | mean (deg) | median | graphs < 5 deg | cameras < 5 deg | change | changed (better / worse) |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    lines = []
    for name, (root, boxes, graphs) in scenes.items():
        scene = load_scene(root, boxes, None)
        cache = EvidenceCache.load_light(scene, rcfg, args.cache)
        index = {im.name: k for k, im in enumerate(scene.images)}
        rows: dict[str, list] = {v: [] for v in VARIANTS}
        cls: dict[str, list] = collections.defaultdict(list)
        for names in graphs[: args.per_scene]:
            subset = tuple(index[n] for n in names)
            ev = cache.evidence(subset)
            gt = [scene.cam_from_world[k] for k in subset]
            variants, part = judged(ev, gt)
            for v in VARIANTS:
                r = run_subset(ev if v == "classical" else dataclasses.replace(ev, pairs=variants[v]), gt, rcfg)
                rows[v].append(score(r["rot_err_deg"], r["model"]))
            for k, e in enumerate(rows["classical"][-1]["errors"]):
                e = 180.0 if e is None else e
                cls[CLASSES[2 * (1 - part[k]) + (e > WRONG_DEG)]].append(e)
        out["per_scene"][name] = {v: summary(rows[v], rows["classical"]) for v in VARIANTS}
        out["per_scene"][name]["error_by_camera_class"] = by_class(cls)
        for v in VARIANTS:
            pooled[v] += rows[v]
            _print_row(name, v, out["per_scene"][name][v], out["per_scene"][name]["classical"])
        for c in CLASSES:
            pooled_cls[c] += cls[c]
        lines.append((name, out["per_scene"][name]["error_by_camera_class"]))
    out["pooled"] = {v: summary(pooled[v], pooled["classical"]) for v in VARIANTS}
    for v in VARIANTS:
        _print_row("pooled (real_train)" if args.dev_graphs is None else "pooled", v, out["pooled"][v], out["pooled"]["classical"])
    out["pooled"]["error_by_camera_class"] = by_class(pooled_cls)
    lines.append(("pooled", out["pooled"]["error_by_camera_class"]))
    print()
    print("| scene | " + " | ".join(f"{c}: cameras, mean, share" for c in CLASSES) + " |")
    print("|---|" + "---:|" * len(CLASSES))
    for name, by in lines:
        cells = [f"{by[c]['cameras']}, {by[c]['mean_deg']:.1f}, {100 * by[c]['share_of_error']:.0f} %" if by[c]["cameras"] else "0" for c in CLASSES]
        print(f"| {name} | " + " | ".join(cells) + " |")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


def _print_row(name: str, v: str, s: dict, base: dict) -> None:
    change = "" if v == "classical" else f"{100 * (s['mean'] - base['mean']) / base['mean']:+.1f} %" if base["mean"] else ""
    print(f"| {name} | {v} | {s['graphs']} | {s['mean']:.2f} | {s['median']:.3f} | {s['graphs_under_5']} | {100 * s['cameras_under_5']:.1f} % | "
          f"{change} | {s['changed']} ({s['better']} / {s['worse']}) |", flush=True)


if __name__ == "__main__":
    sys.exit(main())

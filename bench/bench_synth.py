"""Synthetic graph generator: speed, the issue's statistics, classical averaging on raw inputs, box realism.

    python bench/bench_synth.py [--graphs 1000] [--workers 2] [--full] [--skip-real-boxes]
                                [--workdir .bench_cache/synth] [--json FILE]

1. **Speed.** ``--graphs`` (1000) default-setting test graphs (seed 0, ``--regime paper``) generated with
   ``--workers`` (2) processes and written to ``WORKDIR/test_default.json``: wall time, CPU time, the
   estimate for the paper's 14,000 + 7,000 graphs from it (wall time scaled by the graph count), and the
   load average (the machine is shared: a busy machine inflates wall times). ``--full`` then runs the
   real thing once: ``prago synth graphs --num-graphs 14000 --num-test 7000`` in a subprocess, timed
   (do not measure anything else meanwhile).
2. **The issue's statistics** on those graphs (``prago synth stats``): cameras, edges, connectivity,
   boxes, matched detections, ``feature_5pt`` / ``bb_centre_5pt`` errors; the histogram PNG.
3. **Support vs error**: ``feature_5pt`` rotation error by inlier count, for the default (paper) set and
   for ``--box-graphs`` graphs of the ``clean`` regime (sub-degree errors on well-supported pairs, wrong
   weak edges), with the clean set's statistics.
4. **Classical averaging on the raw ``feature_5pt`` edges**: robust IRLS rotation averaging
   (``rotation_averaging.average_rotations``, edge weights = inlier counts), BATA on the resulting
   rotations (``translation_averaging``), EIG-SE3 on rotations (unweighted, as the paper's baseline), and
   EIG-SE3 on full poses with ground-truth translation norms (an oracle, for reference). Per graph
   ``evaluation.evaluate`` (rotation: robust global alignment; positions: positive-scale Sim(3)); cameras
   outside the largest component of the estimated edges count as unregistered (180 degrees). Reported as
   the paper does: median over graphs of the per-graph mean error, and the share of graphs below
   3/5/10/30/45 degrees.
5. **Real vs synthetic boxes**: count per image, size, aspect, overlap of the proposals in
   ``../shared/data/*/boxes.json``, and matched boxes per image pair from prago's own association on real
   SIFT matches (``features`` + ``box_association``), beside the synthetic detector-like and proposal-like
   boxes (``--box-style``), 200 graphs each. Needs ``../shared/data``; without it the script says so and
   exits (2) unless ``--skip-real-boxes``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, SHARED_DATA  # noqa: E402

from prago_cli.lab.eig_se3 import eig_rotations, eig_se3  # noqa: E402
from prago_cli.evaluation import evaluate, summarize  # noqa: E402
from prago_cli.geometry.rigid import Rigid3  # noqa: E402
from prago_cli.lab.posernet_json import PoserGraph, iter_posernet_json  # noqa: E402
from prago_cli.stages.rotation_averaging import RotationAveragingConfig, average_rotations  # noqa: E402
from prago_cli.lab.synth.stats import GraphStats, box_statistics, plot_histograms  # noqa: E402
from prago_cli.stages.translation_averaging import BataConfig, average_translations, edge_directions  # noqa: E402
from prago_cli.stages.view_graph import connected_components  # noqa: E402

PAPER_SPLIT = (14000, 7000)
SYNTH_CLI = [sys.executable, "-c", "import sys; from prago_cli.lab.synth.commands import synth; sys.exit(synth())"]


def _f(v, nd: int = 2, pct: bool = False) -> str:
    if v is None:
        return "-"
    return f"{100 * v:.1f} %" if pct else f"{v:.{nd}f}"


def _table(rows: list[list[str]], head: list[str]) -> str:
    w = [max(len(str(r[k])) for r in rows + [head]) for k in range(len(head))]
    line = lambda r: "  ".join(str(c).rjust(w[k]) if k else str(c).ljust(w[k]) for k, c in enumerate(r))  # noqa: E731
    return "\n".join([line(head), line(["-" * x for x in w])] + [line(r) for r in rows])


def run_synth(args: list[str]) -> tuple[float, float, str]:
    """Run ``prago synth ...`` in a subprocess: (wall s, CPU s of the children, stderr tail)."""
    t0 = time.perf_counter()
    c0 = os.times()
    proc = subprocess.run(SYNTH_CLI + args, capture_output=True, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    c1 = os.times()
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"prago synth {' '.join(args)} failed ({proc.returncode}): {proc.stderr.strip()[-500:]}")
    return wall, (c1.children_user - c0.children_user) + (c1.children_system - c0.children_system), proc.stdout


# ------------------------------------------------------------------------------------------- averaging


def _largest_component(n: int, edges: np.ndarray) -> list[int]:
    return connected_components(n, [(int(a), int(b)) for a, b in edges])[0]


def average_graph(g: PoserGraph, source: str = "feature_5pt", ra_cfg: RotationAveragingConfig = RotationAveragingConfig(),
                  bata_cfg: BataConfig = BataConfig()) -> dict[str, dict]:
    """Classical averaging of one graph's ``source`` edges: {method: evaluate(...) result}."""
    n = g.num_cameras
    names = [c.cam_id for c in g.cameras]
    gt = {c.cam_id: c.cam_from_world for c in g.cameras}
    pairs, poses, idx = g.edge_arrays(source)
    out: dict[str, dict] = {}
    comp = _largest_component(n, pairs) if len(pairs) else [0]
    local = {v: k for k, v in enumerate(comp)}
    keep = [k for k, (a, b) in enumerate(pairs) if a in local and b in local]
    e_loc = np.array([[local[int(pairs[k, 0])], local[int(pairs[k, 1])]] for k in keep], dtype=np.int64).reshape(-1, 2)
    R_rel = np.array([poses[k].R for k in keep]).reshape(-1, 3, 3)
    t_rel = np.array([poses[k].t for k in keep]).reshape(-1, 3)
    w = np.array([max(1.0, float(g.edges[idx[k]].support.get("num_inliers", 1))) for k in keep])
    m = len(comp)
    if m >= 2 and len(e_loc):
        # robust IRLS (GLOMAP-style) with inlier-count weights, then BATA
        R_irls = average_rotations(m, e_loc, R_rel, weights=w, cfg=ra_cfg, seed=0)
        c = average_translations(m, e_loc, edge_directions(R_irls, e_loc, t_rel), cfg=bata_cfg)
        pred = {names[comp[k]]: Rigid3(R_irls[k], -R_irls[k] @ c[k]) for k in range(m)}
        out["IRLS + BATA"] = evaluate(gt, pred, names)
        # EIG-SE3 on rotations (unweighted), BATA for positions
        R_eig = eig_rotations(m, e_loc, R_rel)
        c_e = average_translations(m, e_loc, edge_directions(R_eig, e_loc, t_rel), cfg=bata_cfg)
        out["EIG-SE3 rot + BATA"] = evaluate(gt, {names[comp[k]]: Rigid3(R_eig[k], -R_eig[k] @ c_e[k]) for k in range(m)}, names)
        # EIG-SE3 on full poses with ground-truth translation norms (oracle scale)
        norms = np.array([np.linalg.norm(g.edges[idx[k]].ground_truth.t) for k in keep])
        P = eig_se3(m, e_loc, [Rigid3(R_rel[k], t_rel[k]) for k in range(len(keep))], translation_norms=norms)
        out["EIG-SE3 (GT norms)"] = evaluate(gt, {names[comp[k]]: P[k] for k in range(m)}, names)
    else:
        for key in ("IRLS + BATA", "EIG-SE3 rot + BATA", "EIG-SE3 (GT norms)"):
            out[key] = evaluate(gt, {names[comp[0]]: gt[names[comp[0]]]} if m else {}, names)
    out["_registered"] = {"n": m}
    return out


def _average_one(args: tuple[PoserGraph, str]) -> tuple[dict, int]:
    g, source = args
    r = average_graph(g, source)
    return r, g.num_cameras


def averaging_section(path: Path, source: str = "feature_5pt", split: str | None = None, workers: int = 2) -> dict:
    import multiprocessing as mp

    per: dict[str, list[dict]] = {}
    partial = 0
    t0 = time.perf_counter()
    n = 0
    todo = ((g, source) for _s, _k, g in iter_posernet_json(path, None if split is None else [split]))
    with mp.get_context("fork").Pool(max(1, workers)) as pool:
        for r, n_cams in pool.imap(_average_one, todo, chunksize=8):
            partial += int(r.pop("_registered")["n"] < n_cams)
            for key, v in r.items():
                v.pop("per_image", None)
                v.pop("definitions", None)
                per.setdefault(key, []).append(v)
            n += 1
    res = {k: summarize(v) for k, v in per.items()}
    for v in res.values():
        v.pop("definitions", None)
    return {"source": source, "num_graphs": n, "graphs_split_by_missing_edges": partial, "seconds": time.perf_counter() - t0, "methods": res}


def print_averaging(av: dict) -> None:
    rows = []
    for name, s in av["methods"].items():
        rows.append([name, _f(s["rot_median_graph_mean_deg"]), *(_f(s["rot_pct_below"][k], 1) for k in ("3", "5", "10", "30", "45")),
                     _f(s["pos_median_graph_mean_m"], 3)])
    print(f"\nclassical averaging on raw {av['source']} edges, {av['num_graphs']} graphs "
          f"({av['graphs_split_by_missing_edges']} split by missing estimates: cameras outside the largest component count as 180 deg)")
    print(_table(rows, ["method", "rot median of graph means (deg)", "<3°", "<5°", "<10°", "<30°", "<45°", "pos median (m)"]))
    print("paper, raw inputs (7-Scenes): RAGO+BATA 5.09 deg / 0.60 m, NeuRoRA+BATA 5.84 / 0.61, EIG-SE3 25.22 / 0.61")


# ------------------------------------------------------------------------------------------- statistics


def print_stats(st: dict) -> None:
    e, m, b = st["edges_per_graph"], st["matched_per_edge"], st["boxes_per_image"]
    print(f"\n{st['num_graphs']} graphs: cameras per graph {st['cameras_per_graph']['mean']:.2f} "
          f"(min {st['cameras_per_graph']['min']:.0f}, max {st['cameras_per_graph']['max']:.0f}); edges per graph mean {e['mean']:.2f}, "
          f"median {e['p50']:.0f} [p10 {e['p10']:.0f}, p90 {e['p90']:.0f}]; single component {100 * st['single_component_share']:.1f} %")
    print(f"boxes per image mean {b['mean']:.1f} (median {b['p50']:.0f}); matched detections per edge mean {m['mean']:.1f}, "
          f"median {m['p50']:.0f} [p10 {m['p10']:.0f}, p90 {m['p90']:.0f}]")
    if "support" in st:
        s = st["support"]
        print(f"keypoints per edge median {s['num_keypoints']['p50']:.0f}, inliers median {s['num_inliers']['p50']:.0f}")
    rows = []
    for name, s in st["sources"].items():
        r = s["rot_err_deg"]
        rows.append([name, str(s["num_edges"]), _f(s["missing_share"], pct=True), _f(r["median"]), f"{_f(r['p25'], 1)}/{_f(r['p75'], 1)}/{_f(r['p90'], 1)}",
                     _f(s["rot_share_above_30"], pct=True), _f(s["rot_share_above_150"], pct=True), _f(s["trans_err_deg"]["median"]),
                     _f(s["trans_share_above_90"], pct=True), _f(s["graph_mean_rot_err_deg_median"])])
    print(_table(rows, ["source", "edges", "missing", "rot median", "p25/p75/p90", ">30°", ">150°", "tr median", "tr >90°", "graph-mean rot median"]))


def file_stats(path: Path, split: str | None = None) -> GraphStats:
    acc = GraphStats()
    for _s, _k, g in iter_posernet_json(path, None if split is None else [split]):
        acc.add(g)
    return acc


def support_section(path: Path) -> dict:
    """feature_5pt rotation error by inlier count (the clean regime's claim: sub-degree strong edges, wrong weak ones)."""
    import math

    from prago_cli.geometry.rotations import angle_between

    rows = []
    for _s, _k, g in iter_posernet_json(path):
        for e in g.edges:
            p = e.estimates.get("feature_5pt")
            if p is not None:
                rows.append((int(e.support.get("num_inliers", 0)), math.degrees(float(angle_between(p.R, e.ground_truth.R)))))
    a = np.array(rows, dtype=np.float64).reshape(-1, 2)
    out = {}
    for lo, hi in ((0, 15), (15, 30), (30, 60), (60, 10**9)):
        m = (a[:, 0] >= lo) & (a[:, 0] < hi)
        e = a[m, 1]
        out[f"{lo}-{hi if hi < 10**9 else 'inf'}"] = {
            "num_edges": int(m.sum()), "median_deg": float(np.median(e)) if len(e) else None,
            "share_above_20": float(np.mean(e > 20)) if len(e) else None,
            "share_20_70": float(np.mean((e > 20) & (e < 70))) if len(e) else None}
    m = a[:, 0] >= 30
    out["at_least_30_inliers_median_deg"] = float(np.median(a[m, 1])) if m.any() else None
    return out


def print_support(name: str, sup: dict) -> None:
    rows = [[k, str(v["num_edges"]), _f(v["median_deg"]), _f(v["share_above_20"], pct=True), _f(v["share_20_70"], pct=True)]
            for k, v in sup.items() if isinstance(v, dict)]
    print(f"\n{name}: feature_5pt rotation error by inlier count; median over edges with >= 30 inliers "
          f"{_f(sup['at_least_30_inliers_median_deg'])} deg (TUM pairs with SIFT + MAGSAC: 0.4 deg, platform.md 7)")
    print(_table(rows, ["inliers", "edges", "median (deg)", ">20°", "20-70°"]))


# ------------------------------------------------------------------------------------------- boxes


def real_box_section() -> dict:
    from prago_cli.stages.box_association import associate_boxes
    from prago_cli.stages.features import extract_features, match_all_pairs
    from prago_cli.io.boxes import load_boxes
    from prago_cli.io.images import list_images

    out = {}
    for ds in sorted(p for p in SHARED_DATA.iterdir() if (p / "boxes.json").is_file() and (p / "images").is_dir()):
        images = list_images(ds / "images")
        boxes, _w = load_boxes(ds / "boxes.json", images)
        st = box_statistics([boxes[k].xyxy for k in range(len(images))], [(im.width, im.height) for im in images])
        feats = extract_features(images)
        matches = match_all_pairs(feats)
        counts = [len(associate_boxes(feats[i].keypoints, feats[j].keypoints, m, boxes[i], boxes[j])) for (i, j), m in sorted(matches.items())]
        c = np.asarray(counts)
        st["matched_per_pair"] = {"mean": float(c.mean()), **{f"p{q}": float(np.percentile(c, q)) for q in (10, 25, 50, 75, 90)},
                                  "share_at_least_3": float(np.mean(c >= 3)), "num_pairs": int(len(c))}
        out[ds.name] = st
    return out


def synthetic_box_stats(path: Path) -> dict:
    boxes, sizes, matched = [], [], []
    for _s, _k, g in iter_posernet_json(path):
        boxes += list(g.detections)
        sizes += [(c.width, c.height) for c in g.cameras]
        matched += [e.num_matched_boxes for e in g.edges]
    st = box_statistics(boxes, sizes)
    c = np.asarray(matched)
    st["matched_per_pair"] = {"mean": float(c.mean()), **{f"p{q}": float(np.percentile(c, q)) for q in (10, 25, 50, 75, 90)},
                              "share_at_least_3": 1.0, "num_pairs": int(len(c)), "note": "covisible pairs (edges) only"}
    return st


def print_boxes(rows_in: dict[str, dict]) -> None:
    rows = []
    for name, st in rows_in.items():
        mp = st["matched_per_pair"]
        rows.append([name, _f(st["count"]["p50"], 0), f"{_f(st['width_frac']['p50'])} [{_f(st['width_frac']['p10'])}, {_f(st['width_frac']['p90'])}]",
                     f"{_f(st['height_frac']['p50'])} [{_f(st['height_frac']['p10'])}, {_f(st['height_frac']['p90'])}]",
                     f"{_f(st['area_frac']['p50'], 3)} [{_f(st['area_frac']['p10'], 3)}, {_f(st['area_frac']['p90'], 3)}]",
                     f"{_f(st['aspect']['p50'])} [{_f(st['aspect']['p10'])}, {_f(st['aspect']['p90'])}]",
                     f"{_f(st['max_iou']['p50'])} [{_f(st['max_iou']['p10'])}, {_f(st['max_iou']['p90'])}]",
                     _f(st["nested_share"], pct=True), f"{_f(mp['p50'], 0)} [{_f(mp['p10'], 0)}, {_f(mp['p90'], 0)}]"])
    print(_table(rows, ["boxes", "per image", "w/W median [p10, p90]", "h/H", "area/image", "aspect w/h", "max IoU with another",
                        "nested", "matched per pair"]))
    print("real: matched per pair over all image pairs (prago's association on SIFT); synthetic: over covisible pairs (>= 3 matches)")


# ------------------------------------------------------------------------------------------- main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--graphs", type=int, default=1000, help="default-setting test graphs for speed, statistics and averaging")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--full", action="store_true", help="also generate the paper's 14,000 + 7,000 graphs once, timed")
    ap.add_argument("--skip-real-boxes", action="store_true", help="run without ../shared/data (no real-box comparison)")
    ap.add_argument("--box-graphs", type=int, default=200, help="graphs per synthetic box style in the comparison")
    ap.add_argument("--workdir", type=Path, default=ROOT / ".bench_cache" / "synth")
    ap.add_argument("--json", type=Path, default=None, help="write all results here")
    a = ap.parse_args()
    if not a.skip_real_boxes and not SHARED_DATA.is_dir():
        print(f"bench_synth: {SHARED_DATA} is absent: the real-box comparison needs ../shared/data/*/boxes.json and the images "
              "(not part of this repository). Nothing was measured; rerun with --skip-real-boxes for the rest.", file=sys.stderr)
        sys.exit(2)
    a.workdir.mkdir(parents=True, exist_ok=True)
    results: dict = {}

    # 1. speed on the default test set
    test = a.workdir / "test_default.json"
    load0 = os.getloadavg()
    wall, cpu, _ = run_synth(["graphs", "-o", str(test), "--split", "test", "--num-graphs", str(a.graphs), "--seed", "0",
                              "--workers", str(a.workers), "--overwrite", "-q"])
    load1 = os.getloadavg()
    total = sum(PAPER_SPLIT)
    speed = {"graphs": a.graphs, "workers": a.workers, "wall_s": wall, "cpu_s": cpu, "graphs_per_s": a.graphs / wall,
             "cpu_ms_per_graph": 1000 * cpu / a.graphs, "estimate_full_wall_min": wall / a.graphs * total / 60,
             "estimate_full_cpu_bound_min": cpu / a.graphs * total / a.workers / 60,
             "load_avg_before_after": [load0[0], load1[0]], "file_mb": test.stat().st_size / 1e6}
    results["speed"] = speed
    print(f"speed: {a.graphs} default test graphs with {a.workers} workers in {wall:.1f} s wall ({a.graphs / wall:.2f} graphs/s), "
          f"{1000 * cpu / a.graphs:.0f} ms CPU per graph; file {speed['file_mb']:.1f} MB; load average {load0[0]:.1f} -> {load1[0]:.1f}")
    print(f"estimate for {PAPER_SPLIT[0]} + {PAPER_SPLIT[1]} graphs: {speed['estimate_full_wall_min']:.1f} min at this wall rate, "
          f"{speed['estimate_full_cpu_bound_min']:.1f} min if {a.workers} cores were free (CPU time / {a.workers}); target < 30 min")

    # 2. statistics
    acc = file_stats(test)
    st = acc.result()
    png = a.workdir / "test_default_hist.png"
    plot_histograms(st, png, title=f"{a.graphs} default synthetic test graphs (paper regime)")
    st["plot"] = str(png)
    results["stats"] = st
    print_stats(st)
    print(f"histograms: {png}")

    # 3. classical averaging on the raw feature_5pt edges
    av = averaging_section(test, workers=a.workers)
    results["averaging"] = av
    print_averaging(av)

    results["support_paper"] = support_section(test)
    print_support("paper regime (default)", results["support_paper"])
    clean = a.workdir / "test_clean.json"
    run_synth(["graphs", "-o", str(clean), "--split", "test", "--num-graphs", str(a.box_graphs), "--seed", "2",
               "--regime", "clean", "--workers", str(a.workers), "--overwrite", "-q"])
    results["support_clean"] = support_section(clean)
    print_support(f"clean regime ({a.box_graphs} graphs)", results["support_clean"])
    results["stats_clean"] = file_stats(clean).result()
    print_stats(results["stats_clean"])

    # 4. boxes: real vs synthetic
    if not a.skip_real_boxes:
        rows = {}
        real = real_box_section()
        for k, v in real.items():
            rows[f"real {k}"] = v
        for style in ("detector", "proposal"):
            p = a.workdir / f"boxes_{style}.json"
            run_synth(["graphs", "-o", str(p), "--split", "test", "--num-graphs", str(a.box_graphs), "--seed", "1",
                       "--box-style", style, "--workers", str(a.workers), "--overwrite", "-q"])
            rows[f"synthetic {style}"] = synthetic_box_stats(p)
        rows["synthetic default mix"] = synthetic_box_stats(test)
        results["boxes"] = rows
        print()
        print_boxes(rows)

    # 5. the full paper-sized run
    if a.full:
        full = a.workdir / "paper_split.json"
        print(f"\nfull run: {PAPER_SPLIT[0]} train + {PAPER_SPLIT[1]} test graphs ...", flush=True)
        l0 = os.getloadavg()
        wall, cpu, _ = run_synth(["graphs", "-o", str(full), "--split", "train", "--num-graphs", str(PAPER_SPLIT[0]),
                                  "--num-test", str(PAPER_SPLIT[1]), "--seed", "0", "--workers", str(a.workers), "--overwrite", "-q"])
        l1 = os.getloadavg()
        results["full"] = {"wall_s": wall, "cpu_s": cpu, "file_mb": full.stat().st_size / 1e6, "load_avg_before_after": [l0[0], l1[0]]}
        print(f"full run: {wall / 60:.1f} min wall, {cpu / 60:.1f} min CPU, file {full.stat().st_size / 1e6:.0f} MB, "
              f"load average {l0[0]:.1f} -> {l1[0]:.1f} (target < 30 min)")

    if a.json:
        a.json.write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()

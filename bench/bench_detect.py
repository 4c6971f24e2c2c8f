"""How ``prago run`` does with ``prago detect`` boxes against the boxes shipped in ../shared/data.

    python bench/bench_detect.py [--sets tum_fr3_office strecha_fountain] [--limit N]
                                 [--variants shipped fast fast-seed1 single fast-top50 ...]
                                 [--workdir DIR] [--json FILE]

For every data set, each detect variant is run once over all its images (in this process, one worker,
so the time per image is the single-process cost; boxes cached in the work folder with their timing).
Then, for every subset of ``subsets.json`` (the first ``--limit``), ``prago run`` is run in a fresh
process (the real command line, ``python -m prago_cli run``, known PINHOLE intrinsics of gt/) with each
variant's boxes, and scored with ``prago eval``'s metrics. The table: median over subsets of the per-subset mean rotation error,
% of subsets below 5 degrees, registration rate (subsets with all 8 images registered), median of the
per-subset mean position error, detect time per image, mean ``prago run`` process wall time.

Variants: ``shipped`` (the set's boxes.json), and ``prago detect`` configurations named in VARIANTS
(``fast``: the shipped recipe, top 30; ``fast-top50``: ``prago detect``'s default; ``-seedK``: another
seed of selective search's ranking, to see how much of a difference is chance).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, cli_run, fmt, gt_intrinsics, link_subset, require_shared_data  # noqa: E402

from prago_cli.detect import DetectConfig, detect_boxes  # noqa: E402
from prago_cli.evaluation import evaluate, evaluate_model_dir, load_poses, summarize  # noqa: E402
from prago_cli.io.boxes import save_boxes  # noqa: E402
from prago_cli.io.images import list_images  # noqa: E402

# name -> DetectConfig (None: the shipped boxes.json). "fast" is the shipped boxes' recipe (top 30);
# "fast-top50" is `prago detect`'s default.
VARIANTS: dict[str, DetectConfig | None] = {
    "shipped": None,
    "fast": DetectConfig(top_n=30),
    "fast-seed1": DetectConfig(top_n=30, seed=1),
    "fast-seed2": DetectConfig(top_n=30, seed=2),
    "single": DetectConfig(method="single", top_n=30),
    "fast-top50": DetectConfig(top_n=50),
    "fast-top50-seed1": DetectConfig(top_n=50, seed=1),
    "fast-top50-seed2": DetectConfig(top_n=50, seed=2),
    "fast-top80": DetectConfig(top_n=80),
    "single-top50": DetectConfig(method="single", top_n=50),
    "quality": DetectConfig(method="quality", top_n=30),
}
DEFAULT_VARIANTS = ("shipped", "fast", "fast-seed1", "single", "fast-top50")


def variant_boxes(dataset: Path, name: str, workdir: Path) -> tuple[Path, dict]:
    """The boxes file of a variant on a whole data set, and its detection stats (cached)."""
    cfg = VARIANTS[name]
    if cfg is None:
        return dataset / "boxes.json", {"s_per_image": None, "boxes_per_image": _mean_boxes(dataset / "boxes.json")}
    out = workdir / dataset.name / "boxes" / f"{name}.json"
    stats_path = out.with_suffix(".stats.json")
    if out.exists() and stats_path.exists():
        return out, json.loads(stats_path.read_text())
    images = list_images(dataset / "images")
    t0 = time.perf_counter()
    boxes = detect_boxes(images, cfg)
    per_image = (time.perf_counter() - t0) / len(images)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_boxes(out, [im.name for im in images], boxes)
    stats = {"s_per_image": per_image, "boxes_per_image": statistics.mean(len(b) for b in boxes)}
    stats_path.write_text(json.dumps(stats))
    print(f"{dataset.name}: detect {name}: {per_image:.2f} s/image, {stats['boxes_per_image']:.1f} boxes/image",
          file=sys.stderr, flush=True)
    return out, stats


def _mean_boxes(path: Path) -> float:
    images = json.loads(path.read_text())["images"]
    return statistics.mean(len(v) for v in images.values())


def score(gt_dir: Path, out: Path, names: list[str], ok: bool) -> dict:
    """``prago eval``'s metrics; a failed run (or no model) counts every image as unregistered."""
    if ok:
        try:
            return evaluate_model_dir(gt_dir, out, names)
        except Exception:  # noqa: BLE001 - no model written
            pass
    return evaluate(load_poses(gt_dir), {}, names)


def bench_set(dataset: Path, workdir: Path, limit: int | None, variants: list[str]) -> dict:
    subsets = json.loads((dataset / "subsets.json").read_text())
    model, params = gt_intrinsics(dataset)
    params_s = ",".join(f"{p:g}" for p in params)
    boxes = {v: variant_boxes(dataset, v, workdir) for v in variants}
    rows: dict[str, list[dict]] = {v: [] for v in variants}
    runs: dict[str, list[dict]] = {v: [] for v in variants}
    items = sorted(subsets["subsets"].items())[:limit]
    for gid, names in items:
        base = workdir / dataset.name / gid
        images = link_subset(dataset / "images", names, base / "images")
        for v in variants:
            out = base / v
            r = cli_run([str(images), str(boxes[v][0]), "--camera-model", model, "--camera-params", params_s], out, check=False)
            runs[v].append(r)
            rows[v].append(score(dataset / "gt", out, names, "error" not in r))
        line = "  ".join(f"{v} {rows[v][-1]['rot_mean_deg']:.3f}" for v in variants)
        print(f"{dataset.name} {gid}: {line}", file=sys.stderr, flush=True)
    return {"rows": rows, "runs": runs, "detect": {v: boxes[v][1] for v in variants}, "subsets": [g for g, _ in items]}


def print_table(name: str, res: dict) -> dict:
    n = len(res["subsets"])
    print(f"\n## {name} ({n} subsets of 8 images)\n")
    print("| boxes | boxes/image | detect (s/image) | η rot (deg) | < 5° | registered all | η pos (m) | run time (s) |")
    print("|---|---|---|---|---|---|---|---|")
    out = {}
    for v, rows in res["rows"].items():
        s = summarize(rows)
        walls = [r["wall_s"] for r in res["runs"][v] if "wall_s" in r]
        failed = sum("error" in r for r in res["runs"][v])
        d = res["detect"][v]
        out[v] = {"summary": s, "detect": d, "mean_run_s": statistics.mean(walls) if walls else None, "failed_runs": failed}
        print(f"| {v} | {d['boxes_per_image']:.1f} | {fmt(d['s_per_image'])} | {fmt(s['rot_median_graph_mean_deg'], 3)} | "
              f"{s['rot_pct_below']['5']:.0f} % | {100 * s['registration_rate']:.0f} % | {fmt(s['pos_median_graph_mean_m'], 3)} | "
              f"{fmt(out[v]['mean_run_s'])}{f' ({failed} failed)' if failed else ''} |")
    print("\nη: median over subsets of the per-subset mean error; < 5°: % of subsets whose mean rotation error is "
          "below 5°; registered all: % of subsets with every image registered; detect time: one process, one worker, "
          "on this shared 2-core machine; run time: `prago run` process wall time (imports included).")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=None, help="folder of the data sets (default ../shared/data)")
    ap.add_argument("--sets", nargs="*", default=["tum_fr3_office", "strecha_fountain"])
    ap.add_argument("--limit", type=int, default=None, help="only the first N subsets of each set (default: all 20)")
    ap.add_argument("--variants", nargs="*", default=list(DEFAULT_VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--workdir", type=Path, default=ROOT / ".bench_cache" / "detect")
    ap.add_argument("--json", type=Path, default=None, help="also write the summaries and per-subset metrics here")
    args = ap.parse_args()
    data = require_shared_data(args.data) if args.data else require_shared_data()
    report = {}
    for name in args.sets:
        res = bench_set(data / name, args.workdir, args.limit, args.variants)
        report[name] = {"summary": print_table(name, res), "subsets": res["subsets"],
                        "per_subset": {v: [{k: r[k] for k in ("n_images", "n_registered", "rot_mean_deg", "pos_mean_m")} for r in rows]
                                       for v, rows in res["rows"].items()}}
    if args.json:
        args.json.write_text(json.dumps(report, indent=1, default=float))


if __name__ == "__main__":
    main()

"""Accuracy and speed of ``prago run`` on the seeded 8-image subsets of ../shared/data, side by side with
COLMAP's global SfM (GLOMAP, ``pycolmap.global_mapping``) on the same images and known intrinsics.

    python bench/bench_pipeline.py [--sets tum_fr3_office strecha_fountain] [--limit N] [--no-glomap]
                                   [--pipelines prago,prago classical,prago+BA] [--weights DIR]
                                   [--workdir DIR] [--json FILE] [--prago-args "--features asift"]

For every subset of ``subsets.json``: ``prago run`` (the initialisation, with the PRAGO networks when the
weights load), the classical path (``--no-refine --rotation-averaging irls``) and ``prago run --bundle-adjust``,
each the real command line in a fresh process (``python -m prago_cli run``; wall time from outside, per-stage
time and peak memory from its ``prago_run.json``), and GLOMAP without and with its
bundle adjustment (measured here, cached in the work folder; ``subsets.json``'s own record is printed
too). Every output is scored with ``prago eval``'s metrics; the table is the paper's form: median over
subsets of the per-subset mean rotation error, the share of subsets below 3/5/10/30/45 degrees, the
registration rate (subsets with every image registered), and position errors in metres.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, cli_run, fmt, gt_intrinsics, link_subset, outside_pipeline_s, peak_total, require_shared_data, run_worker  # noqa: E402

from prago_cli.evaluation import evaluate_model_dir, find_models, load_poses, summarize  # noqa: E402

PIPELINES = ("prago", "prago classical", "prago+BA", "GLOMAP no BA", "GLOMAP")
# prago's variants: the default (the PRAGO networks whenever the weights load) and the classical path
PRAGO_FLAGS = {"prago": [], "prago classical": ["--no-refine", "--rotation-averaging", "irls"], "prago+BA": ["--bundle-adjust"]}


def evaluate_output(gt_dir: Path, out: Path, names: list[str]) -> dict:
    try:
        find_models(out)
    except Exception:  # nothing reconstructed: every image is unregistered
        gt = load_poses(gt_dir)
        from prago_cli.evaluation import evaluate

        return evaluate(gt, {}, names)
    return evaluate_model_dir(gt_dir, out, names)


def bench_set(dataset: Path, workdir: Path, limit: int | None, glomap: bool, pipelines=tuple(PRAGO_FLAGS), weights: Path | None = None,
              prago_args: tuple[str, ...] = ()) -> dict:
    subsets = json.loads((dataset / "subsets.json").read_text())
    model, params = gt_intrinsics(dataset)
    params_s = ",".join(f"{p:g}" for p in params)
    rows: dict[str, list[dict]] = {p: [] for p in PIPELINES}
    runs: dict[str, list[dict]] = {p: [] for p in PIPELINES}
    items = sorted(subsets["subsets"].items())[:limit]
    for gid, names in items:
        base = workdir / dataset.name / gid
        images = link_subset(dataset / "images", names, base / "images")
        for label in pipelines:
            extra = PRAGO_FLAGS[label] + (["--weights", str(weights)] if weights else []) + list(prago_args)
            out = base / label.replace("+", "_").replace(" ", "_")
            r = cli_run([str(images), str(dataset / "boxes.json"), "--camera-model", model, "--camera-params", params_s, *extra], out, check=False)
            runs[label].append(r)
            rows[label].append(evaluate_output(dataset / "gt", out, names) if "error" not in r else evaluate_output(dataset / "gt", base / "missing", names))
        if glomap:
            for label, extra in (("GLOMAP no BA", ["--no-ba"]), ("GLOMAP", [])):
                work = base / label.replace(" ", "_")
                cache = work / "result.json"
                if cache.exists():
                    r = json.loads(cache.read_text())
                else:
                    r = run_worker(["glomap", str(images), str(work), model, params_s, *extra])
                    work.mkdir(parents=True, exist_ok=True)
                    cache.write_text(json.dumps(r))
                runs[label].append(r)
                rows[label].append(evaluate_output(dataset / "gt", work / "sparse", names))
        line = "  ".join(f"{p} {rows[p][-1]['rot_mean_deg']:.3f}" for p in PIPELINES if rows[p])
        print(f"{dataset.name} {gid}: {line}", file=sys.stderr, flush=True)
    return {"rows": rows, "runs": runs, "recorded": subsets.get("glomap", {}), "subsets": [g for g, _ in items]}


def print_tables(name: str, res: dict) -> dict:
    print(f"\n## {name} ({len(res['subsets'])} subsets of 8 images)\n")
    head = "| pipeline | registered all | η rot (deg) | <3° | <5° | <10° | <30° | <45° | η pos (m) | <0.05 m | <0.1 m | <0.25 m | mean time (s) |"
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    out = {}
    for p in PIPELINES:
        if not res["rows"][p]:
            continue
        s = summarize(res["rows"][p])
        out[p] = s
        times = [r.get("wall_s") if p.startswith("prago") else r.get("time_s") for r in res["runs"][p]]
        times = [t for t in times if t is not None]
        rot, pos = s["rot_pct_below"], s["pos_pct_below"]
        print(f"| {p} | {100 * s['registration_rate']:.0f} % | {fmt(s['rot_median_graph_mean_deg'], 3)} | "
              + " | ".join(f"{rot[k]:.0f} %" for k in ("3", "5", "10", "30", "45"))
              + f" | {fmt(s['pos_median_graph_mean_m'], 3)} | "
              + " | ".join(f"{pos[k]:.0f} %" for k in ("0.05", "0.1", "0.25"))
              + f" | {fmt(statistics.mean(times) if times else None)} |")
    rec = res["recorded"]
    for key, label in (("global_noba", "GLOMAP no BA (subsets.json)"), ("global", "GLOMAP (subsets.json)")):
        if key in rec:
            vals = [rec[key][g]["rot_mean_deg"] for g in res["subsets"] if g in rec[key]]
            if vals:
                below5 = 100.0 * sum(v < 5 for v in vals) / len(vals)
                print(f"| {label} | {100 * sum(rec[key][g]['n_registered'] == 8 for g in res['subsets']) / len(vals):.0f} % | "
                      f"{statistics.median(vals):.3f} | | {below5:.0f} % | | | | | | | | |")
    # prago per-stage timings and memory
    print(f"\n{name}: prago per stage, mean / max over subsets (seconds; peak RSS in MB: the process's after "
          "each stage, and in all with the networks' worker)\n")
    for p in PRAGO_FLAGS:
        runs = [r for r in res["runs"][p] if "timings" in r]
        if not runs:
            continue
        stages = [k for k in runs[0]["timings"] if k != "total"]
        print(f"| {p} | " + " | ".join(stages) + " | pipeline total | outside the pipeline | process wall | peak RSS |")
        print("|" + "---|" * (len(stages) + 5))
        cells = []
        for st in stages:
            v = [r["timings"].get(st, 0.0) for r in runs]
            cells.append(f"{statistics.mean(v):.2f} / {max(v):.2f}")
        tot = [r["timings"]["total"] for r in runs]
        outside = [outside_pipeline_s(r) for r in runs]
        wall = [r["wall_s"] for r in runs]
        peak = [peak_total(r) for r in runs]
        print(f"| time | " + " | ".join(cells) + f" | {statistics.mean(tot):.2f} / {max(tot):.2f} | {statistics.mean(outside):.2f} | "
              f"{statistics.mean(wall):.2f} / {max(wall):.2f} | {max(peak):.0f} MB |")
        mem = []
        for st in stages:
            v = [r["peak_rss_mb"].get("process_after_stage", {}).get(st, 0.0) for r in runs]
            mem.append(f"{max(v):.0f}" if max(v) > 0 else "-")  # "-": the stage did not run
        print("| peak RSS (MB) | " + " | ".join(mem) + " | | | | |\n")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=None, help="folder of the data sets (default ../shared/data)")
    ap.add_argument("--sets", nargs="*", default=["tum_fr3_office", "strecha_fountain"])
    ap.add_argument("--limit", type=int, default=None, help="only the first N subsets of each set")
    ap.add_argument("--no-glomap", action="store_true", help="skip the GLOMAP runs (its recorded numbers are still shown)")
    ap.add_argument("--workdir", type=Path, default=ROOT / ".bench_cache" / "pipeline")
    ap.add_argument("--json", type=Path, default=None, help="also write all per-subset metrics here")
    ap.add_argument("--pipelines", default=",".join(PRAGO_FLAGS), help=f"prago variants to run, comma-separated, of {', '.join(PRAGO_FLAGS)}")
    ap.add_argument("--weights", type=Path, default=None, help="PRAGO weights folder (default: the installed ones)")
    ap.add_argument("--prago-args", default="", help='more options for every prago run, e.g. "--features asift"')
    args = ap.parse_args()
    data = require_shared_data(args.data) if args.data else require_shared_data()
    report = {}
    for name in args.sets:
        chosen = [p for p in args.pipelines.split(",") if p]
        unknown = set(chosen) - set(PRAGO_FLAGS)
        if unknown:
            ap.error(f"unknown pipelines {sorted(unknown)}")
        res = bench_set(data / name, args.workdir, args.limit, not args.no_glomap, chosen, args.weights, tuple(args.prago_args.split()))
        report[name] = {"summary": print_tables(name, res), "runs": res["runs"],
                        "per_subset": {p: [{k: r[k] for k in ("n_images", "n_registered", "rot_mean_deg", "pos_mean_m")} for r in rows]
                                       for p, rows in res["rows"].items()}}
    if args.json:
        args.json.write_text(json.dumps(report, indent=1, default=float))


if __name__ == "__main__":
    main()

"""The per-camera confidence against the truth: AUROC and calibration of "rotation error under 5 deg".

    python bench/bench_confidence.py [--graphs GRAPHS...] [--weights DIR] [--sets tum_fr3_office strecha_fountain]
                                     [--limit N] [--workdir DIR] [--json FILE] [--no-loso]

1. **Leave-one-scene-out on real_train** (``--graphs``: the files of ``prago graphs ... --num-graphs 200`` over
   ``../shared/data/real_train``, see ``weights/CONFIDENCE.md``): for each scene group, a model trained with the
   shipped weights' recorded config on the other groups scores the held-out group's cameras (dinoRing stays
   with dino: its views are near-duplicates). The final model (all scenes) is trained too, and its golden
   outputs are compared with the shipped weights': the weights are reproduced from scratch or they are not.
2. **The dev sets as a user runs them**: ``prago run`` (a fresh process, default settings, the shipped
   weights) on every subset of each set's ``subsets.json``; each registered image's confidence from
   ``prago_run.json`` against its rotation error as ``prago eval`` measures it. Neither set is ever trained on.
3. **Cost**: the ``confidence`` stage of those runs (loading the numpy weights and the forward pass; torch is
   not imported for it).

AUROC: Mann-Whitney, None where a set has one class only (every camera under 5 deg). ECE: 10 equal-width bins.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, cli_run, gt_intrinsics, link_subset, require_shared_data  # noqa: E402

from prago_cli.lab.confidence_train import ConfidenceTrainConfig, metrics, metrics_table, train_and_evaluate  # noqa: E402
from bench_pipeline import evaluate_output  # noqa: E402

OK_DEG = 5.0


def dev_set(dataset: Path, workdir: Path, weights: Path, limit: int | None) -> dict:
    subsets = json.loads((dataset / "subsets.json").read_text())
    model, params = gt_intrinsics(dataset)
    scores, labels, cost, per_graph = [], [], [], []
    for gid, names in sorted(subsets["subsets"].items())[:limit]:
        base = workdir / dataset.name / gid
        images = link_subset(dataset / "images", names, base / "images")
        out = base / "prago"
        run = cli_run([str(images), str(dataset / "boxes.json"), "--camera-model", model, "--camera-params", ",".join(f"{p:g}" for p in params),
                       "--weights", str(weights)], out, check=False)
        if "error" in run:
            per_graph.append({"graph": gid, "error": run["error"]})
            continue
        report = json.loads((out / "prago_run.json").read_text())
        ev = evaluate_output(dataset / "gt", out, names)["per_image"]
        cost.append(report["timings_s"].get("confidence", 0.0))
        for name in names:
            c = report["images"][name].get("confidence")
            if c is None or not ev[name]["registered"]:
                continue
            scores.append(c)
            labels.append(ev[name]["rot_err_deg"] < OK_DEG)
        per_graph.append({"graph": gid, "wall_s": run["wall_s"]})
    return {"metrics": metrics(scores, labels), "scores": scores, "labels": labels, "confidence_stage_s": cost, "runs": per_graph}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--graphs", type=Path, nargs="+", default=None,
                    help="real_train graphs files with runs (prago graphs; several are pooled, as train-confidence pools them); default: skip part 1")
    ap.add_argument("--weights", type=Path, default=ROOT / "weights")
    ap.add_argument("--sets", nargs="+", default=["tum_fr3_office", "strecha_fountain"])
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--no-loso", action="store_true")
    args = ap.parse_args()
    data = require_shared_data()
    shipped = json.loads((args.weights / "confidence_v1.json").read_text())
    cfg = ConfidenceTrainConfig(**shipped["config"])
    out: dict = {}
    rows: dict[str, dict] = {}
    if args.graphs is not None:
        with tempfile.TemporaryDirectory() as tmp:
            info = train_and_evaluate(args.graphs, Path(tmp), cfg, loso=not args.no_loso,
                                      log=lambda m: print(m, file=sys.stderr, flush=True))
        out["real_train"] = info
        same = info["golden_output"] == shipped["golden_output"]
        out["reproduced"] = same
        if "leave_one_scene_out" in info:
            for sc, m in info["leave_one_scene_out"]["per_scene"].items():
                rows[f"real_train {sc} (held out)"] = m
            rows["real_train pooled (held out)"] = info["leave_one_scene_out"]["pooled"]
            for k, m in info["leave_one_scene_out"].get("per_size", {}).items():
                rows[f"real_train {k}-image graphs (held out)"] = m
    work = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="bench_confidence_"))
    pooled_s, pooled_y, costs = [], [], []
    for name in args.sets:
        res = dev_set(data / name, work, args.weights, args.limit)
        out[name] = {k: v for k, v in res.items() if k not in ("scores", "labels")}
        pooled_s += res["scores"]
        pooled_y += res["labels"]
        costs += res["confidence_stage_s"]
        rows[f"{name} subsets (prago run)"] = res["metrics"]
    out["dev_pooled"] = metrics(pooled_s, pooled_y)
    rows["dev sets pooled"] = out["dev_pooled"]
    print("\n".join(metrics_table(rows)))
    if costs:
        out["confidence_stage_s"] = {"median": statistics.median(costs), "max": max(costs), "runs": len(costs)}
        print(f"\nconfidence stage (inputs with their averaging starts, load, forward; numpy): median {1000 * statistics.median(costs):.1f} ms, max {1000 * max(costs):.1f} ms over {len(costs)} runs")
    if "reproduced" in out:
        print(f"final model's golden outputs equal the shipped weights': {out['reproduced']}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()

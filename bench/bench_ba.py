"""Bundle adjustment from prago's start against COLMAP's global mapper with its own bundle adjustment (issue #20).

    python bench/bench_ba.py [--sets tum fountain fountain_sizes templeRing dtu_scan65 ethiopianHead fox dino dinoRing
                              moldGoldCape co3d_apple]
                             [--limit N] [--per-scene 5] [--prago-args "--set K=V ..."] [--json FILE] [--reuse]
    python bench/bench_ba.py --from-ground-truth [--sets tum fountain]   # after a run of the first form

Per graph (known intrinsics, the same images for every pipeline), each a fresh process:
- ``prago init``: ``prago run`` (defaults, or with ``--prago-args``: for instance ``--set
  triangulation.min_track_length=2``, the tracks written before 2026-12-24's sixth session);
- ``prago --bundle-adjust``: ``prago run --bundle-adjust`` (with the same ``--prago-args``);
- ``colmap bundle_adjuster`` on ``prago init``'s ``OUT/0`` (Debian's COLMAP 3.8, intrinsics fixed:
  ``--BundleAdjustment.refine_focal_length 0 --BundleAdjustment.refine_extra_params 0``, as ``prago run`` prints);
- ``colmap bundle_adjuster, --clean-tracks``: the same on ``prago run --clean-tracks``'s ``OUT/0`` (prago's poses,
  with the tracks that ``--bundle-adjust`` keeps);
- ``colmap bundle_adjuster twice`` (and ``, --clean-tracks``): ``colmap bundle_adjuster`` again on the first run's
  output. From a start degrees off, one run ends before its optimum (Ceres scales the problem at the start: on
  dinoRing w040, after 1,000 iterations the cost is still 0.4 % above what a second run reaches, in 31 iterations);
- ``GLOMAP + BA``: pycolmap's ``extract_features`` + ``match_exhaustive`` + ``global_mapping`` with its bundle
  adjustment and retriangulation (``_glomap_process.py --ba``); its adjustment refines the given focal lengths, as
  pycolmap's defaults do;
- ``GLOMAP + BA, intrinsics fixed``: ``global_mapping`` again on the same database, the intrinsics held fixed as
  prago holds known ones (reported beside the issue's comparison, not instead of it).
Reported per pipeline: mean rotation error and mean camera-centre error of the graph (``prago eval``'s, after the
global alignment / Sim(3)), images registered, mean track length, observations and the mean reprojection error of
the model (pycolmap's). Per set: medians over the graphs where prago and GLOMAP + BA register every image, the
ratios that issue #20 asks for, and on how many graphs ``--bundle-adjust`` ends with a larger rotation error than
its start.

``--from-ground-truth``: for every graph of the sets that the first form has run, prago init's tracks are
re-triangulated (DLT) with the ground-truth poses and bundle-adjusted from there (pycolmap, Cauchy loss, intrinsics
fixed, as ``--bundle-adjust``'s first round, run to convergence): where the observations' own optimum lies against the ground truth.

Sets: ``tum`` / ``fountain``: the 20 seeded 8-image subsets of ``../shared/data/<set>/subsets.json``;
``fountain_sizes``: fountain's first 5, 8 and all 11 images; a ``real_train`` scene name: ``--per-scene`` graphs
of 8 consecutive images (in name order, evenly spaced starts) with boxes from ``prago detect`` (cached). By default
every real_train scene (since 2026-12-25; before, templeRing, dtu_scan65 and ethiopianHead only).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from _common import ROOT, SHARED_DATA, gt_intrinsics, link_subset  # noqa: E402
from bench_vs_glomap import glomap_process, prago_process  # noqa: E402

from prago_cli.evaluation import evaluate_model_dir, find_models  # noqa: E402

PIPELINES = ("prago init", "prago --bundle-adjust", "colmap bundle_adjuster", "colmap bundle_adjuster, --clean-tracks",
             "colmap bundle_adjuster twice", "colmap bundle_adjuster twice, --clean-tracks", "GLOMAP + BA", "GLOMAP + BA, intrinsics fixed")


def glomap_fixed_intrinsics(database: Path, images: Path, out: Path) -> bool:
    """``global_mapping`` with its bundle adjustment on GLOMAP's own database (the same features and matches), the
    intrinsics held fixed as prago holds known ones. pycolmap's default adjustment refines the focal lengths and the
    extra parameters even where they were given (on dino it took fx 3310 -> 2318 and fy 3326 -> 4155)."""
    import pycolmap

    out.mkdir(parents=True, exist_ok=True)
    opts = pycolmap.GlobalPipelineOptions()
    opts.random_seed = 0
    opts.mapper.bundle_adjustment.refine_focal_length = False
    opts.mapper.bundle_adjustment.refine_extra_params = False
    opts.mapper.bundle_adjustment.refine_principal_point = False
    try:
        return bool(pycolmap.global_mapping(database, images, out, opts))
    except Exception:  # noqa: BLE001 - nothing reconstructed
        return False


def model_stats(model_dir: Path) -> dict:
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    rec.update_point_3d_errors()  # colmap 3.8's bundle_adjuster leaves the points' stored errors as they were
    obs = sum(p.track.length() for p in rec.points3D.values())
    return {"track_length": rec.compute_mean_track_length() if rec.num_points3D() else None, "observations": obs,
            "reproj_px": rec.compute_mean_reprojection_error() if rec.num_points3D() else None, "points": rec.num_points3D()}


def score(gt: Path, out: Path, names: list[str]) -> dict:
    try:
        models = find_models(out)
    except Exception:  # noqa: BLE001 - nothing reconstructed
        return {"registered": 0.0}
    ev = evaluate_model_dir(gt, out, names)
    r = {"registered": ev["n_registered"] / len(names), "rot_deg": ev["rot_mean_deg"], "pos": ev["pos_mean_m"]}
    r.update(model_stats(models[ev["best_model"]]))
    return r


def colmap_bundle_adjuster(src: Path, dst: Path) -> bool:
    if shutil.which("colmap") is None:
        return False
    shutil.rmtree(dst, ignore_errors=True)
    dst.mkdir(parents=True)
    proc = subprocess.run(["colmap", "bundle_adjuster", "--input_path", str(src), "--output_path", str(dst),
                           "--BundleAdjustment.refine_focal_length", "0", "--BundleAdjustment.refine_extra_params", "0"],
                          capture_output=True, text=True)
    return proc.returncode == 0


def run_graph(images: Path, boxes: Path, gt: Path, names: list[str], model: str, params: str, work: Path,
              prago_args: list[str] = (), reuse: bool = False) -> dict:
    """Every pipeline on one graph. ``reuse``: a pipeline whose output is already in ``work`` (a previous run of this
    bench, same code) is scored again, not run again."""
    out = {}

    def prago(sub: str, extra: list[str]) -> dict:
        done = reuse and (work / sub / "prago_run.json").is_file()
        r = {} if done else prago_process(images, boxes, work / sub, model, params, [*prago_args, *extra])
        return score(gt, work / sub, names) if "error" not in r else {"registered": 0.0}

    def colmap_ba(src: str, dst: str) -> dict:
        done = reuse and (work / dst / "0" / "images.bin").is_file()
        ok = done or ((work / src / "0").is_dir() and colmap_bundle_adjuster(work / src / "0", work / dst / "0"))
        return score(gt, work / dst, names) if ok else {"registered": 0.0}

    out["prago init"] = prago("init", [])
    out["prago --bundle-adjust"] = prago("ba", ["--bundle-adjust"])
    out["colmap bundle_adjuster"] = colmap_ba("init", "colmap_ba")
    prago("clean", ["--clean-tracks"])
    out["colmap bundle_adjuster, --clean-tracks"] = colmap_ba("clean", "colmap_ba_clean")
    out["colmap bundle_adjuster twice"] = colmap_ba("colmap_ba", "colmap_ba2")
    out["colmap bundle_adjuster twice, --clean-tracks"] = colmap_ba("colmap_ba_clean", "colmap_ba_clean2")
    done = reuse and (work / "glomap" / "sparse").is_dir()
    g = {} if done else glomap_process(images, work / "glomap", model, params, ba=True)
    out["GLOMAP + BA"] = score(gt, work / "glomap" / "sparse", names) if "error" not in g else {"registered": 0.0}
    fixed = work / "glomap_fixed"
    done = reuse and fixed.is_dir()
    ok = done or ((work / "glomap" / "database.db").is_file() and glomap_fixed_intrinsics(work / "glomap" / "database.db", images, fixed))
    out["GLOMAP + BA, intrinsics fixed"] = score(gt, fixed, names) if ok else {"registered": 0.0}
    return out


def graphs_of(set_name: str, args) -> tuple[Path, Path, list[tuple[str, list[str]]]]:
    """(dataset folder, boxes file, [(graph id, image names)])."""
    if set_name in ("tum", "fountain", "fountain_sizes"):
        ds = SHARED_DATA / ("tum_fr3_office" if set_name == "tum" else "strecha_fountain")
        if set_name == "fountain_sizes":
            names = sorted(p.name for p in (ds / "images").iterdir())
            return ds, ds / "boxes.json", [(f"first{k}", names[:k]) for k in (5, 8, 11)]
        subsets = sorted(json.loads((ds / "subsets.json").read_text())["subsets"].items())[: args.limit]
        return ds, ds / "boxes.json", subsets
    ds = SHARED_DATA / "real_train" / set_name
    boxes = args.workdir / f"{set_name}_boxes.json"
    if not boxes.exists():
        boxes.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, "-m", "prago_cli", "detect", str(ds / "images"), "-o", str(boxes), "-q"], check=True)
    names = sorted(p.name for p in (ds / "images").iterdir())
    starts = [int(k * (len(names) - 8) / max(1, args.per_scene - 1)) for k in range(args.per_scene)]
    return ds, boxes, [(f"w{s:03d}", names[s : s + 8]) for s in starts]


def med(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def summarise(name: str, rows: list[dict]) -> dict:
    both = [r for r in rows if r["prago init"].get("registered") == 1.0 and r["GLOMAP + BA"].get("registered") == 1.0
            and r["prago --bundle-adjust"].get("registered") == 1.0]
    s = {"set": name, "graphs": len(rows), "both_register": len(both)}
    for p in PIPELINES:
        for k in ("rot_deg", "pos", "track_length", "observations", "reproj_px"):
            s[f"{p}|{k}"] = med([r[p].get(k) for r in both])
    if both:
        s["ratio_rot"] = s["prago --bundle-adjust|rot_deg"] / s["GLOMAP + BA|rot_deg"]
        s["ratio_pos"] = s["prago --bundle-adjust|pos"] / s["GLOMAP + BA|pos"]
        fx = "GLOMAP + BA, intrinsics fixed"
        s["ratio_rot_fixed"] = None if not s[fx + "|rot_deg"] else s["prago --bundle-adjust|rot_deg"] / s[fx + "|rot_deg"]
        s["ratio_pos_fixed"] = None if not s[fx + "|pos"] else s["prago --bundle-adjust|pos"] / s[fx + "|pos"]
        for key, p in (("colmap_vs_ba_rot", "colmap bundle_adjuster"), ("colmap_clean_vs_ba_rot", "colmap bundle_adjuster, --clean-tracks"),
                       ("colmap2_vs_ba_rot", "colmap bundle_adjuster twice"), ("colmap2_clean_vs_ba_rot", "colmap bundle_adjuster twice, --clean-tracks")):
            c = s[p + "|rot_deg"]
            s[key] = None if c is None else c / s["prago --bundle-adjust|rot_deg"]
        s["ba_worse"] = sum(1 for r in both if r["prago --bundle-adjust"]["rot_deg"] > r["prago init"]["rot_deg"])
    return s


def print_tables(summaries: list[dict]) -> None:
    f = lambda v, nd=3: "-" if v is None else f"{v:.{nd}f}"  # noqa: E731
    print("| set | graphs (both register) | pipeline | rotation error (deg) | centre error | track length | observations | reproj. error (px) |")
    print("|---|---|---|---|---|---|---|---|")
    for s in summaries:
        for p in PIPELINES:
            print(f"| {s['set']} | {s['graphs']} ({s['both_register']}) | {p} | {f(s[p + '|rot_deg'])} | {f(s[p + '|pos'], 4)} "
                  f"| {f(s[p + '|track_length'], 2)} | {f(s[p + '|observations'], 0)} | {f(s[p + '|reproj_px'], 3)} |")
    print()
    print("| set | prago --bundle-adjust / GLOMAP + BA: rotation | centre | the same against GLOMAP with intrinsics fixed: rotation "
          "| centre | colmap bundle_adjuster / --bundle-adjust: rotation | the same from --clean-tracks | colmap bundle_adjuster twice / "
          "--bundle-adjust | the same from --clean-tracks | --bundle-adjust worse than its start |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for s in summaries:
        if s["both_register"]:
            print(f"| {s['set']} | {f(s['ratio_rot'], 2)}x | {f(s['ratio_pos'], 2)}x | {f(s.get('ratio_rot_fixed'), 2)}x "
                  f"| {f(s.get('ratio_pos_fixed'), 2)}x | {f(s['colmap_vs_ba_rot'], 2)}x "
                  f"| {f(s.get('colmap_clean_vs_ba_rot'), 2)}x | {f(s.get('colmap2_vs_ba_rot'), 2)}x "
                  f"| {f(s.get('colmap2_clean_vs_ba_rot'), 2)}x | {s['ba_worse']} of {s['both_register']} |")


def ba_from_ground_truth(set_name: str, args) -> list[tuple[str, float, float]]:
    """(graph, rotation error of prago's ``--bundle-adjust``, rotation error of BA started at the ground truth)."""
    import numpy as np
    import pycolmap

    ds, _, graphs = graphs_of(set_name, args)
    gt_poses = {im.name: im.cam_from_world() for im in pycolmap.Reconstruction(str(ds / "gt")).images.values()}
    out = []
    for gid, names in graphs:
        work = args.workdir / set_name / gid
        if not (work / "init" / "0").is_dir():
            continue
        rec = pycolmap.Reconstruction(str(work / "init" / "0"))
        if rec.num_reg_images() != len(names):
            continue
        for frame in rec.frames.values():  # one image per frame (trivial rigs): the frame carries its pose
            frame.rig_from_world = gt_poses[rec.images[next(iter(frame.data_ids)).id].name]
        for point in rec.points3D.values():
            rows = []
            for el in point.track.elements:
                im = rec.images[el.image_id]
                P = np.asarray(rec.cameras[im.camera_id].calibration_matrix()) @ np.asarray(im.cam_from_world().matrix())
                x, y = im.points2D[el.point2D_idx].xy
                rows += [x * P[2] - P[0], y * P[2] - P[1]]
            X = np.linalg.svd(np.array(rows))[2][-1]
            point.xyz = X[:3] / X[3]
        opts = pycolmap.BundleAdjustmentOptions()
        opts.refine_focal_length = opts.refine_extra_params = opts.refine_principal_point = False
        opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
        opts.ceres.loss_function_scale = 1.0
        opts.ceres.solver_options.num_threads = 1
        # to convergence, as --bundle-adjust since 2026-12-25: at 100 iterations every graph stopped early, near its start
        opts.ceres.solver_options.max_num_iterations = 500
        opts.ceres.solver_options.function_tolerance = 1e-8
        pycolmap.bundle_adjustment(rec, opts)
        dst = work / "ba_from_gt" / "0"
        shutil.rmtree(dst.parent, ignore_errors=True)
        dst.mkdir(parents=True)
        rec.write(str(dst))
        out.append((gid, score(ds / "gt", work / "ba", names).get("rot_deg"), score(ds / "gt", dst.parent, names)["rot_deg"]))
        print(f"{set_name} {gid}: --bundle-adjust {out[-1][1]:.4f}, BA from the ground truth {out[-1][2]:.4f}", file=sys.stderr, flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", nargs="+", default=["tum", "fountain", "fountain_sizes", "templeRing", "dtu_scan65", "ethiopianHead",
                                                  "fox", "dino", "dinoRing", "moldGoldCape", "co3d_apple"])
    ap.add_argument("--limit", type=int, default=None, help="first N subsets of tum / fountain")
    ap.add_argument("--per-scene", type=int, default=5, help="graphs per real_train scene")
    ap.add_argument("--workdir", type=Path, default=ROOT / ".bench_cache" / "ba")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--prago-args", default="", help="more arguments for both prago runs (split on spaces)")
    ap.add_argument("--from-ground-truth", action="store_true", help="BA of prago init's tracks started at the ground truth")
    ap.add_argument("--reuse", action="store_true", help="score the outputs already in --workdir (a previous run, same code) instead of running them again")
    args = ap.parse_args()
    if not SHARED_DATA.is_dir():
        raise SystemExit(f"bench: {SHARED_DATA} is absent (../shared/data is not part of this repository); nothing measured")
    if args.from_ground_truth:
        print("| set | graphs | median rotation error: `--bundle-adjust` from prago's start | BA from the ground truth |")
        print("|---|---|---|---|")
        for set_name in args.sets:
            rows = ba_from_ground_truth(set_name, args)
            if rows:
                print(f"| {set_name} | {len(rows)} | {med([r[1] for r in rows]):.4f} | {med([r[2] for r in rows]):.4f} |")
        return
    summaries, raw = [], {}
    for set_name in args.sets:
        ds, boxes, graphs = graphs_of(set_name, args)
        model, params = gt_intrinsics(ds)
        params_s = ",".join(f"{p:g}" for p in params)
        rows = []
        for gid, names in graphs:
            work = args.workdir / set_name / gid
            images = link_subset(ds / "images", names, work / "images")
            rows.append(run_graph(images, boxes, ds / "gt", names, model, params_s, work, args.prago_args.split(), args.reuse))
            print(f"{set_name} {gid}: " + "  ".join(f"{p} {rows[-1][p].get('rot_deg', float('nan')):.3f}" for p in PIPELINES),
                  file=sys.stderr, flush=True)
        raw[set_name] = rows
        summaries.append(summarise(set_name, rows))
    print_tables(summaries)
    if args.json:
        args.json.write_text(json.dumps({"summaries": summaries, "graphs": raw}, indent=1, default=float))


if __name__ == "__main__":
    main()

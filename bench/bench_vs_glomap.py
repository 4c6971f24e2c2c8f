"""``prago run`` against COLMAP's global SfM (GLOMAP) as whole processes on the same images and intrinsics.

    python bench/bench_vs_glomap.py [--cases example tum dino:30 dino:100 dino:300] [--repeat 3] [--limit N]
                                    [--prago-args "..."] [--glomap-max-images 300] [--exhaustive-at 100]
                                    [--plot docs/images/scale.png] [--json FILE]

Each measurement is one fresh process started as a user starts it, timed from outside: ``python -m prago_cli run
IMAGES BOXES -o OUT -q`` with the ground-truth intrinsics, and ``bench/_glomap_process.py`` (pycolmap's
``extract_features`` + ``match_exhaustive`` + ``global_mapping`` without its bundle adjustment, CPU, every thread:
pycolmap's defaults). The two alternate (prago, GLOMAP, prago, GLOMAP, ...) ``--repeat`` times per case on the
same machine. Per process: wall time, CPU time (user + system of the process and the children it waited for, from
``wait4``) and peak memory (``wait4``'s maximum resident set; for prago also what ``prago_run.json`` records for its
networks' worker, added); per case the medians and the median of the per-pair ratios prago / GLOMAP. Accuracy of
both against the ground truth (``prago eval``'s numbers: mean rotation error of the registered images after the
global alignment, the share of images registered in the largest model).

Cases:
- ``example``: the shipped 8-image example (``examples/tum_fr3_office``; needs only the repository).
- ``tum`` / ``fountain``: the 20 seeded 8-image subsets of ``../shared/data/<set>/subsets.json`` (``--limit``);
  one pair of processes per subset (``--repeat`` is per subset), the medians over the subsets.
- ``thirty``: ``bench_speed.py``'s 30 images (16 TUM frames and 14 zoomed crops with their own intrinsics, which
  both tools get); the ground truth of a crop is its frame's pose.
- ``dino:N``: N images of ``../shared/data/real_train/dino`` (363 views on a hemisphere, 640 x 480), evenly spaced
  in name order; boxes from ``prago detect`` (made once for all 363 images, cached in ``.bench_cache``). Any other
  ``real_train`` scene the same way (``fox:30``, ``dtu_scan65:30``), its boxes detected on the N images. GLOMAP runs
  up to ``--glomap-max-images`` images (exhaustive matching); above that only prago is timed and the table says so.
  ``--exhaustive-at N``: prago with ``--pairs exhaustive`` on dino:N too (one run), against its default pairs.

With two or more dino cases: the exponent of prago's wall time in the number of images (least squares on
log-log, over every dino case), and with ``--plot`` a log-log picture of both tools' wall times.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from _common import ROOT, SHARED_DATA, cli_run, gt_intrinsics, link_subset, peak_total  # noqa: E402

from prago_cli.evaluation import evaluate_model_dir, find_models  # noqa: E402

EXAMPLE = ROOT / "examples" / "tum_fr3_office"
EXAMPLE_INTRINSICS = ("PINHOLE", "535.4,539.2,320.1,247.6")


def glomap_process(images: Path, work: Path, model: str, params: str, pairs: Path | None = None, ba: bool = False,
                   cameras: Path | None = None) -> dict:
    """One GLOMAP process (``_glomap_process.py``; ``ba``: with its bundle adjustment): wall, CPU, peak memory."""
    import shutil

    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    cmd = [sys.executable, str(ROOT / "bench" / "_glomap_process.py"), str(images), str(work), model, params]
    if pairs is not None:
        cmd += ["--pairs", str(pairs)]
    if cameras is not None:
        cmd += ["--cameras", str(cameras)]
    if ba:
        cmd.append("--ba")
    with open(work / "stderr.txt", "wb") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    r = {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime, "peak_mb": usage.ru_maxrss / 1024.0}
    if proc.returncode != 0:
        r["error"] = ((work / "stderr.txt").read_text(errors="replace").strip().splitlines() or ["failed"])[-1]
    return r


def prago_process(images: Path, boxes: Path, out: Path, model: str, params: str, extra: list[str]) -> dict:
    """One ``prago run`` process (``_common.cli_run``): wall, CPU, peak memory (process + networks' worker)."""
    intrinsics = ["--camera-model", model, "--camera-params", params] if model else []  # else --cameras-file in extra
    r = cli_run([str(images), str(boxes), *intrinsics, *extra], out, check=False)
    if "error" in r:
        return r
    r["peak_mb"] = peak_total(r)
    return r


def accuracy(gt: Path, out: Path, names: list[str]) -> dict:
    try:
        find_models(out)
    except Exception:  # noqa: BLE001 - nothing reconstructed
        return {"rot_mean_deg": None, "registered": 0.0}
    ev = evaluate_model_dir(gt, out, names)
    return {"rot_mean_deg": ev["rot_mean_deg"] if ev["n_registered"] else None, "registered": ev["n_registered"] / len(names),
            "rot_median_deg": ev["rot_median_deg"]}


def thirty_case(work: Path) -> tuple[Path, Path, Path, Path, list[str]]:
    """bench_speed's 30 images (16 TUM frames, 14 zoomed crops with their own intrinsics) and a ground truth for them:
    a crop has the pose of the frame it was cut from (a crop and resize change only the intrinsics)."""
    from bench_speed import make_thirty

    made = make_thirty(work / "thirty")
    if not made:
        raise FileNotFoundError(SHARED_DATA / "tum_fr3_office")
    images, boxes, cameras = made
    names = sorted(p.name for p in images.iterdir())
    # COLMAP text model: each images.txt entry is a pose line and a 2D-points line (left empty here)
    src = SHARED_DATA / "tum_fr3_office" / "gt"
    # pose lines have 10 fields; a 2D-points line has a multiple of 3
    lines = [ln.split() for ln in (src / "images.txt").read_text().splitlines() if not ln.startswith("#") and len(ln.split()) == 10]
    poses = {f[9]: f[1:9] for f in lines}
    gt_dir = work / "thirty" / "gt"
    gt_dir.mkdir(parents=True, exist_ok=True)
    (gt_dir / "cameras.txt").write_text((src / "cameras.txt").read_text())
    (gt_dir / "points3D.txt").write_text("")
    rows = []
    for k, name in enumerate(names, start=1):
        q_t_cam = poses[name.split("_", 2)[2] if name.startswith("crop_") else name]
        rows.append(" ".join([str(k), *q_t_cam[:7], q_t_cam[7], name]) + "\n")
    (gt_dir / "images.txt").write_text("\n".join(rows) + "\n")
    return images, boxes, cameras, gt_dir, names


def scene_case(name: str, n: int, work: Path) -> tuple[Path, Path, Path, list[str]]:
    """N images of ``real_train/<name>``, evenly spaced in name order, and their boxes from ``prago detect``: for
    dino, made once for all its images (``dino_boxes.json``); for the other scenes, for the N images (cached)."""
    scene = SHARED_DATA / "real_train" / name
    if not scene.is_dir():
        raise FileNotFoundError(scene)
    names = sorted(p.name for p in (scene / "images").iterdir())
    if n < len(names):
        step = len(names) / n
        names = [names[int(k * step)] for k in range(n)]
    images = link_subset(scene / "images", names, work / f"{name}_{n}" / "images")
    source = scene / "images" if name == "dino" else images
    boxes = work / ("dino_boxes.json" if name == "dino" else f"{name}_{n}_boxes.json")
    if not boxes.exists():
        print(f"bench: prago detect on {source} (once, cached in {boxes})", file=sys.stderr, flush=True)
        subprocess.run([sys.executable, "-m", "prago_cli", "detect", str(source), "-o", str(boxes), "-q"], check=True)
    return images, boxes, scene, names


def measure_case(label: str, images: Path, boxes: Path, gt: Path, names: list[str], model: str, params: str, work: Path,
                 repeat: int, extra: list[str], glomap: bool, cameras: Path | None = None) -> dict:
    """``cameras``: per-image intrinsics (prago's ``--cameras-file``) instead of ``model`` / ``params`` for prago; GLOMAP
    gets them too, ``model`` naming their camera model."""
    rows = {"prago": [], "glomap": []}
    for k in range(repeat):
        if cameras is None:
            rp = prago_process(images, boxes, work / "prago", model, params, extra)
        else:
            rp = prago_process(images, boxes, work / "prago", "", "", [*extra, "--cameras-file", str(cameras)])
        rp.update(accuracy(gt, work / "prago", names) if "error" not in rp else {"rot_mean_deg": None, "registered": 0.0})
        rows["prago"].append(rp)
        if glomap:
            rg = glomap_process(images, work / "glomap", model, params, cameras=cameras)
            rg.update(accuracy(gt, work / "glomap" / "sparse", names) if "error" not in rg else {"rot_mean_deg": None, "registered": 0.0})
            rows["glomap"].append(rg)
        line = f"{label} #{k}: prago {rp['wall_s']:.2f} s" + (f", GLOMAP {rows['glomap'][-1]['wall_s']:.2f} s" if glomap else "")
        print(line, file=sys.stderr, flush=True)
    return rows


def _med(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def summarise(label: str, rows_list: list[dict]) -> dict:
    """Medians over every measured process of the case (all subsets and repeats), and of the per-pair ratios."""
    P = [r for rows in rows_list for r in rows["prago"]]
    G = [r for rows in rows_list for r in rows["glomap"]]
    out = {"case": label, "n_runs": len(P)}
    for key in ("wall_s", "cpu_s", "peak_mb"):
        out[f"prago_{key}"] = _med([r.get(key) for r in P])
        out[f"glomap_{key}"] = _med([r.get(key) for r in G]) if G else None
        ratios = [p[key] / g[key] for rows in rows_list for p, g in zip(rows["prago"], rows["glomap"])
                  if p.get(key) and g.get(key) and "error" not in p and "error" not in g]
        out[f"ratio_{key}"] = _med(ratios) if ratios else None
    # accuracy: per subset (the first repeat: runs are deterministic), median over subsets
    out["prago_rot_deg"] = _med([rows["prago"][0]["rot_mean_deg"] for rows in rows_list])
    out["glomap_rot_deg"] = _med([rows["glomap"][0]["rot_mean_deg"] for rows in rows_list]) if G else None
    out["prago_under5"] = statistics.mean([(rows["prago"][0]["rot_mean_deg"] or 1e9) < 5 for rows in rows_list])
    out["glomap_under5"] = statistics.mean([(rows["glomap"][0]["rot_mean_deg"] or 1e9) < 5 for rows in rows_list]) if G else None
    out["prago_registered"] = statistics.mean([rows["prago"][0]["registered"] for rows in rows_list])
    out["glomap_registered"] = statistics.mean([rows["glomap"][0]["registered"] for rows in rows_list]) if G else None
    return out


def print_table(summaries: list[dict]) -> None:
    f = lambda v, nd=2: "-" if v is None else f"{v:.{nd}f}"  # noqa: E731
    pct = lambda v: "-" if v is None else f"{100 * v:.0f} %"  # noqa: E731
    print("| case | runs | wall prago / GLOMAP (s) | ratio | CPU prago / GLOMAP (s) | ratio | peak prago / GLOMAP (MiB) | ratio "
          "| rotation error prago / GLOMAP (deg) | under 5 deg | registered |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for s in summaries:
        print(f"| {s['case']} | {s['n_runs']} | {f(s['prago_wall_s'])} / {f(s['glomap_wall_s'])} | {f(s['ratio_wall_s'])}x "
              f"| {f(s['prago_cpu_s'])} / {f(s['glomap_cpu_s'])} | {f(s['ratio_cpu_s'])}x "
              f"| {f(s['prago_peak_mb'], 0)} / {f(s['glomap_peak_mb'], 0)} | {f(s['ratio_peak_mb'])}x "
              f"| {f(s['prago_rot_deg'], 3)} / {f(s['glomap_rot_deg'], 3)} | {pct(s['prago_under5'])} / {pct(s['glomap_under5'])} "
              f"| {pct(s['prago_registered'])} / {pct(s['glomap_registered'])} |")


def report_scaling(scale: list[dict], plot: Path | None) -> None:
    """The fitted exponent of wall time in the number of images (both tools), and optionally the plot."""
    import numpy as np

    n = np.array([int(s["case"].split(":")[1]) for s in scale], dtype=float)
    print()
    for tool in ("prago", "glomap"):
        t = np.array([s[f"{tool}_wall_s"] or np.nan for s in scale], dtype=float)
        ok = np.isfinite(t)
        if ok.sum() >= 2:
            slope = np.polyfit(np.log(n[ok]), np.log(t[ok]), 1)[0]
            print(f"{'prago' if tool == 'prago' else 'GLOMAP'}: wall time grows as n^{slope:.2f} from {int(n[ok].min())} to "
                  f"{int(n[ok].max())} images (least squares on log-log, {int(ok.sum())} sizes)")
    if plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 3.6))
        for tool, style in (("prago", "o-"), ("glomap", "s--")):
            t = [s[f"{tool}_wall_s"] for s in scale]
            pts = [(a, b) for a, b in zip(n, t) if b]
            if pts:
                ax.loglog(*zip(*pts), style, label="prago run" if tool == "prago" else "GLOMAP (no BA)")
        from matplotlib.ticker import NullFormatter, ScalarFormatter

        ax.set_xticks(n)
        ax.set_yticks([y for y in (0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500) if ax.get_ylim()[0] <= y <= ax.get_ylim()[1]])
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_formatter(ScalarFormatter())
            axis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("images (dino, real_train)")
        ax.set_ylabel("process wall time (s)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(plot, dpi=110)
        print(f"plot: {plot}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=["example", "tum"])
    ap.add_argument("--repeat", type=int, default=3, help="pairs of processes per case (per subset for tum / fountain)")
    ap.add_argument("--limit", type=int, default=None, help="first N subsets of tum / fountain")
    ap.add_argument("--prago-args", default="", help="extra options of prago run, e.g. \"--no-refine\"")
    ap.add_argument("--glomap-max-images", type=int, default=300)
    ap.add_argument("--exhaustive-at", type=int, nargs="*", default=[], help="dino sizes also run with --pairs exhaustive")
    ap.add_argument("--plot", type=Path, default=None, help="log-log plot of the dino cases' wall times (needs matplotlib)")
    ap.add_argument("--workdir", type=Path, default=ROOT / ".bench_cache" / "vs_glomap")
    ap.add_argument("--json", type=Path, default=None, help="also write every measurement here")
    args = ap.parse_args()
    extra = shlex.split(args.prago_args)
    summaries, raw = [], {}
    for case in args.cases:
        later: list[dict] = []
        work = args.workdir / case.replace(":", "_")
        if case == "example":
            names = sorted(p.name for p in (EXAMPLE / "images").iterdir())
            rows = [measure_case(case, EXAMPLE / "images", EXAMPLE / "boxes.json", EXAMPLE / "gt", names, *EXAMPLE_INTRINSICS,
                                 work, args.repeat, extra, True)]
        elif case in ("tum", "fountain"):
            dataset = SHARED_DATA / ("tum_fr3_office" if case == "tum" else "strecha_fountain")
            if not dataset.is_dir():
                print(f"bench: {dataset} is absent (../shared/data is not part of this repository); case {case} skipped", file=sys.stderr)
                continue
            model, params = gt_intrinsics(dataset)
            params_s = ",".join(f"{p:g}" for p in params)
            subsets = sorted(json.loads((dataset / "subsets.json").read_text())["subsets"].items())[: args.limit]
            rows = []
            for gid, names in subsets:
                images = link_subset(dataset / "images", names, work / gid / "images")
                rows.append(measure_case(f"{case} {gid}", images, dataset / "boxes.json", dataset / "gt", names, model, params_s,
                                         work / gid, args.repeat, extra, True))
        elif case == "thirty":
            try:
                images, boxes, cameras, gt_dir, names = thirty_case(args.workdir)
            except FileNotFoundError as err:
                print(f"bench: {err} is absent (../shared/data is not part of this repository); case {case} skipped", file=sys.stderr)
                continue
            model, params = gt_intrinsics(SHARED_DATA / "tum_fr3_office")
            params_s = ",".join(f"{p:g}" for p in params)
            rows = [measure_case(case, images, boxes, gt_dir, names, model, params_s, work, args.repeat, extra, True, cameras=cameras)]
        elif ":" in case:
            name, n = case.split(":")[0], int(case.split(":")[1])
            try:
                images, boxes, scene, names = scene_case(name, n, args.workdir)
            except FileNotFoundError as err:
                print(f"bench: {err} is absent (../shared/data is not part of this repository); case {case} skipped", file=sys.stderr)
                continue
            model, params = gt_intrinsics(scene)
            params_s = ",".join(f"{p:g}" for p in params)
            rows = [measure_case(case, images, boxes, scene / "gt", names, model, params_s, work, args.repeat, extra,
                                 n <= args.glomap_max_images)]
            if n in args.exhaustive_at:
                rx = prago_process(images, boxes, work / "prago_exhaustive", model, params_s, [*extra, "--pairs", "exhaustive"])
                rx.update(accuracy(scene / "gt", work / "prago_exhaustive", names) if "error" not in rx else {"rot_mean_deg": None, "registered": 0.0})
                raw[f"{case} exhaustive"] = [{"prago": [rx], "glomap": []}]
                later.append(summarise(f"{case}, prago --pairs exhaustive", [{"prago": [rx], "glomap": []}]))
        else:
            raise SystemExit(f"bench: unknown case {case!r} (example, tum, fountain, thirty, SCENE:N)")
        raw[case] = rows
        summaries.append(summarise(case, rows))
        summaries += later
    print_table(summaries)
    scale = [s for s in summaries if s["case"].startswith("dino:") and "," not in s["case"]]
    if len(scale) >= 2:
        report_scaling(scale, args.plot)
    if args.json:
        args.json.write_text(json.dumps({"summaries": summaries, "runs": raw}, indent=1, default=float))


if __name__ == "__main__":
    main()

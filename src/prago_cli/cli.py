"""The ``prago`` command line: parses options, calls the library, renders results.

Only this module knows about rich, colours and exit codes (see :mod:`prago_cli.errors` for the codes).
Logs and progress go to stderr; ``--json`` puts a machine-readable summary on stdout.
"""

from __future__ import annotations

import json
import os
import sys
import traceback
from pathlib import Path
from typing import Any, Callable

import click

from prago_cli import __version__
from prago_cli.errors import EXIT_INTERNAL, PragoError

CONTEXT_SETTINGS = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


def single_thread_blas() -> None:
    """One OpenBLAS thread for this process, unless the user set it (call before numpy loads; no effect after).

    A run's matrices are small or, in matching, memory-bound: measured on two cores, a second OpenBLAS
    thread made runs slower (it spins waiting for work, taking a core from OpenCV and from the networks'
    worker process). With one thread the classical path on the example ran 0.1-0.35 s faster (three
    sittings, e.g. 1.88 s -> 1.63 s) and matching on four fountain subsets 3.07 s -> 2.46 s.
    """
    if "numpy" not in sys.modules:
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _console():
    from rich.console import Console

    return Console(stderr=True, highlight=False)


def _fail(err: Exception, verbose: int) -> None:
    """Print one line for the error and exit with its documented code."""
    from rich.markup import escape

    console = _console()
    if isinstance(err, PragoError):  # messages may hold brackets (paths, "prago[plot]"): never markup
        console.print(f"[bold red]error:[/] {escape(str(err))}", soft_wrap=True)
        sys.exit(err.exit_code)
    if verbose:
        traceback.print_exc()
    console.print(f"[bold red]internal error:[/] {escape(type(err).__name__ + ': ' + str(err))} (rerun with -v for the traceback)", soft_wrap=True)
    sys.exit(EXIT_INTERNAL)


def _silence_colmap(verbose: int) -> None:
    import pycolmap

    pycolmap.logging.minloglevel = 0 if verbose >= 2 else 2


class _ProgressUI:
    """Adapts ``progress(stage, done, total)`` callbacks to a rich progress bar on stderr."""

    LABELS = {
        "inputs": "reading inputs", "features": "extracting features", "matching": "matching pairs",
        "two_view": "5-point per pair", "view_graph": "view graph", "rotation_averaging": "rotation averaging",
        "translation_averaging": "translation averaging", "triangulation": "triangulation",
        "bundle_adjustment": "bundle adjustment", "refinement": "pose refinement network",
    }

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.progress = None
        self.tasks: dict[str, Any] = {}

    def __enter__(self) -> "_ProgressUI":
        if self.enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self.progress = Progress(
                TextColumn("{task.description:<24}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                console=_console(), transient=True,
            )
            self.progress.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self.progress is not None:
            self.progress.__exit__(*exc)

    def __call__(self, stage: str, done: int, total: int) -> None:
        if self.progress is None:
            return
        if stage not in self.tasks:
            self.tasks[stage] = self.progress.add_task(self.LABELS.get(stage, stage), total=total or None)
        task = self.tasks[stage]
        if total:
            self.progress.update(task, completed=done, total=total)


@click.group(context_settings=CONTEXT_SETTINGS)
@click.version_option(__version__, prog_name="prago")
def main() -> None:
    """prago: Structure-from-Motion initialisation for a few wide-baseline images, from objectness boxes.

    \b
    Exit codes: 0 ok, 1 internal error, 2 bad command line, 3 bad input,
    4 output exists (use --overwrite), 5 nothing could be reconstructed, 6 network weights missing/corrupt.
    """
    single_thread_blas()


@main.command("run", context_settings=CONTEXT_SETTINGS)
@click.argument("images", type=click.Path(path_type=Path))
@click.argument("boxes", type=click.Path(path_type=Path))
@click.option("-o", "--output", "output", required=True, type=click.Path(path_type=Path), help="Output folder: OUT/0, OUT/1, ... (one COLMAP model per component) and OUT/prago_run.json.")
@click.option("--camera-model", type=str, default=None, help="COLMAP camera model for all images (SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, ...).")
@click.option("--camera-params", type=str, default=None, help='Its parameters in COLMAP order, e.g. "fx,fy,cx,cy" for PINHOLE.')
@click.option("--cameras-file", type=click.Path(path_type=Path), default=None, help='Per-image intrinsics: JSON {"<image>": {"model": ..., "params": [...]}, "*": {...}} or a COLMAP model folder.')
@click.option("--clip-boxes", is_flag=True, help="Clip boxes that stick out of their image instead of failing.")
@click.option("--min-box-matches", type=click.IntRange(1), default=3, show_default=True, help="Matched boxes for a pair to be a view-graph edge.")
@click.option("--attach-min-inliers", type=click.IntRange(0), default=6, show_default=True, help="Cameras that no verified pair reaches are attached through pairs with this many 5-point inliers (rough poses, listed in prago_run.json); 0: leave them out.")
@click.option("--keypoints", type=click.Choice(["in_boxes", "all"]), default="all", show_default=True, help="Matches given to the 5-point solver: all putative matches, or only those inside matched boxes (the paper's input).")
@click.option("--rotation-averaging", type=click.Choice(["auto", "prago", "irls", "glomap"]), default="auto", show_default=True, help="Rotation averaging: the PRAGO network (started from IRLS), robust L1+IRLS (Geman-McClure) or GLOMAP's averager; auto: prago whenever the weights load, else irls.")
@click.option("--refine/--no-refine", "refine", default=None, help="Refine the relative poses with the PRAGO network (default: whenever the weights load).")
@click.option("--weights", "weights_dir", type=click.Path(path_type=Path), default=None, help="Folder of PRAGO weights (default: $PRAGO_WEIGHTS_DIR, else the installed ones).")
@click.option("--features", "feature_method", type=click.Choice(["auto", "sift", "asift"]), default="auto", show_default=True, help="Local features: SIFT, then affine-simulated SIFT for the pairs between the parts of the view graph that SIFT leaves apart (auto); SIFT alone; or affine-simulated SIFT everywhere (more matches between views far apart; slower, less precise).")
@click.option("--max-features", type=click.IntRange(100), default=None, help="Strongest detections kept per image  [default: 8000 for sift and auto's SIFT pass, 4000 for asift]")
@click.option("--bundle-adjust", is_flag=True, help="Refine each model with pycolmap's bundle adjustment before writing it.")
@click.option("--database", type=click.Path(path_type=Path), default=None, help="Also write a COLMAP database (keypoints, matches, two-view geometries) here.")
@click.option("--output-format", type=click.Choice(["bin", "txt"]), default="bin", show_default=True, help="COLMAP model format.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed: runs with the same inputs and seed give the same output.")
@click.option("--threads", type=click.IntRange(1), default=2, show_default=True, help="Worker threads.")
@click.option("--overwrite", is_flag=True, help="Replace an existing output folder (and database).")
@click.option("--json", "as_json", is_flag=True, help="Print a machine-readable summary on stdout.")
@click.option("--plot", type=click.Path(path_type=Path), default=None, help="Also draw the view graph and camera frusta of the largest model to this PNG (needs matplotlib: pip install prago[plot]).")
@click.option("-v", "--verbose", count=True, help="More detail on stderr (-vv: also COLMAP's own logs).")
@click.option("-q", "--quiet", is_flag=True, help="Only errors on stderr.")
def run_cmd(images: Path, boxes: Path, output: Path, camera_model, camera_params, cameras_file, clip_boxes, min_box_matches,
            attach_min_inliers, keypoints, rotation_averaging, refine, weights_dir, feature_method, max_features, bundle_adjust, database, output_format, seed, threads, overwrite,
            as_json, plot, verbose, quiet) -> None:
    """Reconstruct IMAGES (a folder) with the objectness boxes in BOXES (prago-boxes/1 or COCO JSON)."""
    loader = None
    try:
        from prago_cli.errors import InputError, OutputExistsError

        if output.exists() and not overwrite:
            raise OutputExistsError("output already exists (pass --overwrite to replace it)", path=output)
        if database is not None and database.exists() and not overwrite:
            raise OutputExistsError("database already exists (pass --overwrite to replace it)", path=database)
        refine_mode = "auto" if refine is None else ("on" if refine else "off")
        from prago_cli.networks.worker import start_loading

        # before the pipeline's own imports: the networks' worker process imports torch beside them
        loader = start_loading(refine_mode, rotation_averaging, weights_dir)
        from prago_cli.config import RunConfig
        from prago_cli.io.cameras import parse_camera_params

        _silence_colmap(verbose)
        params = parse_camera_params(camera_params) if camera_params else None
        if cameras_file is not None and not cameras_file.exists():
            raise InputError("cameras file not found", path=cameras_file)
        if plot is not None:
            _require_plotting(plot)
        cfg = RunConfig(seed=seed, num_threads=threads).replace(
            boxes={"clip": clip_boxes},
            cameras={"camera_model": camera_model, "camera_params": params, "cameras_file": cameras_file},
            features={"method": feature_method, "max_num_features": max_features, "num_threads": threads},
            matching={"num_threads": threads},
            box_association={"min_box_matches": min_box_matches},
            view_graph={"attach_min_inliers": attach_min_inliers},
            two_view={"keypoints": keypoints},
            rotation={"method": rotation_averaging},
            networks={"refine": refine_mode, "weights_dir": str(weights_dir) if weights_dir is not None else None},
            bundle_adjust={"enabled": bundle_adjust},
        )
        summary = _run(images, boxes, output, cfg, database, output_format, overwrite, verbose, quiet, plot, loader)
    except Exception as err:  # noqa: BLE001 - every failure gets one line and an exit code
        _fail(err, verbose)
        return
    finally:
        if loader is not None:
            loader.close()
    if as_json:
        click.echo(json.dumps(summary, indent=1, default=str))


def _require_plotting(png: Path) -> None:
    """Fail before any work when --plot cannot be served; the message names ``pip install prago[plot]``."""
    from prago_cli.errors import InputError
    from prago_cli.plots import require_matplotlib

    require_matplotlib()
    if not Path(png).absolute().parent.is_dir():
        raise InputError("the folder of the plot does not exist", path=Path(png).absolute().parent)


def _run(images, boxes, output, cfg, database, output_format, overwrite, verbose, quiet, plot=None, loader=None) -> dict:
    from prago_cli.io.colmap_model import model_to_reconstruction, write_models
    from prago_cli.pipeline import run
    from prago_cli.report import run_summary

    console = _console()
    show_progress = not quiet and sys.stderr.isatty()
    with _ProgressUI(show_progress) as progress:
        result = run(images, boxes, cfg, progress=progress, preload=loader)
    if not quiet:
        for w in result.warnings:
            console.print(f"[yellow]warning:[/] {w}", soft_wrap=True)
    recs = [model_to_reconstruction(m, result.images, result.cameras, result.features) for m in result.models]
    paths = [Path(output) / str(k) for k in range(len(recs))]
    summary = run_summary(result, paths)
    if database is not None:
        from prago_cli.io.colmap_db import write_database

        write_database(database, result, overwrite=overwrite)
        summary["database"] = str(database)
    write_models(output, recs, summary, output_format=output_format, overwrite=overwrite)
    if plot is not None:
        from prago_cli.plots import plot_run

        plot_run(result, plot)
    if not quiet:
        _render_run(console, result, summary, output, verbose)
    return summary


def _render_run(console, result, summary: dict, output: Path, verbose: int) -> None:
    from rich.table import Table

    s = result.stats
    console.print(
        f"{s['num_images']} images ({s['num_images_with_boxes']} with boxes), {s['num_pairs']} pairs, "
        f"{s['num_candidate_edges']} passed box matching and the 5-point check, {s['num_edges']} edges in the view graph"
    )
    affine = s.get("affine_pass") or {}
    if affine.get("pairs"):
        console.print(f"affine-simulated SIFT on the {affine['pairs']} pairs between the parts SIFT left apart "
                      f"({affine['images']} images): {affine['pairs_improved']} better estimates")
    table = Table(title=None, show_edge=False)
    for col in ("model", "images", "points3D", "track length", "reproj. error (px)"):
        table.add_column(col, justify="right")
    for m in summary["models"]:
        table.add_row(f"{output}/{m['index']}", str(m["num_images"]), str(m["num_points3D"]),
                      f"{m['mean_track_length']:.2f}", f"{m['mean_reprojection_error_px']:.2f}")
    console.print(table)
    for name, info in summary["images"].items():
        if info["model"] is None:
            console.print(f"[yellow]left out:[/] {name}: {info['reason']}", soft_wrap=True)
    t = result.timings
    if verbose:
        console.print("timings: " + ", ".join(f"{k} {v:.2f}s" for k, v in t.items()))
    else:
        console.print(f"done in {t.get('total', 0.0):.1f} s")
    if summary["models"]:
        known = all(result.cameras[k].known for k in result.models[0].image_ids)
        fix = " --BundleAdjustment.refine_focal_length 0 --BundleAdjustment.refine_extra_params 0" if known else ""
        console.print(f"next: mkdir -p {output}_ba && colmap bundle_adjuster --input_path {output}/0 --output_path {output}_ba{fix}", soft_wrap=True)


@main.command("eval", context_settings=CONTEXT_SETTINGS)
@click.argument("pred", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--gt", "gt", required=True, type=click.Path(path_type=Path), help="Ground-truth COLMAP model (text or binary).")
@click.option("--images", "image_list", type=click.Path(path_type=Path), default=None, help="Text file with the image names the run was given (default: prago_run.json beside PRED, else all GT images).")
@click.option("--summary", is_flag=True, help="Over several PRED runs: the paper's table (median over graphs of the per-graph mean error, share of graphs below thresholds).")
@click.option("--fold-translation", is_flag=True, help="Fold relative translation errors, min(e, 180 - e), for comparison with two-view benchmarks.")
@click.option("--json", "as_json", is_flag=True, help="Print the metrics, with their definitions, as JSON on stdout.")
@click.option("--plot", type=click.Path(path_type=Path), default=None, help="Also draw the per-camera rotation and position error histograms (natural and log) to this PNG (needs matplotlib: pip install prago[plot]).")
@click.option("-v", "--verbose", count=True)
def eval_cmd(pred: tuple[Path, ...], gt: Path, image_list, summary: bool, fold_translation: bool, as_json: bool, plot, verbose: int) -> None:
    """Score the poses of PRED (a COLMAP model, or a folder of sub-models 0, 1, ...) against GT."""
    try:
        from prago_cli.evaluation import EvalConfig, evaluate_model_dir, summarize

        _silence_colmap(verbose)
        cfg = EvalConfig(fold_translation=fold_translation)
        if len(pred) > 1 and not summary:
            raise click.UsageError("several PRED folders need --summary")
        if plot is not None:
            _require_plotting(plot)
        names_override = _read_image_list(image_list) if image_list else None
        results = []
        for p in pred:
            names = names_override if names_override is not None else _run_image_names(p)
            results.append(evaluate_model_dir(gt, p, names, cfg))
        out: dict[str, Any] = summarize(results) if summary else results[0]
        if summary:
            out["runs"] = [{"path": str(p), **{k: r[k] for k in ("n_images", "n_registered", "rot_mean_deg", "rot_median_deg", "pos_mean_m", "pos_median_m")}} for p, r in zip(pred, results)]
        if plot is not None:
            from prago_cli.plots import plot_eval

            plot_eval(results if summary else out, plot)
    except click.UsageError:
        raise
    except Exception as err:  # noqa: BLE001
        _fail(err, verbose)
        return
    if as_json:
        click.echo(json.dumps(out, indent=1, default=str))
    else:
        _render_eval(_console(), out, summary)


def _read_image_list(path: Path) -> list[str]:
    from prago_cli.errors import InputError

    try:
        names = [l.strip() for l in Path(path).read_text().splitlines() if l.strip() and not l.startswith("#")]
    except OSError as e:
        raise InputError(f"cannot read image list: {e.strerror}", path=path) from None
    if not names:
        raise InputError("image list is empty", path=path)
    return names


def _run_image_names(pred: Path) -> list[str] | None:
    """The images a prago run was given, from prago_run.json in PRED or its parent."""
    for cand in (Path(pred) / "prago_run.json", Path(pred).parent / "prago_run.json"):
        if cand.is_file():
            try:
                return sorted(json.loads(cand.read_text())["images"])
            except (ValueError, KeyError, TypeError):
                return None
    return None


def _render_eval(console, out: dict, summary: bool) -> None:
    from rich.table import Table

    if summary:
        table = Table(show_edge=False, title=f"{out['n_graphs']} graphs, registration rate {100 * (out['registration_rate'] or 0):.0f} %")
        rot, pos = out["rot_pct_below"], out["pos_pct_below"]
        for k in rot:
            table.add_column(f"<{k}°", justify="right")
        table.add_column("η rot", justify="right")
        for k in pos:
            table.add_column(f"<{k} m", justify="right")
        table.add_column("η pos", justify="right")
        fmt = lambda v: "-" if v is None else f"{v:.1f}"
        table.add_row(*[fmt(v) for v in rot.values()], _num(out["rot_median_graph_mean_deg"], "°"),
                      *[fmt(v) for v in pos.values()], _num(out["pos_median_graph_mean_m"], " m"))
        console.print(table)
        console.print("η: median over graphs of the per-graph mean error; columns: % of graphs whose mean error is below the threshold")
        return
    console.print(f"registered {out['n_registered']} of {out['n_images']} images")
    table = Table(show_edge=False)
    for col in ("metric", "mean", "median"):
        table.add_column(col, justify="right")
    table.add_row("rotation error (deg)", _num(out["rot_mean_deg"]), _num(out["rot_median_deg"]))
    table.add_row("position error (GT units)", _num(out["pos_mean_m"]), _num(out["pos_median_m"]))
    console.print(table)
    parts = []
    for key, label in (("rra", "RRA"), ("rta", "RTA"), ("auc_max", "AUC")):
        vals = out.get(key) or {}
        parts.append(" ".join(f"{label}@{k}={_num(v)}" for k, v in vals.items()))
    console.print("  ".join(parts))


def _num(v, unit: str = "") -> str:
    return "-" if v is None else f"{v:.3f}{unit}"


from prago_cli.cli_tools import register as _register_tools  # noqa: E402 - the commands around the pipeline

_register_tools(main)

from prago_cli.networks.commands import bench_cmd as _bench_cmd, train_cmd as _train_cmd  # noqa: E402
from prago_cli.synth.commands import synth as _synth  # noqa: E402

main.add_command(_synth)
main.add_command(_train_cmd)
main.add_command(_bench_cmd)

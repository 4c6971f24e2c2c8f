"""The ``prago`` group and its main commands, ``prago run`` and ``prago eval``: parse options, call the library,
render results.

Only the command line knows about rich, colours and exit codes (:mod:`prago_cli.cli._common`; the codes are
:mod:`prago_cli.errors`'). Logs and progress go to stderr; ``--json`` puts a machine-readable summary on stdout.
``detect``, ``export`` and ``info`` live in :mod:`prago_cli.cli.tools`; the lab's commands (``synth``, ``train``,
``bench``) are imported only when one of them is called, so ``prago run`` never imports :mod:`prago_cli.lab`.
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path
from typing import Any

import click

from prago_cli import __version__
from prago_cli.cli._common import (CONTEXT_SETTINGS, ProgressUI, Terminated, console, defer_signals, echo_stdout, fail, handle_signals, restore_signals,
                                   interrupted, raise_if_signalled, release_signals, require_plotting, silence_colmap,
                                   single_thread_blas)

ALL_TRUSTED_FROM = 0.99  # the run summary names no least-trusted images when every confidence is at least this


class _LazyGroup(click.Group):
    """A group whose lab commands are imported when called (or listed by ``--help``), not at start-up."""

    LAZY = {"synth": ("prago_cli.lab.synth.commands", "synth"), "train": ("prago_cli.lab.commands", "train_cmd"),
            "bench": ("prago_cli.lab.commands", "bench_cmd"), "graphs": ("prago_cli.lab.commands", "graphs_cmd"),
            "train-confidence": ("prago_cli.lab.commands", "train_confidence_cmd"), "train-edges": ("prago_cli.lab.commands", "train_edges_cmd")}

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(set(super().list_commands(ctx)) | set(self.LAZY))

    def get_command(self, ctx: click.Context, name: str):
        if name in self.LAZY and name not in self.commands:
            module, attr = self.LAZY[name]
            self.add_command(getattr(importlib.import_module(module), attr), name)
        return super().get_command(ctx, name)


@click.group(cls=_LazyGroup, context_settings=CONTEXT_SETTINGS)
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
@click.option("--rotation-averaging", type=click.Choice(["auto", "prago", "irls", "glomap"]), default="auto", show_default=True, help="Rotation averaging: the PRAGO network (started from IRLS), robust L1+IRLS (Geman-McClure) or GLOMAP's averager; auto: prago where the view graph needs the networks (some image not held by two strong pairs) and the weights load, else irls.")
@click.option("--refine/--no-refine", "refine", default=None, help="Refine the relative poses with the PRAGO network (default: where the view graph needs the networks and the weights load).")
@click.option("--weights", "weights_dir", type=click.Path(path_type=Path), default=None, help="Folder of PRAGO weights (default: $PRAGO_WEIGHTS_DIR, else the installed ones).")
@click.option("--features", "feature_method", type=click.Choice(["auto", "sift", "asift"]), default="auto", show_default=True, help="Local features: SIFT, then affine-simulated SIFT for the pairs between the parts of the view graph that SIFT leaves apart (auto); SIFT alone; or affine-simulated SIFT everywhere (more matches between views far apart; slower, less precise).")
@click.option("--max-features", type=click.IntRange(100), default=None, help="Strongest detections kept per image  [default: 8000 for sift and auto's SIFT pass, 4000 for asift]")
@click.option("--bundle-adjust", is_flag=True, help="Refine each model with pycolmap's bundle adjustment before writing it.")
@click.option("--clean-tracks", is_flag=True,
              help="Write prago's own poses with the tracks that --bundle-adjust keeps (it runs the adjustment to choose them), "
                   "so that colmap bundle_adjuster from them, run twice as the printed next: line does, reaches what --bundle-adjust reaches.")
@click.option("--database", type=click.Path(path_type=Path), default=None, help="Also write a COLMAP database (keypoints, matches, two-view geometries) here.")
@click.option("--output-format", type=click.Choice(["bin", "txt"]), default="bin", show_default=True, help="COLMAP model format.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed: runs with the same inputs and seed give the same output.")
@click.option("--pairs", "pairs", default=None, metavar="auto|exhaustive|retrieval|sequential|FILE", help="Image pairs to match: every pair, each image's most similar images by a global descriptor of its features (retrieval), each with the next ones in name order (sequential), or a COLMAP match_pairs file (one 'name1 name2' a line); auto: exhaustive up to 50 images, retrieval above.  [default: auto]")
@click.option("--threads", type=click.IntRange(1), default=2, show_default=True, help="Worker threads.")
@click.option("--config", "config_path", type=click.Path(path_type=Path), default=None, help="Start from the configuration of a previous run (its OUT/prago_run.json) or a JSON config; options given here override it.")
@click.option("--set", "overrides", multiple=True, metavar="STAGE.KEY=VALUE", help="Set any configuration field (repeatable), e.g. --set two_view.threshold_px=1.5; applied last.")
@click.option("--overwrite", is_flag=True, help="Replace an existing output folder (and database).")
@click.option("--json", "as_json", is_flag=True, help="Print a machine-readable summary on stdout.")
@click.option("--plot", type=click.Path(path_type=Path), default=None, help="Also draw the view graph and camera frusta of the largest model to this PNG (needs matplotlib: pip install prago[plot]).")
@click.option("-v", "--verbose", count=True, help="More detail on stderr (-vv: also COLMAP's own logs).")
@click.option("-q", "--quiet", is_flag=True, help="Only errors on stderr.")
def run_cmd(images: Path, boxes: Path, output: Path, database, output_format, config_path, overrides, overwrite, as_json, plot, verbose, quiet,
            **options) -> None:
    """Reconstruct IMAGES (a folder) with the objectness boxes in BOXES (prago-boxes/1 or COCO JSON)."""
    previous = handle_signals(fresh=True)
    try:
        _run_cmd(images, boxes, output, database, output_format, config_path, overrides, overwrite, as_json, plot, verbose, quiet, options)
    finally:
        restore_signals(previous)  # a caller running the command in its own process gets its handler back


def _run_cmd(images, boxes, output, database, output_format, config_path, overrides, overwrite, as_json, plot, verbose, quiet, options) -> None:
    loader = None
    try:
        stale = _check_outputs(output, database, plot, overwrite)
        if config_path is None and not overrides and (options["refine"] is True or options["rotation_averaging"] == "prago"):
            # networks asked for: the worker process starts importing torch before the pipeline's own imports, and
            # overlaps them (by default the run loads them only if its view graph needs them)
            loader = _start_loading(options["refine"], options["rotation_averaging"], options["weights_dir"])
        cfg = _run_config(click.get_current_context(), options, config_path, overrides)
        from prago_cli.networks.worker import loads_early  # light: imports nothing heavy

        if loader is None and loads_early(cfg):
            loader = _start_loading(cfg.networks.refine, cfg.rotation.method, cfg.networks.weights_dir)
        silence_colmap(verbose)
        handle_signals()  # again: importing pycolmap installed glog's SIGTERM handler, which aborts with a stack trace
        if plot is not None:
            require_plotting(plot)
        summary = _run(images, boxes, output, cfg, database, output_format, overwrite, verbose, quiet, plot, loader, stale)
    except (KeyboardInterrupt, Terminated) as err:
        if loader is not None:
            loader.close()
        interrupted(err)
    except Exception as err:  # noqa: BLE001 - every failure gets one line and an exit code
        if loader is not None:
            loader.close()
        fail(err, verbose)
    if loader is not None:
        loader.close()
    if as_json:
        echo_stdout(json.dumps(summary, indent=1, default=str))


def _check_outputs(output: Path, database: Path | None, plot: Path | None, overwrite: bool) -> list[str]:
    """Every output location checked before any work (exists without --overwrite, wrong type, parent missing
    or not writable); the temporary folders that killed runs left beside OUT removed. Returns warnings."""
    from prago_cli.io.colmap_model import check_output_dir, check_output_file, remove_stale_temporaries

    check_output_dir(output, overwrite)
    if database is not None:
        check_output_file(database, overwrite, "database")
    if plot is not None:
        check_output_file(plot, True, "plot")  # a picture is redrawn in place
    return [f"removed {p}, left by a run that was killed" for p in remove_stale_temporaries(output)]


def _start_loading(refine, rotation_averaging, weights_dir):
    from prago_cli.networks.worker import start_loading

    mode = refine if isinstance(refine, str) else ("auto" if refine is None else ("on" if refine else "off"))
    return start_loading(mode, rotation_averaging, weights_dir)


# ``prago run``'s options -> the configuration fields they set
_OPTION_FIELDS = {
    "seed": [("seed", None)], "threads": [("num_threads", None), ("features", "num_threads"), ("matching", "num_threads")],
    "clip_boxes": [("boxes", "clip")], "camera_model": [("cameras", "camera_model")], "camera_params": [("cameras", "camera_params")],
    "cameras_file": [("cameras", "cameras_file")], "feature_method": [("features", "method")], "max_features": [("features", "max_num_features")],
    "min_box_matches": [("box_association", "min_box_matches")], "attach_min_inliers": [("view_graph", "attach_min_inliers")],
    "keypoints": [("two_view", "keypoints")], "rotation_averaging": [("rotation", "method")], "refine": [("networks", "refine")],
    "weights_dir": [("networks", "weights_dir")], "bundle_adjust": [("bundle_adjust", "enabled")],
    "clean_tracks": [("bundle_adjust", "clean_tracks")],
    "pairs": [("pairs", "method"), ("pairs", "file")],
}


def _run_config(ctx: click.Context, options: dict[str, Any], config_path: Path | None, overrides: tuple[str, ...]):
    """The run's configuration: the defaults, or ``--config``'s; then every option given on the command line
    (with ``--config``, only those the user typed override it); then ``--set``, in order."""
    from prago_cli.config import ConfigError, RunConfig, apply_overrides, load_config
    from prago_cli.errors import InputError
    from prago_cli.io.cameras import parse_camera_params

    values = dict(options)
    if values["camera_params"] is not None and not values["camera_params"].strip():
        raise ConfigError("--camera-params is empty (give the parameters in COLMAP order, e.g. fx,fy,cx,cy)")
    values["camera_params"] = parse_camera_params(values["camera_params"]) if values["camera_params"] else None
    values["refine"] = "auto" if values["refine"] is None else ("on" if values["refine"] else "off")
    values["weights_dir"] = str(values["weights_dir"]) if values["weights_dir"] is not None else None
    values["pairs"], pairs_file = _pairs_option(values["pairs"])
    if values["cameras_file"] is not None and not values["cameras_file"].exists():
        raise InputError("cameras file not found", path=values["cameras_file"])
    cfg = load_config(config_path) if config_path is not None else RunConfig()
    given = {k for k in values if config_path is None or ctx.get_parameter_source(k) not in (click.core.ParameterSource.DEFAULT, None)}
    top: dict[str, Any] = {}
    stages: dict[str, dict[str, Any]] = {}
    if values["pairs"] is None:  # not given: the default (or --config's)
        given.discard("pairs")
    for option in sorted(given):
        for section, name in _OPTION_FIELDS[option]:
            if name is None:
                top[section] = values[option]
            elif (option, name) == ("pairs", "file"):
                stages.setdefault(section, {})[name] = pairs_file
            else:
                stages.setdefault(section, {})[name] = values[option]
    cfg = cfg.replace(**top, **stages)
    return apply_overrides(cfg, overrides)


def _pairs_option(value: str | None) -> tuple[str | None, str | None]:
    """``--pairs``: a method name, or the path of a pairs file (which must exist) -> (method, file)."""
    from prago_cli.errors import InputError
    from prago_cli.stages.pairs import PairsMethod

    if value is None or (value in {m.value for m in PairsMethod} and value != PairsMethod.FILE):
        return value, None
    path = Path(value)
    if not path.is_file():
        raise InputError("pairs file not found (--pairs takes auto, exhaustive, retrieval, sequential or a file)", path=path)
    return "file", str(path.resolve())


def _run(images, boxes, output, cfg, database, output_format, overwrite, verbose, quiet, plot=None, loader=None, stale=()) -> dict:
    from rich.markup import escape

    from prago_cli.api import run

    out = console()
    with ProgressUI(not quiet and sys.stderr.isatty(), remaining=True) as progress:  # per stage: counts, time, time left
        done = run(images, boxes, cfg, progress=progress, preload=loader)
    raise_if_signalled()  # a signal whose exception Python dropped still ends the run before anything is written
    done.result.warnings[:0] = list(stale)
    if not quiet:
        for w in done.result.warnings:
            out.print(f"[yellow]warning:[/] {escape(w)}", soft_wrap=True)
    deferred = defer_signals()  # the commit and what follows it: a run that replaced its output reports success
    try:
        done.write(output, output_format=output_format, overwrite=overwrite, database=database)
        if plot is not None:
            from prago_cli.plots import plot_run

            plot_run(done.result, plot)
        if not quiet:
            _render_run(out, done.result, done.summary, output, verbose, cfg.bundle_adjust.clean_tracks)
    finally:
        release_signals(deferred)
    return done.summary


def _render_run(console, result, summary: dict, output: Path, verbose: int, clean_tracks: bool = False) -> None:
    from rich.markup import escape
    from rich.table import Table

    s = result.stats
    sel = s.get("pair_selection") or {}
    chosen = f" ({sel['method']}, of {sel['num_exhaustive']})" if sel and sel.get("method") != "exhaustive" else ""
    console.print(
        f"{s['num_images']} images ({s['num_images_with_boxes']} with boxes), {s['num_pairs']} pairs{chosen}, "
        f"{s['num_candidate_edges']} passed box matching and the 5-point check, {s['num_edges']} edges in the view graph"
    )
    nets = s.get("networks") or {}
    if verbose and "consulted" in nets:
        console.print(f"PRAGO networks {'consulted' if nets['consulted'] else 'not consulted'}: {escape(nets['reason'])}", soft_wrap=True)
    affine = s.get("affine_pass") or {}
    if affine.get("pairs"):
        console.print(f"affine-simulated SIFT on the {affine['pairs']} pairs between the parts SIFT left apart "
                      f"({affine['images']} images): {affine['pairs_improved']} better estimates")
    for c in (s.get("planar") or {}).get("changed", []):
        console.print(f"planar pair {escape(c['image1'])} - {escape(c['image2'])}: the homography's other pose, which "
                      f"third images vouch for ({c['rotation_change_deg']:.1f} deg away)", soft_wrap=True)
    for m in result.models:
        for r in m.stats.get("reregistered", []):
            console.print(f"placed again by PnP in the adjustment: {escape(r['image'])} ({r['inliers_before']} -> {r['inliers_after']} "
                          f"of {r['correspondences']} matches to the model's points explained)", soft_wrap=True)
    table = Table(title=None, show_edge=False)
    for col in ("model", "images", "points3D", "track length", "reproj. error (px)"):
        table.add_column(col, justify="right")
    for m in summary["models"]:
        table.add_row(f"{output}/{m['index']}", str(m["num_images"]), str(m["num_points3D"]),
                      f"{m['mean_track_length']:.2f}", f"{m['mean_reprojection_error_px']:.2f}")
    console.print(table)
    for name, info in summary["images"].items():
        if info["model"] is None:
            console.print(f"[yellow]left out:[/] {escape(name)}: {escape(info['reason'])}", soft_wrap=True)
    from prago_cli.report import image_confidences, least_trusted

    confidences = image_confidences(summary["images"])
    low = least_trusted(confidences)
    if low and low[0][1] >= ALL_TRUSTED_FROM:  # "1.00" for every name says nothing
        console.print(f"confidence (P(rotation error < 5 deg)): all {len(confidences)} images at {ALL_TRUSTED_FROM:g} or more", soft_wrap=True)
    elif low:
        console.print("least trusted (P(rotation error < 5 deg)): " + ", ".join(f"{escape(n)} {c:.2f}" for n, c in low), soft_wrap=True)
    t = result.timings
    if verbose:
        console.print("timings: " + ", ".join(f"{k} {v:.2f}s" for k, v in t.items()))
    else:
        console.print(f"done in {t.get('total', 0.0):.1f} s")
    if summary["models"]:
        known = all(result.cameras[k].known for k in result.models[0].image_ids)
        fix = " --BundleAdjustment.refine_focal_length 0 --BundleAdjustment.refine_extra_params 0" if known else ""
        console.print(_next_command(output, fix, clean_tracks), soft_wrap=True, markup=False)


def _next_command(output: Path, fix: str, clean_tracks: bool) -> str:
    """The ``colmap bundle_adjuster`` line the run summary ends with. From ``--clean-tracks``' model it runs twice, the
    second from the first's output: from a start degrees off one run stops short of its optimum (Ceres scales the
    problem at its start; on dinoRing w040, after 1,000 iterations the cost is still 0.4 % above what a second run
    reaches), and the second reaches what ``--bundle-adjust`` reaches (docs/benchmarks.md, "colmap bundle_adjuster
    twice")."""
    steps = [(f"{output}/0", f"{output}_ba1"), (f"{output}_ba1", f"{output}_ba")] if clean_tracks else [(f"{output}/0", f"{output}_ba")]
    runs = " && ".join(f"colmap bundle_adjuster --input_path {src} --output_path {dst}{fix}" for src, dst in steps)
    return f"next: mkdir -p {' '.join(dst for _, dst in steps)} && {runs}"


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
        from prago_cli.evaluation import EvalConfig, evaluate_model_dir, summarize, with_confidences
        from prago_cli.report import run_confidences

        silence_colmap(verbose)
        cfg = EvalConfig(fold_translation=fold_translation)
        if len(pred) > 1 and not summary:
            raise click.UsageError("several PRED folders need --summary")
        if plot is not None:
            require_plotting(plot)
        names_override = _read_image_list(image_list) if image_list else None
        results = []
        for p in pred:
            names = names_override if names_override is not None else _run_image_names(p)
            results.append(with_confidences(evaluate_model_dir(gt, p, names, cfg), run_confidences(p)))
        out: dict[str, Any] = summarize(results) if summary else results[0]
        if summary:
            keys = ("n_images", "n_registered", "rot_mean_deg", "rot_median_deg", "pos_mean_m", "pos_median_m")
            out["runs"] = [{"path": str(p), **{k: r[k] for k in keys},
                            **({"confidence": {k: r["confidence"][k] for k in ("n_images", "auroc", "ece")}} if "confidence" in r else {})}
                           for p, r in zip(pred, results)]
        if plot is not None:
            from prago_cli.plots import plot_eval

            plot_eval(results if summary else out, plot)
    except click.UsageError:
        raise
    except Exception as err:  # noqa: BLE001
        fail(err, verbose)
        return
    if as_json:
        click.echo(json.dumps(out, indent=1, default=str))
    else:
        _render_eval(console(), out, summary)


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
        if "confidence" in out:
            console.print(_confidence_line(out["confidence"], f" of {out['confidence']['n_graphs']} runs"), soft_wrap=True)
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
    if "confidence" in out:
        from rich.markup import escape

        conf = out["confidence"]
        per = Table(show_edge=False)
        for col, justify in (("image", "left"), ("rotation error (deg)", "right"), ("confidence", "right"), (f"< {conf['threshold_deg']:g}°", "center")):
            per.add_column(col, justify=justify)
        for name, e in out["per_image"].items():
            ok = e["registered"] and e["rot_err_deg"] < conf["threshold_deg"]
            per.add_row(escape(name), f"{e['rot_err_deg']:.2f}" if e["registered"] else "unregistered",
                        _num(e.get("confidence")), "yes" if ok else "no")
        console.print(per)
        console.print(_confidence_line(conf), soft_wrap=True)


def _confidence_line(conf: dict, where: str = "") -> str:
    return (f"confidence (P(rotation error < {conf['threshold_deg']:g}°)) over {conf['n_images']} registered images{where}: "
            f"AUROC {_num(conf['auroc']) if conf['auroc'] is not None or not conf['n_images'] else '- (one class only)'}, ECE {_num(conf['ece'])}, mean {_num(conf['mean_confidence'])} "
            f"vs observed {_num(conf['accuracy'])}")


def _num(v, unit: str = "") -> str:
    return "-" if v is None else f"{v:.3f}{unit}"


from prago_cli.cli.tools import register as _register_tools  # noqa: E402 - the commands around the pipeline

_register_tools(main)

"""The commands around the pipeline: ``prago detect``, ``prago export``, ``prago info``.

Part of the command line (one-line errors, exit codes and the progress bar come from
:mod:`prago_cli.cli._common`): the library modules (:mod:`prago_cli.detect`, :mod:`prago_cli.export`,
:mod:`prago_cli.info`) return data, these functions render it. :func:`register` adds the commands to
the ``prago`` group.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import click

from prago_cli.cli._common import CONTEXT_SETTINGS, ProgressUI, console, fail, silence_colmap


# ------------------------------------------------------------------------------------------------ detect


@click.command("detect", context_settings=CONTEXT_SETTINGS)
@click.argument("images", type=click.Path(path_type=Path))
@click.option("-o", "--output", "output", required=True, type=click.Path(path_type=Path), help="Boxes file to write (prago-boxes/1 JSON).")
@click.option("--method", type=click.Choice(["fast", "single", "quality"]), default="fast", show_default=True, help="Selective-search strategy (single: 4-6x faster, worse on TUM; quality: much slower).")
@click.option("--max-side", type=click.IntRange(16), default=320, show_default=True, help="Longer side (px) of the copy searched.")
@click.option("--top-n", type=click.IntRange(1), default=50, show_default=True, help="Boxes kept per image (the boxes shipped in ../shared/data: 30).")
@click.option("--nms", "nms_iou", type=click.FloatRange(0.0, 1.0, min_open=True), default=0.5, show_default=True, help="Non-maximum suppression IoU.")
@click.option("--min-area", type=click.FloatRange(0.0, 1.0), default=0.02, show_default=True, help="Smallest box, fraction of the image area.")
@click.option("--max-area", type=click.FloatRange(0.0, 1.0), default=0.60, show_default=True, help="Largest box, fraction of the image area.")
@click.option("--max-aspect", type=click.FloatRange(1.0), default=4.0, show_default=True, help="Largest aspect ratio max(w/h, h/w).")
@click.option("--seed", type=click.IntRange(0), default=0, show_default=True, help="Seeds selective search's ranking: the same images and seed give the same boxes.")
@click.option("--workers", type=click.IntRange(1), default=2, show_default=True, help="Images processed in parallel (processes); the boxes do not depend on it.")
@click.option("--overwrite", is_flag=True, help="Replace an existing boxes file.")
@click.option("--json", "as_json", is_flag=True, help="Print a machine-readable summary on stdout.")
@click.option("-v", "--verbose", count=True, help="More detail on stderr.")
@click.option("-q", "--quiet", is_flag=True, help="Only errors on stderr.")
def detect_cmd(images: Path, output: Path, method, max_side, top_n, nms_iou, min_area, max_area, max_aspect, seed, workers,
               overwrite, as_json, verbose, quiet) -> None:
    """Objectness boxes for the images in IMAGES (a folder), with no model file: selective search.

    \b
    The output is the BOXES input of `prago run`:
      prago detect IMAGES -o boxes.json
      prago run IMAGES boxes.json -o sparse [--camera-model M --camera-params P]
    """
    if min_area >= max_area:
        raise click.UsageError("--min-area must be smaller than --max-area")
    try:
        from dataclasses import asdict

        from prago_cli.detect import DetectConfig, detect_boxes
        from prago_cli.errors import InputError, OutputExistsError
        from prago_cli.io.boxes import save_boxes
        from prago_cli.io.images import list_images

        if output.exists() and not overwrite:
            raise OutputExistsError("output already exists (pass --overwrite to replace it)", path=output)
        if output.is_dir():
            raise InputError("output is a folder, expected a boxes file name", path=output)
        if not output.absolute().parent.is_dir():
            raise InputError("the parent folder of the output does not exist", path=output.absolute().parent)
        cfg = DetectConfig(method=method, max_side_px=max_side, min_area_frac=min_area, max_area_frac=max_area,
                           max_aspect=max_aspect, nms_iou=nms_iou, top_n=top_n, seed=seed, workers=workers)
        infos = list_images(images)
        t0 = time.perf_counter()
        with ProgressUI(not quiet and sys.stderr.isatty()) as ui:
            boxes = detect_boxes(infos, cfg, progress=lambda stage, done, total: ui("detecting proposals", done, total))
        elapsed = time.perf_counter() - t0
        save_boxes(output, [im.name for im in infos], boxes)
        counts = [len(b) for b in boxes]
        summary = {
            "format": "prago-detect/1", "output": str(output), "images": str(images), "num_images": len(infos),
            "boxes_per_image": {"min": min(counts), "mean": sum(counts) / len(counts), "max": max(counts)},
            "time_s": round(elapsed, 4), "s_per_image": round(elapsed / len(infos), 4), "config": asdict(cfg),
            "images_without_boxes": [im.name for im, n in zip(infos, counts) if n == 0],
        }
    except Exception as err:  # noqa: BLE001 - every failure gets one line and an exit code
        fail(err, verbose)
        return
    if not quiet:
        from rich.markup import escape

        out = console()
        b = summary["boxes_per_image"]
        out.print(f"{len(infos)} images, {b['mean']:.1f} boxes per image ({b['min']}-{b['max']}), "
                      f"{summary['s_per_image']:.2f} s per image with {workers} worker{'s' if workers > 1 else ''}; wrote {escape(str(output))}", soft_wrap=True)
        for name in summary["images_without_boxes"]:
            out.print(f"[yellow]warning:[/] {escape(name)}: no box passed the filters", soft_wrap=True)
        out.print(escape(f"next: prago run {images} {output} -o sparse"), soft_wrap=True)
    if as_json:
        click.echo(json.dumps(summary, indent=1, default=str))


# ------------------------------------------------------------------------------------------------ export


@click.command("export", context_settings=CONTEXT_SETTINGS)
@click.argument("sparse", type=click.Path(path_type=Path))
@click.option("--format", "fmt", required=True, type=click.Choice(["colmap-txt", "transforms-json", "tum", "csv"]), help="Output format (see below).")
@click.option("-o", "--output", "output", required=True, type=click.Path(path_type=Path), help="File to write (a folder for colmap-txt).")
@click.option("--model", "model_index", type=click.IntRange(0), default=None, help="Sub-model of a run output (default 0, the largest).")
@click.option("--image-prefix", default="images", show_default=True, help="transforms-json: folder prefixed to each image name in file_path (relative to the JSON file; '' for none).")
@click.option("--overwrite", is_flag=True, help="Replace an existing output.")
@click.option("--json", "as_json", is_flag=True, help="Print a machine-readable summary on stdout.")
@click.option("-v", "--verbose", count=True)
@click.option("-q", "--quiet", is_flag=True, help="Only errors on stderr.")
def export_cmd(sparse: Path, fmt: str, output: Path, model_index, image_prefix: str, overwrite: bool, as_json: bool,
               verbose: int, quiet: bool) -> None:
    """Write the camera poses of SPARSE (a COLMAP model, or a `prago run` output) for other tools.

    \b
    colmap-txt       COLMAP text model folder: cam_from_world (world-to-camera), OpenCV axes
    transforms-json  nerfstudio / instant-ngp: camera-to-world, OpenGL axes (looks down -z),
                     fl_x fl_y cx cy w h (+ distortion), world axes unchanged
    tum              TUM RGB-D: timestamp tx ty tz qx qy qz qw, world_from_cam, OpenCV axes
    csv              cam_from_world and world_from_cam as qw qx qy qz tx ty tz per image
    Each file names its convention in its header (JSON: the "prago" key). csv and transforms-json
    also carry each camera's confidence, P(rotation error < 5 deg), from the run's prago_run.json.
    """
    try:
        from prago_cli.export import export_model

        silence_colmap(verbose)
        summary = export_model(sparse, fmt, output, overwrite=overwrite, model_index=model_index, image_prefix=image_prefix)
    except Exception as err:  # noqa: BLE001
        fail(err, verbose)
        return
    if not quiet:
        with_conf = f", {summary['num_with_confidence']} with a confidence" if summary.get("num_with_confidence") else ""
        console().print(f"wrote {summary['output']} ({fmt}, {summary['num_images']} images{with_conf} from {summary['model']})", soft_wrap=True, markup=False)
    if as_json:
        click.echo(json.dumps(summary, indent=1))


# ------------------------------------------------------------------------------------------------ info


@click.command("info", context_settings=CONTEXT_SETTINGS)
@click.option("--json", "as_json", is_flag=True, help="Print everything as JSON on stdout.")
@click.option("--card", is_flag=True, help="Also print the weights' training card.")
@click.option("-v", "--verbose", count=True)
def info_cmd(as_json: bool, card: bool, verbose: int) -> None:
    """Versions of prago and its dependencies, the network weights, the colmap binary, threads."""
    try:
        from prago_cli.info import collect_info

        info = collect_info()
    except Exception as err:  # noqa: BLE001
        fail(err, verbose)
        return
    if as_json:
        click.echo(json.dumps(info, indent=1))
        return
    _render_info(info, card)


def _render_info(info: dict, show_card: bool) -> None:
    from rich.console import Console
    from rich.table import Table

    stdout = Console(highlight=False, markup=False)  # stdout: the report is the command's output
    stdout.print(f"prago {info['prago']} (Python {info['python']}, {info['platform']})")
    table = Table(show_edge=False, title=None)
    table.add_column("package")
    table.add_column("version")
    for name, version in info["versions"].items():
        if name != "prago":
            table.add_row(name, version)
    stdout.print(table)
    w = info["weights"]
    if w["status"] == "none found":
        stdout.print("weights: none found (searched " + "; ".join(w["searched"]) + ")", soft_wrap=True)
    else:
        stdout.print(f"weights: {w['status']} in {w['dir']} ({w['origin']})", soft_wrap=True)
        for e in w["entries"]:
            mark = "ok" if e["ok"] else e.get("problem", "not ok")
            stdout.print(f"  {e['name']}: {e['file']} sha256 {e['sha256'] or '-'} ({mark})", soft_wrap=True)
        if w.get("error"):
            stdout.print(f"  {w['error']}", soft_wrap=True)
        if w["card"]:
            if show_card:
                stdout.print(f"training card ({w['card']['file']}):\n{w['card']['text'].rstrip()}", soft_wrap=True)
            else:
                stdout.print(f"  training card: {w['card']['file']} (--card prints it)", soft_wrap=True)
        else:
            stdout.print("  training card: none (no CARD.md or README.md beside the manifest)")
    for key, label in (("confidence", "confidence"), ("edge_reliability", "edge reliability (networks.edges, off by default)")):
        cw = info.get(key)
        if cw is not None:
            mark = "ok" if cw["ok"] else cw["problem"]
            stdout.print(f"{label}: {cw['file'] or '-'} sha256 {cw['sha256'] or '-'} ({mark})", soft_wrap=True)
    c = info["colmap"]
    if c["path"] is None:
        stdout.print("colmap: not on PATH (optional: colmap bundle_adjuster refines prago's output)")
    else:
        stdout.print(f"colmap: {c['path']}, version {c['version'] or 'unknown'}" + (f" ({c['error']})" if c.get("error") else ""), soft_wrap=True)
    t = info["threads"]
    stdout.print(f"threads: {t['cpu_count']} CPUs ({t.get('available_to_process', t['cpu_count'])} available), "
                  f"OpenCV {t['opencv']}, prago default {t['prago_default']} (--threads)")


def register(main: click.Group) -> None:
    """Add ``detect``, ``export`` and ``info`` to the ``prago`` group."""
    for cmd in (detect_cmd, export_cmd, info_cmd):
        main.add_command(cmd)

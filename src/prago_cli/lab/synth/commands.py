"""``prago synth``: generate synthetic view graphs and describe graph files.

Registered lazily by :mod:`prago_cli.cli.app`; conventions as there (:mod:`prago_cli.cli._common`): library errors
become one line on stderr and their exit code (:mod:`prago_cli.errors`), ``--json`` writes a summary to
stdout, progress is a rich bar on stderr only when stderr is a terminal.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import click

from prago_cli.cli._common import CONTEXT_SETTINGS, ProgressUI, fail, console as _console
from prago_cli.errors import InputError

def _split_list(value: str | None) -> list[str]:
    return [v.strip() for v in (value or "").split(",") if v.strip()]


@click.group("synth", context_settings=CONTEXT_SETTINGS)
def synth() -> None:
    """Synthetic 7-Scenes-like view graphs in PoserNet's JSON format (training and test data for PRAGO)."""


@synth.command("graphs", context_settings=CONTEXT_SETTINGS)
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path), help="Output JSON file (PoserNet format, one graph per line).")
@click.option("--num-graphs", type=click.IntRange(0), default=100, show_default=True, help="Graphs in the --split split.")
@click.option("--split", type=click.Choice(["train", "test"]), default="train", show_default=True, help="Split the --num-graphs graphs go to.")
@click.option("--num-test", type=click.IntRange(0), default=0, show_default=True, help="Also write this many graphs to the test split (with --split train).")
@click.option("--seed", type=int, default=0, show_default=True, help="Graph k of a split depends only on (seed, split, k) and the options.")
@click.option("--regime", type=click.Choice(["paper", "clean", "mixed"]), default="paper", show_default=True,
              help="paper: the paper's 7-Scenes inputs; clean: SIFT+MAGSAC-like (sub-degree strong edges, weak wrong ones); mixed: both.")
@click.option("--clean-share", type=click.FloatRange(0.0, 1.0), default=0.5, show_default=True, help="Share of clean graphs in the mixed regime.")
@click.option("--families", type=str, default=None, help="Comma-separated scene families (default: all): office,kitchen,living,tabletop,corridor,stairs.")
@click.option("--holdout", type=str, default=None, help="Comma-separated families held out: left out of the train split, the only ones in the test split.")
@click.option("--box-style", type=click.Choice(["auto", "detector", "proposal"]), default="auto", show_default=True,
              help="Objectness boxes: OLN-like detections, selective-search-like proposals, or a per-graph mixture by regime.")
@click.option("--num-cameras", type=click.IntRange(2, 16), default=8, show_default=True, help="Cameras per graph.")
@click.option("--mean-edges", type=click.FloatRange(1.0), default=15.5, show_default=True, help="Target mean edge count (for 8 cameras; scaled for others).")
@click.option("--allow-disconnected", is_flag=True, help="Keep graphs whose covisibility graph has several components.")
@click.option("--workers", type=click.IntRange(1), default=2, show_default=True, help="Worker processes (the output does not depend on it).")
@click.option("--overwrite", is_flag=True, help="Replace an existing output file.")
@click.option("--json", "as_json", is_flag=True, help="Print a machine-readable summary on stdout.")
@click.option("-v", "--verbose", count=True)
@click.option("-q", "--quiet", is_flag=True, help="Only errors on stderr.")
def graphs_cmd(output: Path, num_graphs: int, split: str, num_test: int, seed: int, regime: str, clean_share: float, families,
               holdout, box_style: str, num_cameras: int, mean_edges: float, allow_disconnected: bool, workers: int,
               overwrite: bool, as_json: bool, verbose: int, quiet: bool) -> None:
    """Generate synthetic view graphs and write them to OUTPUT."""
    from prago_cli.lab.synth.scenes import FAMILY_NAMES

    fams = _split_list(families) or list(FAMILY_NAMES)
    held = _split_list(holdout)
    for f in fams + held:
        if f not in FAMILY_NAMES:
            raise click.BadParameter(f"unknown scene family {f!r} (known: {', '.join(FAMILY_NAMES)})", param_hint="--families/--holdout")
    if num_test and split != "train":
        raise click.BadParameter("--num-test adds a test split to a train split: use it with --split train", param_hint="--num-test")
    train_fams = [f for f in fams if f not in held]
    test_fams = held if held else fams
    jobs: list[tuple[str, int, list[str]]] = []
    if split == "train":
        if num_graphs and not train_fams:
            raise click.BadParameter("--holdout leaves no family for the train split", param_hint="--holdout")
        jobs.append(("train", num_graphs, train_fams))
        if num_test:
            jobs.append(("test", num_test, test_fams))
    else:
        jobs.append(("test", num_graphs, test_fams))
    try:
        from prago_cli.errors import OutputExistsError
        from prago_cli.lab.posernet_json import write_posernet_json
        from prago_cli.lab.synth.graphs import SynthConfig, generate_graphs

        if output.exists() and not overwrite:
            raise OutputExistsError("output already exists (pass --overwrite to replace it)", path=output)
        if output.is_dir():
            raise InputError("is a directory, expected a file name", path=output)
        base = dict(regime=regime, box_style=box_style, clean_share=clean_share, num_cameras=num_cameras,
                    mean_edges=mean_edges, single_component=not allow_disconnected)
        try:
            cfgs = {s: SynthConfig(families=tuple(fl), **base) for s, _n, fl in jobs}
        except ValueError as err:
            raise click.BadParameter(str(err)) from None
        header = {"generator": "prago synth graphs", "seed": seed,
                  "splits": {s: {"num_graphs": n, "families": fl} for s, n, fl in jobs},
                  "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in base.items()}}
        total = sum(n for _s, n, _f in jobs)
        show = not quiet and sys.stderr.isatty()
        t0 = time.perf_counter()
        done = [0]
        with ProgressUI(show, remaining=True) as bar:

            def on_graph(_split: str, _k: int) -> None:
                done[0] += 1
                bar("graphs", done[0], total)

            streams = {s: generate_graphs(n, seed=seed, split=s, cfg=cfgs[s], workers=workers) for s, n, _f in jobs}
            try:
                counts = write_posernet_json(output, streams, header=header, overwrite=overwrite, on_graph=on_graph)
            except OSError as err:
                raise InputError(f"cannot write: {err.strerror or err}", path=output) from None
        seconds = time.perf_counter() - t0
        summary: dict[str, Any] = {"output": str(output), "num_graphs": counts, "seconds": round(seconds, 2),
                                   "size_bytes": output.stat().st_size, **header}
    except click.BadParameter:
        raise
    except Exception as err:  # noqa: BLE001 - every failure gets one line and an exit code
        fail(err, verbose)
        return
    if as_json:
        click.echo(json.dumps(summary, indent=1))
    elif not quiet:
        parts = ", ".join(f"{n} {s}" for s, n in counts.items())
        _console().print(f"wrote {parts} graphs to {output} ({summary['size_bytes'] / 1e6:.1f} MB) in {seconds:.1f} s", markup=False)


@synth.command("stats", context_settings=CONTEXT_SETTINGS)
@click.argument("file", type=click.Path(path_type=Path))
@click.option("--split", type=click.Choice(["train", "test", "all"]), default="all", show_default=True, help="Which split to describe.")
@click.option("--plot", "plot", type=click.Path(path_type=Path), default=None, help="Also write histograms of the edge errors (PNG) like the paper's Fig. 3.")
@click.option("--json", "as_json", is_flag=True, help="Print the statistics, with definitions, as JSON on stdout.")
@click.option("-v", "--verbose", count=True)
def stats_cmd(file: Path, split: str, plot: Path | None, as_json: bool, verbose: int) -> None:
    """Describe the graphs of FILE (a PoserNet graph JSON): shape, boxes, 5-point errors against GT."""
    try:
        from prago_cli.lab.posernet_json import iter_posernet_json
        from prago_cli.lab.synth.stats import GraphStats, plot_histograms

        acc = GraphStats()
        for _s, _k, g in iter_posernet_json(file, None if split == "all" else [split]):
            acc.add(g)
        if acc.n_graphs == 0:
            raise InputError(f"no graphs{'' if split == 'all' else f' in the {split} split'}", path=file)
        acc.check_convention(str(file))
        out = acc.result()
        out["file"] = str(file)
        out["split"] = split
        if plot is not None:
            out["plot"] = str(plot_histograms(out, plot, title=f"{file.name}: {out['num_graphs']} graphs"))
    except Exception as err:  # noqa: BLE001
        fail(err, verbose)
        return
    if as_json:
        click.echo(json.dumps(out, indent=1))
    else:
        _render_stats(_console(), out)


def _fmt(v, digits: int = 2, pct: bool = False) -> str:
    if v is None:
        return "-"
    return f"{100 * v:.1f} %" if pct else f"{v:.{digits}f}"


def _render_stats(console, out: dict) -> None:
    from rich.table import Table

    head = Table(show_edge=False, show_header=False)
    head.add_column("what")
    head.add_column("value", justify="right")
    e, m, b = out["edges_per_graph"], out["matched_per_edge"], out["boxes_per_image"]
    head.add_row("graphs", str(out["num_graphs"]))
    head.add_row("cameras per graph (mean)", _fmt(out["cameras_per_graph"]["mean"]))
    head.add_row("edges per graph: mean / median [p10, p90]", f"{_fmt(e['mean'])} / {_fmt(e['p50'], 0)} [{_fmt(e['p10'], 0)}, {_fmt(e['p90'], 0)}]")
    head.add_row("single-component graphs", _fmt(out["single_component_share"], pct=True))
    head.add_row("boxes per image: mean / median", f"{_fmt(b['mean'], 1)} / {_fmt(b['p50'], 0)}")
    head.add_row("matched detections per edge: mean / median [p10, p90]", f"{_fmt(m['mean'], 1)} / {_fmt(m['p50'], 0)} [{_fmt(m['p10'], 0)}, {_fmt(m['p90'], 0)}]")
    if "support" in out:
        s = out["support"]
        head.add_row("keypoints / inliers per edge (median)", f"{_fmt(s['num_keypoints']['p50'], 0)} / {_fmt(s['num_inliers']['p50'], 0)}")
    if "families" in out:
        head.add_row("families", ", ".join(f"{k} {v}" for k, v in out["families"].items()))
        head.add_row("regimes", ", ".join(f"{k} {v}" for k, v in out["regimes"].items()))
    console.print(head)
    t = Table(show_edge=False, title="edge errors against ground truth (degrees)")
    t.add_column("source", no_wrap=True, min_width=13)
    for col in ("edges", "missing", "rot median", "rot p25/p75/p90", "rot >30°", "rot >150°", "tr median", "tr >90°", "graph-mean rot (median)"):
        t.add_column(col, justify="right")
    for name, s in out["sources"].items():
        r = s["rot_err_deg"]
        t.add_row(name, str(s["num_edges"]), _fmt(s["missing_share"], pct=True), _fmt(r["median"]),
                  f"{_fmt(r['p25'], 1)}/{_fmt(r['p75'], 1)}/{_fmt(r['p90'], 1)}", _fmt(s["rot_share_above_30"], pct=True),
                  _fmt(s["rot_share_above_150"], pct=True), _fmt(s["trans_err_deg"]["median"]), _fmt(s["trans_share_above_90"], pct=True),
                  _fmt(s["graph_mean_rot_err_deg_median"]))
    console.print(t)
    if out.get("plot"):
        console.print(f"histograms: {out['plot']}")

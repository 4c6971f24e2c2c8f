"""``prago train`` and ``prago bench``: click commands (registered lazily on the main group by :mod:`prago_cli.cli.app`)."""

from __future__ import annotations

import json
from pathlib import Path

import click

from prago_cli.cli._common import CONTEXT_SETTINGS, console as _console, fail


@click.command("train", context_settings=CONTEXT_SETTINGS)
@click.option("--config", "config_path", type=click.Path(path_type=Path, exists=True), default=None, help="JSON training config (default: weights/train_config.json, the recorded one).")
@click.option("--workdir", type=click.Path(path_type=Path), default=Path("train_work"), show_default=True, help="Data, checkpoints and logs; rerunning resumes.")
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None, help="Where to export the weights (default: WORKDIR/weights).")
@click.option("--train-data", type=click.Path(path_type=Path), default=None, help="PoserNet-format training graphs (default: generated with prago synth into WORKDIR).")
@click.option("--val-data", type=click.Path(path_type=Path), default=None, help="Validation graphs (default: generated, held-out scene family).")
@click.option("--max-minutes", type=float, default=None, help="Stop after this long (resume later with the same command).")
@click.option("-q", "--quiet", is_flag=True)
def train_cmd(config_path, workdir, output, train_data, val_data, max_minutes, quiet) -> None:
    """Train the PRAGO networks on synthetic graphs (CPU), resumable, and export TorchScript weights."""
    try:
        from prago_cli.lab.pipeline_train import train_and_export

        summary = train_and_export(config_path, workdir, output, train_data, val_data, max_minutes,
                                   log=(lambda m: None) if quiet else (lambda m: _console().print(m, soft_wrap=True, markup=False)))
    except Exception as err:  # noqa: BLE001
        fail(err)
        return
    click.echo(json.dumps(summary, indent=1, default=str))


@click.command("bench", context_settings=CONTEXT_SETTINGS)
@click.argument("graphs", type=click.Path(path_type=Path))
@click.option("--split", type=click.Choice(["train", "test"]), default="test", show_default=True)
@click.option("--limit", type=click.IntRange(1), default=None, help="Only the first N graphs.")
@click.option("--weights", "weights_dir", type=click.Path(path_type=Path), default=None, help="Weights folder (default: the installed ones).")
@click.option("--plot", type=click.Path(path_type=Path), default=None, help="Edge-error histograms before and after refinement and the transfer matrix (PNG), as the paper's Fig. 3.")
@click.option("--workers", type=click.IntRange(1), default=2, show_default=True, help="Processes (results do not depend on it).")
@click.option("--oracle", is_flag=True, help="Also the ground-truth bounds of refinement: raw edges above 150 or 30 degrees set to their true pose, "
              "or those above 30 degrees weighted 1e-6, or replaced by their box-centre 5-point estimate (bb_centre_5pt) where they have one, "
              "each through IRLS + BATA; and how good those box-centre estimates are.")
@click.option("--json", "as_json", is_flag=True, help="Per pipeline the keys of `prago eval --summary`, plus edges_over_150_deg_pct.")
def bench_cmd(graphs: Path, split: str, limit, weights_dir, plot, workers, oracle, as_json) -> None:
    """The paper's Tables 1 and 3 on PoserNet-format graphs: raw and refined inputs through each averager."""
    try:
        from prago_cli.errors import InputError
        from prago_cli.lab.benchmark import run_bench
        from prago_cli.networks.weights import load_modules

        if not Path(graphs).is_file():
            raise InputError("graphs file not found", path=graphs)
        nets = load_modules(weights_dir, names=("refine", "rago", "refine_separate", "rago_separate"))
        import pycolmap

        pycolmap.logging.minloglevel = 2
        out = run_bench(graphs, nets, split, limit, workers=workers, oracles=oracle)
        if plot:
            from prago_cli.lab.plots import plot_refinement

            plot_refinement(out, plot)
    except Exception as err:  # noqa: BLE001
        fail(err)
        return
    out.pop("edge_errors_deg", None)
    if as_json:
        click.echo(json.dumps(out, indent=1, default=float))
        return
    _render(out)


@click.command("graphs", context_settings=CONTEXT_SETTINGS)
@click.argument("scenes", nargs=-1, required=True, type=click.Path(path_type=Path, exists=True, file_okay=False))
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True, help="PoserNet-format graphs file to write.")
@click.option("--boxes", "boxes_dir", type=click.Path(path_type=Path, exists=True, file_okay=False), default=None,
              help="Folder of boxes files named <scene>.json (default: each scene's own boxes.json).")
@click.option("--subsets", is_flag=True, help="Each scene's subsets.json instead of sampled subsets.")
@click.option("--size", "sizes", type=click.IntRange(5, 30), multiple=True, default=(8,), show_default=True,
              help="Images per graph (repeatable: --num-graphs graphs of each size).")
@click.option("--num-graphs", type=click.IntRange(1), default=400, show_default=True, help="Sampled graphs per scene and size.")
@click.option("--scene-graphs", "scene_counts", multiple=True, metavar="SCENE=N", help="Sampled graphs for one scene (repeatable; default --num-graphs).")
@click.option("--max-view-angle", type=click.FloatRange(0, 180, min_open=True), default=60.0, show_default=True,
              help="Covisible: ground-truth viewing directions within this angle (degrees).")
@click.option("--test-scenes", default="", help="Comma-separated scene names whose graphs go to the test split (leave-one-scene-out).")
@click.option("--cache", "cache_dir", type=click.Path(path_type=Path), default=Path("graphs_cache"), show_default=True,
              help="Features and pairs per scene, reused by later calls.")
@click.option("--seed", type=click.IntRange(0), default=0, show_default=True)
@click.option("--workers", type=click.IntRange(1), default=2, show_default=True, help="Processes (the file does not depend on it).")
@click.option("--no-run", is_flag=True, help="Graphs only: not the run's poses, errors and confidence inputs (much faster).")
@click.option("--set", "overrides", multiple=True, metavar="STAGE.KEY=VALUE",
              help="Set a field of the run's configuration (repeatable), as prago run --set does; after the lab's own "
                   "(networks.refine=off, rotation.method=irls).")
@click.option("--overwrite", is_flag=True, help="Replace an existing output file.")
@click.option("-q", "--quiet", is_flag=True)
def graphs_cmd(scenes, output, boxes_dir, subsets, sizes, num_graphs, scene_counts, max_view_angle, test_scenes, cache_dir, seed, workers, no_run,
               overrides, overwrite, quiet) -> None:
    """Real view graphs from SCENES (folders with images/, gt/ and boxes), built by prago run's own stages."""
    try:
        from prago_cli.lab.real_graphs import GraphsConfig, SceneSpec, build_graphs

        test = {t for t in test_scenes.split(",") if t}
        counts = {}
        for item in scene_counts:
            name, sep, n = item.partition("=")
            if not sep or not n.isdigit() or int(n) < 1:
                raise click.BadParameter(f"{item!r} is not SCENE=N with N >= 1", param_hint="--scene-graphs")
            counts[name] = int(n)
        specs = [SceneSpec(Path(s), boxes=(boxes_dir / f"{Path(s).name}.json") if boxes_dir else None,
                           subsets=(Path(s) / "subsets.json") if subsets else None, split="test" if Path(s).name in test else "train",
                           num_graphs=counts.get(Path(s).name))
                 for s in scenes]
        unknown = (test | set(counts)) - {Path(s).name for s in scenes}
        if unknown:
            raise click.BadParameter(f"not among the scenes: {', '.join(sorted(unknown))}", param_hint="--test-scenes / --scene-graphs")
        cfg = GraphsConfig(sizes=tuple(dict.fromkeys(sizes)), num_graphs=num_graphs, max_view_angle_deg=max_view_angle, seed=seed, run=not no_run,
                           overrides=GraphsConfig().overrides + tuple(overrides))
        cfg.run_config()  # an unknown field or a bad value fails here, before any work
        log = (lambda *a: None) if quiet else (lambda stage, done, total: _console().print(f"{stage}: {done}/{total}", markup=False)
                                                if done == total or done % 100 == 0 else None)
        report = build_graphs(specs, output, cfg, cache_dir, overwrite=overwrite, progress=log, workers=workers)
    except click.BadParameter:
        raise
    except Exception as err:  # noqa: BLE001
        fail(err)
        return
    click.echo(json.dumps({"output": str(output), "graphs": report.counts, "scenes": report.per_scene}, indent=1))


def _training_command(name: str, files: str, config_help: str):
    """The options ``train-confidence`` and ``train-edges`` share: the graphs files (several are pooled), ``-o``,
    ``--dev``, ``--config``, ``--no-loso``, ``-q``."""
    def wrap(fn):
        for option in reversed([
            click.argument("graphs", type=click.Path(path_type=Path, exists=True, dir_okay=False), nargs=-1, required=True),  # pooled
            click.option("-o", "--output", type=click.Path(path_type=Path), required=True, help=f"Folder for {files}."),
            click.option("--dev", "dev_graphs", type=click.Path(path_type=Path, exists=True, dir_okay=False), default=None,
                         help="Graphs of scenes never trained on (prago graphs --subsets on the dev sets): metrics only."),
            click.option("--config", "config_path", type=click.Path(path_type=Path, exists=True, dir_okay=False), default=None, help=config_help),
            click.option("--no-loso", is_flag=True, help="Skip the leave-one-scene-out folds (the final model only)."),
            click.option("-q", "--quiet", is_flag=True),
        ]):
            fn = option(fn)
        return click.command(name, context_settings=CONTEXT_SETTINGS)(fn)
    return wrap


def _train_log(quiet: bool):
    return (lambda m: None) if quiet else (lambda m: _console().print(m, markup=False))


@_training_command("train-confidence", "confidence_v1.{pt,npz,json}",
                   "JSON ConfidenceTrainConfig fields, plus \"commands\" for the card (the shipped one: weights/confidence_config.json).")
def train_confidence_cmd(graphs, output, dev_graphs, config_path, no_loso, quiet) -> None:
    """Train the per-camera confidence on real graphs (prago graphs; several files are pooled), leave-one-scene-out
    metrics, export."""
    try:
        from prago_cli.lab.confidence_train import ConfidenceTrainConfig, train_and_evaluate

        raw = json.loads(Path(config_path).read_text()) if config_path else {}
        commands = raw.pop("commands", [])  # how the graphs and these weights were made (for the card)
        cfg = ConfidenceTrainConfig(**raw)
        info = train_and_evaluate(list(graphs), output, cfg, dev_graphs, loso=not no_loso, log=_train_log(quiet), commands=commands)
    except Exception as err:  # noqa: BLE001
        fail(err)
        return
    click.echo(json.dumps(info, indent=1))


@_training_command("train-edges", "edge_reliability_v1.{pt,npz,json} and EDGES.md",
                   "JSON EdgeTrainConfig fields, \"threshold\" and \"commands\" for the card (the shipped one: weights/edges_config.json).")
def train_edges_cmd(graphs, output, dev_graphs, config_path, no_loso, quiet) -> None:
    """Train the edge-reliability network on real graphs (prago graphs; several files are pooled), leave-one-scene-out
    metrics, export."""
    try:
        from prago_cli.lab.edge_train import config_from_json, train_and_evaluate

        cfg, commands, threshold = config_from_json(json.loads(Path(config_path).read_text()) if config_path else {})
        info = train_and_evaluate(list(graphs), output, cfg, dev_graphs, threshold=threshold, loso=not no_loso, log=_train_log(quiet), commands=commands)
    except Exception as err:  # noqa: BLE001
        fail(err)
        return
    click.echo(json.dumps(info, indent=1))


def _render(out: dict) -> None:
    from rich.table import Table

    console = _console()
    if not console.is_terminal:  # a log file: the whole table, not squeezed into 80 columns
        console.width = max(console.width, 140)
    table = Table(title=f"{out['n_graphs']} graphs", show_edge=False)
    cols = ["pipeline", "η rot", "<3°", "<5°", "<10°", "<30°", "<45°", "η pos", "<0.05", "<0.1", "<0.25", "<0.5", "<0.75"]
    table.add_column(cols[0], no_wrap=True)
    for c in cols[1:]:
        table.add_column(c, justify="right")
    for name, s in out["pipelines"].items():
        rot, pos = s["rot_pct_below"], s["pos_pct_below"]
        table.add_row(name, f"{s['rot_median_graph_mean_deg']:.2f}°", *[f"{rot[k]:.1f}" for k in rot], f"{s['pos_median_graph_mean_m']:.2f} m", *[f"{pos[k]:.1f}" for k in pos])
    console.print(table)
    if "edges_over_150_deg_pct" in out:
        e = out["edges_over_150_deg_pct"]
        w = out["accurate_edges_worsened_pct"]
        console.print(f"edges above 150°: raw {e['raw']:.2f} %, refined {e['refined']:.2f} %; "
                      f"edges under 1° that end above 2°: {w['value']:.2f} % of {w['num_accurate_edges']}")
    if "oracle_graphs_needing_an_edge_over_30_deg_pct" in out:
        console.print(f"graphs with a camera that only edges above 30° reach: {out['oracle_graphs_needing_an_edge_over_30_deg_pct']:.1f} %")
        b = out["oracle_box_estimates_on_edges_over_30_deg"]
        if b["num_edges"]:
            median = "-" if b["median_error_deg"] is None else f"{b['median_error_deg']:.1f}°"
            under = "-" if b["under_10_deg_pct_of_edges"] is None else f"{b['under_10_deg_pct_of_edges']:.1f} %"
            console.print(f"raw edges above 30°: {b['num_edges']}; {b['with_estimate_pct']:.1f} % have a box-centre 5-point estimate, "
                          f"median error {median}; under 10° for {under} of them")

"""The whole ``prago train`` recipe: data (generated if not given), the three stages, export, card.

The recorded config is ``weights/train_config.json``; the exported folder holds the jointly trained
modules (``refine``, ``rago``: what ``prago run`` uses), the separately trained ones
(``refine_separate``, ``rago_separate``: the bench's non-joint rows), ``manifest.json`` with their
checksums and contracts, ``train_config.json`` and ``CARD.md``.
"""

from __future__ import annotations

import copy
import json
import time
from pathlib import Path
from typing import Callable

from prago_cli.lab.train import TrainConfig, run_training

REPO_WEIGHTS = Path(__file__).resolve().parents[3] / "weights"


def load_config(path: Path | None) -> TrainConfig:
    if path is None:
        path = REPO_WEIGHTS / "train_config.json"
        if not path.is_file():
            return TrainConfig()
    data = json.loads(Path(path).read_text())
    known = set(TrainConfig.__dataclass_fields__)
    unknown = set(data) - known
    if unknown:
        from prago_cli.errors import InputError

        raise InputError(f"unknown training options {sorted(unknown)}", path=path)
    return TrainConfig(**data)


def generate_data(cfg: TrainConfig, workdir: Path, log: Callable[[str], None]) -> tuple[Path, Path]:
    """Training graphs from every scene family but the held-out one; validation graphs from it."""
    from prago_cli.lab.posernet_json import write_posernet_json
    from prago_cli.lab.synth.graphs import SynthConfig, generate_graphs
    from prago_cli.lab.synth.scenes import FAMILY_NAMES

    held = [f for f in cfg.holdout.split(",") if f]
    train_fams = tuple(f for f in FAMILY_NAMES if f not in held)
    out = []
    for split, n, fams, name in (("train", cfg.train_graphs, train_fams, "train.json"), ("test", cfg.val_graphs, tuple(held) or train_fams, "val.json")):
        path = Path(workdir) / name
        if path.is_file():
            out.append(path)
            continue
        t0 = time.time()
        scfg = SynthConfig(families=fams, regime=cfg.regime)
        header = {"generator": "prago train", "seed": cfg.seed, "splits": {split: {"num_graphs": n, "families": list(fams)}}}
        write_posernet_json(path, {split: generate_graphs(n, seed=cfg.seed, split=split, cfg=scfg, workers=2)}, header=header, overwrite=True)
        log(f"generated {n} {split} graphs ({', '.join(fams)}) in {time.time() - t0:.0f} s: {path}")
        out.append(path)
    return out[0], out[1]


def train_and_export(config_path, workdir, output, train_data, val_data, max_minutes, log=print) -> dict:
    from prago_cli.networks.weights import export_modules

    cfg = load_config(config_path)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    if train_data is None or val_data is None:
        gen_train, gen_val = generate_data(cfg, workdir, log)
        train_data = train_data or gen_train
        val_data = val_data or gen_val
    result = run_training(cfg, Path(train_data), Path(val_data), workdir, log=log, max_minutes=max_minutes)
    history = result["history"]
    done = all(len(history["stages"].get(s, [])) >= e for s, e in (("refine", cfg.refine_epochs), ("rago", cfg.rago_epochs), ("joint", cfg.joint_epochs)) if e > 0)
    summary = {"workdir": str(workdir), "minutes": round((time.time() - t0) / 60, 1), "complete": done, "history": history}
    if not done:
        log("training stopped before the end of the schedule: rerun the same command to resume")
        return summary
    import torch

    nets = result["nets"]
    separate = {}
    for stage, key in (("refine", "refine"), ("rago", "rago")):
        ck = torch.load(workdir / "checkpoints" / f"{stage}_best.pt", weights_only=False)
        from prago_cli.networks.rago import RagoNet
        from prago_cli.networks.refine import RefineNet

        net = RefineNet(cfg.refine_hidden, max_delta=cfg.refine_max_delta) if key == "refine" else RagoNet(cfg.rago_hidden)
        net.load_state_dict(ck[key])
        separate[f"{key}_separate"] = net
    from prago_cli.lab.train import calibrate_keep_threshold

    calibration = {}
    for name, net in (("refine", nets["refine"]), ("refine_separate", separate["refine_separate"])):
        net.eval()
        calibration[name] = calibrate_keep_threshold(net, result["val"])
        log(f"{name}: keep threshold {calibration[name]['keep_threshold']:g} (validation: refines "
            f"{(calibration[name]['chosen'] or {}).get('refined_pct', 0):.0f} % of the pairs)")
    output = Path(output) if output else workdir / "weights"
    training = {"config": cfg.to_dict(), "train_data": str(train_data), "val_data": str(val_data), "history": history,
                "calibration": {k: {kk: vv for kk, vv in v.items() if kk != "grid"} for k, v in calibration.items()}}
    manifest = export_modules({"refine": nets["refine"], "rago": nets["rago"], **separate}, output, training)
    (output / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=1) + "\n")
    write_card(output, manifest, cfg)
    summary["weights"] = str(output)
    summary["manifest"] = {k: v["sha256"] for k, v in manifest["modules"].items()}
    log(f"exported weights to {output}")
    return summary


def write_card(folder: Path, manifest: dict, cfg: TrainConfig) -> Path:
    """``CARD.md``: the training data, the config, the validation metrics per stage and the checksums.

    Benchmark numbers (``prago bench``, ``bench/bench_networks.py``) are added below the generated part
    by whoever measures them; a retrained set must reproduce them.
    """
    from prago_cli.lab.synth.scenes import FAMILY_NAMES

    held = [f for f in cfg.holdout.split(",") if f]
    train_fams = [f for f in FAMILY_NAMES if f not in held]
    hist = manifest.get("training", {}).get("history", {}).get("stages", {})
    lines = ["# PRAGO weights", "",
             f"Trained by `prago train` (prago {manifest['prago_version']}, torch {manifest['torch_version']}, CPU) "
             "from `train_config.json` in this folder.", "",
             "## Data", "",
             f"- training: {cfg.train_graphs} synthetic 8-camera graphs (`prago synth`, regime `{cfg.regime}`, seed {cfg.seed}, "
             f"split `train`), scene families {', '.join(train_fams)}",
             f"- validation: {cfg.val_graphs} graphs of the held-out family {', '.join(held) or '(none)'} (split `test`, seed {cfg.seed})",
             "", "## Config", "", "```json", json.dumps(cfg.to_dict(), indent=1), "```", "",
             "## Validation, last epoch of each stage", "",
             "| stage | epochs | val loss | val edge error in (deg, median) | val edge error out (deg, median) | val L_avg |",
             "|---|---|---|---|---|---|"]
    for stage, entries in hist.items():
        if not entries:
            continue
        e = entries[-1]

        def f(key):
            return f"{e[key]:.4g}" if key in e else "-"

        lines.append(f"| {stage} | {e['epoch']} | {f('val_loss')} | {f('val_edge_err_in_deg')} | {f('val_edge_err_deg')} | {f('val_l_avg')} |")
    cal = manifest.get("training", {}).get("calibration", {})
    if cal:
        lines += ["", "## Keep gate, chosen on the validation graphs", "",
                  "| module | keep threshold | pairs refined | val mean edge error in -> out (deg) | val median in -> out (deg) | edges < 1 deg sent > 2 deg |",
                  "|---|---|---|---|---|---|"]
        for name, c in cal.items():
            ch = c.get("chosen") or {}
            lines.append(f"| {name} | {c['keep_threshold']:g} | {ch.get('refined_pct', 0):.1f} % | {c['input_mean_deg']:.2f} -> {ch.get('mean_deg', c['input_mean_deg']):.2f} | "
                         f"{c['input_median_deg']:.2f} -> {ch.get('median_deg', c['input_median_deg']):.2f} | {ch.get('accurate_worsened_pct', 0):.2f} % |")
    lines += ["", "## Files", "", "| module | file | parameters | sha256 |", "|---|---|---|---|"]
    for name, m in manifest["modules"].items():
        lines.append(f"| {name} | {m['file']} | {m['parameters']} | `{m['sha256']}` |")
    lines += ["", "`refine` and `rago` (trained jointly, the last stage) are what `prago run` uses; the `_separate` "
              "modules are the best checkpoints of the separate stages (the bench's non-joint rows).", ""]
    path = Path(folder) / "CARD.md"
    path.write_text("\n".join(lines))
    return path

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

from prago_cli.networks.train import TrainConfig, run_training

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
    from prago_cli.io.posernet_json import write_posernet_json
    from prago_cli.synth.graphs import SynthConfig, generate_graphs
    from prago_cli.synth.scenes import FAMILY_NAMES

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

        net = RefineNet(cfg.refine_hidden) if key == "refine" else RagoNet(cfg.rago_hidden)
        net.load_state_dict(ck[key])
        separate[f"{key}_separate"] = net
    output = Path(output) if output else workdir / "weights"
    training = {"config": cfg.to_dict(), "train_data": str(train_data), "val_data": str(val_data), "history": history}
    manifest = export_modules({"refine": nets["refine"], "rago": nets["rago"], **separate}, output, training)
    (output / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=1) + "\n")
    summary["weights"] = str(output)
    summary["manifest"] = {k: v["sha256"] for k, v in manifest["modules"].items()}
    log(f"exported weights to {output}")
    return summary

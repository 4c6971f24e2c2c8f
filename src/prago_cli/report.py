"""Plain-data summaries of a run (what ``prago_run.json`` and ``--json`` hold); no rendering here."""

from __future__ import annotations

import platform
import sys
from pathlib import Path
from typing import Any

from prago_cli.types import RunResult


def image_status(result: RunResult) -> dict[str, dict[str, Any]]:
    """Per image name: the model it is registered in (index into the written models) or why it was left out."""
    out: dict[str, dict[str, Any]] = {}
    where = {k: m_idx for m_idx, m in enumerate(result.models) for k in m.image_ids}
    for k, im in enumerate(result.images):
        if k in where:
            out[im.name] = {"model": where[k], "camera": result.cameras[k].model, "intrinsics": result.cameras[k].source}
        else:
            out[im.name] = {"model": None, "reason": result.left_out.get(im.name, "not in any component of 2 or more images")}
    return out


def run_summary(result: RunResult, model_paths: list[Path] | None = None, argv: list[str] | None = None) -> dict[str, Any]:
    """The JSON-ready account of a run."""
    from prago_cli.pipeline import versions

    models = []
    for k, m in enumerate(result.models):
        entry = {
            "index": k,
            "num_images": len(m.image_ids),
            "images": [result.images[i].name for i in m.image_ids],
            "num_points3D": int(len(m.points_xyz)),
            "mean_track_length": float(sum(len(t) for t in m.tracks) / max(len(m.tracks), 1)),
            "mean_reprojection_error_px": float(m.points_error.mean()) if len(m.points_error) else 0.0,
            "stats": m.stats,
        }
        if model_paths is not None and k < len(model_paths):
            entry["path"] = str(model_paths[k])
        models.append(entry)
    registered = sum(len(m.image_ids) for m in result.models)
    return {
        "format": "prago-run/1",
        "command": argv if argv is not None else sys.argv,
        "versions": versions(),
        "python": platform.python_version(),
        "num_images": len(result.images),
        "num_registered": int(registered),
        "num_models": len(result.models),
        "models": models,
        "images": image_status(result),
        "left_out": dict(result.left_out),
        "stats": result.stats,
        "timings_s": {k: round(v, 4) for k, v in result.timings.items()},
        "warnings": list(result.warnings),
        "config": result.config,
    }

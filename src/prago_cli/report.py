"""Plain-data summaries of a run (what ``prago_run.json`` and ``--json`` hold); no rendering here."""

from __future__ import annotations

import platform
import sys
from pathlib import Path
from typing import Any

from prago_cli.types import RunResult


def image_status(result: RunResult) -> dict[str, dict[str, Any]]:
    """Per image name: the model it is registered in (index into the written models) or why it was left out;
    a registered image also has its ``confidence`` (P(rotation error < 5 deg), 4 decimals) where its model
    holds one, and ``reregistered: true`` where the bundle adjustment placed it again by PnP."""
    out: dict[str, dict[str, Any]] = {}
    where = {k: m_idx for m_idx, m in enumerate(result.models) for k in m.image_ids}
    for k, im in enumerate(result.images):
        if k in where:
            out[im.name] = {"model": where[k], "camera": result.cameras[k].model, "intrinsics": result.cameras[k].source}
            conf = (getattr(result.models[where[k]], "confidence", None) or {}).get(k)
            if conf is not None:
                out[im.name]["confidence"] = round(float(conf), 4)
            if any(r["image"] == im.name for r in result.models[where[k]].stats.get("reregistered", [])):
                out[im.name]["reregistered"] = True  # placed again by PnP in the adjustment (no confidence then)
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


def image_confidences(images: dict[str, dict[str, Any]]) -> dict[str, float]:
    """Image name -> confidence of the registered images that have one, from ``prago_run.json``'s ``images``
    object (an old file without confidences gives ``{}``; values that are not numbers in [0, 1] are skipped)."""
    out: dict[str, float] = {}
    if not isinstance(images, dict):
        return out
    for name, info in images.items():
        if not isinstance(info, dict) or info.get("model") is None:
            continue
        c = info.get("confidence")
        if isinstance(c, (int, float)) and not isinstance(c, bool) and 0.0 <= float(c) <= 1.0:
            out[str(name)] = float(c)
    return out


def least_trusted(confidences: dict[str, float], k: int = 3) -> list[tuple[str, float]]:
    """The ``k`` images of lowest confidence, lowest first (ties by name)."""
    return sorted(confidences.items(), key=lambda kv: (kv[1], kv[0]))[:k]


def low_confidence_warning(confidences: dict[str, float], below: float, limit: int = 6) -> str | None:
    """One warning line for the images under ``below`` (lowest first, at most ``limit`` named), or None."""
    low = least_trusted({n: c for n, c in confidences.items() if c < below}, len(confidences))
    if not low:
        return None
    shown = ", ".join(f"{n} ({c:.2f})" for n, c in low[:limit]) + (", ..." if len(low) > limit else "")
    few = "1 image has" if len(low) == 1 else f"{len(low)} images have"
    its = "its rotation" if len(low) == 1 else "their rotations"
    return f"{few} confidence under {below:g}: {shown}; {its} may be off by more than 5 deg"


def find_run_json(path: Path) -> Path | None:
    """``prago_run.json`` of the run that wrote ``path``: in ``path`` (a run's output folder) or beside it (in the
    parent of a model folder ``OUT/k``); None when neither exists."""
    path = Path(path)
    for cand in (path / "prago_run.json", path.parent / "prago_run.json"):
        if cand.is_file():
            return cand
    return None


def run_confidences(path: Path) -> dict[str, float]:
    """Image name -> confidence from the ``prago_run.json`` of :func:`find_run_json` (``{}`` when there is none,
    it cannot be read, or it predates confidences)."""
    import json

    found = find_run_json(path)
    if found is None:
        return {}
    try:
        data = json.loads(found.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return image_confidences(data.get("images") if isinstance(data, dict) else None)

"""``prago info``: what this installation is made of, as a JSON-ready dict (nothing here prints).

* ``versions``: prago and each dependency from package metadata (importing torch would cost 1.4 s), the
  optional ``matplotlib`` (``pip install prago[plot]``) included;
* ``weights``: the first folder holding ``manifest.json`` in the order ``prago run`` searches
  (:func:`prago_cli.networks.weights.weights_search_path`); each manifest
  entry's file with its SHA-256 recomputed and compared, and the training card (``CARD.md`` or
  ``README.md`` in that folder). ``status`` is ``"none found"`` when no folder has a manifest;
* ``colmap``: the ``colmap`` binary on ``PATH`` and the version from the first line of ``colmap -h``;
* ``threads``: ``os.cpu_count()``, OpenCV's thread count, and the worker threads prago uses by default.
"""

from __future__ import annotations

import json
import os
import platform
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

from prago_cli import __version__
from prago_cli.networks.weights import sha256, weights_search_path

MANIFEST = "manifest.json"
CARD_NAMES = ("CARD.md", "README.md")
COLMAP_TIMEOUT_S = 10.0
_OPTIONAL = ("matplotlib",)


def collect_info() -> dict[str, Any]:
    """Versions, weights, the ``colmap`` binary and thread counts (see the module docstring)."""
    return {
        "prago": __version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "executable": sys.executable,
        "versions": versions(),
        "weights": find_weights(),
        "confidence": confidence_weights(),
        "edge_reliability": edge_weights(),
        "colmap": colmap_binary(),
        "threads": threads(),
    }


def versions() -> dict[str, str]:
    """prago's dependencies (as :func:`prago_cli.pipeline.versions`) plus the optional extras."""
    from importlib import metadata

    from prago_cli.pipeline import versions as pipeline_versions

    out = dict(pipeline_versions())
    for dist in _OPTIONAL:
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


# ------------------------------------------------------------------------------------------------ weights


def find_weights() -> dict[str, Any]:
    """The first weights folder with a manifest, its entries checked; ``status`` ok | mismatch | invalid | none found."""
    searched = weights_search_path()
    base = {"searched": [f"{origin}: {folder}" for origin, folder in searched]}
    for origin, folder in searched:
        manifest_path = folder / MANIFEST
        if manifest_path.is_file():
            return {**base, **_check_manifest(origin, folder, manifest_path)}
    return {**base, "status": "none found", "dir": None, "entries": [], "card": None}


def numpy_weights(file_name: str, record: str, missing: str) -> dict[str, Any]:
    """A numpy network's weights that ``prago run`` would read: path, SHA-256 and whether it equals the one recorded
    in ``record`` (the json beside it); ``missing`` says what a run lacks without them."""
    from prago_cli.networks.weights import find_numpy_weights, sha256

    path = find_numpy_weights(file_name)
    if path is None:
        return {"file": None, "sha256": None, "ok": False, "problem": f"none found ({missing})"}
    digest = sha256(path)
    try:
        recorded = json.loads((path.parent / record).read_text())["sha256"][path.name]
    except (OSError, ValueError, KeyError, TypeError):
        return {"file": str(path), "sha256": digest, "ok": False, "problem": f"no readable {record} beside it"}
    ok = digest == recorded
    return {"file": str(path), "sha256": digest, "ok": ok, "problem": None if ok else f"sha256 differs from {record}"}


def confidence_weights() -> dict[str, Any]:
    """The per-camera confidence's numpy weights (:func:`numpy_weights`)."""
    return numpy_weights("confidence_v1.npz", "confidence_v1.json", "prago run writes no confidence")


def edge_weights() -> dict[str, Any]:
    """The edge-reliability network's numpy weights (:func:`numpy_weights`; used under ``networks.edges``)."""
    return numpy_weights("edge_reliability_v1.npz", "edge_reliability_v1.json", "networks.edges=auto judges no pair")


def _check_manifest(origin: str, folder: Path, manifest_path: Path) -> dict[str, Any]:
    out: dict[str, Any] = {"dir": str(folder), "origin": origin, "manifest": str(manifest_path),
                           "card": _read_card(folder), "entries": []}
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
        entries = _manifest_entries(manifest)
    except (OSError, ValueError) as err:
        return {**out, "status": "invalid", "error": f"cannot read {MANIFEST}: {err}"}
    for entry in entries:
        out["entries"].append(_check_entry(folder, entry))
    out["status"] = "ok" if out["entries"] and all(e["ok"] for e in out["entries"]) else "mismatch"
    if not out["entries"]:
        out["status"] = "invalid"
        out["error"] = f"{MANIFEST} lists no weights"
    return out


def _manifest_entries(manifest: Any) -> list[dict[str, Any]]:
    """The module entries of a ``prago-weights/1`` manifest (:mod:`prago_cli.networks.weights`); each must have a
    ``file``."""
    modules = manifest.get("modules") if isinstance(manifest, dict) else None
    if not isinstance(modules, dict):
        raise ValueError("expected a prago-weights/1 manifest with a 'modules' object")
    entries = [{"name": name, **entry} for name, entry in modules.items() if isinstance(entry, dict)]
    if not all(isinstance(e.get("file"), str) for e in entries):
        raise ValueError("every module entry needs a 'file'")
    return entries


def _check_entry(folder: Path, entry: dict[str, Any]) -> dict[str, Any]:
    path = folder / entry["file"]
    expected = entry.get("sha256")
    info: dict[str, Any] = {
        "name": entry.get("name", Path(entry["file"]).stem), "file": str(path),
        "sha256_expected": expected, "sha256": None, "size_bytes": None, "ok": False,
        **{k: entry[k] for k in ("format", "prago_min_version", "version") if k in entry},
    }
    if not path.is_file():
        info["problem"] = "file missing"
        return info
    info["sha256"] = sha256(path)
    info["size_bytes"] = path.stat().st_size
    if not expected:
        info["problem"] = "no sha256 in the manifest"
    elif info["sha256"] != str(expected).lower():
        info["problem"] = "checksum mismatch"
    else:
        info["ok"] = True
    return info


def _read_card(folder: Path) -> dict[str, str] | None:
    for name in CARD_NAMES:
        path = folder / name
        if path.is_file():
            try:
                return {"file": str(path), "text": path.read_text(encoding="utf-8", errors="replace")}
            except OSError:
                return None
    return None


# ------------------------------------------------------------------------------------------------ colmap, threads


def colmap_binary(timeout_s: float = COLMAP_TIMEOUT_S) -> dict[str, Any]:
    """``{"path", "version", "first_line"}`` of ``colmap`` on PATH (``path`` None when absent)."""
    path = shutil.which("colmap")
    if path is None:
        return {"path": None, "version": None, "first_line": None}
    try:
        proc = subprocess.run([path, "-h"], capture_output=True, text=True, timeout=timeout_s,
                              env={**os.environ, "QT_QPA_PLATFORM": "offscreen"})
        text = (proc.stdout or "") + (proc.stderr or "")
    except (OSError, subprocess.TimeoutExpired) as err:
        return {"path": path, "version": None, "first_line": None, "error": f"colmap -h failed: {err}"}
    first = next((line.strip() for line in text.splitlines() if line.strip()), "")
    return {"path": path, "version": parse_colmap_version(first), "first_line": first}


def parse_colmap_version(first_line: str) -> str | None:
    """``"COLMAP 3.8 -- Structure-from-Motion ..."`` -> ``"3.8"``; None when there is no version."""
    m = re.search(r"COLMAP\s+v?([0-9]+(?:\.[0-9]+)*(?:[-.][0-9A-Za-z]+)?)", first_line)
    return m.group(1) if m else None


def threads() -> dict[str, Any]:
    from prago_cli.config import RunConfig

    out: dict[str, Any] = {"cpu_count": os.cpu_count(), "prago_default": RunConfig().num_threads}
    try:
        import cv2

        out["opencv"] = int(cv2.getNumThreads())
    except ImportError:  # pragma: no cover - a dependency
        out["opencv"] = None
    if hasattr(os, "sched_getaffinity"):
        out["available_to_process"] = len(os.sched_getaffinity(0))
    return out

"""The shipped TorchScript weights: export with a manifest and a card, and checked offline loading.

``weights/manifest.json``::

    {"format": "prago-weights/1", "prago_version": ..., "torch_version": ...,
     "modules": {"refine": {"file": "prago_refine_v1.pt", "sha256": ..., "inputs": [...], "outputs": [...]},
                 "rago": {...}},
     "training": {config, data, metrics}}

Where the weights are looked for, first that exists: ``$PRAGO_WEIGHTS_DIR``, the folder given
explicitly, the package data of an installed wheel (``prago_cli/_weights``), the repository's
``weights/`` (an editable install). Nothing is ever downloaded.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from prago_cli import __version__
from prago_cli.errors import WeightsError

FORMAT = "prago-weights/1"
MODULE_FILES = {"refine": "prago_refine_v1.pt", "rago": "prago_rago_v1.pt",
                "refine_separate": "prago_refine_separate_v1.pt", "rago_separate": "prago_rago_separate_v1.pt"}
CONTRACTS = {
    "refine": {
        "inputs": ["node_x (N, 3) float32", "pair_index (P, 2) int64", "pair_pose (P, 7) float32 [q_wxyz, t]",
                   "pair_feat (P, 5) float32", "det_pair (M,) int64", "det_fwd (M, 22) float32", "det_bwd (M, 22) float32"],
        "outputs": ["pose (P, 7) float32 [q_wxyz, t] refined cam2_from_cam1", "logits (P, 3) float32 [twist, t_sign, keep]: keep > 0 returns the input pose"],
    },
    "rago": {
        "inputs": ["edge_index (E, 2) int64 directed, both directions", "edge_rot (E, 3, 3) float32 R_ij of cam_j_from_cam_i",
                   "edge_feat (E, 5) float32", "init_rot (N, 3, 3) float32 cam_from_world", "iterations int"],
        "outputs": ["nodes (K, N, 3, 3) float32 cam_from_world per iteration", "edges (K', E, 3, 3) float32 rectified R_ij"],
    },
}


WEIGHTS_ENV = "PRAGO_WEIGHTS_DIR"


def sha256(path: Path) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def weights_search_path() -> list[tuple[str, Path]]:
    """Where weights are looked for, in order, as ``(origin, folder)``: ``$PRAGO_WEIGHTS_DIR``, the package data
    of an installed wheel, the repository's ``weights/`` (an editable install). ``prago info`` shows this list."""
    out: list[tuple[str, Path]] = []
    env = os.environ.get(WEIGHTS_ENV)
    if env:
        out.append((f"${WEIGHTS_ENV}", Path(env)))
    here = Path(__file__).resolve()
    out.append(("package data prago_cli/_weights", here.parents[1] / "_weights"))
    out.append(("repository weights/", here.parents[3] / "weights"))
    return out


CONFIDENCE_FILE = "confidence_v1.npz"
EDGES_FILE = "edge_reliability_v1.npz"


def find_numpy_weights(file_name: str, weights_dir: str | Path | None = None) -> Path | None:
    """A numpy network's weights file: in ``weights_dir`` if given, else the first folder of
    :func:`weights_search_path` that holds it; None when there is none."""
    folders = [Path(weights_dir)] if weights_dir else [f for _, f in weights_search_path()]
    for folder in folders:
        if (folder / file_name).is_file():
            return folder / file_name
    return None


def find_confidence_weights(weights_dir: str | Path | None = None) -> Path | None:
    """The confidence network's numpy weights (:func:`find_numpy_weights`)."""
    return find_numpy_weights(CONFIDENCE_FILE, weights_dir)


def default_weights_dir() -> Path | None:
    """The first folder of :func:`weights_search_path` that holds a manifest, or None."""
    for _origin, folder in weights_search_path():
        if (folder / "manifest.json").is_file():
            return folder
    return None


def read_manifest(folder: Path) -> dict[str, Any]:
    path = Path(folder) / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise WeightsError("no manifest.json: the network weights are missing", path=folder) from None
    except (OSError, ValueError) as err:
        raise WeightsError(f"unreadable manifest ({err})", path=path) from None
    if manifest.get("format") != FORMAT:
        raise WeightsError(f"unknown weights format {manifest.get('format')!r} (expected {FORMAT})", path=path)
    return manifest


def verify_weights(folder: Path, names: tuple[str, ...] = ("refine", "rago")) -> tuple[dict[str, Any], dict[str, Path]]:
    """The manifest of ``folder`` and the file of each module in ``names``, every file present and matching its
    checksum (no torch: a run that may not need the networks still rejects bad weights before any work).
    Raises :class:`WeightsError` naming the file."""
    manifest = read_manifest(folder)
    paths: dict[str, Path] = {}
    for name in names:
        entry = manifest.get("modules", {}).get(name)
        if entry is None:
            raise WeightsError(f"manifest lists no {name!r} module", path=folder / "manifest.json")
        path = folder / entry["file"]
        if not path.is_file():
            raise WeightsError(f"weights file missing ({entry['file']})", path=path)
        if sha256(path) != entry["sha256"]:
            raise WeightsError("checksum mismatch: the weights file is corrupt or was replaced", path=path)
        paths[name] = path
    return manifest, paths


def load_modules(folder: Path | None = None, names: tuple[str, ...] = ("refine", "rago")) -> dict[str, Any]:
    """Load and checksum-verify the scripted modules; raises :class:`WeightsError` if missing or corrupt."""
    import torch

    folder = Path(folder) if folder is not None else default_weights_dir()
    if folder is None:
        raise WeightsError("no network weights found (set PRAGO_WEIGHTS_DIR or reinstall prago)")
    manifest, paths = verify_weights(folder, names)
    out: dict[str, Any] = {}
    for name in names:
        path = paths[name]
        try:
            module = torch.jit.load(str(path), map_location="cpu")
        except Exception as err:  # noqa: BLE001 - a file that passes the checksum but does not load
            raise WeightsError(f"cannot load the TorchScript module ({type(err).__name__})", path=path) from None
        module.eval()
        out[name] = module
    out["manifest"] = manifest
    return out


def trained_rago_iterations(modules: dict[str, Any], default: int = 8) -> int:
    """Iterations the averaging network was trained to run at inference (the manifest's training config)."""
    return int(modules.get("manifest", {}).get("training", {}).get("config", {}).get("rago_iterations", default))


def export_modules(nets: dict[str, Any], folder: Path, training: dict[str, Any]) -> dict[str, Any]:
    """Script ``nets`` (refine, rago) into ``folder`` with ``manifest.json``; returns the manifest."""
    import torch

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    modules = {}
    for name, net in nets.items():
        net.eval()
        scripted = torch.jit.script(net)
        path = folder / MODULE_FILES[name]
        scripted.save(str(path))
        modules[name] = {"file": MODULE_FILES[name], "sha256": sha256(path), **CONTRACTS[name.replace("_separate", "")],
                         "parameters": int(sum(p.numel() for p in net.parameters()))}
    manifest = {"format": FORMAT, "prago_version": __version__, "torch_version": torch.__version__, "modules": modules, "training": training}
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest

"""COLMAP's global SfM as a new user runs it from Python, one whole process, for ``bench_vs_glomap.py`` to time from
outside: ``pycolmap.extract_features`` + ``match_exhaustive`` (or ``match_image_pairs`` on a pairs file) +
``global_mapping`` without its bundle adjustment, on the CPU, every thread (pycolmap's defaults, -1), the given
intrinsics for every image, seed 0. Nothing is sampled inside it.

    _glomap_process.py IMAGES WORKDIR MODEL PARAMS [--pairs FILE] [--cameras FILE] [--ba]

``--cameras FILE``: per-image intrinsics, prago's ``--cameras-file`` JSON (``{"<image>": {"model": ..., "params": [...]}}``,
every image the same model as MODEL).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import colmap_features  # noqa: E402


def main(argv: list[str]) -> int:
    import pycolmap

    images, work, model, params = Path(argv[0]), Path(argv[1]), argv[2], argv[3]
    rest = argv[4:]
    pairs = Path(rest[rest.index("--pairs") + 1]) if "--pairs" in rest else None
    per_image = None
    if "--cameras" in rest:
        import json

        per_image = {name: c["params"] for name, c in json.loads(Path(rest[rest.index("--cameras") + 1]).read_text()).items()}
    work.mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    colmap_features(db, images, model, params, per_image=per_image)
    if pairs is None:
        pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    else:
        opts = pycolmap.ImportedPairingOptions()
        opts.match_list_path = str(pairs)
        pycolmap.match_image_pairs(db, pairing_options=opts, device=pycolmap.Device.cpu)
    opts = pycolmap.GlobalPipelineOptions()
    opts.random_seed = 0
    if "--ba" not in rest:
        opts.mapper.skip_bundle_adjustment = True
        opts.mapper.skip_retriangulation = True
    out = work / "sparse"
    out.mkdir(exist_ok=True)
    recs = pycolmap.global_mapping(db, images, out, opts)
    print(len(recs))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

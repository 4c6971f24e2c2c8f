"""One measured GLOMAP run in a fresh process; prints one JSON line. Used by ``bench_pipeline.py``
(``prago run`` itself is measured through its real command line, ``_common.cli_run``).

    _worker.py glomap IMAGES WORKDIR MODEL PARAMS [--no-ba]
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RssSampler, colmap_features  # noqa: E402


def glomap_main(argv: list[str]) -> dict:
    import pycolmap

    images, work, model, params = Path(argv[0]), Path(argv[1]), argv[2], argv[3]
    no_ba = "--no-ba" in argv[4:]
    work.mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    t0 = time.perf_counter()
    with RssSampler() as rss:
        rss.set_label("features")
        colmap_features(db, images, model, params, num_threads=1)
        rss.set_label("matching")
        pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
        rss.set_label("global_mapping")
        opts = pycolmap.GlobalPipelineOptions()
        opts.num_threads = 1
        opts.random_seed = 0
        if no_ba:
            opts.mapper.skip_bundle_adjustment = True
            opts.mapper.skip_retriangulation = True
        out = work / "sparse"
        out.mkdir(exist_ok=True)
        recs = pycolmap.global_mapping(db, images, out, opts)
    return {"time_s": time.perf_counter() - t0, "peak_rss_mb": rss.peaks, "num_models": len(recs)}


if __name__ == "__main__":
    kind, rest = sys.argv[1], sys.argv[2:]
    if kind != "glomap":
        raise SystemExit(f"_worker.py: unknown kind {kind!r} (glomap)")
    result = glomap_main(rest)
    print(json.dumps(result, default=float))

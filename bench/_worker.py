"""One measured run in a fresh process; prints one JSON line. Used by the benchmark scripts.

    _worker.py prago IMAGES BOXES OUT [--bundle-adjust] [--camera-model M --camera-params P | --cameras-file F]
                     [--no-refine] [--rotation-averaging auto|prago|irls|glomap] [--weights DIR]
    _worker.py glomap IMAGES WORKDIR MODEL PARAMS [--no-ba]
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RssSampler  # noqa: E402

T_START = time.perf_counter()


def prago_main(argv: list[str]) -> dict:
    opts = argv[3:]
    from prago_cli.cli import single_thread_blas

    single_thread_blas()  # as `prago` does, before numpy loads
    from prago_cli.networks.worker import start_loading

    # as `prago run` does: the networks start loading before the pipeline's imports
    loader = start_loading("off" if "--no-refine" in opts else "auto",
                           opts[opts.index("--rotation-averaging") + 1] if "--rotation-averaging" in opts else "auto",
                           opts[opts.index("--weights") + 1] if "--weights" in opts else None)
    import dataclasses

    import pycolmap

    from prago_cli.config import RunConfig
    from prago_cli.io.cameras import parse_camera_params
    from prago_cli.io.colmap_model import model_to_reconstruction, write_models
    from prago_cli.pipeline import run
    from prago_cli.report import run_summary

    pycolmap.logging.minloglevel = 2
    images, boxes, out = Path(argv[0]), Path(argv[1]), Path(argv[2])
    cfg = RunConfig()
    cam = {}
    if "--camera-model" in opts:
        cam["camera_model"] = opts[opts.index("--camera-model") + 1]
    if "--camera-params" in opts:
        cam["camera_params"] = parse_camera_params(opts[opts.index("--camera-params") + 1])
    if "--cameras-file" in opts:
        cam["cameras_file"] = Path(opts[opts.index("--cameras-file") + 1])
    cfg = cfg.replace(cameras=cam, bundle_adjust={"enabled": "--bundle-adjust" in opts})
    if "--no-refine" in opts:
        cfg = cfg.replace(networks={"refine": "off"})
    if "--rotation-averaging" in opts:
        cfg = cfg.replace(rotation={"method": opts[opts.index("--rotation-averaging") + 1]})
    if "--weights" in opts:
        cfg = cfg.replace(networks={"weights_dir": opts[opts.index("--weights") + 1]})
    t_imports = time.perf_counter() - T_START
    with RssSampler() as rss:
        def progress(stage: str, done: int, total: int) -> None:
            if done == 0 and total == 0:
                rss.set_label(stage)

        result = run(images, boxes, cfg, progress=progress, preload=loader)
        rss.set_label("write")
        recs = [model_to_reconstruction(m, result.images, result.cameras, result.features) for m in result.models]
        write_models(out, recs, run_summary(result, [out / str(k) for k in range(len(recs))]), overwrite=True)
    return {"timings": result.timings, "imports_s": t_imports, "peak_rss_mb": rss.peaks, "networks": result.stats.get("networks"),
            "num_registered": sum(len(m.image_ids) for m in result.models)}


def glomap_main(argv: list[str]) -> dict:
    import pycolmap

    images, work, model, params = Path(argv[0]), Path(argv[1]), argv[2], argv[3]
    no_ba = "--no-ba" in argv[4:]
    pycolmap.logging.minloglevel = 2
    work.mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    if db.exists():
        db.unlink()
    t0 = time.perf_counter()
    with RssSampler() as rss:
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = model
        reader.camera_params = params
        rss.set_label("features")
        ext = pycolmap.FeatureExtractionOptions()
        ext.num_threads = 1
        pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  extraction_options=ext, device=pycolmap.Device.cpu)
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
    result = prago_main(rest) if kind == "prago" else glomap_main(rest)
    print(json.dumps(result, default=float))

"""Speed and peak memory of ``prago run`` on 8 and 30 images of 640 x 480, each run in a fresh process.

    python bench/bench_speed.py [--repeat 3] [--bundle-adjust]

8 images: the shipped example (examples/tum_fr3_office). 30 images: the 16 frames of
../shared/data/tum_fr3_office plus 14 zoomed crops of them (85-92 % of the frame, resized back to
640 x 480, their intrinsics and boxes transformed accordingly), written to the work folder. The
targets (issue #2): under 10 s for 8 images (3 s is the goal), under 60 s for 30, peak memory under 2 GB.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, SHARED_DATA, cli_run, gt_intrinsics, outside_pipeline_s, peak_total  # noqa: E402


def make_thirty(dst: Path) -> tuple[Path, Path, Path]:
    """16 TUM frames + 14 zoomed crops, with a cameras file and a boxes file."""
    import cv2
    import numpy as np

    src = SHARED_DATA / "tum_fr3_office"
    if not src.is_dir():
        print(f"bench: {src} is absent; the 30-image run needs it. Nothing was measured for 30 images.", file=sys.stderr)
        return None  # type: ignore[return-value]
    images = dst / "images"
    images.mkdir(parents=True, exist_ok=True)
    model, (fx, fy, cx, cy) = gt_intrinsics(src)
    boxes = json.loads((src / "boxes.json").read_text())["images"]
    names = sorted(p.name for p in (src / "images").iterdir())
    cams: dict = {}
    out_boxes: dict = {}
    rng = np.random.default_rng(0)
    for n in names:
        img = cv2.imread(str(src / "images" / n))
        cv2.imwrite(str(images / n), img)
        cams[n] = {"model": "PINHOLE", "params": [fx, fy, cx, cy]}
        out_boxes[n] = boxes[n]
    for k in range(14):
        n = names[k % len(names)]
        img = cv2.imread(str(src / "images" / n))
        h, w = img.shape[:2]
        frac = rng.uniform(0.85, 0.92)
        cw, ch = int(round(w * frac)), int(round(h * frac))
        x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
        crop = cv2.resize(img[y0 : y0 + ch, x0 : x0 + cw], (w, h), interpolation=cv2.INTER_LINEAR)
        name = f"crop_{k:02d}_{n}"
        cv2.imwrite(str(images / name), crop)
        sx, sy = w / cw, h / ch
        cams[name] = {"model": "PINHOLE", "params": [fx * sx, fy * sy, (cx - x0) * sx, (cy - y0) * sy]}
        bl = []
        for b in boxes[n]:
            x1, y1, x2, y2 = (b[0] - x0) * sx, (b[1] - y0) * sy, (b[2] - x0) * sx, (b[3] - y0) * sy
            x1, x2 = max(0.0, x1), min(float(w), x2)
            y1, y2 = max(0.0, y1), min(float(h), y2)
            if x2 - x1 >= 4 and y2 - y1 >= 4:
                bl.append([x1, y1, x2, y2] + list(b[4:5]))
        out_boxes[name] = bl
    (dst / "cameras.json").write_text(json.dumps(cams))
    (dst / "boxes.json").write_text(json.dumps({"format": "prago-boxes/1", "images": out_boxes}))
    return images, dst / "boxes.json", dst / "cameras.json"


def measure(label: str, args: list[str], out: Path, repeat: int, stages: list[str]) -> dict:
    runs = [cli_run(args, out, check=False) for _ in range(repeat)]
    ok = [r for r in runs if "timings" in r]
    if not ok:
        print(f"| {label} | failed: {runs[0].get('error')} |")
        return {}
    wall = [r["wall_s"] for r in ok]
    peak = max(peak_total(r) for r in ok)
    cells = " | ".join(f"{statistics.median([r['timings'].get(s, 0.0) for r in ok]):.2f}" for s in stages)
    print(f"| {label} | {ok[0]['num_registered']} | {statistics.median(wall):.2f} (min {min(wall):.2f}) | "
          f"{statistics.median([outside_pipeline_s(r) for r in ok]):.2f} | {cells} | {peak:.0f} |")
    return {"wall_s": wall, "stages": stages, "runs": ok, "peak_rss_mb": peak}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--bundle-adjust", action="store_true")
    ap.add_argument("--workdir", type=Path, default=ROOT / ".bench_cache" / "speed")
    args = ap.parse_args()
    extra = ["--bundle-adjust"] if args.bundle_adjust else []
    ex = ROOT / "examples" / "tum_fr3_office"
    print("process wall time and per-stage time in seconds (median of the repeats), peak RSS in MB\n")
    args.workdir.mkdir(parents=True, exist_ok=True)
    stages = ["inputs", "features", "matching", "two_view", "view_graph", "refinement", "rotation_averaging", "translation_averaging", "triangulation"]
    if args.bundle_adjust:
        stages.append("bundle_adjustment")
    print("| run | registered | wall | outside the pipeline | " + " | ".join(stages) + " | peak RSS |")
    print("|" + "---|" * (len(stages) + 5))
    measure("8 images 640x480", [str(ex / "images"), str(ex / "boxes.json"), "--camera-model", "PINHOLE",
                                 "--camera-params", "535.4,539.2,320.1,247.6", *extra], args.workdir / "out8", args.repeat, stages)
    made = make_thirty(args.workdir / "thirty")
    if made:
        images, boxes, cams = made
        measure("30 images 640x480", [str(images), str(boxes), "--cameras-file", str(cams), *extra], args.workdir / "out30", args.repeat, stages)


if __name__ == "__main__":
    main()

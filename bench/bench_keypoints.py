"""Keypoint precision: prago's OpenCV SIFT against COLMAP's SIFT (pycolmap), judged by the ground truth (issue #20).

    python bench/bench_keypoints.py [--sets strecha_fountain tum_fr3_office] [--limit N] [--max-px 4]

For every 8-image subset of ``subsets.json``: ``prago run --database`` (its keypoints and the verified inliers of
every pair, as ``colmap`` and bundle adjustment get them) and pycolmap's ``extract_features`` + ``match_exhaustive``
(COLMAP's SIFT and its two-view verification) on the same images. Each verified match is scored by its Sampson
distance (pixels) to the ground-truth epipolar geometry of its pair (the poses and intrinsics of ``gt/``): the
error of the two keypoints across the epipolar lines, which is what bundle adjustment can not remove. Reported per
set and extractor: the inliers per pair, the median Sampson distance of the inliers under ``--max-px`` (the wrong
matches left out) and the share of inliers above it. The ground truth of fountain comes from a laser scan; TUM's
from motion capture, so its floor is higher.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from _common import ROOT, SHARED_DATA, colmap_features, gt_intrinsics, link_subset  # noqa: E402


def gt_poses(gt: Path) -> dict:
    import pycolmap

    rec = pycolmap.Reconstruction(str(gt))
    out = {}
    for img in rec.images.values():
        p = img.cam_from_world()
        out[img.name] = (np.asarray(p.rotation.matrix()), np.asarray(p.translation), np.asarray(rec.cameras[img.camera_id].calibration_matrix()))
    return out


def sampson(x1: np.ndarray, x2: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Sampson distances (pixels) of correspondences x1 <-> x2 (N, 2) under F (x2^T F x1 = 0)."""
    h1 = np.c_[x1, np.ones(len(x1))]
    h2 = np.c_[x2, np.ones(len(x2))]
    Fx1 = h1 @ F.T
    Ftx2 = h2 @ F
    num = np.einsum("ij,ij->i", h2, Fx1)
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-300))


def fundamental(p1, p2) -> np.ndarray:
    (R1, t1, K1), (R2, t2, K2) = p1, p2
    R = R2 @ R1.T
    t = t2 - R @ t1
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(K2).T @ (tx @ R) @ np.linalg.inv(K1)


def database_distances(db_path: Path, poses: dict) -> tuple[list[float], int]:
    """Sampson distances of every verified inlier match of the database, and the number of verified pairs."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    images = {im.image_id: im.name for im in db.read_all_images()}
    kps = {i: np.asarray(db.read_keypoints(i))[:, :2] for i in images}
    out, pairs = [], 0
    ids = sorted(images)
    for a, i in enumerate(ids):
        for j in ids[a + 1:]:
            if not db.exists_two_view_geometry(i, j):
                continue
            tvg = db.read_two_view_geometry(i, j)
            m = np.asarray(tvg.inlier_matches)
            if len(m) < 15:
                continue
            pairs += 1
            F = fundamental(poses[images[i]], poses[images[j]])
            out += sampson(kps[i][m[:, 0]], kps[j][m[:, 1]], F).tolist()
    db.close()
    return out, pairs


def colmap_database(images: Path, db: Path, model: str, params: str) -> None:
    import pycolmap

    colmap_features(db, images, model, params)
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", nargs="+", default=["strecha_fountain", "tum_fr3_office"])
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--max-px", type=float, default=4.0)
    ap.add_argument("--prago-args", default="", help="more options for prago run, e.g. \"--set features.contrast_threshold=0.02\"")
    ap.add_argument("--workdir", type=Path, default=ROOT / ".bench_cache" / "keypoints")
    args = ap.parse_args()
    if not SHARED_DATA.is_dir():
        raise SystemExit(f"bench: {SHARED_DATA} is absent (../shared/data is not part of this repository); nothing measured")
    print(f"| set | extractor | verified pairs | inliers per pair | median Sampson distance (px, inliers under {args.max_px:g} px) | inliers over {args.max_px:g} px |")
    print("|---|---|---|---|---|---|")
    for name in args.sets:
        ds = SHARED_DATA / name
        model, params = gt_intrinsics(ds)
        params_s = ",".join(f"{p:g}" for p in params)
        poses = gt_poses(ds / "gt")
        dist = {"prago (OpenCV SIFT)": [], "COLMAP (pycolmap SIFT)": []}
        npairs = {k: 0 for k in dist}
        for gid, names in sorted(json.loads((ds / "subsets.json").read_text())["subsets"].items())[: args.limit]:
            work = args.workdir / name / gid
            images = link_subset(ds / "images", names, work / "images")
            db1 = work / "prago.db"
            for p in (db1, work / "out"):
                if p.is_file():
                    p.unlink()
            subprocess.run([sys.executable, "-m", "prago_cli", "run", str(images), str(ds / "boxes.json"), "-o", str(work / "out"),
                            "--camera-model", model, "--camera-params", params_s, "--database", str(db1), "--overwrite", "-q",
                            *args.prago_args.split()], check=True)
            db2 = work / "colmap.db"
            colmap_database(images, db2, model, params_s)
            for label, db in (("prago (OpenCV SIFT)", db1), ("COLMAP (pycolmap SIFT)", db2)):
                d, n = database_distances(db, poses)
                dist[label] += d
                npairs[label] += n
            print(f"{name} {gid} done", file=sys.stderr, flush=True)
        for label, d in dist.items():
            d = np.array(d)
            ok = d[d < args.max_px]
            print(f"| {name} | {label} | {npairs[label]} | {len(d) / max(1, npairs[label]):.0f} | {np.median(ok):.3f} | "
                  f"{100 * (1 - len(ok) / max(1, len(d))):.1f} % |")


if __name__ == "__main__":
    main()

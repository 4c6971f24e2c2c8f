"""What the edge network and its new poses for weak pairs cost a ``prago run`` process, against the classical path.

    python bench/bench_edges_cost.py --graphs real_graphs_run.json --boxes boxes [--cases fox:0 fox:3 dino:0 templeRing:0]
                                     [--repeat 3]

Each case is graph K of a real_train scene in ``prago graphs``' file (``--graphs``; boxes from ``--boxes``, one
``<scene>.json`` each), run as whole ``prago run`` processes with the ground truth's intrinsics
(``--cameras-file``), alternating, ``--repeat`` times:

- ``classical``: ``--no-refine --rotation-averaging irls``;
- ``candidates``: the same with ``networks.edges=on`` and ``networks.edge_alternatives=true`` (the default kinds),
  with the shipped edge weights.

The table gives the median process wall of each, their difference (issue #17 allows 0.3 s on 8 images), and how
many pairs were under the threshold and how many poses the network replaced. The confidence is off in both.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, link_subset, require_lab_files, require_shared_data  # noqa: E402

VARIANTS = {
    "classical": ["--no-refine", "--rotation-averaging", "irls"],
    "candidates": ["--no-refine", "--rotation-averaging", "irls", "--set", "networks.edges=on", "--set", "networks.edge_alternatives=true"],
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--graphs", type=Path, required=True)
    ap.add_argument("--boxes", type=Path, required=True)
    ap.add_argument("--real-train", type=Path, default=ROOT.parent / "shared" / "data" / "real_train")
    ap.add_argument("--cases", nargs="+", default=["fox:0", "fox:3", "dino:0", "templeRing:0"], help="SCENE:K, graph K of the scene")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    require_shared_data(args.real_train)
    require_lab_files(args.graphs, args.boxes)
    from prago_cli.lab.posernet_json import iter_posernet_json

    graphs: dict[str, list] = {}
    for _, _, g in iter_posernet_json(args.graphs):
        graphs.setdefault(g.meta["scene"], []).append(g.meta["images"])
    print("| case | classical (s) | candidates (s) | difference (s) | pairs under the threshold | poses replaced |")
    print("|---|---:|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory(prefix="prago-bench-edges-cost-") as tmp:
        for case in args.cases:
            scene, _, k = case.partition(":")
            names = graphs[scene][int(k or 0)]
            images = link_subset(args.real_train / scene / "images", names, Path(tmp) / case.replace(":", "_") / "images")
            wall: dict[str, list[float]] = {v: [] for v in VARIANTS}
            for _ in range(args.repeat):
                for v, extra in VARIANTS.items():
                    out = Path(tmp) / case.replace(":", "_") / v
                    t0 = time.perf_counter()
                    subprocess.run([sys.executable, "-m", "prago_cli", "run", str(images), str(args.boxes / f"{scene}.json"), "-o", str(out), "-q",
                                    "--overwrite", "--cameras-file", str(args.real_train / scene / "gt"), "--set", "networks.confidence=off", *extra],
                                   check=True)
                    wall[v].append(time.perf_counter() - t0)
            alt = json.loads((out / "prago_run.json").read_text())["stats"]["edge_reliability"]["alternatives"]
            a, b = statistics.median(wall["classical"]), statistics.median(wall["candidates"])
            print(f"| {case} | {a:.2f} | {b:.2f} | {b - a:+.2f} | {alt['num_pairs']} | {len(alt['changed'])} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``prago bench GRAPHS.json``: the paper's Tables 1 and 3 on PoserNet-format graphs.

For every graph of the chosen split, the raw ``feature_5pt`` pairs and the pairs refined by the
refinement network trained alone go through each rotation averager (EIG-SE3 on rotations, robust IRLS,
GLOMAP's averager, the RAGO-style network trained alone), then BATA on the same pairs' translation
directions with those rotations; ``prago`` is the jointly trained pair of networks. The averaging network
starts from IRLS and, as in ``prago run``, its rotations are kept only when they explain 1 % more than
IRLS's (here: support-weighted edges within 5 degrees; ``prago run`` counts explained image matches),
except where only weak edges (fewer 5-point inliers than a ``prago run`` edge needs) join parts of the
graph: there the network places the parts and IRLS keeps the rotations within each part;
``prago_unguarded`` always takes the network's rotations. Errors per graph
are ``prago eval``'s: rotation error after the robust global rotation alignment, camera-centre error
after a positive-scale Sim(3) alignment in ground-truth metres, cameras outside the largest connected
component count as unregistered (180 degrees, the ground-truth extent). The summary per pipeline has
the keys of ``prago eval --summary``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from prago_cli.evaluation import evaluate, summarize
from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import angle_between, quat_to_matrix
from prago_cli.lab.data import irls_start
from prago_cli.networks.inputs import graph_from_poser, pose_vector
from prago_cli.networks.weights import trained_rago_iterations
from prago_cli.stages.view_graph import connected_components as _components

PIPELINES = ("raw+eig", "raw+irls", "raw+glomap", "raw+rago", "refined+eig", "refined+irls", "refined+glomap", "refined+rago", "prago", "prago_unguarded")
# ground-truth bounds of what an edge refinement could give (``oracles=True``), each through IRLS + BATA:
# the raw edges above 150 / 30 degrees replaced by their true pose (a perfect refiner of those edges), or
# left in but weighted 1e-6 (a perfect edge classifier: the edge still holds a camera no other edge reaches),
# or replaced by the pair's 5-point estimate on its matched box centres (``bb_centre_5pt``) where it has one:
# what the boxes' own two-view geometry gives an edge refinement that knew which edges are wrong
ORACLE_PIPELINES = ("oracle_fix150+irls", "oracle_fix30+irls", "oracle_drop30+irls", "oracle_box30+irls")
BOX_SOURCE = "bb_centre_5pt"
ERROR_BINS_DEG = np.arange(0.0, 181.0, 10.0)


def _run_net(module, arrays) -> np.ndarray:
    from prago_cli.networks.apply import run_module

    pose, _ = run_module(module, *arrays)
    return pose.astype(np.float64)


def _average(method: str, n: int, idx: np.ndarray, rel: np.ndarray, w: np.ndarray, feat: np.ndarray, rago=None, iterations: int = 8,
             parts: list[list[int]] | None = None):
    from prago_cli.lab.eig_se3 import eig_rotations
    from prago_cli.networks.apply import rago_rotations
    from prago_cli.stages.rotation_averaging import glomap_rotation_averaging

    if method == "eig":
        return eig_rotations(n, idx, rel, w)
    init = _irls(n, idx, rel, w)
    if method == "irls":
        return init
    if method == "glomap":
        R = glomap_rotation_averaging(n, idx, rel, w)
        return init if R is None else R
    if method in ("rago", "rago_unguarded"):
        R = rago_rotations(rago, n, idx, rel, feat, init, iterations)
        if method == "rago_unguarded":
            return R
        from prago_cli.networks.apply import NetworksConfig
        from prago_cli.stages.rotation_averaging import arrange_parts, consensus_score

        if parts is not None and len(parts) > 1 and NetworksConfig().arrange_parts:
            # as in prago run: parts that only weak pairs join are placed by the network, IRLS inside them
            return arrange_parts(init, R, parts)
        # as in prago run: the network's rotations replace IRLS's only when they explain clearly more
        # (here, with no image matches: the support-weighted edges explained within 5 degrees)
        margin = NetworksConfig().margin
        return R if consensus_score(R, idx, rel, w) > margin * consensus_score(init, idx, rel, w) else init
    raise ValueError(method)


def _irls(n, idx, rel, w):
    from prago_cli.geometry.rotations import canonical_quat, matrix_to_quat

    pose = np.c_[canonical_quat(matrix_to_quat(rel)), np.zeros((len(rel), 3))]
    return irls_start(n, idx, pose, w)


def _parts_by_inliers(graph, edge_ids: np.ndarray, idx: np.ndarray, n: int) -> list[list[int]]:
    """Parts of the component that edges with enough 5-point inliers to be a view-graph edge in ``prago run``
    (``TwoViewConfig.min_inliers``) hold together; in ``prago run`` the weaker pairs are the attach tier.
    An edge whose file gives no inlier count counts as solid (nothing says it is weak)."""
    from prago_cli.stages.two_view import TwoViewConfig

    need = TwoViewConfig().min_inliers
    solid = [tuple(map(int, e)) for e, k in zip(idx, edge_ids)
             if graph.edges[int(k)].support.get("num_inliers", need) >= need]
    return _components(n, solid)


def bench_graph(graph, nets: dict, iterations: int = 8, oracles: bool = False) -> dict:
    """Per-pipeline errors (``evaluate`` dicts) and per-edge rotation errors for one PoserGraph
    (with ``oracles``, also the :data:`ORACLE_PIPELINES`)."""
    from prago_cli.stages.translation_averaging import average_translations, edge_directions

    g, gt_pose, used = graph_from_poser(graph, "feature_5pt")
    n = len(graph.cameras)
    names = [str(k) for k in range(n)]
    gt = {str(k): p for k, p in enumerate(graph.cam_from_world())}
    out: dict = {"pipelines": {}, "edges": {}}
    if len(g.pair_index) == 0:
        for p in PIPELINES + (ORACLE_PIPELINES if oracles else ()):
            out["pipelines"][p] = evaluate(gt, {}, names)
        return out
    arrays = g.refine_arrays()
    inputs = {"raw": g.pair_pose.astype(np.float64)}
    if "refine_separate" in nets:
        inputs["refined"] = _run_net(nets["refine_separate"], arrays)
    joint = _run_net(nets["refine"], arrays) if "refine" in nets else None
    R_gt = quat_to_matrix(gt_pose[:, :4].astype(np.float64))
    for key, pose in list(inputs.items()) + ([("prago", joint)] if joint is not None else []):
        out["edges"][key] = np.degrees(angle_between(quat_to_matrix(pose[:, :4]), R_gt)).tolist()
    comps = _components(n, [tuple(map(int, p)) for p in g.pair_index])
    comp = max(comps, key=len)
    local = {c: k for k, c in enumerate(comp)}
    sel = [k for k, (i, j) in enumerate(g.pair_index) if int(i) in local and int(j) in local]
    idx = np.array([[local[int(g.pair_index[k, 0])], local[int(g.pair_index[k, 1])]] for k in sel]).reshape(-1, 2)
    w = np.expm1(g.pair_feat[sel, 0].astype(np.float64) * 5.0) + 1.0
    feat = g.pair_feat[sel]
    parts = _parts_by_inliers(graph, used[sel], idx, len(comp))

    def positions(R: np.ndarray, pose: np.ndarray, w_run: np.ndarray) -> np.ndarray:
        v = edge_directions(R, idx, pose[sel, 4:7])
        return average_translations(len(comp), idx, v, w_run)

    runs: list[tuple[str, str, np.ndarray, object, np.ndarray]] = []
    for key in inputs:
        for method in ("eig", "irls", "glomap", "rago"):
            if method == "rago" and "rago_separate" not in nets:
                continue
            runs.append((f"{key}+{method}", method, inputs[key], nets.get("rago_separate"), w))
    if joint is not None and "rago" in nets:
        runs.append(("prago", "rago", joint, nets["rago"], w))
        runs.append(("prago_unguarded", "rago_unguarded", joint, nets["rago"], w))
    if oracles:
        raw_err = np.array(out["edges"]["raw"])
        for thr in (150, 30):
            fixed = inputs["raw"].copy()
            fixed[raw_err > thr] = gt_pose[raw_err > thr]
            runs.append((f"oracle_fix{thr}+irls", "irls", fixed, None, w))
        runs.append(("oracle_drop30+irls", "irls", inputs["raw"], None, np.where(raw_err[sel] > 30, 1e-6, w)))
        boxed = inputs["raw"].copy()
        out["box_edges"] = []  # per raw edge above 30 degrees: [its error, its box-centre estimate's (NaN: none)]
        for k in np.flatnonzero(raw_err > 30):
            est = graph.edges[int(used[k])].estimates.get(BOX_SOURCE)
            box_err = float("nan")
            if est is not None:
                box_err = float(np.degrees(angle_between(est.R[None], R_gt[k][None]))[0])
                boxed[k] = pose_vector(est)
            out["box_edges"].append([float(raw_err[k]), box_err])
        runs.append(("oracle_box30+irls", "irls", boxed, None, w))
        # does some camera of the component hang on edges above 30 degrees only?
        good = [tuple(map(int, e)) for e, err in zip(idx, raw_err[sel]) if err <= 30]
        out["needs_bad_edge"] = len(_components(len(comp), good)) > 1
    for name, method, pose, rago, w_run in runs:
        rel = quat_to_matrix(pose[sel, :4])
        if len(comp) < 2:
            out["pipelines"][name] = evaluate(gt, {}, names)
            continue
        R = _average(method, len(comp), idx, rel, w_run, feat, rago, iterations, parts)
        C = positions(R, pose, w_run)
        pred = {str(c): Rigid3(R[k], -R[k] @ C[k]) for c, k in local.items()}
        out["pipelines"][name] = evaluate(gt, pred, names)
    return out


def box_evidence(box_edges: list[list[float]]) -> dict:
    """What the box-centre 5-point estimates say on the raw edges above 30 degrees: ``box_edges`` holds
    ``[raw error, box-estimate error (NaN: none)]`` per such edge (degrees)."""
    b = np.array([e[1] for e in box_edges], dtype=float)
    has = ~np.isnan(b)
    return {
        "num_edges": int(len(b)),
        "with_estimate_pct": float(100 * has.mean()) if len(b) else None,
        "median_error_deg": float(np.median(b[has])) if has.any() else None,
        "under_10_deg_pct_of_edges": float(100 * np.mean(b[has] < 10.0) * has.mean()) if has.any() else None,
    }


def _pack_nets(nets: dict) -> dict:
    """``nets`` for a spawned worker: TorchScript modules as the bytes of ``torch.jit.save`` (they do not pickle),
    everything else (the manifest, plain modules, ``None``) as it is."""
    import io

    import torch

    packed = {}
    for name, value in nets.items():
        if isinstance(value, torch.jit.ScriptModule):
            buf = io.BytesIO()
            torch.jit.save(value, buf)
            packed[name] = ("torchscript", buf.getvalue())
        else:
            packed[name] = ("object", value)
    return packed


def _worker_init(packed: dict | None = None) -> None:
    """A spawned worker: one torch thread, pycolmap quiet, and the parent's networks loaded again from ``packed``
    (:func:`_pack_nets`). Spawned, not forked: a fork of a process whose torch has started its thread pool can
    hang in the child, and it inherits the parent's signal handlers."""
    import io

    import pycolmap
    import torch

    torch.set_num_threads(1)
    pycolmap.logging.minloglevel = 2
    if packed is not None:
        _WORKER_NETS.clear()
        for name, (kind, value) in packed.items():
            if kind == "torchscript":
                module = torch.jit.load(io.BytesIO(value), map_location="cpu")
                module.eval()
                _WORKER_NETS[name] = module
            else:
                _WORKER_NETS[name] = value


def transfer_matrix(raw: list[float], refined: list[float]) -> dict:
    """Counts of edges by (raw error bin, refined error bin), 10-degree bins (the paper's Fig. 3, right)."""
    r = np.clip(np.digitize(raw, ERROR_BINS_DEG) - 1, 0, len(ERROR_BINS_DEG) - 2)
    f = np.clip(np.digitize(refined, ERROR_BINS_DEG) - 1, 0, len(ERROR_BINS_DEG) - 2)
    M = np.zeros((len(ERROR_BINS_DEG) - 1, len(ERROR_BINS_DEG) - 1), dtype=int)
    np.add.at(M, (r, f), 1)
    return {"bins_deg": ERROR_BINS_DEG.tolist(), "counts": M.tolist(), "rows": "raw error bin", "columns": "refined error bin"}


_WORKER_NETS: dict = {}


def _bench_worker(graph) -> dict:
    return bench_graph(graph, _WORKER_NETS, _WORKER_NETS.get("_iterations", 8), _WORKER_NETS.get("_oracles", False))


def _graphs(path: Path, split: str, limit: int | None):
    from prago_cli.lab.posernet_json import iter_posernet_json

    for count, (_, _, graph) in enumerate(iter_posernet_json(Path(path), splits=[split])):
        if limit is not None and count >= limit:
            break
        yield graph


def run_bench(path: Path, nets: dict, split: str = "test", limit: int | None = None, progress: Callable[[int, int], None] | None = None,
              workers: int = 1, oracles: bool = False) -> dict:
    """All pipelines on the graphs of ``split`` (the first ``limit``); ``workers`` processes share the work
    (spawned, each loading the same modules; results are gathered in graph order, so they do not depend on it).
    ``oracles`` adds the ground-truth bounds :data:`ORACLE_PIPELINES`."""
    per_pipeline: dict[str, list[dict]] = {}
    edges: dict[str, list[float]] = {}
    count = 0
    # the averaging network runs as many iterations as prago run gives it (the weights' training config)
    iterations = trained_rago_iterations(nets)
    if workers > 1:
        import multiprocessing as mp

        packed = _pack_nets({**nets, "_iterations": iterations, "_oracles": oracles})
        pool = mp.get_context("spawn").Pool(workers, initializer=_worker_init, initargs=(packed,))
        results = pool.imap(_bench_worker, _graphs(path, split, limit), chunksize=4)
    else:
        pool = None
        results = (bench_graph(g, nets, iterations, oracles) for g in _graphs(path, split, limit))
    needs_bad_edge: list[bool] = []
    box_edges: list[list[float]] = []
    try:
        for res in results:
            if "needs_bad_edge" in res:
                needs_bad_edge.append(res["needs_bad_edge"])
            box_edges.extend(res.get("box_edges", []))
            for p, ev in res["pipelines"].items():
                per_pipeline.setdefault(p, []).append(ev)
            for k, e in res["edges"].items():
                edges.setdefault(k, []).extend(e)
            count += 1
            if progress:
                progress(count, limit or 0)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    if count == 0:
        from prago_cli.errors import InputError

        raise InputError(f"no graphs in the {split!r} split (a `prago synth graphs` file holds the train split unless "
                         "--num-test or --split test was given; try --split train)", path=path)
    summary = {p: summarize(v) for p, v in per_pipeline.items()}
    raw = np.array(edges.get("raw", []))
    out: dict = {"n_graphs": count, "pipelines": {p: summary[p] for p in PIPELINES + ORACLE_PIPELINES if p in summary}}
    if needs_bad_edge:
        out["oracle_graphs_needing_an_edge_over_30_deg_pct"] = float(100 * np.mean(needs_bad_edge))
        out["oracle_box_estimates_on_edges_over_30_deg"] = box_evidence(box_edges)
    ref_key = "prago" if "prago" in edges else "refined"
    if ref_key in edges and len(raw):
        ref = np.array(edges[ref_key])
        out["edges_over_150_deg_pct"] = {"raw": float(100 * np.mean(raw > 150)), "refined": float(100 * np.mean(ref > 150))}
        good = raw < 1.0
        out["accurate_edges_worsened_pct"] = {
            "definition": "share of edges with raw error < 1 deg whose refined error is > 2 deg",
            "value": float(100 * np.mean(ref[good] > 2.0)) if good.any() else None, "num_accurate_edges": int(good.sum()),
        }
        out["edge_error_median_deg"] = {"raw": float(np.median(raw)), "refined": float(np.median(ref))}
        out["transfer_matrix"] = transfer_matrix(raw.tolist(), ref.tolist())
        out["refined_edges_from"] = ref_key
    out["edge_errors_deg"] = {k: v for k, v in edges.items()}
    return out

"""Whether the PRAGO networks run, and whether their answers are used: the decisions, in one place.

* :func:`consult_decision`: whether a view graph needs the networks at all (under ``auto``, a graph that strong
  pairs hold everywhere takes the classical path, and torch is never imported);
* :func:`resolve_networks`: ``auto`` settings become ``on``/``off`` (``prago``/``irls``) by whether weights load;
* :func:`check_refined`: a refined relative pose replaces the 5-point one only where its rotation explains
  clearly more of the pair's putative matches;
* :func:`choose_rotations`: the averaging network's rotations replace IRLS's only where they explain clearly
  more putative matches of the component, or, where only attach-tier pairs hold parts of a component
  together, the network places the parts and IRLS keeps the rotations within each part.

Every decision is returned as data (recorded in ``prago_run.json``). Nothing here imports torch: the modules
come loaded (:mod:`prago_cli.networks.worker`).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from prago_cli.types import CameraSpec, PairGeometry


def consult_decision(graph, pairs: dict[tuple[int, int], PairGeometry], cfg) -> dict:
    """Whether this view graph needs the refinement and averaging networks.

    A component needs them where its view graph has a weak or attach-tier edge (pairs under
    ``view_graph.strong_min_inliers`` inliers hold parts of it), or a camera with fewer than two strong edges
    (one pair holds it). Elsewhere the networks have nothing to do: on every TUM and fountain subset measured
    (issue #17) their answers were the classical ones, while loading them costs a torch import (about 1 s of CPU).
    An explicit request (``networks.refine=on``, ``rotation.method=prago``) or ``networks.consult=always`` consults
    them on any graph.

    Returns ``{"consult": bool, "reason": str, "weakly_held": [image indices]}`` (recorded in ``prago_run.json``).
    """
    if cfg.networks.refine == "on" or cfg.rotation.method == "prago":
        return {"consult": True, "reason": "requested", "weakly_held": []}
    if cfg.networks.refine == "off" and cfg.rotation.method != "auto":
        return {"consult": False, "reason": "off", "weakly_held": []}
    strong = cfg.view_graph.strong_min_inliers
    weak = set(graph.weak_edges) | set(graph.attach_edges)
    held: list[int] = []
    for comp in graph.components:
        members = set(comp)
        edges = [e for e in graph.edges if e[0] in members]
        if any(e in weak for e in edges):
            held += comp
            continue
        degree = {k: 0 for k in comp}
        for e in edges:
            if pairs[e].num_inliers >= strong:
                degree[e[0]] += 1
                degree[e[1]] += 1
        held += [k for k in comp if degree[k] < 2]
    held = sorted(set(held))
    if cfg.networks.consult == "always":
        return {"consult": True, "reason": "always", "weakly_held": held}
    if held:
        return {"consult": True, "reason": f"{len(held)} images not held by two strong pairs", "weakly_held": held}
    return {"consult": False, "reason": "strong pairs hold every image", "weakly_held": []}


def skip_networks(cfg):
    """``cfg`` with its ``auto`` network settings resolved to the classical path (explicit ones kept)."""
    return cfg.replace(networks={"refine": "off" if cfg.networks.refine == "auto" else cfg.networks.refine},
                       rotation={"method": "irls" if cfg.rotation.method == "auto" else cfg.rotation.method})


def resolve_networks(cfg, num_images: int, preload=None) -> tuple[dict | None, Any, list[str]]:
    """Resolve ``auto`` settings: the networks are the default whenever their weights load.

    An explicit request (``--refine``, ``--rotation-averaging prago``) with missing weights, or corrupt
    weights in any case, raises :class:`~prago_cli.errors.WeightsError`; with ``auto`` and no weights
    installed at all, the classical path runs and a note says so. ``preload`` (a
    :func:`~prago_cli.networks.worker.start_loading` handle) holds the modules loaded in the background
    for the same folder, if any.

    Returns:
        (the loaded modules or None, the :class:`~prago_cli.config.RunConfig` with ``networks.refine`` and
        ``rotation.method`` resolved, notes for the user).
    """
    want_refine = cfg.networks.refine in ("auto", "on")
    want_rago = cfg.rotation.method in ("auto", "prago")
    notes: list[str] = []
    nets = None
    if (want_refine or want_rago) and num_images > cfg.networks.max_cameras:
        notes.append(f"{num_images} images is more than the networks take ({cfg.networks.max_cameras}): classical path")
        want_refine = want_rago = False
    if want_refine or want_rago:
        from prago_cli.networks.weights import load_modules
        from prago_cli.networks.worker import weights_folder

        folder = weights_folder(cfg.networks.weights_dir)
        explicit = cfg.networks.refine == "on" or cfg.rotation.method == "prago"
        if folder is None and not explicit:
            notes.append("no network weights installed: classical refinement-free path (prago info shows where weights are looked for)")
            want_refine = want_rago = False
        elif preload is not None and preload.folder == folder:
            nets = preload.result()
        else:
            nets = load_modules(folder)
    cfg = cfg.replace(
        networks={"refine": "on" if want_refine and nets is not None else "off"},
        rotation={"method": "prago" if want_rago and nets is not None else ("irls" if cfg.rotation.method in ("auto", "prago") else cfg.rotation.method)},
    )
    return nets, cfg, notes


def _explained(p: tuple[int, int], m: np.ndarray, R: np.ndarray, normalised, cameras: list[CameraSpec], cfg) -> int:
    from prago_cli.stages.two_view import pair_matches_explained, pair_seed

    i, j = p
    focal = 0.5 * (cameras[i].mean_focal + cameras[j].mean_focal)
    return pair_matches_explained(normalised[i][m[:, 0]], normalised[j][m[:, 1]], R, focal, cfg.two_view, pair_seed(cfg.seed, i, j, "direction"))


def check_refined(
    before: dict[tuple[int, int], PairGeometry],
    after: dict[tuple[int, int], PairGeometry],
    matches: dict[tuple[int, int], np.ndarray],
    normalised: list[np.ndarray],
    cameras: list[CameraSpec],
    cfg,
) -> tuple[dict[tuple[int, int], PairGeometry], int]:
    """Keep a refined pose only where its rotation explains clearly more of the pair's putative matches
    (all of them, not only those in matched boxes) than the 5-point rotation does (``cfg.networks.margin``).
    The boxes cannot outvote the image evidence.

    Returns (pairs, number of refined poses rejected).
    """
    out = dict(after)
    rejected = 0
    for p, g in after.items():
        old = before[p]
        if g is old or old.cam2_from_cam1 is None or g.cam2_from_cam1 is None:
            continue
        R_old, R_new = old.cam2_from_cam1.R, g.cam2_from_cam1.R
        if np.allclose(R_old, R_new, atol=1e-9) and np.allclose(old.cam2_from_cam1.t, g.cam2_from_cam1.t, atol=1e-9):
            continue
        m = matches.get(p)
        if (m is None or len(m) < cfg.two_view.min_matches
                or not _explained(p, m, R_new, normalised, cameras, cfg) > cfg.networks.margin * _explained(p, m, R_old, normalised, cameras, cfg)):
            out[p] = old
            rejected += 1
    return out, rejected


def choose_rotations(
    R_irls: np.ndarray,
    nets: dict,
    edges: np.ndarray,
    R_rel: np.ndarray,
    edge_pairs: list[PairGeometry],
    parts: list[list[int]],
    score: Callable[[np.ndarray], float],
    cfg,
) -> tuple[np.ndarray, dict[str, Any]]:
    """The component's rotations with the averaging network consulted (``cfg.rotation.method == "prago"``).

    Args:
        R_irls: (n, 3, 3) ``cam_from_world`` rotations of the classical averager.
        edges, R_rel: (E, 2) local camera indices and (E, 3, 3) relative rotations averaged.
        edge_pairs: the :class:`PairGeometry` of each edge (its support is the network's edge input).
        parts: local camera indices of the parts that solid edges hold together, largest first.
        score: :func:`~prago_cli.stages.rotation_averaging.matches_explained_score` of the component.

    Returns:
        (rotations, the decision: ``used``, ``rule`` (``parts`` | ``matches``) and the scores).
    """
    from prago_cli.networks.apply import rago_rotations
    from prago_cli.networks.inputs import pair_features
    from prago_cli.networks.weights import trained_rago_iterations
    from prago_cli.stages.rotation_averaging import arrange_parts

    n = len(R_irls)
    support = np.array([pair_features(g.num_inliers, g.num_used, len(g.box_matches), g.median_tri_angle_deg) for g in edge_pairs])
    iterations = cfg.networks.rago_iterations or trained_rago_iterations(nets)
    R_net = rago_rotations(nets["rago"], n, edges, R_rel, support, R_irls, iterations)
    s_net, s_irls = score(R_net), score(R_irls)
    R_abs = R_irls
    if len(parts) > 1 and cfg.networks.arrange_parts and np.isfinite(R_net).all():
        # between such parts the image matches cannot judge (the score counts a handful either way): the
        # network places the parts, IRLS keeps the rotations within each part
        R_abs = arrange_parts(R_irls, R_net, parts)
        decision: dict[str, Any] = {"used": True, "rule": "parts", "parts": len(parts), "matches_explained_parts": score(R_abs)}
    else:
        # the network's rotations replace IRLS's only when they explain clearly more putative matches (the
        # score that already chooses between IRLS's hypotheses; cfg.networks.margin): a learned averager that
        # moves a good solution is caught here, and ties keep the classical answer
        used = s_net > cfg.networks.margin * s_irls
        decision = {"used": bool(used), "rule": "matches"}
        if used:
            R_abs = R_net
    decision.update(matches_explained_network=s_net, matches_explained_irls=s_irls)
    return R_abs, decision

"""Stage 2: box association between image pairs.

For a pair ``(i, j)``, a box ``a`` of image i and a box ``b`` of image j are *supported* by the putative
feature matches whose keypoint lies inside ``a`` in image i and inside ``b`` in image j. Boxes are
matched one-to-one by an assignment (Hungarian) on the normalised support
``C[a, b] / sqrt(n_a n_b)`` (``n_a``: matches leaving box ``a``), so large boxes do not win by size
alone; a matched box pair needs ``min_support`` raw matches. Boxes that share a declared ``instance``
id are matched whatever the features say. A pair becomes a view-graph edge when at least
``min_box_matches`` boxes match (the paper's rule is 3).

Entry point: :func:`associate_boxes`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from prago_cli.types import BoxMatches, ImageBoxes


def max_weight_assignment(score: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of an assignment of ``min(K1, K2)`` pairs with the largest total ``score`` (K1, K2).

    ``scipy.sparse.csgraph.min_weight_full_bipartite_matching`` (LAPJVsp) on the costs ``max - score + 1``, all
    positive, so every pair is an edge and a full matching exists: the same optimum as
    ``scipy.optimize.linear_sum_assignment(-score)``, without importing scipy.optimize (0.19 s of every run's
    start). Rows in increasing order."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import min_weight_full_bipartite_matching

    if score.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    rows, cols = min_weight_full_bipartite_matching(csr_matrix(float(score.max()) - score + 1.0))
    order = np.argsort(rows, kind="stable")
    return np.asarray(rows[order], dtype=np.int64), np.asarray(cols[order], dtype=np.int64)


@dataclass(frozen=True)
class BoxAssociationConfig:
    min_box_matches: int = 3  # matched boxes for a pair to be a view-graph edge (the paper's rule)
    min_support: int = 3  # feature matches inside both boxes for a box pair to count as matched
    min_score: float = 0.1  # normalised support C / sqrt(n_a n_b) a matched box pair needs
    use_instances: bool = True  # boxes sharing an ``instance`` id in both images are matched


def points_in_boxes(xy: np.ndarray, xyxy: np.ndarray) -> np.ndarray:
    """(N, 2) points, (K, 4) boxes -> (N, K) bool, True where the point lies inside the box (edges included)."""
    if len(xyxy) == 0 or len(xy) == 0:
        return np.zeros((len(xy), len(xyxy)), dtype=bool)
    x = xy[:, 0:1]
    y = xy[:, 1:2]
    return (x >= xyxy[None, :, 0]) & (x <= xyxy[None, :, 2]) & (y >= xyxy[None, :, 1]) & (y <= xyxy[None, :, 3])


def associate_boxes(
    kp1: np.ndarray,
    kp2: np.ndarray,
    matches: np.ndarray,
    boxes1: ImageBoxes,
    boxes2: ImageBoxes,
    cfg: BoxAssociationConfig = BoxAssociationConfig(),
) -> BoxMatches:
    """Match the boxes of two images.

    Args:
        kp1, kp2: (N1, 2), (N2, 2) keypoints in prago pixels.
        matches: (M, 2) putative matches, indices into kp1 and kp2.
        boxes1, boxes2: the boxes of the two images.

    Returns:
        :class:`BoxMatches` with (L, 2) box index pairs sorted by index in image 1, and their support.
        ``source`` is "instances" when any pair came from declared instances.
    """
    if len(boxes1) == 0 or len(boxes2) == 0:
        return BoxMatches.empty()
    if len(matches):
        in1 = points_in_boxes(kp1[matches[:, 0]], boxes1.xyxy)  # (M, K1)
        in2 = points_in_boxes(kp2[matches[:, 1]], boxes2.xyxy)  # (M, K2)
        support = in1.T.astype(np.int64) @ in2.astype(np.int64)  # (K1, K2)
    else:
        support = np.zeros((len(boxes1), len(boxes2)), dtype=np.int64)

    chosen: dict[int, int] = {}
    from_instances = False
    if cfg.use_instances:
        ids2: dict[str, int] = {}
        for b, inst in enumerate(boxes2.instances):
            if inst is not None:
                ids2.setdefault(inst, b)
        taken2: set[int] = set()
        for a, inst in enumerate(boxes1.instances):
            if inst is not None and inst in ids2 and ids2[inst] not in taken2:
                chosen[a] = ids2[inst]
                taken2.add(ids2[inst])
                from_instances = True

    if support.any():
        n1 = support.sum(axis=1, keepdims=True).astype(float)
        n2 = support.sum(axis=0, keepdims=True).astype(float)
        score = support / np.sqrt(np.maximum(n1, 1.0) * np.maximum(n2, 1.0))
        score = score.copy()
        if chosen:  # declared instances are fixed; assign the rest
            score[list(chosen.keys()), :] = 0.0
            score[:, list(chosen.values())] = 0.0
        rows, cols = max_weight_assignment(score)
        fixed1, fixed2 = set(chosen), set(chosen.values())
        for a, b in zip(rows, cols):
            if a in fixed1 or b in fixed2:  # a declared pair is never reassigned
                continue
            if support[a, b] >= cfg.min_support and score[a, b] >= cfg.min_score:
                chosen[int(a)] = int(b)

    if not chosen:
        return BoxMatches.empty()
    pairs = np.array(sorted(chosen.items()), dtype=np.int64)
    return BoxMatches(pairs=pairs, support=support[pairs[:, 0], pairs[:, 1]], source="instances" if from_instances else "features")


def matches_in_box_pairs(
    kp1: np.ndarray, kp2: np.ndarray, matches: np.ndarray, boxes1: ImageBoxes, boxes2: ImageBoxes, box_matches: BoxMatches
) -> np.ndarray:
    """(M,) bool: the matches whose keypoints lie inside a matched box pair (the paper's 5-point input)."""
    if len(box_matches) == 0 or len(matches) == 0:
        return np.zeros(len(matches), dtype=bool)
    in1 = points_in_boxes(kp1[matches[:, 0]], boxes1.xyxy[box_matches.pairs[:, 0]])  # (M, L)
    in2 = points_in_boxes(kp2[matches[:, 1]], boxes2.xyxy[box_matches.pairs[:, 1]])
    return np.any(in1 & in2, axis=1)

"""The numpy side of the networks: graph tensors from prago's pipeline data or from PoserNet graphs.

Both sources go through :func:`build_graph`, so training (synthetic PoserNet files) and ``prago run``
(real images) compute the same features. Conventions: boxes ``[x_min, y_min, x_max, y_max]`` in
prago pixels; poses ``cam2_from_cam1`` of pairs ``(i, j)``, ``i < j``; box centres become normalised
camera coordinates through each camera (``normalise(camera, xy)``, which removes distortion).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from prago_cli.geometry.midpoint import midpoint_depths
from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import canonical_quat, matrix_to_quat, skew

Normaliser = Callable[[np.ndarray], np.ndarray]  # (K, 2) pixels -> (K, 2) normalised camera coordinates


@dataclass
class NetGraph:
    """Inputs of both networks for one view graph (float32 / int64 arrays; see the networks' contracts)."""

    node_x: np.ndarray  # (N, 3)
    pair_index: np.ndarray  # (P, 2)
    pair_pose: np.ndarray  # (P, 7) [q_wxyz, t]
    pair_feat: np.ndarray  # (P, 5)
    det_pair: np.ndarray  # (M,)
    det_fwd: np.ndarray  # (M, 22)
    det_bwd: np.ndarray  # (M, 22)

    def refine_arrays(self) -> list[np.ndarray]:
        """The refinement module's inputs, in its argument order (for :func:`~prago_cli.networks.apply.run_module`)."""
        return [self.node_x, self.pair_index, self.pair_pose, self.pair_feat, self.det_pair, self.det_fwd, self.det_bwd]


def pair_features(num_inliers: float, num_used: float, num_boxes: float, tri_angle_deg: float) -> np.ndarray:
    """(5,) support features of a pair (see ``PAIR_FEATURES``)."""
    return np.array([
        np.log1p(num_inliers) / 5.0, num_inliers / max(num_used, 1.0), np.log1p(num_used) / 6.0,
        np.log1p(num_boxes) / 3.0, np.log1p(max(tri_angle_deg, 0.0)) / 4.0,
    ], dtype=np.float32)


def pose_vector(pose: Rigid3) -> np.ndarray:
    """``[q_wxyz (w >= 0), t / |t|]`` (7,)."""
    t = pose.t / max(np.linalg.norm(pose.t), 1e-12)
    return np.r_[canonical_quat(matrix_to_quat(pose.R)), t].astype(np.float32)


def detection_features(
    pose: Rigid3, boxes1: np.ndarray, boxes2: np.ndarray, size1: tuple[int, int], size2: tuple[int, int],
    u1: np.ndarray, u2: np.ndarray, focal: float,
) -> np.ndarray:
    """(K, 22) features of matched detection pairs (see ``DET_FEATURES``) for camera 1 -> camera 2.

    boxes (K, 4) pixels; sizes ``(W, H)``; u1, u2 (K, 2) normalised camera coordinates of the box centres.
    """
    K = len(boxes1)
    out = np.zeros((K, 22), dtype=np.float32)
    if K == 0:
        return out

    def box(b: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        W, H = size
        return np.stack([(b[:, 0] + b[:, 2]) / 2 / W, (b[:, 1] + b[:, 3]) / 2 / H, (b[:, 2] - b[:, 0]) / W, (b[:, 3] - b[:, 1]) / H], 1)

    out[:, 0:4] = box(boxes1, size1)
    out[:, 4:8] = box(boxes2, size2)
    out[:, 8:10] = u1
    out[:, 10:12] = u2
    a1 = np.maximum((boxes1[:, 2] - boxes1[:, 0]) * (boxes1[:, 3] - boxes1[:, 1]), 1.0)
    a2 = np.maximum((boxes2[:, 2] - boxes2[:, 0]) * (boxes2[:, 3] - boxes2[:, 1]), 1.0)
    out[:, 12] = np.log(a2 / a1) / 2.0
    R, t = pose.R, pose.t / max(np.linalg.norm(pose.t), 1e-12)
    E = skew(t) @ R
    h1, h2 = np.c_[u1, np.ones(K)], np.c_[u2, np.ones(K)]
    Ex1, Etx2 = h1 @ E.T, h2 @ E
    num = (h2 * Ex1).sum(1) ** 2
    den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
    out[:, 13] = np.clip(np.sqrt(num / np.maximum(den, 1e-300)) * focal / 20.0, 0.0, 5.0)
    Rpi = 2.0 * np.outer(t, t) - np.eye(3)
    for k, (Rk, tk) in enumerate(((R, t), (R, -t), (Rpi @ R, t), (Rpi @ R, -t))):
        d1, d2, *_ = midpoint_depths(Rigid3(Rk, tk), u1, u2)
        out[:, 14 + 2 * k] = np.tanh(d1 / 5.0)
        out[:, 15 + 2 * k] = np.tanh(d2 / 5.0)
    return out


def build_graph(
    intrinsics: list[tuple[float, int, int]],
    normalisers: list[Normaliser],
    boxes: list[np.ndarray],
    pairs: list[tuple[int, int]],
    poses: list[Rigid3],
    det_pairs: list[np.ndarray],
    supports: list[tuple[float, float, float, float]],
) -> NetGraph:
    """Assemble a :class:`NetGraph`.

    Args:
        intrinsics: per node ``(mean focal, W, H)``.
        normalisers: per node, pixels -> normalised camera coordinates.
        boxes: per node (D, 4) boxes.
        pairs, poses: the estimated pairs ``(i, j)``, ``i < j``, and their ``cam2_from_cam1``.
        det_pairs: per pair (L, 2) matched detections (box index in i, box index in j).
        supports: per pair ``(num_inliers, num_used, num_matched_boxes, median_tri_angle_deg)``.
    """
    node_x = np.array([[f, H, W] for f, W, H in intrinsics], dtype=np.float32)
    node_x /= np.maximum(node_x[:, 1:3].max(1, keepdims=True), 1.0)
    P = len(pairs)
    pair_pose = np.array([pose_vector(p) for p in poses], dtype=np.float32).reshape(P, 7)
    pair_feat = np.array([pair_features(*s) for s in supports], dtype=np.float32).reshape(P, 5)
    centres = [np.c_[(b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2] if len(b) else np.zeros((0, 2)) for b in boxes]
    u = [normalisers[k](centres[k]) if len(centres[k]) else np.zeros((0, 2)) for k in range(len(boxes))]
    det_pair, fwd, bwd = [], [], []
    for p, ((i, j), pose, dp) in enumerate(zip(pairs, poses, det_pairs)):
        if len(dp) == 0:
            continue
        a, b = dp[:, 0], dp[:, 1]
        f_ij = 0.5 * (intrinsics[i][0] + intrinsics[j][0])
        size_i, size_j = (intrinsics[i][1], intrinsics[i][2]), (intrinsics[j][1], intrinsics[j][2])
        fwd.append(detection_features(pose, boxes[i][a], boxes[j][b], size_i, size_j, u[i][a], u[j][b], f_ij))
        bwd.append(detection_features(pose.inverse(), boxes[j][b], boxes[i][a], size_j, size_i, u[j][b], u[i][a], f_ij))
        det_pair.append(np.full(len(dp), p, dtype=np.int64))
    return NetGraph(
        node_x=node_x, pair_index=np.array(pairs, dtype=np.int64).reshape(P, 2), pair_pose=pair_pose, pair_feat=pair_feat,
        det_pair=np.concatenate(det_pair) if det_pair else np.zeros(0, np.int64),
        det_fwd=np.concatenate(fwd).astype(np.float32) if fwd else np.zeros((0, 22), np.float32),
        det_bwd=np.concatenate(bwd).astype(np.float32) if bwd else np.zeros((0, 22), np.float32),
    )


def graph_from_poser(graph, source: str = "feature_5pt"):
    """A :class:`NetGraph` from a :class:`~prago_cli.lab.posernet_json.PoserGraph` plus the ground truth.

    Returns (NetGraph, (P, 7) ground-truth pose vectors with metric t, (P,) edge indices used) for the
    edges that have ``source``.
    """
    cams = graph.cameras
    intr = [(0.5 * (c.K[0, 0] + c.K[1, 1]), int(c.width), int(c.height)) for c in cams]

    def make_norm(Kc: np.ndarray) -> Normaliser:
        Ki = np.linalg.inv(Kc)
        # PoserNet boxes are in OpenCV-style pixels of a pinhole K: the same convention as their K
        return lambda xy: (np.c_[xy, np.ones(len(xy))] @ Ki.T)[:, :2]

    norms = [make_norm(c.K) for c in cams]
    used = [k for k, e in enumerate(graph.edges) if source in e.estimates]
    pairs = [(graph.edges[k].i, graph.edges[k].j) for k in used]
    poses = [graph.edges[k].estimates[source] for k in used]
    dets = [graph.edges[k].pairs for k in used]
    sup = []
    for k in used:
        s = graph.edges[k].support
        sup.append((float(s.get("num_inliers", 0)), float(s.get("num_keypoints", 0)), float(len(graph.edges[k].pairs)),
                    float(s.get("median_tri_angle_deg", 0.0))))
    g = build_graph(intr, norms, graph.detections, pairs, poses, dets, sup)
    gt = np.array([np.r_[canonical_quat(matrix_to_quat(graph.edges[k].ground_truth.R)), graph.edges[k].ground_truth.t] for k in used], dtype=np.float32).reshape(-1, 7)
    return g, gt, np.array(used, dtype=np.int64)

"""The objectness pose-refinement network (PoserNet++, the paper's section 3.2), plain torch.

Graph: one node per camera, one pair per estimated camera pair ``(i, j)`` (``i < j``) with its
relative pose ``cam2_from_cam1`` (camera i -> camera j), and one directed message edge per matched
detection pair in each direction (the backward copy carries the inverted pose and swapped boxes,
as PoserNet's ``edge_index_NODES`` does), so every node hears from every neighbour.

Tensor contract (``forward``), all float32 unless noted, N nodes, P pairs, M matched detection pairs:

* ``node_x`` (N, 3): ``[f, H, W] / max(W, H)`` (the paper's ``[f, H, W]``, normalised);
* ``pair_index`` (P, 2) int64: node indices ``(i, j)``, ``i < j``;
* ``pair_pose`` (P, 7): input pose ``[q_wxyz (w >= 0), t (unit)]`` of ``cam2_from_cam1``;
* ``pair_feat`` (P, 5): support, see :data:`PAIR_FEATURES`;
* ``det_pair`` (M,) int64: the pair each detection pair belongs to;
* ``det_fwd`` (M, 22), ``det_bwd`` (M, 22): detection-pair features in the forward (i -> j) and backward
  direction, see :data:`DET_FEATURES` (computed in numpy by :mod:`prago_cli.networks.inputs`).

Returns ``(pose (P, 7), logits (P, 3))``: the refined ``[q, t]`` (unit norms by construction) and the
logits of the three decisions, ``[twist, t_sign, keep]``: the two discrete corrections, and whether to keep
the input pose unchanged (``keep > keep_threshold``: the network judges that its refinement would be worse).

Design choices the paper leaves open (documented, see the README's "PRAGO networks"):

* two GATv2 layers whose messages carry the edge embedding (Edge-GAT); only nodes are updated;
* per pair, besides ``MLP([h_i, h_j])`` (the paper's ``h_ij``), the mean over the pair's detection
  pairs of ``MLP([h_i, h_j, e])`` carries what this pair's boxes say (a node state alone mixes all
  its pairs);
* the output is a correction of the input, never an absolute regression: ``R = exp(delta) R_base``,
  ``t = normalise(t_base + dt)``, where ``R_base`` is ``R_in`` or its *twisted pair* ``R_pi R_in``
  (180 degrees about the baseline, the other rotation of the same essential matrix) and ``t_base``
  is ``+-t_in``, chosen by the two flip logits. Good edges need a near-zero correction, and the
  chirality flips that dominate the 5-point errors are one discrete choice away, as the paper's
  analysis (its Fig. 3) suggests they should be;
* the detection features include the geometry of the matched box centres under each of the four
  decompositions of the essential matrix (epipolar residual, depth signs), the cue that tells the
  right chirality;
* a *keep* gate: the network also classifies whether its refined pose is worse than the input (trained
  on the detached errors of its own refinement) and then returns the input unchanged. Boxes cannot
  improve an edge that 5-point on many keypoints already got to a fraction of a degree; regressing a
  correction anyway only adds noise (measured: median edge error 1.9 -> 2.4 degrees without the gate).
"""

from __future__ import annotations

from typing import List, Tuple

import torch
from torch import nn

from prago_cli.networks.layers import MLP, EdgeGATv2, matrix_to_quat, quat_to_matrix, rotation_angle, scatter_mean, so3_exp

PAIR_FEATURES = ("log1p(num_inliers)/5", "num_inliers/num_used", "log1p(num_used)/6", "log1p(num_matched_boxes)/3", "log1p(median_tri_angle_deg)/4")
DET_FEATURES = (
    "box_src cx/W, cy/H, w/W, h/H", "box_dst cx/W, cy/H, w/W, h/H", "box centres, normalised camera coordinates (src x, y, dst x, y)",
    "log(area_dst / area_src) / 2", "Sampson residual of the centres under E, x focal / 20, clipped to 5",
    "tanh of the triangulated centre depths (src, dst) / baseline / 5, for (R, t), (R, -t), (R_pi R, t), (R_pi R, -t)",
)
NODE_DIM = 3
POSE_DIM = 7
PAIR_DIM = 5
DET_DIM = 22


def twisted_pair(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``R_pi R`` with ``R_pi = 2 t t^T - I``: the other rotation of the essential matrix ``[t]x R``.

    Shapes: R (P, 3, 3), t (P, 3) unit -> (P, 3, 3).
    """
    Rpi = 2.0 * t.unsqueeze(-1) * t.unsqueeze(-2) - torch.eye(3, dtype=R.dtype, device=R.device).unsqueeze(0)
    return Rpi @ R


class RefineNet(nn.Module):
    """PoserNet++: matched detections refine the relative poses of a view graph (see module docstring)."""

    def __init__(self, hidden: int = 64, heads: int = 4, max_delta: float = 0.5):
        super().__init__()
        self.hidden = hidden
        self.max_delta = max_delta  # radians: largest continuous rotation correction
        # the input pose is kept when the keep logit exceeds this; set after training on the validation
        # split (:func:`prago_cli.lab.train.calibrate_keep_threshold`) and recorded in the card
        self.keep_threshold = 0.0
        self.node_enc = MLP([NODE_DIM, hidden, hidden], final_activation=True)
        self.edge_enc = MLP([POSE_DIM + DET_DIM + PAIR_DIM, hidden, hidden], final_activation=True)
        self.gat1 = EdgeGATv2(hidden, heads)
        self.gat2 = EdgeGATv2(hidden, heads)
        self.pair_nodes = MLP([2 * hidden, hidden, hidden], final_activation=True)  # the paper's h_ij
        self.det_ctx = MLP([3 * hidden, hidden, hidden], final_activation=True)
        self.head = MLP([POSE_DIM + 2 * hidden + PAIR_DIM, hidden, hidden, 9])

    def forward(
        self,
        node_x: torch.Tensor,
        pair_index: torch.Tensor,
        pair_pose: torch.Tensor,
        pair_feat: torch.Tensor,
        det_pair: torch.Tensor,
        det_fwd: torch.Tensor,
        det_bwd: torch.Tensor,
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        raw = self.head_outputs(node_x, pair_index, pair_pose, pair_feat, det_pair, det_fwd, det_bwd)
        R_in = quat_to_matrix(pair_pose[:, 0:4])
        logits = raw[:, 6:9]
        pose = self.ungated_pose(raw, R_in, pair_pose[:, 4:7])
        keep = (logits[:, 2] > self.keep_threshold).to(pose.dtype).view(-1, 1)
        pose = keep * pair_pose + (1.0 - keep) * pose
        return pose, logits

    def head_outputs(
        self,
        node_x: torch.Tensor,
        pair_index: torch.Tensor,
        pair_pose: torch.Tensor,
        pair_feat: torch.Tensor,
        det_pair: torch.Tensor,
        det_fwd: torch.Tensor,
        det_bwd: torch.Tensor,
    ) -> torch.Tensor:
        """(P, 9): rotation correction (3), translation correction (3), logits ``[twist, t_sign, keep]`` (3)."""
        P = pair_index.shape[0]
        R_in = quat_to_matrix(pair_pose[:, 0:4])
        t_in = pair_pose[:, 4:7]
        inv_t = -(R_in.transpose(1, 2) @ t_in.unsqueeze(-1)).squeeze(-1)
        pose_bwd = torch.cat([matrix_to_quat(R_in.transpose(1, 2)), inv_t], dim=1)
        fwd_index = pair_index.index_select(0, det_pair)  # (M, 2): i -> j
        bwd_index = torch.stack([fwd_index[:, 1], fwd_index[:, 0]], dim=1)
        feat = pair_feat.index_select(0, det_pair)
        e_fwd = torch.cat([pair_pose.index_select(0, det_pair), det_fwd, feat], dim=1)
        e_bwd = torch.cat([pose_bwd.index_select(0, det_pair), det_bwd, feat], dim=1)
        edge_index = torch.cat([fwd_index, bwd_index], dim=0)
        e = self.edge_enc(torch.cat([e_fwd, e_bwd], dim=0))
        h = self.node_enc(node_x)
        h = self.gat1(h, edge_index, e)
        h = self.gat2(h, edge_index, e)
        hi = h.index_select(0, pair_index[:, 0])
        hj = h.index_select(0, pair_index[:, 1])
        z_nodes = self.pair_nodes(torch.cat([hi, hj], dim=1))
        M = det_pair.shape[0]
        ctx_in = torch.cat([h.index_select(0, fwd_index[:, 0]), h.index_select(0, fwd_index[:, 1]), e[:M]], dim=1)
        z_det = scatter_mean(self.det_ctx(ctx_in), det_pair, P)
        return self.head(torch.cat([pair_pose, z_nodes, z_det, pair_feat], dim=1))

    def ungated_pose(self, raw: torch.Tensor, R_in: torch.Tensor, t_in: torch.Tensor) -> torch.Tensor:
        """(P, 7) refined ``[q, t]`` with the flips the logits choose, before the keep gate.

        raw (P, 9) from :meth:`head_outputs`, R_in (P, 3, 3), t_in (P, 3).
        """
        twist = (raw[:, 6] > 0).to(R_in.dtype).view(-1, 1, 1)
        sign = 1.0 - 2.0 * (raw[:, 7] > 0).to(R_in.dtype).view(-1, 1)
        return self.apply_correction(R_in, t_in, twist, sign, raw[:, 0:3], raw[:, 3:6])

    def apply_correction(
        self, R_in: torch.Tensor, t_in: torch.Tensor, twist: torch.Tensor, sign: torch.Tensor, delta: torch.Tensor, dt: torch.Tensor
    ) -> torch.Tensor:
        """``[q, t]`` of ``exp(delta) R_base`` and ``normalise(t_base + dt)`` for given discrete choices.

        twist (P, 1, 1) in {0, 1}, sign (P, 1) in {-1, +1}, delta (P, 3) (squashed to ``max_delta``), dt (P, 3).
        """
        R_base = twist * twisted_pair(R_in, t_in) + (1.0 - twist) * R_in
        t_base = sign * t_in
        delta = self.max_delta * torch.tanh(delta)
        R = so3_exp(delta) @ R_base
        t = t_base + 0.5 * torch.tanh(dt)
        t = t / torch.linalg.vector_norm(t, dim=-1, keepdim=True).clamp(min=1e-8)
        return torch.cat([matrix_to_quat(R), t], dim=1)


def refine_loss(
    model: RefineNet,
    inputs: List[torch.Tensor],
    gt_pose: torch.Tensor,
    flip_weight: float = 0.5,
    flip_pos_weight: float = 1.0,
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The paper's ``L_ref`` on the refined poses, plus a cross-entropy on the flip logits.

    ``L_ref = L_orient + L_tr_dir + 0.5 (L_q|| + L_t||)`` (PoserNet's loss, radians); the norm terms are
    zero here because the outputs have unit norm by construction. The flip labels come from the
    ground truth: twist when ``R_pi R_in`` is closer to it than ``R_in``, sign when ``-t`` is closer. The
    keep label: the refined pose as used at inference (without the gate) is further from the ground truth
    than the input, in rotation plus translation direction.
    The continuous correction is applied to the *labelled* base (teacher forcing), so it learns
    corrections of the right decomposition.

    Args:
        inputs: the seven ``forward`` tensors; gt_pose (P, 7) ground-truth ``[q, t]`` (t any norm).

    Returns:
        (total loss, L_ref, per-pair rotation error (P,) of the refined poses as used at inference (gate
        included), per-pair rotation error of the input poses), the last two in radians, detached.
    """
    node_x, pair_index, pair_pose, pair_feat, det_pair, det_fwd, det_bwd = inputs
    raw = model.head_outputs(node_x, pair_index, pair_pose, pair_feat, det_pair, det_fwd, det_bwd)
    R_in = quat_to_matrix(pair_pose[:, 0:4])
    t_in = pair_pose[:, 4:7]
    R_gt = quat_to_matrix(gt_pose[:, 0:4])
    t_gt = gt_pose[:, 4:7] / torch.linalg.vector_norm(gt_pose[:, 4:7], dim=-1, keepdim=True).clamp(min=1e-8)
    err_in = rotation_angle(R_in.transpose(1, 2) @ R_gt)
    err_twist = rotation_angle(twisted_pair(R_in, t_in).transpose(1, 2) @ R_gt)
    twist_label = (err_twist < err_in).to(R_in.dtype)
    sign_label = ((t_in * t_gt).sum(-1) < 0).to(R_in.dtype)  # the twisted pair keeps t
    forced = model.apply_correction(R_in, t_in, twist_label.view(-1, 1, 1), (1.0 - 2.0 * sign_label).view(-1, 1), raw[:, 0:3], raw[:, 3:6])
    R_out = quat_to_matrix(forced[:, 0:4])
    l_orient = rotation_angle(R_out.transpose(1, 2) @ R_gt)
    l_tr = torch.acos((forced[:, 4:7] * t_gt).sum(-1).clamp(-1 + 1e-7, 1 - 1e-7))
    l_ref = l_orient.mean() + l_tr.mean()
    labels = torch.stack([twist_label, sign_label], dim=1)
    pos_weight = torch.full((2,), flip_pos_weight, dtype=raw.dtype)
    bce = nn.functional.binary_cross_entropy_with_logits(raw[:, 6:8], labels, pos_weight=pos_weight)
    with torch.no_grad():
        inferred = model.ungated_pose(raw, R_in, t_in)
        err_ref = rotation_angle(quat_to_matrix(inferred[:, 0:4]).transpose(1, 2) @ R_gt)
        tr_ref = torch.acos((inferred[:, 4:7] * t_gt).sum(-1).clamp(-1.0, 1.0))
        tr_in = torch.acos((t_in * t_gt).sum(-1).clamp(-1.0, 1.0))
        keep_label = ((err_ref + tr_ref) > (err_in + tr_in)).to(R_in.dtype)
        err_out = torch.where(raw[:, 8] > 0, err_in, err_ref)
    bce_keep = nn.functional.binary_cross_entropy_with_logits(raw[:, 8], keep_label)
    return l_ref + flip_weight * (bce + bce_keep), l_ref, err_out, err_in.detach()

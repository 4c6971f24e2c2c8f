"""The RAGO-style recurrent rotation-averaging network (Li et al. CVPR 2022; the paper's section 3.3).

Convention: node states are ``cam_from_world`` rotations ``R_i``; a directed edge ``(i, j)`` carries
``R_ij``, the rotation of ``cam_j_from_cam_i`` (``R_ij = R_j R_i^T``), and both directions are present
(``(j, i)`` with ``R_ij^T``). The gauge is a right multiplication ``R_i -> R_i G``; the loss only looks at
relative rotations, but the network is *not* gauge-equivariant: its node inputs hold the entries of
``R_i`` and the node costs' entries, and its updates multiply on the right. It therefore reads each
camera's orientation in the frame it is started in and learns what orientations are usual there. The
start must always be in the same frame as in training: IRLS's, where the best-connected camera (by
support-weighted degree) is the identity, both in :func:`prago_cli.lab.data.irls_start` and in
``prago run`` (``tests/test_rotation_averaging.py`` pins that both fix this gauge). Started in another
frame it averages worse (150 held-out synthetic graphs, ``rago_separate``: median per-graph error 8.1
degrees from IRLS's frame, 19.1 from a rotated one). In that frame, handheld cameras are upright and
the network uses it: on TUM subset g008 (``--keypoints in_boxes``, seed 0) it places two parts that only
wrong pairs join 17 degrees off where IRLS ends 65 degrees off. A gauge-equivariant variant (left updates in the camera frame; node
inputs the residuals ``E_ij R_i R_j^T - I`` and the orientations relative to the best-connected camera)
trained with the same config averaged better on the synthetic graphs (prago 6.16 vs 6.24 degrees,
raw+rago 5.89 vs 6.55, paper regime) but lost that real-data gain (g008 62.5 degrees) and the clean
regime's median (0.79 vs 0.78): not shipped.

Each edge also carries a *rectified* relative rotation ``E_ij`` (initialised to the observation), so
the cost graph of an iteration is:

* node cost ``d_j = mean_i |E_ij R_i - R_j|`` (entries, 9 values; RAGO's single rotation averaging
  residual), detached;
* edge cost ``|E_ij - R_ij| + |E_ij - R_j R_i^T|`` (9 + 9 values): far from the observation *and* from
  the current nodes marks an outlier, which the edge state learns to down-weight.

RAGO's code compares the edge state with relative rotations in its cost but supervises it as the
*gap* ``R_gt^T R_obs`` in its loss (methods.md 2.4). Here ``E`` is the rectified relative rotation in
both places: the edge loss pulls ``E_ij`` to the ground-truth ``R_ij``.

An iteration runs ``edge_steps`` edge updates then ``node_steps`` node updates, each a GRU on
``[features, state, cost, messages]`` with a 6D rotation increment (``E <- Delta E`` on the left,
``R <- R Delta`` on the right). The start is given (prago passes its robust IRLS solution, so the
network refines instead of starting from random rotations as RAGO does; a random start also works).

Tensor contract (``forward``): ``edge_index`` (E, 2) int64, ``edge_rot`` (E, 3, 3), ``edge_feat`` (E, F)
(support, :data:`EDGE_FEATURES`), ``init_rot`` (N, 3, 3), ``iterations`` int. Returns the node rotations
after every iteration, stacked (K, N, 3, 3), and the rectified edges (K, E, 3, 3).
"""

from __future__ import annotations

from typing import List, Tuple

import torch
from torch import nn

from prago_cli.networks.layers import MLP, rotation_from_6d, scatter_mean

EDGE_FEATURES = ("log1p(num_inliers)/5", "num_inliers/num_used", "log1p(num_used)/6", "log1p(num_matched_boxes)/3", "log1p(median_tri_angle_deg)/4")
EDGE_DIM = 5


class EdgeConv(nn.Module):
    """Messages ``MLP([x_src, x_dst, e])`` averaged into the destination; also returns the messages."""

    def __init__(self, node_in: int, edge_in: int, out: int):
        super().__init__()
        self.mlp = MLP([2 * node_in + edge_in, out, out], final_activation=True)

    def forward(self, x: torch.Tensor, edge_index: torch.Tensor, e: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        msg = self.mlp(torch.cat([x.index_select(0, edge_index[:, 0]), x.index_select(0, edge_index[:, 1]), e], dim=1))
        return scatter_mean(msg, edge_index[:, 1], x.shape[0]), msg


class RagoNet(nn.Module):
    """Recurrent rotation averaging with node and edge GRUs (see module docstring)."""

    def __init__(self, hidden: int = 48, edge_steps: int = 1, node_steps: int = 2):
        super().__init__()
        self.hidden = hidden
        self.edge_steps = edge_steps
        self.node_steps = node_steps
        # gauge-free features from the observations alone (node inputs are zeros, as in RAGO)
        self.feat_conv = EdgeConv(1, 9 + EDGE_DIM, hidden)
        self.state_conv = EdgeConv(1, 9 + EDGE_DIM, hidden)
        self.edge_feat_head = MLP([hidden, hidden, hidden], final_activation=True)
        self.edge_state_head = MLP([hidden, hidden, hidden])
        self.node_state_head = MLP([hidden, hidden, hidden])
        self.edge_conv = EdgeConv(hidden + 9 + 9, hidden + 9 + 18, hidden)
        self.node_conv = EdgeConv(hidden + 9 + 9, hidden + 9 + 18, hidden)
        self.edge_gru = nn.GRUCell(2 * hidden + 9 + 18, hidden)
        self.node_gru = nn.GRUCell(2 * hidden + 9 + 9, hidden)
        self.edge_out = MLP([hidden, hidden, 6])
        self.node_out = MLP([hidden, hidden, 6])
        identity6 = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
        self.register_buffer("identity6", identity6)
        with torch.no_grad():  # start as an identity update
            self.edge_out.net[-1].weight.mul_(0.01)
            self.node_out.net[-1].weight.mul_(0.01)
            self.edge_out.net[-1].bias.zero_()
            self.node_out.net[-1].bias.zero_()

    def forward(
        self, edge_index: torch.Tensor, edge_rot: torch.Tensor, edge_feat: torch.Tensor, init_rot: torch.Tensor, iterations: int
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        n = init_rot.shape[0]
        E = edge_index.shape[0]
        src = edge_index[:, 0]
        dst = edge_index[:, 1]
        obs = edge_rot.reshape(E, 9)
        zeros = torch.zeros(n, 1, dtype=init_rot.dtype, device=init_rot.device)
        e_in = torch.cat([obs, edge_feat], dim=1)
        node_feat, edge_msg = self.feat_conv(zeros, edge_index, e_in)
        edge_f = self.edge_feat_head(edge_msg)
        node_h0, edge_msg0 = self.state_conv(zeros, edge_index, e_in)
        node_h = torch.tanh(self.node_state_head(node_h0))
        edge_h = torch.tanh(self.edge_state_head(edge_msg0))
        R = init_rot
        Erect = edge_rot
        nodes: List[torch.Tensor] = []
        edges: List[torch.Tensor] = []
        for _ in range(iterations):
            for _e in range(self.edge_steps):
                Rd = R.detach()
                cons = (Rd.index_select(0, dst) @ Rd.index_select(0, src).transpose(1, 2)).reshape(E, 9)
                e_state = Erect.reshape(E, 9)
                e_cost = torch.cat([(e_state - obs).abs(), (e_state - cons).abs()], dim=1)
                node_cost = scatter_mean((Erect.detach() @ Rd.index_select(0, src) - Rd.index_select(0, dst)).reshape(E, 9).abs(), dst, n)
                x = torch.cat([node_feat, Rd.reshape(n, 9), node_cost], dim=1)
                _, msg = self.edge_conv(x, edge_index, torch.cat([edge_f, e_state, e_cost], dim=1))
                edge_h = self.edge_gru(torch.cat([msg, edge_f, e_state, e_cost], dim=1), edge_h)
                delta = rotation_from_6d(self.edge_out(edge_h) + self.identity6)
                Erect = delta @ Erect
                edges.append(Erect)
            for _n in range(self.node_steps):
                Rd = R.detach()
                Ed = Erect.detach()
                cons = (Rd.index_select(0, dst) @ Rd.index_select(0, src).transpose(1, 2)).reshape(E, 9)
                e_state = Ed.reshape(E, 9)
                e_cost = torch.cat([(e_state - obs).abs(), (e_state - cons).abs()], dim=1)
                node_cost = scatter_mean((Ed @ Rd.index_select(0, src) - Rd.index_select(0, dst)).reshape(E, 9).abs(), dst, n)
                x = torch.cat([node_feat, R.reshape(n, 9), node_cost], dim=1)
                agg, _ = self.node_conv(x, edge_index, torch.cat([edge_f, e_state, e_cost], dim=1))
                node_h = self.node_gru(torch.cat([agg, node_feat, R.reshape(n, 9), node_cost], dim=1), node_h)
                delta = rotation_from_6d(self.node_out(node_h) + self.identity6)
                R = R @ delta
                nodes.append(R)
        return torch.stack(nodes), torch.stack(edges)


def rago_loss(
    nodes: torch.Tensor, edges: torch.Tensor, edge_index: torch.Tensor, gt_rel: torch.Tensor, gamma: float = 0.8
) -> torch.Tensor:
    """The paper's ``L_avg``: gamma-decayed L1 on relative rotations only (gauge-free).

    ``sum_k gamma^(K-k) mean_e |R_j^k R_i^k^T - R_ij^gt|_1 + sum_k gamma^(K-k) mean_e |E_ij^k - R_ij^gt|_1``
    over the stored iterates (means over edges, so the scale does not grow with the graph; RAGO sums).

    Shapes: nodes (K, N, 3, 3), edges (K', E, 3, 3), edge_index (E, 2), gt_rel (E, 3, 3).
    """
    src = edge_index[:, 0]
    dst = edge_index[:, 1]
    K = nodes.shape[0]
    w = gamma ** torch.arange(K - 1, -1, -1, dtype=nodes.dtype, device=nodes.device)
    rel = nodes[:, dst] @ nodes[:, src].transpose(-1, -2)
    l_node = ((rel - gt_rel.unsqueeze(0)).abs().sum((-1, -2)).mean(-1) * w).sum()
    Ke = edges.shape[0]
    we = gamma ** torch.arange(Ke - 1, -1, -1, dtype=nodes.dtype, device=nodes.device)
    l_edge = ((edges - gt_rel.unsqueeze(0)).abs().sum((-1, -2)).mean(-1) * we).sum()
    return l_node + l_edge

"""Building blocks that script cleanly with TorchScript."""

from __future__ import annotations

from typing import List

import torch
from torch import nn


class MLP(nn.Module):
    """Linear layers with LeakyReLU in between (none after the last)."""

    def __init__(self, dims: List[int], final_activation: bool = False):
        super().__init__()
        layers: List[nn.Module] = []
        for k in range(len(dims) - 1):
            layers.append(nn.Linear(dims[k], dims[k + 1]))
            if k < len(dims) - 2 or final_activation:
                layers.append(nn.LeakyReLU(0.1))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def scatter_mean(src: torch.Tensor, index: torch.Tensor, n: int) -> torch.Tensor:
    """Mean of the rows of ``src`` (E, C) per ``index`` (E,) into (n, C); empty groups give 0."""
    out = torch.zeros(n, src.shape[1], dtype=src.dtype, device=src.device)
    out.index_add_(0, index, src)
    count = torch.zeros(n, dtype=src.dtype, device=src.device)
    count.index_add_(0, index, torch.ones_like(index, dtype=src.dtype))
    return out / count.clamp(min=1.0).unsqueeze(1)


def segment_softmax(logits: torch.Tensor, index: torch.Tensor, n: int) -> torch.Tensor:
    """Softmax of ``logits`` (E, H) over the edges that share ``index`` (E,) (numerically stable)."""
    heads = logits.shape[1]
    mx = torch.full((n, heads), -1e30, dtype=logits.dtype, device=logits.device)
    mx = mx.scatter_reduce(0, index.unsqueeze(1).expand(-1, heads), logits, reduce="amax", include_self=True)
    ex = torch.exp(logits - mx.index_select(0, index))
    den = torch.zeros(n, heads, dtype=logits.dtype, device=logits.device)
    den.index_add_(0, index, ex)
    return ex / den.index_select(0, index).clamp(min=1e-16)


class EdgeGATv2(nn.Module):
    """GATv2 attention whose messages carry edge features (Edge-GAT style), multi-head.

    For an edge ``s -> d`` with embedding ``e``: ``a = w^T LeakyReLU(W_s h_s + W_d h_d + W_e e)`` per
    head, ``alpha = softmax_d(a)``, message ``W_m [h_s, e]``; ``h_d' = LayerNorm(h_d + ELU(W_0 h_d +
    sum alpha * message))`` (heads concatenated).

    Shapes: ``h`` (N, C), ``edge_index`` (E, 2) as (source, destination), ``e`` (E, C) -> (N, C).
    """

    def __init__(self, channels: int, heads: int = 4):
        super().__init__()
        assert channels % heads == 0
        self.heads = heads
        self.head_dim = channels // heads
        self.w_src = nn.Linear(channels, channels, bias=False)
        self.w_dst = nn.Linear(channels, channels, bias=False)
        self.w_edge = nn.Linear(channels, channels, bias=False)
        self.att = nn.Parameter(torch.randn(heads, self.head_dim) / self.head_dim**0.5)
        self.w_msg = nn.Linear(2 * channels, channels)
        self.w_self = nn.Linear(channels, channels)
        self.norm = nn.LayerNorm(channels)
        self.act = nn.LeakyReLU(0.2)

    def forward(self, h: torch.Tensor, edge_index: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        n = h.shape[0]
        src = edge_index[:, 0]
        dst = edge_index[:, 1]
        hs = h.index_select(0, src)
        hd = h.index_select(0, dst)
        z = self.act(self.w_src(hs) + self.w_dst(hd) + self.w_edge(e)).view(-1, self.heads, self.head_dim)
        logits = (z * self.att.unsqueeze(0)).sum(-1)  # (E, heads)
        alpha = segment_softmax(logits, dst, n)
        msg = self.w_msg(torch.cat([hs, e], dim=1)).view(-1, self.heads, self.head_dim) * alpha.unsqueeze(-1)
        agg = torch.zeros(n, self.heads, self.head_dim, dtype=h.dtype, device=h.device)
        agg.index_add_(0, dst, msg)
        out = torch.nn.functional.elu(self.w_self(h) + agg.view(n, -1))
        return self.norm(h + out)


def rotation_from_6d(x: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt on the two columns (Zhou et al.); columns [b1, b2, b3]."""
    a1 = x[..., 0:3]
    a2 = x[..., 3:6]
    b1 = a1 / torch.linalg.vector_norm(a1, dim=-1, keepdim=True).clamp(min=1e-8)
    a2p = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2p / torch.linalg.vector_norm(a2p, dim=-1, keepdim=True).clamp(min=1e-8)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Axis-angle (..., 3) -> rotation matrices (..., 3, 3) (Rodrigues, safe at 0)."""
    theta = torch.linalg.vector_norm(w, dim=-1, keepdim=True)
    k = w / theta.clamp(min=1e-8)
    K = torch.zeros(w.shape[:-1] + (3, 3), dtype=w.dtype, device=w.device)
    K[..., 0, 1] = -k[..., 2]
    K[..., 0, 2] = k[..., 1]
    K[..., 1, 0] = k[..., 2]
    K[..., 1, 2] = -k[..., 0]
    K[..., 2, 0] = -k[..., 1]
    K[..., 2, 1] = k[..., 0]
    s = torch.sin(theta).unsqueeze(-1)
    c = torch.cos(theta).unsqueeze(-1)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(K.shape)
    return eye + s * K + (1.0 - c) * (K @ K)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Quaternions ``[w, x, y, z]`` (..., 4), normalised first, -> (..., 3, 3)."""
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp(min=1e-8)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r0 = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1)
    r1 = torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1)
    r2 = torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)
    return torch.stack([r0, r1, r2], -2)


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) -> quaternions ``[w, x, y, z]`` with ``w >= 0`` (differentiable a.e.)."""
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    w = 0.5 * torch.sqrt((1 + m00 + m11 + m22).clamp(min=1e-12))
    x = 0.5 * torch.sqrt((1 + m00 - m11 - m22).clamp(min=1e-12))
    y = 0.5 * torch.sqrt((1 - m00 + m11 - m22).clamp(min=1e-12))
    z = 0.5 * torch.sqrt((1 - m00 - m11 + m22).clamp(min=1e-12))
    x = torch.copysign(x, R[..., 2, 1] - R[..., 1, 2])
    y = torch.copysign(y, R[..., 0, 2] - R[..., 2, 0])
    z = torch.copysign(z, R[..., 1, 0] - R[..., 0, 1])
    q = torch.stack([w, x, y, z], -1)
    return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp(min=1e-8)


def rotation_angle(R: torch.Tensor) -> torch.Tensor:
    """Angle (radians) of rotation matrices (..., 3, 3), through atan2 (stable near 0 and pi)."""
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    v = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return torch.atan2(torch.linalg.vector_norm(v, dim=-1) / 2.0, (tr - 1.0) / 2.0)

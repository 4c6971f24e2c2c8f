"""Plain-torch building blocks against numpy references."""

import numpy as np
import pytest
import torch

from prago_cli.geometry.rotations import quat_to_matrix as np_quat_to_matrix
from prago_cli.geometry.rotations import so3_exp as np_so3_exp
from prago_cli.networks.layers import (
    EdgeGATv2, matrix_to_quat, quat_to_matrix, rotation_angle, rotation_from_6d, scatter_mean, segment_softmax, so3_exp,
)


def test_segment_softmax_sums_to_one_per_group():
    logits = torch.tensor([[1.0], [2.0], [3.0], [0.5]])
    index = torch.tensor([0, 0, 1, 1])
    a = segment_softmax(logits, index, 3)
    np.testing.assert_allclose(a[:2, 0].sum().item(), 1.0, rtol=1e-6)
    np.testing.assert_allclose(a[2:, 0].sum().item(), 1.0, rtol=1e-6)
    np.testing.assert_allclose(a[:2, 0].numpy(), np.exp([1, 2]) / np.exp([1, 2]).sum(), rtol=1e-6)


def test_scatter_mean_and_empty_groups():
    out = scatter_mean(torch.tensor([[1.0], [3.0], [5.0]]), torch.tensor([0, 0, 2]), 3)
    assert out[:, 0].tolist() == [2.0, 0.0, 5.0]


def test_rotation_helpers_match_numpy(rng):
    w = rng.normal(size=(20, 3))
    np.testing.assert_allclose(so3_exp(torch.from_numpy(w)).numpy(), np_so3_exp(w), atol=1e-10)
    q = rng.normal(size=(20, 4))
    R = quat_to_matrix(torch.from_numpy(q)).numpy()
    np.testing.assert_allclose(R, np_quat_to_matrix(q), atol=1e-10)
    back = quat_to_matrix(matrix_to_quat(torch.from_numpy(R))).numpy()
    np.testing.assert_allclose(back, R, atol=1e-8)
    assert torch.all(matrix_to_quat(torch.from_numpy(R))[:, 0] >= 0)


def test_rotation_angle_is_stable_near_pi():
    w = torch.tensor([[0.0, 0.0, np.pi - 1e-6], [0.0, 1e-7, 0.0]], dtype=torch.float64)
    ang = rotation_angle(so3_exp(w))
    np.testing.assert_allclose(ang.numpy(), [np.pi - 1e-6, 1e-7], atol=1e-9)


def test_6d_gives_rotations(rng):
    R = rotation_from_6d(torch.from_numpy(rng.normal(size=(10, 6))))
    I = R.transpose(1, 2) @ R
    np.testing.assert_allclose(I.numpy(), np.tile(np.eye(3), (10, 1, 1)), atol=1e-10)
    np.testing.assert_allclose(torch.linalg.det(R).numpy(), 1.0, atol=1e-10)
    np.testing.assert_allclose(rotation_from_6d(torch.tensor([1.0, 0, 0, 0, 1, 0])).numpy(), np.eye(3), atol=1e-7)


def test_edge_gat_scripts_and_is_permutation_equivariant():
    torch.manual_seed(0)
    layer = EdgeGATv2(16, heads=4).eval()
    scripted = torch.jit.script(layer)
    h = torch.randn(5, 16)
    ei = torch.tensor([[0, 1], [2, 1], [3, 4], [1, 0], [4, 3]])
    e = torch.randn(5, 16)
    out = layer(h, ei, e)
    torch.testing.assert_close(scripted(h, ei, e), out)
    perm = torch.tensor([2, 0, 4, 1, 3])  # relabel nodes: new index of old node k is perm[k]
    inv = torch.argsort(perm)
    out_p = layer(h[inv], perm[ei], e)
    torch.testing.assert_close(out_p[perm], out, atol=1e-5, rtol=1e-5)

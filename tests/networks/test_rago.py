"""The RAGO-style averaging network: contract, scripting, gauge-free loss, 200 cameras."""

import numpy as np
import torch

from prago_cli.networks.layers import so3_exp
from prago_cli.networks.rago import EDGE_DIM, RagoNet, rago_loss


def _graph(n=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    R = so3_exp(torch.randn(n, 3, generator=g))
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n) if (i + 2 * j) % 3 != 0]
    ei = torch.tensor(pairs + [(j, i) for i, j in pairs])
    rel = R[ei[:, 1]] @ R[ei[:, 0]].transpose(1, 2)
    return R, ei, rel


def test_contract_scripting_and_identity_start():
    torch.manual_seed(0)
    net = RagoNet(hidden=16).eval()
    R, ei, rel = _graph()
    feat = torch.rand(len(ei), EDGE_DIM)
    nodes, edges = net(ei, rel, feat, R, 3)
    assert nodes.shape == (3 * net.node_steps, 8, 3, 3) and edges.shape == (3 * net.edge_steps, len(ei), 3, 3)
    s_nodes, _ = torch.jit.script(net)(ei, rel, feat, R, 3)
    torch.testing.assert_close(s_nodes, nodes)
    # the output layers start near an identity update: a perfect start stays close to perfect
    assert rago_loss(nodes, edges, ei, rel).item() < 0.5


def test_loss_is_gauge_free():
    R, ei, rel = _graph()
    G = so3_exp(torch.tensor([[0.3, -1.0, 0.5]]))[0]
    nodes = torch.stack([R, R])
    edges = torch.stack([rel])
    a = rago_loss(nodes, edges, ei, rel)
    b = rago_loss(nodes @ G, edges, ei, rel)
    torch.testing.assert_close(a, b)
    assert a.item() < 1e-5


def test_runs_on_200_cameras():
    torch.manual_seed(0)
    n = 200
    R = so3_exp(torch.randn(n, 3))
    ei = torch.randint(0, n, (1500, 2))
    ei = ei[ei[:, 0] != ei[:, 1]]
    rel = R[ei[:, 1]] @ R[ei[:, 0]].transpose(1, 2)
    with torch.no_grad():
        nodes, _ = torch.jit.script(RagoNet().eval())(ei, rel, torch.rand(len(ei), EDGE_DIM), R, 2)
    assert torch.isfinite(nodes).all() and nodes.shape[1] == n

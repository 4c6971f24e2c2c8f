"""The refinement network: contract, scripting, and the meaning of its discrete corrections."""

import numpy as np
import torch

from prago_cli.geometry.rotations import angle_between, random_rotation
from prago_cli.networks.layers import quat_to_matrix
from prago_cli.networks.refine import DET_DIM, PAIR_DIM, RefineNet, refine_loss, twisted_pair


def _inputs(rng, N=6, P=9, M=40):
    pairs = np.array([(i, j) for i in range(N) for j in range(i + 1, N)])[:P]
    q = rng.normal(size=(P, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    t = rng.normal(size=(P, 3))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return [torch.rand(N, 3), torch.from_numpy(pairs), torch.from_numpy(np.c_[q, t]).float(), torch.rand(P, PAIR_DIM),
            torch.from_numpy(rng.integers(0, P, M)), torch.randn(M, DET_DIM), torch.randn(M, DET_DIM)]


def test_contract_and_scripting(rng):
    torch.manual_seed(0)
    net = RefineNet(hidden=32).eval()
    x = _inputs(rng)
    pose, logits = net(*x)
    assert pose.shape == (9, 7) and logits.shape == (9, 3)
    torch.testing.assert_close(torch.linalg.vector_norm(pose[:, :4], dim=1), torch.ones(9))
    torch.testing.assert_close(torch.linalg.vector_norm(pose[:, 4:], dim=1), torch.ones(9))
    s_pose, s_logits = torch.jit.script(net)(*x)
    torch.testing.assert_close(s_pose, pose)
    torch.testing.assert_close(s_logits, logits)


def test_zero_correction_keeps_the_input_and_twist_is_the_other_essential_decomposition(rng):
    net = RefineNet(hidden=32)
    R = torch.from_numpy(random_rotation(rng, 4)).float()
    t = torch.nn.functional.normalize(torch.randn(4, 3), dim=1)
    zero = torch.zeros(4, 3)
    keep = net.apply_correction(R, t, torch.zeros(4, 1, 1), torch.ones(4, 1), zero, zero)
    torch.testing.assert_close(quat_to_matrix(keep[:, :4]), R, atol=1e-5, rtol=0)
    torch.testing.assert_close(keep[:, 4:], t)
    flipped = net.apply_correction(R, t, torch.ones(4, 1, 1), -torch.ones(4, 1), zero, zero)
    Rt = quat_to_matrix(flipped[:, :4])
    # the twisted pair is 180 degrees away and has the same essential matrix up to sign
    ang = np.degrees(angle_between(Rt.double().numpy(), R.double().numpy()))
    np.testing.assert_allclose(ang, 180.0, atol=0.05)  # float32 angles near pi
    def skew(v):
        return torch.stack([torch.stack([torch.zeros(()), -v[2], v[1]]), torch.stack([v[2], torch.zeros(()), -v[0]]), torch.stack([-v[1], v[0], torch.zeros(())])])
    for k in range(4):
        E1, E2 = skew(t[k]) @ R[k], skew(t[k]) @ twisted_pair(R[k:k + 1], t[k:k + 1])[0]
        torch.testing.assert_close(E1, -E2, atol=1e-5, rtol=0)
    torch.testing.assert_close(flipped[:, 4:], -t)


def test_loss_trains_towards_the_ground_truth(rng):
    torch.manual_seed(0)
    net = RefineNet(hidden=32)
    x = _inputs(rng)
    gt = x[2].clone()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    first = None
    for _ in range(60):
        loss, l_ref, err_out, err_in = refine_loss(net, x, gt)
        first = float(l_ref.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(l_ref.detach()) < 0.5 * first  # learns to leave correct poses alone
    assert float(err_in.max()) < 1e-3


def test_keep_gate_returns_the_input_pose(rng):
    """With the keep logit positive, the output is the input pose exactly, whatever the corrections say."""
    torch.manual_seed(0)
    net = RefineNet(hidden=32).eval()
    x = _inputs(rng)
    with torch.no_grad():
        last = net.head.net[-1]
        last.bias[8] = 50.0  # keep
        last.bias[0:3] = 3.0  # a large rotation correction that would otherwise apply
        pose, logits = net(*x)
        assert bool((logits[:, 2] > 0).all())
        torch.testing.assert_close(pose, x[2])
        last.bias[8] = -50.0  # refine
        pose2, _ = net(*x)
    assert float((pose2 - x[2]).abs().max()) > 0.1

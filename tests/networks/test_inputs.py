"""Network inputs from geometry: the detection features tell the right essential decomposition."""

import numpy as np

from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import so3_exp
from prago_cli.networks.inputs import build_graph, detection_features, pair_features, pose_vector


def _scene(rng):
    R = so3_exp(np.array([0.05, 0.3, -0.02]))
    t = np.array([0.8, 0.1, 0.05])
    X = rng.uniform([-1, -1, 4], [1, 1, 6], (12, 3))
    u1 = X[:, :2] / X[:, 2:]
    X2 = X @ R.T + t
    u2 = X2[:, :2] / X2[:, 2:]
    return Rigid3(R, t / np.linalg.norm(t)), u1, u2


def test_depth_signs_are_positive_only_for_the_true_decomposition(rng):
    pose, u1, u2 = _scene(rng)
    f, W, H = 500.0, 640, 480
    b1 = np.c_[u1 * f + [W / 2, H / 2] - 10, u1 * f + [W / 2, H / 2] + 10]
    b2 = np.c_[u2 * f + [W / 2, H / 2] - 10, u2 * f + [W / 2, H / 2] + 10]
    feat = detection_features(pose, b1, b2, (W, H), (W, H), u1, u2, f)
    assert feat.shape == (12, 22)
    np.testing.assert_allclose(feat[:, 13], 0.0, atol=1e-6)  # exact centres: no epipolar residual
    signs = feat[:, 14:22].reshape(12, 4, 2)
    assert np.all(signs[:, 0] > 0)  # (R, t): in front of both cameras
    for k in (1, 2, 3):  # the other three decompositions put points behind a camera
        assert np.all(np.any(signs[:, k] < 0, axis=1))


def test_build_graph_layout(rng):
    pose, u1, u2 = _scene(rng)
    norm = lambda xy: (xy - [320, 240]) / 500.0  # noqa: E731
    boxes = [np.array([[100, 100, 200, 220], [300, 50, 400, 150.0]]), np.array([[110, 90, 210, 230], [320, 60, 410, 160.0]])]
    g = build_graph([(500.0, 640, 480)] * 2, [norm, norm], boxes, [(0, 1)], [pose], [np.array([[0, 0], [1, 1]])], [(80, 100, 2, 12.0)])
    assert g.node_x.shape == (2, 3) and np.allclose(g.node_x[0], [500 / 640, 480 / 640, 1.0])
    assert g.pair_pose.shape == (1, 7) and np.allclose(g.pair_pose[0], pose_vector(pose))
    assert g.det_pair.tolist() == [0, 0] and g.det_fwd.shape == (2, 22) and g.det_bwd.shape == (2, 22)
    np.testing.assert_allclose(g.det_fwd[:, 0:4], g.det_bwd[:, 4:8])  # the backward copy swaps the boxes
    np.testing.assert_allclose(g.pair_feat[0], pair_features(80, 100, 2, 12.0))

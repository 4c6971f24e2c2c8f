"""Statistics of graph files: known errors, box statistics, histograms."""

from __future__ import annotations

import numpy as np
import pytest

from prago_cli.errors import InputError
from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import random_rotation, so3_exp
from prago_cli.lab.posernet_json import PoserCamera, PoserEdge, PoserGraph, relative_from_c2w
from prago_cli.lab.synth.stats import GraphStats, box_statistics, graph_statistics, plot_histograms

K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])


def _graph(rng, errors_deg, flip_t=()):
    """A chain of len(errors_deg)+1 cameras; edge k's feature_5pt rotation is off by errors_deg[k]."""
    n = len(errors_deg) + 1
    cams = []
    for k in range(n):
        T = np.eye(4)
        T[:3, :3] = random_rotation(rng)
        T[:3, 3] = rng.uniform(-2, 2, 3)
        cams.append(PoserCamera(str(k), T, K.copy()))
    edges = []
    cov = np.zeros((n, n), dtype=np.int64)
    for k, err in enumerate(errors_deg):
        gt = relative_from_c2w(cams[k].world_from_cam, cams[k + 1].world_from_cam)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        t = gt.t / np.linalg.norm(gt.t) * (-1.0 if k in flip_t else 1.0)
        est = {} if err is None else {"feature_5pt": Rigid3(so3_exp(np.deg2rad(err) * axis) @ gt.R, t)}
        edges.append(PoserEdge(k, k + 1, np.array([[0, 0], [1, 1], [2, 2]]), gt, est,
                               status={"feature_5pt": "ok" if err is not None else "too_few_points"}))
        cov[k, k + 1] = cov[k + 1, k] = 1
    dets = [np.array([[0, 0, 100, 100], [50, 50, 150, 150], [0, 0, 320, 240]], float)] * n
    return PoserGraph(cams, dets, cov, edges, meta={"family": "office", "regime": "paper"})


def test_known_errors(rng):
    g1 = _graph(rng, [1.0, 2.0, 40.0, 170.0], flip_t=(1,))
    g2 = _graph(rng, [3.0, None])
    st = graph_statistics([g1, g2])
    s = st["sources"]["feature_5pt"]
    assert st["num_graphs"] == 2 and st["edges_per_graph"]["mean"] == 3.0
    assert s["num_edges"] == 5 and s["missing"] == 1 and s["missing_reasons"] == {"too_few_points": 1}
    assert s["rot_err_deg"]["median"] == pytest.approx(3.0, abs=1e-4)
    assert s["rot_share_above_30"] == pytest.approx(2 / 5) and s["rot_share_above_150"] == pytest.approx(1 / 5)
    assert s["trans_share_above_90"] == pytest.approx(1 / 5)  # the flipped translation (not folded)
    assert s["graph_mean_rot_err_deg_median"] == pytest.approx(np.median([(1 + 2 + 40 + 170) / 4, 3.0]), abs=1e-3)
    assert st["boxes_per_image"]["mean"] == 3.0 and st["matched_per_edge"]["mean"] == 3.0
    assert st["single_component_share"] == 1.0
    assert sum(s["rot_hist"]) == 5 and st["families"] == {"office": 2}


def test_convention_check_flags_inverted_estimates(rng):
    acc = GraphStats()
    for _ in range(4):
        g = _graph(rng, [2.0] * 6)
        for e in g.edges:
            p = e.estimates["feature_5pt"]
            e.estimates["feature_5pt"] = Rigid3(p.R.T, p.t)
        acc.add(g)
    with pytest.raises(InputError, match="better inverted"):
        acc.check_convention("x.json")


def test_box_statistics():
    boxes = [np.array([[0, 0, 64, 48], [0, 0, 32, 48], [320, 240, 640, 480]], float), np.zeros((0, 4))]
    st = box_statistics(boxes, [(640, 480), (640, 480)])
    assert st["count"]["mean"] == 1.5 and st["count"]["max"] == 3
    assert st["width_frac"]["max"] == pytest.approx(0.5)
    assert st["max_iou"]["max"] == pytest.approx(0.5)
    assert st["nested_share"] == pytest.approx(2 / 3)


def test_plot_histograms(tmp_path, rng):
    st = graph_statistics([_graph(rng, [1.0, 5.0, 100.0])])
    out = plot_histograms(st, tmp_path / "h.png")
    assert out.is_file() and out.stat().st_size > 1000

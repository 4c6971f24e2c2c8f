"""prago run's guard on the refinement network: a refined pose replaces the 5-point one only where its
rotation explains clearly more of the pair's putative matches."""

import numpy as np

from prago_cli.config import RunConfig
from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import so3_exp
from prago_cli.networks.guard import check_refined
from prago_cli.stages.two_view import normalise_keypoints
from prago_cli.types import BoxMatches, PairGeometry
from synthetic import look_at, pinhole_camera, project


def _two_views(rng):
    cam = pinhole_camera()
    X = rng.uniform([-2, 4, -1.5], [2, 7, 1.5], size=(400, 3))  # in front of cameras looking along +y
    p1 = look_at(np.array([0.0, 0.0, 0.0]), np.array([0.0, 5.0, 0.0]))
    p2 = look_at(np.array([1.0, 0.3, 0.2]), np.array([0.2, 5.0, 0.0]))
    uv1, _ = project(cam, p1, X)
    uv2, _ = project(cam, p2, X)
    uv1 += rng.normal(0, 0.3, uv1.shape)
    uv2 += rng.normal(0, 0.3, uv2.shape)

    rel = p2 * p1.inverse()
    t = rel.t / np.linalg.norm(rel.t)
    normalised = [normalise_keypoints(cam, uv1), normalise_keypoints(cam, uv2)]
    return cam, normalised, {(0, 1): np.c_[np.arange(400), np.arange(400)]}, Rigid3(rel.R, t)


def _pair(pose):
    return PairGeometry(0, 1, 400, BoxMatches(np.zeros((0, 2), int), np.zeros(0, int)), "ok", cam2_from_cam1=pose)


def test_a_worse_refinement_is_rejected_and_a_better_one_kept(rng):
    cam, normalised, matches, true = _two_views(rng)
    wrong = Rigid3(so3_exp(np.radians([0.0, 8.0, 3.0])) @ true.R, true.t)
    cfg = RunConfig()
    # refinement that moves a good pose away: rejected, the original object comes back
    before = {(0, 1): _pair(true)}
    out, rejected = check_refined(before, {(0, 1): _pair(wrong)}, matches, normalised, [cam, cam], cfg)
    assert rejected == 1 and out[(0, 1)] is before[(0, 1)]
    # refinement that fixes a wrong pose: kept
    after = {(0, 1): _pair(true)}
    out, rejected = check_refined({(0, 1): _pair(wrong)}, after, matches, normalised, [cam, cam], cfg)
    assert rejected == 0 and out[(0, 1)] is after[(0, 1)]
    # an unchanged pose is not re-scored
    same = {(0, 1): _pair(true)}
    out, rejected = check_refined(same, dict(same), matches, normalised, [cam, cam], cfg)
    assert rejected == 0 and out[(0, 1)] is same[(0, 1)]


def _graph_pairs(spec):
    """``{(i, j): inliers}`` -> PairGeometry per pair (status ok)."""
    out = {}
    for (i, j), n in spec.items():
        g = PairGeometry(i=i, j=j, num_matches=n + 10, box_matches=BoxMatches(np.zeros((3, 2), np.int64), np.full(3, 5, np.int64)), status="ok")
        g.num_inliers = n
        g.cam2_from_cam1 = Rigid3(np.eye(3), np.array([1.0, 0, 0]))
        out[(i, j)] = g
    return out


def test_consult_decision_needs_the_networks_only_where_strong_pairs_do_not_hold():
    from prago_cli.networks.guard import consult_decision, skip_networks
    from prago_cli.stages.view_graph import ViewGraphConfig, build_view_graph

    cfg = RunConfig()
    strong = cfg.view_graph.strong_min_inliers
    # a strong triangle plus camera 3 on two strong pairs: every image held
    held = _graph_pairs({(0, 1): 200, (1, 2): 200, (0, 2): 200, (2, 3): 100, (1, 3): 100})
    g = build_view_graph(4, held, cfg.view_graph)
    d = consult_decision(g, held, cfg)
    assert d == {"consult": False, "reason": "strong pairs hold every image", "weakly_held": []}
    # camera 3 on one strong pair only
    one = _graph_pairs({(0, 1): 200, (1, 2): 200, (0, 2): 200, (2, 3): 100})
    d = consult_decision(build_view_graph(4, one, cfg.view_graph), one, cfg)
    assert d["consult"] and d["weakly_held"] == [3]
    # a weak edge (under strong_min_inliers) joins two parts: the whole component needs them
    weak = _graph_pairs({(0, 1): 200, (1, 2): 200, (0, 2): 200, (3, 4): 200, (4, 5): 200, (3, 5): 200, (2, 3): strong - 5})
    g = build_view_graph(6, weak, ViewGraphConfig())
    assert g.weak_edges  # the bridge is a weak edge
    d = consult_decision(g, weak, cfg)
    assert d["consult"] and d["weakly_held"] == [0, 1, 2, 3, 4, 5]
    # settings: always, explicit requests, off
    assert consult_decision(build_view_graph(4, held, cfg.view_graph), held, cfg.replace(networks={"consult": "always"}))["consult"]
    assert consult_decision(g, weak, cfg.replace(networks={"refine": "on"}))["reason"] == "requested"
    off = cfg.replace(networks={"refine": "off"}, rotation={"method": "irls"})
    assert consult_decision(g, weak, off) == {"consult": False, "reason": "off", "weakly_held": []}
    # skipping resolves only the auto settings
    s = skip_networks(cfg.replace(rotation={"method": "glomap"}))
    assert s.networks.refine == "off" and s.rotation.method == "glomap"

"""End-to-end test of ``pipeline.reconstruct_component`` on a synthetic scene with exact ground truth.

Features, matches and boxes come from tests/synthetic.py; pairs go through the real box association
and 5-point stage (``two_view.estimate_pair``), then rotation averaging, BATA, point-based positioning
and triangulation run as ``prago run`` would run them. The poses are compared with the ground truth
after a similarity alignment.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from prago_cli.config import RunConfig
from prago_cli.evaluation import umeyama_sim3
from prago_cli.stages.features import match_all_pairs
from prago_cli.pipeline import _counts, _settle_probed_pairs, _Timer, reconstruct_component
from prago_cli.stages.two_view import TwoViewConfig, estimate_all_pairs, estimate_pair, normalise_keypoints
from prago_cli.stages.view_graph import ViewGraph, build_view_graph
from prago_cli.types import Evidence
from synthetic import align_rotations, direction_error_deg, make_boxes, make_features, make_scene, rotation_error_deg


@pytest.fixture(scope="module")
def inputs():
    rng = np.random.default_rng(77)
    scene = make_scene(rng, n_cams=8, n_points=600)
    sf = make_features(scene, rng, noise_px=0.5, outlier_frac=0.05, n_distractors=100)
    boxes, _ = make_boxes(scene, rng, instances=False)
    cfg = RunConfig()
    matches = match_all_pairs(sf.features, cfg.matching)
    pairs = {
        (i, j): estimate_pair(
            i, j, scene.camera, scene.camera, sf.features[i], sf.features[j], m, boxes[i], boxes[j],
            cfg.two_view, cfg.box_association, seed=cfg.seed,
        )
        for (i, j), m in matches.items()
    }
    normalised = [normalise_keypoints(scene.camera, f.keypoints) for f in sf.features]
    return scene, sf, boxes, matches, pairs, normalised


def _run(inputs, cfg: RunConfig, component=None, edges=None, attach=(), nets=None):
    scene, sf, _, matches, pairs, normalised = inputs
    graph = build_view_graph(scene.n_cams, pairs, cfg.view_graph)
    component = component or graph.components[0]
    edges = edges if edges is not None else graph.edges
    timer = _Timer(None)
    ev = Evidence(cameras=scene.cameras, boxes=[], features=sf.features, matches=matches, pairs=pairs, normalised=normalised)
    model = reconstruct_component(component, ViewGraph(edges=edges, components=[component], attach_edges=list(attach)), ev, cfg, timer, nets)
    return model, timer, graph


def _pose_errors(scene, model):
    ids = model.image_ids
    R_est = np.array([model.cam_from_world[k].R for k in ids])
    c_est = np.array([model.cam_from_world[k].centre() for k in ids])
    rot = align_rotations(R_est, scene.rotations[ids])
    s, R, t = umeyama_sim3(c_est, scene.centres[ids])
    pos = np.linalg.norm(s * c_est @ R.T + t - scene.centres[ids], axis=1) / scene.size
    return rot, pos, (s, R, t)


def test_inputs_are_sane(inputs):
    scene, sf, _, matches, pairs, _ = inputs
    assert all(g.status == "ok" for g in pairs.values())
    for (i, j), m in matches.items():
        assert sf.is_true_match(i, j, m).mean() > 0.85


def test_reconstruct_component_default_stages(inputs):
    scene, sf, _, _, pairs, _ = inputs
    cfg = RunConfig()
    model, timer, graph = _run(inputs, cfg)
    assert graph.components == [list(range(scene.n_cams))]
    assert model.image_ids == list(range(scene.n_cams))
    rot, pos, (s, R, t) = _pose_errors(scene, model)
    assert rot.max() < 0.5
    assert pos.max() < 0.02
    # 3D points: present, tracks of two or more views, close to the true points once aligned
    assert len(model.points_xyz) > 0.8 * len(scene.points)
    assert len(model.tracks) == len(model.points_xyz) == len(model.points_error) == len(model.points_rgb)
    assert all(len(tr) >= 2 for tr in model.tracks)
    assert np.all(model.points_error <= cfg.triangulation.max_reproj_error_px)
    X = s * model.points_xyz @ R.T + t
    pid = np.array([sf.point_ids[int(tr[0, 0])][int(tr[0, 1])] for tr in model.tracks])
    real = pid >= 0
    assert real.mean() > 0.95
    err = np.linalg.norm(X[real] - scene.points[pid[real]], axis=1)
    assert np.median(err) < 0.005 * scene.size
    # every observation of a track belongs to the same 3D point for nearly all tracks
    consistent = [len({int(sf.point_ids[int(a)][int(b)]) for a, b in tr}) == 1 for tr in model.tracks]
    assert np.mean(consistent) > 0.97
    # the stats and timings describe the run
    st = model.stats
    assert st["num_images"] == scene.n_cams and st["num_points3D"] == len(model.points_xyz)
    assert st["positioned_with_points"] is True
    assert st["weakly_constrained_images"] == []
    assert st["mean_track_length"] > 4
    assert 0 < st["mean_reprojection_error_px"] < 1.5
    assert {"rotation_averaging", "translation_averaging", "triangulation"} <= set(timer.timings)
    # the rotation-averaging edges: at least the view-graph edges, only verified pairs
    assert set(graph.edges) <= set(model.edges) <= {p for p, g in pairs.items() if g.status == "ok"}


def test_reconstruct_component_bata_only(inputs):
    scene = inputs[0]
    cfg = RunConfig().replace(positioning={"enabled": False}, triangulation={"reverify_all_pairs": False})
    model, _, _ = _run(inputs, cfg)
    rot, pos, _ = _pose_errors(scene, model)
    assert model.stats["positioned_with_points"] is False
    assert rot.max() < 0.5
    assert pos.max() < 0.02
    assert len(model.points_xyz) > 0.5 * len(scene.points)
    assert all(len(tr) >= 2 for tr in model.tracks)


def test_reconstruct_sub_component_with_glomap_rotations(inputs):
    scene = inputs[0]
    comp = [1, 2, 4, 6]
    cfg = RunConfig().replace(rotation={"method": "glomap"})
    graph = build_view_graph(scene.n_cams, inputs[4], cfg.view_graph)
    edges = [e for e in graph.edges if e[0] in comp and e[1] in comp]
    model, _, _ = _run(inputs, cfg, component=comp, edges=edges)
    assert model.image_ids == comp
    rot, pos, _ = _pose_errors(scene, model)
    assert rot.max() < 0.5
    assert pos.max() < 0.02
    # tracks only use the component's images
    assert all(set(tr[:, 0].tolist()) <= set(comp) for tr in model.tracks)


def test_weakly_connected_camera_is_placed_by_the_points(inputs):
    """Camera 7 is matched with camera 6 only: camera-camera directions fix it only along one ray, the
    point tracks (through camera 6 to the others) fix it fully."""
    scene, sf, boxes, matches, pairs, normalised = inputs
    weak = dict(pairs)
    for k in range(6):
        g = copy.copy(pairs[(k, 7)])
        g.status = "few_matches"
        weak[(k, 7)] = g
    few = {p: m for p, m in matches.items() if not (p[1] == 7 and p[0] < 6)}
    data = (scene, sf, boxes, few, weak, normalised)
    model, _, graph = _run(data, RunConfig())
    assert graph.components == [list(range(scene.n_cams))]
    assert model.stats["weakly_constrained_images"] == [7]
    assert model.stats["positioned_with_points"] is True
    rot, pos, _ = _pose_errors(scene, model)
    assert rot.max() < 0.5
    assert pos.max() < 0.02


def test_two_image_component(inputs):
    scene = inputs[0]
    model, _, _ = _run(inputs, RunConfig(), component=[0, 3], edges=[(0, 3)])
    assert model.image_ids == [0, 3]
    assert model.stats["positioned_with_points"] is False
    assert sorted(model.stats["weakly_constrained_images"]) == [0, 3]
    est = model.cam_from_world[3] * model.cam_from_world[0].inverse()
    gt = scene.relative(0, 3)
    assert rotation_error_deg(est.R, gt.R) < 0.5
    assert direction_error_deg(est.t, gt.t) < 1.0
    assert len(model.points_xyz) > 0.5 * len(scene.common(0, 3))
    assert all(len(tr) == 2 for tr in model.tracks)


def test_parts_held_by_attach_pairs_are_placed_by_the_averaging_network(inputs):
    """Two halves of the scene joined only by attach-tier pairs: the averaging network places the halves and
    IRLS's rotations stay within each half; with ``arrange_parts`` off the matches-explained guard decides."""
    from prago_cli.networks.weights import load_modules

    scene, _, _, _, pairs, _ = inputs
    nets = load_modules(None)
    cfg = RunConfig().replace(rotation={"method": "prago"})
    graph = build_view_graph(scene.n_cams, pairs, cfg.view_graph)
    assert graph.components[0] == list(range(8))
    halves = (set(range(4)), set(range(4, 8)))
    cut = [e for e in graph.edges if (e[0] in halves[0]) != (e[1] in halves[0])]
    assert cut and len(cut) < len(graph.edges)

    irls, _, _ = _run(inputs, RunConfig().replace(rotation={"method": "irls"}), attach=cut)
    model, _, _ = _run(inputs, cfg, attach=cut, nets=nets)
    assert model.stats["rotation_network"]["rule"] == "parts" and model.stats["rotation_network"]["parts"] == 2
    R = {k: model.cam_from_world[k].R for k in model.image_ids}
    R_irls = {k: irls.cam_from_world[k].R for k in irls.image_ids}
    for half in halves:
        for i in half:
            for j in half:
                assert np.allclose(R[j] @ R[i].T, R_irls[j] @ R_irls[i].T, atol=1e-9)
    rot, _, _ = _pose_errors(scene, model)
    assert np.max(rot) < 5.0  # the network's arrangement of two good halves is a good one
    guarded, _, _ = _run(inputs, cfg.replace(networks={"arrange_parts": False}), attach=cut, nets=nets)
    assert guarded.stats["rotation_network"]["rule"] == "matches"


def test_probed_pairs_between_parts_get_the_full_run():
    """Strong pairs hold {0, 1, 2} and {3, 4} together; the unrelated pairs (0, 2) inside a part and (2, 3)
    between the parts are probed; only (2, 3), which the weak tiers could use, gets the full USAC run."""
    rng = np.random.default_rng(101)
    scene = make_scene(rng, n_cams=6, n_points=600)
    sf = make_features(scene, rng, noise_px=0.5, n_distractors=40)
    boxes, _ = make_boxes(scene, rng, instances=True)
    matches = {p: sf.gt_matches(*p) for p in [(0, 1), (1, 2), (3, 4)]}
    matches[(0, 2)] = sf.unrelated_matches(0, 2, 40, seed=5)
    matches[(2, 3)] = sf.unrelated_matches(2, 3, 40, seed=6)
    cfg = RunConfig()
    active = [0, 1, 2, 3, 4]
    pairs = estimate_all_pairs(scene.cameras, sf.features, matches, boxes, cfg.two_view, cfg.box_association, seed=cfg.seed)
    assert pairs[(0, 2)].probe_only and pairs[(2, 3)].probe_only
    settled = _settle_probed_pairs(scene.cameras, sf.features, matches, boxes, pairs, active, cfg, None)
    assert list(settled) == list(pairs)
    assert settled[(0, 2)] is pairs[(0, 2)] and settled[(0, 1)] is pairs[(0, 1)]
    full = estimate_all_pairs(scene.cameras, sf.features, {(2, 3): matches[(2, 3)]}, boxes,
                              TwoViewConfig(probe_confidence=0.0), cfg.box_association, seed=cfg.seed)[(2, 3)]
    assert not settled[(2, 3)].probe_only
    assert settled[(2, 3)].num_inliers == full.num_inliers
    graph = build_view_graph(6, settled, cfg.view_graph, active=active)
    assert _counts([None] * 6, active, sf.features, matches, settled, graph)["num_pairs_probe_only"] == 1  # (0, 2)
    np.testing.assert_array_equal(settled[(2, 3)].inlier_matches, full.inlier_matches)


def test_clean_tracks_bring_a_replaced_pose_into_the_initial_frame():
    """``--clean-tracks`` writes prago's own poses; a camera that re-registration placed again in the adjusted model
    is brought into the initial model's frame by the similarity of the other cameras' centres (``_into_frame``)."""
    from prago_cli.geometry.rigid import Rigid3
    from prago_cli.geometry.rotations import so3_exp
    from prago_cli.pipeline import _into_frame

    rng = np.random.default_rng(5)
    scene = make_scene(rng, n_cams=6, n_points=50)
    initial = {k: scene.cam_from_world[k] for k in range(6)}
    # the adjusted world: X_adj = s R X_init + t, so cam_from_world_adj = (Rc R^T, s tc - Rc R^T t) up to the camera's scale s
    s, R, t = 2.5, so3_exp(np.array([0.2, -0.4, 0.3])), np.array([1.0, -2.0, 0.5])
    adjusted = {k: Rigid3(p.R @ R.T, s * p.t - p.R @ R.T @ t) for k, p in initial.items()}
    back = _into_frame(adjusted, {k: p for k, p in initial.items() if k != 4} | {4: Rigid3.identity()}, [4])
    assert list(back) == [4]
    assert np.allclose(back[4].R, initial[4].R, atol=1e-9)
    assert np.allclose(back[4].centre(), initial[4].centre(), atol=1e-9)
    assert _into_frame(adjusted, {0: initial[0], 1: initial[1], 4: initial[4]}, [4]) == {}  # two cameras fix no frame

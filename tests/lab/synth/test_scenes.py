"""Simulated scenes: families, objects, texture, trajectories, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from prago_cli.lab.synth.scenes import (
    FAMILIES,
    FAMILY_NAMES,
    GROUP,
    OBJECT,
    PART,
    STUFF,
    SceneParams,
    look_at_world_from_cam,
    make_scene,
)


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_every_family_builds_a_plausible_room(family):
    rng = np.random.default_rng(3)
    s = make_scene(family, rng, SceneParams(num_trajectories=2))
    spec = FAMILIES[family]
    assert spec.room_x[0] <= s.room[0] <= spec.room_x[1] and spec.room_y[0] <= s.room[1] <= spec.room_y[1]
    real = np.isin(s.kind, (OBJECT,)) | (s.objectness > 0) & ~np.isin(s.kind, (PART, GROUP, STUFF))
    assert 10 <= real.sum() <= 80
    c = s.corners()
    assert c.shape == (s.num_entities, 8, 3)
    inside = (c[..., 0] > -0.05) & (c[..., 0] < s.room[0] + 0.05) & (c[..., 1] > -0.05) & (c[..., 1] < s.room[1] + 0.05)
    assert inside.mean() > 0.95  # everything stays in the room
    assert len(s.point_xyz) > 100 and np.allclose(np.linalg.norm(s.point_normal, axis=1), 1.0)
    assert len(s.trajectories) == 2
    poses = s.trajectories[0].poses(np.linspace(0, s.trajectories[0].duration, 5))
    assert poses.shape == (5, 4, 4)
    for T in poses:
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9) and np.linalg.det(T[:3, :3]) > 0
        assert -0.5 < T[2, 3] < s.room[2] + 0.1


def test_stairs_have_strong_height_changes():
    heights = []
    for seed in range(4):
        s = make_scene("stairs", np.random.default_rng(seed), SceneParams(num_trajectories=3))
        for tr in s.trajectories:
            heights += list(tr.poses(np.linspace(0, tr.duration, 20))[:, 2, 3])
    office = []
    for seed in range(4):
        s = make_scene("office", np.random.default_rng(seed), SceneParams(num_trajectories=3))
        for tr in s.trajectories:
            office += list(tr.poses(np.linspace(0, tr.duration, 20))[:, 2, 3])
    assert np.ptp(heights) > 1.5 > np.ptp(office)


def test_look_alikes_share_their_texture_pattern():
    s = make_scene("tabletop", np.random.default_rng(5), SceneParams(cluster_scale=2.0, num_trajectories=1))
    clusters = [c for c in np.unique(s.cluster[s.cluster >= 0]) if (s.cluster == c).sum() >= 2]
    assert clusters
    members = np.flatnonzero(s.cluster == clusters[0])
    counts = s.entity_points[members, 1]
    assert len(set(counts.tolist())) == 1  # one pattern, instantiated on every member
    a, b = members[:2]
    pa = s.point_local[s.entity_points[a, 0]:s.entity_points[a, 0] + counts[0]]
    pb = s.point_local[s.entity_points[b, 0]:s.entity_points[b, 0] + counts[0]]
    assert np.array_equal(pa, pb)


def test_deterministic_under_the_generator():
    a = make_scene("kitchen", np.random.default_rng(11))
    b = make_scene("kitchen", np.random.default_rng(11))
    assert np.array_equal(a.centre, b.centre) and np.array_equal(a.point_xyz, b.point_xyz)
    assert np.array_equal(a.trajectories[0].key_pos, b.trajectories[0].key_pos)


def test_look_at_uses_opencv_axes():
    T = look_at_world_from_cam(np.array([0.0, 0.0, 1.5]), np.array([0.0, 2.0, 1.5]))
    assert np.allclose(T[:3, 2], [0, 1, 0])  # z forward
    assert np.allclose(T[:3, 1], [0, 0, -1])  # y down
    assert np.allclose(T[:3, 0], [1, 0, 0])  # x right


def test_unknown_family():
    with pytest.raises(ValueError, match="unknown scene family"):
        make_scene("garage", np.random.default_rng(0))

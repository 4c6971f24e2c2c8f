"""Pair selection: exhaustive, sequential, retrieval (connected, finds the true neighbours), pairs files."""

from __future__ import annotations

from itertools import combinations
from pathlib import Path

import numpy as np
import pytest

from prago_cli.errors import InputError
from prago_cli.stages.pairs import PairsConfig, global_descriptors, read_pairs_file, retrieval_pairs, select_pairs
from prago_cli.types import ImageFeatures, ImageInfo


def _images(n):
    return [ImageInfo(path=Path(f"/x/{k:03d}.jpg"), name=f"{k:03d}.jpg", width=640, height=480) for k in range(n)]


def _features(desc):
    n = len(desc)
    return ImageFeatures(np.zeros((n, 2)), desc.astype(np.float32), np.ones(n, np.float32), np.zeros(n, np.float32),
                         np.zeros((n, 3), np.uint8))


def _scene(n_images, seed=0):
    """Images along a path over a 'world' of 2,000 unit descriptors: image k sees the descriptors of a window
    around 40 k (with noise), so images close on the path share what they see."""
    rng = np.random.default_rng(seed)
    world = rng.normal(size=(40 * n_images + 400, 128))
    world /= np.linalg.norm(world, axis=1, keepdims=True)
    feats = []
    for k in range(n_images):
        idx = rng.choice(np.arange(40 * k, 40 * k + 400), 300, replace=False)
        d = world[idx] + rng.normal(0, 0.05, (300, 128))
        feats.append(_features(d / np.linalg.norm(d, axis=1, keepdims=True)))
    return feats


def test_exhaustive_and_sequential():
    ims = _images(6)
    feats = _scene(6)
    pairs, rep = select_pairs(ims, list(range(6)), feats, PairsConfig(method="exhaustive"))
    assert pairs == list(combinations(range(6), 2)) and rep["num_exhaustive"] == 15
    pairs, _ = select_pairs(ims, list(range(6)), feats, PairsConfig(method="sequential", sequential_overlap=2))
    assert pairs == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (2, 4), (3, 4), (3, 5), (4, 5)]


def test_auto_switches_to_retrieval_above_the_limit():
    ims, feats = _images(12), _scene(12)
    _, rep = select_pairs(ims, list(range(12)), feats, PairsConfig(exhaustive_max_images=12))
    assert rep["method"] == "exhaustive"
    pairs, rep = select_pairs(ims, list(range(12)), feats, PairsConfig(exhaustive_max_images=11, num_neighbours=3))
    assert rep["method"] == "retrieval" and len(pairs) < 66


def test_retrieval_finds_the_neighbours_and_connects_every_image():
    n = 30
    feats = _scene(n)
    desc = global_descriptors(feats, PairsConfig(), seed=0)
    assert np.allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
    pairs = retrieval_pairs(desc, 2)
    # each image's two most similar are its neighbours on the path (images 2 steps apart share 80 % of the view)
    near = sum(1 for i, j in pairs if j - i <= 2)
    assert near >= 0.95 * len(pairs)
    from prago_cli.stages.view_graph import connected_components

    assert len(connected_components(n, pairs)) == 1
    # deterministic under the seed
    assert np.array_equal(desc, global_descriptors(feats, PairsConfig(), seed=0))


def test_retrieval_joins_two_unrelated_groups():
    a, b = _scene(8, seed=1), _scene(8, seed=2)  # two scenes that share nothing
    desc = global_descriptors(a + b, PairsConfig(vocabulary_size=16))
    pairs = retrieval_pairs(desc, 3)
    from prago_cli.stages.view_graph import connected_components

    assert len(connected_components(16, pairs)) == 1  # the spanning tree's edge joins them
    assert sum(1 for i, j in pairs if (i < 8) != (j < 8)) >= 1


def test_pairs_file(tmp_path):
    ims = _images(5)
    f = tmp_path / "pairs.txt"
    f.write_text("# comment\n001.jpg 000.jpg\n\n000.jpg 001.jpg\n003.jpg 004.jpg extra\n")
    assert read_pairs_file(f, ims) == [(0, 1), (3, 4)]
    pairs, rep = select_pairs(ims, [0, 1, 2, 3], _scene(5), PairsConfig(method="file", file=str(f)))
    assert pairs == [(0, 1)] and rep["method"] == "file"  # 4 has no boxes: its pair is dropped
    for text, what in (("000.jpg\n", "line 1: expected two"), ("000.jpg 009.jpg\n", "no image '009.jpg'"),
                       ("002.jpg 002.jpg\n", "with itself"), ("# nothing\n", "no pairs")):
        f.write_text(text)
        with pytest.raises(InputError, match=what):
            read_pairs_file(f, ims)

"""Stage 1b: which image pairs are matched.

``exhaustive``: every pair (the cost of matching and two-view geometry grows with the square of the images).
``retrieval``: for every image its ``num_neighbours`` most similar images by a global descriptor aggregated from
the run's own local features (VLAD: Jegou et al., CVPR 2010, over a vocabulary of RootSIFT descriptors clustered
on this run's images, so nothing is downloaded), plus the edges of the similarity graph's maximum spanning tree, so
that the pairs always join every image into one graph. ``sequential``: each image with the next
``sequential_overlap`` in name order (video). ``file``: the pairs of a COLMAP ``match_pairs`` file (one
``name1 name2`` a line, names relative to the images folder). ``auto``: exhaustive up to
``exhaustive_max_images`` images, retrieval above.

Entry point: :func:`select_pairs`; :func:`read_pairs_file` reads a pairs file, :func:`global_descriptors` the
retrieval's descriptors.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations
from pathlib import Path

import numpy as np

from prago_cli.errors import InputError
from prago_cli.types import ImageFeatures, ImageInfo, StrChoice


class PairsMethod(StrChoice):
    AUTO = "auto"  # exhaustive up to exhaustive_max_images images, retrieval above
    EXHAUSTIVE = "exhaustive"
    RETRIEVAL = "retrieval"
    SEQUENTIAL = "sequential"
    FILE = "file"  # PairsConfig.file


@dataclass(frozen=True)
class PairsConfig:
    method: PairsMethod = PairsMethod.AUTO  # auto | exhaustive | retrieval | sequential | file (--pairs FILE)
    file: str | None = None  # a COLMAP match_pairs file (method file)
    # auto: every pair up to this many images (435 pairs at 30, 1,225 at 50), retrieval above
    exhaustive_max_images: int = 50
    num_neighbours: int = 20  # retrieval: the most similar images matched with each image
    sequential_overlap: int = 10  # sequential: each image with the next this many
    vocabulary_size: int = 64  # retrieval: VLAD clusters
    vocabulary_samples: int = 200  # retrieval: descriptors per image (the strongest) that the vocabulary is clustered from
    kmeans_iters: int = 15  # retrieval: Lloyd iterations

    def __post_init__(self) -> None:
        if min(self.exhaustive_max_images, self.num_neighbours, self.sequential_overlap, self.vocabulary_size,
               self.vocabulary_samples, self.kmeans_iters) < 1:
            raise ValueError("pairs: every count must be at least 1")


def read_pairs_file(path: Path, images: list[ImageInfo]) -> list[tuple[int, int]]:
    """Image-index pairs ``(i, j)``, ``i < j``, of a COLMAP ``match_pairs`` file: one ``name1 name2`` a line (names
    as in the images folder, relative to it), blank lines and ``#`` comments skipped, duplicates and both orders
    merged. Raises :class:`InputError` for an unreadable file, a line without two names, an unknown name or an
    image paired with itself, naming the file and the line."""
    index = {im.name: k for k, im in enumerate(images)}
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read the pairs file ({type(err).__name__})", path=path) from None
    out: set[tuple[int, int]] = set()
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 2:
            raise InputError(f"line {lineno}: expected two image names, got {line!r}", path=path)
        a, b = parts[0], parts[1]
        for name in (a, b):
            if name not in index:
                raise InputError(f"line {lineno}: no image {name!r} in the images folder", path=path)
        if a == b:
            raise InputError(f"line {lineno}: image {a!r} paired with itself", path=path)
        i, j = sorted((index[a], index[b]))
        out.add((i, j))
    if not out:
        raise InputError("the pairs file lists no pairs", path=path)
    return sorted(out)


def _kmeans(x: np.ndarray, k: int, iters: int, seed: int) -> np.ndarray:
    """(k, D) unit centroids of unit rows ``x`` (spherical k-means, k-means++ start, deterministic under ``seed``)."""
    rng = np.random.default_rng(seed)
    k = min(k, len(x))
    centres = np.empty((k, x.shape[1]), dtype=np.float32)
    centres[0] = x[rng.integers(len(x))]
    d2 = np.maximum(2.0 - 2.0 * (x @ centres[0]), 0.0)
    for c in range(1, k):
        p = d2 / d2.sum() if d2.sum() > 0 else np.full(len(x), 1.0 / len(x))
        centres[c] = x[rng.choice(len(x), p=p)]
        d2 = np.minimum(d2, np.maximum(2.0 - 2.0 * (x @ centres[c]), 0.0))
    for _ in range(iters):
        assign = np.argmax(x @ centres.T, axis=1)
        sums = np.zeros_like(centres)
        np.add.at(sums, assign, x)
        norms = np.linalg.norm(sums, axis=1, keepdims=True)
        empty = norms[:, 0] == 0
        centres = np.where(empty[:, None], centres, sums / np.maximum(norms, 1e-12)).astype(np.float32)
    return centres


def global_descriptors(features: list[ImageFeatures], cfg: PairsConfig = PairsConfig(), seed: int = 0) -> np.ndarray:
    """(n, vocabulary_size * 128) unit VLAD descriptors of the images' RootSIFT features.

    The vocabulary: spherical k-means over each image's ``vocabulary_samples`` strongest descriptors (by detector
    response; the first ones where responses are missing). Per image, the residuals of its descriptors to their
    nearest centre summed per centre, each centre's sum L2-normalised (intra-normalisation), then signed square
    roots and a global L2 normalisation. An image without features gets a zero descriptor."""
    samples = []
    for f in features:
        if len(f) == 0:
            continue
        order = np.argsort(-f.responses, kind="stable") if len(f.responses) == len(f) else np.arange(len(f))
        samples.append(f.descriptors[order[: cfg.vocabulary_samples]])
    dim = features[0].descriptors.shape[1] if features else 128
    if not samples:
        return np.zeros((len(features), cfg.vocabulary_size * dim), np.float32)
    centres = _kmeans(np.concatenate(samples).astype(np.float32), cfg.vocabulary_size, cfg.kmeans_iters, seed)
    k = len(centres)
    out = np.zeros((len(features), cfg.vocabulary_size * dim), np.float32)
    for n, f in enumerate(features):
        if len(f) == 0:
            continue
        d = f.descriptors.astype(np.float32)
        assign = np.argmax(d @ centres.T, axis=1)
        v = np.zeros((k, dim), np.float32)
        np.add.at(v, assign, d - centres[assign])
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
        v = np.sign(v) * np.sqrt(np.abs(v))
        flat = v.reshape(-1)
        out[n, : flat.size] = flat / max(float(np.linalg.norm(flat)), 1e-12)
    return out


def _maximum_spanning_edges(sim: np.ndarray) -> list[tuple[int, int]]:
    """Edges of a maximum spanning tree (forest, where similarities are missing) of the complete graph ``sim``."""
    from scipy.sparse.csgraph import minimum_spanning_tree

    n = len(sim)
    cost = (sim.max() - sim + 1.0) * (1 - np.eye(n))  # all off-diagonal entries > 0: every pair is an edge
    tree = minimum_spanning_tree(cost).tocoo()
    return [(int(min(a, b)), int(max(a, b))) for a, b in zip(tree.row, tree.col)]


def retrieval_pairs(descriptors: np.ndarray, num_neighbours: int) -> list[tuple[int, int]]:
    """For each image its ``num_neighbours`` most similar (cosine of the global descriptors; ties by index), plus
    the maximum spanning tree of the similarities, so the pairs join every image. Sorted ``(i, j)``, ``i < j``."""
    n = len(descriptors)
    sim = descriptors @ descriptors.T
    np.fill_diagonal(sim, -np.inf)
    k = min(num_neighbours, n - 1)
    out: set[tuple[int, int]] = set()
    for i in range(n):
        order = np.lexsort((np.arange(n), -sim[i]))[:k]
        out.update((min(i, int(j)), max(i, int(j))) for j in order)
    np.fill_diagonal(sim, 0.0)
    out.update(_maximum_spanning_edges(sim))
    return sorted(out)


def select_pairs(
    images: list[ImageInfo], active: list[int], features: list[ImageFeatures], cfg: PairsConfig = PairsConfig(), seed: int = 0
) -> tuple[list[tuple[int, int]], dict]:
    """The pairs of ``active`` image indices to match, and a report (``method`` as resolved, ``num_pairs``,
    ``num_exhaustive``: what every pair would be).

    ``features``: per image (indexed as ``images``), used by retrieval. A pairs file's pairs of images outside
    ``active`` (no boxes) are dropped."""
    n = len(active)
    method = cfg.method
    if method == "auto":
        method = PairsMethod.EXHAUSTIVE if n <= cfg.exhaustive_max_images else PairsMethod.RETRIEVAL
    if method == "exhaustive" or n <= 2:
        pairs = list(combinations(active, 2))
    elif method == "sequential":
        order = sorted(active, key=lambda k: images[k].name)
        pairs = [tuple(sorted((order[a], order[b]))) for a in range(n) for b in range(a + 1, min(n, a + 1 + cfg.sequential_overlap))]
    elif method == "retrieval":
        desc = global_descriptors([features[k] for k in active], cfg, seed)
        pairs = [(active[a], active[b]) for a, b in retrieval_pairs(desc, cfg.num_neighbours)]
    elif method == "file":
        if not cfg.file:
            raise InputError("pairs method 'file' needs a pairs file (--pairs FILE)")
        on = set(active)
        pairs = [p for p in read_pairs_file(Path(cfg.file), images) if p[0] in on and p[1] in on]
    else:
        raise ValueError(f"unknown pairs method {cfg.method!r} (auto | exhaustive | retrieval | sequential | file)")
    pairs = sorted(set(pairs))
    return pairs, {"method": str(method), "num_pairs": len(pairs), "num_exhaustive": n * (n - 1) // 2}

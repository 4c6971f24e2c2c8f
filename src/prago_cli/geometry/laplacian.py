"""Weighted graph Laplacians with a fixed sparsity pattern, for the averaging stages' repeated solves.

``x_j - x_i = r_e`` least-squares problems over a graph (rotation averaging's tangent updates, BATA's centre
updates) have normal equations ``L x = b`` with ``L`` the weighted Laplacian of the graph, one camera held fixed
for the gauge. The pattern never changes between iterations, only the weights: :class:`SparseLaplacian` maps edge
weights into a ready CSC matrix with one ``bincount`` and factorises it with SuperLU, with no per-iteration
sparse construction (which costs more than the factorisation on graphs of a few hundred cameras).
:func:`block_laplacian` builds the 3n x 3n form with a 3 x 3 block per edge (BATA's Levenberg-Marquardt steps, the
LUD start).
"""

from __future__ import annotations

import numpy as np


class SparseLaplacian:
    """The reduced Laplacian (row and column ``ref`` removed) of ``edges`` on ``n`` nodes, for any edge weights."""

    def __init__(self, n: int, edges: np.ndarray, ref: int):
        from scipy.sparse import csc_matrix

        edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        self.n, self.ref = n, ref
        keep = np.arange(n) != ref
        self.index = np.cumsum(keep) - 1  # node -> row of the reduced matrix (ref: unused)
        i, j = edges[:, 0], edges[:, 1]
        E = len(edges)
        # entries: (i,i) +w, (j,j) +w, (i,j) -w, (j,i) -w, and the diagonal for the ridge; drop those on ref
        rows = np.r_[i, j, i, j, np.flatnonzero(keep)]
        cols = np.r_[i, j, j, i, np.flatnonzero(keep)]
        sign = np.r_[np.ones(2 * E), -np.ones(2 * E), np.zeros(int(keep.sum()))]
        src = np.r_[np.arange(E), np.arange(E), np.arange(E), np.arange(E), np.full(int(keep.sum()), -1)]
        ok = keep[rows] & keep[cols]
        rows, cols, sign, src = self.index[rows[ok]], self.index[cols[ok]], sign[ok], src[ok]
        m = n - 1
        pattern = csc_matrix((np.arange(1, len(rows) + 1, dtype=float), (rows, cols)), shape=(m, m))
        pattern.sum_duplicates()
        # which stored value each entry adds into (the pattern's data numbered the entries; duplicates summed
        # their numbers, so rebuild the map from coordinates instead)
        order = np.lexsort((rows, cols))
        key = cols[order] * m + rows[order]
        uniq, slot = np.unique(key, return_inverse=True)
        self._slot = np.empty(len(rows), dtype=np.int64)
        self._slot[order] = slot
        self._sign, self._src = sign, src
        self._diag_slot = self._slot[src < 0]
        self._matrix = csc_matrix((np.zeros(len(uniq)), pattern.indices, pattern.indptr), shape=(m, m))
        self._nnz = len(uniq)

    def matrix(self, weights: np.ndarray, ridge: float = 0.0):
        """The reduced Laplacian for edge ``weights`` (E,), plus ``ridge`` on the diagonal (CSC)."""
        w = np.asarray(weights, dtype=np.float64)
        vals = np.where(self._src >= 0, self._sign * w[np.maximum(self._src, 0)], 0.0)
        data = np.bincount(self._slot, weights=vals, minlength=self._nnz)
        data[self._diag_slot] += ridge
        out = self._matrix.copy()
        out.data = data
        return out

    def solve(self, weights: np.ndarray, rhs: np.ndarray, ridge: float = 0.0) -> np.ndarray:
        """``x`` (n, k) with ``x[ref] = 0`` solving the reduced system for node right-hand sides ``rhs`` (n, k)."""
        from scipy.sparse.linalg import splu

        keep = np.arange(self.n) != self.ref
        x = np.zeros((self.n,) + rhs.shape[1:])
        x[keep] = splu(self.matrix(weights, ridge)).solve(np.ascontiguousarray(rhs[keep]))
        return x


def block_laplacian(n: int, edges: np.ndarray, blocks: np.ndarray):
    """(3n, 3n) CSC matrix ``sum_e [[B_e, -B_e], [-B_e, B_e]]`` on the rows and columns of cameras ``(i, j)``: the
    normal equations of residuals ``G_e (c_i - c_j)`` with ``B_e = G_e^T G_e`` (E, 3, 3). Built in time linear in
    the edges."""
    from scipy.sparse import coo_matrix

    i, j = edges[:, 0], edges[:, 1]
    a = np.arange(3)
    rr, cc = np.meshgrid(a, a, indexing="ij")  # (3, 3): the block's row and column offsets
    rows, cols, vals = [], [], []
    for p, q, sign in ((i, i, 1.0), (j, j, 1.0), (i, j, -1.0), (j, i, -1.0)):
        rows.append((3 * p[:, None, None] + rr[None]).ravel())
        cols.append((3 * q[:, None, None] + cc[None]).ravel())
        vals.append((sign * blocks).ravel())
    return coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * n, 3 * n)).tocsc()

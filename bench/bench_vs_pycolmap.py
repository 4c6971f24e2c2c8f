"""Each hand-written piece of prago against its library counterpart (pycolmap 4.2.1, scipy): accuracy and time.

    python bench/bench_vs_pycolmap.py [--sets tum_fr3_office strecha_fountain] [--limit N] [--json FILE]

Prints one markdown table (one row per piece and data set, a few rows where the library has variants) and
the pycolmap API facts the run checked. Pieces 1-3 use synthetic inputs; 4-7 the real pairs and view graphs
of the seeded 8-image subsets of ``../shared/data`` (``subsets.json``; ``--limit N``: the first N subsets
of each set), built in this process from prago's own stages exactly as ``prago run --features sift
--no-refine --rotation-averaging irls`` builds them (SIFT features and matches, box association, 5-point
pairs, view graph, the largest component), with the known intrinsics of each set's ``gt/``.
Both sides of a row get the same inputs; times are wall time in this process (2-core machine shared with
other jobs: indicative), best of 3 for the synthetic rows.

Rows:

1. **Sim(3) alignment**: ``prago_cli.evaluation.umeyama_sim3`` as it was (the frozen copy
   ``_umeyama_reference``; the package's current function is compared with it in the same cell) against ``pycolmap.estimate_sim3d`` on 200 random cases (3-100 points, scale
   0.1-10, every other case with noise, 20 cases coplanar). Accuracy: the largest distance of the
   aligned points to the targets on the noise-free cases (exact recovery), the mean RMS residual on the
   noisy ones; agreement: the largest difference between the two aligned point sets over the cases both
   solve (pycolmap returns None on coplanar sources). Time per call.
2. **Quaternions / SO(3) exp, log**: ``prago_cli.geometry.rotations`` (``quat_to_matrix``,
   ``matrix_to_quat``, ``so3_exp``, ``so3_log`` as they were: frozen copies, the package's current
   functions compared with them in the same cell) against
   ``scipy.spatial.transform.Rotation`` (``from_quat``/``as_matrix``, ``from_matrix``/``as_quat`` with the
   ``[x, y, z, w]`` order turned into prago's ``[w, x, y, z]``, ``from_rotvec``/``as_rotvec``) on 10,000
   rotations (9,000 uniform, 500 within 1e-9..1e-3 rad of the identity, 500 as close to pi). Accuracy:
   the largest entry error of the rotation each output stands for, judged in extended precision (80-bit
   Rodrigues / quaternion formula), so both sides are scored by one referee; agreement: the largest
   difference between the outputs (quaternions up to sign). Time for the 10,000 in one call.
3. **Connected components**: the frozen union-find of ``stages/view_graph.py`` (``_UnionFind`` /
   ``_components`` as they were) against ``scipy.sparse.csgraph.connected_components`` (plus grouping the
   labels into the same sorted lists) on 2,000 random view-graph-sized graphs (5-30 nodes) and 5 large
   ones (20,000 nodes, 20,000 edges). Accuracy: identical partitions (count of graphs that differ).
4. **Relative pose per pair**: prago's OpenCV USAC path (``normalise_keypoints`` + ``solve_essential``
   with ``TwoViewConfig()``: MAGSAC++ at 1 px) against ``pycolmap.estimate_relative_pose`` (LO-RANSAC,
   at 1 px and at its default 4 px; also followed by ``refine_relative_pose``) and
   ``pycolmap.estimate_essential_matrix`` (1 px), on every image pair of the chosen subsets with 15+
   putative matches (prago's SIFT features and matches; each pair once). Error against the GT relative
   pose: rotation angle and translation-direction angle (a failed estimate counts 180 deg). Reported for
   the pairs prago's box gate passes to the solver ("gated": 3+ matched boxes, ``associate_boxes``; many
   of the others do not overlap at all) and for all: median rotation error, share of pairs under 5 deg,
   median translation-direction error; time per pair (the refined variant: estimate + refine).
5. **Rotation averaging**: prago's ``average_rotations`` (``RotationAveragingConfig(method="irls")``: 32
   spanning-tree starts, L1 + Geman-McClure IRLS; the start chosen by its default consensus score, and by
   the matches-explained score ``prago run`` uses, a copy of the pipeline's) against GLOMAP's averager
   (``glomap_rotation_averaging`` = ``pycolmap.run_rotation_averaging`` with default options; also with
   ``reweighting=INLIER_MATCH_COUNT``), and GLOMAP's solver with ``skip_initialization=True`` started
   from prago's maximum-spanning-tree start, and from each of prago's spanning-tree starts with the best
   picked by the consensus score. Same edges as ``prago run`` (every verified pair of the largest
   component). Reported: median over subsets of the mean rotation error of the component's images
   after the robust global alignment of ``prago_cli.evaluation.evaluate``, share of subsets under 5 deg
   (``<5``), median time per subset.
6. **Positioning**: prago's ``average_translations`` (BATA) + ``refine_positions_with_points`` against
   ``pycolmap.run_global_positioning`` driven from Python on the same rotations (prago's, row 5's
   ``prago run`` path) and the same point tracks (the 2-point-RANSAC inliers of every pair, as the
   pipeline's translation stage builds them): GLOMAP from its random start (``random_seed=0``, CPU) and
   from BATA's centres (``generate_random_positions=False``). Reported: median over subsets of the mean
   camera-centre error after Sim(3) alignment (m), median time per subset (the direction re-estimation
   both share is not counted; building the pycolmap Reconstruction is listed apart).
7. **Triangulation and observation filtering**: prago's DLT + filter (``triangulate_tracks`` with
   ``TriangulationConfig()``: 4 px, 1.5 deg, the worst observation dropped and the point re-solved) against
   pycolmap: ``triangulate_multi_view_point`` per track then ``ObservationManager.filter_all_points3D(4,
   1.5)``, and ``estimate_triangulation`` (RANSAC, its defaults) then the same filter; and the filter run
   on prago's own output (what it would still remove). Same poses (rows 5-6's ``prago run`` path) and the
   same tracks (as ``pipeline.triangulate_model`` builds them). Reported per subset on average: points
   kept, observations kept, mean reprojection error over the kept observations (px, one definition for
   both sides), time per subset.

"better" says which side wins on accuracy and on time, and by how much: accuracy ties within 5 % (real data,
RANSAC noise) or the stated absolute tolerance, float64-level errors (below 2.5e-15) tie in row 2; times
within 10 % are "same".

The in-process stages reproduce ``prago run``: on TUM subset g000 the real command line (``prago run
--features sift --no-refine --rotation-averaging irls``) gives the same 0.6913 deg mean rotation error,
0.00917 m mean centre error, 1693 tracks and 1662 points as rows 5-7 here. The full run (both sets, 20
subsets each) takes about 11 minutes on 2 cores; ``--limit 5`` about 3.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import SHARED_DATA, gt_intrinsics, require_shared_data  # noqa: E402

SETS = ("tum_fr3_office", "strecha_fountain")


# ------------------------------------------------------------------------------------ frozen copies
# prago's functions as they were when this bench was written (src/prago_cli/evaluation.py,
# geometry/rotations.py, stages/view_graph.py); the package may replace them, these rows stay computable.


def _umeyama_reference(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Frozen copy of ``prago_cli.evaluation.umeyama_sim3``: ``dst ≈ s R src + t``, ``s >= 0``, ``det R = +1``."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) == 0:
        raise ValueError(f"umeyama_sim3 needs two (n, 3) arrays, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = float((xs**2).sum()) / len(src)
    if var_s <= 0.0:
        raise ValueError("umeyama_sim3: source points coincide, the scale is undefined")
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    S[2] = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    R = (U * S) @ Vt
    s = float(D @ S) / var_s
    t = mu_d - s * R @ mu_s
    return s, R, t


def _so3_exp_reference(w: np.ndarray) -> np.ndarray:
    """Frozen copy of ``prago_cli.geometry.rotations.so3_exp`` (Rodrigues, (..., 3) -> (..., 3, 3))."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    small = theta < 1e-8
    th = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(th) / th)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(th)) / th**2)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a * K + b * (K @ K)


def _so3_log_reference(R: np.ndarray) -> np.ndarray:
    """Frozen copy of ``prago_cli.geometry.rotations.so3_log`` ((..., 3, 3) -> (..., 3), angle in [0, pi])."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R, axis1=-2, axis2=-1)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin2 = np.linalg.norm(v, axis=-1)  # 2 sin(theta)
    cos = (tr - 1.0) / 2.0
    theta = np.arctan2(sin2 / 2.0, cos)
    out = np.empty(R.shape[:-2] + (3,))
    small = sin2 < 1e-12
    scale = np.where(small, 0.5, theta / np.where(small, 1.0, sin2))
    out[...] = v * scale[..., None]
    near_pi = (theta > np.pi - 1e-3)
    if np.any(near_pi):
        Rp = R[near_pi]
        th = theta[near_pi]
        vk_all = v[near_pi]
        B = (Rp + np.swapaxes(Rp, -1, -2)) / 2.0 - np.eye(3) * np.cos(th)[:, None, None]
        B = B / (1.0 - np.cos(th))[:, None, None]  # = a a^T for axis a
        axes = np.empty((Rp.shape[0], 3))
        for k in range(Rp.shape[0]):
            d = np.diag(B[k])
            c = int(np.argmax(d))
            a = B[k][:, c] / np.sqrt(max(d[c], 1e-300))
            if np.dot(a, vk_all[k]) < 0:
                a = -a
            axes[k] = a / np.linalg.norm(a)
        out[near_pi] = axes * th[:, None]
    return out


def _quat_to_matrix_reference(q: np.ndarray) -> np.ndarray:
    """Frozen copy of ``prago_cli.geometry.rotations.quat_to_matrix`` (``[w, x, y, z]``, normalised first)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def _canonical_quat_reference(q: np.ndarray) -> np.ndarray:
    """Frozen copy of ``prago_cli.geometry.rotations.canonical_quat`` (``w >= 0``)."""
    q = np.array(q, dtype=float, copy=True)
    neg = q[..., 0] < 0
    q[neg] = -q[neg]
    return q


def _matrix_to_quat_reference(R: np.ndarray) -> np.ndarray:
    """Frozen copy of ``prago_cli.geometry.rotations.matrix_to_quat`` (-> ``[w, x, y, z]``, ``w >= 0``)."""
    R = np.asarray(R, dtype=float)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for k, M in enumerate(flat):
        tr = np.trace(M)
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            q = [0.25 * s, (M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s]
        elif M[0, 0] > M[1, 1] and M[0, 0] > M[2, 2]:
            s = 2.0 * np.sqrt(1.0 + M[0, 0] - M[1, 1] - M[2, 2])
            q = [(M[2, 1] - M[1, 2]) / s, 0.25 * s, (M[0, 1] + M[1, 0]) / s, (M[0, 2] + M[2, 0]) / s]
        elif M[1, 1] > M[2, 2]:
            s = 2.0 * np.sqrt(1.0 + M[1, 1] - M[0, 0] - M[2, 2])
            q = [(M[0, 2] - M[2, 0]) / s, (M[0, 1] + M[1, 0]) / s, 0.25 * s, (M[1, 2] + M[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + M[2, 2] - M[0, 0] - M[1, 1])
            q = [(M[1, 0] - M[0, 1]) / s, (M[0, 2] + M[2, 0]) / s, (M[1, 2] + M[2, 1]) / s, 0.25 * s]
        out[k] = q
    out = _canonical_quat_reference(out / np.linalg.norm(out, axis=-1, keepdims=True))
    return out.reshape(R.shape[:-2] + (4,))


class _UnionFindReference:
    """Frozen copy of ``stages/view_graph.py``'s ``_UnionFind`` (path halving, smaller root wins)."""

    def __init__(self, n: int):
        self.parent = list(range(n))

    def find(self, a: int) -> int:
        while self.parent[a] != a:
            self.parent[a] = self.parent[self.parent[a]]
            a = self.parent[a]
        return a

    def union(self, a: int, b: int) -> bool:
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return False
        self.parent[max(ra, rb)] = min(ra, rb)
        return True


def _components_reference(n: int, edges) -> list[list[int]]:
    """Frozen copy of ``stages/view_graph.py``'s ``_components``: sorted lists, largest first."""
    uf = _UnionFindReference(n)
    for i, j in edges:
        uf.union(i, j)
    groups: dict[int, list[int]] = {}
    for k in range(n):
        groups.setdefault(uf.find(k), []).append(k)
    return sorted(groups.values(), key=lambda g: (-len(g), g[0]))


def _package_function(module: str, name: str):
    """prago's function of that name in the package today, or None (the rows measure the frozen copies; the
    package's current function is only compared with them)."""
    import importlib

    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):
        return None


def _package_note(name: str, out_pkg, out_frozen, out_lib, diff) -> str:
    """What the package's function is today, against the frozen copy and the library."""
    if out_pkg is None:
        return f"; package's `{name}`: gone"
    d_f, d_l = diff(out_pkg, out_frozen), diff(out_pkg, out_lib)
    if d_f == 0.0:
        return f"; package's `{name}` today = this copy"
    return f"; package's `{name}` today differs from this copy (max {_fmt_e(d_f)}) and from the library by {_fmt_e(d_l)}"


# ------------------------------------------------------------------------------------------ helpers


def _best_time(fn, repeats: int = 3) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _fmt_time(s: float | None) -> str:
    if s is None or not np.isfinite(s):
        return "-"
    if s < 1e-3:
        return f"{s * 1e6:.1f} µs"
    if s < 1.0:
        return f"{s * 1e3:.2f} ms"
    return f"{s:.2f} s"


def _fmt_e(x: float) -> str:
    return f"{x:.1e}"


def _speed(tp: float | None, tl: float | None) -> str:
    if tp is None or tl is None or not (tp > 0 and tl > 0):
        return "time: -"
    r = tp / tl
    if 1 / 1.1 <= r <= 1.1:
        return f"time: same (x{r:.2f})"
    return f"time: library {r:.1f}x faster" if r > 1 else f"time: prago {1 / r:.1f}x faster"


def _accuracy(p: float, lib: float, unit: str, lower_better: bool = True, tol: float = 0.0, nd: int = 3, rel: float = 0.05) -> str:
    """Which side is more accurate: ties within ``tol`` (absolute) or ``rel`` (5 %) of the larger value."""
    if not (np.isfinite(p) and np.isfinite(lib)):
        return "accuracy: -"
    if abs(p - lib) <= max(tol, rel * max(abs(p), abs(lib))):
        return f"accuracy: tie ({p:.{nd}f} vs {lib:.{nd}f}{unit})"
    prago_wins = (p < lib) if lower_better else (p > lib)
    who = "prago" if prago_wins else "library"
    better, worse = (p, lib) if prago_wins else (lib, p)
    if lower_better:
        pct = 100.0 * (worse - better) / max(abs(worse), 1e-300)
        return f"accuracy: {who} ({better:.{nd}f} vs {worse:.{nd}f}{unit}, {pct:.0f} % lower)"
    return f"accuracy: {who} ({better:.{nd}f} vs {worse:.{nd}f}{unit})"


def _row(piece: str, data: str, prago: str, library: str, acc_p: str, acc_l: str, t_p, t_l, better: str) -> dict:
    return {"piece": piece, "data": data, "prago": prago, "library": library, "accuracy_prago": acc_p,
            "accuracy_library": acc_l, "time_prago_s": t_p, "time_library_s": t_l, "better": better}


def _rot_angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    c = (np.trace(A.T @ B) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _dir_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-12 or nb < 1e-12:
        return 180.0
    return float(np.degrees(np.arccos(np.clip(a @ b / (na * nb), -1.0, 1.0))))


def _median(x) -> float:
    x = [v for v in x if v is not None]
    return float(statistics.median(x)) if x else float("nan")


# ------------------------------------------------------------------------------- 1. Sim(3) alignment


def bench_sim3(num_cases: int = 200, seed: int = 0) -> tuple[list[dict], dict]:
    import pycolmap
    from scipy.spatial.transform import Rotation

    prago_fn, which = _umeyama_reference, "frozen copy"
    package_fn = _package_function("prago_cli.evaluation", "umeyama_sim3")
    rng = np.random.default_rng(seed)
    cases = []
    for k in range(num_cases):
        n = int(rng.integers(3, 101))
        src = rng.normal(size=(n, 3)) * rng.uniform(0.1, 10.0)
        if k % 20 in (9, 18):  # coplanar points (the reflection case of the SVD), half of them noisy
            src[:, 2] = 0.0
            src = src @ Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix().T
        s = float(np.exp(rng.uniform(np.log(0.1), np.log(10.0))))
        R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        t = rng.normal(size=3) * 5.0
        dst = s * src @ R.T + t
        noisy = k % 2 == 1
        if noisy:
            dst = dst + rng.normal(size=dst.shape) * 0.01 * s * float(np.std(src))
        cases.append((src, dst, noisy))

    def run_fn(fn):
        out = []
        for src, dst, _ in cases:
            try:
                s_, R_, t_ = fn(src, dst)
                out.append(s_ * src @ R_.T + t_)
            except ValueError:  # a version of prago's function that refuses a case counts it as unanswered
                out.append(None)
        return out

    run_prago = lambda: run_fn(prago_fn)  # noqa: E731

    def run_lib():
        out = []
        for src, dst, _ in cases:
            sim = pycolmap.estimate_sim3d(src, dst)
            out.append(None if sim is None else src @ sim.matrix()[:, :3].T + sim.matrix()[:, 3])
        return out

    t_p, al_p = _best_time(run_prago)
    t_l, al_l = _best_time(run_lib)
    ok = [k for k in range(len(cases)) if al_l[k] is not None and al_p[k] is not None]  # scored where both answer
    coplanar = lambda k: k % 20 in (9, 18)  # noqa: E731
    none_l = [k for k in range(len(cases)) if al_l[k] is None]
    none_p = [k for k in range(len(cases)) if al_p[k] is None]
    clean = [k for k in ok if not cases[k][2]]
    noisy = [k for k in ok if cases[k][2]]
    rec_p = max(float(np.abs(al_p[k] - cases[k][1]).max()) for k in clean)
    rec_l = max(float(np.abs(al_l[k] - cases[k][1]).max()) for k in clean)
    rms = lambda a, d: float(np.sqrt(((a - d) ** 2).sum(1).mean()))  # noqa: E731
    ls_p = float(np.mean([rms(al_p[k], cases[k][1]) for k in noisy]))
    ls_l = float(np.mean([rms(al_l[k], cases[k][1]) for k in noisy]))
    agree = max(float(np.abs(al_p[k] - al_l[k]).max()) for k in ok)
    same = agree < 1e-9 * max(float(np.abs(c[1]).max()) for c in cases)
    vs_frozen = ""
    if package_fn is not None:
        al_pkg = run_fn(package_fn)
        both = [k for k in range(len(cases)) if al_pkg[k] is not None and al_p[k] is not None and al_l[k] is not None]
        refused = sum(a is None for a in al_pkg)
        vs_frozen = _package_note("umeyama_sim3", al_pkg, al_p, al_l,
                                  lambda a, b: max((float(np.abs(a[k] - b[k]).max()) for k in both), default=0.0))
        vs_frozen += f" (refuses {refused} cases)" if refused else ""
    else:
        vs_frozen = "; package's `umeyama_sim3`: gone"
    nones = lambda ks: f"{len(ks)} ({sum(coplanar(k) for k in ks)} of the 20 coplanar)"  # noqa: E731
    answers = ("both answer all" if not none_l and not none_p else
               f"unanswered: prago {nones(none_p)}, pycolmap {nones(none_l)} (None)")
    better = (f"accuracy: {'same' if same else 'differ'} where both answer (max diff of aligned points {_fmt_e(agree)}); "
              f"{answers}; " + _speed(t_p / len(cases), t_l / len(cases)))
    scope = f" (on the {len(ok)} both answer)" if len(ok) < len(cases) else ""
    row = _row("1 Sim(3) alignment", "200 random cases (100 exact, 100 noisy; 20 coplanar)",
               f"`umeyama_sim3` ({which})", "`pycolmap.estimate_sim3d`",
               f"exact: max err {_fmt_e(rec_p)}; noisy: mean RMS {ls_p:.4g}{scope}" + (f"; fails {len(none_p)}" if none_p else "") + vs_frozen,
               f"exact: max err {_fmt_e(rec_l)}; noisy: mean RMS {ls_l:.4g}" + (f"; None on {len(none_l)}" if none_l else ""),
               t_p / len(cases), t_l / len(cases), better)
    raw = {"which": which, "time_per_call_s": {"prago": t_p / len(cases), "pycolmap": t_l / len(cases)},
           "recovery_max_err": {"prago": rec_p, "pycolmap": rec_l}, "noisy_mean_rms": {"prago": ls_p, "pycolmap": ls_l},
           "max_diff_aligned": agree, "pycolmap_none": len(none_l), "pycolmap_none_coplanar": sum(coplanar(k) for k in none_l),
           "prago_unanswered": len(none_p), "vs_frozen": vs_frozen}
    return [row], raw


# ------------------------------------------------------------------------------ 2. quaternions, SO(3)


def _ld_quat_matrix(q: np.ndarray) -> np.ndarray:
    """Referee: unit-normalised ``[w, x, y, z]`` -> matrix in extended precision."""
    q = np.asarray(q, dtype=np.longdouble)
    q = q / np.sqrt((q * q).sum(-1, keepdims=True))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3), dtype=np.longdouble)
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def _ld_rodrigues(v: np.ndarray) -> np.ndarray:
    """Referee: axis-angle -> matrix in extended precision (through the half-angle quaternion)."""
    v = np.asarray(v, dtype=np.longdouble)
    th = np.sqrt((v * v).sum(-1))
    half = th / 2
    # sin(th/2)/th, with its series near 0
    k = np.where(th > 1e-6, np.sin(half) / np.where(th > 1e-6, th, 1), 0.5 - th * th / 48)
    q = np.concatenate([np.cos(half)[..., None], v * k[..., None]], -1)
    return _ld_quat_matrix(q)


def bench_rotations(num: int = 10_000, seed: int = 1) -> tuple[list[dict], dict]:
    from scipy.spatial.transform import Rotation

    mod = "prago_cli.geometry.rotations"
    q2m, m2q, exp, log = _quat_to_matrix_reference, _matrix_to_quat_reference, _so3_exp_reference, _so3_log_reference
    w_q2m = w_m2q = w_exp = w_log = "frozen copy"
    pkg = {name: _package_function(mod, name) for name in ("quat_to_matrix", "matrix_to_quat", "so3_exp", "so3_log")}
    rng = np.random.default_rng(seed)
    n_edge = num // 20
    n_uni = num - 2 * n_edge
    axes = rng.normal(size=(num, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    # uniform rotations: angle density (1 - cos) / pi on [0, pi] (inverse-CDF sampling on a fine grid)
    grid = np.linspace(0, np.pi, 200_001)
    cdf = (grid - np.sin(grid)) / np.pi
    ang = np.r_[np.interp(rng.uniform(size=n_uni), cdf, grid),
                10 ** rng.uniform(-9, -3, n_edge), np.pi - 10 ** rng.uniform(-9, -3, n_edge)]
    rotvecs = axes * ang[:, None]
    R_ld = _ld_rodrigues(rotvecs)
    R = R_ld.astype(np.float64)  # the inputs: rounded once; the referee keeps the extended version
    quats = rng.normal(size=(num, 4))  # unnormalised [w, x, y, z]: both normalise first
    xyzw = np.concatenate([quats[:, 1:], quats[:, :1]], 1)
    wxyz = lambda q: np.concatenate([q[:, 3:], q[:, :3]], 1)  # noqa: E731
    err = lambda A, B: float(np.abs(np.asarray(A, np.longdouble) - B).max())  # noqa: E731
    rows, raw = [], {}

    def vs_frozen(name, out_frozen, out_lib, arg, up_to_sign=False):
        """The package's function today against the frozen copy and the library."""
        fn = pkg[name]

        def diff(a, b):
            if up_to_sign:
                return float(np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1)).max())
            return float(np.abs(a - b).max())

        return _package_note(name, None if fn is None else fn(arg), out_frozen, out_lib, diff)

    def add(name, which, lib_name, t_p, t_l, acc_p, acc_l, agree, what, note_p="", note_l=""):
        # ties: within 25 %, or both at the rounding level of float64 entries (a few ulps of 1)
        tie = abs(acc_p - acc_l) <= 0.25 * max(acc_p, acc_l) or max(acc_p, acc_l) < 2.5e-15
        if tie:
            acc = f"accuracy: tie (max err {_fmt_e(acc_p)} vs {_fmt_e(acc_l)})"
        else:
            who = "prago" if acc_p < acc_l else "library"
            acc = f"accuracy: {who} (max err {_fmt_e(min(acc_p, acc_l))} vs {_fmt_e(max(acc_p, acc_l))}, x{max(acc_p, acc_l) / max(min(acc_p, acc_l), 1e-300):.0f})"
        rows.append(_row("2 " + name, f"{num:,} rotations ({n_edge} near 0, {n_edge} near pi)", f"`{name.split(' vs ')[0]}` ({which})",
                         f"`{lib_name}`", f"max err {_fmt_e(acc_p)}{note_p}", f"max err {_fmt_e(acc_l)}{note_l}", t_p, t_l,
                         f"{acc}; agreement {_fmt_e(agree)} ({what}); " + _speed(t_p, t_l)))
        raw[name] = {"which": which, "time_s": {"prago": t_p, "scipy": t_l}, "max_err": {"prago": acc_p, "scipy": acc_l}, "max_diff": agree}

    # quat -> matrix
    ref = _ld_quat_matrix(quats)
    t_p, Rp = _best_time(lambda: q2m(quats))
    t_l, Rl = _best_time(lambda: Rotation.from_quat(xyzw).as_matrix())
    add("quat_to_matrix", w_q2m, "Rotation.from_quat(xyzw).as_matrix()", t_p, t_l, err(Rp, ref), err(Rl, ref), float(np.abs(Rp - Rl).max()), "matrices",
        vs_frozen("quat_to_matrix", Rp, Rl, quats))
    # matrix -> quat
    t_p, qp = _best_time(lambda: m2q(R))
    t_l, ql = _best_time(lambda: wxyz(Rotation.from_matrix(R).as_quat(canonical=True)))
    sign = np.minimum(np.abs(qp - ql).max(1), np.abs(qp + ql).max(1))
    add("matrix_to_quat", w_m2q, "Rotation.from_matrix(R).as_quat(canonical=True)", t_p, t_l, err(_ld_quat_matrix(qp), R_ld), err(_ld_quat_matrix(ql), R_ld),
        float(sign.max()), "quaternions up to sign", vs_frozen("matrix_to_quat", qp, ql, R, up_to_sign=True))
    # exp
    t_p, Ep = _best_time(lambda: exp(rotvecs))
    t_l, El = _best_time(lambda: Rotation.from_rotvec(rotvecs).as_matrix())
    add("so3_exp", w_exp, "Rotation.from_rotvec(v).as_matrix()", t_p, t_l, err(Ep, R_ld), err(El, R_ld), float(np.abs(Ep - El).max()), "matrices",
        vs_frozen("so3_exp", Ep, El, rotvecs))
    # log
    t_p, Lp = _best_time(lambda: log(R))
    t_l, Ll = _best_time(lambda: Rotation.from_matrix(R).as_rotvec())
    ep, el = np.abs(_ld_rodrigues(Lp) - R_ld).max((1, 2)), np.abs(_ld_rodrigues(Ll) - R_ld).max((1, 2))
    near_pi = np.arange(num) >= n_uni + n_edge
    d = np.abs(Lp - Ll).max(1)
    at = lambda e: f" (worst at angle {ang[int(np.argmax(e))]:.4f} rad)"  # noqa: E731
    add("so3_log", w_log, "Rotation.from_matrix(R).as_rotvec()", t_p, t_l, float(ep.max()), float(el.max()), float(d.max()), "rotation vectors",
        at(ep) + vs_frozen("so3_log", Lp, Ll, R), at(el))
    raw["so3_log"].update(max_err_near_pi={"prago": float(ep[near_pi].max()), "scipy": float(el[near_pi].max())},
                          max_err_elsewhere={"prago": float(ep[~near_pi].max()), "scipy": float(el[~near_pi].max())})
    return rows, raw


# --------------------------------------------------------------------------- 3. connected components


def _scipy_components(n: int, edges: np.ndarray) -> list[list[int]]:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    g = coo_matrix((np.ones(len(e), dtype=np.int8), (e[:, 0], e[:, 1])), shape=(n, n))
    _, labels = connected_components(g, directed=False)
    order = np.argsort(labels, kind="stable")
    bounds = np.flatnonzero(np.diff(labels[order])) + 1
    groups = [c.tolist() for c in np.split(order, bounds)]
    return sorted(groups, key=lambda c: (-len(c), c[0]))


def bench_components(seed: int = 2) -> tuple[list[dict], dict]:
    rng = np.random.default_rng(seed)
    small = []
    for _ in range(2000):
        n = int(rng.integers(5, 31))
        E = int(rng.integers(0, 2 * n + 1))
        small.append((n, rng.integers(0, n, size=(E, 2))))
    large = [(20_000, rng.integers(0, 20_000, size=(20_000, 2))) for _ in range(5)]
    rows, raw = [], {}
    note = ""
    try:  # the package's function today (scipy-based since the refactor), if it has that name and signature
        from prago_cli.stages.view_graph import connected_components as pkg_cc

        agrees = all(pkg_cc(n, e) == _components_reference(n, e.tolist()) for n, e in small[:200])
        note = f"; package's `view_graph.connected_components` today: {'same partitions' if agrees else 'DIFFERENT partitions'} on 200 of them"
        raw["package_connected_components_agrees"] = agrees
    except Exception as err:  # noqa: BLE001
        raw["package_connected_components_agrees"] = f"not checked: {err}"
    for label, graphs in (("2,000 graphs of 5-30 nodes, 0-2n edges", small), ("5 graphs of 20,000 nodes, 20,000 edges", large)):
        lists = [(n, e.tolist()) for n, e in graphs]
        t_p, cp = _best_time(lambda: [_components_reference(n, e) for n, e in lists])
        t_l, cl = _best_time(lambda: [_scipy_components(n, e) for n, e in graphs])
        differ = sum(a != b for a, b in zip(cp, cl))
        k = len(graphs)
        rows.append(_row("3 connected components", label, "`_UnionFind`/`_components` (frozen copy)",
                         "`scipy.sparse.csgraph.connected_components` + grouping",
                         f"{k - differ}/{k} partitions equal" + (note if graphs is small else ""), f"{k - differ}/{k} partitions equal", t_p / k, t_l / k,
                         f"accuracy: {'same' if differ == 0 else f'{differ} partitions differ'}; " + _speed(t_p / k, t_l / k)))
        raw[label] = {"time_per_graph_s": {"prago": t_p / k, "scipy": t_l / k}, "partitions_differ": differ}
    return rows, raw


# ----------------------------------------------------------------------- shared inputs of rows 4-7


class SetData:
    """Images, intrinsics, features and matches of one data set, computed once for the chosen subsets."""

    def __init__(self, dataset: Path, limit: int | None):
        from prago_cli.evaluation import load_poses
        from prago_cli.io.images import list_images
        from prago_cli.stages.features import FeaturesConfig, MatchingConfig, extract_features, match_all_pairs

        self.dataset = dataset
        subsets = json.loads((dataset / "subsets.json").read_text())["subsets"]
        self.subsets = {g: sorted(names) for g, names in sorted(subsets.items())[:limit]}
        self.model, self.params = gt_intrinsics(dataset)
        all_images = list_images(dataset / "images")
        used = sorted({n for names in self.subsets.values() for n in names})
        self.images = [im for im in all_images if im.name in set(used)]
        self.index = {im.name: k for k, im in enumerate(self.images)}
        self.gt = load_poses(dataset / "gt")  # image name -> Rigid3 cam_from_world
        t0 = time.perf_counter()
        self.features = extract_features(self.images, FeaturesConfig(method="sift"))
        t1 = time.perf_counter()
        pairs = sorted({(self.index[a], self.index[b]) for names in self.subsets.values()
                        for ai, a in enumerate(names) for b in names[ai + 1:]})
        self.matches = match_all_pairs(self.features, MatchingConfig(), pairs=pairs)
        print(f"{dataset.name}: {len(self.images)} images, {len(pairs)} pairs; features {t1 - t0:.1f} s, "
              f"matching {time.perf_counter() - t1:.1f} s", file=sys.stderr, flush=True)

    def cameras(self, images):
        from prago_cli.io.cameras import CamerasConfig, resolve_cameras

        cams, _ = resolve_cameras(images, CamerasConfig(camera_model=self.model, camera_params=tuple(self.params)))
        return cams


# ------------------------------------------------------------------------ 4. relative pose per pair


def _pycolmap_pose(kind: str, cam1, x1, cam2, x2, max_error: float):
    """(R, t, inlier mask) of ``cam2_from_cam1`` from pycolmap's estimator ``kind``, or None."""
    import pycolmap

    opts = pycolmap.RANSACOptions()
    opts.max_error = float(max_error)
    opts.random_seed = 0
    if kind == "essential":
        r = pycolmap.estimate_essential_matrix(x1, x2, cam1, cam2, opts)
    else:
        r = pycolmap.estimate_relative_pose(cam1, x1, cam2, x2, opts)
    if r is None:
        return None
    pose = r["cam2_from_cam1"]
    return np.array(pose.rotation.matrix()), np.array(pose.translation), np.asarray(r["inlier_mask"], bool).reshape(-1)


def _pycolmap_refine(est, cam1, x1, cam2, x2):
    import pycolmap

    from prago_cli.io.conventions import rigid_to_pycolmap
    from prago_cli.geometry.rigid import Rigid3

    if est is None:
        return None
    rr = pycolmap.refine_relative_pose(rigid_to_pycolmap(Rigid3(est[0], est[1])), cam1, x1, cam2, x2, est[2].reshape(-1, 1))
    if rr is None:
        return est
    pose = rr["cam2_from_cam1"] if isinstance(rr, dict) else rr
    return np.array(pose.rotation.matrix()), np.array(pose.translation), est[2]


PAIR_METHODS = (
    "`pycolmap.estimate_relative_pose`, 1 px",
    "`pycolmap.estimate_relative_pose`, 4 px (its default)",
    "`pycolmap.estimate_relative_pose` 1 px + `refine_relative_pose`",
    "`pycolmap.estimate_essential_matrix`, 1 px",
)


def bench_pairs(sd: SetData) -> tuple[list[dict], dict]:
    from prago_cli.io.boxes import BoxesConfig, load_boxes
    from prago_cli.stages.box_association import BoxAssociationConfig, associate_boxes
    from prago_cli.stages.two_view import TwoViewConfig, normalise_keypoints, pair_seed, solve_essential
    from prago_cli.types import ImageBoxes

    cfg, box_cfg = TwoViewConfig(), BoxAssociationConfig()
    cams = sd.cameras(sd.images)
    pycams = [c.to_pycolmap() for c in cams]
    boxes_by, _ = load_boxes(sd.dataset / "boxes.json", sd.images, BoxesConfig())
    results: dict[str, dict[str, list[float]]] = {}
    todo = [(p, m) for p, m in sorted(sd.matches.items()) if len(m) >= cfg.min_matches]
    gated = []  # the pairs prago's box gate lets through to the 5-point solver (3+ matched boxes)

    def score(label, i, j, est, dt):
        gi, gj = sd.gt[sd.images[i].name], sd.gt[sd.images[j].name]
        R_gt = gj.R @ gi.R.T
        t_gt = gj.t - R_gt @ gi.t
        r = results.setdefault(label, {"rot": [], "trans": [], "time": []})
        r["time"].append(dt)
        r["rot"].append(180.0 if est is None else _rot_angle_deg(est[0], R_gt))
        r["trans"].append(180.0 if est is None else _dir_angle_deg(est[1], t_gt))

    for (i, j), m in todo:
        bm = associate_boxes(sd.features[i].keypoints, sd.features[j].keypoints, m, boxes_by.get(i, ImageBoxes.empty()),
                             boxes_by.get(j, ImageBoxes.empty()), box_cfg)
        gated.append(len(bm) >= box_cfg.min_box_matches)
        x1 = sd.features[i].keypoints[m[:, 0]]
        x2 = sd.features[j].keypoints[m[:, 1]]
        t0 = time.perf_counter()
        n1, n2 = normalise_keypoints(cams[i], x1), normalise_keypoints(cams[j], x2)
        sol = solve_essential(n1, n2, 0.5 * (cams[i].mean_focal + cams[j].mean_focal), cfg, pair_seed(0, i, j))
        score("prago", i, j, None if sol is None else (sol[0].R, sol[0].t), time.perf_counter() - t0)
        t0 = time.perf_counter()
        est1 = _pycolmap_pose("relative", pycams[i], x1, pycams[j], x2, 1.0)
        t1 = time.perf_counter()
        score(PAIR_METHODS[0], i, j, est1, t1 - t0)
        est1r = _pycolmap_refine(est1, pycams[i], x1, pycams[j], x2)
        score(PAIR_METHODS[2], i, j, est1r, time.perf_counter() - t0)  # estimate + refine
        t0 = time.perf_counter()
        est4 = _pycolmap_pose("relative", pycams[i], x1, pycams[j], x2, 4.0)
        score(PAIR_METHODS[1], i, j, est4, time.perf_counter() - t0)
        t0 = time.perf_counter()
        estE = _pycolmap_pose("essential", pycams[i], x1, pycams[j], x2, 1.0)
        score(PAIR_METHODS[3], i, j, estE, time.perf_counter() - t0)
    gated_mask = np.array(gated, bool)

    def summary(r, mask):
        rot, trans = np.array(r["rot"])[mask], np.array(r["trans"])[mask]
        if not len(rot):
            return {"pairs": 0, "median_rot_deg": float("nan"), "share_rot_below_5": float("nan"), "median_trans_deg": float("nan")}
        return {"pairs": int(len(rot)), "median_rot_deg": float(np.median(rot)), "share_rot_below_5": float(np.mean(rot < 5.0)),
                "median_trans_deg": float(np.median(trans))}

    sums = {k: {"all": summary(v, np.ones(len(todo), bool)), "gated": summary(v, gated_mask), "time_per_pair_s": float(np.mean(v["time"]))}
            for k, v in results.items()}

    def cell(s):
        g, a = s["gated"], s["all"]
        return (f"gated: med {g['median_rot_deg']:.3f}°, {100 * g['share_rot_below_5']:.0f} % <5°, t-dir med {g['median_trans_deg']:.2f}°; "
                f"all: med {a['median_rot_deg']:.2f}°, {100 * a['share_rot_below_5']:.0f} % <5°")

    rows = []
    p = sums["prago"]
    n_all, n_gated = p["all"]["pairs"], p["gated"]["pairs"]
    for label in PAIR_METHODS:
        s = sums[label]
        acc = _accuracy(p["gated"]["median_rot_deg"], s["gated"]["median_rot_deg"], "° gated med rot", tol=0.005)
        share = (f"gated <5°: {100 * p['gated']['share_rot_below_5']:.0f} vs {100 * s['gated']['share_rot_below_5']:.0f} %, "
                 f"all <5°: {100 * p['all']['share_rot_below_5']:.0f} vs {100 * s['all']['share_rot_below_5']:.0f} %")
        rows.append(_row("4 relative pose", f"{sd.dataset.name}: {n_all} pairs with 15+ matches, {n_gated} gated (3+ matched boxes)",
                         "`solve_essential` (OpenCV USAC MAGSAC++, 1 px)", label, cell(p), cell(s), p["time_per_pair_s"], s["time_per_pair_s"],
                         f"{acc}; {share}; " + _speed(p["time_per_pair_s"], s["time_per_pair_s"])))
    return rows, {"summary": sums, "pairs": [list(pq) for pq, _ in todo], "gated": gated, "per_pair": results}


# ------------------------------------------------------------- per-subset inputs (view graph, ...)


def subset_inputs(sd: SetData, names: list[str]) -> dict | None:
    """The subset's stages up to the view graph, as ``prago run`` computes them (local image indices)."""
    from prago_cli.io.boxes import BoxesConfig, load_boxes
    from prago_cli.stages.box_association import BoxAssociationConfig
    from prago_cli.stages.two_view import TwoViewConfig, estimate_all_pairs, normalise_keypoints
    from prago_cli.stages.view_graph import ViewGraphConfig, build_view_graph

    gidx = [sd.index[n] for n in names]
    images = [sd.images[k] for k in gidx]
    features = [sd.features[k] for k in gidx]
    matches = {(a, b): sd.matches[(gidx[a], gidx[b])] for a in range(len(gidx)) for b in range(a + 1, len(gidx))}
    cameras = sd.cameras(images)
    boxes_by, _ = load_boxes(sd.dataset / "boxes.json", images, BoxesConfig())
    active = [k for k in range(len(images)) if k in boxes_by and len(boxes_by[k])]
    from prago_cli.types import ImageBoxes

    boxes = [boxes_by.get(k, ImageBoxes.empty()) for k in range(len(images))]
    matches = {p: m for p, m in matches.items() if p[0] in active and p[1] in active}
    pairs = estimate_all_pairs(cameras, features, matches, boxes, TwoViewConfig(), BoxAssociationConfig(), 2, 0)
    graph = build_view_graph(len(images), pairs, ViewGraphConfig(), active=active)
    if not graph.components:
        return None
    comp = graph.components[0]
    normalised = [normalise_keypoints(cameras[k], features[k].keypoints) for k in range(len(images))]
    graph_edges = [e for e in graph.edges if e[0] in comp and e[1] in comp]
    cand = sorted(p for p, g in pairs.items() if g.status == "ok" and p[0] in comp and p[1] in comp)
    ra_edges = sorted(set(cand) | set(graph_edges))  # RotationAveragingConfig.edges == "candidates"
    return {"names": names, "images": images, "features": features, "matches": matches, "cameras": cameras,
            "pairs": pairs, "graph": graph, "comp": comp, "normalised": normalised, "graph_edges": graph_edges,
            "ra_edges": ra_edges}


def _matches_explained_score(S: dict, seed: int = 0):
    """The score ``prago run`` picks rotation hypotheses by (the package's own function)."""
    from prago_cli.stages.rotation_averaging import matches_explained_score
    from prago_cli.stages.two_view import TwoViewConfig

    return matches_explained_score(S["comp"], S["matches"], S["normalised"], S["cameras"], TwoViewConfig(), seed)


def _glomap_rotations(n: int, edges: np.ndarray, rel: np.ndarray, weights: np.ndarray, start: np.ndarray | None = None,
                      seed: int = 0, **options) -> np.ndarray | None:
    """``pycolmap.run_rotation_averaging`` as ``glomap_rotation_averaging`` drives it, optionally from a start:
    with ``start`` the frames stay registered with those rotations and ``skip_initialization`` is set (with
    deregistered frames, as the package builds them, the start is ignored: measured)."""
    import pycolmap

    from prago_cli.io.conventions import rigid_from_pycolmap

    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 500.0, 640, 480))
    for k in range(n):
        R0 = np.eye(3) if start is None else start[k]
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"{k}", camera_id=1, image_id=k + 1),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(R0, float)), np.zeros(3)))
    if start is None:
        for k in range(n):
            rec.deregister_frame(rec.image(k + 1).frame_id)
    pg = pycolmap.PoseGraph()
    for e, (a, b) in enumerate(edges):
        edge = pycolmap.PoseGraphEdge(pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(rel[e], float)), np.zeros(3)))
        edge.num_matches = int(max(1, round(float(weights[e]))))
        pg.add_edge(int(a) + 1, int(b) + 1, edge)
    opts = pycolmap.RotationEstimatorOptions()
    opts.skip_initialization = start is not None
    for key, value in options.items():
        setattr(opts, key, value)
    pycolmap.set_random_seed(int(seed))
    if not pycolmap.run_rotation_averaging(opts, pg, rec, []):
        return None
    out = np.tile(np.eye(3), (n, 1, 1))
    for k in range(n):
        img = rec.image(k + 1)
        if not img.has_pose:
            return None
        out[k] = rigid_from_pycolmap(img.cam_from_world()).R
    return out


def check_skip_initialization() -> dict:
    """Whether ``RotationEstimatorOptions.skip_initialization`` exists and the solver then starts from the
    frames' rotations: a 6-camera graph with noisy relative rotations, started from a perturbed solution
    with zero iterations (must come back unchanged) and with the default iterations."""
    import pycolmap

    from prago_cli.geometry.rotations import so3_exp

    has = hasattr(pycolmap.RotationEstimatorOptions(), "skip_initialization")
    out: dict = {"exists": has}
    if not has:
        return out
    rng = np.random.default_rng(3)
    n = 6
    R_true = so3_exp(rng.normal(size=(n, 3)))
    edges = np.array([(i, j) for i in range(n) for j in range(i + 1, n)])
    rel = np.stack([R_true[j] @ so3_exp(rng.normal(size=3) * 0.01) @ R_true[i].T for i, j in edges])
    w = np.full(len(edges), 100.0)
    start = np.stack([R_true[k] @ so3_exp(rng.normal(size=3) * 0.2) for k in range(n)])
    # max_rotation_error_deg: its post-filter would drop every edge of the unrefined start
    zero = _glomap_rotations(n, edges, rel, w, start, max_num_l1_iterations=0, max_num_irls_iterations=0, max_rotation_error_deg=180.0)
    full = _glomap_rotations(n, edges, rel, w, start)
    own = _glomap_rotations(n, edges, rel, w, None)

    def rel_err(R):  # mean relative-rotation error against the truth (gauge-free)
        return float(np.mean([_rot_angle_deg(R[j] @ R[i].T, R_true[j] @ R_true[i].T) for i, j in edges]))

    out.update(zero_iterations_max_change=None if zero is None else float(np.abs(zero - start).max()),
               start_rel_err_deg=rel_err(start), skip_init_rel_err_deg=None if full is None else rel_err(full),
               own_init_rel_err_deg=None if own is None else rel_err(own))
    out["honoured"] = bool(zero is not None and out["zero_iterations_max_change"] < 1e-9)
    return out


def _rotation_error(S: dict, sd: SetData, R: np.ndarray | None) -> float:
    """Mean rotation error of the component's images after the robust global alignment (``evaluate``)."""
    from prago_cli.evaluation import evaluate
    from prago_cli.geometry.rigid import Rigid3

    names = [S["names"][k] for k in S["comp"]]
    if R is None or not np.all(np.isfinite(R)):
        return 180.0
    return float(evaluate(sd.gt, {nm: Rigid3(R[k], np.zeros(3)) for k, nm in enumerate(names)}, names)["rot_mean_deg"])


ROT_METHODS = (
    "prago irls (consensus score)",
    "prago irls (matches-explained score, as `prago run`)",
    "GLOMAP (`glomap_rotation_averaging`, defaults)",
    "GLOMAP, `reweighting=INLIER_MATCH_COUNT`",
    "GLOMAP `skip_initialization` from prago's max spanning tree",
    "GLOMAP `skip_initialization` from prago's 32 tree starts, best by consensus",
)


def rotations_for_subset(S: dict, sd: SetData) -> tuple[dict, np.ndarray]:
    import pycolmap

    from prago_cli.stages.rotation_averaging import (RotationAveragingConfig, average_rotations, consensus_score,
                                                     glomap_rotation_averaging, spanning_tree_hypotheses, spanning_tree_init)
    from prago_cli.stages.view_graph import edge_arrays

    comp = S["comp"]
    n = len(comp)
    idx, R_rel, _t, w = edge_arrays(comp, S["ra_edges"], S["pairs"])
    cfg = RotationAveragingConfig(method="irls")
    out: dict[str, dict] = {}

    def run(label, fn):
        t0 = time.perf_counter()
        R = fn()
        out[label] = {"rot_mean_deg": _rotation_error(S, sd, R), "time_s": time.perf_counter() - t0, "failed": R is None}
        return R

    run(ROT_METHODS[0], lambda: average_rotations(n, idx, R_rel, w, cfg, seed=0))
    R_prago = run(ROT_METHODS[1], lambda: average_rotations(n, idx, R_rel, w, cfg, seed=0, score=_matches_explained_score(S)))
    run(ROT_METHODS[2], lambda: glomap_rotation_averaging(n, idx, R_rel, w, seed=0))
    run(ROT_METHODS[3], lambda: _glomap_rotations(n, idx, R_rel, w, None, reweighting=pycolmap.RotationAveragingReweighting.INLIER_MATCH_COUNT))
    w_norm = w / w.mean()
    ref = int(np.argmax(np.bincount(idx.ravel(), weights=np.r_[w_norm, w_norm], minlength=n)))

    def from_tree():
        return _glomap_rotations(n, idx, R_rel, w, spanning_tree_init(n, idx, R_rel, w, ref))

    def from_trees():
        best, best_s = None, -np.inf
        for tree in spanning_tree_hypotheses(n, idx, w, cfg.num_hypotheses, 0):
            R = _glomap_rotations(n, idx, R_rel, w, spanning_tree_init(n, idx[tree], R_rel[tree], w[tree], ref))
            if R is not None:
                s = consensus_score(R, idx, R_rel, w)
                if s > best_s:
                    best, best_s = R, s
        return best

    run(ROT_METHODS[4], from_tree)
    run(ROT_METHODS[5], from_trees)
    return out, R_prago


# ------------------------------------------------------------------------------------ 6. positioning


def translation_inputs(S: dict, R_abs: np.ndarray) -> dict:
    """The pipeline's translation stage up to BATA, through the package's own functions (``direction_edges``:
    every pair's direction re-estimated with the rotations fixed, the view-graph fallbacks; ``point_tracks``:
    the inliers as tracks, the bearings), exactly what ``position_cameras`` gives BATA and the positioner."""
    from prago_cli.stages.translation_averaging import direction_edges, point_tracks
    from prago_cli.stages.two_view import TwoViewConfig
    from prago_cli.stages.view_graph import ViewGraphConfig

    comp, nrm = S["comp"], S["normalised"]
    t_idx, v, t_w, t_inliers = direction_edges(comp, R_abs, S["graph_edges"], set(S["graph"].attach_edges), S["pairs"], S["matches"],
                                               nrm, S["cameras"], TwoViewConfig(), ViewGraphConfig().attach_min_inliers, 0)
    tracks, bearings = point_tracks(comp, t_inliers, S["features"], nrm)
    t_dirs = np.einsum("eij,ej->ei", R_abs[t_idx[:, 1]], v)  # back in camera j's axes: cam_j_from_cam_i directions
    return {"t_idx": t_idx, "t_dirs": t_dirs, "t_w": t_w, "v": v, "t_inliers": t_inliers, "tracks": tracks, "bearings": bearings}


def _glomap_positions(S: dict, R_abs: np.ndarray, T: dict, start: np.ndarray | None, **options) -> tuple[np.ndarray | None, float, float]:
    """``pycolmap.run_global_positioning`` on prago's rotations and tracks; (centres, solve s, build s)."""
    import pycolmap

    t0 = time.perf_counter()
    comp = S["comp"]
    rec = pycolmap.Reconstruction()
    for k, g in enumerate(comp):
        rec.add_camera_with_trivial_rig(S["cameras"][g].to_pycolmap(k + 1))
    for k, g in enumerate(comp):
        c = np.zeros(3) if start is None else start[k]
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=S["names"][g], keypoints=S["features"][g].keypoints, camera_id=k + 1, image_id=k + 1),
            pycolmap.Rigid3d(pycolmap.Rotation3d(R_abs[k]), -R_abs[k] @ c))
    for t in T["tracks"]:
        rec.add_point3D(np.zeros(3), pycolmap.Track([pycolmap.TrackElement(int(a) + 1, int(b)) for a, b in t]))
    pg = pycolmap.PoseGraph()
    for e, (a, b) in enumerate(T["t_idx"]):
        edge = pycolmap.PoseGraphEdge(pycolmap.Rigid3d(pycolmap.Rotation3d(R_abs[b] @ R_abs[a].T), np.asarray(T["t_dirs"][e], float)))
        edge.num_matches = int(T["t_w"][e])
        pg.add_edge(int(a) + 1, int(b) + 1, edge)
    opts = pycolmap.GlobalPositionerOptions()
    opts.use_gpu = False
    opts.random_seed = 0
    for key, value in options.items():
        setattr(opts, key, value)
    t1 = time.perf_counter()
    ok = pycolmap.run_global_positioning(opts, pg, rec)
    t2 = time.perf_counter()
    if not ok:
        return None, t2 - t1, t1 - t0
    C = np.stack([np.asarray(rec.image(k + 1).projection_center()) for k in range(len(comp))])
    return C, t2 - t1, t1 - t0


POS_METHODS = ("GLOMAP `run_global_positioning`, random start (its default)", "GLOMAP `run_global_positioning` from BATA's centres")


def positions_for_subset(S: dict, sd: SetData, R_abs: np.ndarray) -> tuple[dict, np.ndarray, dict]:
    from prago_cli.evaluation import evaluate
    from prago_cli.geometry.rigid import Rigid3
    from prago_cli.stages.translation_averaging import BataConfig, PointPositioningConfig, average_translations, refine_positions_with_points

    T = translation_inputs(S, R_abs)
    comp = S["comp"]
    n = len(comp)
    names = [S["names"][g] for g in comp]

    def pos_err(C):
        if C is None or not np.all(np.isfinite(C)):
            return None
        return float(evaluate(sd.gt, {nm: Rigid3(R_abs[k], -R_abs[k] @ C[k]) for k, nm in enumerate(names)}, names)["pos_mean_m"])

    t0 = time.perf_counter()
    bata = average_translations(n, T["t_idx"], T["v"], T["t_w"], BataConfig(), seed=0)
    t1 = time.perf_counter()
    refined = refine_positions_with_points(R_abs, bata, T["tracks"], T["bearings"], T["t_idx"], T["v"], PointPositioningConfig()) if n > 2 else None
    t2 = time.perf_counter()
    C_prago = refined if refined is not None else bata
    out = {"prago": {"pos_mean_m": pos_err(C_prago), "bata_pos_mean_m": pos_err(bata), "time_s": t2 - t0, "bata_s": t1 - t0,
                     "points_s": t2 - t1, "positioned_with_points": refined is not None}}
    for label, start, opts in ((POS_METHODS[0], None, {}), (POS_METHODS[1], bata, {"generate_random_positions": False})):
        C, solve, build = _glomap_positions(S, R_abs, T, start, **opts)
        out[label] = {"pos_mean_m": pos_err(C), "time_s": solve, "build_s": build, "failed": C is None}
    out["tracks"] = {"all": len(T["tracks"]), "3plus": int(sum(len(t) >= 3 for t in T["tracks"]))}
    return out, C_prago, T


# --------------------------------------------------------------------------- 7. triangulation/filter


def _reproj(points: list[np.ndarray], tracks: list[np.ndarray], poses: dict, cams: list, keypoints: list[np.ndarray]) -> np.ndarray:
    """Per-observation reprojection errors (px) of points with tracks of (image, keypoint)."""
    if not points:
        return np.zeros(0)
    X = np.repeat(np.asarray(points), [len(t) for t in tracks], axis=0)
    obs = np.concatenate(tracks)
    err = np.empty(len(obs))
    for k in np.unique(obs[:, 0]):
        sel = obs[:, 0] == k
        p = poses[int(k)]
        Xc = X[sel] @ p.R.T + p.t
        uv = np.asarray(cams[int(k)].to_pycolmap().img_from_cam(Xc))
        err[sel] = np.linalg.norm(uv - keypoints[int(k)][obs[sel, 1]], axis=1)
    return err


def _rec_for(S: dict, poses: dict):
    import pycolmap

    from prago_cli.io.conventions import rigid_to_pycolmap

    rec = pycolmap.Reconstruction()
    for g in S["comp"]:
        rec.add_camera_with_trivial_rig(S["cameras"][g].to_pycolmap(g + 1))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=S["names"][g], keypoints=S["features"][g].keypoints, camera_id=g + 1, image_id=g + 1),
                                         rigid_to_pycolmap(poses[g]))
    return rec


def _rec_points(rec) -> tuple[list[np.ndarray], list[np.ndarray]]:
    pts, trs = [], []
    for _pid, p in rec.points3D.items():
        pts.append(np.asarray(p.xyz))
        trs.append(np.array([(e.image_id - 1, e.point2D_idx) for e in p.track.elements], dtype=np.int64))
    return pts, trs


TRI_METHODS = ("`triangulate_multi_view_point` + `ObservationManager.filter_all_points3D(4, 1.5)`",
               "`estimate_triangulation` (RANSAC) + `filter_all_points3D(4, 1.5)`")


def triangulation_for_subset(S: dict, R_abs: np.ndarray, centres: np.ndarray, T: dict) -> dict:
    import pycolmap

    from prago_cli.geometry.rigid import Rigid3
    from prago_cli.stages.triangulation import TriangulationConfig, build_tracks, triangulate_tracks, verify_matches_with_poses

    cfg = TriangulationConfig()
    comp, cams, feats, nrm = S["comp"], S["cameras"], S["features"], S["normalised"]
    poses = {g: Rigid3(R_abs[k], -R_abs[k] @ centres[k]) for k, g in enumerate(comp)}
    # tracks as pipeline.triangulate_model builds them: verified inliers of the edges, the translation
    # stage's inliers, and every pair's putative matches re-verified against the poses
    seeds = {e: S["pairs"][e].inlier_matches for e in S["graph_edges"]}
    seeds.update({e: m for e, m in T["t_inliers"].items() if e not in seeds})
    cset = set(comp)
    track_matches = {p: m for p, m in seeds.items() if p[0] in cset and p[1] in cset}
    if cfg.reverify_all_pairs:
        inside = {p: m for p, m in S["matches"].items() if p[0] in cset and p[1] in cset}
        verified = verify_matches_with_poses(inside, nrm, poses, [c.mean_focal for c in cams], cfg.max_epipolar_error_px)
        for p, m in verified.items():
            track_matches[p] = np.unique(np.concatenate([track_matches[p], m]), axis=0) if p in track_matches else m
    tracks, _ = build_tracks([len(f) for f in feats], track_matches)
    tracks = [t for t in tracks if np.isin(t[:, 0], comp).all()]
    kps = [f.keypoints for f in feats]
    out: dict[str, dict] = {"tracks": len(tracks), "observations": int(sum(len(t) for t in tracks))}

    t0 = time.perf_counter()
    xyz, kept, _errs = triangulate_tracks(tracks, cams, kps, nrm, poses, cfg)
    dt = time.perf_counter() - t0
    e = _reproj(list(xyz), kept, poses, cams, kps)
    out["prago"] = {"points": len(kept), "observations": int(len(e)), "err_sum": float(e.sum()), "time_s": dt}

    # pycolmap's filter on prago's own output
    rec = _rec_for(S, poses)
    for X, t in zip(xyz, kept):
        rec.add_point3D(np.asarray(X), pycolmap.Track([pycolmap.TrackElement(int(a) + 1, int(b)) for a, b in t]))
    t0 = time.perf_counter()
    removed = pycolmap.ObservationManager(rec).filter_all_points3D(cfg.max_reproj_error_px, cfg.min_tri_angle_deg)
    out["filter_on_prago"] = {"observations_removed": int(removed), "points_left": rec.num_points3D(), "time_s": time.perf_counter() - t0}

    pycams = {g: cams[g].to_pycolmap(g + 1) for g in comp}
    P = {g: poses[g].matrix()[:3] for g in comp}
    rigs = {g: pycolmap.Rigid3d(pycolmap.Rotation3d(poses[g].R), poses[g].t) for g in comp}
    rays_of = {}
    for g in comp:
        r = np.c_[nrm[g], np.ones(len(nrm[g]))]
        rays_of[g] = r / np.linalg.norm(r, axis=1, keepdims=True)
    for label in TRI_METHODS:
        rec = _rec_for(S, poses)
        t0 = time.perf_counter()
        for t in tracks:
            ims = [int(a) for a in t[:, 0]]
            if label == TRI_METHODS[0]:
                X = pycolmap.triangulate_multi_view_point([P[a] for a in ims], np.stack([rays_of[a][int(b)] for a, b in t]))
                obs = t
            else:
                opts = pycolmap.EstimateTriangulationOptions()
                opts.ransac.random_seed = 0
                r = pycolmap.estimate_triangulation(np.stack([kps[a][int(b)] for a, b in t]), [rigs[a] for a in ims], [pycams[a] for a in ims], opts)
                X, obs = (None, None) if r is None else (r["xyz"], t[np.asarray(r["inliers"], bool)])
            if X is None or len(obs) < 2:
                continue
            rec.add_point3D(np.asarray(X, float).reshape(3), pycolmap.Track([pycolmap.TrackElement(int(a) + 1, int(b)) for a, b in obs]))
        t1 = time.perf_counter()
        pycolmap.ObservationManager(rec).filter_all_points3D(cfg.max_reproj_error_px, cfg.min_tri_angle_deg)
        t2 = time.perf_counter()
        pts, trs = _rec_points(rec)
        e = _reproj(pts, trs, poses, cams, kps)
        out[label] = {"points": len(pts), "observations": int(len(e)), "err_sum": float(e.sum()), "time_s": t2 - t0,
                      "triangulate_s": t1 - t0, "filter_s": t2 - t1}
    return out


# ------------------------------------------------------------------------------------- per set 5-7


def bench_subsets(sd: SetData) -> tuple[list[dict], dict]:
    rot_runs, pos_runs, tri_runs, skipped = [], [], [], []
    full = 0
    for gid, names in sd.subsets.items():
        t0 = time.perf_counter()
        try:
            S = subset_inputs(sd, names)
            if S is None:
                skipped.append({"subset": gid, "why": "no view-graph edge"})
                continue
            rot, R_prago = rotations_for_subset(S, sd)
            pos, C_prago, T = positions_for_subset(S, sd, R_prago)
            tri = triangulation_for_subset(S, R_prago, C_prago, T)
        except Exception as err:  # noqa: BLE001  (one subset must not sink the set; it is listed)
            skipped.append({"subset": gid, "why": repr(err)})
            print(f"bench: {sd.dataset.name} {gid} failed: {err!r}", file=sys.stderr, flush=True)
            continue
        full += len(S["comp"]) == len(names)
        for d in (rot, pos, tri):
            d["subset"] = gid
        rot_runs.append(rot)
        pos_runs.append(pos)
        tri_runs.append(tri)
        print(f"{sd.dataset.name} {gid}: {len(S['comp'])} images; rot prago {rot[ROT_METHODS[1]]['rot_mean_deg']:.3f} "
              f"GLOMAP {rot[ROT_METHODS[2]]['rot_mean_deg']:.3f} deg; pos prago {pos['prago']['pos_mean_m']} "
              f"GLOMAP {pos[POS_METHODS[0]]['pos_mean_m']}; {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    k = len(rot_runs)
    data = (f"{sd.dataset.name}: {k} subsets" + (f" ({full} with all 8 in the component)" if full < k else "")
            + (f", {len(skipped)} skipped" if skipped else ""))
    rows: list[dict] = []
    if not k:
        return rows, {"skipped": skipped}

    # 5. rotation averaging
    def rsum(label):
        e = [r[label]["rot_mean_deg"] for r in rot_runs]
        return {"median_deg": _median(e), "share_below_5": float(np.mean(np.array(e) < 5.0)), "time_s": _median([r[label]["time_s"] for r in rot_runs]),
                "failures": int(sum(r[label]["failed"] for r in rot_runs)),
                "per_subset": e}

    rs = {m: rsum(m) for m in ROT_METHODS}
    cell = lambda s: f"med {s['median_deg']:.3f}°, {100 * s['share_below_5']:.0f} % <5°" + (f", {s['failures']} failed" if s["failures"] else "")  # noqa: E731
    for prago_label in ROT_METHODS[:2]:
        for lib_label in ROT_METHODS[2:]:
            if prago_label == ROT_METHODS[0] and lib_label not in (ROT_METHODS[5],):
                continue  # the consensus-score path is compared with the like-for-like multi-start only
            p, s = rs[prago_label], rs[lib_label]
            wins = sum(a < b - 1e-3 for a, b in zip(p["per_subset"], s["per_subset"]))
            loses = sum(a > b + 1e-3 for a, b in zip(p["per_subset"], s["per_subset"]))
            rows.append(_row("5 rotation averaging", data, prago_label, lib_label, cell(p), cell(s), p["time_s"], s["time_s"],
                             _accuracy(p["median_deg"], s["median_deg"], "°", tol=0.002) + f"; prago better on {wins}, worse on {loses} subsets; "
                             + _speed(p["time_s"], s["time_s"])))

    # 6. positioning
    def psum(label):
        e = [r[label]["pos_mean_m"] for r in pos_runs]
        e = [x if x is not None else float("inf") for x in e]
        return {"median_m": _median(e), "time_s": _median([r[label]["time_s"] for r in pos_runs]), "per_subset": e,
                "failures": int(sum(x == float("inf") for x in e))}

    from prago_cli.stages.translation_averaging import PointPositioningConfig

    max_tracks = PointPositioningConfig().max_tracks
    pp = psum("prago")
    pp["bata_median_m"] = _median([r["prago"]["bata_pos_mean_m"] for r in pos_runs])
    for label in POS_METHODS:
        s = psum(label)
        s["build_s"] = _median([r[label]["build_s"] for r in pos_runs])
        wins = sum(a < b - 1e-4 for a, b in zip(pp["per_subset"], s["per_subset"]))
        loses = sum(a > b + 1e-4 for a, b in zip(pp["per_subset"], s["per_subset"]))
        n3 = float(np.mean([r["tracks"]["3plus"] for r in pos_runs]))
        rows.append(_row("6 positioning", data + f", {n3:.0f} tracks of 3+ views/subset (GLOMAP uses all, prago the {max_tracks} longest)",
                         "`average_translations` (BATA) + `refine_positions_with_points`", label,
                         f"med {pp['median_m']:.4f} m (BATA alone {pp['bata_median_m']:.4f})",
                         f"med {s['median_m']:.4f} m" + (f", {s['failures']} failed" if s["failures"] else ""),
                         pp["time_s"], s["time_s"],
                         _accuracy(pp["median_m"], s["median_m"], " m", tol=2e-4, nd=4) + f"; prago better on {wins}, worse on {loses} subsets; "
                         + _speed(pp["time_s"], s["time_s"]) + f" (+{_fmt_time(s['build_s'])} to build the Reconstruction)"))

    # 7. triangulation
    def tsum(label):
        pts = float(np.mean([r[label]["points"] for r in tri_runs]))
        obs = float(np.mean([r[label]["observations"] for r in tri_runs]))
        err = float(sum(r[label]["err_sum"] for r in tri_runs) / max(sum(r[label]["observations"] for r in tri_runs), 1))
        return {"points": pts, "observations": obs, "mean_err_px": err, "time_s": _median([r[label]["time_s"] for r in tri_runs])}

    tp = tsum("prago")
    tcell = lambda s: f"{s['points']:.0f} pts, {s['observations']:.0f} obs, {s['mean_err_px']:.3f} px"  # noqa: E731
    for label in TRI_METHODS:
        s = tsum(label)
        kept = 100.0 * (tp["observations"] - s["observations"]) / max(s["observations"], 1)
        rows.append(_row("7 triangulation + filter", data + f", {np.mean([r['tracks'] for r in tri_runs]):.0f} tracks/subset",
                         "`triangulate_tracks` (DLT, drop worst obs, 4 px, 1.5°)", label, tcell(tp), tcell(s), tp["time_s"], s["time_s"],
                         (f"kept: {'prago' if kept > 0 else 'library'} ({abs(kept):.1f} % more observations); " if abs(kept) >= 0.05
                          else "kept: same observations; ")
                         + _accuracy(tp["mean_err_px"], s["mean_err_px"], " px", tol=0.005) + "; " + _speed(tp["time_s"], s["time_s"])))
    removed = [r["filter_on_prago"]["observations_removed"] for r in tri_runs]
    t_f = _median([r["filter_on_prago"]["time_s"] for r in tri_runs])
    rows.append(_row("7 triangulation + filter", data, "prago's output (its own filter applied)", "`filter_all_points3D(4, 1.5)` on it",
                     tcell(tp), f"removes {sum(removed)} observations in all", tp["time_s"], t_f,
                     "consistent: pycolmap's filter finds nothing left to remove" if sum(removed) == 0
                     else f"pycolmap's filter removes {sum(removed)} more observations"))
    return rows, {"rotation_averaging": {"summary": {k_: {a: b for a, b in v.items()} for k_, v in rs.items()}, "runs": rot_runs},
                  "positioning": {"prago": pp, "runs": pos_runs},
                  "triangulation": {"prago": tp, "runs": tri_runs}, "skipped": skipped}


# -------------------------------------------------------------------------------------------- main


def print_table(rows: list[dict]) -> None:
    print("| piece | data | prago | library | prago: accuracy | library: accuracy | prago: time | library: time | better |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['piece']} | {r['data']} | {r['prago']} | {r['library']} | {r['accuracy_prago']} | {r['accuracy_library']} | "
              f"{_fmt_time(r['time_prago_s'])} | {_fmt_time(r['time_library_s'])} | {r['better']} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", nargs="+", default=list(SETS), choices=SETS)
    ap.add_argument("--limit", type=int, default=None, help="subsets per set (default: all 20)")
    ap.add_argument("--json", type=Path, default=None, help="write every number measured here")
    args = ap.parse_args(argv)
    data_root = require_shared_data(SHARED_DATA)
    for s in args.sets:
        if not (data_root / s / "subsets.json").is_file():
            require_shared_data(data_root / s / "subsets.json")  # exits with the bench's message
    import cv2
    import pycolmap
    import scipy

    pycolmap.logging.minloglevel = 2
    t_start = time.perf_counter()
    rows: list[dict] = []
    raw: dict = {"versions": {"pycolmap": pycolmap.__version__, "scipy": scipy.__version__, "numpy": np.__version__, "opencv": cv2.__version__,
                              "python": platform.python_version()}, "argv": sys.argv[1:]}

    def piece(name, fn, *a):
        try:
            r, d = fn(*a)
        except Exception as err:  # noqa: BLE001  (a piece whose prago API moved must not hide the others)
            r, d = [_row(name, "-", "-", "-", "-", "-", None, None, f"error: {type(err).__name__}: {err}")], {"error": repr(err)}
            print(f"bench: {name} failed: {err!r}", file=sys.stderr)
        rows.extend(r)
        return d

    raw["sim3"] = piece("1 Sim(3) alignment", bench_sim3)
    raw["rotations"] = piece("2 rotations", bench_rotations)
    raw["components"] = piece("3 connected components", bench_components)
    try:
        raw["skip_initialization"] = check_skip_initialization()
    except Exception as err:  # noqa: BLE001
        raw["skip_initialization"] = {"error": repr(err)}
    raw["sets"] = {}
    for s in args.sets:
        sd = SetData(data_root / s, args.limit)
        raw["sets"][s] = {"subsets": list(sd.subsets)}
        raw["sets"][s]["pairs"] = piece("4 relative pose", bench_pairs, sd)
        raw["sets"][s]["subset_pieces"] = piece("5-7 " + s, bench_subsets, sd)
    rows.sort(key=lambda r: r["piece"].split()[0])  # piece order, sets in the order given
    raw["rows"] = rows
    raw["total_s"] = time.perf_counter() - t_start

    import os

    print(f"# prago's hand-written pieces against pycolmap {pycolmap.__version__} / scipy {scipy.__version__}\n")
    counts = ", ".join(f"{name}: {len(v['subsets'])}" for name, v in raw["sets"].items())
    command = " ".join(["python bench/bench_vs_pycolmap.py", *sys.argv[1:]])
    print(f"`{command}` ({os.cpu_count()} cores, "
          f"load {os.getloadavg()[0]:.1f}; numpy {np.__version__}, OpenCV {cv2.__version__}; {raw['total_s'] / 60:.1f} min). "
          "Rows 4-7: the seeded 8-image subsets "
          f"({counts}), prago's SIFT features and matches.\n")
    print_table(rows)
    si = raw["skip_initialization"]
    print("\npycolmap API facts checked by this run:\n")
    if "error" in si:
        print(f"- `RotationEstimatorOptions.skip_initialization`: check failed ({si['error']})")
    elif not si["exists"]:
        print("- `RotationEstimatorOptions.skip_initialization` does not exist in this pycolmap")
    else:
        print(f"- `RotationEstimatorOptions.skip_initialization` exists and is {'honoured' if si['honoured'] else 'NOT honoured'}: with the "
              f"frames registered at the start rotations and 0 L1/IRLS iterations, `run_rotation_averaging` returns the start "
              f"(largest change {_fmt_e(si['zero_iterations_max_change'])}); on a 6-camera test graph started {si['start_rel_err_deg']:.2f}° "
              f"off it converges to {si['skip_init_rel_err_deg']:.3f}° (own initialisation {si['own_init_rel_err_deg']:.3f}°). With "
              "deregistered frames (as `glomap_rotation_averaging` builds them) the start is ignored.")
    print("- `run_global_positioning(options, pose_graph, reconstruction)` can be driven from Python (row 6 does): a "
          "Reconstruction with registered frames at the given rotations, images with their keypoints as `points2D`, "
          "`points3D` with the tracks (xyz 0: `generate_random_points` starts them at random), a PoseGraph of the pairs; it "
          "leaves the rotations unchanged and moves only positions and points; `use_gpu=False`, `random_seed=0` (CPU) "
          "reproduce a run to about 1e-11 (not bit for bit).")
    sim = raw.get("sim3", {})
    if sim.get("pycolmap_none"):
        print(f"- `estimate_sim3d(src, tgt)` returned None on {sim['pycolmap_none']} of row 1's 200 cases, "
              f"{sim['pycolmap_none_coplanar']} of them among the 20 with coplanar source points (3-100 points), where "
              "Umeyama's SVD with the reflection correction still answers.")
    print("- `triangulate_multi_view_point(cams_from_world 3x4 list, cam_rays)` expects unit-norm rays (z = 1 rays give biased points).")
    print("- `ObservationManager(rec).filter_all_points3D(max_reproj_error_px, min_tri_angle_deg)` removes observations (and "
          "points left with fewer than 2) and returns the number of observations removed; it never re-triangulates.")
    print("- `estimate_relative_pose(camera1, points2D1, camera2, points2D2, RANSACOptions)` takes pixels and `max_error` in pixels "
          "(default 4), returns `{cam2_from_cam1, num_inliers, inlier_mask}` or None and does no final refinement.")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(raw, indent=1, default=lambda o: o.tolist() if isinstance(o, np.ndarray) else float(o) if isinstance(o, np.generic) else str(o)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

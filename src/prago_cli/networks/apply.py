"""The networks inside ``prago run``: refine the pairs of a view graph, average rotations with RAGO.

Entry points :func:`refine_pairs` and :func:`rago_rotations`; both return data and leave the
classical path to the caller when a graph is outside what the networks take.
"""

from __future__ import annotations

import contextlib

from dataclasses import dataclass, replace

import numpy as np

from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import quat_to_matrix
from prago_cli.networks.inputs import build_graph
from prago_cli.types import CameraSpec, ImageBoxes, PairGeometry, StrChoice


class NetworkUse(StrChoice):
    AUTO = "auto"  # whenever the weights load
    ON = "on"
    OFF = "off"


class NetworkConsult(StrChoice):
    NEEDED = "needed"  # auto settings consult the networks only where strong pairs do not hold every camera
    ALWAYS = "always"  # auto settings consult them on every graph (their weights loaded from the start)


@dataclass(frozen=True)
class NetworksConfig:
    refine: NetworkUse = NetworkUse.AUTO  # auto: the refinement network whenever its weights load | on | off (--refine/--no-refine)
    # needed: under auto, the refinement and averaging networks (and torch) only for a view graph that strong pairs
    # do not hold (networks.guard.consult_decision) | always
    consult: NetworkConsult = NetworkConsult.NEEDED
    confidence: NetworkUse = NetworkUse.AUTO  # the per-camera confidence (numpy, no torch): auto whenever its weights are found | on | off
    # the edge-reliability network (numpy, no torch; stages.edge_reliability): off (the default) | auto whenever its
    # weights are found | on. A judged pair under edge_threshold has its weight in the rotation averaging (the
    # inlier count) multiplied by its probability, at least edge_weight_floor; a pair under edge_bridge_threshold
    # that would join parts which the pairs at edge_threshold or more leave apart is left out
    # (stages.edge_reliability.drop_unreliable; 0 leaves every pair in). Off by default: measured on real_train
    # leave-one-scene-out (docs/networks.md), the weights lower the mean rotation error by 3 % but move the TUM
    # dev median 0.6023 -> 0.6045 deg; cutting bridges at 0.1 leaves 80 % of the cameras registered, and prago eval
    # counts the rest as failures.
    edges: NetworkUse = NetworkUse.OFF
    edge_threshold: float = 0.5
    edge_bridge_threshold: float = 0.0
    edge_weight_floor: float = 0.01
    # issue #17 item 2: each verified pair that the edge network puts under edge_threshold also gets candidate poses
    # (stages.two_view.alternative_poses: the 5-point inside matched boxes, at a looser threshold, on the matches its
    # pose leaves out), and the network's best candidate replaces the pair's pose where its probability is higher by
    # more than edge_alternatives_margin (stages.edge_reliability.choose_alternatives). Off: measured on real_train
    # leave-one-scene-out (docs/networks.md), it lowers the pooled mean 2-5 % (fox most) but moves moldGoldCape's
    # median 27.3 -> 31.0 deg, and the ground truth's own choice among these candidates gets no further.
    edge_alternatives: bool = False
    edge_alternatives_margin: float = 0.2
    # the candidates tried (stages.two_view.ALTERNATIVE_KINDS). Not "second" by default: it runs USAC on the pair's
    # outliers, which takes all its iterations (on 6 fox graphs 7.1 s of the 8.7 s the three kinds cost), and on the
    # lab's 320 real_train graphs it moved the pooled mean only 20.98 -> 20.94 deg
    edge_alternative_kinds: tuple[str, ...] = ("in_boxes", "loose")
    weights_dir: str | None = None  # default: $PRAGO_WEIGHTS_DIR, the packaged weights, the repository's weights/
    rago_iterations: int | None = None  # iterations of the averaging network; None: what the weights were trained for
    max_cameras: int = 500  # larger graphs take the classical path
    min_box_matches: int = 1  # pairs need matched boxes to be refined
    # a network's answer (a refined pair, averaged rotations) replaces the classical one only when it explains
    # this much more of the image matches (1 %: a few matches out of thousands is noise, measured on
    # strecha_fountain subsets)
    margin: float = 1.01
    # where only attach-tier pairs (under TwoViewConfig.min_inliers inliers) hold parts of a component
    # together, the averaging network places the parts and IRLS keeps the rotations within each part (the
    # image matches cannot judge between the parts; measured on the TUM subsets and the synthetic bench)
    arrange_parts: bool = True

    def __post_init__(self) -> None:
        if not 0.0 <= self.edge_bridge_threshold <= self.edge_threshold <= 1.0 or not 0.0 < self.edge_weight_floor <= 1.0:
            raise ValueError("need 0 <= edge_bridge_threshold <= edge_threshold <= 1 and 0 < edge_weight_floor <= 1")
        if not 0.0 <= self.edge_alternatives_margin < 1.0:
            raise ValueError("need 0 <= edge_alternatives_margin < 1")
        from prago_cli.stages.two_view import ALTERNATIVE_KINDS

        if not self.edge_alternative_kinds or any(k not in ALTERNATIVE_KINDS for k in self.edge_alternative_kinds):
            raise ValueError(f"edge_alternative_kinds: one or more of {', '.join(ALTERNATIVE_KINDS)}")


class inference:
    """The block that runs a scripted module in ``prago run``: no autograd, one thread, no JIT optimisation.

    The graphs are tiny: extra threads only cost overhead (measured 0.04 s against 0.2-0.5 s for 8 RAGO
    iterations on an 8-camera graph), and TorchScript's profiling executor spends its first calls
    recording and optimising (measured 123 ms for the first refinement call against 7 ms in the plain
    interpreter), which a run that calls each module once never earns back. Restores both settings.
    """

    def __enter__(self):
        import torch

        self.before = torch.get_num_threads()
        torch.set_num_threads(1)
        self._stack = contextlib.ExitStack()
        self._stack.enter_context(torch.no_grad())
        self._stack.enter_context(torch.jit.optimized_execution(False))
        return self

    def __exit__(self, *exc):
        import torch

        self._stack.close()
        torch.set_num_threads(self.before)


def run_module(module, *args):
    """Call a scripted module on numpy arrays (and plain ints), under :class:`inference`; returns its
    outputs as numpy arrays (tuples and lists kept). ``module`` may also be a
    :class:`~prago_cli.networks.worker.RemoteModule`, which runs the same call in the worker process."""
    if hasattr(module, "remote_call"):
        return module.remote_call(args)
    import torch

    def to_numpy(x):
        if isinstance(x, torch.Tensor):
            return x.numpy()
        if isinstance(x, (list, tuple)):
            return type(x)(to_numpy(v) for v in x)
        return x

    with inference():
        out = module(*[torch.from_numpy(a) if isinstance(a, np.ndarray) else a for a in args])
    return to_numpy(out)


def _normaliser(camera: CameraSpec):
    from prago_cli.stages.two_view import normalise_keypoints

    return lambda xy: normalise_keypoints(camera, xy)


def refine_pairs(
    module,
    pairs: dict[tuple[int, int], PairGeometry],
    selected: list[tuple[int, int]],
    cameras: list[CameraSpec],
    boxes: list[ImageBoxes],
) -> tuple[dict[tuple[int, int], PairGeometry], dict]:
    """Refine the poses of ``selected`` pairs with the refinement network.

    Returns (a copy of ``pairs`` with refined ``cam2_from_cam1`` for those pairs, a report with the
    number of pairs refined, how many flips the network chose and the mean rotation change in degrees).
    """
    todo = [p for p in sorted(selected) if pairs[p].cam2_from_cam1 is not None and len(pairs[p].box_matches) > 0]
    if not todo:
        return pairs, {"refined_pairs": 0}
    nodes = sorted({k for p in todo for k in p})
    local = {g: k for k, g in enumerate(nodes)}
    intr = [(cameras[g].mean_focal, cameras[g].width, cameras[g].height) for g in nodes]
    graph = build_graph(
        intr, [_normaliser(cameras[g]) for g in nodes], [boxes[g].xyxy for g in nodes],
        [(local[i], local[j]) for i, j in todo], [pairs[p].cam2_from_cam1 for p in todo],
        [pairs[p].box_matches.pairs for p in todo],
        [(pairs[p].num_inliers, pairs[p].num_used, len(pairs[p].box_matches), pairs[p].median_tri_angle_deg) for p in todo],
    )
    pose, logits = run_module(module, *graph.refine_arrays())
    pose = pose.astype(np.float64)
    out = dict(pairs)
    changes = []
    keep_threshold = float(getattr(module, "keep_threshold", 0.0))
    for k, p in enumerate(todo):
        if logits[k, 2] > keep_threshold:  # the gate keeps the input: keep it exactly (no float32 round trip)
            changes.append(0.0)
            continue
        R = quat_to_matrix(pose[k, :4])
        t = pose[k, 4:7] / max(np.linalg.norm(pose[k, 4:7]), 1e-12)
        old = pairs[p].cam2_from_cam1
        changes.append(np.degrees(np.arccos(np.clip((np.trace(old.R.T @ R) - 1) / 2, -1, 1))))
        out[p] = replace(pairs[p], cam2_from_cam1=Rigid3(R, t))
    act = logits[:, 2] <= keep_threshold
    return out, {
        "refined_pairs": len(todo), "kept_pairs": int((~act).sum()),
        "twist_flips": int(((logits[:, 0] > 0) & act).sum()), "t_sign_flips": int(((logits[:, 1] > 0) & act).sum()),
        "mean_rotation_change_deg": float(np.mean(changes)), "max_rotation_change_deg": float(np.max(changes)),
    }


def rago_rotations(
    module, n: int, edges: np.ndarray, rel: np.ndarray, support: np.ndarray, init: np.ndarray, iterations: int
) -> np.ndarray:
    """RAGO-style averaging from ``init`` (N, 3, 3) over edges (E, 2) with ``cam_j_from_cam_i`` rotations
    (E, 3, 3) and (E, 5) support features; both directions are added here. Returns (N, 3, 3)."""
    E = len(edges)
    ei = np.ascontiguousarray(np.concatenate([edges, edges[:, ::-1]]).astype(np.int64))
    R = np.concatenate([rel, np.swapaxes(rel, 1, 2)]).astype(np.float32)
    feat = np.concatenate([support, support]).astype(np.float32)
    assert ei.shape[0] == 2 * E
    nodes, _ = run_module(module, ei, R, feat, init.astype(np.float32), int(iterations))
    from prago_cli.geometry.rotations import project_to_so3

    return project_to_so3(nodes[-1].astype(np.float64))

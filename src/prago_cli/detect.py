"""``prago detect``: class-agnostic objectness proposals without a model file.

OpenCV's selective search (contrib ``ximgproc``) runs on a copy of each image whose longer side is
``max_side_px``; its rectangles are mapped back to the full image (corner-origin pixels, see
:func:`prago_cli.io.conventions.opencv_rects_to_xyxy`), filtered to object-like boxes (area between
``min_area_frac`` and ``max_area_frac`` of the image, aspect ratio at most ``max_aspect``), thinned by
greedy non-maximum suppression in selective search's rank order and cut to the ``top_n`` first. The
score of the box of rank ``k`` (0-based) is ``(top_n - k) / top_n``: 1 for the first, monotone in rank.
With ``top_n=30`` this is the recipe of the boxes shipped in ``../shared/data`` (Fast mode on a 320-px
copy, area 2-60 %, aspect <= 4, NMS 0.5, top 30). The default keeps 50: on the 20 TUM subsets of
``../shared/data`` ``prago run`` did better with 50 than with 30 over three seeds (``bench/bench_detect.py``;
fountain is at its floor with either), and the first 30 of the 50 are the 30.

Determinism: selective search ranks its regions with ``level * rand()`` (the C library's ``rand``, not
OpenCV's RNG, so ``cv2.setRNGSeed`` has no effect on it). :func:`detect_boxes` calls ``srand`` with a
value derived from ``cfg.seed`` just before each image, so an image's boxes depend only on the image
and the config: not on the other images, their order, or the number of worker processes.

Entry point: :func:`detect_boxes`; nothing here prints.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from prago_cli.errors import InputError
from prago_cli.io.conventions import opencv_rects_to_xyxy
from prago_cli.types import ImageBoxes, ImageInfo

Progress = Callable[[str, int, int], None]

METHODS = ("fast", "single", "quality")
PROGRESS_STAGE = "detect"


@dataclass(frozen=True)
class DetectConfig:
    """Selective-search proposals and their filtering (defaults: the shipped boxes' recipe)."""

    method: str = "fast"  # selective search strategy: "fast" | "single" (4-6x faster) | "quality" (slow)
    max_side_px: int = 320  # longer side of the copy searched (images are never upscaled)
    min_area_frac: float = 0.02  # smallest box, as a fraction of the image area
    max_area_frac: float = 0.60  # largest box, as a fraction of the image area
    max_aspect: float = 4.0  # largest max(w / h, h / w)
    nms_iou: float = 0.5  # a box overlapping a higher-ranked kept box by more IoU is dropped
    top_n: int = 50  # boxes kept per image (the shipped boxes: 30; 50 measured better on TUM with in-box matches, equal with all matches; 80 worse)
    seed: int = 0  # seeds selective search's ranking, per image
    workers: int = 1  # images processed in parallel (worker processes); results do not depend on it

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown selective-search method {self.method!r} ({' | '.join(METHODS)})")
        if not 0.0 <= self.min_area_frac < self.max_area_frac <= 1.0:
            raise ValueError("need 0 <= min_area_frac < max_area_frac <= 1")
        if self.max_aspect < 1.0 or self.top_n < 1 or self.max_side_px < 16 or self.workers < 1 or self.seed < 0:
            raise ValueError("need max_aspect >= 1, top_n >= 1, max_side_px >= 16, workers >= 1, seed >= 0")
        if not 0.0 < self.nms_iou <= 1.0:
            raise ValueError("need 0 < nms_iou <= 1")


@dataclass(frozen=True)
class _Task:
    index: int
    path: str
    width: int
    height: int


def detect_boxes(images: Sequence[ImageInfo], cfg: DetectConfig = DetectConfig(),
                 progress: Progress | None = None) -> list[ImageBoxes]:
    """Objectness proposals for each image, in the order of ``images``.

    Raises :class:`InputError` for an image OpenCV cannot decode. ``progress("detect", done, total)``
    is called as images finish.
    """
    tasks = [_Task(k, str(im.path), im.width, im.height) for k, im in enumerate(images)]
    results: list[ImageBoxes | None] = [None] * len(tasks)
    total = len(tasks)
    if progress:
        progress(PROGRESS_STAGE, 0, total)
    if cfg.workers == 1 or total <= 1:
        for done, task in enumerate(tasks, 1):
            results[task.index] = _unpack(_detect_task(task, cfg))
            if progress:
                progress(PROGRESS_STAGE, done, total)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn: OpenCV's thread pool must not be forked mid-use; each worker runs OpenCV single-threaded.
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(cfg.workers, total), mp_context=ctx, initializer=_init_worker) as pool:
            futures = {pool.submit(_detect_task, task, cfg): task for task in tasks}
            try:
                for done, fut in enumerate(as_completed(futures), 1):
                    results[futures[fut].index] = _unpack(fut.result())
                    if progress:
                        progress(PROGRESS_STAGE, done, total)
            except BaseException:  # a bad image or an interrupt: do not wait for the rest
                for fut in futures:
                    fut.cancel()
                raise
    return [r if r is not None else ImageBoxes.empty() for r in results]


# ------------------------------------------------------------------------------------------------ one image


def _init_worker() -> None:
    import cv2

    cv2.setNumThreads(1)


def _unpack(result: tuple) -> ImageBoxes:
    if result[0] == "error":
        raise InputError(result[1], path=result[2])
    xyxy, scores = result[1], result[2]
    n = len(scores)
    return ImageBoxes(xyxy=xyxy, scores=scores, labels=[None] * n, instances=[None] * n)


def _detect_task(task: _Task, cfg: DetectConfig) -> tuple:
    """Runs in a worker: ``("ok", xyxy, scores)`` or ``("error", message, path)`` (exceptions with a
    custom ``__init__`` do not survive pickling intact)."""
    try:
        xyxy, scores = detect_one(task.path, task.width, task.height, cfg)
    except InputError as err:
        return ("error", err.message, err.path)
    return ("ok", xyxy, scores)


def detect_one(path: str, width: int, height: int, cfg: DetectConfig) -> tuple[np.ndarray, np.ndarray]:
    """Proposals of one image: ``xyxy`` (K, 4) in prago pixels of the stored image and scores (K,)."""
    import cv2

    from prago_cli.io.images import read_image

    _, rgb = read_image(path)
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    h, w = bgr.shape[:2]
    if (w, h) != (width, height):  # the header lied; trust the pixels
        width, height = w, h
    factor = min(1.0, cfg.max_side_px / float(max(w, h)))
    small_w, small_h = max(1, round(w * factor)), max(1, round(h * factor))
    small = cv2.resize(bgr, (small_w, small_h), interpolation=cv2.INTER_AREA) if factor < 1.0 else bgr
    rects = _selective_search(small, cfg.method, cfg.seed)
    xyxy = opencv_rects_to_xyxy(rects, (width / small_w, height / small_h))
    keep = _object_like(xyxy, width, height, cfg)
    xyxy = xyxy[keep]
    kept = _greedy_nms(xyxy, cfg.nms_iou, cfg.top_n)
    xyxy = np.round(xyxy[kept], 3)
    scores = (cfg.top_n - np.arange(len(kept), dtype=np.float64)) / cfg.top_n
    return xyxy.reshape(-1, 4), scores


def _selective_search(bgr_small: np.ndarray, method: str, seed: int) -> np.ndarray:
    """Selective-search rectangles ``(x, y, w, h)`` in rank order, the ranking seeded by ``seed``."""
    import cv2

    ss = cv2.ximgproc.segmentation.createSelectiveSearchSegmentation()
    ss.setBaseImage(bgr_small)
    {"fast": ss.switchToSelectiveSearchFast, "single": ss.switchToSingleStrategy,
     "quality": ss.switchToSelectiveSearchQuality}[method]()
    cv2.setRNGSeed(int(seed))  # harmless; the ranking itself uses the C library's rand()
    _seed_c_rand(seed)
    rects = ss.process()
    return np.asarray(rects, dtype=np.int64).reshape(-1, 4)


_LIBC: ctypes.CDLL | None | bool = False  # False: not looked up yet; None: not found


def _seed_c_rand(seed: int) -> bool:
    """``srand`` of the C library OpenCV links; False where there is none to call (then not deterministic)."""
    global _LIBC
    if _LIBC is False:
        name = ctypes.util.find_library("c") or ctypes.util.find_library("msvcrt")
        try:
            _LIBC = ctypes.CDLL(name) if name else None
        except OSError:
            _LIBC = None
    if _LIBC is None:
        return False
    # glibc treats srand(0) as srand(1): shift so that every seed >= 0 gives its own sequence (seed 0 is
    # srand(1), the state of a fresh process, which is how the shipped boxes were made).
    _LIBC.srand(ctypes.c_uint((int(seed) + 1) & 0xFFFFFFFF))
    return True


def _object_like(xyxy: np.ndarray, width: int, height: int, cfg: DetectConfig) -> np.ndarray:
    bw, bh = xyxy[:, 2] - xyxy[:, 0], xyxy[:, 3] - xyxy[:, 1]
    area = bw * bh / float(width * height)
    aspect = np.maximum(bw, bh) / np.maximum(np.minimum(bw, bh), 1e-9)
    return (bw > 0) & (bh > 0) & (area >= cfg.min_area_frac) & (area <= cfg.max_area_frac) & (aspect <= cfg.max_aspect)


def _greedy_nms(xyxy: np.ndarray, iou_threshold: float, limit: int) -> np.ndarray:
    """Indices of the boxes kept by greedy NMS in the given (rank) order, at most ``limit``."""
    kept: list[int] = []
    area = (xyxy[:, 2] - xyxy[:, 0]) * (xyxy[:, 3] - xyxy[:, 1])
    for k in range(len(xyxy)):
        if kept:
            K = np.asarray(kept)
            ix = np.clip(np.minimum(xyxy[K, 2], xyxy[k, 2]) - np.maximum(xyxy[K, 0], xyxy[k, 0]), 0, None)
            iy = np.clip(np.minimum(xyxy[K, 3], xyxy[k, 3]) - np.maximum(xyxy[K, 1], xyxy[k, 1]), 0, None)
            inter = ix * iy
            if np.any(inter / (area[K] + area[k] - inter) > iou_threshold):
                continue
        kept.append(k)
        if len(kept) >= limit:
            break
    return np.asarray(kept, dtype=np.int64)

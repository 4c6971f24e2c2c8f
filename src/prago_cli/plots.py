"""Pictures: ``prago eval --plot`` and ``prago run --plot``. matplotlib is an optional extra.

matplotlib is imported only when a picture is drawn, through its object-oriented API on an Agg canvas
(no pyplot, no global backend switch), so importing prago never needs it and a user's own matplotlib
session is untouched. Without it, :func:`require_matplotlib` raises :class:`PlotUnavailable` (exit code 2,
a command line the installation cannot serve) naming ``pip install prago[plot]``.

* :func:`plot_eval`: per-camera rotation and position error histograms, natural and logarithmic count
  axes (the form of the PRAGO paper's figures), over one evaluation or several (``--summary``); when the
  runs carry per-camera confidences, a third row: the reliability diagram (observed frequency of rotation
  error < 5 deg per confidence bin against the diagonal, with each bin's count) and the confidences of
  the correct and the wrong cameras.
* :func:`plot_run`: the largest model seen from above: the plane is spanned by the two principal axes of
  the camera centres (PCA, so any world up axis works), viewed from the side the cameras' mean up vector
  points to. Left, the view graph: nodes at the camera centres labelled by image name, edges coloured
  by their support (5-point inliers for a :class:`~prago_cli.types.RunResult`, shared 3D points for a
  model read from disk) with a colour bar. Right, the camera frusta (small pyramids) and the sparse points.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any, Sequence

import numpy as np

from prago_cli.errors import EXIT_USAGE, InputError, PragoError

INSTALL_HINT = "pip install prago[plot]"
_DPI = 120
_MAX_POINTS = 6000


class PlotUnavailable(PragoError):
    """matplotlib is not installed (exit code 2: the option cannot be served by this installation)."""

    exit_code = EXIT_USAGE


def require_matplotlib():
    """The matplotlib module, or :class:`PlotUnavailable` with the install command."""
    try:
        import matplotlib
        from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: F401
    except ImportError:
        raise PlotUnavailable(f"--plot needs matplotlib, which is not installed: {INSTALL_HINT}") from None
    return matplotlib


def _figure(width_in: float, height_in: float):
    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=_DPI)  # fixed margins: one draw (a layout engine costs two)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, png: Path) -> Path:
    png = Path(png)
    if not png.absolute().parent.is_dir():
        raise InputError("the folder of the plot does not exist", path=png.absolute().parent)
    fig.savefig(str(png), format="png")
    return png


# ------------------------------------------------------------------------------------------------ eval


def plot_eval(result: dict | Sequence[dict], png: Path, title: str | None = None) -> Path:
    """Rotation and position error histograms (natural and log count) of an ``evaluate`` result (or a
    list of them: all their cameras together). Unregistered images are counted in the titles, not drawn."""
    results = [result] if isinstance(result, dict) else list(result)
    rot, pos, n_total = [], [], 0
    for r in results:
        for entry in r["per_image"].values():
            n_total += 1
            if entry["registered"]:
                rot.append(entry["rot_err_deg"])
                pos.append(entry["pos_err_m"])
    rot_a, pos_a = np.asarray(rot, float), np.asarray(pos, float)
    conf = [(e["confidence"], e["rot_err_deg"]) for r in results for e in r["per_image"].values()
            if e["registered"] and e.get("confidence") is not None]
    fig = _figure(10.0, 10.5 if conf else 7.0)
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    axes = fig.subplots(3 if conf else 2, 2)
    if conf:
        fig.subplots_adjust(left=0.07, right=0.98, bottom=0.06, top=0.93, hspace=0.45, wspace=0.2)
        _draw_reliability(axes[2, 0], axes[2, 1], np.array([c for c, _ in conf]), np.array([e for _, e in conf]))
    else:
        fig.subplots_adjust(left=0.07, right=0.98, bottom=0.08, top=0.90, hspace=0.4, wspace=0.2)
    unreg = n_total - len(rot_a)
    for row, (values, unit, label, colour) in enumerate(
        ((rot_a, "°", "rotation error (deg)", "tab:green"), (pos_a, " m", "position error (GT units)", "tab:purple"))
    ):
        edges = _bins(values)
        for col, log in enumerate((False, True)):
            ax = axes[row, col]
            peak = 1
            if len(values):
                counts, _, _ = ax.hist(values, bins=edges, color=colour, alpha=0.75, edgecolor="white", linewidth=0.5)
                peak = max(int(counts.max()), 1)
                ax.axvline(float(np.median(values)), color="black", linestyle="--", linewidth=1,
                           label=f"median {np.median(values):.3g}{unit}")
                ax.axvline(float(np.mean(values)), color="tab:red", linestyle=":", linewidth=1.2,
                           label=f"mean {np.mean(values):.3g}{unit} (registered)")
                ax.legend(loc="upper right", fontsize=8)
            else:
                ax.text(0.5, 0.5, "no registered image", ha="center", va="center", transform=ax.transAxes)
            if log:
                ax.set_yscale("log")
                ax.set_ylim(0.7, peak * 5.0)  # headroom for the legend
                ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
                ax.yaxis.set_minor_formatter(FuncFormatter(lambda v, _: ""))
            else:
                ax.set_ylim(0, peak * 1.35)
                ax.yaxis.set_major_locator(MaxNLocator(integer=True))
            ax.set_xlabel(label)
            ax.set_ylabel("cameras (log scale)" if log else "cameras")
            ax.set_title(f"{label.split(' (')[0]}, {'logarithmic' if log else 'natural'} frequency axis", fontsize=10)
    runs = f"{len(results)} runs, " if len(results) > 1 else ""
    fig.suptitle(title or f"prago eval: {runs}{n_total} cameras, {len(rot_a)} registered"
                 + (f" ({unreg} unregistered, not drawn)" if unreg else ""), fontsize=11)
    return _save(fig, png)


def _draw_reliability(ax, ax_hist, conf: np.ndarray, rot_err: np.ndarray) -> None:
    """Reliability diagram (bars: observed frequency of the event per bin, counts above them) and the
    histograms of the confidences of the correct and the wrong cameras."""
    from matplotlib.ticker import MaxNLocator

    from prago_cli.evaluation import CONFIDENCE_THRESHOLD_DEG, confidence_metrics

    m = confidence_metrics(conf, rot_err)
    tau = m["threshold_deg"]
    width = 1.0 / len(m["bins"])
    ax.plot([0, 1], [0, 1], color="0.4", linestyle="--", linewidth=1, label="perfect calibration")
    for b in m["bins"]:
        if not b["count"]:
            continue
        ax.bar(b["lo"], b["frequency"], width=width, align="edge", color="tab:blue", alpha=0.7, edgecolor="white")
        ax.plot(b["mean_confidence"], b["frequency"], "o", color="tab:red", markersize=4)
        ax.annotate(f"n={b['count']}", (b["lo"] + width / 2, b["frequency"]), textcoords="offset points", xytext=(0, 3),
                    ha="center", fontsize=7)
    ax.plot([], [], "o", color="tab:red", markersize=4, label="bin mean confidence")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.38)  # headroom: the counts, then the legend above them
    ax.set_yticks(np.linspace(0.0, 1.0, 6))
    ax.set_xlabel("predicted confidence")
    ax.set_ylabel(f"share with rotation error < {tau:g}°")
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    ax.set_title(f"reliability: {m['n_images']} cameras, ECE {fmt(m['ece'])}, AUROC {fmt(m['auroc'])}", fontsize=10)
    ax.legend(loc="upper left", fontsize=8, ncol=2)
    ok = rot_err < CONFIDENCE_THRESHOLD_DEG
    edges = np.linspace(0.0, 1.0, len(m["bins"]) + 1)
    ax_hist.hist([conf[ok], conf[~ok]], bins=edges, stacked=True, color=["tab:green", "tab:red"], alpha=0.75,
                 edgecolor="white", label=[f"error < {tau:g}° ({int(ok.sum())})", f"error >= {tau:g}° ({int((~ok).sum())})"])
    ax_hist.set_xlim(0, 1)
    ax_hist.set_ylim(0, ax_hist.get_ylim()[1] * 1.3)  # headroom for the legend
    ax_hist.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax_hist.set_xlabel("predicted confidence")
    ax_hist.set_ylabel("cameras")
    ax_hist.set_title("confidence of the correct and the wrong cameras", fontsize=10)
    ax_hist.legend(loc="upper left", fontsize=8)


def _bins(values: np.ndarray, n: int = 30) -> np.ndarray:
    top = float(values.max()) if len(values) else 1.0
    top = top * 1.05 if top > 0 else 1.0
    return np.linspace(0.0, top, n + 1)


# ------------------------------------------------------------------------------------------------ run


@dataclass
class _Scene:
    names: list[str]
    centres: np.ndarray  # (n, 3) world
    world_from_cam_R: np.ndarray  # (n, 3, 3)
    corner_rays: np.ndarray  # (n, 4, 3) camera-frame rays through the image corners, z = 1
    edges: list[tuple[int, int, float]]  # local indices, support
    support_label: str
    edge_kind: str  # what an edge is, for the title
    points: np.ndarray  # (P, 3)
    note: str


def plot_run(result: Any, png: Path, model_dir: Path | None = None, title: str | None = None) -> Path:
    """View graph and camera frusta of the largest model, seen from above (see the module docstring).

    ``result``: a :class:`~prago_cli.types.RunResult`, or the output folder of ``prago run`` (its
    ``prago_run.json`` and model ``0``) or a COLMAP model folder (``model_dir`` picks another model).
    """
    scene = _scene_from_result(result) if not isinstance(result, (str, Path)) else _scene_from_folder(Path(result), model_dir)
    fig = _figure(14.0, 6.6)
    ax_graph, ax_cams = fig.subplots(1, 2)
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.09, top=0.89, wspace=0.12)
    a1, a2, normal = _view_axes(scene)
    origin = scene.centres.mean(axis=0)
    P = lambda X: np.stack([(X - origin) @ a1, (X - origin) @ a2], axis=-1)  # noqa: E731
    xy = P(scene.centres)
    extent = _extent(scene.centres)
    _draw_graph(ax_graph, scene, xy, fig)
    _draw_frusta(ax_cams, scene, P, xy, extent)
    for ax in (ax_graph, ax_cams):
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("first principal axis of the camera centres")
        ax.set_ylabel("second principal axis")
        ax.grid(True, linewidth=0.3, alpha=0.5)
    ax_graph.set_title("view graph (seen from above)", fontsize=10)
    ax_cams.set_title(f"camera frusta and {len(scene.points)} sparse points", fontsize=10)
    fig.suptitle(title or f"prago run: {len(scene.names)} cameras, {len(scene.edges)} {scene.edge_kind}{scene.note}", fontsize=11)
    return _save(fig, png)


def _draw_graph(ax, scene: _Scene, xy: np.ndarray, fig) -> None:
    from matplotlib.collections import LineCollection

    if scene.edges:
        edges = sorted(scene.edges, key=lambda e: e[2])  # strongest drawn last, on top
        segs = [[xy[a], xy[b]] for a, b, _ in edges]
        support = np.array([s for _, _, s in edges], float)
        lc = LineCollection(segs, cmap="viridis", linewidths=2.2, zorder=1)
        lc.set_array(support)
        lc.set_clim(float(support.min()), float(max(support.max(), support.min() + 1)))
        ax.add_collection(lc)
        fig.colorbar(lc, ax=ax, label=scene.support_label, shrink=0.85)
    ax.scatter(xy[:, 0], xy[:, 1], s=60, color="tab:red", edgecolor="black", zorder=4)
    mid = 0.5 * (xy[:, 0].min() + xy[:, 0].max()) if len(xy) else 0.0
    for (x, y), name in zip(xy, scene.names):
        right = x > mid  # labels point inwards, so they stay inside the axes
        ax.annotate(_short(name), (x, y), textcoords="offset points", xytext=(-6 if right else 6, 6),
                    ha="right" if right else "left", fontsize=7, zorder=3,
                    bbox={"boxstyle": "round,pad=0.1", "facecolor": "white", "alpha": 0.6, "edgecolor": "none"})
    ax.margins(0.15)  # room for the labels
    ax.autoscale_view()


def _draw_frusta(ax, scene: _Scene, P, xy: np.ndarray, extent: float) -> None:
    from matplotlib.collections import LineCollection

    if len(scene.points):
        pts = scene.points
        if len(pts) > _MAX_POINTS:
            pts = pts[np.random.default_rng(0).choice(len(pts), _MAX_POINTS, replace=False)]
        near = np.linalg.norm(pts - scene.centres.mean(axis=0), axis=1) <= 2.0 * extent  # the scene, not far outliers
        pts = pts[near] if near.any() else pts
        p2 = P(pts)
        lo, hi = np.percentile(p2, 2, axis=0), np.percentile(p2, 98, axis=0)
        keep = np.all((p2 >= lo - 0.1 * (hi - lo)) & (p2 <= hi + 0.1 * (hi - lo)), axis=1)
        ax.scatter(p2[keep, 0], p2[keep, 1], s=1.0, color="0.55", alpha=0.5, zorder=0, linewidths=0)
    depth = 0.15 * extent
    segs, faces = [], []
    for k in range(len(scene.names)):
        corners = scene.centres[k] + depth * scene.corner_rays[k] @ scene.world_from_cam_R[k].T
        c2 = P(corners)
        apex = xy[k]
        segs += [[apex, c2[i]] for i in range(4)] + [[c2[i], c2[(i + 1) % 4]] for i in range(4)]
        faces.append(c2)
    ax.add_collection(LineCollection(segs, colors="tab:blue", linewidths=0.9, zorder=2))
    from matplotlib.collections import PolyCollection

    ax.add_collection(PolyCollection(faces, facecolors="tab:blue", alpha=0.15, edgecolors="none", zorder=1))
    ax.scatter(xy[:, 0], xy[:, 1], s=14, color="tab:red", zorder=3)
    ax.autoscale_view()


def _view_axes(scene: _Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """In-plane axes ``a1, a2`` and the normal looked along: PCA of the camera centres (viewing
    directions added where the centres are collinear), normal towards the cameras' mean up vector."""
    C = scene.centres - scene.centres.mean(axis=0)
    fwd = scene.world_from_cam_R[:, :, 2]
    S = np.linalg.svd(C, compute_uv=False) if len(C) >= 2 else np.zeros(1)
    if len(S) < 2 or S[1] < 1e-6 * max(S[0], 1e-12):
        ext = max(_extent(scene.centres), 1.0)
        C = np.concatenate([C, C + 0.5 * ext * fwd])
        C -= C.mean(axis=0)
    _, _, Vt = np.linalg.svd(C, full_matrices=True)
    a1, normal = Vt[0], Vt[2]
    up = -scene.world_from_cam_R[:, :, 1].mean(axis=0)  # OpenCV camera y points down
    if float(normal @ up) < 0:
        normal = -normal
    a2 = np.cross(normal, a1)  # right-handed: looking down -normal, a1 to the right, a2 up
    return a1, a2, normal


def _extent(X: np.ndarray) -> float:
    if len(X) < 2:
        return 1.0
    d = np.linalg.norm(X[:, None] - X[None], axis=-1).max()
    return float(d) if d > 0 else 1.0


def _short(name: str, limit: int = 20) -> str:
    base = PurePosixPath(name).stem
    return base if len(base) <= limit else base[: limit - 3] + "..."


def _corner_rays(camera) -> np.ndarray:
    w, h = float(camera.width), float(camera.height)
    xy = np.asarray(camera.cam_from_img(np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])), float).reshape(4, 2)
    return np.c_[xy, np.ones(4)]


def _scene_from_result(result) -> _Scene:
    from prago_cli.io.conventions import cam_from_world_to_world_from_cam

    if not result.models:
        raise InputError("nothing to plot: the run has no model")
    model = result.models[0]
    ids = list(model.image_ids)
    local = {g: k for k, g in enumerate(ids)}
    poses = [cam_from_world_to_world_from_cam(model.cam_from_world[g]) for g in ids]
    edges = []
    for i, j in model.edges:
        pair = result.pairs.get((min(i, j), max(i, j)))
        if i in local and j in local:
            edges.append((local[i], local[j], float(pair.num_inliers if pair is not None else 0)))
    extra = len(result.models) - 1
    return _Scene(
        names=[result.images[g].name for g in ids],
        centres=np.array([p.t for p in poses]),
        world_from_cam_R=np.array([p.R for p in poses]),
        corner_rays=np.array([_corner_rays(result.cameras[g].to_pycolmap()) for g in ids]),
        edges=edges, support_label="5-point inliers of the pair", edge_kind="verified pairs (rotation averaging's edges)", points=np.asarray(model.points_xyz, float).reshape(-1, 3),
        note=f" (model 0; {extra} further model{'s' if extra > 1 else ''} not drawn)" if extra else "",
    )


def _scene_from_folder(path: Path, model_dir: Path | None) -> _Scene:
    from prago_cli.export import read_reconstruction, resolve_model_dir
    from prago_cli.io.conventions import cam_from_world_to_world_from_cam, rigid_from_pycolmap

    folder = Path(model_dir) if model_dir is not None else resolve_model_dir(path)
    rec = read_reconstruction(folder)
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    local = {im.image_id: k for k, im in enumerate(images)}
    poses = [cam_from_world_to_world_from_cam(rigid_from_pycolmap(im.cam_from_world())) for im in images]
    shared: dict[tuple[int, int], int] = {}
    xyz = []
    for p in rec.points3D.values():
        xyz.append(np.asarray(p.xyz, float))
        ids = sorted({local[e.image_id] for e in p.track.elements if e.image_id in local})
        for a in range(len(ids)):
            for b in range(a + 1, len(ids)):
                shared[(ids[a], ids[b])] = shared.get((ids[a], ids[b]), 0) + 1
    note = ""
    run_json = (path if path.is_dir() else path.parent) / "prago_run.json"
    if run_json.is_file():
        try:
            n_models = int(json.loads(run_json.read_text()).get("num_models", 1))
            note = f" ({n_models - 1} further models not drawn)" if n_models > 1 else ""
        except (ValueError, TypeError, AttributeError):
            note = ""
    return _Scene(
        names=[im.name for im in images],
        centres=np.array([p.t for p in poses]).reshape(-1, 3),
        world_from_cam_R=np.array([p.R for p in poses]).reshape(-1, 3, 3),
        corner_rays=np.array([_corner_rays(rec.cameras[im.camera_id]) for im in images]).reshape(-1, 4, 3),
        edges=[(a, b, float(n)) for (a, b), n in sorted(shared.items()) if n >= 15],
        support_label="3D points seen by both images", edge_kind="pairs sharing 15 or more 3D points", points=np.array(xyz).reshape(-1, 3), note=note,
    )

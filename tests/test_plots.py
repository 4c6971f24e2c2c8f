"""Pictures: ``prago run --plot`` and ``prago eval --plot`` write PNGs; without matplotlib the message is clear."""

from __future__ import annotations

import builtins
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from prago_cli import plots
from prago_cli.cli import main
from prago_cli.errors import EXIT_USAGE
from prago_cli.evaluation import evaluate
from prago_cli.geometry.rigid import Rigid3
from synthetic import look_at

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "tum_fr3_office"
INTRINSICS = ["--camera-model", "PINHOLE", "--camera-params", "535.4,539.2,320.1,247.6"]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _is_png(path: Path, min_size: tuple[int, int] = (400, 300)) -> bool:
    """A real PNG of at least ``min_size`` pixels whose content is drawn: not one flat colour, with ink (dark
    pixels) and colour (not only greys), spread over the picture rather than one corner."""
    if not (path.is_file() and path.read_bytes()[:8] == PNG_SIGNATURE):
        return False
    from matplotlib.image import imread

    img = imread(str(path))[..., :3]  # (H, W, 3) floats in [0, 1]
    h, w = img.shape[:2]
    if w < min_size[0] or h < min_size[1]:
        return False
    grey = img.mean(axis=2)
    dark = grey < 0.5
    coloured = (img.max(axis=2) - img.min(axis=2)) > 0.2
    rows_with_ink = np.flatnonzero(dark.any(axis=1))
    cols_with_ink = np.flatnonzero(dark.any(axis=0))
    spread = len(rows_with_ink) and (rows_with_ink[-1] - rows_with_ink[0] > h / 2) and (cols_with_ink[-1] - cols_with_ink[0] > w / 2)
    return bool(grey.std() > 0.02 and dark.mean() > 0.002 and coloured.mean() > 0.001 and spread)


def test_the_picture_check_rejects_blank_and_tiny_pictures(tmp_path):
    from matplotlib.figure import Figure

    blank = tmp_path / "blank.png"
    Figure(figsize=(8, 6), dpi=100).savefig(blank)
    assert not _is_png(blank)
    tiny = tmp_path / "tiny.png"
    fig = Figure(figsize=(1, 1), dpi=50)
    fig.add_subplot().plot([0, 1], [0, 1], color="red")
    fig.savefig(tiny)
    assert not _is_png(tiny)


@pytest.fixture(scope="module")
def example_run(tmp_path_factory) -> tuple[Path, Path]:
    """``prago run --plot`` on the example: the output folder and the picture."""
    tmp = tmp_path_factory.mktemp("plots")
    out, png = tmp / "sparse", tmp / "run.png"
    res = CliRunner().invoke(main, ["run", str(EXAMPLE / "images"), str(EXAMPLE / "boxes.json"), "-o", str(out), *INTRINSICS, "-q", "--plot", str(png)])
    assert res.exit_code == 0, res.stderr
    return out, png


def test_run_plot_is_written(example_run):
    out, png = example_run
    assert _is_png(png)
    assert (out / "0").is_dir()


def test_plot_run_from_a_folder(example_run, tmp_path):
    out, _ = example_run
    png = plots.plot_run(out, tmp_path / "folder.png")
    assert _is_png(png)


def test_eval_plot_is_written(example_run, tmp_path):
    out, _ = example_run
    png = tmp_path / "eval.png"
    res = CliRunner().invoke(main, ["eval", "--gt", str(EXAMPLE / "gt"), str(out), "--plot", str(png)])
    assert res.exit_code == 0, res.stderr
    assert _is_png(png)
    png2 = tmp_path / "summary.png"
    res = CliRunner().invoke(main, ["eval", "--summary", "--gt", str(EXAMPLE / "gt"), str(out), str(out), "--plot", str(png2), "--json"])
    assert res.exit_code == 0 and _is_png(png2)
    json.loads(res.stdout)


def _synthetic_eval(n: int = 12, unregistered: int = 2) -> dict:
    rng = np.random.default_rng(3)
    gt, pred = {}, {}
    for k in range(n):
        pose = look_at(rng.normal(size=3) * 2 + np.array([0, 0, 1.0]), np.zeros(3))
        gt[f"{k:03d}.png"] = pose
        if k >= unregistered:
            noise = Rigid3(np.eye(3), rng.normal(scale=0.02, size=3))
            pred[f"{k:03d}.png"] = noise * pose
    return evaluate(gt, pred)


def test_plot_eval_direct_and_with_nothing_registered(tmp_path):
    assert _is_png(plots.plot_eval(_synthetic_eval(), tmp_path / "a.png"))
    assert _is_png(plots.plot_eval([_synthetic_eval(), _synthetic_eval(8, 0)], tmp_path / "b.png"))
    assert plots.plot_eval(_synthetic_eval(4, 4), tmp_path / "c.png").stat().st_size > 0


def test_view_plane_works_whatever_the_up_axis():
    """Cameras on a circle around an arbitrary up axis, looking at its centre: the view is along that axis,
    from the side the cameras' up vectors point to."""
    rng = np.random.default_rng(0)
    for _ in range(3):
        up = rng.normal(size=3)
        up /= np.linalg.norm(up)
        e1 = np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(up, e1)
        angles = np.linspace(0, 2 * np.pi, 7, endpoint=False)
        centres = np.array([3 * np.cos(a) * e1 + 2 * np.sin(a) * e2 + 0.4 * up for a in angles])
        poses = [look_at(c, np.zeros(3), up=up) for c in centres]
        scene = plots._Scene(
            names=[str(k) for k in range(len(poses))], centres=centres,
            world_from_cam_R=np.array([p.R.T for p in poses]), corner_rays=np.zeros((len(poses), 4, 3)),
            edges=[], support_label="", edge_kind="", points=np.zeros((0, 3)), note="",
        )
        a1, a2, normal = plots._view_axes(scene)
        assert normal @ up == pytest.approx(1.0, abs=1e-9)
        np.testing.assert_allclose(np.cross(a1, a2), normal, atol=1e-12)  # not mirrored


@pytest.fixture()
def no_matplotlib(monkeypatch):
    """Make ``import matplotlib`` fail, as on an install without the [plot] extra."""
    for name in list(sys.modules):
        if name == "matplotlib" or name.startswith("matplotlib."):
            monkeypatch.delitem(sys.modules, name)
    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "matplotlib" or name.startswith("matplotlib."):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)


def test_clear_error_without_matplotlib(no_matplotlib, tmp_path):
    with pytest.raises(plots.PlotUnavailable, match=r"pip install prago\[plot\]"):
        plots.require_matplotlib()
    with pytest.raises(plots.PlotUnavailable):
        plots.plot_eval(_synthetic_eval(), tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_cli_without_matplotlib_fails_before_working(no_matplotlib, tmp_path):
    runner = CliRunner()
    res = runner.invoke(main, ["eval", "--gt", str(EXAMPLE / "gt"), str(EXAMPLE / "gt"), "--plot", str(tmp_path / "e.png")])
    assert res.exit_code == EXIT_USAGE
    lines = [l for l in res.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "pip install prago[plot]" in lines[0]
    out = tmp_path / "sparse"
    res = runner.invoke(main, ["run", str(EXAMPLE / "images"), str(EXAMPLE / "boxes.json"), "-o", str(out), *INTRINSICS, "--plot", str(tmp_path / "r.png")])
    assert res.exit_code == EXIT_USAGE and "pip install prago[plot]" in res.stderr
    assert not out.exists()  # refused before running


def test_run_plot_into_a_missing_folder_fails_before_working(tmp_path):
    out = tmp_path / "sparse"
    res = CliRunner().invoke(main, ["run", str(EXAMPLE / "images"), str(EXAMPLE / "boxes.json"), "-o", str(out), *INTRINSICS, "--plot", str(tmp_path / "no" / "r.png")])
    assert res.exit_code == 3 and "folder of the plot does not exist" in res.stderr
    assert not out.exists()

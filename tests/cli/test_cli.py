"""The command line on the shipped example: outputs, exit codes, bad inputs, the COLMAP hand-off."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner

from prago_cli.cli import main
from prago_cli.errors import EXIT_INPUT, EXIT_NO_RECONSTRUCTION, EXIT_OUTPUT_EXISTS

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "tum_fr3_office"
INTRINSICS = ["--camera-model", "PINHOLE", "--camera-params", "535.4,539.2,320.1,247.6"]


def invoke(args: list[str]):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def example_run(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("run") / "sparse"
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", out, *INTRINSICS, "--json", "-q"])
    assert res.exit_code == 0, res.stderr
    return out, json.loads(res.stdout)


@pytest.fixture()
def example_copy(tmp_path) -> Path:
    dst = tmp_path / "ex"
    shutil.copytree(EXAMPLE, dst)
    return dst


def _one_line_error(res) -> str:
    lines = [l for l in res.stderr.splitlines() if l.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("error:")
    return lines[0]


def test_run_writes_a_complete_model(example_run):
    out, summary = example_run
    assert sorted(p.name for p in out.iterdir()) == ["0", "prago_run.json"]
    rec = pycolmap.Reconstruction(str(out / "0"))
    assert rec.num_reg_images() == 8
    assert rec.num_points3D() > 300
    assert all(p.track.length() >= 2 for p in rec.points3D.values())
    assert summary["num_registered"] == 8 and summary["models"][0]["path"] == str(out / "0")
    on_disk = json.loads((out / "prago_run.json").read_text())
    assert on_disk["num_registered"] == 8
    assert set(on_disk["timings_s"]) >= {"features", "matching", "two_view", "rotation_averaging", "translation_averaging", "triangulation", "total"}
    assert on_disk["config"]["cameras"]["camera_model"] == "PINHOLE"
    # the planar stage ran (the example's desk pairs see more than one plane: none is planar, none changed)
    assert "planar" in on_disk["timings_s"] and on_disk["stats"]["planar"] == {"planar_pairs": 0, "changed": []}
    assert on_disk["config"]["planar"]["enabled"] is True
    # peak memory: the process's after each timed stage (never decreasing: a peak so far), and the networks'
    # worker's when they ran in one (None when they loaded in this process)
    mem = on_disk["stats"]["peak_rss_mb"]
    order = [k for k in on_disk["timings_s"] if k in mem["process_after_stage"]]
    assert set(order) >= {"features", "matching", "two_view", "triangulation"}
    peaks = [mem["process_after_stage"][k] for k in order]
    assert peaks[0] > 50 and peaks == sorted(peaks)
    assert mem["networks_worker"] is None or mem["networks_worker"] > 50


def test_eval_scores_the_example(example_run):
    out, _ = example_run
    res = invoke(["eval", "--gt", EXAMPLE / "gt", out, "--json"])
    assert res.exit_code == 0, res.stderr
    ev = json.loads(res.stdout)
    assert ev["n_images"] == 8 and ev["n_registered"] == 8
    assert ev["rot_mean_deg"] < 2.0  # measured 0.45 deg; a broken convention gives tens of degrees
    assert ev["pos_mean_m"] < 0.1
    for key in ("rot_median_deg", "pos_median_m", "rra", "rta", "auc_max", "definitions"):
        assert key in ev


def test_eval_summary_over_runs(example_run):
    out, _ = example_run
    res = invoke(["eval", "--summary", "--gt", EXAMPLE / "gt", out, out, "--json"])
    assert res.exit_code == 0, res.stderr
    s = json.loads(res.stdout)
    assert s["n_graphs"] == 2 and s["registration_rate"] == 1.0
    assert set(s["rot_pct_below"]) == {"3", "5", "10", "30", "45"}
    assert set(s["pos_pct_below"]) == {"0.05", "0.1", "0.25", "0.5", "0.75"}


def test_pycolmap_bundle_adjustment_converges(example_run, tmp_path):
    out, _ = example_run
    rec = pycolmap.Reconstruction(str(out / "0"))
    cfg = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        cfg.add_image(image_id)
    cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = False
    opts.refine_extra_params = False
    summary = pycolmap.create_default_bundle_adjuster(opts, cfg, rec).solve()
    assert summary.is_solution_usable()
    assert summary.termination_type == pycolmap.BundleAdjustmentTerminationType.CONVERGENCE


@pytest.mark.skipif(shutil.which("colmap") is None, reason="colmap binary not installed")
def test_colmap_bundle_adjuster_converges(example_run, tmp_path):
    out, _ = example_run
    ba = tmp_path / "ba"
    ba.mkdir()
    proc = subprocess.run(
        ["colmap", "bundle_adjuster", "--input_path", str(out / "0"), "--output_path", str(ba),
         "--BundleAdjustment.refine_focal_length", "0", "--BundleAdjustment.refine_extra_params", "0"],
        capture_output=True, text=True, timeout=300,
    )
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log
    assert "Termination : Convergence" in log
    assert pycolmap.Reconstruction(str(ba)).num_reg_images() == 8


@pytest.mark.skipif(shutil.which("colmap") is None, reason="colmap binary not installed")
def test_the_printed_colmap_line_after_clean_tracks_reaches_what_bundle_adjust_reaches(tmp_path):
    """``--clean-tracks`` ends with a ``next:`` line that runs ``colmap bundle_adjuster`` twice; run as printed (in the
    output's folder), it ends at ``--bundle-adjust``'s poses."""
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", tmp_path / "clean", *INTRINSICS, "--clean-tracks"])
    assert res.exit_code == 0, res.stderr
    (line,) = [l for l in (res.stdout + res.stderr).splitlines() if l.startswith("next: ")]
    assert line.count("colmap bundle_adjuster") == 2 and line.count("--BundleAdjustment.refine_focal_length 0") == 2
    proc = subprocess.run(line[len("next: "):], shell=True, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", tmp_path / "ba", *INTRINSICS, "--bundle-adjust", "-q"])
    assert res.exit_code == 0, res.stderr
    colmap_rec = pycolmap.Reconstruction(str(tmp_path / "clean_ba"))
    ba_rec = pycolmap.Reconstruction(str(tmp_path / "ba" / "0"))
    start = pycolmap.Reconstruction(str(tmp_path / "clean" / "0"))

    def centres(rec):
        return {im.name: np.asarray(im.projection_center()) for im in rec.images.values()}

    c, b, s = centres(colmap_rec), centres(ba_rec), centres(start)
    assert sorted(c) == sorted(b)
    gap = max(np.linalg.norm(c[n] - b[n]) for n in c)
    moved = max(np.linalg.norm(s[n] - b[n]) for n in c)
    assert gap < 1e-3 * moved  # the same optimum, far closer than the start


def test_run_is_deterministic(example_run, tmp_path):
    out, _ = example_run
    again = tmp_path / "again"
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", again, *INTRINSICS, "-q"])
    assert res.exit_code == 0
    a, b = pycolmap.Reconstruction(str(out / "0")), pycolmap.Reconstruction(str(again / "0"))
    for image_id in a.reg_image_ids():
        np.testing.assert_array_equal(a.image(image_id).cam_from_world().matrix(), b.image(image_id).cam_from_world().matrix())
    assert a.num_points3D() == b.num_points3D()


def test_existing_output_is_kept_unless_overwrite(example_run, tmp_path):
    out = tmp_path / "exists"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", out, *INTRINSICS])
    assert res.exit_code == EXIT_OUTPUT_EXISTS
    assert "exists" in _one_line_error(res)
    assert (out / "keep.txt").read_text() == "mine"


def test_overwrite_and_text_output(tmp_path):
    out = tmp_path / "sparse"
    out.mkdir()
    (out / "old.txt").write_text("old")
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", out, *INTRINSICS, "--overwrite", "--output-format", "txt", "-q"])
    assert res.exit_code == 0, res.stderr
    assert not (out / "old.txt").exists()
    assert (out / "0" / "points3D.txt").exists() and (out / "0" / "images.txt").exists()
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name or ".old-" in p.name]


@pytest.mark.parametrize("case", ["missing_folder", "empty_folder", "corrupt_image", "malformed_json", "names_none",
                                  "degenerate_box", "box_outside", "no_boxes", "bad_camera_params"])
def test_bad_input_exits_3_and_writes_nothing(case, example_copy, tmp_path):
    images, boxes = example_copy / "images", example_copy / "boxes.json"
    extra: list[str] = list(INTRINSICS)
    data = json.loads(boxes.read_text())
    first = sorted(data["images"])[0]
    if case == "missing_folder":
        images = tmp_path / "nope"
    elif case == "empty_folder":
        images = tmp_path / "empty"
        images.mkdir()
    elif case == "corrupt_image":
        (images / first).write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    elif case == "malformed_json":
        boxes.write_text('{"format": "prago-boxes/1", "images": {')
    elif case == "names_none":
        data["images"] = {f"other_{k}.png": v for k, v in data["images"].items()}
        boxes.write_text(json.dumps(data))
    elif case == "degenerate_box":
        data["images"][first][0] = [100, 100, 50, 200, 1.0]
        boxes.write_text(json.dumps(data))
    elif case == "box_outside":
        data["images"][first][0] = [100, 100, 900, 200, 1.0]
        boxes.write_text(json.dumps(data))
    elif case == "no_boxes":
        data["images"] = {k: [] for k in data["images"]}
        boxes.write_text(json.dumps(data))
    elif case == "bad_camera_params":
        extra = ["--camera-model", "PINHOLE", "--camera-params", "535.4,539.2,320.1"]
    out = tmp_path / "out"
    res = invoke(["run", images, boxes, "-o", out, *extra])
    assert res.exit_code == EXIT_INPUT, (case, res.stderr)
    _one_line_error(res)
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.tmp-")]


def test_box_outside_is_accepted_with_clip_boxes(example_copy, tmp_path):
    boxes = example_copy / "boxes.json"
    data = json.loads(boxes.read_text())
    first = sorted(data["images"])[0]
    data["images"][first][0] = [100, 100, 900, 200, 1.0]
    boxes.write_text(json.dumps(data))
    res = invoke(["run", example_copy / "images", boxes, "-o", tmp_path / "out", *INTRINSICS, "--clip-boxes", "--json"])
    assert res.exit_code == 0, res.stderr
    assert "clipped 1 boxes" in res.stderr
    assert any("clipped 1 boxes" in w for w in json.loads(res.stdout)["warnings"])
    # the box the run used is the one clipped to the 640 x 480 image
    from prago_cli.io.boxes import BoxesConfig, load_boxes
    from prago_cli.io.images import list_images

    images = list_images(example_copy / "images")
    by_index, _ = load_boxes(boxes, images, BoxesConfig(clip=True))
    k = [im.name for im in images].index(first)
    np.testing.assert_allclose(by_index[k].xyxy[0], [100, 100, 640, 200])


def test_no_edge_exits_5_with_counts(tmp_path):
    out = tmp_path / "out"
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", out, *INTRINSICS, "--min-box-matches", "1000"])
    assert res.exit_code == EXIT_NO_RECONSTRUCTION
    line = _one_line_error(res)
    assert "no edge" in line and "28 pairs" in line
    assert not out.exists()


def test_images_missing_from_boxes_are_left_out_with_a_warning(example_copy, tmp_path):
    boxes = example_copy / "boxes.json"
    data = json.loads(boxes.read_text())
    dropped = sorted(data["images"])[-1]
    del data["images"][dropped]
    boxes.write_text(json.dumps(data))
    res = invoke(["run", example_copy / "images", boxes, "-o", tmp_path / "out", *INTRINSICS, "--json"])
    assert res.exit_code == 0, res.stderr
    assert "warning" in res.stderr and dropped in res.stderr
    summary = json.loads(res.stdout)
    assert summary["images"][dropped]["model"] is None
    assert summary["left_out"][dropped] == "not in the boxes file"


def test_usage_error_exits_2(tmp_path):
    res = CliRunner().invoke(main, ["run", str(EXAMPLE / "images")])
    assert res.exit_code == 2


def _two_far_pairs(tmp_path: Path) -> tuple[Path, list[str]]:
    names = sorted(json.loads((EXAMPLE / "boxes.json").read_text())["images"])
    images = tmp_path / "images"
    images.mkdir()
    for k in (0, 1, 6, 7):  # two pairs of frames that SIFT finds no verified pair between
        shutil.copy(EXAMPLE / "images" / names[k], images / names[k])
    return images, names


def test_disconnected_view_graph_gives_one_model_per_component(tmp_path):
    images, names = _two_far_pairs(tmp_path)
    out = tmp_path / "sparse"
    res = invoke(["run", images, EXAMPLE / "boxes.json", "-o", out, *INTRINSICS, "--attach-min-inliers", "0",
                  "--features", "sift", "--json", "-q"])
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["num_models"] == 2
    assert sorted(p.name for p in out.iterdir()) == ["0", "1", "prago_run.json"]
    for k, expected in enumerate(([names[0], names[1]], [names[6], names[7]])):
        rec = pycolmap.Reconstruction(str(out / str(k)))
        assert sorted(img.name for img in rec.images.values()) == expected
        assert rec.num_points3D() > 0


def test_roughly_attached_images_are_warned_about(tmp_path):
    """SIFT alone joins the two far pairs only through pairs with a handful of inliers: the run says so."""
    images, names = _two_far_pairs(tmp_path)
    res = invoke(["run", images, EXAMPLE / "boxes.json", "-o", tmp_path / "sparse", *INTRINSICS, "--features", "sift", "--json"])
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    rough = summary["models"][0]["stats"]["roughly_registered_images"]
    assert summary["num_models"] == 1 and len(rough) == 2
    warned = [w for w in summary["warnings"] if w.startswith("model 0: 2 of 4 images")]
    assert len(warned) == 1 and "poses are rough" in warned[0] and "warning: model 0: 2 of 4 images" in res.stderr


def test_auto_features_join_what_sift_leaves_apart(tmp_path):
    """The default ``--features auto``: affine-simulated SIFT on the pairs between the two parts finds
    the verified pairs that join them, and the one model is right (against the ground truth)."""
    images, _ = _two_far_pairs(tmp_path)
    out = tmp_path / "sparse"
    res = invoke(["run", images, EXAMPLE / "boxes.json", "-o", out, *INTRINSICS, "--attach-min-inliers", "0", "--json"])
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)  # the log goes to stderr
    assert "affine-simulated SIFT on the 4 pairs between the parts" in res.stderr
    assert not any("poses are rough" in w for w in summary["warnings"])  # verified pairs join the parts
    assert summary["num_models"] == 1 and summary["num_registered"] == 4
    assert summary["stats"]["affine_pass"]["pairs"] == 4 and summary["stats"]["affine_pass"]["pairs_improved"] >= 1
    res = invoke(["eval", "--gt", EXAMPLE / "gt", out, "--json"])
    ev = json.loads(res.stdout)
    assert ev["rot_mean_deg"] < 5.0, ev["rot_mean_deg"]


def test_database_and_bundle_adjust(tmp_path):
    out, db = tmp_path / "sparse", tmp_path / "database.db"
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", out, *INTRINSICS, "--database", db, "--bundle-adjust", "--json", "-q"])
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    stats = summary["models"][0]["stats"]
    assert stats["ba_mean_reprojection_error_after_px"] < stats["ba_mean_reprojection_error_before_px"]
    assert stats["ba_refined_intrinsics"] is False  # the intrinsics were given
    assert "reregistered" not in stats  # every camera of the example explains its matches: none is placed again
    # the adjusted model keeps the averaging's per-camera confidence
    assert all(0.0 <= info["confidence"] <= 1.0 for info in summary["images"].values())
    database = pycolmap.Database.open(str(db))
    assert database.num_images() == 8 and database.num_keypoints() > 1000
    rec = pycolmap.Reconstruction(str(out / "0"))
    names = {img.name for img in rec.images.values()}
    assert {database.read_image(i).name for i in rec.reg_image_ids()} == names  # same ids and names
    ev = json.loads(invoke(["eval", "--gt", EXAMPLE / "gt", out, "--json"]).stdout)
    assert ev["rot_mean_deg"] < 1.0 and ev["n_registered"] == 8
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", tmp_path / "other", *INTRINSICS, "--database", db])
    assert res.exit_code == EXIT_OUTPUT_EXISTS  # an existing database is kept too


@pytest.mark.parametrize("case", ["corrupt", "missing"])
def test_bad_weights_exit_6_and_write_nothing(case, tmp_path, damaged_weights):
    """Weights are loaded in the background behind feature extraction; a bad file still fails cleanly."""
    weights, entry = damaged_weights(case, "refine")
    out = tmp_path / "out"
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", out, *INTRINSICS, "--weights", weights])
    assert res.exit_code == 6
    line = _one_line_error(res)
    assert entry in line and ("checksum" in line if case == "corrupt" else "missing" in line)
    assert not out.exists()


@pytest.mark.parametrize("preset, numpy_first, want", [(None, False, "1"), ("3", False, "3"), (None, True, None)])
def test_single_thread_blas_only_before_numpy_and_never_over_the_users_setting(preset, numpy_first, want):
    import os
    import sys

    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if preset is not None:
        env["OPENBLAS_NUM_THREADS"] = preset
    code = ("import numpy\n" if numpy_first else "") + (
        "import os\nfrom prago_cli.cli import single_thread_blas\nsingle_thread_blas()\n"
        "print(os.environ.get('OPENBLAS_NUM_THREADS'))\n")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout.strip()
    assert out == str(want)


def test_config_of_a_run_reproduces_it_byte_for_byte(example_run, tmp_path):
    out, _ = example_run
    again = tmp_path / "again"
    # no intrinsics on this command line: they come from the recorded configuration
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", again, "--config", out / "prago_run.json", "-q"])
    assert res.exit_code == 0, res.stderr
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (again / "0" / name).read_bytes() == (out / "0" / name).read_bytes(), name
    first, second = (json.loads((d / "prago_run.json").read_text())["config"] for d in (out, again))
    assert first == second


def test_set_and_options_override_the_config_file(example_run, tmp_path):
    out, _ = example_run
    again = tmp_path / "again"
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", again, "--config", out / "prago_run.json",
                  "--seed", "3", "--set", "two_view.threshold_px=1.5", "--set", "rotation.method=irls", "--no-refine", "-q"])
    assert res.exit_code == 0, res.stderr
    cfg = json.loads((again / "prago_run.json").read_text())["config"]
    assert cfg["seed"] == 3 and cfg["two_view"]["threshold_px"] == 1.5 and cfg["rotation"]["method"] == "irls"
    assert cfg["networks"]["refine"] == "off"
    assert cfg["cameras"]["camera_params"] == [535.4, 539.2, 320.1, 247.6]  # kept from the file


@pytest.mark.parametrize("item, words", [("two_view.nope=1", "unknown two_view option 'nope'"), ("nope.x=1", "unknown config section 'nope'"),
                                         ("two_view.method=ransac", "not one of magsac, accurate, msac"),
                                         ("seed=abc", "not an integer"), ("two_view.threshold_px", "expected STAGE.KEY=VALUE")])
def test_bad_set_exits_2_with_one_line_before_any_work(item, words, tmp_path):
    out = tmp_path / "out"
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", out, *INTRINSICS, "--set", item])
    assert res.exit_code == 2
    assert words in _one_line_error(res)
    assert not out.exists()


def test_bad_config_file_exits_3_naming_it(tmp_path):
    bad = tmp_path / "cfg.json"
    bad.write_text(json.dumps({"format": "prago-run/1", "config": {"two_view": {"threshold": 1}}}))
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", tmp_path / "out", "--config", bad])
    assert res.exit_code == EXIT_INPUT
    line = _one_line_error(res)
    assert str(bad) in line and "unknown two_view option 'threshold'" in line


@pytest.mark.skipif(shutil.which("colmap") is None, reason="colmap binary not installed")
def test_colmap_model_analyzer_reports_the_reprojection_error_prago_prints(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a short output path keeps the printed table on one line per row
    out = Path("sparse")
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", out, *INTRINSICS])
    assert res.exit_code == 0, res.stderr
    row = next(line for line in res.stderr.splitlines() if f"{out}/0" in line and "│" in line)
    printed = float(row.split("│")[-1])
    proc = subprocess.run(["colmap", "model_analyzer", "--path", str(out / "0")], capture_output=True, text=True,
                          env={**__import__("os").environ, "QT_QPA_PLATFORM": "offscreen"}, timeout=120)
    text = proc.stdout + proc.stderr
    line = next(l for l in text.splitlines() if "Mean reprojection error" in l)
    analyzed = float(line.split(":")[-1].strip().removesuffix("px"))
    recorded = json.loads((out / "prago_run.json").read_text())["models"][0]["mean_reprojection_error_px"]
    assert analyzed > 0.1  # every point carries its error (COLMAP reads -1 as none and reports 0)
    assert abs(analyzed - recorded) < 1e-5
    assert f"{analyzed:.2f}" == f"{printed:.2f}"


def test_help_lists_every_command_and_the_lab_loads_on_demand():
    res = invoke(["--help"])
    assert res.exit_code == 0
    for name in ("run", "eval", "detect", "export", "info", "synth", "train", "bench"):
        assert f"  {name} " in res.output
    res = invoke(["synth", "--help"])
    assert res.exit_code == 0 and "graphs" in res.output


def test_pairs_option_file_retrieval_and_errors(tmp_path):
    names = sorted(p.name for p in (EXAMPLE / "images").iterdir())
    pairs_file = tmp_path / "pairs.txt"
    # a chain plus a few chords: every image in one graph, 11 of the 28 pairs
    chosen = [(names[k], names[k + 1]) for k in range(7)] + [(names[0], names[2]), (names[3], names[5]), (names[4], names[6]), (names[5], names[7])]
    pairs_file.write_text("".join(f"{a} {b}\n" for a, b in chosen))
    out = tmp_path / "from_file"
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", out, *INTRINSICS, "--pairs", pairs_file, "-q"])
    assert res.exit_code == 0, res.output
    report = json.loads((out / "prago_run.json").read_text())
    assert report["stats"]["pair_selection"] == {"method": "file", "num_pairs": 11, "num_exhaustive": 28}
    assert report["stats"]["num_pairs"] == 11 and report["config"]["pairs"]["file"] == str(pairs_file.resolve())
    assert report["num_registered"] >= 6
    # retrieval on 8 images: each image's 3 most similar plus a spanning tree, fewer than all 28 pairs
    out = tmp_path / "retrieval"
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", out, *INTRINSICS, "--pairs", "retrieval",
                  "--set", "pairs.num_neighbours=3", "-q"])
    assert res.exit_code == 0, res.output
    sel = json.loads((out / "prago_run.json").read_text())["stats"]["pair_selection"]
    assert sel["method"] == "retrieval" and 7 <= sel["num_pairs"] < 28
    # bad pairs files: one line naming the file, exit 3, nothing written
    for text, what in ((f"{names[0]} nothere.png\n", "no image 'nothere.png'"), (f"{names[0]}\n", "expected two image names")):
        pairs_file.write_text(text)
        bad = tmp_path / "bad"
        res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", bad, *INTRINSICS, "--pairs", pairs_file])
        assert res.exit_code == EXIT_INPUT
        line = _one_line_error(res)
        assert str(pairs_file) in line and what in line and not bad.exists()
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", tmp_path / "x", *INTRINSICS, "--pairs", tmp_path / "missing.txt"])
    assert res.exit_code == EXIT_INPUT and "pairs file not found" in _one_line_error(res)


def test_run_in_process_gives_back_the_callers_sigterm_handler(tmp_path):
    """``prago run`` through click in the caller's own process (a test, a script) installs its SIGTERM handler for
    the command only: the caller's handler is back afterwards, on success and on failure (a forked worker of the
    caller would otherwise inherit a handler that raises where the pool expects it to end)."""
    import signal

    def mine(signum, frame):  # the caller's own handler
        pass

    before = signal.signal(signal.SIGTERM, mine)
    before_int = signal.signal(signal.SIGINT, mine)
    try:
        res = CliRunner().invoke(main, ["run", str(tmp_path / "missing"), str(EXAMPLE / "boxes.json"), "-o", str(tmp_path / "out")])
        assert res.exit_code != 0 and signal.getsignal(signal.SIGTERM) is mine and signal.getsignal(signal.SIGINT) is mine
    finally:
        signal.signal(signal.SIGTERM, before)
        signal.signal(signal.SIGINT, before_int)


@pytest.mark.parametrize("sig, code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_signal_whose_exception_python_dropped_still_ends_the_run_with_nothing_written(tmp_path, monkeypatch, sig, code):
    """Python drops an exception raised inside some callbacks ("Exception ignored in ..."): a SIGINT that landed in
    importlib's module-lock cleanup let a run write its output and exit 0. The handlers record the signal, and the
    run ends with its code before anything is written."""
    import prago_cli.api

    monkeypatch.setattr(prago_cli.api, "run", lambda *a, **k: _swallowed(sig))
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["run", str(EXAMPLE / "images"), str(EXAMPLE / "boxes.json"), "-o", str(out), "-q",
                                    "--camera-model", "PINHOLE", "--camera-params", "535.4,539.2,320.1,247.6"])
    assert res.exit_code == code, res.output
    assert "interrupted" in res.output and not out.exists()


def _swallowed(sig: str):
    """The signal delivered to this process and its exception dropped, as Python does inside a callback; then the
    "run" returns as if it had finished (no result: the CLI must stop before it would use it)."""
    import os
    import signal

    try:
        os.kill(os.getpid(), getattr(signal, sig))
        for _ in range(1000):  # the handler runs between bytecodes of the main thread
            pass
    except BaseException:  # noqa: BLE001
        pass
    return None

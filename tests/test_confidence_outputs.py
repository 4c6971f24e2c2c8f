"""Per-camera confidences in what prago writes and reads back: ``prago_run.json``'s ``images.<name>.confidence``,
the run summary's warning, ``prago eval``'s AUROC / calibration (and its reliability diagram), ``prago export``'s
CSV column and transforms.json key; a ``prago_run.json`` from before confidences still works everywhere."""

from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner

from prago_cli.cli import main
from prago_cli.evaluation import auroc, calibration, confidence_metrics, evaluate, with_confidences
from prago_cli.geometry.rigid import Rigid3
from prago_cli.io.conventions import rigid_from_pycolmap, rigid_to_pycolmap
from prago_cli.report import image_confidences, image_status, least_trusted, low_confidence_warning, run_confidences
from prago_cli.stages.confidence import CONFIDENCE_WARN_BELOW

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "tum_fr3_office"
INTRINSICS = ["--camera-model", "PINHOLE", "--camera-params", "535.4,539.2,320.1,247.6"]
# per image (sorted names): the first two get a rotation 20 deg off below, so they are the wrong ones
CONFIDENCES = [0.2, 0.7, 0.9, 0.8, 0.95, 0.6, 0.85, 0.9]
PERTURBED = 2
# by hand: positives (the 6 right images) against negatives 0.2 and 0.7: 6 + 5 of 12 pairs ordered right
EXPECTED_AUROC = 11 / 12
# by hand, bins 2, 6, 7 (one image each), 8 (0.8, 0.85), 9 (0.9, 0.95, 0.9):
# (0.2 + 0.4 + 0.7 + 2 * (1 - 0.825) + 3 * (1 - 0.91666..)) / 8
EXPECTED_ECE = 1.9 / 8


def invoke(args: list[str]):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


# ------------------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def example_output(tmp_path_factory):
    """One run of the shipped example (in this process): its RunOutput and the written folder."""
    import prago_cli
    from prago_cli.config import RunConfig

    out = tmp_path_factory.mktemp("conf") / "sparse"
    cfg = RunConfig(seed=0).replace(cameras={"camera_model": "PINHOLE", "camera_params": (535.4, 539.2, 320.1, 247.6)})
    done = prago_cli.run(EXAMPLE / "images", EXAMPLE / "boxes.json", cfg)
    done.write(out)
    return done, out


def _set_confidences(run_dir: Path, values: dict[str, float] | None) -> None:
    """Rewrite prago_run.json's confidences: ``values`` (name -> value) or none at all (an old file)."""
    path = run_dir / "prago_run.json"
    data = json.loads(path.read_text())
    for name, info in data["images"].items():
        info.pop("confidence", None)
        if values is not None and name in values:
            info["confidence"] = values[name]
    path.write_text(json.dumps(data, indent=1))


def _names(run_dir: Path) -> list[str]:
    return sorted(json.loads((run_dir / "prago_run.json").read_text())["images"])


@pytest.fixture()
def run_with_confidences(example_output, tmp_path) -> tuple[Path, dict[str, float]]:
    """A copy of the run whose first two cameras are rotated 20 deg about their centres, with known confidences."""
    _, src = example_output
    run_dir = tmp_path / "sparse"
    shutil.copytree(src, run_dir)
    rec = pycolmap.Reconstruction(str(run_dir / "0"))
    a = np.radians(20.0)
    Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    for im in sorted(rec.images.values(), key=lambda im: im.name)[:PERTURBED]:
        p = rigid_from_pycolmap(im.cam_from_world())
        rec.frames[im.frame_id].rig_from_world = rigid_to_pycolmap(Rigid3(Rz @ p.R, Rz @ p.t))  # same centre
    rec.write(str(run_dir / "0"))
    values = dict(zip(_names(run_dir), CONFIDENCES))
    _set_confidences(run_dir, values)
    return run_dir, values


@pytest.fixture()
def old_run(example_output, tmp_path) -> Path:
    """A copy of the run whose prago_run.json has no confidence (written before the feature)."""
    _, src = example_output
    run_dir = tmp_path / "old"
    shutil.copytree(src, run_dir)
    _set_confidences(run_dir, None)
    return run_dir


# ------------------------------------------------------------------------------------------------ AUROC, calibration


def test_auroc_hand_computed_cases():
    assert auroc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == pytest.approx(0.75)  # 3 of 4 pairs ordered right
    assert auroc([0.1, 0.2, 0.8, 0.9], [0, 0, 1, 1]) == 1.0
    assert auroc([0.1, 0.2, 0.8, 0.9], [1, 1, 0, 0]) == 0.0
    # ties: average ranks (0.5, 0.5, 0.5 -> rank 2; 0.9 -> rank 4): (2 + 4 - 3) / (2 * 2)
    assert auroc([0.5, 0.5, 0.5, 0.9], [True, False, False, True]) == pytest.approx(0.75)
    assert auroc([0.3] * 4, [1, 0, 1, 0]) == pytest.approx(0.5)
    assert auroc([0.2, 0.7], [0, 1]) == 1.0
    # one class only, or nothing: undefined
    assert auroc([0.2, 0.9], [1, 1]) is None and auroc([0.2, 0.9], [0, 0]) is None and auroc([], []) is None
    with pytest.raises(ValueError):
        auroc([0.1, 0.2], [1])
    with pytest.raises(ValueError):
        auroc([0.1, float("nan")], [1, 0])


def test_auroc_is_the_share_of_ordered_pairs_ties_counting_half(rng):
    for _ in range(20):
        n = int(rng.integers(2, 25))
        s = rng.integers(0, 5, n) / 4.0  # many ties
        y = rng.random(n) < 0.5
        pos, neg = s[y], s[~y]
        if not len(pos) or not len(neg):
            assert auroc(s, y) is None
            continue
        brute = np.mean([(p > q) + 0.5 * (p == q) for p, q in itertools.product(pos, neg)])
        assert auroc(s, y) == pytest.approx(brute, abs=1e-12)


def test_calibration_hand_computed_case():
    cal = calibration([0.05, 0.15, 0.15, 0.95, 1.0], [0, 1, 0, 1, 1])
    # bins 0 (0.05, wrong), 1 (0.15 x2, one right), 9 (0.95 and 1.0, both right)
    assert cal["n"] == 5 and len(cal["bins"]) == 10
    assert [b["count"] for b in cal["bins"]] == [1, 1 + 1, 0, 0, 0, 0, 0, 0, 0, 2]
    assert cal["bins"][1]["mean_confidence"] == pytest.approx(0.15) and cal["bins"][1]["frequency"] == 0.5
    assert cal["bins"][9]["mean_confidence"] == pytest.approx(0.975) and cal["bins"][9]["frequency"] == 1.0
    assert cal["bins"][4] == {"lo": 0.4, "hi": 0.5, "count": 0, "mean_confidence": None, "frequency": None}
    assert cal["ece"] == pytest.approx((0.05 + 2 * 0.35 + 2 * 0.025) / 5)
    # a bin edge belongs to the bin above it; 1.0 to the last
    assert [b["count"] for b in calibration([0.3, 0.0, 1.0], [1, 1, 1])["bins"]] == [1, 0, 0, 1, 0, 0, 0, 0, 0, 1]
    assert calibration([0.5, 0.5], [1, 0])["ece"] == 0.0  # perfectly calibrated
    assert calibration([0.25, 0.75], [0, 1], bins=2)["ece"] == pytest.approx(0.25)
    empty = calibration([], [])
    assert empty["n"] == 0 and empty["ece"] is None and all(b["count"] == 0 for b in empty["bins"])
    with pytest.raises(ValueError):
        calibration([1.5], [1])


def test_confidence_metrics_of_an_evaluation():
    m = confidence_metrics(CONFIDENCES, [30.0, 25.0, 1, 2, 0.5, 3, 1, 4.9])
    assert m["n_images"] == 8 and m["n_correct"] == 6 and m["threshold_deg"] == 5.0
    assert m["auroc"] == pytest.approx(EXPECTED_AUROC) and m["ece"] == pytest.approx(EXPECTED_ECE)
    assert m["mean_confidence"] == pytest.approx(np.mean(CONFIDENCES)) and m["accuracy"] == 0.75
    json.dumps(m, allow_nan=False)


def test_with_confidences_leaves_results_without_confidences_alone():
    gt = {f"{k}.png": Rigid3(np.eye(3), np.array([k, 0.0, 0.0])) for k in range(4)}
    pred = {k: v for k, v in gt.items() if k != "3.png"}
    res = evaluate(gt, pred)
    assert with_confidences(res, {}) is res
    out = with_confidences(res, {"0.png": 0.9, "3.png": 0.1, "elsewhere.png": 0.5})
    assert out["per_image"]["0.png"]["confidence"] == 0.9
    assert "confidence" not in out["per_image"]["3.png"]  # unregistered: not counted
    assert "confidence" not in out["per_image"]["1.png"] and "confidence" not in res["per_image"]["0.png"]
    assert out["confidence"]["n_images"] == 1 and out["confidence"]["auroc"] is None
    assert "confidence" in out["definitions"]


# ------------------------------------------------------------------------------------------------ prago_run.json


def test_image_status_holds_the_models_confidences(example_output):
    done, _ = example_output
    result = done.result
    m = result.models[0]
    ids = list(m.image_ids)
    m2 = dataclasses.replace(m)
    m2.confidence = {ids[0]: 0.123456, ids[1]: 1.0}
    status = image_status(dataclasses.replace(result, models=[m2, *result.models[1:]]))
    assert status[result.images[ids[0]].name]["confidence"] == 0.1235
    assert status[result.images[ids[1]].name]["confidence"] == 1.0
    assert all("confidence" not in status[result.images[k].name] for k in ids[2:])
    m2.confidence = {}
    assert all("confidence" not in v for v in image_status(dataclasses.replace(result, models=[m2])).values())


def test_image_confidences_read_only_valid_values(tmp_path):
    images = {"a": {"model": 0, "confidence": 0.25}, "b": {"model": 0}, "c": {"model": None, "reason": "x"},
              "d": {"model": 0, "confidence": "high"}, "e": {"model": 0, "confidence": 1.5}, "f": {"model": 0, "confidence": True}}
    assert image_confidences(images) == {"a": 0.25}
    assert image_confidences(None) == {} and image_confidences({"a": 3}) == {}
    assert run_confidences(tmp_path) == {}  # no prago_run.json
    (tmp_path / "prago_run.json").write_text("{not json")
    assert run_confidences(tmp_path) == {} and run_confidences(tmp_path / "0") == {}
    (tmp_path / "prago_run.json").write_text(json.dumps({"images": images}))
    assert run_confidences(tmp_path) == {"a": 0.25} == run_confidences(tmp_path / "0")


def test_warning_names_the_images_under_the_threshold():
    confs = {"a.jpg": 0.12, "b.jpg": 0.31, "c.jpg": 0.9, "d.jpg": 0.55}
    assert CONFIDENCE_WARN_BELOW == 0.5
    assert low_confidence_warning(confs, 0.5) == (
        "2 images have confidence under 0.5: a.jpg (0.12), b.jpg (0.31); their rotations may be off by more than 5 deg")
    assert low_confidence_warning({"a.jpg": 0.12}, 0.5) == (
        "1 image has confidence under 0.5: a.jpg (0.12); its rotation may be off by more than 5 deg")
    assert low_confidence_warning({"c.jpg": 0.9}, 0.5) is None and low_confidence_warning({}, 0.5) is None
    assert least_trusted(confs) == [("a.jpg", 0.12), ("b.jpg", 0.31), ("d.jpg", 0.55)]


@pytest.fixture()
def fake_run(example_output, monkeypatch):
    """``prago run`` returns the example's result with these confidences (model 0, by image name) at once, and
    the warning the pipeline gives for them."""
    from prago_cli import api
    from prago_cli.pipeline import _confidence_warnings
    from prago_cli.report import run_summary

    done, _ = example_output
    holder: dict = {}

    def fake(images, boxes, config=None, *, progress=None, preload=None):
        result = done.result
        m = dataclasses.replace(result.models[0])
        names = [im.name for im in result.images]
        m.confidence = {names.index(n): c for n, c in holder["values"].items()}
        models = [m, *result.models[1:]]
        result = dataclasses.replace(result, models=models, warnings=[w for w in result.warnings if "confidence under" not in w]
                                     + _confidence_warnings(models, result.images))
        return api.RunOutput(result=result, reconstructions=done.reconstructions, summary=run_summary(result))

    monkeypatch.setattr(api, "run", fake)
    return holder


def test_run_summary_names_the_least_trusted_and_warns(fake_run, example_output, tmp_path):
    done, _ = example_output
    names = [im.name for im in done.result.images]
    fake_run["values"] = dict(zip(names, [0.31, 0.12, 0.9, 0.8, 0.95, 0.6, 0.85, 0.9]))
    out = tmp_path / "sparse"
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", out, *INTRINSICS, "--no-refine",
                  "--rotation-averaging", "irls", "--json"])
    assert res.exit_code == 0, res.stderr
    warning = (f"2 images have confidence under 0.5: {names[1]} (0.12), {names[0]} (0.31); "
               "their rotations may be off by more than 5 deg")
    err = " ".join(res.stderr.split())
    assert f"warning: {warning}" in err
    assert f"least trusted (P(rotation error < 5 deg)): {names[1]} 0.12, {names[0]} 0.31, {names[5]} 0.60" in err
    on_disk = json.loads((out / "prago_run.json").read_text())
    assert warning in on_disk["warnings"] and warning in json.loads(res.stdout)["warnings"]
    assert on_disk["images"][names[1]]["confidence"] == 0.12
    # all trusted: the names, no warning
    fake_run["values"] = dict(zip(names, [0.9] * 8))
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", out, *INTRINSICS, "--no-refine",
                  "--rotation-averaging", "irls", "--overwrite"])
    assert res.exit_code == 0, res.stderr
    assert "confidence under" not in res.stderr and "least trusted" in res.stderr
    # every one at 0.99 or more: one line that says so, no names
    fake_run["values"] = dict(zip(names, [0.995] * 7 + [0.99]))
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", out, *INTRINSICS, "--no-refine",
                  "--rotation-averaging", "irls", "--overwrite"])
    assert res.exit_code == 0, res.stderr
    assert "least trusted" not in res.stderr and "all 8 images at 0.99 or more" in " ".join(res.stderr.split())
    # none known (a pipeline without confidences): neither
    fake_run["values"] = {}
    res = invoke(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", out, *INTRINSICS, "--no-refine",
                  "--rotation-averaging", "irls", "--overwrite"])
    assert res.exit_code == 0 and "least trusted" not in res.stderr and "confidence" not in res.stderr
    assert all("confidence" not in v for v in json.loads((out / "prago_run.json").read_text())["images"].values())


# ------------------------------------------------------------------------------------------------ prago eval


def test_eval_scores_the_confidences(run_with_confidences):
    run_dir, values = run_with_confidences
    res = invoke(["eval", "--gt", EXAMPLE / "gt", run_dir, "--json"])
    assert res.exit_code == 0, res.stderr
    ev = json.loads(res.stdout)
    names = sorted(values)
    for k, name in enumerate(names):
        entry = ev["per_image"][name]
        assert entry["confidence"] == values[name]
        assert (entry["rot_err_deg"] > 10.0) if k < PERTURBED else (entry["rot_err_deg"] < 5.0), (name, entry)
    conf = ev["confidence"]
    assert conf["n_images"] == 8 and conf["n_correct"] == 6
    assert conf["auroc"] == pytest.approx(EXPECTED_AUROC) and conf["ece"] == pytest.approx(EXPECTED_ECE)
    assert sum(b["count"] for b in conf["bins"]) == 8
    assert ev["models"][0]["confidence"]["auroc"] == pytest.approx(EXPECTED_AUROC)
    assert "confidence" in ev["definitions"]
    # the model folder itself finds prago_run.json beside it
    ev0 = json.loads(invoke(["eval", "--gt", EXAMPLE / "gt", run_dir / "0", "--json"]).stdout)
    assert ev0["confidence"]["auroc"] == pytest.approx(EXPECTED_AUROC)
    # text: each image's rotation error beside its confidence, then the scores
    text = invoke(["eval", "--gt", EXAMPLE / "gt", run_dir]).stderr
    flat = " ".join(text.split())
    for name in names:
        line = next(l for l in text.splitlines() if name in l)
        assert f"{values[name]:.3f}" in line and f"{ev['per_image'][name]['rot_err_deg']:.2f}" in line
    assert f"AUROC {conf['auroc']:.3f}, ECE {conf['ece']:.3f}" in flat and "over 8 registered images" in flat


def test_eval_summary_pools_the_confidences(run_with_confidences, old_run):
    run_dir, _ = run_with_confidences
    s = json.loads(invoke(["eval", "--summary", "--gt", EXAMPLE / "gt", run_dir, run_dir, "--json"]).stdout)
    assert s["confidence"]["n_graphs"] == 2 and s["confidence"]["n_images"] == 16
    assert s["confidence"]["auroc"] == pytest.approx(EXPECTED_AUROC) and s["confidence"]["ece"] == pytest.approx(EXPECTED_ECE)
    assert s["runs"][0]["confidence"] == {"n_images": 8, "auroc": pytest.approx(EXPECTED_AUROC), "ece": pytest.approx(EXPECTED_ECE)}
    mixed = json.loads(invoke(["eval", "--summary", "--gt", EXAMPLE / "gt", run_dir, old_run, "--json"]).stdout)
    assert mixed["confidence"]["n_graphs"] == 1 and mixed["confidence"]["n_images"] == 8
    assert "confidence" in mixed["runs"][0] and "confidence" not in mixed["runs"][1]
    text = invoke(["eval", "--summary", "--gt", EXAMPLE / "gt", run_dir, run_dir]).stderr
    assert "AUROC" in text


def test_eval_plot_adds_the_reliability_diagram(run_with_confidences, old_run, tmp_path):
    pytest.importorskip("matplotlib")
    from matplotlib.image import imread

    run_dir, _ = run_with_confidences
    heights = {}
    for label, folder in (("new", run_dir), ("old", old_run)):
        png = tmp_path / f"{label}.png"
        res = invoke(["eval", "--gt", EXAMPLE / "gt", folder, "--plot", png])
        assert res.exit_code == 0, res.stderr
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        heights[label] = imread(str(png)).shape[0]
    assert heights["new"] == 1.5 * heights["old"]  # a third row
    png = tmp_path / "summary.png"
    assert invoke(["eval", "--summary", "--gt", EXAMPLE / "gt", run_dir, old_run, "--plot", png]).exit_code == 0
    assert imread(str(png)).shape[0] == heights["new"]


def test_old_run_json_evaluates_as_before(old_run):
    res = invoke(["eval", "--gt", EXAMPLE / "gt", old_run, "--json"])
    assert res.exit_code == 0, res.stderr
    ev = json.loads(res.stdout)
    assert "confidence" not in ev and "confidence" not in ev["definitions"]
    assert all("confidence" not in e for e in ev["per_image"].values())
    assert ev["n_registered"] == 8 and ev["rot_mean_deg"] < 2.0
    text = invoke(["eval", "--gt", EXAMPLE / "gt", old_run]).stderr
    assert "AUROC" not in text and "confidence" not in text
    s = json.loads(invoke(["eval", "--summary", "--gt", EXAMPLE / "gt", old_run, old_run, "--json"]).stdout)
    assert "confidence" not in s and all("confidence" not in r for r in s["runs"])


# ------------------------------------------------------------------------------------------------ prago export


def _csv_rows(path: Path) -> list[dict]:
    return list(csv.DictReader(io.StringIO("\n".join(l for l in path.read_text().splitlines() if not l.startswith("#")))))


def test_export_carries_the_confidences(run_with_confidences, tmp_path):
    run_dir, values = run_with_confidences
    for src in (run_dir, run_dir / "0"):
        out = tmp_path / f"{src.name}.csv"
        res = invoke(["export", src, "--format", "csv", "-o", out, "--json", "-q"])
        assert res.exit_code == 0, res.stderr
        assert json.loads(res.stdout)["num_with_confidence"] == 8
        rows = _csv_rows(out)
        assert len(rows) == 8 and all(float(r["confidence"]) == values[r["image_name"]] for r in rows)
        out_json = tmp_path / f"{src.name}.json"
        assert invoke(["export", src, "--format", "transforms-json", "-o", out_json]).exit_code == 0
        frames = json.loads(out_json.read_text())["frames"]
        assert len(frames) == 8
        assert all(f["confidence"] == values[f["file_path"][len("images/"):]] for f in frames)
    # some unknown: an empty cell, no key
    partial = {n: v for n, v in values.items() if n != sorted(values)[3]}
    _set_confidences(run_dir, partial)
    rows = _csv_rows(_export(run_dir, "csv", tmp_path / "p.csv"))
    assert sum(r["confidence"] == "" for r in rows) == 1
    frames = json.loads(_export(run_dir, "transforms-json", tmp_path / "p.json").read_text())["frames"]
    assert sum("confidence" not in f for f in frames) == 1
    # tum and colmap-txt are unchanged by confidences
    assert "confidence" not in _export(run_dir, "tum", tmp_path / "t.txt").read_text()


def _export(src: Path, fmt: str, out: Path) -> Path:
    res = invoke(["export", src, "--format", fmt, "-o", out, "-q"])
    assert res.exit_code == 0, res.stderr
    return out


def test_export_without_confidences(old_run, tmp_path):
    res = invoke(["export", old_run, "--format", "csv", "-o", tmp_path / "a.csv", "--json", "-q"])
    assert res.exit_code == 0 and json.loads(res.stdout)["num_with_confidence"] == 0
    rows = _csv_rows(tmp_path / "a.csv")
    assert len(rows) == 8 and all(r["confidence"] == "" for r in rows)
    frames = json.loads(_export(old_run, "transforms-json", tmp_path / "a.json").read_text())["frames"]
    assert all("confidence" not in f for f in frames)
    # a bare model folder with no prago_run.json anywhere
    bare = tmp_path / "elsewhere" / "model"
    shutil.copytree(old_run / "0", bare)
    assert all(r["confidence"] == "" for r in _csv_rows(_export(bare, "csv", tmp_path / "b.csv")))
    assert all("confidence" not in f for f in json.loads(_export(bare, "transforms-json", tmp_path / "b.json").read_text())["frames"])

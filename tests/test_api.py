"""The Python API: ``prago_cli.run`` on the shipped example, as the README shows it."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pycolmap
import pytest

import prago_cli
from prago_cli.config import RunConfig
from prago_cli.errors import InputError, OutputExistsError

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "tum_fr3_office"


@pytest.fixture(scope="module")
def output():
    cfg = RunConfig(seed=0).replace(cameras={"camera_model": "PINHOLE", "camera_params": (535.4, 539.2, 320.1, 247.6)})
    return prago_cli.run(EXAMPLE / "images", EXAMPLE / "boxes.json", cfg)


def test_run_returns_pycolmap_reconstructions(output):
    rec = output.reconstructions[0]
    assert isinstance(rec, pycolmap.Reconstruction)
    assert rec.num_reg_images() == 8 and rec.num_points3D() == output.summary["models"][0]["num_points3D"] > 500
    # no two-view tracks but through an image that the longer ones observe fewer than 100 times
    assert np.mean([p.track.length() >= 3 for p in rec.points3D.values()]) > 0.5
    names = sorted(image.name for image in rec.images.values())
    assert names == sorted(output.summary["images"])
    assert 0.2 < np.mean([p.error for p in rec.points3D.values()]) < 1.5


def test_write_gives_what_the_command_line_writes(output, tmp_path):
    from click.testing import CliRunner

    from prago_cli.cli import main

    paths = output.write(tmp_path / "api")
    assert paths == [tmp_path / "api" / "0"]
    res = CliRunner().invoke(main, ["run", str(EXAMPLE / "images"), str(EXAMPLE / "boxes.json"), "-o", str(tmp_path / "cli"),
                                    "--camera-model", "PINHOLE", "--camera-params", "535.4,539.2,320.1,247.6", "-q"])
    assert res.exit_code == 0, res.stderr
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (tmp_path / "api" / "0" / name).read_bytes() == (tmp_path / "cli" / "0" / name).read_bytes(), name
    with pytest.raises(OutputExistsError):
        output.write(tmp_path / "api")
    output.write(tmp_path / "api", output_format="txt", overwrite=True)
    assert (tmp_path / "api" / "0" / "images.txt").is_file()


def test_config_as_a_dict_and_errors_as_exceptions(tmp_path):
    with pytest.raises(InputError) as err:
        prago_cli.run(tmp_path / "missing", EXAMPLE / "boxes.json", {"seed": 1})
    assert err.value.exit_code == 3 and str(tmp_path / "missing") in str(err.value)


def test_the_readme_example_runs(tmp_path, monkeypatch, capsys):
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```python\n(.*?)```", text, flags=re.S)
    assert block, "the README shows a Python API example"
    monkeypatch.chdir(tmp_path)
    (tmp_path / "examples").symlink_to(ROOT / "examples")
    exec(compile(block.group(1), "README.md", "exec"), {})
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].split()[0] == "8"  # registered images
    assert (tmp_path / "sparse" / "0" / "images.bin").is_file() and (tmp_path / "sparse" / "prago_run.json").is_file()


def test_progress_reports_counts_for_every_long_stage():
    """Long runs show per-stage counts (the CLI adds the time left): features per image, matching and two-view per
    pair, rotation averaging per start, translation averaging per pair; each ends at done == total."""
    seen: dict[str, list[tuple[int, int]]] = {}
    cfg = RunConfig(seed=0).replace(cameras={"camera_model": "PINHOLE", "camera_params": (535.4, 539.2, 320.1, 247.6)})
    prago_cli.run(EXAMPLE / "images", EXAMPLE / "boxes.json", cfg, progress=lambda s, d, t: seen.setdefault(s, []).append((d, t)))
    for stage, total in (("features", 8), ("matching", 28), ("two_view", 28), ("translation_averaging", 28)):
        assert seen[stage][-1] == (total, total), stage
    done, total = seen["rotation_averaging"][-1]
    assert done == total and 1 < total <= cfg.rotation.num_hypotheses  # the distinct spanning trees tried


def test_the_edge_reliability_network_is_off_by_default_and_weighs_pairs_when_on(output, tmp_path):
    """Off by default (no edge_reliability in the stats, no pair judged); on, it judges every pair with a pose,
    weighs them and, with a bridge threshold, cuts nothing on the example, whose views strong pairs hold."""
    from prago_cli.stages.edge_reliability import UNRELIABLE, candidate_pairs

    res = output.result
    assert res.stats["edge_reliability"] is None and all(g.reliability is None for g in res.pairs.values())
    cfg = RunConfig(seed=0).replace(cameras={"camera_model": "PINHOLE", "camera_params": (535.4, 539.2, 320.1, 247.6)},
                                    networks={"edges": "on", "edge_bridge_threshold": 0.1})
    on = prago_cli.run(EXAMPLE / "images", EXAMPLE / "boxes.json", cfg).result
    rep = on.stats["edge_reliability"]
    judged = candidate_pairs(res.pairs)
    assert rep["num_judged"] == len(judged) > 10 and rep["num_dropped"] == 0 and rep["dropped"] == []
    assert all(0.0 < on.pairs[p].reliability <= 1.0 for p in judged)
    assert not any(g.status == UNRELIABLE for g in on.pairs.values())
    assert sorted(on.models[0].image_ids) == list(range(8)) and "edge_reliability" in on.timings
    with pytest.raises(Exception, match="edge_bridge_threshold"):
        RunConfig().replace(networks={"edge_bridge_threshold": 0.9})  # above edge_threshold


def test_alternative_poses_are_chosen_only_for_the_pairs_under_the_threshold():
    """networks.edge_alternatives: the verified pairs the network puts under edge_threshold get candidate poses; the
    report names each changed pair with its kind and probabilities (a probability above the pair's own by the margin)."""
    cam = {"camera_model": "PINHOLE", "camera_params": (535.4, 539.2, 320.1, 247.6)}
    # every verified pair of the example is above the default 0.5: a high threshold puts some under it
    cfg = RunConfig(seed=0).replace(cameras=cam, networks={"edges": "on", "edge_threshold": 0.999, "edge_alternatives": True,
                                                           "edge_alternatives_margin": 0.0})
    res = prago_cli.run(EXAMPLE / "images", EXAMPLE / "boxes.json", cfg).result
    rep = res.stats["edge_reliability"]["alternatives"]
    index = {im.name: k for k, im in enumerate(res.images)}
    changed = set()
    for c in rep["changed"]:
        assert c["kind"] in ("in_boxes", "loose", "second") and c["after"] > c["before"] and c["before"] < 0.999
        changed.add((index[c["image1"]], index[c["image2"]]))
    # the pairs given candidates: those still under the threshold and unchanged, and the changed ones
    under = {p for p, g in res.pairs.items() if g.status == "ok" and g.reliability is not None and g.reliability < 1.0}
    assert rep["num_pairs"] == len(under - changed) + len(changed) > 0 and rep["num_judged"] <= rep["num_pairs"]
    again = prago_cli.run(EXAMPLE / "images", EXAMPLE / "boxes.json", cfg).result
    assert again.stats["edge_reliability"]["alternatives"] == rep  # deterministic
    assert "alternatives" not in prago_cli.run(EXAMPLE / "images", EXAMPLE / "boxes.json",
                                               cfg.replace(networks={"edge_alternatives": False})).result.stats["edge_reliability"]
    with pytest.raises(Exception, match="edge_alternatives_margin"):
        RunConfig().replace(networks={"edge_alternatives_margin": 1.0})


def test_edges_on_without_weights_is_an_error_before_any_work(tmp_path):
    from prago_cli.errors import WeightsError

    cfg = RunConfig(seed=0).replace(networks={"edges": "on", "refine": "off", "confidence": "off", "weights_dir": str(tmp_path)},
                                    rotation={"method": "irls"})
    with pytest.raises(WeightsError, match="no edge-reliability weights"):
        prago_cli.run(EXAMPLE / "images", EXAMPLE / "boxes.json", cfg)


def test_bundle_adjustment_with_guessed_intrinsics_keeps_its_points(tmp_path):
    """Without intrinsics the focal lengths are guessed and refined; the re-triangulation after the first adjustment
    must normalise the keypoints with the refined ones (with the guesses, it once kept 1 point of 914)."""
    from prago_cli.evaluation import evaluate_model_dir

    out = prago_cli.run(EXAMPLE / "images", EXAMPLE / "boxes.json", RunConfig(seed=0).replace(bundle_adjust={"enabled": True}))
    stats = out.summary["models"][0]["stats"]
    assert stats["ba_refined_intrinsics"] is True
    rec = out.reconstructions[0]
    assert rec.num_reg_images() == 8 and rec.num_points3D() > 500
    assert all(abs(c.params[0] - 768.0) > 50 for c in rec.cameras.values())  # moved from the 1.2 x 640 guess
    out.write(tmp_path / "sparse")
    ev = evaluate_model_dir(EXAMPLE / "gt", tmp_path / "sparse", sorted(out.summary["images"]))
    assert ev["rot_mean_deg"] < 2.0  # the guesses alone give 9.7 deg

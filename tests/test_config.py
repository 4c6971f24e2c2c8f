"""The run configuration: JSON round trip, typed choices, --config and --set."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from prago_cli.config import ConfigError, RunConfig, apply_overrides, from_dict, load_config
from prago_cli.errors import EXIT_USAGE, InputError
from prago_cli.stages.rotation_averaging import RotationMethod
from prago_cli.stages.two_view import UsacMethod


def test_to_dict_round_trips_through_json():
    cfg = RunConfig(seed=7).replace(cameras={"camera_model": "PINHOLE", "camera_params": (500.0, 500.0, 320.0, 240.0), "cameras_file": Path("c.json")},
                                    rotation={"method": "glomap"}, features={"max_num_features": 1000})
    data = json.loads(json.dumps(cfg.to_dict()))
    assert data["rotation"]["method"] == "glomap" and data["cameras"]["cameras_file"] == "c.json"
    back = from_dict(data)
    assert back == cfg and back.rotation.method is RotationMethod.GLOMAP
    assert from_dict({}) == RunConfig()


def test_choices_are_enums_that_read_as_strings():
    cfg = RunConfig()
    assert cfg.two_view.method is UsacMethod.MAGSAC and cfg.two_view.method == "magsac" and f"{cfg.two_view.method}" == "magsac"
    assert json.dumps(cfg.two_view.method) == '"magsac"'
    assert cfg.replace(rotation={"method": "irls"}).rotation.method is RotationMethod.IRLS
    with pytest.raises(ConfigError, match="not one of magsac, accurate, msac"):
        cfg.replace(two_view={"method": "ransac"})


@pytest.mark.parametrize("data, words", [
    ({"nope": 1}, "unknown config section or field 'nope'"),
    ({"two_view": {"threshold": 1.0}}, "unknown two_view option 'threshold'"),
    ({"two_view": 3}, "expected an object"),
    ({"seed": "3"}, "seed: '3' is not an integer"),
    ({"seed": True}, "is not an integer"),
    ({"two_view": {"threshold_px": float("nan")}}, "not a finite number"),
    ({"boxes": {"clip": "yes"}}, "not true or false"),
    ({"cameras": {"camera_params": "1,2"}}, "not a list"),
])
def test_from_dict_rejects_what_does_not_fit(data, words):
    with pytest.raises(ConfigError, match=words) as err:
        from_dict(data)
    assert err.value.exit_code == EXIT_USAGE


def test_overrides_parse_text_by_field_type_in_order():
    cfg = apply_overrides(RunConfig(), [
        "seed=5", "two_view.threshold_px=1.5", "boxes.clip=yes", "features.max_num_features=none",
        "cameras.camera_params=1,2,3,4", "cameras.cameras_file=cams.json", "rotation.method=irls", "seed=6",
    ])
    assert cfg.seed == 6 and cfg.two_view.threshold_px == 1.5 and cfg.boxes.clip is True
    assert cfg.features.max_num_features is None and cfg.cameras.camera_params == (1.0, 2.0, 3.0, 4.0)
    assert cfg.cameras.cameras_file == Path("cams.json") and cfg.rotation.method is RotationMethod.IRLS


@pytest.mark.parametrize("item, words", [
    ("two_view.nope=1", "unknown two_view option 'nope'"), ("x.y=1", "unknown config section 'x'"),
    ("seed.x=1", "seed has no options"), ("two_view=1", "unknown two_view option ''"), ("=1", "expected STAGE.KEY=VALUE"),
    ("two_view.min_inliers=1.5", "not an integer"), ("two_view.threshold_px=inf", "not a finite number"),
    # a stage config's own check is a usage error too, not an internal one
    ("two_view.probe_confidence=1.5", "two_view.probe_confidence: need 0 <= probe_confidence < 1"),
    ("features.affine_tilts=0", "features.affine_tilts: need max_num_features"),
    ("two_view.threshold_px=-1", "need threshold_px > 0"), ("two_view.confidence=1.5", "0 < confidence < 1"),
    ("matching.ratio=2", "need 0 < ratio <= 1"), ("features.max_image_size=-5", "need max_image_size >= 0"),
    ("seed=-1", "seed: -1 is negative"),
])
def test_bad_overrides_are_one_line_usage_errors(item, words):
    with pytest.raises(ConfigError, match=words) as err:
        apply_overrides(RunConfig(), [item])
    assert "\n" not in str(err.value) and err.value.exit_code == EXIT_USAGE


def test_load_config_reads_a_run_record_or_a_bare_config(tmp_path):
    cfg = RunConfig(seed=4).replace(two_view={"threshold_px": 2.0})
    run = tmp_path / "prago_run.json"
    run.write_text(json.dumps({"format": "prago-run/1", "config": cfg.to_dict(), "timings_s": {}}))
    bare = tmp_path / "cfg.json"
    bare.write_text(json.dumps({"seed": 4, "two_view": {"threshold_px": 2.0}}))
    assert load_config(run) == cfg == load_config(bare)
    for text, words in (("{", "malformed JSON"), ('{"seed": 1, "seed": 2}', "appears twice"), (json.dumps({"format": "prago-run/1", "config": {"x": 1}}), "unknown config section")):
        bad = tmp_path / "bad.json"
        bad.write_text(text)
        with pytest.raises(InputError, match=words) as err:
            load_config(bad)
        assert str(bad) in str(err.value)
    with pytest.raises(InputError, match="config file not found"):
        load_config(tmp_path / "missing.json")


def test_bundle_adjust_and_clean_tracks_exclude_each_other():
    with pytest.raises(ConfigError, match="exclude each other"):
        RunConfig().replace(bundle_adjust={"enabled": True, "clean_tracks": True})
    assert RunConfig().replace(bundle_adjust={"clean_tracks": True}).bundle_adjust.clean_tracks

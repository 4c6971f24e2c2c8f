"""Exported weights: manifest, checksum, clear failures when missing or corrupt."""

import json

import pytest
import torch

from prago_cli.errors import EXIT_WEIGHTS, WeightsError
from prago_cli.networks.rago import RagoNet
from prago_cli.networks.refine import RefineNet
from prago_cli.networks.weights import export_modules, load_modules, read_manifest


@pytest.fixture()
def exported(tmp_path):
    torch.manual_seed(0)
    export_modules({"refine": RefineNet(hidden=16), "rago": RagoNet(hidden=16)}, tmp_path, {"note": "test"})
    return tmp_path


def test_round_trip(exported):
    manifest = read_manifest(exported)
    assert set(manifest["modules"]) == {"refine", "rago"}
    mods = load_modules(exported)
    assert isinstance(mods["refine"], torch.jit.ScriptModule)


def test_missing_and_corrupt(exported, tmp_path_factory):
    with pytest.raises(WeightsError) as e:
        load_modules(tmp_path_factory.mktemp("empty"))
    assert e.value.exit_code == EXIT_WEIGHTS and "missing" in str(e.value)
    f = exported / read_manifest(exported)["modules"]["rago"]["file"]
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(WeightsError, match="checksum"):
        load_modules(exported)
    f.unlink()
    with pytest.raises(WeightsError, match="missing"):
        load_modules(exported)


def test_unknown_format(exported):
    m = json.loads((exported / "manifest.json").read_text())
    m["format"] = "other/9"
    (exported / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(WeightsError, match="unknown weights format"):
        load_modules(exported)

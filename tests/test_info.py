"""``prago info``: versions, weights (with checksums and card), the colmap binary, threads."""

from __future__ import annotations

import hashlib
import json
import os
import stat
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from prago_cli import __version__, info
from prago_cli.cli import main


@pytest.fixture()
def no_weights(monkeypatch, tmp_path):
    """Search only empty folders, whatever weights the repository holds."""
    monkeypatch.setattr(info, "weights_search_path", lambda: [("test", tmp_path / "empty")])


def test_collect_info_keys_and_versions(no_weights):
    out = info.collect_info()
    assert out["prago"] == __version__
    for dist in ("numpy", "scipy", "opencv-contrib-python-headless", "pycolmap", "torch", "click", "rich", "matplotlib"):
        assert dist in out["versions"]
    assert out["versions"]["numpy"] != "not installed"
    assert out["weights"]["status"] == "none found" and out["weights"]["entries"] == []
    t = out["threads"]
    assert t["cpu_count"] == os.cpu_count() and t["prago_default"] == 2 and t["opencv"] >= 1
    json.dumps(out)  # JSON-ready


def test_weights_search_order_is_the_one_prago_run_uses(monkeypatch, tmp_path):
    from prago_cli.networks import weights

    monkeypatch.setenv(weights.WEIGHTS_ENV, str(tmp_path))
    origins = [origin for origin, _ in info.weights_search_path()]
    assert origins[0] == f"${weights.WEIGHTS_ENV}" and "package" in origins[1] and "repository" in origins[2]
    assert info.weights_search_path()[2][1] == Path(info.__file__).resolve().parents[2] / "weights"
    assert info.weights_search_path is weights.weights_search_path
    # prago run takes the first folder with a manifest from the same list
    (tmp_path / "manifest.json").write_text("{}")
    assert weights.default_weights_dir() == tmp_path


def _weights_folder(tmp_path: Path, good: bytes = b"net-a", manifest=None) -> Path:
    folder = tmp_path / "weights"
    folder.mkdir()
    (folder / "a.pt").write_bytes(good)
    (folder / "b.pt").write_bytes(b"net-b")
    sha = hashlib.sha256(good).hexdigest()
    if manifest is None:
        manifest = {"format": "prago-weights/1", "modules": {
            "refine": {"file": "a.pt", "sha256": sha, "format": "torchscript"},
            "rotavg": {"file": "b.pt", "sha256": "0" * 64},
            "gone": {"file": "c.pt", "sha256": sha},
        }}
    (folder / "manifest.json").write_text(json.dumps(manifest))
    (folder / "CARD.md").write_text("# Training card\ntrained on 7-Scenes small graphs\n")
    return folder


def test_weights_checksums_and_card(monkeypatch, tmp_path):
    folder = _weights_folder(tmp_path)
    monkeypatch.setattr(info, "weights_search_path", lambda: [("empty", tmp_path / "nothing"), ("test", folder)])
    w = info.find_weights()
    assert w["dir"] == str(folder) and w["status"] == "mismatch"
    by_name = {e["name"]: e for e in w["entries"]}
    assert by_name["refine"]["ok"] and by_name["refine"]["sha256"] == hashlib.sha256(b"net-a").hexdigest()
    assert by_name["refine"]["format"] == "torchscript" and by_name["refine"]["size_bytes"] == 5
    assert by_name["rotavg"]["problem"] == "checksum mismatch" and not by_name["rotavg"]["ok"]
    assert by_name["gone"]["problem"] == "file missing"
    assert "7-Scenes" in w["card"]["text"]


def test_weights_ok_and_invalid_manifests(monkeypatch, tmp_path):
    sha = hashlib.sha256(b"net-a").hexdigest()
    folder = _weights_folder(tmp_path, manifest={"format": "prago-weights/1", "modules": {"refine": {"file": "a.pt", "sha256": sha.upper()}}})
    monkeypatch.setattr(info, "weights_search_path", lambda: [("test", folder)])
    w = info.find_weights()
    assert w["status"] == "ok" and w["entries"][0]["name"] == "refine"
    (folder / "manifest.json").write_text("{not json")
    assert info.find_weights()["status"] == "invalid"
    # layouts prago never writes are not guessed at
    for other in ([{"file": "a.pt", "sha256": sha}], {"weights": [{"file": "a.pt", "sha256": sha}]}, {"refine": {"file": "a.pt", "sha256": sha}}):
        (folder / "manifest.json").write_text(json.dumps(other))
        w = info.find_weights()
        assert w["status"] == "invalid" and "prago-weights/1" in w["error"]


def _fake_colmap(folder: Path, script: str) -> None:
    folder.mkdir(exist_ok=True)
    exe = folder / "colmap"
    exe.write_text("#!/bin/sh\n" + script + "\n")
    exe.chmod(exe.stat().st_mode | stat.S_IEXEC)


@pytest.mark.skipif(sys.platform == "win32", reason="shell script as a fake binary")
def test_colmap_binary(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path / "none"))
    assert info.colmap_binary() == {"path": None, "version": None, "first_line": None}
    _fake_colmap(tmp_path / "bin", 'echo "COLMAP 3.9.1 -- Structure-from-Motion and Multi-View Stereo"; echo "usage"')
    monkeypatch.setenv("PATH", str(tmp_path / "bin"))
    c = info.colmap_binary()
    assert c["path"] == str(tmp_path / "bin" / "colmap") and c["version"] == "3.9.1"
    _fake_colmap(tmp_path / "slow", "sleep 5")
    monkeypatch.setenv("PATH", os.pathsep.join([str(tmp_path / "slow"), "/bin", "/usr/bin"]))
    c = info.colmap_binary(timeout_s=0.3)
    assert c["version"] is None and "failed" in c["error"]


def test_parse_colmap_version():
    assert info.parse_colmap_version("COLMAP 3.8 -- Structure-from-Motion and Multi-View Stereo") == "3.8"
    assert info.parse_colmap_version("COLMAP 4.2.1 (Commit bd1fcf6)") == "4.2.1"
    assert info.parse_colmap_version("COLMAP 3.12.0.dev0 -- x") == "3.12.0.dev0"
    assert info.parse_colmap_version("something else") is None


def test_cli_info(no_weights):
    runner = CliRunner()
    res = runner.invoke(main, ["info", "--json"])
    assert res.exit_code == 0, res.stderr
    assert json.loads(res.stdout)["weights"]["status"] == "none found"
    res = runner.invoke(main, ["info"])
    assert res.exit_code == 0
    assert "weights: none found" in res.stdout and "threads:" in res.stdout and "pycolmap" in res.stdout


def test_cli_info_with_weights_and_card(monkeypatch, tmp_path):
    folder = _weights_folder(tmp_path)
    monkeypatch.setattr(info, "weights_search_path", lambda: [("test", folder)])
    res = CliRunner().invoke(main, ["info", "--card"])
    assert res.exit_code == 0
    assert "checksum mismatch" in res.stdout and "file missing" in res.stdout and "7-Scenes" in res.stdout


def test_the_shipped_manifest_format_is_read_and_checked(monkeypatch, tmp_path):
    """The folder `prago train` exports (prago-weights/1) is what `prago info` must read."""
    import torch

    from prago_cli.networks.rago import RagoNet
    from prago_cli.networks.refine import RefineNet
    from prago_cli.networks.weights import export_modules

    torch.manual_seed(0)
    folder = tmp_path / "w"
    export_modules({"refine": RefineNet(hidden=8), "rago": RagoNet(hidden=8)}, folder, {"note": "test"})
    monkeypatch.setenv("PRAGO_WEIGHTS_DIR", str(folder))
    w = info.find_weights()
    assert w["status"] == "ok", w
    assert {e["name"] for e in w["entries"]} == {"refine", "rago"}
    f = folder / "prago_rago_v1.pt"
    f.write_bytes(f.read_bytes()[:-1] + b"x")
    assert info.find_weights()["status"] == "mismatch"


def test_info_reports_the_confidence_weights():
    from prago_cli.info import confidence_weights

    c = confidence_weights()
    assert c["ok"] and c["file"].endswith("confidence_v1.npz") and len(c["sha256"]) == 64


def test_info_reports_the_edge_reliability_weights(tmp_path, monkeypatch):
    import shutil

    from prago_cli.info import edge_weights

    e = edge_weights()
    assert e["ok"] and e["file"].endswith("edge_reliability_v1.npz") and len(e["sha256"]) == 64
    weights = Path(e["file"]).parent
    for name in ("edge_reliability_v1.npz", "edge_reliability_v1.json"):
        shutil.copy(weights / name, tmp_path / name)
    (tmp_path / "edge_reliability_v1.npz").write_bytes((tmp_path / "edge_reliability_v1.npz").read_bytes() + b"x")
    monkeypatch.setenv("PRAGO_WEIGHTS_DIR", str(tmp_path))
    bad = edge_weights()
    assert not bad["ok"] and "sha256 differs" in bad["problem"]

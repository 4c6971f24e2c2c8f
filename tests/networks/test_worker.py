"""The networks' worker process: same outputs as in-process, the same errors for bad weights, and ``prago run``
through it (a fresh process, where torch is not imported) writes the same model as the in-process path."""

from __future__ import annotations

import gc
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from prago_cli.errors import EXIT_WEIGHTS, WeightsError
from prago_cli.networks.apply import run_module
from prago_cli.networks.weights import load_modules
from prago_cli.networks.worker import NetworkWorker, ThreadLoader, start_loading

from golden_inputs import WEIGHTS, rago_inputs, refine_inputs

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "tum_fr3_office"
INTRINSICS = ["--camera-model", "PINHOLE", "--camera-params", "535.4,539.2,320.1,247.6"]


def _numpy(args) -> list:
    return [a.numpy() if hasattr(a, "numpy") else a for a in args]


@pytest.fixture(scope="module")
def worker():
    w = NetworkWorker(WEIGHTS)
    yield w
    w.close()


def test_worker_outputs_equal_the_in_process_ones(worker):
    local = load_modules(WEIGHTS)
    remote = worker.result()
    assert remote["manifest"] == local["manifest"]
    assert remote["refine"].keep_threshold == float(local["refine"].keep_threshold)
    for name, args in (("refine", refine_inputs()), ("rago", rago_inputs())):
        got, want = run_module(remote[name], *_numpy(args)), run_module(local[name], *_numpy(args))
        assert len(got) == len(want)
        for g, w in zip(got, want):
            assert g.dtype == w.dtype and np.array_equal(g, w)


@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="reads the child's environment from /proc")
def test_worker_runs_single_threaded_without_backend_scan(worker):
    environ = Path(f"/proc/{worker._proc.pid}/environ").read_bytes().split(b"\0")
    for setting in (b"OMP_NUM_THREADS=1", b"OPENBLAS_NUM_THREADS=1", b"MKL_NUM_THREADS=1", b"TORCH_DEVICE_BACKEND_AUTOLOAD=0"):
        assert setting in environ
    worker.result()
    assert gc.isenabled()  # the child turned its collector off for the import only: this process's is untouched


def test_worker_reports_a_failed_call_and_answers_the_next(worker):
    rago = worker.result()["rago"]
    with pytest.raises(RuntimeError, match="network worker failed on 'rago'"):
        run_module(rago, np.zeros((3, 3), np.float32))
    # the reply to the next call is the right one: the worker is alive and in step with its caller
    got = run_module(rago, *_numpy(rago_inputs()))
    want = run_module(load_modules(WEIGHTS)["rago"], *_numpy(rago_inputs()))
    assert len(got) == len(want) and all(g.shape == w.shape and np.array_equal(g, w) for g, w in zip(got, want))
    assert worker._proc.poll() is None and not worker.notes


@pytest.mark.parametrize("case", ["corrupt", "missing"])
def test_worker_raises_the_weights_error_of_a_local_load(case, damaged_weights):
    weights, entry = damaged_weights(case, "rago")
    with pytest.raises(WeightsError) as local:
        load_modules(weights)
    w = NetworkWorker(weights)
    try:
        with pytest.raises(WeightsError) as remote:
            w.result()
        with pytest.raises(WeightsError):  # asked again: the same error, no hang
            w.result()
    finally:
        w.close()
    assert str(remote.value) == str(local.value) and entry in str(remote.value)


def test_a_dead_worker_falls_back_to_loading_here():
    w = NetworkWorker(WEIGHTS)
    try:
        w._proc.kill()  # as if it crashed before it answered
        nets = w.result()
        assert not hasattr(nets["refine"], "remote_call")  # the in-process modules
        want = run_module(load_modules(WEIGHTS)["rago"], *_numpy(rago_inputs()))
        assert all(np.array_equal(a, b) for a, b in zip(run_module(nets["rago"], *_numpy(rago_inputs())), want))
        assert len(w.notes) == 1 and "worker process failed" in w.notes[0]
    finally:
        w.close()


def test_a_worker_dying_between_calls_falls_back_for_the_call():
    w = NetworkWorker(WEIGHTS)
    try:
        rago = w.result()["rago"]
        w._proc.kill()
        w._proc.wait()
        got = run_module(rago, *_numpy(rago_inputs()))
        want = run_module(load_modules(WEIGHTS)["rago"], *_numpy(rago_inputs()))
        assert all(np.array_equal(a, b) for a, b in zip(got, want)) and len(w.notes) == 1
    finally:
        w.close()


def test_no_process_can_start_loads_in_a_thread(monkeypatch):
    import subprocess as sp

    import prago_cli.networks.worker as worker_mod

    def refuse(*a, **k):
        raise OSError("no processes here")

    monkeypatch.setattr(worker_mod, "_torch_imported", lambda: False)  # as in a fresh `prago run` process
    monkeypatch.setattr(sp, "Popen", refuse)
    loader = worker_mod.start_loading("auto", "auto", WEIGHTS)
    monkeypatch.undo()
    try:
        assert isinstance(loader, ThreadLoader) and "no processes here" in loader.notes[0]
        assert set(loader.result()) >= {"refine", "rago"}
    finally:
        loader.close()


def test_close_stops_the_child_at_once_and_twice():
    w = NetworkWorker(WEIGHTS)
    w.close()  # most likely still importing torch
    assert w._proc.poll() is not None
    w.close()


def test_start_loading_only_when_the_networks_may_run():
    assert start_loading("off", "irls", WEIGHTS) is None
    assert start_loading("off", "glomap", WEIGHTS) is None
    loader = start_loading("off", "auto", WEIGHTS)
    try:  # torch is imported in this test process: a thread is enough
        assert isinstance(loader, ThreadLoader) and set(loader.result()) >= {"refine", "rago", "manifest"}
    finally:
        loader.close()


def _cli(args: list, cwd: Path) -> subprocess.CompletedProcess:
    """``prago`` in a fresh process (torch not imported: the worker process path)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "src")] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))}
    return subprocess.run([sys.executable, "-m", "prago_cli", *map(str, args)], capture_output=True, text=True, cwd=cwd, env=env, timeout=300)


def test_prago_run_through_the_worker_writes_the_in_process_model(tmp_path):
    from click.testing import CliRunner

    from prago_cli.cli import main

    fresh, here = tmp_path / "fresh", tmp_path / "here"
    always = ["--set", "networks.consult=always"]  # the example's strong pairs need no network: ask for them
    res = _cli(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", fresh, *INTRINSICS, "-q", "--json", *always], tmp_path)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["num_registered"] == 8  # stdout carries the JSON only, nothing from the worker
    res2 = CliRunner().invoke(main, [str(a) for a in ["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", here, *INTRINSICS, "-q", *always]])
    assert res2.exit_code == 0, res2.output
    for f in sorted(p.name for p in (here / "0").iterdir()):
        assert (fresh / "0" / f).read_bytes() == (here / "0" / f).read_bytes(), f
    report = json.loads((fresh / "prago_run.json").read_text())
    nets = report["stats"]["networks"]
    assert {k: nets[k] for k in ("refine", "rotation_averaging", "confidence", "consulted")} == {
        "refine": True, "rotation_averaging": "prago", "confidence": True, "consulted": True}
    assert report["stats"]["peak_rss_mb"]["networks_worker"] > 0  # the worker ran


def test_a_graph_held_by_strong_pairs_never_imports_torch(tmp_path):
    """By default the networks are consulted only where the view graph needs them: on the example (every image
    held by two or more strong pairs) no worker starts and torch is not imported, and the model is the classical
    path's, byte for byte."""
    out, classical = tmp_path / "out", tmp_path / "classical"
    code = (
        "import sys\n"
        "from prago_cli.cli import main\n"
        f"main(['run', {str(EXAMPLE / 'images')!r}, {str(EXAMPLE / 'boxes.json')!r}, '-o', {str(out)!r}, "
        + ", ".join(repr(str(a)) for a in INTRINSICS) + ", '-q'], standalone_mode=False)\n"
        "print('torch' in sys.modules)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == "False"
    report = json.loads((out / "prago_run.json").read_text())
    nets = report["stats"]["networks"]
    assert nets["consulted"] is False and nets["reason"] == "strong pairs hold every image" and nets["weakly_held"] == []
    assert nets["refine"] is False and nets["rotation_averaging"] == "irls"
    assert report["stats"]["peak_rss_mb"]["networks_worker"] is None
    res = _cli(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", classical, *INTRINSICS, "-q", "--no-refine",
                "--rotation-averaging", "irls"], tmp_path)
    assert res.returncode == 0, res.stderr
    for f in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (out / "0" / f).read_bytes() == (classical / "0" / f).read_bytes(), f


def test_prago_run_through_the_worker_exits_6_on_corrupt_weights(tmp_path, damaged_weights):
    weights, entry = damaged_weights("corrupt", "rago")
    out = tmp_path / "out"
    res = _cli(["run", EXAMPLE / "images", EXAMPLE / "boxes.json", "-o", out, *INTRINSICS, "--weights", weights], tmp_path)
    assert res.returncode == EXIT_WEIGHTS
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and entry in lines[0] and "checksum" in lines[0]
    assert not out.exists()

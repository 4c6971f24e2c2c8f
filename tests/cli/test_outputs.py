"""What ``prago run`` guarantees about its output: checked before any work, committed atomically, never lost
to a kill or a signal, success reported only for a replaced output, and byte-identical under ``--seed``."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner

from prago_cli.cli import main
from prago_cli.errors import EXIT_INPUT, EXIT_OUTPUT_EXISTS, EXIT_SIGINT, EXIT_SIGTERM
from prago_cli.io import colmap_model
from prago_cli.io.colmap_model import COMMIT_PAUSE_ENV, commit_output_dir, remove_stale_temporaries

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "tum_fr3_office"
INTRINSICS = ["--camera-model", "PINHOLE", "--camera-params", "535.4,539.2,320.1,247.6"]
RUN = ["run", str(EXAMPLE / "images"), str(EXAMPLE / "boxes.json"), *INTRINSICS]


def _invoke(args):
    return CliRunner().invoke(main, [str(a) for a in args])


def _one_line(res) -> str:
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, res.stderr
    return lines[0]


def _no_work(monkeypatch):
    """Any feature extraction fails the test: output problems must be found before."""
    import prago_cli.pipeline as pipeline

    def refuse(*a, **k):
        raise AssertionError("feature extraction started")

    monkeypatch.setattr(pipeline, "extract_features", refuse)


@pytest.mark.parametrize("case", ["missing_parent", "file_with_overwrite", "parent_is_a_file", "unwritable", "database_is_a_folder",
                                  "database_parent_missing", "plot_parent_missing", "exists"])
def test_impossible_outputs_fail_before_any_work(case, tmp_path, monkeypatch):
    _no_work(monkeypatch)
    out, extra, code = tmp_path / "out", [], EXIT_INPUT
    if case == "missing_parent":
        out = tmp_path / "nope" / "out"
    elif case == "file_with_overwrite":
        out.write_text("x")
        extra = ["--overwrite"]
    elif case == "parent_is_a_file":
        (tmp_path / "f").write_text("x")
        out = tmp_path / "f" / "out"
    elif case == "unwritable":
        real = os.access
        monkeypatch.setattr(colmap_model.os, "access", lambda p, mode: False if Path(p) == tmp_path else real(p, mode))
    elif case == "database_is_a_folder":
        (tmp_path / "db").mkdir()
        extra = ["--database", tmp_path / "db"]
    elif case == "database_parent_missing":
        extra = ["--database", tmp_path / "nope" / "db.db"]
    elif case == "plot_parent_missing":
        extra = ["--plot", tmp_path / "nope" / "p.png"]
    elif case == "exists":
        out.mkdir()
        code = EXIT_OUTPUT_EXISTS
    res = _invoke([*RUN, "-o", out, *extra])
    assert res.exit_code == code, res.stderr
    line = _one_line(res)
    assert line.startswith("error:") and "feature extraction" not in res.stderr


@pytest.mark.parametrize("exchange", [True, False], ids=["exchange", "rename_aside"])
def test_commit_replaces_old_with_new_and_leaves_nothing(exchange, tmp_path, monkeypatch):
    if not exchange:  # a system or file system without renameat2's exchange
        monkeypatch.setattr(colmap_model, "_exchange", lambda a, b: False)
    out, new = tmp_path / "out", tmp_path / ".out.tmp-1"
    out.mkdir()
    (out / "old.txt").write_text("old")
    new.mkdir()
    (new / "new.txt").write_text("new")
    commit_output_dir(new, out)
    assert [p.name for p in out.iterdir()] == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_stale_temporaries_of_dead_runs_only_are_removed(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    out = tmp_path / "out"
    stale = [tmp_path / f".out.tmp-{dead.pid}-abc", tmp_path / f".out.old-{dead.pid}-def"]
    live = [tmp_path / f".out.tmp-{os.getppid()}-ghi", tmp_path / ".out.tmp-notapid"]
    other = tmp_path / f".other.tmp-{dead.pid}-x"
    for p in stale + live + [other]:
        p.mkdir()
    removed = remove_stale_temporaries(out)
    assert sorted(removed) == sorted(map(str, stale))
    assert all(p.exists() for p in live + [other]) and not any(p.exists() for p in stale)


def _fresh(args, env_extra=None, **kw):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "src")] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])),
           **(env_extra or {})}
    # SIGINT as a terminal would deliver it (a test runner started in the background inherits it ignored)
    return subprocess.Popen([sys.executable, "-m", "prago_cli", *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, preexec_fn=_terminal_signals, **kw)


def _terminal_signals() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_SETMASK, set())


def _model_kind(out: Path) -> str:
    """"bin" or "txt": which of the two runs' outputs OUT holds; fails unless OUT is one whole model."""
    files = {p.name for p in (out / "0").iterdir()}
    kinds = [k for k in ("bin", "txt") if {f"cameras.{k}", f"images.{k}", f"points3D.{k}"} <= files]
    assert len(kinds) == 1 and all(f.endswith(kinds[0]) for f in files), files
    kind = kinds[0]
    assert pycolmap.Reconstruction(str(out / "0")).num_reg_images() == 8
    assert json.loads((out / "prago_run.json").read_text())["num_registered"] == 8
    return kind


@pytest.fixture(scope="module")
def old_output(tmp_path_factory):
    """A whole text-format output, copied fresh for each test that replaces it."""
    base = tmp_path_factory.mktemp("old") / "out"
    res = _invoke([*RUN, "-o", base, "--output-format", "txt", "-q"])
    assert res.exit_code == 0, res.stderr
    return base


def _copy_old(old_output, tmp_path) -> Path:
    import shutil

    out = tmp_path / "out"
    shutil.copytree(old_output, out)
    return out


def test_sigkill_inside_the_commit_keeps_the_old_output_and_the_next_run_cleans_up(old_output, tmp_path):
    out = _copy_old(old_output, tmp_path)
    proc = _fresh([*RUN, "-o", out, "--overwrite", "-q"], {COMMIT_PAUSE_ENV: "30"})
    deadline = time.time() + 120
    while time.time() < deadline:  # the new output is complete once its prago_run.json is there
        if any((p / "prago_run.json").exists() for p in tmp_path.glob(".out.tmp-*")):
            break
        time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail("the run never reached its commit")
    proc.kill()
    proc.communicate()
    assert _model_kind(out) == "txt"
    assert list(tmp_path.glob(".out.tmp-*"))  # what the killed run left
    res = _invoke([*RUN, "-o", out, "--overwrite", "--json"])
    assert res.exit_code == 0, res.stderr
    assert _model_kind(out) == "bin" and not list(tmp_path.glob(".out.*"))
    assert any("left by a run that was killed" in w for w in json.loads(res.stdout)["warnings"])


def test_sigkill_at_random_moments_never_loses_the_output(old_output, tmp_path):
    rng = random.Random(7)
    for k in range(4):
        out = _copy_old(old_output, tmp_path / str(k))
        proc = _fresh([*RUN, "-o", out, "--overwrite", "-q"])
        time.sleep(rng.uniform(0.3, 4.0))
        proc.kill()
        proc.communicate()
        kind = _model_kind(out)  # whole, old or new
        if proc.returncode == 0:
            assert kind == "bin"


def _wait_for_library(pid: int, name: str, timeout: float = 60.0) -> None:
    """Until the process has mapped the shared library ``name`` (it got that far in its imports)."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            if name in Path(f"/proc/{pid}/maps").read_text():
                return
        except OSError:
            return
        time.sleep(0.02)


@pytest.mark.parametrize("moment", ["early", "after_pycolmap"])
@pytest.mark.parametrize("sig, code", [(signal.SIGINT, EXIT_SIGINT), (signal.SIGTERM, EXIT_SIGTERM)])
def test_sigint_and_sigterm_end_with_their_code_one_line_and_no_child(sig, code, moment, old_output, tmp_path):
    out = _copy_old(old_output, tmp_path)
    proc = _fresh([*RUN, "-o", out, "--overwrite", "-q"])
    if moment == "early":
        time.sleep(0.8)
    else:  # pycolmap's glog installs its own SIGTERM handler when imported: the run must still end as documented
        _wait_for_library(proc.pid, "pycolmap/_core")
        time.sleep(0.5)
    children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: interrupted"), err
    assert _model_kind(out) == "txt" and not list(tmp_path.glob(".out.*"))
    time.sleep(0.5)
    for c in children:  # the networks' worker went with the run
        stat = Path(f"/proc/{c}/stat")
        assert not stat.exists() or stat.read_text().split()[2] == "Z"


def test_a_closed_stdout_does_not_fail_a_finished_run(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run(f"{sys.executable} -m prago_cli run {EXAMPLE / 'images'} {EXAMPLE / 'boxes.json'} {' '.join(INTRINSICS)} "
                          f"-o {out} --json -q | head -c 10", shell=True, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(ROOT / "src")}, executable="/bin/bash")
    assert proc.stdout == "{\n \"format\""[:10]
    status = subprocess.run(f"set -o pipefail; {sys.executable} -m prago_cli run {EXAMPLE / 'images'} {EXAMPLE / 'boxes.json'} "
                            f"{' '.join(INTRINSICS)} -o {out}2 --json -q | head -c 10 > /dev/null", shell=True, executable="/bin/bash",
                            env={**os.environ, "PYTHONPATH": str(ROOT / "src")}, timeout=300, capture_output=True, text=True)
    assert status.returncode == 0, status.stderr
    assert status.stderr.strip() == ""
    assert _model_kind(out) == "bin" and _model_kind(Path(f"{out}2")) == "bin"


def test_ten_runs_with_one_seed_are_byte_identical(tmp_path):
    import prago_cli
    from prago_cli.config import RunConfig

    cfg = RunConfig(seed=0).replace(cameras={"camera_model": "PINHOLE", "camera_params": (535.4, 539.2, 320.1, 247.6)})
    digests = set()
    for k in range(10):
        prago_cli.run(EXAMPLE / "images", EXAMPLE / "boxes.json", cfg).write(tmp_path / str(k))
        digests.add(tuple((tmp_path / str(k) / "0" / name).read_bytes() for name in ("cameras.bin", "images.bin", "points3D.bin")))
    assert len(digests) == 1


def test_the_command_line_leaves_the_signal_mask_as_it_found_it(old_output):
    assert not signal.pthread_sigmask(signal.SIG_BLOCK, set()) & {signal.SIGINT, signal.SIGTERM}


@pytest.mark.parametrize("bundle_adjust", [{"enabled": True}, {"clean_tracks": True}], ids=["bundle-adjust", "clean-tracks"])
def test_bundle_adjusted_runs_are_byte_identical_too(tmp_path, bundle_adjust):
    import prago_cli
    from prago_cli.config import RunConfig

    cfg = RunConfig(seed=0).replace(cameras={"camera_model": "PINHOLE", "camera_params": (535.4, 539.2, 320.1, 247.6)},
                                    bundle_adjust=bundle_adjust)
    outs = []
    for k in range(2):
        prago_cli.run(EXAMPLE / "images", EXAMPLE / "boxes.json", cfg).write(tmp_path / str(k))
        outs.append(tuple((tmp_path / str(k) / "0" / name).read_bytes() for name in ("cameras.bin", "images.bin", "points3D.bin")))
    assert outs[0] == outs[1]


def _wrapped(signal_error: BaseException) -> RuntimeError:
    """An error as pycolmap raises it when a signal lands in its import: RuntimeError from ImportError from the signal."""
    try:
        try:
            try:
                raise signal_error
            except BaseException as e:
                raise ImportError("initialization failed") from e
        except ImportError:
            raise RuntimeError("Cannot import the C++ backend pycolmap._core.")
    except RuntimeError as e:
        return e


@pytest.mark.parametrize("kind, code", [("SIGINT", EXIT_SIGINT), ("SIGTERM", EXIT_SIGTERM)])
def test_a_signal_wrapped_by_a_library_still_ends_as_the_signal(kind, code, capsys):
    from prago_cli.cli._common import Terminated, fail

    make = KeyboardInterrupt if kind == "SIGINT" else Terminated
    with pytest.raises(SystemExit) as ex:
        fail(_wrapped(make()))
    assert ex.value.code == code
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: interrupted")
    with pytest.raises(SystemExit) as ex:  # the same chain without a signal is an internal error
        fail(_wrapped(ValueError("no")))
    assert ex.value.code == 1


def test_clean_tracks_write_the_poses_of_a_plain_run_and_the_tracks_of_a_bundle_adjusted_one(tmp_path):
    import prago_cli
    from prago_cli.config import RunConfig

    cams = {"camera_model": "PINHOLE", "camera_params": (535.4, 539.2, 320.1, 247.6)}
    recs = {}
    for name, ba in (("plain", {}), ("ba", {"enabled": True}), ("clean", {"clean_tracks": True})):
        prago_cli.run(EXAMPLE / "images", EXAMPLE / "boxes.json", RunConfig(seed=0).replace(cameras=cams, bundle_adjust=ba)).write(tmp_path / name)
        recs[name] = pycolmap.Reconstruction(str(tmp_path / name / "0"))

    def poses(rec):
        return {im.name: im.cam_from_world().matrix() for im in rec.images.values()}

    def tracks(rec):
        return sorted(tuple(sorted((rec.images[e.image_id].name, e.point2D_idx) for e in p.track.elements)) for p in rec.points3D.values())

    plain, ba, clean = (poses(recs[k]) for k in ("plain", "ba", "clean"))
    assert all(np.array_equal(plain[n], clean[n]) for n in plain)  # the initialisation's poses
    assert not all(np.allclose(plain[n], ba[n], atol=1e-6) for n in plain)
    assert tracks(recs["clean"]) == tracks(recs["ba"])  # the adjusted run's tracks
    assert tracks(recs["clean"]) != tracks(recs["plain"])

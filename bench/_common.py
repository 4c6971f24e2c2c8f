"""Shared helpers of the benchmark scripts (not part of the package)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


def require_shared_data(path: Path = SHARED_DATA) -> Path:
    if not path.is_dir():
        print(f"bench: {path} is absent: these benchmarks need the reference data sets of ../shared/data "
              "(not part of this repository). Nothing was measured.", file=sys.stderr)
        sys.exit(2)
    return path


def require_lab_files(*paths: Path) -> None:
    """Exit 2 with a one-line message when one of the lab's files (graphs, boxes, caches) is absent."""
    for p in paths:
        if not p.exists():
            print(f"bench: {p} is absent (make it with the commands of weights/EDGES.md). Nothing was measured.", file=sys.stderr)
            sys.exit(2)


def gt_intrinsics(dataset: Path) -> tuple[str, tuple[float, ...]]:
    """Model and parameters of the first camera of a COLMAP text model (the sets share one camera)."""
    for line in (dataset / "gt" / "cameras.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            parts = line.split()
            return parts[1], tuple(float(x) for x in parts[4:])
    raise ValueError(f"no camera in {dataset / 'gt' / 'cameras.txt'}")


class RssSampler:
    """Samples the resident set size of this process and its children every few ms; peak per labelled
    interval (``_worker.py``'s GLOMAP runs; ``prago run`` reports its own, see :func:`cli_run`)."""

    def __init__(self, period_s: float = 0.005):
        self.period_s = period_s
        self.label = "start"
        self.peaks: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def _vmrss_mb(pid: str) -> float:
        try:
            with open(f"/proc/{pid}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        return int(line.split()[1]) / 1024.0
        except OSError:  # a child that just ended
            pass
        return 0.0

    @classmethod
    def rss_mb(cls) -> float:
        children: set[str] = set()
        for task in Path("/proc/self/task").glob("*"):
            try:
                children.update((task / "children").read_text().split())
            except OSError:
                pass
        return cls._vmrss_mb("self") + sum(cls._vmrss_mb(c) for c in children)

    def _run(self) -> None:
        while not self._stop.is_set():
            r = self.rss_mb()
            self.peaks[self.label] = max(self.peaks.get(self.label, 0.0), r)
            time.sleep(self.period_s)

    def __enter__(self) -> "RssSampler":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def set_label(self, label: str) -> None:
        r = self.rss_mb()
        self.peaks[self.label] = max(self.peaks.get(self.label, 0.0), r)
        self.label = label


def colmap_features(db: Path, images: Path, model: str, params: str, num_threads: int | None = None,
                    per_image: dict[str, list[float]] | None = None) -> None:
    """pycolmap's SIFT of every image in ``images`` into a fresh database ``db``: one camera with the given intrinsics
    (COLMAP model name, parameters as a string), on the CPU, ``num_threads`` (None: pycolmap's default, all).
    ``per_image``: one camera per image instead, each with its parameters (image name -> list, the same model),
    written into the database after extraction."""
    import pycolmap

    pycolmap.logging.minloglevel = 2
    db.parent.mkdir(parents=True, exist_ok=True)
    if db.exists():
        db.unlink()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = model
    reader.camera_params = params
    ext = pycolmap.FeatureExtractionOptions()
    if num_threads is not None:
        ext.num_threads = num_threads
    mode = pycolmap.CameraMode.SINGLE if per_image is None else pycolmap.CameraMode.PER_IMAGE
    pycolmap.extract_features(db, images, camera_mode=mode, reader_options=reader,
                              extraction_options=ext, device=pycolmap.Device.cpu)
    if per_image is not None:
        database = pycolmap.Database.open(str(db))
        try:
            for image in database.read_all_images():
                cam = database.read_camera(image.camera_id)
                cam.params = per_image[image.name]
                cam.has_prior_focal_length = True
                database.update_camera(cam)
        finally:
            database.close()


def run_worker(args: list[str], timeout: float = 900.0) -> dict:
    """Run ``bench/_worker.py`` in a fresh process (so peak memory is per run) and return its JSON."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "_worker.py"), *args], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["failed"])[-1], "wall_s": wall}
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["wall_s"] = wall
    return out


_WARNED_NO_WEIGHTS: list[bool] = []  # cli_run says once per bench process that prago found no network weights


def cli_run(argv: list[str], out: Path, check: bool = True) -> dict:
    """``prago run ... -o OUT`` exactly as a user starts it (``python -m prago_cli``, a fresh process, nothing
    of the bench inside it): wall time seen from outside, CPU time of the process and of the children it
    waited for (the networks' worker), and from ``OUT/prago_run.json`` the stage timings, the peak memory
    (the process's after each stage, the worker's), the networks used and the registered images.

    A failed run exits the bench (``check``) or returns ``{"error": last stderr line, "exit_code", "wall_s"}``.
    """
    import shutil

    shutil.rmtree(out, ignore_errors=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    log = out.with_suffix(".stderr")
    with open(log, "wb") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "prago_cli", "run", *argv, "-o", str(out), "-q"],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)  # reaped by wait4 (for its rusage): tell Popen
    if proc.returncode != 0:
        lines = log.read_text(errors="replace").strip().splitlines() or ["failed"]
        if check:
            raise SystemExit(f"bench: prago run failed (exit {proc.returncode}): {lines[-1]}")
        return {"error": lines[-1], "exit_code": proc.returncode, "wall_s": wall}
    report = json.loads((out / "prago_run.json").read_text())
    nets = report["stats"].get("networks") or {}
    missing = [w for w in report.get("warnings", []) if w.startswith("no network weights")]
    if (missing or nets.get("confidence") is False) and "networks.confidence=off" not in " ".join(argv) and not _WARNED_NO_WEIGHTS:
        # a checkout or copy of src/ without weights/ measures the classical path, without the confidence
        print("bench: prago run found no network weights (no confidence in prago_run.json"
              + (f"; it warned: {missing[0]}" if missing else "") + "): these runs are the classical path, not the default",
              file=sys.stderr)
        _WARNED_NO_WEIGHTS.append(True)
    return {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime, "timings": report["timings_s"],
            "peak_rss_mb": report["stats"].get("peak_rss_mb", {}), "networks": report["stats"].get("networks"),
            "num_registered": report["num_registered"]}


def outside_pipeline_s(run: dict) -> float:
    """Wall time of a :func:`cli_run` run outside ``pipeline.run``: start-up, imports, writing the model."""
    return run["wall_s"] - run["timings"]["total"]


def peak_total(run: dict) -> float:
    """Peak memory of a :func:`cli_run` run (MB): the process's and the networks' worker's, each its own peak
    (together an upper bound of what both held at once)."""
    mem = run.get("peak_rss_mb", {})
    return max(mem.get("process_after_stage", {}).values(), default=0.0) + (mem.get("networks_worker") or 0.0)


def link_subset(src_images: Path, names: list[str], dst: Path) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for n in names:
        target = dst / n
        target.parent.mkdir(parents=True, exist_ok=True)
        if not target.exists():
            os.symlink((src_images / n).resolve(), target)
    return dst


def fmt(v, nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)

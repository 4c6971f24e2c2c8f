"""SIGKILL ``prago run --overwrite`` at random moments on the shipped example: is OUT always whole, old or new?

    python bench/bench_kill.py [--kills 100] [--seed 0] [--commit-share 0.2] [--workdir DIR]

Before each kill OUT holds a whole *old* output (text format); the run writes the *new* one (binary). The
kill lands at a uniform random moment of a run's typical length (measured first), or, for
``--commit-share`` of the kills, inside the commit itself (``PRAGO_TEST_COMMIT_PAUSE_S`` holds it open after
the new output is complete, before it replaces the old). After each kill: OUT must be one whole model, old
or new (``pycolmap`` reads it, 8 images, its ``prago_run.json`` parses), and the exit code says which:
0 only with the new one. A second run on the same OUT then removes what the killed run left. Prints a table.
Needs only the repository.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "tum_fr3_office"
ARGS = ["run", str(EXAMPLE / "images"), str(EXAMPLE / "boxes.json"), "--camera-model", "PINHOLE",
        "--camera-params", "535.4,539.2,320.1,247.6", "-q"]


def _env(extra: dict | None = None) -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "src")] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])),
            **(extra or {})}


def _start(out: Path, extra_env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "prago_cli", *ARGS, "-o", str(out), "--overwrite"], env=_env(extra_env),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def state_of(out: Path) -> str:
    """"old", "new", "missing" or "broken: why"."""
    import pycolmap

    if not out.exists():
        return "missing"
    try:
        files = {p.name for p in (out / "0").iterdir()}
        kinds = [k for k in ("txt", "bin") if {f"cameras.{k}", f"images.{k}", f"points3D.{k}"} <= files]
        if len(kinds) != 1 or not all(f.endswith(kinds[0]) for f in files):
            return f"broken: {sorted(files)}"
        if pycolmap.Reconstruction(str(out / "0")).num_reg_images() != 8:
            return "broken: not 8 images"
        if json.loads((out / "prago_run.json").read_text())["num_registered"] != 8:
            return "broken: prago_run.json"
    except Exception as err:  # noqa: BLE001 - any failure to read is a broken output
        return f"broken: {type(err).__name__}: {err}"
    return {"txt": "old", "bin": "new"}[kinds[0]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kills", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--commit-share", type=float, default=0.2, help="share of the kills aimed inside the commit")
    ap.add_argument("--workdir", type=Path, default=ROOT / ".bench_cache" / "kill")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    shutil.rmtree(args.workdir, ignore_errors=True)
    args.workdir.mkdir(parents=True)
    old = args.workdir / "old"
    subprocess.run([sys.executable, "-m", "prago_cli", *ARGS, "-o", str(old), "--output-format", "txt"], env=_env(), check=True)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "prago_cli", *ARGS, "-o", str(args.workdir / "timing")], env=_env(), check=True)
    typical = time.perf_counter() - t0
    counts: dict[tuple[str, str, str], int] = {}
    leftovers_cleaned = 0
    bad: list[str] = []
    for k in range(args.kills):
        case = args.workdir / f"k{k:03d}"
        out = case / "out"
        shutil.copytree(old, out)
        in_commit = rng.random() < args.commit_share
        if in_commit:
            proc = _start(out, {"PRAGO_TEST_COMMIT_PAUSE_S": "30"})
            deadline = time.time() + 10 * typical
            while time.time() < deadline and not any((p / "prago_run.json").exists() for p in case.glob(".out.tmp-*")):
                time.sleep(0.02)
            time.sleep(rng.uniform(0.0, 0.2))
        else:
            proc = _start(out)
            time.sleep(rng.uniform(0.0, 1.1 * typical))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        state = state_of(out)
        code = "0" if proc.returncode == 0 else ("killed" if proc.returncode == -signal.SIGKILL else str(proc.returncode))
        key = ("commit" if in_commit else "random", code, state)
        counts[key] = counts.get(key, 0) + 1
        if state.startswith("broken") or state == "missing" or (code == "0" and state != "new"):
            bad.append(f"k{k:03d}: exit {code}, OUT {state}")
        if list(case.glob(".out.*")):  # the next run on OUT removes what the killed one left
            subprocess.run([sys.executable, "-m", "prago_cli", *ARGS, "-o", str(out), "--overwrite"], env=_env(),
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
            if not list(case.glob(".out.*")) and state_of(out) == "new":
                leftovers_cleaned += 1
            else:
                bad.append(f"k{k:03d}: the next run left {sorted(p.name for p in case.glob('.out.*'))}")
        shutil.rmtree(case, ignore_errors=True)
    print(f"\n{args.kills} SIGKILLs of `prago run --overwrite` on the example (typical run {typical:.1f} s, seed {args.seed}):\n")
    print("| kill aimed at | exit | OUT afterwards | runs |")
    print("|---|---|---|---|")
    for (where, code, state), n in sorted(counts.items()):
        print(f"| {where} | {code} | {state} | {n} |")
    print(f"\nOUT whole every time: {'yes' if not any('broken' in b or 'missing' in b for b in bad) else 'NO'}; "
          f"exit 0 only with the new output: {'yes' if not any('exit 0' in b for b in bad) else 'NO'}; "
          f"leftovers of killed runs removed by the next run: {leftovers_cleaned}")
    for b in bad:
        print(f"- {b}")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()

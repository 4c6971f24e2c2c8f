"""``prago run`` never imports the lab (synthetic graphs, training, ``prago bench``, EIG-SE3, PoserNet JSON):
the example runs with ``prago_cli.lab`` made unimportable, in this process and in the networks' worker."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "tum_fr3_office"

_BLOCKER = '''
import importlib.abc, sys

class _NoLab(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "prago_cli.lab" or name.startswith("prago_cli.lab."):
            raise ImportError(f"the lab is not importable here: {name}")
        return None

sys.meta_path.insert(0, _NoLab())
'''


def test_prago_run_works_with_the_lab_unimportable(tmp_path):
    (tmp_path / "sitecustomize.py").write_text(_BLOCKER)
    out = tmp_path / "sparse"
    script = (
        "import sys\n"
        "from prago_cli.cli import main\n"
        "try:\n"
        "    main([*sys.argv[1:]], standalone_mode=False)\n"
        "finally:\n"
        "    print('LAB_IMPORTED' if any(m.startswith('prago_cli.lab') for m in sys.modules) else 'NO_LAB', file=sys.stderr)\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(
        [sys.executable, "-c", script, "run", str(EXAMPLE / "images"), str(EXAMPLE / "boxes.json"), "-o", str(out),
         "--camera-model", "PINHOLE", "--camera-params", "535.4,539.2,320.1,247.6", "-q", "--set", "networks.consult=always"],
        capture_output=True, text=True, env=env, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "NO_LAB" in proc.stderr
    summary = json.loads((out / "prago_run.json").read_text())
    assert summary["num_registered"] == 8
    assert not summary["warnings"], summary["warnings"]  # the networks' worker ran too, without the lab
    assert summary["stats"]["networks"]["refine"] is True
    # and the blocker does block: the lab's own command fails to import
    proc = subprocess.run([sys.executable, "-c", "import prago_cli.lab.synth"], capture_output=True, text=True, env=env, timeout=60)
    assert proc.returncode != 0 and "the lab is not importable here" in proc.stderr

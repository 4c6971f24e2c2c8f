"""The README's two fresh-machine commands stay true: CI runs the test command verbatim."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _bash_blocks(text: str) -> list[str]:
    return [b.strip() for b in re.findall(r"```bash\n(.*?)```", text, flags=re.S)]


def test_ci_runs_the_readme_test_command():
    blocks = _bash_blocks((ROOT / "README.md").read_text())
    test_cmds = [b for b in blocks if "pytest" in b]
    assert len(test_cmds) == 1, "the README must hold exactly one test command"
    ci = (ROOT / ".ci" / "run").read_text()
    assert test_cmds[0] in ci.splitlines()


def test_readme_run_command_uses_the_shipped_example():
    blocks = _bash_blocks((ROOT / "README.md").read_text())
    run_cmds = [b for b in blocks if "prago run" in b]
    fresh = [b for b in run_cmds if "pip install" in b]
    assert len(fresh) == 1, "the README must hold exactly one fresh-machine run command"
    assert "pip install torch==2.13.0" in fresh[0]
    for cmd in run_cmds:  # every example command points at files that ship
        for path in re.findall(r"(examples/\S+)", cmd):
            assert (ROOT / path).exists(), path

"""Shared fixtures: a seeded random generator, damaged copies of the weights; makes ``tests/synthetic.py`` importable."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def damaged_weights(tmp_path):
    """``damage(case, module)``: a copy of the shipped weights with ``module``'s file corrupted (one byte
    flipped, so the checksum fails) or missing; returns (folder, the file's name)."""

    def damage(case: str, module: str) -> tuple[Path, str]:
        weights = tmp_path / "weights"
        shutil.copytree(Path(_HERE).parent / "weights", weights)
        entry = json.loads((weights / "manifest.json").read_text())["modules"][module]["file"]
        if case == "corrupt":
            data = bytearray((weights / entry).read_bytes())
            data[len(data) // 2] ^= 0xFF
            (weights / entry).write_bytes(bytes(data))
        else:
            (weights / entry).unlink()
        return weights, entry

    return damage

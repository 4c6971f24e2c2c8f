"""Makes ``tests/io/fuzz_cases.py`` (the fuzz generators shared by the reader and CLI fuzz tests) importable."""

from __future__ import annotations

import sys
from pathlib import Path

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)

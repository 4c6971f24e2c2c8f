"""Exceptions with documented exit codes.

Library code raises these; only ``cli`` turns them into exit codes and one-line messages.

=====  ======================  ==========================================================
code   exception               meaning
=====  ======================  ==========================================================
0      (none)                  success
1      (any other exception)   internal error: a bug, please report it
2      (click usage error)     bad command line (unknown flag, missing argument)
3      InputError              an input file or folder is missing, unreadable or malformed
4      OutputExistsError       the output path exists and ``--overwrite`` was not given
5      NoReconstructionError   inputs were valid but the scene yields no model (counts say why)
6      WeightsError            the network weights are missing, corrupt or incompatible
130    (SIGINT, Ctrl-C)        interrupted: nothing written, an existing output kept
143    (SIGTERM)               terminated: nothing written, an existing output kept
=====  ======================  ==========================================================
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_INPUT = 3
EXIT_OUTPUT_EXISTS = 4
EXIT_NO_RECONSTRUCTION = 5
EXIT_WEIGHTS = 6
EXIT_SIGINT = 130  # 128 + SIGINT, as shells report it
EXIT_SIGTERM = 143  # 128 + SIGTERM


class PragoError(Exception):
    """Base class: a failure the user can act on. ``str(err)`` is one line."""

    exit_code = EXIT_INTERNAL

    def __init__(self, message: str, path: str | Path | None = None, stats: dict[str, Any] | None = None):
        self.path = None if path is None else str(path)
        self.message = message
        self.stats = dict(stats or {})
        super().__init__(f"{self.path}: {message}" if self.path else message)


class InputError(PragoError):
    """A missing, unreadable or malformed input (exit code 3)."""

    exit_code = EXIT_INPUT


class OutputExistsError(PragoError):
    """The output already exists and overwriting was not asked for (exit code 4)."""

    exit_code = EXIT_OUTPUT_EXISTS


class NoReconstructionError(PragoError):
    """Valid inputs that yield no model, e.g. a view graph without edges (exit code 5)."""

    exit_code = EXIT_NO_RECONSTRUCTION


class WeightsError(PragoError):
    """Network weights missing, corrupt (checksum) or incompatible (exit code 6)."""

    exit_code = EXIT_WEIGHTS

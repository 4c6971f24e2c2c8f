"""The ``prago`` command line (``prago = prago_cli.cli:main``).

* :mod:`._common`: console, one-line errors and exit codes, progress, context settings (shared by all commands);
* :mod:`.app`: the group, ``prago run`` and ``prago eval``;
* :mod:`.tools`: ``prago detect``, ``prago export``, ``prago info``;
* the lab's commands (``synth``, ``train``, ``bench``) come from :mod:`prago_cli.lab`, imported only when called.
"""

from prago_cli.cli._common import single_thread_blas
from prago_cli.cli.app import main

__all__ = ["main", "single_thread_blas"]

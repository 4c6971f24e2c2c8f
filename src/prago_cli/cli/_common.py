"""What every ``prago`` command shares: click's context settings, the stderr console, the one-line error and
its exit code, the progress bar, COLMAP's log level. The one place of the command line that knows them
(the library returns data and raises :class:`~prago_cli.errors.PragoError`; see :mod:`prago_cli.errors`).
"""

from __future__ import annotations

import os
import sys
import traceback
from pathlib import Path
from typing import Any, NoReturn

from prago_cli.errors import EXIT_INTERNAL, EXIT_SIGINT, EXIT_SIGTERM, PragoError

CONTEXT_SETTINGS = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


def single_thread_blas() -> None:
    """One OpenBLAS thread for this process, unless the user set it (call before numpy loads; no effect after).

    A run's matrices are small or, in matching, memory-bound: measured on two cores, a second OpenBLAS
    thread made runs slower (it spins waiting for work, taking a core from OpenCV and from the networks'
    worker process). With one thread the classical path on the example ran 0.1-0.35 s faster (three
    sittings, e.g. 1.88 s -> 1.63 s) and matching on four fountain subsets 3.07 s -> 2.46 s.
    """
    if "numpy" not in sys.modules:
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def console():
    """The rich console of logs and progress: stderr, no highlighting."""
    from rich.console import Console

    return Console(stderr=True, highlight=False)


def fail(err: Exception, verbose: int = 0) -> NoReturn:
    """Print one line for the error and exit with its documented code.

    Messages are printed escaped, never as rich markup: paths and values may hold brackets (``[i]``, ``[/]``,
    ``prago[plot]``).
    """
    from rich.markup import escape

    sig = signal_behind(err)
    if sig is not None:  # e.g. Ctrl-C while pycolmap imports: its C++ module's init turns it into an ImportError
        interrupted(sig)
    out = console()
    if isinstance(err, PragoError):
        out.print(f"[bold red]error:[/] {escape(str(err))}", soft_wrap=True)
        sys.exit(err.exit_code)
    if verbose:
        traceback.print_exc()
    out.print(f"[bold red]internal error:[/] {escape(type(err).__name__ + ': ' + str(err))} (rerun with -v for the traceback)", soft_wrap=True)
    sys.exit(EXIT_INTERNAL)


def signal_behind(err: BaseException) -> BaseException | None:
    """The ``KeyboardInterrupt`` or :class:`Terminated` that ``err`` was raised from or while handling (its
    ``__cause__`` and ``__context__`` chains), or None: a signal that a library wrapped in its own error is still a
    signal (pycolmap turns one during its import into ``RuntimeError`` from ``ImportError``)."""
    todo, seen = [err], set()
    while todo:
        e = todo.pop()
        if e is None or id(e) in seen:
            continue
        seen.add(id(e))
        if isinstance(e, (KeyboardInterrupt, Terminated)):
            return e
        todo += [e.__cause__, e.__context__]
    return None


class Terminated(BaseException):
    """SIGTERM, raised in the main thread like ``KeyboardInterrupt`` for SIGINT (see :func:`handle_signals`)."""


_RECEIVED: list[int] = []  # the signals handle_signals' handlers saw (cleared by fresh=True and restore_signals)


def handle_signals(fresh: bool = False) -> dict:
    """SIGTERM ends the command as Ctrl-C does: unwinding (temporary output removed, the networks' worker
    stopped) to one line and exit code 143 (:func:`interrupted`); SIGINT raises ``KeyboardInterrupt`` as
    Python's own handler does. Both handlers also record the signal, for :func:`raise_if_signalled`. Returns the
    handlers it replaced, for :func:`restore_signals` when the command ends (a caller that runs the command in its
    own process, a test or a script through click, gets its own handlers back). ``fresh``: forget the signals
    recorded before.

    Call it again once pycolmap is imported: its glog installs a C-level SIGTERM handler at import that prints
    a stack trace and kills the process (measured: exit -15 and 40 lines of trace)."""
    import signal

    if fresh:
        _RECEIVED.clear()

    def _terminate(signum, frame):
        _RECEIVED.append(signum)
        raise Terminated()

    def _interrupt(signum, frame):
        _RECEIVED.append(signum)
        raise KeyboardInterrupt()

    return {signal.SIGTERM: signal.signal(signal.SIGTERM, _terminate), signal.SIGINT: signal.signal(signal.SIGINT, _interrupt)}


def raise_if_signalled() -> None:
    """Raise :class:`Terminated` or ``KeyboardInterrupt`` for a signal that arrived and whose exception did not
    unwind the command. Python drops an exception raised inside some callbacks: a SIGINT that landed in importlib's
    module-lock cleanup printed "Exception ignored in ..." and the run went on to write its output and exit 0
    (seen in CI, on a loaded machine, with a SIGINT 0.8 s after the start)."""
    import signal

    if _RECEIVED:
        raise Terminated() if _RECEIVED[-1] == signal.SIGTERM else KeyboardInterrupt()


def restore_signals(previous: dict) -> None:
    """Put back the handlers that :func:`handle_signals` replaced (the default where one was not set from
    Python), and forget the signals recorded: a later command in the same process starts clean."""
    import signal

    _RECEIVED.clear()
    for signum, handler in previous.items():
        signal.signal(signum, handler if handler is not None else signal.SIG_DFL)


def interrupted(err: BaseException) -> NoReturn:
    """One line and exit code 130 (SIGINT) or 143 (SIGTERM) for a command stopped by a signal."""
    name, code = ("SIGTERM", EXIT_SIGTERM) if isinstance(err, Terminated) else ("SIGINT", EXIT_SIGINT)
    try:
        console().print(f"[bold red]error:[/] interrupted ({name}): nothing was written", soft_wrap=True)
    except Exception:  # noqa: BLE001 - stderr itself may be gone
        pass
    sys.exit(code)


def defer_signals():
    """SIGINT and SIGTERM wait (blocked) from now until :func:`release_signals`: the output is being committed,
    and a run that replaced its output must report success. Returns the previous signal mask."""
    import signal

    if not hasattr(signal, "pthread_sigmask"):
        return None
    return signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})


def release_signals(previous) -> None:
    """Undo :func:`defer_signals`; a SIGINT or SIGTERM that arrived meanwhile is dropped (the command finished
    what it was asked to do, and says so)."""
    import signal

    if previous is None:
        return
    for _ in range(4):  # consume what is pending, at most once per signal and a little more
        if signal.sigtimedwait({signal.SIGINT, signal.SIGTERM}, 0) is None:
            break
    signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def echo_stdout(text: str) -> None:
    """Print machine output on stdout; a reader that closed the pipe (``| head``) does not turn a finished
    command into a failure."""
    import click

    try:
        click.echo(text)
        sys.stdout.flush()
    except BrokenPipeError:
        # the reader is gone: drop what is left, and let the interpreter's final flush find nothing to write
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())


def silence_colmap(verbose: int) -> None:
    """COLMAP's own logs only with ``-vv``."""
    import pycolmap

    pycolmap.logging.minloglevel = 0 if verbose >= 2 else 2


def require_plotting(png: Path) -> None:
    """Fail before any work when --plot cannot be served; the message names ``pip install prago[plot]``."""
    from prago_cli.errors import InputError
    from prago_cli.plots import require_matplotlib

    require_matplotlib()
    if not Path(png).absolute().parent.is_dir():
        raise InputError("the folder of the plot does not exist", path=Path(png).absolute().parent)


class ProgressUI:
    """Adapts ``progress(stage, done, total)`` callbacks to a rich progress bar on stderr."""

    LABELS = {
        "inputs": "reading inputs", "features": "extracting features", "pairs": "selecting pairs", "matching": "matching pairs",
        "two_view": "5-point per pair", "view_graph": "view graph", "rotation_averaging": "rotation averaging",
        "translation_averaging": "translation averaging", "triangulation": "triangulation",
        "bundle_adjustment": "bundle adjustment", "refinement": "pose refinement network",
    }

    def __init__(self, enabled: bool, remaining: bool = False):
        self.enabled = enabled
        self.remaining = remaining  # also an estimate of the time left (long runs of known size)
        self.progress = None
        self.tasks: dict[str, Any] = {}

    def __enter__(self) -> "ProgressUI":
        if self.enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

            columns = [TextColumn("{task.description:<24}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn()]
            if self.remaining:
                columns.append(TimeRemainingColumn())
            self.progress = Progress(*columns, console=console(), transient=True)
            self.progress.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self.progress is not None:
            self.progress.__exit__(*exc)

    def __call__(self, stage: str, done: int, total: int) -> None:
        raise_if_signalled()  # a signal whose exception Python dropped ends the run at the next step, not at its end
        if self.progress is None:
            return
        if stage not in self.tasks:
            self.tasks[stage] = self.progress.add_task(self.LABELS.get(stage, stage), total=total or None)
        task = self.tasks[stage]
        if total:
            self.progress.update(task, completed=done, total=total)

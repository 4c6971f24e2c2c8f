"""The scripted modules in a helper process, so that ``prago run`` never imports torch itself.

Importing torch costs about 1.4 s of CPU, mostly Python-level work that holds the interpreter lock. In a
thread of the ``prago run`` process it competes with feature extraction and matching for the lock and the
two cores; in its own process it runs beside them on whatever core is free (measured on the 8-image
example, 2 cores: +1.0 s of wall time with a loader thread). :class:`NetworkWorker` starts
``python -m prago_cli.networks.worker FOLDER``, which loads and checksum-verifies the modules
(:func:`~prago_cli.networks.weights.load_modules`) and then answers calls. The parent gets
:class:`RemoteModule` handles that :func:`prago_cli.networks.apply.run_module` calls like local modules:
numpy arrays in, numpy arrays out, computed by the same TorchScript modules under the same
:class:`~prago_cli.networks.apply.inference` settings, so the numbers are the same as in-process.

Protocol (pickle frames on the child's stdin/stdout; the child's own prints go to stderr):
child -> ``("ok", {"manifest": ..., "attrs": {name: {...}}})`` once loaded, or ``("weights_error",
message, path)`` / ``("error", text, None)``; then per request ``("call", name, args)`` ->
``("ok", outputs, None)`` or ``("call_error", traceback, None)``; end of input (or a kill) stops it.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

from prago_cli.errors import WeightsError


def wants_networks(refine: str, rotation_method: str) -> bool:
    """Whether a run with these settings (``NetworksConfig.refine``, ``RotationAveragingConfig.method``)
    may use the networks, so that their weights are worth loading."""
    return refine != "off" or rotation_method in ("auto", "prago")


def loads_early(cfg) -> bool:
    """Whether a run with ``cfg`` (a :class:`~prago_cli.config.RunConfig`) starts loading the networks before its
    first stage: when they were asked for (``networks.refine=on``, ``rotation.method=prago``) or are consulted on
    every graph (``networks.consult=always``). Otherwise the run decides after its view graph
    (:func:`~prago_cli.networks.guard.consult_decision`) and loads them only if they are needed."""
    if not wants_networks(cfg.networks.refine, cfg.rotation.method):
        return False
    return cfg.networks.refine == "on" or cfg.rotation.method == "prago" or cfg.networks.consult == "always"


def weights_folder(weights_dir: str | Path | None) -> Path | None:
    """The folder the weights load from: ``weights_dir`` when given, else the default one (or None)."""
    from prago_cli.networks.weights import default_weights_dir

    return Path(weights_dir) if weights_dir else default_weights_dir()


def _torch_imported() -> bool:
    return "torch" in sys.modules


def start_loading(refine: str, rotation_method: str, weights_dir: str | Path | None):
    """Start loading the networks in the background, if the run may use them; None otherwise.

    In a :class:`NetworkWorker` process when this process has not imported torch (``prago run``), so
    that the import runs beside this process's own imports and feature extraction; in a
    :class:`ThreadLoader` when torch is already here (a library caller, the tests). The handle has
    ``folder``, ``result()`` and ``close()``; this module imports nothing heavy, so a caller can start
    it before importing the pipeline.
    """
    if not wants_networks(refine, rotation_method):
        return None
    folder = weights_folder(weights_dir)
    if folder is None:
        return None
    if _torch_imported() or not sys.executable:
        return ThreadLoader(folder)
    try:
        return NetworkWorker(folder)
    except OSError as err:  # no process can be started here: load in this process instead
        loader = ThreadLoader(folder)
        loader.notes.append(f"could not start the networks' worker process ({err}); loaded them in this process")
        return loader


class ThreadLoader:
    """Loads the networks of ``folder`` in a background thread; :meth:`result` waits and returns them.

    A :class:`~prago_cli.errors.WeightsError` raised while loading is raised again by :meth:`result`, so
    a missing or corrupt file is reported exactly as a load in the foreground would report it.
    """

    def __init__(self, folder: Path):
        self.folder = folder
        self.notes: list[str] = []  # what the run should report about the loading
        self._nets: dict | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            from prago_cli.networks.weights import load_modules

            self._nets = load_modules(self.folder)
        except BaseException as err:  # noqa: BLE001 - handed to the caller of result()
            self._error = err

    def result(self) -> dict:
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._nets

    def peak_rss_mb(self) -> float | None:
        """None: the networks load in this process (its own peak memory covers them)."""
        return None

    def close(self) -> None:
        pass


class RemoteModule:
    """Stands for the scripted module ``name`` living in a :class:`NetworkWorker`; carries its plain
    attributes (``keep_threshold``)."""

    def __init__(self, worker: "NetworkWorker", name: str, attrs: dict[str, Any]):
        self._worker = worker
        self.name = name
        for k, v in attrs.items():
            setattr(self, k, v)

    def remote_call(self, args: tuple) -> Any:
        return self._worker.call(self.name, args)


class NetworkWorker:
    """Loads the modules of ``folder`` in a child process; :meth:`result` waits for them.

    The worker only saves time: if it dies or fails for any reason but bad weights, the modules are loaded
    in this process instead and ``notes`` says so. Always :meth:`close` it (the child also stops when this
    process ends, since its input closes).
    """

    def __init__(self, folder: Path):
        import prago_cli

        self.folder = folder
        self.notes: list[str] = []  # what the run should report about the loading
        self._nets: dict | None = None
        self._local: dict | None = None  # the modules loaded here, once the worker failed
        self._error: BaseException | None = None
        env = dict(os.environ)
        # the child imports this very package, wherever this process found it
        package_root = str(Path(prago_cli.__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join([package_root] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        # the child runs torch on one thread (as the modules are called in a run) and its numpy does nothing
        # heavy: BLAS thread pools there would only spin against the run for the two cores
        env.update({name: "1" for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")})
        # nor does it look for out-of-tree device backends (an entry-point scan of every installed package)
        env["TORCH_DEVICE_BACKEND_AUTOLOAD"] = "0"
        args = [sys.executable, "-m", "prago_cli.networks.worker", str(folder)]
        self._proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)

    def _recv(self) -> tuple:
        try:
            return pickle.load(self._proc.stdout)
        except (EOFError, pickle.UnpicklingError, OSError):
            return ("error", f"it stopped (exit code {self._proc.wait()})", None)

    def _load_here(self, why: str) -> dict:
        if self._local is None:
            from prago_cli.networks.weights import load_modules

            self.notes.append(f"the networks' worker process failed ({why}); loaded them in this process")
            self._local = load_modules(self.folder)
        return self._local

    def result(self) -> dict:
        """``{"refine": module, "rago": module, "manifest": dict}`` (:class:`RemoteModule` handles while
        the worker serves); raises :class:`~prago_cli.errors.WeightsError` exactly as a load in this
        process would."""
        if self._nets is None and self._error is None:
            status, payload, path = self._recv()
            if status == "ok":
                self._nets = {name: RemoteModule(self, name, attrs) for name, attrs in payload["attrs"].items()}
                self._nets["manifest"] = payload["manifest"]
            elif status == "weights_error":
                self._error = WeightsError(payload, path=path)
            else:
                try:
                    self._nets = self._load_here(payload)
                except BaseException as err:  # noqa: BLE001 - raised again on every call, as ThreadLoader does
                    self._error = err
        if self._error is not None:
            raise self._error
        return self._nets

    def call(self, name: str, args: tuple) -> Any:
        if self._local is None:
            try:
                pickle.dump(("call", name, args), self._proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
                self._proc.stdin.flush()
                status, payload, _ = self._recv()
            except OSError:  # the pipe broke: the child is gone
                status, payload = "error", f"it stopped (exit code {self._proc.wait()})"
            if status == "ok":
                return payload
            if status == "call_error":  # the call itself failed: it would fail here too
                raise RuntimeError(f"the network worker failed on {name!r}: {payload}")
            self._load_here(payload)
        from prago_cli.networks.apply import run_module

        return run_module(self._local[name], *args)

    def peak_rss_mb(self) -> float | None:
        """The child's peak resident set size so far (MB; Linux ``VmHWM``), None where it cannot be read."""
        try:
            with open(f"/proc/{self._proc.pid}/status") as f:
                for line in f:
                    if line.startswith("VmHWM:"):
                        return int(line.split()[1]) / 1024.0
        except (OSError, ValueError):
            pass
        return None

    def close(self) -> None:
        """Stop the child now (it holds nothing worth a graceful exit, and may still be importing torch).
        Safe to call twice."""
        if self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()
        for stream in (self._proc.stdin, self._proc.stdout):
            try:
                stream.close()
            except OSError:
                pass


def _die_with_parent() -> None:
    """Linux: the kernel sends SIGKILL to this process when its parent dies (also a SIGKILL of ``prago run``),
    so that no worker outlives the run, importing torch for nobody."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes
        import signal

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover - no prctl: the closed pipe still stops it
        pass


def _serve(folder: Path) -> None:
    import signal

    _die_with_parent()
    if os.getppid() == 1:  # the parent is already gone
        return
    # Ctrl-C reaches the whole process group: the parent handles it and kills this process
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # anything the libraries print goes to stderr, never into the protocol
    inp = sys.stdin.buffer

    def send(msg: tuple) -> None:
        pickle.dump(msg, out, protocol=pickle.HIGHEST_PROTOCOL)
        out.flush()

    import gc

    # importing torch allocates hundreds of thousands of long-lived objects: with the collector on, it scans
    # them again and again (about a tenth of the import's CPU, taken from the run beside it)
    gc.disable()
    try:
        from prago_cli.networks.weights import load_modules

        nets = load_modules(folder)
    except WeightsError as err:
        send(("weights_error", err.message, err.path))
        return
    except Exception as err:  # noqa: BLE001 - reported to the parent, which raises it
        send(("error", f"{type(err).__name__}: {err}", None))
        return
    attrs = {name: {"keep_threshold": float(getattr(m, "keep_threshold", 0.0))} for name, m in nets.items() if name != "manifest"}
    send(("ok", {"manifest": nets["manifest"], "attrs": attrs}, None))
    from prago_cli.networks.apply import run_module

    gc.freeze()  # what the import left is never garbage: keep it out of every later collection
    gc.enable()

    while True:
        try:
            msg = pickle.load(inp)
        except EOFError:
            return
        if msg[0] != "call":
            return
        _, name, args = msg
        try:
            send(("ok", run_module(nets[name], *args), None))
        except Exception:  # noqa: BLE001
            import traceback

            send(("call_error", traceback.format_exc(limit=3), None))


if __name__ == "__main__":
    try:
        _serve(Path(sys.argv[1]))
    except (BrokenPipeError, EOFError):  # the parent is gone (killed, or closed the pipe): nothing to tell anyone
        try:
            sys.stderr.close()
        finally:
            os._exit(0)

"""Run a calibration engine in a child process, so it shares no GIL with the service.

A calibration job in a thread of the service holds the GIL for much of its run: measured
with ``benchmarks/bench_ingest.py --busy`` (a pure-Python job), ingest fell from 22-43 M to
8-26 M events/s (below the 12 M events/s goal in half the runs).  :func:`run_in_child` runs
``engine(recording, params, progress)`` in a ``spawn``-ed process instead: the buffered
recording is pickled to it (numpy columns, ~1 GB/s), progress comes back over a pipe and is
passed to ``progress`` in the calling thread, the result document (or the error) at the end.

Errors: an :class:`~evlcal.service.errors.EvlcalError` raised by the engine is raised again
here with the same class and message; anything else, or the child dying, becomes a
:class:`~evlcal.service.errors.CalibrationError` naming what happened.  ``stop`` set: the
child is terminated.  The engine must be picklable (a module-level function).
"""

from __future__ import annotations

import multiprocessing as mp
import threading
from typing import Callable

from . import errors
from .errors import CalibrationError, EvlcalError

__all__ = ["run_in_child"]


def _child(conn, engine, recording, params) -> None:
    import signal
    import sys

    from . import parallel

    def progress(fraction: float, message: str = "") -> None:
        conn.send(("progress", float(fraction), str(message)))

    terminated = []

    def on_term(*_):
        terminated.append(True)
        sys.exit(143)

    # terminate() sends SIGTERM: unwind, so the finally below stops the engine's helper process
    signal.signal(signal.SIGTERM, on_term)
    try:
        result = engine(recording, params, progress)
        if not isinstance(result, dict) and callable(getattr(result, "to_dict", None)):
            result = result.to_dict()
        conn.send(("result", result))
    except EvlcalError as exc:
        conn.send(("error", type(exc).__name__, str(exc)))
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which fails the job
        conn.send(("crash", f"{type(exc).__name__}: {exc}"))
    finally:
        # a multiprocessing child skips atexit and joins its children at exit: stop the helper
        parallel.shutdown(wait=True, kill=bool(terminated))
        conn.close()


def _error_class(name: str) -> type:
    cls = getattr(errors, name, None)
    return cls if isinstance(cls, type) and issubclass(cls, EvlcalError) else CalibrationError


def run_in_child(engine: Callable, recording, params: dict, progress: Callable[[float, str], None],
                 stop: threading.Event | None = None, poll_s: float = 0.1):
    """``engine(recording, params, progress)`` in a child process; returns its result."""
    ctx = mp.get_context("spawn")
    receive, send = ctx.Pipe(duplex=False)
    # not daemonic: a daemonic process cannot have children, and the engine shares its
    # per-window work with a helper process (service/parallel.py); the finally below always
    # joins or terminates it
    proc = ctx.Process(target=_child, args=(send, engine, recording, params), name="evlcal-job", daemon=False)
    try:
        proc.start()
    except Exception as exc:  # e.g. an engine or recording that cannot be pickled
        raise CalibrationError(f"calibration process not started: {type(exc).__name__}: {exc}") from None
    finally:
        send.close()
    try:
        while True:
            if stop is not None and stop.is_set():
                raise CalibrationError("the service stopped before this job finished")
            if receive.poll(poll_s):
                try:
                    msg = receive.recv()
                except EOFError:
                    proc.join(2.0)
                    raise CalibrationError(f"the calibration process exited (code {proc.exitcode}) "
                                           "without a result") from None
                if msg[0] == "progress":
                    progress(msg[1], msg[2])
                elif msg[0] == "result":
                    return msg[1]
                elif msg[0] == "error":
                    raise _error_class(msg[1])(msg[2])
                else:
                    raise CalibrationError(f"the calibration process failed: {msg[1]}")
            elif not proc.is_alive() and not receive.poll(0):
                raise CalibrationError(f"the calibration process died (exit code {proc.exitcode})")
    finally:
        receive.close()
        proc.join(2.0)
        if proc.is_alive():
            proc.terminate()
            proc.join(2.0)

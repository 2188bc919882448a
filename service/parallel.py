"""Helper processes for the calibration's independent per-window work.

On the 2-core target the calibration runs in this process and ONE spawned helper
process: small_gicp holds the GIL while it registers, and the contrast-maximisation
objective releases it only in parts, so threads gained nothing (measured: 60 windows of
GICP, 5.3 s with one thread, 5.7 s with two).  The helpers are spawned once (lazily, or
early by :func:`warm_up` so their start overlaps other work) and kept for the life of the
process; each is a single-process executor, so tasks sent to one helper run in order and
may rely on state an earlier task left there (:func:`helper_state`).

Whatever runs in a helper gives the same result as in this process (the split of the work
never depends on how many helpers there are); where no helper can be had (a daemonic
process cannot have children, or spawning failed) the callers run everything here.

BLAS threads: numpy's OpenBLAS starts one thread per core in every process, and its threads
spin while they wait; contrast maximisation's matrix products (3 x 9 by 9 x 32 k, 6 x 32 k by
32 k x 6) are far too small to gain from them.  With two processes on two cores each had two
BLAS threads: a window's event image (30 k events) took 2.2-8 ms CPU instead of 1.1-1.3 ms with
one.  So the helpers run with one BLAS thread, and the calibrator runs its work here inside
:func:`single_threaded_blas`; the results are bit-identical (OpenBLAS splits a product's
output, not its sums, among threads: checked on the office 3 s + 4 s calibration).
"""

from __future__ import annotations

import atexit
import contextlib
import multiprocessing as mp
import threading
from concurrent.futures import Future, ProcessPoolExecutor

__all__ = ["helpers", "warm_up", "helper_state", "run_split", "helper_cpu_s", "shutdown", "single_threaded_blas",
           "blas_threads", "Claim", "run_claimed"]

_lock = threading.Lock()
_helpers: list[ProcessPoolExecutor] = []
_disabled = False


def _can_spawn() -> bool:
    return not _disabled and not mp.current_process().daemon


def helpers(n: int) -> list[ProcessPoolExecutor]:
    """Up to ``n`` helper executors (one spawned process each); ``[]`` when none can be had."""
    if n <= 0 or not _can_spawn():
        return []
    with _lock:
        while len(_helpers) < n:
            ex = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=_init_helper)
            try:
                with _main_hidden():
                    ex.submit(_noop)  # starts the process now, with __main__ hidden
            except Exception:  # noqa: BLE001 - cannot spawn here: run everything in this process
                ex.shutdown(wait=False, cancel_futures=True)
                break
            _helpers.append(ex)
        return list(_helpers[:n])


class _main_hidden:
    """Spawning re-runs the parent's ``__main__`` script in the child unless it is guarded by
    ``if __name__ == "__main__"``; a helper needs nothing from it, so it is hidden meanwhile."""

    def __enter__(self):
        import sys

        self._main = sys.modules.get("__main__")
        self._saved = {}
        for k in ("__file__", "__spec__"):
            if self._main is not None and hasattr(self._main, k):
                self._saved[k] = getattr(self._main, k)
                if k == "__spec__":
                    setattr(self._main, k, None)
                else:
                    delattr(self._main, k)
        return self

    def __exit__(self, *exc):
        for k, v in self._saved.items():
            setattr(self._main, k, v)
        return False


def _noop() -> int:
    return 0


def _init_helper() -> None:
    """A helper's start: one BLAS thread (see the module doc), also for the OpenBLAS libraries its
    tasks load later (OpenCV's wheel bundles one of its own, which otherwise starts with a thread per
    core): OpenBLAS reads ``OPENBLAS_NUM_THREADS`` when it is loaded."""
    import os

    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    try:
        _set_blas_threads(1)
    except Exception:  # noqa: BLE001 - a failing initializer would break the helper; it runs as it is
        pass


# ---------------------------------------------------------------------------------------
# BLAS threads
# ---------------------------------------------------------------------------------------

_blas_depth = 0
_blas_saved: dict = {}


def _blas_controls() -> dict:
    """``{path: (get_num_threads, set_num_threads)}`` (ctypes) of every OpenBLAS library loaded in
    this process (numpy's; scipy's when loaded), found through ``/proc/self/maps`` (Linux; ``{}``
    elsewhere or when none exports the calls).  Looked up on every call (~1 ms): a library loaded since
    (scipy's) is found too."""
    import ctypes

    import numpy  # noqa: F401 - loads numpy's OpenBLAS

    paths = []
    try:
        with open("/proc/self/maps") as f:
            for line in f:
                parts = line.split(maxsplit=5)
                if len(parts) == 6 and "openblas" in parts[5].lower() and parts[5].strip() not in paths:
                    paths.append(parts[5].strip())
    except OSError:
        pass
    found = {}
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for pre in ("scipy_openblas", "openblas"):
            for suf in ("64_", "_64_", ""):
                get = getattr(lib, f"{pre}_get_num_threads{suf}", None)
                put = getattr(lib, f"{pre}_set_num_threads{suf}", None)
                if get is not None and put is not None:
                    get.restype, get.argtypes = ctypes.c_int, []
                    put.restype, put.argtypes = None, [ctypes.c_int]
                    found[path] = (get, put)
                    break
            else:
                continue
            break
    return found


def blas_threads() -> list[int]:
    """The thread count of every OpenBLAS library loaded in this process (``[]``: none found)."""
    return [int(get()) for get, _ in _blas_controls().values()]


def _set_blas_threads(n) -> None:
    """``n`` threads for every OpenBLAS library, or ``n`` a dict ``{path: threads}`` for those named."""
    for path, (_, put) in _blas_controls().items():
        k = n.get(path) if isinstance(n, dict) else n
        if k is not None:
            put(int(k))


class single_threaded_blas(contextlib.ContextDecorator):
    """Context (or decorator): this process's OpenBLAS runs on one thread inside (restored on exit;
    nests, and threads entering it share one setting).  The calibration's two processes then use
    the two cores instead of four spinning BLAS threads (module doc); results do not change."""

    def __enter__(self):
        global _blas_depth, _blas_saved
        with _lock:
            if _blas_depth == 0:
                _blas_saved = {path: int(get()) for path, (get, _) in _blas_controls().items()}
                _set_blas_threads(1)
            _blas_depth += 1
        return self

    def __exit__(self, *exc):
        global _blas_depth
        with _lock:
            _blas_depth -= 1
            if _blas_depth == 0:
                _set_blas_threads(dict(_blas_saved))
        return False


def warm_up(n: int) -> None:
    """Start ``n`` helpers now (their Python start-up, ~0.5 s, then overlaps the caller's work)."""
    for ex in helpers(n):
        try:
            ex.submit(_noop)
        except Exception:  # noqa: BLE001 - a broken helper is replaced on the next use
            _drop(ex)


def _drop(ex: ProcessPoolExecutor) -> None:
    with _lock:
        if ex in _helpers:
            _helpers.remove(ex)
    try:
        ex.shutdown(wait=False, cancel_futures=True)
    except Exception:  # noqa: BLE001
        pass


def submit(ex: ProcessPoolExecutor, fn, *args) -> Future | None:
    """``ex.submit(fn, *args)``, or None when the helper is broken (it is then dropped)."""
    try:
        return ex.submit(fn, *args)
    except Exception:  # noqa: BLE001 - BrokenProcessPool, RuntimeError after shutdown
        _drop(ex)
        return None


def result(ex: ProcessPoolExecutor, fut: Future | None):
    """The future's result, or raise :class:`HelperLost` when the helper died (the caller then
    computes the task itself); exceptions of the task itself propagate."""
    from concurrent.futures.process import BrokenProcessPool

    if fut is None:
        raise HelperLost("helper unavailable")
    try:
        return fut.result()
    except BrokenProcessPool as exc:
        _drop(ex)
        raise HelperLost(str(exc)) from None


class Claim:
    """A token that this process and a helper race for, once (a file created exclusively): a task
    sent to the helper can be taken back and done here if the helper has not started it, even
    when it is already in the helper's queue (where ``Future.cancel`` no longer works).  Picklable
    (a path); :meth:`release` removes the file."""

    def __init__(self):
        import os
        import tempfile
        import uuid

        self.path = os.path.join(tempfile.gettempdir(), f"evlcal-claim-{os.getpid()}-{uuid.uuid4().hex}")

    def take(self) -> bool:
        """True for the first caller (in any process); False after.  Where the file cannot be made
        at all both sides get True (the task then runs twice, with the same result)."""
        import os

        try:
            os.close(os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            return False
        except OSError:
            return True
        return True

    def release(self, *_args) -> None:
        import os

        try:
            os.unlink(self.path)
        except OSError:
            pass


def run_claimed(claim: Claim, fn, *args):
    """In a helper: ``fn(*args)`` if ``claim`` is still free, else None (this process took it)."""
    return fn(*args) if claim.take() else None


class HelperLost(RuntimeError):
    """The helper process died or could not be started; compute the task locally."""


def helper_cpu_s() -> float:
    """CPU seconds (user + system) used so far by the live helper processes (Linux /proc;
    0 elsewhere): for benchmarks, whose process CPU time does not include them."""
    import os

    tot = 0.0
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    with _lock:
        pids = [pid for ex in _helpers for pid in list(getattr(ex, "_processes", None) or {})]
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            tot += (int(fields[11]) + int(fields[12])) / tick
        except (OSError, IndexError, ValueError):
            pass
    return tot


# state kept inside a helper between tasks (e.g. the static map, built once per calibration)
_STATE: dict = {}


def helper_state() -> dict:
    """The dict a helper keeps between tasks (in this process: an unrelated local dict)."""
    return _STATE


def run_split(tasks: list, local_fn, remote_fn, workers: int) -> list:
    """Run independent ``tasks`` with ``local_fn(task)`` here and ``remote_fn(task)`` in a
    helper; returns the results in task order.

    The helper takes tasks from the front, this process from the back; before computing a
    task this process tries to cancel the helper's copy of it, so the two meet wherever the
    load puts them.  The results do not depend on where a task ran."""
    n = len(tasks)
    exs = helpers(max(0, int(workers) - 1)) if n > 1 else []
    if not exs:
        return [local_fn(t) for t in tasks]
    ex = exs[0]
    futs = []
    for t in tasks:
        f = submit(ex, remote_fn, t)
        if f is None:
            break
        futs.append(f)
    out: list = [None] * n
    done = [False] * n
    for i in range(n - 1, -1, -1):
        if i < len(futs) and not futs[i].cancel():
            break  # the helper has started (or finished) this one and so every earlier one
        out[i] = local_fn(tasks[i])
        done[i] = True
    for i in range(n):
        if done[i]:
            continue
        try:
            out[i] = result(ex, futs[i])
        except HelperLost:
            out[i] = local_fn(tasks[i])
        done[i] = True
    return out


@atexit.register
def shutdown(wait: bool = False, kill: bool = False) -> None:
    """Stop the helpers (at exit).  A multiprocessing child, which skips atexit and joins its
    own children before it exits, calls it itself with ``wait=True`` (the helper processes are
    gone on return), or ``kill=True`` when it is being terminated (a busy helper is killed
    rather than waited for)."""
    with _lock:
        exs = list(_helpers)
        _helpers.clear()
    for ex in exs:
        try:
            if kill:
                for p in list(getattr(ex, "_processes", {}).values()):  # the executor's worker
                    p.kill()
            ex.shutdown(wait=wait or kill, cancel_futures=True)
        except Exception:  # noqa: BLE001
            pass

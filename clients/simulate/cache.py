"""Disk cache of simulations (for test fixtures): same arguments + same simulator code -> same files.

The key hashes the keyword arguments and the source of every module of this
package, so editing the simulator invalidates the cache.  Entries are a native
HDF5 recording plus its truth JSON; loading gives a :class:`Simulation` whose
recording is a :class:`MemoryRecording` (``scene``/``textures`` are None).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from evlcal.service.recording import MemoryRecording

from .simulator import Simulation, simulate
from .truth import Truth

__all__ = ["cached_simulation", "entry_path", "load_simulation", "source_digest", "warm_cache"]


def source_digest() -> str:
    """Digest of the simulator's source: every module of this package but this one (the cache's
    own code does not change what is simulated)."""
    h = hashlib.sha1()
    for p in sorted(Path(__file__).parent.glob("*.py")):
        if p.name == Path(__file__).name:
            continue
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def load_simulation(path, truth_path=None) -> Simulation:
    """Read a native recording written by the simulator (and its truth) back into memory."""
    from evlcal.service.io import NativeRecording

    path = Path(path)
    truth = Truth.load(truth_path or path.with_name(path.name + ".truth.json"))
    with NativeRecording(path) as nr:
        rec = MemoryRecording(nr.events(), nr.points(), camera=nr.camera, lidar=nr.lidar,
                              scan_stamps=nr.scan_table.stamp.copy(), source=nr.source, report=nr.report)
    return Simulation(rec, truth)


def entry_path(cache_dir, **kwargs) -> Path:
    """Where ``cached_simulation(cache_dir, **kwargs)`` stores its recording (the truth JSON sits
    beside it as ``<name>.truth.json``).  The key is exact: ``static_s=1`` and ``static_s=1.0``
    are different entries."""
    key = hashlib.sha1((json.dumps(kwargs, sort_keys=True, default=str) + source_digest()).encode()).hexdigest()[:20]
    return Path(cache_dir) / f"sim-{key}.h5"


def _cached(path: Path) -> bool:
    return path.exists() and path.with_name(path.name + ".truth.json").exists()


def cached_simulation(cache_dir, **kwargs) -> Simulation:
    """``simulate(**kwargs)``, or its stored result from ``cache_dir`` when present."""
    from evlcal.service.io import write_native

    cache_dir = Path(cache_dir)
    path = entry_path(cache_dir, **kwargs)
    truth_path = path.with_name(path.name + ".truth.json")
    if path.exists() and truth_path.exists():
        try:
            return load_simulation(path, truth_path)
        except Exception:  # a half-written entry: simulate again
            pass
    sim = simulate(**kwargs)
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.h5")
    write_native(tmp, sim.recording)
    sim.truth.save(truth_path)
    tmp.replace(path)
    return sim


def _simulate_into(cache_dir: str, kwargs: dict) -> str:
    """Child-process body of :func:`warm_cache`: simulate and store, return nothing big."""
    cached_simulation(cache_dir, **kwargs)
    return str(entry_path(cache_dir, **kwargs))


def warm_cache(cache_dir, runs: list[dict], workers: int = 2) -> list[Path]:
    """Simulate the entries of ``runs`` (``simulate`` keyword dictionaries) that ``cache_dir`` does
    not hold yet, ``workers`` at a time in spawned processes (the simulator is single-threaded,
    so on a 2-core machine two at a time halve the wall time).  Longest recordings first.
    Returns the paths simulated.  A simulation that fails here is left to the caller's own
    :func:`cached_simulation`, which raises the error where it is used."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    todo, seen = [], set()
    for kw in runs:
        path = entry_path(cache_dir, **kw)
        if path not in seen and not _cached(path):
            seen.add(path)
            todo.append(dict(kw))
    if not todo:
        return []
    todo.sort(key=lambda kw: -(float(kw.get("static_s", 0.0)) + float(kw.get("motion_s", 0.0))))
    Path(cache_dir).mkdir(parents=True, exist_ok=True)
    if workers <= 1 or len(todo) == 1:
        return [Path(_simulate_into(str(cache_dir), kw)) for kw in todo]
    done = []
    with ProcessPoolExecutor(min(workers, len(todo)), mp_context=mp.get_context("spawn")) as ex:
        for fut in [ex.submit(_simulate_into, str(cache_dir), kw) for kw in todo]:
            try:
                done.append(Path(fut.result()))
            except Exception:  # noqa: BLE001 - the test that needs it simulates again and reports
                pass
    return done

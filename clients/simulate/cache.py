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

__all__ = ["cached_simulation", "load_simulation", "source_digest"]


def source_digest() -> str:
    h = hashlib.sha1()
    for p in sorted(Path(__file__).parent.glob("*.py")):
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


def cached_simulation(cache_dir, **kwargs) -> Simulation:
    """``simulate(**kwargs)``, or its stored result from ``cache_dir`` when present."""
    from evlcal.service.io import write_native

    cache_dir = Path(cache_dir)
    key = hashlib.sha1((json.dumps(kwargs, sort_keys=True, default=str) + source_digest()).encode()).hexdigest()[:20]
    path = cache_dir / f"sim-{key}.h5"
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

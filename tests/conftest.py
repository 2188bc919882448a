"""Shared, session-scoped simulated recordings (cheap: simulated once, cached on disk).

Fixtures (each a :class:`evlcal.clients.simulate.Simulation` with ``.recording`` and ``.truth``):

* ``sim_office`` - office scene, seed 0, 1.0 s static + 1.5 s motion, Livox Avia-like LiDAR;
* ``sim_spinning`` - office scene, seed 0, 0.5 s static + 0.5 s motion, spinning 32-beam LiDAR;
* ``sim_office_file`` - ``(path, truth_path)`` of ``sim_office`` written as native HDF5.

The disk cache lives in pytest's cache directory (``.pytest_cache/d/evlcal-sim``) and is keyed
by the arguments and the simulator's source, so a changed simulator simulates anew.  Do not
mutate the recordings: every test of the session shares them.

Pre-simulation: a test module maps each of its fixtures that loads cached simulations to them in
a module-level ``SIMULATIONS = {"fixture": [simulate kwargs, ...]}`` (the dictionaries exactly as
the fixture passes them); this file's fixtures are in ``FIXTURE_SIMULATIONS``.  After collection,
the simulations the selected tests' fixtures need and the cache lacks are simulated two at a
time (the simulator is single-threaded), not one by one as the tests reach them.  A map that
drifts from its fixture only costs time: the fixture then simulates its own.
"""

from __future__ import annotations

import tempfile

import pytest

OFFICE = dict(scene="office", seed=0, static_s=1.0, motion_s=1.5, lidar="avia")
SPINNING = dict(scene="office", seed=0, static_s=0.5, motion_s=0.5, lidar="spinning32")


FIXTURE_SIMULATIONS = {"sim_office": [OFFICE], "sim_office_file": [OFFICE], "sim_spinning": [SPINNING]}


def pytest_collection_finish(session):
    if session.config.option.collectonly or getattr(session.config, "cache", None) is None:
        return
    runs = []
    for item in session.items:
        maps = (FIXTURE_SIMULATIONS, getattr(getattr(item, "module", None), "SIMULATIONS", {}))
        for name in getattr(item, "fixturenames", ()):
            for m in maps:
                runs += m.get(name, [])
    if not runs:
        return
    from evlcal.clients.simulate.cache import entry_path, warm_cache

    cache_dir = session.config.cache.mkdir("evlcal-sim")
    missing = {entry_path(cache_dir, **kw) for kw in runs if not entry_path(cache_dir, **kw).exists()}
    if missing:
        tr = session.config.pluginmanager.get_plugin("terminalreporter")
        if tr is not None:
            n = len(missing)
            tr.write_line(f"pre-simulating {n} recording{'s' if n != 1 else ''}, two at a time (cached in {cache_dir})")
        warm_cache(cache_dir, runs, workers=2)


def _cache_dir(request):
    cache = getattr(request.config, "cache", None)
    if cache is None:  # pytest -p no:cacheprovider: simulate into a throw-away directory
        return tempfile.mkdtemp(prefix="evlcal-sim-")
    return cache.mkdir("evlcal-sim")


@pytest.fixture(scope="session")
def sim_office(request):
    from evlcal.clients.simulate.cache import cached_simulation

    return cached_simulation(_cache_dir(request), **OFFICE)


@pytest.fixture(scope="session")
def sim_spinning(request):
    from evlcal.clients.simulate.cache import cached_simulation

    return cached_simulation(_cache_dir(request), **SPINNING)


@pytest.fixture(scope="session")
def sim_office_file(sim_office, tmp_path_factory):
    from evlcal.service.io import write_native

    d = tmp_path_factory.mktemp("sim_office")
    path = d / "office.h5"
    write_native(path, sim_office.recording)
    truth_path = sim_office.truth.save(d / "office.h5.truth.json")
    return path, truth_path

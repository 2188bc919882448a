"""The zenoh node of the evlcal service: subscribers, queryables, publishers.  No maths.

Key expressions (``<ns>`` = namespace, default ``evlcal``; ``<rig>`` = rig id), see
``docs/service.md``:

==========================  ===========  ==============================================
``<ns>/<rig>/events``       subscriber   wire event packets (``docs/wire-format.md``)
``<ns>/<rig>/lidar``        subscriber   wire scan packets
``<ns>/<rig>/camera_info``  subscriber   JSON ``evlcal.camera_info/1``
``<ns>/<rig>/calibrate``    queryable    start a job; replies ``evlcal.job/1`` at once
``<ns>/<rig>/result``       queryable    ``evlcal.job_result/1`` by ``job`` id or latest
``<ns>/<rig>/status``       queryable    ``evlcal.status/1``
``<ns>/<rig>/reset``        queryable    clear the rig's buffers and counters
``<ns>/<rig>/history``      queryable    ``evlcal.history/1``: past jobs, newest first
``<ns>/<rig>/jobs/<id>``    publisher    ``evlcal.job/1`` progress and final state
``<ns>/<rig>/estimate``     publisher    ``evlcal.estimate/1`` online estimates (iSAM2)   
==========================  ===========  ==============================================

Subscriber callbacks only copy the payload into a per-rig bounded queue (bytes); when it
is full they wait a bounded time for room (so BLOCK publishers slow down instead of losing
data), then drop and count; a per-rig ingest thread decodes and buffers.
Calibrations run in worker threads; the queryable replies with the job id.
Online refinement (``online=True``): a per-rig worker thread runs
:class:`~evlcal.service.online.OnlineEstimator` on buffer snapshots whenever new data was
buffered and publishes each estimate on ``<ns>/<rig>/estimate`` (paused while a calibration
job of the same rig runs: both are CPU-bound).
Every bad input becomes a per-rig counter, a line in ``status.last_errors`` and,
for queries, a ``reply_err`` carrying an ``evlcal.error/1`` document.
"""

from __future__ import annotations

import bisect
import fnmatch
import logging
import threading
import time
import uuid
from collections import deque
from pathlib import Path
from typing import Callable

import zenoh

from .buffers import BufferLimits, Rejected, RigBuffer
from .errors import CalibrationError, EvlcalError, ServiceError
from .io import wire
from .protocol import (CALIBRATE_PARAMETERS, FINISHED_STATES, HISTORY_PARAMETERS, NO_PARAMETERS,
                       RESULT_PARAMETERS, check_rig_id, dumps, error_doc, job_doc, merge_parameters,
                       params_from_dataclass, parse_camera_info, parse_query, result_doc, schema)
from .recording import Recording
from .store import Store

__all__ = ["Engine", "default_engine", "ServiceNode", "rig_key_exprs", "run_service", "OPS", "STREAMS"]

log = logging.getLogger("evlcal.service.node")

Engine = Callable[[Recording, dict, Callable[[float, str], None]], dict]
STREAMS = ("events", "lidar", "camera_info")
OPS = ("calibrate", "result", "status", "reset", "history")
_MAX_ERRORS = 20
_PROGRESS_PERIOD_S = 0.1
_MAX_CAMERA_INFO = 1024 ** 2  # bytes of a camera_info document


def default_engine(recording: Recording, params: dict, progress: Callable[[float, str], None]) -> dict:
    """``evlcal.service.calibrator.service_engine`` when it exists, else a :class:`CalibrationError`."""
    try:
        from .calibrator import service_engine  # the estimation issue's engine
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.endswith("calibrator"):
            raise CalibrationError("calibration engine not built yet") from None
        raise
    except ImportError as exc:  # module there but no service_engine()
        raise CalibrationError(f"calibration engine not usable: {exc}") from None
    return service_engine(recording, params, progress)


def rig_key_exprs(rigs: str) -> list[str]:
    """``--rigs`` pattern (comma-separated globs over rig ids, ``*`` = any) -> zenoh key chunks."""
    out = []
    for pat in (p.strip() for p in str(rigs).split(",")):
        if not pat:
            continue
        if pat != "*" and not all(c.isalnum() or c in "_.-*" for c in pat):
            raise ServiceError(f"--rigs pattern {pat!r} may hold only A-Z a-z 0-9 _ . - and * (any characters)")
        if "**" in pat:
            raise ServiceError(f"--rigs pattern {pat!r}: use a single * (rig ids are one key chunk)")
        out.append("*" if pat == "*" else pat.replace("*", "$*"))
    if not out:
        raise ServiceError(f"--rigs pattern {rigs!r} names no rig")
    return out


class _Arrivals:
    """When data reached the service: per stream, the latest data time (ns) of each accepted
    packet (a running maximum) with the wall time its subscriber callback received it.
    :meth:`received_at` answers "when did both streams first reach data time t?" - the
    receipt of a window's last needed packet, the start of the online latency."""

    _KEEP = 200_000  # packets per stream (1 ms event packets: 200 s)

    def __init__(self):
        self._lock = threading.Lock()
        self.clear()

    def clear(self) -> None:
        with self._lock:
            self._t = {"events": [], "lidar": []}
            self._wall = {"events": [], "lidar": []}

    def record(self, stream: str, t_ns: int, wall: float | None) -> None:
        if wall is None:
            return
        with self._lock:
            ts, ws = self._t[stream], self._wall[stream]
            ts.append(max(int(t_ns), ts[-1]) if ts else int(t_ns))
            ws.append(float(wall))
            if len(ts) > 2 * self._KEEP:
                del ts[:self._KEEP], ws[:self._KEEP]

    def received_at(self, t_ns: int) -> float | None:
        """Wall time (s) of the packet after which both streams had reached ``t_ns``; None
        when a stream has not reached it (or its packets are no longer remembered)."""
        out = None
        with self._lock:
            for stream in ("events", "lidar"):
                ts = self._t[stream]
                i = bisect.bisect_left(ts, int(t_ns))
                if i >= len(ts):
                    return None
                out = max(out or 0.0, self._wall[stream][i])
        return out


class _Rig:
    """State of one rig: buffer, counters, ingest queue and thread."""

    def __init__(self, name: str, limits: BufferLimits, queue_bytes: int):
        self.name = name
        self.buffer = RigBuffer(name, limits)
        self.queue_bytes = queue_bytes
        self.cond = threading.Condition()
        self.queue: deque = deque()
        self.queued = 0
        self.busy = False
        self.lock = threading.Lock()
        self.reset_counters()
        self.thread: threading.Thread | None = None
        # online refinement: the ingest thread sets `fresh`, the rig's online thread consumes it
        self.fresh = threading.Event()
        self.online_reset = False
        self.online = None  # OnlineEstimator, created by the online thread
        self.online_thread: threading.Thread | None = None
        self.online_busy = False
        self.estimates = 0
        self.arrivals = _Arrivals()
        self.latencies: deque = deque(maxlen=1000)  # service latency (s) of the last estimates

    def reset_counters(self) -> None:
        self.received = {"event_packets": 0, "scan_packets": 0, "camera_info": 0, "bytes": 0}
        self.rejected: dict[str, int] = {}
        self.last_errors: deque = deque(maxlen=_MAX_ERRORS)
        self.last_packet: float | None = None

    def reject(self, reason: str, message: str) -> None:
        with self.lock:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1
            self.last_errors.append({"time": time.time(), "reason": reason, "message": message})
        log.info("rig %s: rejected (%s): %s", self.name, reason, message)


class ServiceNode:
    """The service on an open zenoh ``session``.  ``start()`` declares everything, ``close()``
    undeclares it (the caller closes the session).  Usable as a context manager.

    ``rigs``: comma-separated globs of the rig ids served.  ``store``: a :class:`Store` or a
    path to its SQLite file.  ``engine``: see :data:`Engine`.  ``queue_bytes``: per-rig ingest
    queue bound; when it is full a subscriber callback waits up to ``queue_wait_s`` for room
    (back-pressure on BLOCK publishers) before dropping the packet as ``queue_overflow``.
    ``max_payload``: largest accepted packet payload (bytes).  ``job_process``: run each
    calibration job in a child process (:mod:`.job_process`; the engine must be picklable)
    instead of a thread, so it shares no GIL with ingest.  ``online``: run the online
    estimator per rig and publish ``evlcal.estimate/1``; ``online_params``: its
    :class:`~evlcal.service.online.OnlineParams` fields (e.g. ``init``, a 4x4 start).
    """

    def __init__(self, session: zenoh.Session, *, namespace: str = "evlcal", rigs: str = "*",
                 store: Store | str | Path = ":memory:", engine: Engine | None = None,
                 limits: BufferLimits | None = None, queue_bytes: int = 512 * 1024 ** 2,
                 max_payload: int = 64 * 1024 ** 2, job_workers: int = 1, max_rigs: int = 64,
                 queue_wait_s: float = 2.0, online: bool = True, online_params: dict | None = None,
                 job_process: bool = False):
        ns = str(namespace).strip("/")
        if not ns or any(c in ns for c in "*$?#"):
            raise ServiceError(f"namespace {namespace!r} must be a plain key expression without wildcards")
        self.session = session
        self.namespace = ns
        self.rig_patterns = [p.strip() for p in str(rigs).split(",") if p.strip()]
        self._rig_exprs = rig_key_exprs(rigs)
        self.store = store if isinstance(store, Store) else Store(store)
        self._own_store = not isinstance(store, Store)
        self.engine = engine or default_engine
        self.limits = limits or BufferLimits()
        self.queue_bytes = int(queue_bytes)
        self.queue_wait_s = float(queue_wait_s)
        self.max_payload = int(max_payload)
        self.max_rigs = int(max_rigs)
        self.instance = uuid.uuid4().hex[:12]
        self.started = time.time()
        self._rigs: dict[str, _Rig] = {}
        self._rigs_lock = threading.Lock()
        self._decls: list = []
        self._jobs: deque = deque()
        self._jobs_cond = threading.Condition()
        self._running_jobs: dict[str, str] = {}  # job id -> rig
        self._stop = threading.Event()
        self._closed = False
        self._job_threads = [threading.Thread(target=self._job_loop, name=f"evlcal-job-{i}", daemon=True)
                             for i in range(max(1, int(job_workers)))]
        self.unknown_rig_packets = 0
        self.job_process = bool(job_process)
        self.online = bool(online)
        self.online_params = dict(online_params or {})
        if self.online:
            from .online import OnlineParams

            try:
                OnlineParams(**self.online_params)
            except TypeError as exc:
                raise ServiceError(f"online_params {sorted(self.online_params)}: {exc}") from None

    # ---- lifecycle ---------------------------------------------------------------------------
    def start(self) -> "ServiceNode":
        for t in self._job_threads:
            t.start()
        try:
            for expr in self._rig_exprs:
                for stream in STREAMS:
                    key = f"{self.namespace}/{expr}/{stream}"
                    self._decls.append(self.session.declare_subscriber(key, self._make_sub_cb(stream)))
                for op in OPS:
                    key = f"{self.namespace}/{expr}/{op}"
                    self._decls.append(self.session.declare_queryable(key, self._make_query_cb(op)))
        except Exception:
            self.close()
            raise
        log.info("serving %s/{%s} (instance %s)", self.namespace, ",".join(self.rig_patterns), self.instance)
        return self

    def close(self) -> None:
        """Undeclare subscribers and queryables, stop threads, mark running jobs failed (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for rig in list(self._rigs.values()):  # wake callbacks waiting for queue room first
            with rig.cond:
                rig.cond.notify_all()
        with self._jobs_cond:
            self._jobs_cond.notify_all()
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:  # already gone with the session
                pass
        self._decls.clear()
        for rig in list(self._rigs.values()):
            rig.fresh.set()  # wake the online thread
            if rig.thread is not None:
                rig.thread.join(timeout=2.0)
            if rig.online_thread is not None:
                rig.online_thread.join(timeout=5.0)
        for t in self._job_threads:
            if t.is_alive():
                t.join(timeout=0.5)
        for job_id in list(self._running_jobs):
            self.store.update(job_id, state="failed", finished=time.time(),
                              error="the service stopped before this job finished")
        while self._jobs:
            job_id, _ = self._jobs.popleft()
            self.store.update(job_id, state="failed", finished=time.time(),
                              error="the service stopped before this job started")
        if self._own_store:
            self.store.close()

    def __enter__(self) -> "ServiceNode":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- keys and rigs -----------------------------------------------------------------------
    def key(self, rig: str, what: str) -> str:
        return f"{self.namespace}/{rig}/{what}"

    def _rig_of(self, key_expr) -> str:
        rest = str(key_expr)[len(self.namespace) + 1:]
        return rest.split("/", 1)[0]

    def _serves(self, rig: str) -> bool:
        return any(fnmatch.fnmatchcase(rig, p) for p in self.rig_patterns)

    def rig(self, name: str, create: bool = True) -> _Rig | None:
        """State of rig ``name`` (created on first use)."""
        with self._rigs_lock:
            r = self._rigs.get(name)
            if r is None and create:
                check_rig_id(name)
                if not self._serves(name):
                    raise ServiceError(f"rig {name!r} is not served by this instance (--rigs {','.join(self.rig_patterns)})")
                if len(self._rigs) >= self.max_rigs:
                    raise ServiceError(f"rig {name!r}: this service already serves {self.max_rigs} rigs (the limit)")
                r = _Rig(name, self.limits, self.queue_bytes)
                r.thread = threading.Thread(target=self._ingest_loop, args=(r,), name=f"evlcal-ingest-{name}",
                                            daemon=True)
                self._rigs[name] = r
                r.thread.start()
                if self.online:
                    r.online_thread = threading.Thread(target=self._online_loop, args=(r,),
                                                       name=f"evlcal-online-{name}", daemon=True)
                    r.online_thread.start()
            return r

    def rig_ids(self) -> list[str]:
        with self._rigs_lock:
            return sorted(self._rigs)

    # ---- ingest ------------------------------------------------------------------------------
    def _make_sub_cb(self, stream: str):
        def cb(sample: zenoh.Sample) -> None:
            try:
                self._on_sample(stream, sample)
            except Exception as exc:  # never let anything escape into zenoh's thread
                log.exception("subscriber %s: %s", stream, exc)
        return cb

    def _on_sample(self, stream: str, sample: zenoh.Sample) -> None:
        if self._stop.is_set():
            return
        try:
            rig = self.rig(self._rig_of(sample.key_expr))
        except ServiceError as exc:
            self.unknown_rig_packets += 1
            log.info("%s", exc)
            return
        size = len(sample.payload)
        rig.last_packet = time.time()
        limit = _MAX_CAMERA_INFO if stream == "camera_info" else self.max_payload + wire.HEADER_SIZE
        if size > limit:
            rig.reject("oversized", f"{stream} packet of {size} bytes exceeds the limit of {limit} bytes")
            return
        data = sample.payload.to_bytes()
        overflow = False
        with rig.cond:
            # a full queue holds the sender back (zenoh's receive path waits, BLOCK publishers wait
            # with it) for at most queue_wait_s, then the packet is dropped and counted
            deadline = time.monotonic() + self.queue_wait_s
            while rig.queued + size > rig.queue_bytes:
                left = deadline - time.monotonic()
                if size > rig.queue_bytes or left <= 0 or self._stop.is_set():
                    overflow = True
                    break
                rig.cond.wait(left)
            if not overflow:
                rig.queue.append((stream, data, time.time()))
                rig.queued += size
                rig.cond.notify_all()
        if overflow:
            rig.reject("queue_overflow", f"{stream} packet of {size} bytes dropped: ingest queue full "
                                         f"({rig.queued} of {rig.queue_bytes} bytes)")

    def _ingest_loop(self, rig: _Rig) -> None:
        while True:
            with rig.cond:
                while not rig.queue and not self._stop.is_set():
                    rig.cond.wait(0.5)
                if self._stop.is_set():
                    return
                stream, data, t_recv = rig.queue.popleft()
                rig.queued -= len(data)
                rig.busy = True
                rig.cond.notify_all()  # room for a waiting subscriber callback
            try:
                self._ingest(rig, stream, data, t_recv)
            except EvlcalError as exc:
                rig.reject(getattr(exc, "reason", type(exc).__name__), str(exc))
            except Exception as exc:  # a bug, not bad input: keep serving
                log.exception("rig %s: ingest failed", rig.name)
                rig.reject("internal", f"{type(exc).__name__}: {exc}")
            finally:
                rig.busy = False
                rig.fresh.set()

    def _ingest(self, rig: _Rig, stream: str, data: bytes, t_recv: float | None = None) -> None:
        with rig.lock:
            rig.received["bytes"] += len(data)
        if stream == "camera_info":
            with rig.lock:
                rig.received["camera_info"] += 1
            try:
                camera, lidar = parse_camera_info(data)
            except ServiceError as exc:
                raise Rejected("bad_camera_info", str(exc)) from None
            rig.buffer.set_camera(camera, lidar)
            return
        counter = "event_packets" if stream == "events" else "scan_packets"
        with rig.lock:
            rig.received[counter] += 1
        cam = rig.buffer.camera
        pkt = wire.decode(data, max_payload=self.max_payload,
                          sensor=(cam.width, cam.height) if (cam is not None and stream == "events") else None)
        if stream == "events":
            if not isinstance(pkt, wire.EventPacket):
                raise Rejected("wrong_kind", f"a scan packet (kind 2) arrived on {self.key(rig.name, 'events')}")
            rig.buffer.add_events(pkt.events, pkt.header.seq)
            if len(pkt.events):
                rig.arrivals.record("events", int(pkt.events.t[-1]), t_recv)
        else:
            if not isinstance(pkt, wire.ScanPacket):
                raise Rejected("wrong_kind", f"an event packet (kind 1) arrived on {self.key(rig.name, 'lidar')}")
            rig.buffer.add_scan(pkt.points, pkt.stamp, pkt.header.seq)
            if len(pkt.points):
                rig.arrivals.record("lidar", int(pkt.points.t.max()), t_recv)

    def wait_idle(self, rig: str, timeout: float = 10.0) -> bool:
        """Block until the rig's ingest queue is empty and nothing is being ingested (what zenoh
        still carries is not seen here; compare ``status`` counts for that)."""
        r = self.rig(rig)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with r.cond:
                if not r.queue and r.queued == 0 and not r.busy:
                    return True
            time.sleep(0.005)
        return False

    # ---- queries -----------------------------------------------------------------------------
    def _make_query_cb(self, op: str):
        handler = getattr(self, f"_q_{op}")

        def cb(query: zenoh.Query) -> None:
            rig_name = None
            try:
                rig_name = self._rig_of(query.key_expr)
                rig = self.rig(rig_name)
                payload = query.payload.to_bytes() if query.payload is not None else None
                doc = handler(rig, payload, str(query.parameters))
                query.reply(query.key_expr, dumps(doc))
            except EvlcalError as exc:
                if rig_name is not None and rig_name in self._rigs:
                    self._rigs[rig_name].reject(f"bad_query_{op}", str(exc))
                self._reply_err(query, error_doc(exc, rig=rig_name))
            except Exception as exc:
                log.exception("query %s failed", op)
                self._reply_err(query, error_doc(f"internal error: {type(exc).__name__}: {exc}",
                                                 code="internal", rig=rig_name))
        return cb

    @staticmethod
    def _reply_err(query, doc: dict) -> None:
        try:
            query.reply_err(dumps(doc))
        except Exception:  # the querier is gone
            pass

    def _q_status(self, rig: _Rig, payload, params: str) -> dict:
        parse_query(payload, params, NO_PARAMETERS)
        active = self.store.active(rig.name)
        running = any(j["state"] == "running" for j in active)
        recent = rig.last_packet is not None and time.time() - rig.last_packet < 2.0
        with rig.cond:
            queued = {"bytes": rig.queued, "packets": len(rig.queue), "limit_bytes": rig.queue_bytes}
        with rig.lock:
            received, rejected = dict(rig.received), dict(rig.rejected)
            errors = list(rig.last_errors)
        latest = self.store.latest(rig.name)
        return {
            "schema": schema("status"), "rig": rig.name,
            "stage": "calibrating" if running else ("receiving" if recent or queued["packets"] else "idle"),
            "service": {"instance": self.instance, "namespace": self.namespace, "rigs": self.rig_patterns,
                        "started": self.started},
            "buffer": rig.buffer.summary(), "received": received, "rejected": rejected,
            "queue": queued, "last_errors": errors, "online": self._online_status(rig),
            "jobs": {"active": [job_doc(j) for j in active], "latest": latest["job_id"] if latest else None},
        }

    def _q_reset(self, rig: _Rig, payload, params: str) -> dict:
        parse_query(payload, params, NO_PARAMETERS)
        with rig.cond:
            rig.queue.clear()
            rig.queued = 0
        before = rig.buffer.summary()
        rig.buffer.clear()
        rig.arrivals.clear()
        rig.latencies.clear()
        rig.online_reset = True  # the online thread starts a new estimator
        rig.fresh.set()
        with rig.lock:
            rig.reset_counters()
        return {"schema": schema("reset"), "rig": rig.name,
                "cleared": {"events": before["events"]["count"], "scans": before["scans"]["count"]}}

    def _q_history(self, rig: _Rig, payload, params: str) -> dict:
        p = parse_query(payload, params, HISTORY_PARAMETERS)
        return {"schema": schema("history"), "rig": rig.name,
                "jobs": [result_doc(j) for j in self.store.history(rig.name, p["limit"])]}

    def _q_result(self, rig: _Rig, payload, params: str) -> dict:
        p = parse_query(payload, params, RESULT_PARAMETERS)
        if p["job"]:
            job = self.store.get(p["job"])
            if job is None or job["rig"] != rig.name:
                raise ServiceError(f"rig {rig.name!r} has no job {p['job']!r}")
        else:
            job = self.store.latest(rig.name)
            if job is None:
                raise ServiceError(f"rig {rig.name!r} has no finished job yet")
        return result_doc(job)

    def calibrate_parameters(self) -> dict:
        """The calibrate parameters: the common :data:`CALIBRATE_PARAMETERS` plus the engine's own
        ``PARAMETERS`` (an attribute of the engine callable, or of ``evlcal.service.calibrator``
        for the default engine, else that module's ``CalibrateParams`` fields)."""
        extra = getattr(self.engine, "PARAMETERS", None)
        if extra is None and self.engine is default_engine:
            try:
                from . import calibrator
            except ImportError:
                calibrator = None
            extra = getattr(calibrator, "PARAMETERS", None)
            if extra is None and hasattr(calibrator, "CalibrateParams"):
                extra = params_from_dataclass(calibrator.CalibrateParams)
        return merge_parameters(CALIBRATE_PARAMETERS, extra)

    def _q_calibrate(self, rig: _Rig, payload, params: str) -> dict:
        p = parse_query(payload, params, self.calibrate_parameters())
        p = {k: v for k, v in p.items() if v is not None}  # the engine applies its own defaults
        for j in self.store.active(rig.name):
            raise ServiceError(f"rig {rig.name!r} already has job {j['job_id']!r} {j['state']}; "
                               f"wait for it (query {self.key(rig.name, 'result')}?job={j['job_id']})")
        job_id = time.strftime("%Y%m%dT%H%M%S", time.gmtime()) + "-" + uuid.uuid4().hex[:8]
        job = self.store.create(job_id, rig.name, p)
        with self._jobs_cond:
            self._jobs.append((job_id, rig.name))
            self._jobs_cond.notify()
        return job_doc(job)

    # ---- jobs --------------------------------------------------------------------------------
    def _publish_job(self, job_id: str) -> None:
        job = self.store.get(job_id)
        try:
            self.session.put(self.key(job["rig"], f"jobs/{job_id}"), dumps(job_doc(job)),
                             congestion_control=zenoh.CongestionControl.BLOCK)
        except Exception as exc:  # session closing
            log.info("job %s: progress not published (%s)", job_id, exc)

    def _job_loop(self) -> None:
        while not self._stop.is_set():
            with self._jobs_cond:
                while not self._jobs and not self._stop.is_set():
                    self._jobs_cond.wait(0.5)
                if self._stop.is_set():
                    return
                job_id, rig_name = self._jobs.popleft()
                self._running_jobs[job_id] = rig_name
            try:
                self._run_job(job_id, rig_name)
            except Exception:  # the store closed under a job that outlived close()
                if not self._stop.is_set():
                    log.exception("job %s: bookkeeping failed", job_id)
            finally:
                self._running_jobs.pop(job_id, None)

    def _run_job(self, job_id: str, rig_name: str) -> None:
        rig = self.rig(rig_name)
        job = self.store.get(job_id)
        self.store.update(job_id, state="running", started=time.time(), message="started")
        log.info("rig %s: job %s started (%s)", rig_name, job_id, job["params"])
        self._publish_job(job_id)
        last = [0.0]

        def progress(fraction: float, message: str = "") -> None:
            if self._stop.is_set():
                return
            now = time.monotonic()
            f = min(max(float(fraction), 0.0), 1.0) if fraction == fraction else 0.0
            if now - last[0] < _PROGRESS_PERIOD_S and f < 1.0:
                return
            last[0] = now
            self.store.update(job_id, progress=f, message=str(message)[:500])
            self._publish_job(job_id)

        try:
            recording = rig.buffer.snapshot()
            if self.job_process:  # no GIL shared with ingest (docs/service.md, bench_ingest --busy)
                from .job_process import run_in_child

                result = run_in_child(self.engine, recording, dict(job["params"]), progress, self._stop)
            else:
                result = self.engine(recording, dict(job["params"]), progress)
            if self._stop.is_set():
                return  # close() has already recorded this job as failed
            if not isinstance(result, dict) and callable(getattr(result, "to_dict", None)):
                result = result.to_dict()  # e.g. the engine's CalibrationResult
            if not isinstance(result, dict):
                raise CalibrationError(f"the engine returned {type(result).__name__}, not a result document")
            dumps(result)  # must be JSON (no NaN)
            self.store.update(job_id, state="done", progress=1.0, finished=time.time(), message="done",
                              result=result)
        except EvlcalError as exc:
            self.store.update(job_id, state="failed", finished=time.time(), error=str(exc), message="failed")
        except (TypeError, ValueError) as exc:
            self.store.update(job_id, state="failed", finished=time.time(), message="failed",
                              error=f"result not storable: {exc}")
        except Exception as exc:
            if self._stop.is_set():
                return
            log.exception("job %s: engine error", job_id)
            self.store.update(job_id, state="failed", finished=time.time(), message="failed",
                              error=f"internal error: {type(exc).__name__}: {exc}")
        end = self.store.get(job_id)
        log.info("rig %s: job %s %s%s", rig_name, job_id, end["state"], f": {end['error']}" if end["error"] else "")
        self._publish_job(job_id)

    # ---- online estimates --------------------------------------------------------------------
    _ONLINE_IDLE_S = 0.02  # at most this often a snapshot is taken while data keeps arriving

    def _online_loop(self, rig: _Rig) -> None:
        """Per-rig worker: on fresh data, step the online estimator on a snapshot, publish.

        Each document's ``latency_s`` becomes the service latency: wall time from the receipt
        (subscriber callback) of the window's last needed packet - the one after which both
        streams had reached the document's ``t_ns`` - to its publication; ``received_unix_s``
        is that receipt time."""
        from .online import OnlineEstimator, preload

        try:
            preload()  # ~1 s of imports, before the first window rather than in it
        except Exception as exc:  # an optional backend missing: the estimator says so later
            log.info("rig %s: online preload: %s", rig.name, exc)
        while not self._stop.is_set():
            if not rig.fresh.wait(0.5):
                if rig.online is not None and not rig.online_reset:
                    self._publish_online(rig, rig.online.flush())  # the data stopped: a held estimate
                continue
            if self._stop.is_set():
                return
            if rig.name in self._running_jobs.values():  # a batch calibration of this rig has the CPU
                self._stop.wait(0.2)
                continue
            rig.fresh.clear()
            if rig.online_reset or rig.online is None:
                rig.online_reset = False
                rig.online = OnlineEstimator(dict(self.online_params))
            est = rig.online
            rig.online_busy = True
            try:
                docs = est.step(rig.buffer.snapshot())
            except EvlcalError as exc:
                est.error = str(exc)
                log.info("rig %s: online estimator: %s", rig.name, exc)
                docs = []
            except Exception as exc:  # a bug: log it, keep serving (a fresh estimator next time)
                log.exception("rig %s: online estimator failed", rig.name)
                est.error = f"internal: {type(exc).__name__}: {exc}"
                rig.online_reset = True
                docs = []
            self._publish_online(rig, docs)
            rig.online_busy = False
            self._stop.wait(self._ONLINE_IDLE_S)

    def _publish_online(self, rig: _Rig, docs: list) -> None:
        """Publish the online estimator's documents, ``latency_s`` set to the service latency."""
        for doc in docs:
            if self._stop.is_set() or rig.online_reset:
                break
            doc["rig"] = rig.name
            received = rig.arrivals.received_at(int(doc["t_ns"]))
            now = time.time()
            doc["received_unix_s"] = received
            if received is not None:
                doc["latency_s"] = max(0.0, now - received)
            doc["published_unix_s"] = now
            try:
                self.publish_estimate(rig.name, doc)
                rig.estimates += 1
                rig.latencies.append(doc["latency_s"])
            except Exception as exc:  # session closing
                log.info("rig %s: estimate not published (%s)", rig.name, exc)

    def _online_status(self, rig: _Rig) -> dict | None:
        est = rig.online
        if not self.online:
            return None
        if est is None:
            return {"stage": "waiting_data", "windows_integrated": 0, "windows_skipped": 0,
                    "published": rig.estimates, "busy": rig.online_busy or rig.fresh.is_set(), "error": "",
                    "latency_s": None}
        lat = sorted(rig.latencies)
        return {"stage": est.stage, "windows_integrated": est.integrated, "windows_skipped": est.skipped,
                "published": rig.estimates, "busy": rig.online_busy or rig.fresh.is_set() or est.holding,
                "error": est.error[:500],
                "latency_s": ({"last": rig.latencies[-1], "median": lat[len(lat) // 2],
                               "max": lat[-1], "n": len(lat)} if lat else None)}

    def publish_estimate(self, rig: str, doc: dict) -> None:
        """Publish an ``evlcal.estimate/1`` document on ``<ns>/<rig>/estimate`` (for the online engine)."""
        if doc.get("schema") != schema("estimate"):
            raise ServiceError(f"estimate document field 'schema' = {doc.get('schema')!r}, "
                               f"expected {schema('estimate')!r}")
        self.session.put(self.key(rig, "estimate"), dumps(doc))

    def job_finished(self, job_id: str) -> bool:
        job = self.store.get(job_id)
        return job is not None and job["state"] in FINISHED_STATES


def run_service(config: zenoh.Config, stop: threading.Event, *, ready: Callable[[ServiceNode], None] | None = None,
                **node_kwargs) -> None:
    """Open a session with ``config``, serve until ``stop`` is set, close everything in ``finally``."""
    session = zenoh.open(config)
    try:
        node = ServiceNode(session, **node_kwargs)
        try:
            node.start()
            if ready is not None:
                ready(node)
            while not stop.wait(0.2):
                pass
        finally:
            node.close()
    finally:
        session.close()

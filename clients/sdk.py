"""Client SDK of the evlcal service: ``Rig(session, rig_id)``.

Streams data in the wire format (``docs/wire-format.md``) with zenoh's BLOCK
congestion control (a slow service slows the sender instead of losing data)
and wraps the queryables of ``docs/service.md``.  ``calibrate(**params)``
hides the job protocol behind one blocking call with a progress bar (tqdm,
stderr).  The caller owns the session (open it with
:mod:`evlcal.clients.zenoh_config`, close it in ``finally``).
"""

from __future__ import annotations

import queue
import sys
import time
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np
import zenoh

from evlcal.service.camera import CameraModel
from evlcal.service.errors import CalibrationError, ServiceError
from evlcal.service.io import wire
from evlcal.service.protocol import (FINISHED_STATES, camera_info_doc, check_rig_id, check_schema, dumps,
                                     loads)
from evlcal.service.recording import EventArray, LidarInfo, LidarPoints

__all__ = ["Rig", "Result", "Watch", "DEFAULT_PACKET_EVENTS"]

DEFAULT_PACKET_EVENTS = 1 << 19  # events per packet (6.8 MB with uint32 time offsets)


@dataclass
class Result:
    """A finished job: ``state`` ``done`` or ``failed``; ``result`` is the engine's document."""

    job_id: str
    rig: str
    state: str
    result: dict | None
    error: str | None = None
    envelope: dict = field(default_factory=dict, repr=False)

    @property
    def ok(self) -> bool:
        return self.state == "done"

    @property
    def T_lidar_camera(self) -> np.ndarray | None:
        """4x4 ``T_lidar_camera`` when the result document has one."""
        if self.result and "T_lidar_camera" in self.result:
            return np.asarray(self.result["T_lidar_camera"], float).reshape(4, 4)
        return None

    @classmethod
    def from_envelope(cls, doc: dict) -> "Result":
        check_schema(doc, "job_result")
        return cls(doc["job_id"], doc["rig"], doc["state"], doc.get("result"), doc.get("error"), doc)


class Rig:
    """One rig on the service.  ``namespace`` must match the service's; ``timeout`` bounds every
    query (seconds); ``packet_events`` caps events per packet."""

    def __init__(self, session: zenoh.Session, rig_id: str, *, namespace: str = "evlcal",
                 timeout: float = 10.0, packet_events: int = DEFAULT_PACKET_EVENTS):
        self.session = session
        self.rig_id = check_rig_id(rig_id)
        self.namespace = namespace.strip("/")
        self.timeout = float(timeout)
        self.packet_events = int(packet_events)
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._seq = {"events": 0, "lidar": 0}
        self._sensor: tuple[int, int] | None = None
        self._scan_id = 0

    def key(self, what: str) -> str:
        return f"{self.namespace}/{self.rig_id}/{what}"

    def _pub(self, stream: str) -> zenoh.Publisher:
        p = self._pubs.get(stream)
        if p is None:
            p = self.session.declare_publisher(self.key(stream), congestion_control=zenoh.CongestionControl.BLOCK)
            self._pubs[stream] = p
        return p

    def close(self) -> None:
        """Undeclare the publishers (the session stays open)."""
        for p in self._pubs.values():
            try:
                p.undeclare()
            except Exception:
                pass
        self._pubs.clear()

    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- streaming ---------------------------------------------------------------------------
    def send_camera_info(self, camera: CameraModel, lidar: LidarInfo | None = None) -> None:
        """Publish the camera model (and LiDAR description); later event packets use its size."""
        self._sensor = (camera.width, camera.height)
        self._pub("camera_info").put(dumps(camera_info_doc(camera, lidar)))

    def send_events(self, events: EventArray, width: int | None = None, height: int | None = None) -> int:
        """Publish time-sorted events in packets of at most ``packet_events``; returns packets sent.
        ``width``/``height`` default to the camera sent with :meth:`send_camera_info`."""
        if width is None or height is None:
            if self._sensor is None:
                raise ServiceError("send_events needs the sensor size: pass width/height or call "
                                   "send_camera_info first")
            width, height = self._sensor
        pub = self._pub("events")
        n = len(events)
        sent = 0
        for i in range(0, n, self.packet_events):  # loop over packets, not events
            chunk = events[i:i + self.packet_events]
            self._seq["events"] += 1
            pub.put(wire.encode_events(chunk, width, height, seq=self._seq["events"]))
            sent += 1
        return sent

    def send_scan(self, points: LidarPoints, *, stamp: int | None = None, scan_id: int | None = None) -> None:
        """Publish one LiDAR scan (message).  ``scan_id`` defaults to a running count."""
        if scan_id is None:
            scan_id = self._scan_id
        self._scan_id = int(scan_id) + 1
        self._seq["lidar"] += 1
        self._pub("lidar").put(wire.encode_scan(points, scan_id=int(scan_id), stamp=stamp,
                                                seq=self._seq["lidar"]))

    def send_raw(self, stream: str, payload: bytes) -> None:
        """Publish bytes as they are on ``events``, ``lidar`` or ``camera_info`` (drivers, tests)."""
        if stream not in ("events", "lidar", "camera_info"):
            raise ServiceError(f"stream {stream!r} is not events, lidar or camera_info")
        self._pub(stream).put(payload)

    # ---- queries -----------------------------------------------------------------------------
    def query(self, op: str, params: dict | None = None, timeout: float | None = None) -> dict:
        """Ask ``<ns>/<rig>/<op>`` with a JSON parameter object; the reply document, or
        :class:`ServiceError` with the service's message."""
        t = self.timeout if timeout is None else timeout
        payload = dumps(params) if params else None
        t_start = time.monotonic()
        replies = self.session.get(self.key(op), payload=payload, timeout=t)
        for reply in replies:
            if reply.ok is not None:
                return loads(reply.ok.payload.to_bytes(), f"reply of {self.key(op)}")
            doc = loads(reply.err.payload.to_bytes(), f"error reply of {self.key(op)}")
            msg = doc.get("message", doc) if isinstance(doc, dict) else doc
            err = ServiceError(f"{self.key(op)}: {msg}")
            err.code = doc.get("code") if isinstance(doc, dict) else None
            raise err
        raise ServiceError(f"no evlcal service answered {self.key(op)} (waited {time.monotonic() - t_start:.1f} s "
                           f"of {t:g} s; is `evlcal serve` running and reachable, with this rig in its --rigs?)")

    def wait_for_service(self, timeout: float = 10.0) -> dict:
        """Wait until a service answers ``status`` and subscribes to this rig's streams (data sent
        before zenoh has routed the subscription goes nowhere); returns the status document."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                doc = self.query("status", timeout=min(1.0, max(0.1, deadline - time.monotonic())))
                if all(self._pub(s).matching_status for s in ("events", "lidar", "camera_info")):
                    return doc
                if time.monotonic() >= deadline:
                    raise ServiceError(f"a service answers {self.key('status')} but does not subscribe to "
                                       f"{self.key('events')} after {timeout:g} s")
            except ServiceError:
                if time.monotonic() >= deadline:
                    raise
            time.sleep(0.05)

    def status(self) -> dict:
        return self.query("status")

    def wait_online_idle(self, timeout: float = 80.0, quiet_s: float = 1.0) -> dict:
        """Poll ``status`` until the rig's online refinement is idle and has published nothing
        new for ``quiet_s`` seconds (or ``timeout`` s passed); returns the last ``status.online``."""
        deadline, last, since = time.monotonic() + timeout, -1, time.monotonic()
        while True:
            on = self.status()["online"]
            if on["published"] != last or on["busy"]:
                last, since = on["published"], time.monotonic()
            if time.monotonic() - since > quiet_s or time.monotonic() > deadline:
                return on
            time.sleep(0.2)

    def reset(self) -> dict:
        return self.query("reset")

    def history(self, limit: int = 20) -> list[dict]:
        return self.query("history", {"limit": limit})["jobs"]

    def result(self, job: str | None = None) -> Result:
        return Result.from_envelope(self.query("result", {"job": job} if job else None))

    def start_calibration(self, **params) -> dict:
        """Start a job; returns its ``evlcal.job/1`` document (with ``job_id``) at once."""
        doc = self.query("calibrate", params)
        check_schema(doc, "job")
        return doc

    def calibrate(self, *, timeout: float | None = None, progress: bool = True, **params) -> Result:
        """Calibrate on what the service has received; blocks until the job ends (or ``timeout``
        seconds), with a progress bar on stderr.  Raises :class:`CalibrationError` if it failed."""
        job = self.start_calibration(**params)
        res = self.wait(job["job_id"], timeout=timeout, progress=progress)
        if not res.ok:
            raise CalibrationError(f"rig {self.rig_id!r} job {res.job_id}: {res.error}")
        return res

    def wait(self, job_id: str, *, timeout: float | None = None, progress: bool = True,
             poll_s: float = 1.0) -> Result:
        """Wait for job ``job_id`` to finish, following its progress publications."""
        from tqdm import tqdm

        q: queue.Queue = queue.Queue()
        sub = self.session.declare_subscriber(self.key(f"jobs/{job_id}"),
                                              lambda s: q.put(s.payload.to_bytes()))
        bar = tqdm(total=1000, file=sys.stderr, disable=not progress, desc=f"{self.rig_id} {job_id}",
                   bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed} {postfix}")
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            doc = self.query("result", {"job": job_id})
            while doc.get("state") not in FINISHED_STATES:
                if deadline is not None and time.monotonic() > deadline:
                    raise ServiceError(f"rig {self.rig_id!r} job {job_id} did not finish within {timeout:g} s "
                                       f"(state {doc.get('state')!r}); it goes on: query result later")
                try:
                    upd = loads(q.get(timeout=poll_s), "job progress")
                    if upd.get("progress") is not None:
                        bar.n = int(1000 * float(upd["progress"]))
                        bar.set_postfix_str(str(upd.get("message") or ""), refresh=True)
                    if upd.get("state") in FINISHED_STATES:
                        doc = self.query("result", {"job": job_id})
                except queue.Empty:
                    doc = self.query("result", {"job": job_id})
            if doc.get("state") == "done":
                bar.n = 1000
                bar.refresh()
            return Result.from_envelope(doc)
        finally:
            bar.close()
            sub.undeclare()

    def watch(self, *, timeout: float | None = None, count: int | None = None) -> "Watch":
        """Online estimates (``evlcal.estimate/1``) as they are published: an iterator that stops
        after ``count`` documents or when none arrives for ``timeout`` seconds.  The subscriber is
        declared at once (before iterating); ``close()`` it, or use it in a ``with`` block."""
        return Watch(self.session, self.key("estimate"), timeout=timeout, count=count)


class Watch:
    """Iterator over the documents published on one key (see :meth:`Rig.watch`)."""

    def __init__(self, session: zenoh.Session, key: str, *, timeout: float | None, count: int | None):
        self._q: queue.Queue = queue.Queue()
        self.timeout, self.count, self.n = timeout, count, 0
        self._sub = session.declare_subscriber(key, lambda s: self._q.put(s.payload.to_bytes()))

    def __iter__(self) -> Iterator[dict]:
        return self

    def __next__(self) -> dict:
        if self._sub is None or (self.count is not None and self.n >= self.count):
            self.close()
            raise StopIteration
        try:
            data = self._q.get(timeout=self.timeout)
        except queue.Empty:
            self.close()
            raise StopIteration from None
        self.n += 1
        return loads(data, "estimate")

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None

    def __enter__(self) -> "Watch":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

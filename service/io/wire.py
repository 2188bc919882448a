"""evlcal's binary wire format for streamed sensor data (``docs/wire-format.md``).

One packet is a fixed 64-byte little-endian header followed by column arrays.
Two kinds exist:

* **events** (kind 1): ``t`` then ``x``, ``y`` (uint16 raw, distorted sensor
  pixels) then ``p`` (int8, -1 or +1);
* **scan** (kind 2): one LiDAR message: ``t`` (per-point) then ``xyz``
  (float32, metres, LiDAR frame, row-major N x 3) then ``reflectivity`` (float32).

``t`` is either absolute ``int64`` nanoseconds (flag bit 0 clear) or ``uint32``
nanosecond offsets from the header's ``t_base`` (flag bit 0 set; spans up to
4.29 s).  Columns are ordered widest first, so every column is naturally
aligned and :func:`decode` returns numpy views into the caller's buffer
(zero-copy) except when offsets must be widened to absolute ``int64`` times.

Every malformed packet raises :class:`MalformedPacket` (a
:class:`~evlcal.service.errors.WireError`) whose ``reason`` is a short code the
service counts (``bad_magic``, ``truncated``, ...) and whose message names the
field and the offending value.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from ..errors import WireError
from ..recording import EventArray, LidarPoints

__all__ = [
    "MAGIC", "VERSION", "HEADER_SIZE", "KIND_EVENTS", "KIND_SCAN", "FLAG_TIME_OFFSETS",
    "MAX_PAYLOAD_BYTES", "MalformedPacket", "Header", "EventPacket", "ScanPacket",
    "encode_events", "encode_scan", "decode", "decode_header", "payload_size",
]

MAGIC = b"EVLW"
VERSION = 1
HEADER_SIZE = 64
KIND_EVENTS = 1
KIND_SCAN = 2
FLAG_TIME_OFFSETS = 0x01
MAX_PAYLOAD_BYTES = 256 * 1024 * 1024  # default decode limit; callers may pass a smaller one

# magic, version, kind, flags, header_size, width, height, reserved, count, payload_size,
# seq, t_base, stamp, scan_id, reserved x3
_HEADER = struct.Struct("<4sHBBHHHHIIQqqiIII")
assert _HEADER.size == HEADER_SIZE

_KNOWN_FLAGS = FLAG_TIME_OFFSETS
_U32_MAX = 0xFFFFFFFF


class MalformedPacket(WireError):
    """A packet that is not valid wire format; ``reason`` is a short counter key."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class Header:
    """The decoded 64-byte header (see ``docs/wire-format.md``)."""

    version: int
    kind: int
    flags: int
    width: int
    height: int
    count: int
    payload_size: int
    seq: int
    t_base: int
    stamp: int
    scan_id: int

    @property
    def time_offsets(self) -> bool:
        return bool(self.flags & FLAG_TIME_OFFSETS)

    def to_dict(self) -> dict:
        return {"version": self.version, "kind": {KIND_EVENTS: "events", KIND_SCAN: "scan"}.get(self.kind, self.kind),
                "flags": self.flags, "width": self.width, "height": self.height, "count": self.count,
                "payload_size": self.payload_size, "seq": self.seq, "t_base": self.t_base,
                "stamp": self.stamp, "scan_id": self.scan_id}


@dataclass(frozen=True)
class EventPacket:
    """A decoded event packet: its header and an :class:`EventArray` (views into the buffer)."""

    header: Header
    events: EventArray


@dataclass(frozen=True)
class ScanPacket:
    """A decoded LiDAR scan packet: its header and :class:`LidarPoints` whose ``scan`` column is
    the header's ``scan_id``; ``stamp`` is the message time (ns)."""

    header: Header
    points: LidarPoints

    @property
    def stamp(self) -> int:
        return self.header.stamp


def payload_size(kind: int, count: int, time_offsets: bool) -> int:
    """Bytes of payload that ``count`` elements of ``kind`` occupy."""
    tsize = 4 if time_offsets else 8
    if kind == KIND_EVENTS:
        return count * (tsize + 2 + 2 + 1)
    if kind == KIND_SCAN:
        return count * (tsize + 12 + 4)
    raise MalformedPacket("bad_kind", f"wire packet field 'kind' = {kind} is not 1 (events) or 2 (scan)")


# ---------------------------------------------------------------------------------------------
# encoding
# ---------------------------------------------------------------------------------------------
def _time_column(t: np.ndarray, time_offsets: bool | None) -> tuple[bytes | np.ndarray, int, int]:
    """Return (column, flags, t_base)."""
    if not t.size:
        return t, 0, 0
    t0, t1 = int(t.min()), int(t.max())
    if time_offsets is None:
        time_offsets = (t1 - t0) <= _U32_MAX
    if time_offsets:
        if t1 - t0 > _U32_MAX:
            raise WireError(f"time span {t1 - t0} ns exceeds uint32 offsets (max {_U32_MAX} ns); "
                            f"send absolute times or smaller packets")
        return t - t0, FLAG_TIME_OFFSETS, t0  # written as uint32 by the caller
    return t, 0, t0


def encode_events(events: EventArray, width: int, height: int, *, seq: int = 0,
                  time_offsets: bool | None = None) -> bytes:
    """One event packet.  ``width``/``height`` are the sensor size (pixels); every event must lie
    inside it and events must be sorted by time.  ``time_offsets`` None picks uint32 offsets when
    the packet spans at most 4.29 s."""
    n = len(events)
    if not (0 < int(width) <= 65535 and 0 < int(height) <= 65535):
        raise WireError(f"sensor size {width}x{height} is not valid (1..65535)")
    if n and (int(events.x.max()) >= width or int(events.y.max()) >= height):
        raise WireError(f"events outside the {width}x{height} sensor (max x {int(events.x.max())}, "
                        f"max y {int(events.y.max())})")
    if not events.is_sorted():
        raise WireError("events must be sorted by time to be sent")
    tcol, flags, t_base = _time_column(events.t, time_offsets)
    size = payload_size(KIND_EVENTS, n, bool(flags))
    buf = bytearray(HEADER_SIZE + size)  # columns are written once, straight into the packet
    _HEADER.pack_into(buf, 0, MAGIC, VERSION, KIND_EVENTS, flags, HEADER_SIZE, int(width), int(height), 0,
                      n, size, int(seq), t_base, int(events.t[0]) if n else 0, 0, 0, 0, 0)
    off = _put(buf, HEADER_SIZE, tcol, "<u4" if flags else "<i8")
    off = _put(buf, off, events.x, "<u2")
    off = _put(buf, off, events.y, "<u2")
    _put(buf, off, events.p, "i1")
    return bytes(buf)


def _put(buf: bytearray, off: int, col: np.ndarray, dtype) -> int:
    """Copy ``col`` into ``buf`` at ``off`` as ``dtype``; the offset after it."""
    view = np.frombuffer(buf, dtype, col.size, off)
    view[...] = col.reshape(-1)
    return off + view.nbytes


def encode_scan(points: LidarPoints, *, scan_id: int = 0, stamp: int | None = None, seq: int = 0,
                time_offsets: bool | None = None) -> bytes:
    """One LiDAR scan packet.  ``stamp`` (ns) defaults to the latest per-point time (when a driver
    publishes the message); coordinates must be finite."""
    n = len(points)
    if n and not np.all(np.isfinite(points.xyz)):
        raise WireError("scan holds non-finite coordinates; drop those points before sending")
    tcol, flags, t_base = _time_column(points.t, time_offsets)
    if stamp is None:
        stamp = int(points.t.max()) if n else 0
    size = payload_size(KIND_SCAN, n, bool(flags))
    buf = bytearray(HEADER_SIZE + size)
    _HEADER.pack_into(buf, 0, MAGIC, VERSION, KIND_SCAN, flags, HEADER_SIZE, 0, 0, 0, n, size, int(seq), t_base,
                      int(stamp), int(scan_id), 0, 0, 0)
    off = _put(buf, HEADER_SIZE, tcol, "<u4" if flags else "<i8")
    off = _put(buf, off, points.xyz, "<f4")
    _put(buf, off, points.reflectivity, "<f4")
    return bytes(buf)


# ---------------------------------------------------------------------------------------------
# decoding
# ---------------------------------------------------------------------------------------------
def decode_header(buf) -> Header:
    """Parse and check the header of ``buf`` (bytes, bytearray or memoryview) against its length."""
    mv = memoryview(buf)
    if mv.nbytes < HEADER_SIZE:
        raise MalformedPacket("truncated", f"wire packet of {mv.nbytes} bytes is shorter than the "
                                           f"{HEADER_SIZE}-byte header")
    (magic, version, kind, flags, hsize, width, height, _r0, count, psize, seq, t_base, stamp, scan_id,
     _r1, _r2, _r3) = _HEADER.unpack_from(mv, 0)
    if magic != MAGIC:
        raise MalformedPacket("bad_magic", f"wire packet field 'magic' = {bytes(magic)!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise MalformedPacket("bad_version", f"wire packet field 'version' = {version}, this reader "
                                             f"understands version {VERSION}")
    if hsize != HEADER_SIZE:
        raise MalformedPacket("bad_header", f"wire packet field 'header_size' = {hsize}, expected {HEADER_SIZE}")
    if kind not in (KIND_EVENTS, KIND_SCAN):
        raise MalformedPacket("bad_kind", f"wire packet field 'kind' = {kind} is not 1 (events) or 2 (scan)")
    if flags & ~_KNOWN_FLAGS:
        raise MalformedPacket("bad_flags", f"wire packet field 'flags' = {flags:#04x} sets unknown bits")
    return Header(version, kind, flags, width, height, count, psize, seq, t_base, stamp, scan_id)


def decode(buf, *, max_payload: int = MAX_PAYLOAD_BYTES, sensor: tuple[int, int] | None = None):
    """Decode one packet into an :class:`EventPacket` or :class:`ScanPacket`.

    Arrays are views into ``buf`` (keep it alive and unmodified while they are used), except
    ``t`` when the packet carries uint32 offsets.  ``max_payload`` bounds the payload size;
    ``sensor`` = ``(width, height)``, when given, must equal the packet's sensor size.
    Raises :class:`MalformedPacket` on anything invalid.
    """
    mv = memoryview(buf).cast("B") if not isinstance(buf, (bytes, bytearray)) else memoryview(buf)
    h = decode_header(mv)
    if h.payload_size > max_payload:
        raise MalformedPacket("oversized", f"wire packet field 'payload_size' = {h.payload_size} bytes exceeds "
                                           f"the limit of {max_payload} bytes")
    actual = mv.nbytes - HEADER_SIZE
    if actual < h.payload_size:
        raise MalformedPacket("truncated", f"wire packet is truncated: 'payload_size' = {h.payload_size} bytes "
                                           f"but only {actual} bytes follow the header")
    if actual > h.payload_size:
        raise MalformedPacket("count_mismatch", f"wire packet has {actual} payload bytes but field "
                                                f"'payload_size' = {h.payload_size}")
    expected = payload_size(h.kind, h.count, h.time_offsets)
    if expected != h.payload_size:
        raise MalformedPacket("count_mismatch", f"wire packet field 'count' = {h.count} needs {expected} payload "
                                                f"bytes, but 'payload_size' = {h.payload_size}")
    n = h.count
    tsize = 4 if h.time_offsets else 8
    off = HEADER_SIZE
    if h.time_offsets:
        t = np.frombuffer(mv, "<u4", n, off).astype(np.int64) + np.int64(h.t_base)
    else:
        t = np.frombuffer(mv, "<i8", n, off)
    off += tsize * n
    if h.kind == KIND_EVENTS:
        return _decode_events(mv, h, t, off, sensor)
    return _decode_scan(mv, h, t, off)


def _decode_events(mv, h: Header, t, off: int, sensor) -> EventPacket:
    n = h.count
    if h.width == 0 or h.height == 0:
        raise MalformedPacket("bad_sensor", f"event packet field 'width'x'height' = {h.width}x{h.height}: "
                                            f"the sensor size must be set")
    if sensor is not None and (h.width, h.height) != tuple(sensor):
        raise MalformedPacket("sensor_mismatch", f"event packet sensor {h.width}x{h.height} differs from the "
                                                 f"camera's {sensor[0]}x{sensor[1]}")
    x = np.frombuffer(mv, "<u2", n, off)
    y = np.frombuffer(mv, "<u2", n, off + 2 * n)
    p = np.frombuffer(mv, "i1", n, off + 4 * n)
    if n:
        xm, ym = int(x.max()), int(y.max())
        if xm >= h.width or ym >= h.height:
            bad = int(np.flatnonzero((x >= h.width) | (y >= h.height))[0])
            raise MalformedPacket("pixel_outside_sensor",
                                  f"event {bad} at pixel (x={int(x[bad])}, y={int(y[bad])}) lies outside the "
                                  f"{h.width}x{h.height} sensor")
        if n > 1 and not bool(np.all(t[1:] >= t[:-1])):
            bad = int(np.flatnonzero(t[1:] < t[:-1])[0])
            raise MalformedPacket("unsorted_time", f"event field 't' goes back in time inside the packet: "
                                                   f"event {bad + 1} t={int(t[bad + 1])} ns after t={int(t[bad])} ns")
        if not bool(np.all((p == 1) | (p == -1))):
            bad = int(np.flatnonzero((p != 1) & (p != -1))[0])
            raise MalformedPacket("bad_polarity", f"event {bad} field 'p' = {int(p[bad])}, expected -1 or +1")
    return EventPacket(h, EventArray._trusted(x, y, t, p))  # columns checked and typed above: no copy


def _decode_scan(mv, h: Header, t, off: int) -> ScanPacket:
    n = h.count
    xyz = np.frombuffer(mv, "<f4", 3 * n, off).reshape(n, 3)
    refl = np.frombuffer(mv, "<f4", n, off + 12 * n)
    if n:
        fin = np.isfinite(xyz)
        if not bool(fin.all()):
            bad = int(np.flatnonzero(~fin.all(axis=1))[0])
            raise MalformedPacket("nan_coordinates", f"scan {h.scan_id} point {bad} has non-finite field 'xyz' = "
                                                     f"{xyz[bad].tolist()}")
        if not bool(np.isfinite(refl).all()):
            bad = int(np.flatnonzero(~np.isfinite(refl))[0])
            raise MalformedPacket("nan_coordinates", f"scan {h.scan_id} point {bad} has non-finite field "
                                                     f"'reflectivity' = {float(refl[bad])}")
    pts = LidarPoints.__new__(LidarPoints)  # columns checked and typed above: no copy
    pts.xyz, pts.reflectivity, pts.t = xyz, refl, t
    pts.scan = np.full(n, h.scan_id, np.int32)
    return ScanPacket(h, pts)

"""ROS message definitions evlcal registers, and fast numpy codecs for their payloads.

Bags often do not carry the definitions of the event-camera and Livox messages
(ROS 2 sqlite3 bags before Iron carry none at all), so the ones we read are
defined here and registered into a :mod:`rosbags` typestore
(:func:`typestore`).  The writer uses the same typestore, so what we write
carries the same definitions, md5 sums (ROS 1) and type hashes (ROS 2).

Event arrays and Livox point arrays are never deserialised into Python
objects: :func:`decode_event_array`, :func:`decode_livox_custom` and
:func:`decode_event_packet` read the raw message bytes with ``np.frombuffer``
over a structured dtype.  ROS 1 serialisation is packed (a ``dvs_msgs/Event``
is 13 bytes: x u2, y u2, sec u4, nsec u4, polarity u1).  ROS 2 CDR aligns every
primitive to its own size, counted from the end of the 4-byte encapsulation
header, so the byte position of a field inside an array element depends on
where the element starts; :func:`struct_array_layout` works out the exact
element offsets (a short head, then a periodic tail) and the decoders read the
tail with one strided view per phase.  Both little- and big-endian CDR are read.

Times: ROS 1 ``time`` is (uint32 sec, uint32 nsec), ROS 2
``builtin_interfaces/Time`` is (int32 sec, uint32 nanosec); both become
``int64`` nanoseconds ``sec * 10**9 + nsec``.

Message types handled here (ROS 2 names; ROS 1 names are the same without
``/msg/``):

* ``dvs_msgs/msg/EventArray`` (rpg_dvs_ros), ``dv_ros_msgs/msg/EventArray``
  (iniVation dv-ros), ``prophesee_event_msgs/msg/EventArray``: header, height,
  width, ``Event[] events`` with ``Event = (uint16 x, uint16 y, time ts, bool polarity)``;
* ``event_camera_msgs/msg/EventPacket``: header, height, width, seq, time_base,
  encoding, is_bigendian, ``uint8[] events`` in the ``mono`` or ``evt3`` encoding;
* ``livox_ros_driver/msg/CustomMsg`` and ``livox_ros_driver2/msg/CustomMsg``:
  header, ``uint64 timebase`` (ns), point_num, lidar_id, rsvd[3],
  ``CustomPoint[] points`` with ``CustomPoint = (uint32 offset_time ns,
  float32 x, y, z, uint8 reflectivity, tag, line)``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..errors import ReaderError

__all__ = [
    "EVENT_ARRAY_TYPES",
    "EVENT_PACKET_TYPES",
    "EVENT_TYPES",
    "LIVOX_CUSTOM_TYPES",
    "POINTCLOUD2_TYPE",
    "CAMERA_INFO_TYPE",
    "typestore",
    "normalize_type",
    "struct_array_layout",
    "MessageHead",
    "decode_event_array",
    "decode_event_array_times",
    "decode_event_array_into",
    "encode_event_array",
    "decode_event_packet",
    "decode_mono",
    "encode_mono",
    "Evt3State",
    "decode_evt3",
    "encode_evt3",
    "encode_event_packet",
    "decode_livox_custom",
    "encode_livox_custom",
]

EVENT_ARRAY_TYPES = ("dvs_msgs/msg/EventArray", "dv_ros_msgs/msg/EventArray", "prophesee_event_msgs/msg/EventArray")
EVENT_PACKET_TYPES = ("event_camera_msgs/msg/EventPacket",)
EVENT_TYPES = EVENT_ARRAY_TYPES + EVENT_PACKET_TYPES
LIVOX_CUSTOM_TYPES = ("livox_ros_driver/msg/CustomMsg", "livox_ros_driver2/msg/CustomMsg")
POINTCLOUD2_TYPE = "sensor_msgs/msg/PointCloud2"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"

# ---- message definitions (.msg text) ----------------------------------------------------------
_EVENT = {1: "uint16 x\nuint16 y\ntime ts\nbool polarity\n",
          2: "uint16 x\nuint16 y\nbuiltin_interfaces/Time ts\nbool polarity\n"}
_EVENT_ARRAY = {1: "Header header\nuint32 height\nuint32 width\nEvent[] events\n",
                2: "std_msgs/Header header\nuint32 height\nuint32 width\nEvent[] events\n"}
_EVENT_PACKET = {1: "Header header\nuint32 height\nuint32 width\nuint64 seq\nuint64 time_base\nstring encoding\n"
                    "bool is_bigendian\nuint8[] events\n",
                 2: "std_msgs/Header header\nuint32 height\nuint32 width\nuint64 seq\nuint64 time_base\n"
                    "string encoding\nbool is_bigendian\nuint8[] events\n"}
_CUSTOM_POINT = "uint32 offset_time\nfloat32 x\nfloat32 y\nfloat32 z\nuint8 reflectivity\nuint8 tag\nuint8 line\n"
_CUSTOM_MSG = {1: "Header header\nuint64 timebase\nuint32 point_num\nuint8 lidar_id\nuint8[3] rsvd\n"
                  "CustomPoint[] points\n",
               2: "std_msgs/Header header\nuint64 timebase\nuint32 point_num\nuint8 lidar_id\nuint8[3] rsvd\n"
                  "CustomPoint[] points\n"}


def _definitions(ros_version: int) -> dict[str, str]:
    d: dict[str, str] = {}
    for pkg in ("dvs_msgs", "dv_ros_msgs", "prophesee_event_msgs"):
        d[f"{pkg}/msg/Event"] = _EVENT[ros_version]
        d[f"{pkg}/msg/EventArray"] = _EVENT_ARRAY[ros_version]
    d["event_camera_msgs/msg/EventPacket"] = _EVENT_PACKET[ros_version]
    for pkg in ("livox_ros_driver", "livox_ros_driver2"):
        d[f"{pkg}/msg/CustomPoint"] = _CUSTOM_POINT
        d[f"{pkg}/msg/CustomMsg"] = _CUSTOM_MSG[ros_version]
    return d


@lru_cache(maxsize=2)
def typestore(ros_version: int):
    """A rosbags typestore (ROS 1 Noetic or ROS 2 Humble) with evlcal's extra messages registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if ros_version not in (1, 2):
        raise ValueError(f"ros_version must be 1 or 2, got {ros_version!r}")
    store = get_typestore(Stores.ROS1_NOETIC if ros_version == 1 else Stores.ROS2_HUMBLE)
    types: dict = {}
    for name, text in _definitions(ros_version).items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def normalize_type(msgtype: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type``."""
    parts = msgtype.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return msgtype


# ---- layout of arrays of structs ------------------------------------------------------------
@dataclass(frozen=True)
class _Layout:
    """Where each element of a struct array lies.

    ``head`` lists the byte offsets (from the array start) of the first
    elements, before the alignment pattern repeats; the remaining elements form
    ``period`` phases, phase ``q`` starting at ``tail_starts[q]`` with a common
    byte ``stride``.  ``field_offsets[q]`` maps field name -> offset inside an
    element of phase ``q`` (the head elements use ``head_fields``).
    """

    head: tuple[int, ...]
    head_fields: tuple[dict, ...]
    tail_starts: tuple[int, ...]
    tail_fields: tuple[dict, ...]
    stride: int
    period: int

    def extent(self, count: int, fields) -> int:
        """Bytes from the array start to the end of element ``count - 1``."""
        if count <= 0:
            return 0
        end_of = {name: size for name, _, size in fields}
        nh = len(self.head)
        if count <= nh:
            i = count - 1
            return self.head[i] + max(o + end_of[n] for n, o in self.head_fields[i].items())
        i = count - 1 - nh
        q, k = i % self.period, i // self.period
        return self.tail_starts[q] + k * self.stride + max(o + end_of[n] for n, o in self.tail_fields[q].items())


def struct_array_layout(fields, start: int, cdr: bool) -> _Layout:
    """Layout of an array of structs whose first element starts at ``start``.

    ``fields`` is a sequence of ``(name, numpy_code, size)`` primitives in
    serialisation order; ``start`` the absolute byte position of the first
    element counted from the CDR origin (the byte after the encapsulation
    header; ignored for ROS 1).  ROS 1 (``cdr=False``) is packed.
    """
    if not cdr:
        offs, pos = {}, 0
        for name, _, size in fields:
            offs[name] = pos
            pos += size
        return _Layout((), (), (0,), (offs,), pos, 1)
    maxalign = max(size for _, _, size in fields)
    seen: dict[int, int] = {}
    starts: list[int] = []
    layouts: list[dict] = []
    pos = start
    while True:
        state = pos % maxalign
        if state in seen:
            first = seen[state]
            break
        seen[state] = len(starts)
        starts.append(pos)
        offs, p = {}, pos
        for name, _, size in fields:
            p += (-p) % size
            offs[name] = p - pos
            p += size
        layouts.append(offs)
        pos = p
    # elements [first:] repeat with period len(starts) - first and byte stride pos - starts[first]
    rel = [s - start for s in starts]
    return _Layout(tuple(rel[:first]), tuple(layouts[:first]), tuple(rel[first:]), tuple(layouts[first:]),
                   pos - starts[first], len(starts) - first)


def _dtype(fields, offsets: dict, endian: str) -> np.dtype:
    names = [n for n, _, _ in fields]
    formats = [np.dtype(endian + code) if size > 1 else np.dtype(code) for _, code, size in fields]
    return np.dtype({"names": names, "formats": formats, "offsets": [offsets[n] for n in names],
                     "itemsize": max(offsets[n] + s for n, _, s in fields)})


def _read_struct_array(buf, base: int, count: int, fields, layout: _Layout, endian: str,
                       want: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Columns ``want`` of ``count`` elements starting at byte ``base`` of ``buf``.

    Returns strided views when the layout has a single phase and no head
    (ROS 1, most CDR cases after the first element); otherwise new arrays.
    """
    if layout.period == 1 and not layout.head:
        dt = _dtype(fields, layout.tail_fields[0], endian)
        arr = np.ndarray((count,), dt, buffer=buf, offset=base + layout.tail_starts[0], strides=(layout.stride,))
        return {n: arr[n] for n in want}
    out = {n: np.empty(count, code) for n, code, _ in fields if n in want}
    for view, sl in _struct_views(buf, base, count, fields, layout, endian):
        for n in want:
            out[n][sl] = view[n]
    return out


def _struct_views(buf, base: int, count: int, fields, layout: _Layout, endian: str):
    """(structured view into ``buf``, element slice) pairs covering ``count`` elements: one
    per head element (alignment not yet periodic), then one strided view per phase."""
    nh = min(len(layout.head), count)
    for i in range(nh):
        dt = _dtype(fields, layout.head_fields[i], endian)
        yield np.ndarray((1,), dt, buffer=buf, offset=base + layout.head[i]), slice(i, i + 1)
    rest = count - nh
    for q in range(layout.period):
        cq = (rest - q + layout.period - 1) // layout.period if rest > q else 0
        if not cq:
            continue
        dt = _dtype(fields, layout.tail_fields[q], endian)
        view = np.ndarray((cq,), dt, buffer=buf, offset=base + layout.tail_starts[q],
                          strides=(layout.stride * layout.period,))
        yield view, slice(nh + q, None, layout.period)


def _write_struct_array(buf, base: int, count: int, fields, layout: _Layout, endian: str, columns: dict) -> None:
    for view, sl in _struct_views(buf, base, count, fields, layout, endian):
        for n, v in columns.items():
            view[n] = v[sl]


# ---- scalar cursor / packer -----------------------------------------------------------------
class _Cursor:
    """Reads scalars from a serialised message; CDR alignment counted from byte 4."""

    __slots__ = ("buf", "pos", "cdr", "endian", "what")

    def __init__(self, buf, cdr: bool, what: str):
        self.buf = buf
        self.cdr = cdr
        self.what = what
        if cdr:
            if len(buf) < 4:
                raise ReaderError(f"{what}: message of {len(buf)} bytes is shorter than the CDR header")
            kind = buf[1]
            if kind not in (0, 1):
                raise ReaderError(f"{what}: CDR encapsulation kind {kind} is not plain CDR "
                                  f"(0 = big, 1 = little endian)")
            self.endian = "<" if kind == 1 else ">"
            self.pos = 4
        else:
            self.endian = "<"
            self.pos = 0

    def align(self, n: int) -> None:
        if self.cdr:
            self.pos += (-(self.pos - 4)) % n

    def _take(self, fmt: str, size: int, field: str):
        self.align(size)
        end = self.pos + size
        if end > len(self.buf):
            raise ReaderError(f"{self.what}: message truncated at field {field!r} "
                              f"(needs byte {end}, message has {len(self.buf)})")
        (v,) = struct.unpack_from(self.endian + fmt, self.buf, self.pos)
        self.pos = end
        return v

    def u8(self, field: str) -> int:
        return self._take("B", 1, field)

    def u32(self, field: str) -> int:
        return self._take("I", 4, field)

    def i32(self, field: str) -> int:
        return self._take("i", 4, field)

    def u64(self, field: str) -> int:
        return self._take("Q", 8, field)

    def skip(self, n: int, field: str) -> None:
        if self.pos + n > len(self.buf):
            raise ReaderError(f"{self.what}: message truncated in field {field!r}")
        self.pos += n

    def string(self, field: str) -> str:
        n = self.u32(field)
        if self.pos + n > len(self.buf):
            raise ReaderError(f"{self.what}: message truncated in string field {field!r} (length {n})")
        raw = bytes(self.buf[self.pos:self.pos + n])
        self.pos += n
        if self.cdr:
            raw = raw.rstrip(b"\x00")
        return raw.decode("utf-8", "replace")

    def header(self) -> tuple[int, str]:
        """std_msgs/Header -> (stamp ns, frame_id)."""
        if not self.cdr:
            self.u32("header.seq")
            sec = self.u32("header.stamp.sec")
        else:
            sec = self.i32("header.stamp.sec")
        nsec = self.u32("header.stamp.nsec")
        frame = self.string("header.frame_id")
        return sec * 1_000_000_000 + nsec, frame


class _Packer:
    """Builds a serialised message; CDR little endian with alignment from byte 4."""

    def __init__(self, cdr: bool):
        self.cdr = cdr
        self.buf = bytearray(b"\x00\x01\x00\x00" if cdr else b"")

    def align(self, n: int) -> None:
        if self.cdr:
            self.buf += b"\x00" * ((-(len(self.buf) - 4)) % n)

    def put(self, fmt: str, size: int, v) -> None:
        self.align(size)
        self.buf += struct.pack("<" + fmt, v)

    def string(self, s: str) -> None:
        raw = s.encode()
        if self.cdr:
            raw += b"\x00"
        self.put("I", 4, len(raw))
        self.buf += raw

    def header(self, stamp_ns: int, frame_id: str, seq: int = 0) -> None:
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        if not self.cdr:
            self.put("I", 4, seq & 0xFFFFFFFF)
            self.put("I", 4, sec)
        else:
            self.put("i", 4, sec)
        self.put("I", 4, nsec)
        self.string(frame_id)


@dataclass
class MessageHead:
    """The scalar part of a decoded message: header stamp (ns), frame, sensor size."""

    stamp: int
    frame_id: str
    width: int = 0
    height: int = 0


# ---- dvs_msgs / dv_ros_msgs / prophesee_event_msgs EventArray --------------------------------
_EV_FIELDS = {False: (("x", "u2", 2), ("y", "u2", 2), ("sec", "u4", 4), ("nsec", "u4", 4), ("p", "u1", 1)),
              True: (("x", "u2", 2), ("y", "u2", 2), ("sec", "i4", 4), ("nsec", "u4", 4), ("p", "u1", 1))}


@lru_cache(maxsize=64)
def _cached_layout(fields, cdr: bool, start_mod: int) -> _Layout:
    return struct_array_layout(fields, start_mod, cdr)


def _layout_at(fields, base: int, cdr: bool) -> _Layout:
    """Layout of an array whose first element is at buffer byte ``base``.

    Only ``(base - 4) mod 8`` matters for CDR (every alignment divides 8), so layouts are cached.
    """
    return _cached_layout(fields, cdr, (base - 4) % 8 if cdr else 0)


def _event_array_prefix(raw, cdr: bool, what: str):
    c = _Cursor(raw, cdr, what)
    stamp, frame = c.header()
    height = c.u32("height")
    width = c.u32("width")
    n = c.u32("events (length)")
    base = c.pos
    layout = _layout_at(_EV_FIELDS[cdr], base, cdr)
    need = layout.extent(n, _EV_FIELDS[cdr])
    if base + need > len(raw):
        raise ReaderError(f"{what}: message truncated in field 'events': {n} events need {need} bytes after "
                          f"byte {base}, the message has {len(raw) - base}")
    head = MessageHead(stamp, frame, int(width), int(height))
    return head, n, base, layout, c.endian


def decode_event_array(raw, cdr: bool, what: str = "message"):
    """Decode a dvs/dv_ros/prophesee ``EventArray``.

    Returns ``(head, x, y, t, p)``: ``x, y`` uint16 raw pixels, ``t`` int64 ns,
    ``p`` int8 +-1 (polarity true -> +1).
    """
    head, n, base, layout, endian = _event_array_prefix(raw, cdr, what)
    cols = _read_struct_array(raw, base, n, _EV_FIELDS[cdr], layout, endian,
                              ("x", "y", "sec", "nsec", "p"))
    t = cols["sec"].astype(np.int64)
    t *= 1_000_000_000
    t += cols["nsec"]
    p = cols["p"].astype(np.int8)
    p *= 2
    p -= 1
    x = cols["x"].astype(np.uint16)
    y = cols["y"].astype(np.uint16)
    return head, x, y, t, p


def decode_event_array_into(raw, cdr: bool, x, y, t, p, what: str = "message") -> int:
    """Decode an ``EventArray`` straight into the preallocated columns ``x, y, t, p`` (numpy slices
    of at least the message's length; int64 ``t``, int8 ``p``).  Returns the number of events."""
    head, n, base, layout, endian = _event_array_prefix(raw, cdr, what)
    if n > len(t):
        raise ReaderError(f"{what}: {n} events, but room for {len(t)} (the bag changed since it was indexed?)")
    cols = _read_struct_array(raw, base, n, _EV_FIELDS[cdr], layout, endian, ("x", "y", "sec", "nsec", "p"))
    tt = t[:n]
    tt[...] = cols["sec"]
    tt *= 1_000_000_000
    tt += cols["nsec"]
    x[:n] = cols["x"]
    y[:n] = cols["y"]
    pp = p[:n]
    pp[...] = cols["p"]
    pp *= 2
    pp -= 1
    return n


def decode_event_array_times(raw, cdr: bool, what: str = "message"):
    """Only the times (and x, y views, uncopied) of an ``EventArray``: ``(head, t, x, y)``."""
    head, n, base, layout, endian = _event_array_prefix(raw, cdr, what)
    cols = _read_struct_array(raw, base, n, _EV_FIELDS[cdr], layout, endian,
                              ("x", "y", "sec", "nsec"))
    t = cols["sec"].astype(np.int64)
    t *= 1_000_000_000
    t += cols["nsec"]
    return head, t, cols["x"], cols["y"]


def encode_event_array(x, y, t, p, *, stamp: int, width: int, height: int, frame_id: str = "", cdr: bool,
                       seq: int = 0) -> bytes:
    """Serialise an ``EventArray`` (ROS 1 packed or CDR little endian)."""
    n = len(t)
    pk = _Packer(cdr)
    pk.header(stamp, frame_id, seq)
    pk.put("I", 4, int(height))
    pk.put("I", 4, int(width))
    pk.put("I", 4, n)
    base = len(pk.buf)
    fields = _EV_FIELDS[cdr]
    layout = _layout_at(fields, base, cdr)
    size = layout.extent(n, fields)
    buf = pk.buf + bytearray(size)
    t = np.asarray(t, np.int64)
    sec, nsec = np.divmod(t, 1_000_000_000)
    _write_struct_array(buf, base, n, fields, layout, "<",
                        {"x": np.asarray(x), "y": np.asarray(y), "sec": sec, "nsec": nsec,
                         "p": (np.asarray(p) > 0).astype(np.uint8)})
    return bytes(buf)


# ---- event_camera_msgs/EventPacket -------------------------------------------------------------
@dataclass
class EventPacketHead(MessageHead):
    seq: int = 0
    time_base: int = 0
    encoding: str = ""
    is_bigendian: bool = False


def decode_event_packet(raw, cdr: bool, what: str = "message"):
    """``(head, payload)``: the scalar fields and the ``events`` bytes (a uint8 view)."""
    c = _Cursor(raw, cdr, what)
    stamp, frame = c.header()
    height = c.u32("height")
    width = c.u32("width")
    seq = c.u64("seq")
    time_base = c.u64("time_base")
    enc = c.string("encoding")
    big = bool(c.u8("is_bigendian"))
    n = c.u32("events (length)")
    if c.pos + n > len(raw):
        raise ReaderError(f"{what}: message truncated in field 'events': {n} bytes announced, "
                          f"{len(raw) - c.pos} present")
    payload = np.frombuffer(raw, np.uint8, n, c.pos)
    return EventPacketHead(stamp, frame, int(width), int(height), seq, time_base, enc, big), payload


def encode_event_packet(payload: np.ndarray, *, stamp: int, width: int, height: int, encoding: str,
                        time_base: int, frame_id: str = "", cdr: bool, seq: int = 0) -> bytes:
    pk = _Packer(cdr)
    pk.header(stamp, frame_id, seq)
    pk.put("I", 4, int(height))
    pk.put("I", 4, int(width))
    pk.put("Q", 8, int(seq))
    pk.put("Q", 8, int(time_base))
    pk.string(encoding)
    pk.put("B", 1, 0)
    payload = np.ascontiguousarray(payload, np.uint8)
    pk.put("I", 4, payload.size)
    pk.buf += payload.tobytes()
    return bytes(pk.buf)


def decode_mono(payload: np.ndarray, t_ref: int, big_endian: bool = False, what: str = "message"):
    """``mono`` encoding: one 64-bit word per event, bit 63 polarity, 48-62 y, 32-47 x, 0-31 dt (ns).

    Returns ``(x, y, t, p)`` with ``t = t_ref + dt``.
    """
    if payload.size % 8:
        raise ReaderError(f"{what}: 'mono' event payload of {payload.size} bytes is not a multiple of 8")
    w = payload.view(">u8" if big_endian else "<u8")
    t = (w & 0xFFFFFFFF).astype(np.int64)
    t += int(t_ref)
    x = ((w >> 32) & 0xFFFF).astype(np.uint16)
    y = ((w >> 48) & 0x7FFF).astype(np.uint16)
    p = (w >> 63).astype(np.int8)
    p *= 2
    p -= 1
    return x, y, t, p


def encode_mono(x, y, t, p, t_ref: int) -> np.ndarray:
    """Inverse of :func:`decode_mono`; ``t - t_ref`` must fit in uint32 ns."""
    dt = np.asarray(t, np.int64) - int(t_ref)
    if dt.size and (dt.min() < 0 or dt.max() > 0xFFFFFFFF):
        raise ReaderError(f"mono encoding: event time offsets {dt.min()}..{dt.max()} ns do not fit in uint32")
    w = dt.astype(np.uint64)
    w |= np.asarray(x, np.uint64) << np.uint64(32)
    w |= (np.asarray(y, np.uint64) & np.uint64(0x7FFF)) << np.uint64(48)
    w |= (np.asarray(p) > 0).astype(np.uint64) << np.uint64(63)
    return w.astype("<u8").view(np.uint8)


# ---- evt3 (Prophesee EVT 3.0) ----------------------------------------------------------------
_EVT3_ADDR_Y, _EVT3_ADDR_X, _EVT3_VECT_BASE_X, _EVT3_VECT_12, _EVT3_VECT_8 = 0x0, 0x2, 0x3, 0x4, 0x5
_EVT3_TIME_LOW, _EVT3_TIME_HIGH = 0x6, 0x8


@dataclass(frozen=True)
class Evt3State:
    """Decoder state carried from one EVT 3.0 packet to the next.

    ``high`` is TIME_HIGH with its wrap-arounds unrolled (so ``high << 12 | low``
    is the sensor time in microseconds), ``low`` the last TIME_LOW, ``y`` the
    last ADDR_Y, ``base_x`` the current vector base (advanced by every vector
    word), ``pol`` the vector polarity; ``valid`` once a TIME_HIGH was followed
    by a TIME_LOW.
    """

    high: int = 0
    low: int = 0
    y: int = 0
    base_x: int = -1
    pol: int = 0
    valid: bool = False


def decode_evt3(payload: np.ndarray, state: Evt3State | None = None, what: str = "message"):
    """Decode a Prophesee EVT 3.0 word stream into ``(x, y, t_sensor_ns, p, state)``, vectorised.

    Sensor time is ``(time_high << 12 | time_low)`` microseconds; a TIME_HIGH
    that drops by more than 10 counts is a 24-bit wrap-around and is unrolled
    (as the Metavision / event_camera_codecs decoders do).  Until the first
    TIME_HIGH followed by a TIME_LOW the time is unknown and CD words are
    skipped.  Vector words (VECT_12 / VECT_8) give one event per set bit at
    ``x = base_x + bit``; the base advances by 12 / 8.  ``state`` is the state
    the previous packet of the stream ended in (None at the start of a stream);
    the returned state continues into the next packet.  ``t_sensor_ns`` is on
    the camera's own clock.
    """
    if payload.size % 2:
        raise ReaderError(f"{what}: 'evt3' payload of {payload.size} bytes is not a multiple of 2")
    st = state or Evt3State()
    pre = []
    if st.valid:
        pre += [(_EVT3_TIME_HIGH << 12) | (st.high & 0xFFF), (_EVT3_TIME_LOW << 12) | st.low]
    pre.append((_EVT3_ADDR_Y << 12) | st.y)
    if st.base_x >= 0:
        pre.append((_EVT3_VECT_BASE_X << 12) | (st.pol << 11) | (st.base_x & 0x7FF))
    w = np.concatenate([np.asarray(pre, np.int64), payload.view("<u2").astype(np.int64)])
    code = w >> 12
    val = w & 0xFFF
    n = w.size
    idx = np.arange(n)
    # --- time: forward-fill TIME_HIGH (wraps unrolled) and TIME_LOW
    is_th = code == _EVT3_TIME_HIGH
    is_tl = code == _EVT3_TIME_LOW
    th_idx = np.flatnonzero(is_th)
    th_vals = val[th_idx]
    wraps = np.concatenate([[0], np.cumsum(np.diff(th_vals) < -10)]) if th_vals.size else th_vals
    th_full = th_vals + (wraps + ((st.high >> 12) if st.valid else 0)) * 4096
    th_rank = np.cumsum(is_th) - 1
    high = th_full[np.maximum(th_rank, 0)] if th_vals.size else np.zeros(n, np.int64)
    last_tl = np.maximum.accumulate(np.where(is_tl, idx, -1))
    low = np.where(last_tl >= 0, val[np.maximum(last_tl, 0)], 0)
    t_us = (high << 12) | low
    # valid from the first TIME_LOW that follows a TIME_HIGH
    tl_after = np.flatnonzero(is_tl & (th_rank >= 0))
    valid_from = int(tl_after[0]) if tl_after.size else n
    valid = idx > valid_from
    # --- y: forward fill ADDR_Y
    is_y = code == _EVT3_ADDR_Y
    last_y = np.maximum.accumulate(np.where(is_y, idx, -1))
    y_cur = np.where(last_y >= 0, val[np.maximum(last_y, 0)] & 0x7FF, 0)
    # --- single CD events
    sel = np.flatnonzero((code == _EVT3_ADDR_X) & valid)
    parts_x, parts_y, parts_t = [val[sel] & 0x7FF], [y_cur[sel]], [t_us[sel]]
    parts_p, parts_o = [(val[sel] >> 11) & 1], [sel.astype(np.float64)]
    # --- vector events
    is_base = code == _EVT3_VECT_BASE_X
    is_v12 = code == _EVT3_VECT_12
    is_v8 = code == _EVT3_VECT_8
    width_bits = np.where(is_v12, 12, np.where(is_v8, 8, 0))
    adv = np.cumsum(width_bits)
    last_base = np.maximum.accumulate(np.where(is_base, idx, -1))
    lb = np.maximum(last_base, 0)
    base_x = val[lb] & 0x7FF
    base_p = (val[lb] >> 11) & 1
    vi = np.flatnonzero((is_v12 | is_v8) & valid & (last_base >= 0))
    if vi.size:
        start_x = base_x[vi] + (adv[vi] - width_bits[vi]) - adv[lb[vi]]
        bits = np.arange(12)
        mask = (val[vi, None] >> bits[None, :]) & 1
        mask[:, 8:] *= is_v12[vi, None]
        r, b = np.nonzero(mask)
        parts_x.append(start_x[r] + b)
        parts_y.append(y_cur[vi][r])
        parts_t.append(t_us[vi][r])
        parts_p.append(base_p[vi][r])
        parts_o.append(vi[r] + b / 16.0)
    order = np.argsort(np.concatenate(parts_o), kind="stable")
    x = np.concatenate(parts_x)[order].astype(np.uint16)
    y = np.concatenate(parts_y)[order].astype(np.uint16)
    t = np.concatenate(parts_t)[order] * 1000
    p = (np.concatenate(parts_p)[order] * 2 - 1).astype(np.int8)
    end_base = -1
    if last_base[-1] >= 0:
        end_base = int(base_x[-1] + adv[-1] - adv[lb[-1]])
    new_state = Evt3State(high=int(high[-1]) if th_vals.size else st.high, low=int(low[-1]), y=int(y_cur[-1]),
                          base_x=end_base, pol=int(base_p[-1]) if last_base[-1] >= 0 else 0,
                          valid=valid_from < n)
    return x, y, t, p, new_state


def encode_evt3(x, y, t, p) -> np.ndarray:
    """Encode events (t in ns, rounded down to microseconds) as EVT 3.0 words (ADDR_Y / ADDR_X / times).

    One TIME_HIGH + TIME_LOW pair before each event whose time differs, one
    ADDR_Y when y changes; no vector words.  Inverse of :func:`decode_evt3`
    up to the microsecond resolution of the format.
    """
    t_us = np.asarray(t, np.int64) // 1000
    x = np.asarray(x, np.int64)
    y = np.asarray(y, np.int64)
    p = (np.asarray(p) > 0).astype(np.int64)
    n = t_us.size
    if not n:
        return np.empty(0, np.uint8)
    new_t = np.concatenate([[True], t_us[1:] != t_us[:-1]])
    new_y = np.concatenate([[True], y[1:] != y[:-1]]) | new_t
    th = ((t_us >> 12) & 0xFFF) | (_EVT3_TIME_HIGH << 12)
    tl = (t_us & 0xFFF) | (_EVT3_TIME_LOW << 12)
    ay = (y & 0x7FF) | (_EVT3_ADDR_Y << 12)
    ax = (x & 0x7FF) | (p << 11) | (_EVT3_ADDR_X << 12)
    words = np.stack([th, tl, ay, ax], axis=1)
    keep = np.stack([new_t, new_t, new_y, np.ones(n, bool)], axis=1)
    return words[keep].astype("<u2").view(np.uint8)


# ---- Livox CustomMsg ------------------------------------------------------------------------
_LV_FIELDS = (("offset_time", "u4", 4), ("x", "f4", 4), ("y", "f4", 4), ("z", "f4", 4),
              ("reflectivity", "u1", 1), ("tag", "u1", 1), ("line", "u1", 1))


@dataclass
class LivoxHead(MessageHead):
    timebase: int = 0
    lidar_id: int = 0


def decode_livox_custom(raw, cdr: bool, what: str = "message"):
    """Decode a Livox ``CustomMsg``: ``(head, xyz float32 (N,3), reflectivity uint8, tag, line, t int64 ns)``.

    ``t = timebase + offset_time`` (both ns).
    """
    c = _Cursor(raw, cdr, what)
    stamp, frame = c.header()
    timebase = c.u64("timebase")
    c.u32("point_num")
    lidar_id = c.u8("lidar_id")
    c.skip(3, "rsvd")
    n = c.u32("points (length)")
    base = c.pos
    layout = _layout_at(_LV_FIELDS, base, cdr)
    need = layout.extent(n, _LV_FIELDS)
    if base + need > len(raw):
        raise ReaderError(f"{what}: message truncated in field 'points': {n} points need {need} bytes, "
                          f"{len(raw) - base} present")
    cols = _read_struct_array(raw, base, n, _LV_FIELDS, layout, c.endian,
                              ("offset_time", "x", "y", "z", "reflectivity", "tag", "line"))
    xyz = np.empty((n, 3), np.float32)
    xyz[:, 0] = cols["x"]
    xyz[:, 1] = cols["y"]
    xyz[:, 2] = cols["z"]
    t = cols["offset_time"].astype(np.int64)
    t += int(timebase)
    head = LivoxHead(stamp, frame, 0, 0, int(timebase), int(lidar_id))
    return head, xyz, np.array(cols["reflectivity"]), np.array(cols["tag"]), np.array(cols["line"]), t


def encode_livox_custom(xyz, reflectivity, t, *, stamp: int, timebase: int, cdr: bool, frame_id: str = "livox_frame",
                        tag=None, line=None, lidar_id: int = 0, seq: int = 0) -> bytes:
    n = len(t)
    off = np.asarray(t, np.int64) - int(timebase)
    if n and (off.min() < 0 or off.max() > 0xFFFFFFFF):
        raise ReaderError(f"livox CustomMsg: point time offsets {off.min()}..{off.max()} ns from timebase "
                          f"{timebase} do not fit in uint32")
    pk = _Packer(cdr)
    pk.header(stamp, frame_id, seq)
    pk.put("Q", 8, int(timebase))
    pk.put("I", 4, n)
    pk.put("B", 1, int(lidar_id))
    pk.buf += b"\x00\x00\x00"
    pk.put("I", 4, n)
    base = len(pk.buf)
    layout = _layout_at(_LV_FIELDS, base, cdr)
    buf = pk.buf + bytearray(layout.extent(n, _LV_FIELDS))
    xyz = np.asarray(xyz, np.float32)
    zeros = np.zeros(n, np.uint8)
    _write_struct_array(buf, base, n, _LV_FIELDS, layout, "<",
                        {"offset_time": off.astype(np.uint32), "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
                         "reflectivity": np.clip(np.rint(np.asarray(reflectivity, np.float64)), 0, 255)
                         .astype(np.uint8),
                         "tag": zeros if tag is None else np.asarray(tag, np.uint8),
                         "line": zeros if line is None else np.asarray(line, np.uint8)})
    return bytes(buf)

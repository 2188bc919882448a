"""Wire format: exact round trips, the published test vectors, and every malformed case."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from evlcal.service.errors import WireError
from evlcal.service.io import wire
from evlcal.service.recording import EventArray, LidarPoints

VECTORS = Path(__file__).parent / "wire_vectors"
VALID = sorted(p.stem for p in VECTORS.glob("*.json") if "error" not in json.loads(p.read_text()))
MALFORMED = sorted(p.stem for p in VECTORS.glob("*.json") if "error" in json.loads(p.read_text()))


def _events(n, seed=0, t0=1_700_000_000_000_000_000, span=50_000_000, w=346, h=260):
    rng = np.random.default_rng(seed)
    return EventArray(rng.integers(0, w, n), rng.integers(0, h, n), np.sort(rng.integers(0, span, n)) + t0,
                      np.where(rng.random(n) < 0.5, 1, -1))


def _scan(n, seed=1, t0=1_700_000_000_000_000_000, span=100_000_000, scan=5):
    rng = np.random.default_rng(seed)
    return LidarPoints(rng.normal(0, 10, (n, 3)), rng.uniform(0, 255, n), t0 + rng.integers(0, span, n), scan)


def test_vectors_exist_for_both_kinds_and_failures():
    assert {"events_absolute", "events_offsets", "scan_offsets", "scan_absolute"} <= set(VALID)
    assert len(MALFORMED) >= 12


@pytest.mark.parametrize("name", VALID)
def test_vector_decodes_to_its_json(name):
    doc = json.loads((VECTORS / f"{name}.json").read_text())
    pkt = wire.decode((VECTORS / f"{name}.bin").read_bytes())
    h = pkt.header
    assert (h.flags, h.seq, h.t_base, h.stamp) == (doc["flags"], doc["seq"], doc["t_base"], doc["stamp"])
    assert h.count == len(doc["t"])
    if doc["kind"] == "events":
        assert isinstance(pkt, wire.EventPacket)
        assert (h.width, h.height) == (doc["width"], doc["height"])
        ev = pkt.events
        assert ev.x.tolist() == doc["x"] and ev.y.tolist() == doc["y"]
        assert ev.t.tolist() == doc["t"] and ev.p.tolist() == doc["p"]
        assert ev.t.dtype == np.int64 and ev.x.dtype == np.uint16 and ev.p.dtype == np.int8
    else:
        assert isinstance(pkt, wire.ScanPacket)
        pts = pkt.points
        assert h.scan_id == doc["scan_id"] and pts.scan.tolist() == [doc["scan_id"]] * h.count
        assert pts.t.tolist() == doc["t"]
        assert pts.xyz.tolist() == doc["xyz"] and pts.reflectivity.tolist() == doc["reflectivity"]


@pytest.mark.parametrize("name", VALID)
def test_encoder_reproduces_vector_bytes(name):
    doc = json.loads((VECTORS / f"{name}.json").read_text())
    data = (VECTORS / f"{name}.bin").read_bytes()
    offsets = bool(doc["flags"] & wire.FLAG_TIME_OFFSETS)
    if doc["kind"] == "events":
        ev = EventArray(np.array(doc["x"], np.uint16), np.array(doc["y"], np.uint16),
                        np.array(doc["t"], np.int64), np.array(doc["p"], np.int8))
        out = wire.encode_events(ev, doc["width"], doc["height"], seq=doc["seq"], time_offsets=offsets)
    else:
        pts = LidarPoints(np.array(doc["xyz"], np.float32).reshape(-1, 3), np.array(doc["reflectivity"]),
                          np.array(doc["t"], np.int64), doc["scan_id"])
        out = wire.encode_scan(pts, scan_id=doc["scan_id"], stamp=doc["stamp"], seq=doc["seq"], time_offsets=offsets)
    assert out == data


@pytest.mark.parametrize("name", MALFORMED)
def test_malformed_vector_raises_wire_error_with_reason(name):
    reason = json.loads((VECTORS / f"{name}.json").read_text())["error"]
    with pytest.raises(WireError) as ei:
        wire.decode((VECTORS / f"{name}.bin").read_bytes(), max_payload=64 * 1024 ** 2)
    assert ei.value.reason == reason
    assert len(str(ei.value)) > 20 and "\n" not in str(ei.value)


@pytest.mark.parametrize("offsets", [True, False])
def test_event_round_trip_is_exact_and_zero_copy(offsets):
    ev = _events(100_000)
    data = wire.encode_events(ev, 346, 260, seq=99, time_offsets=offsets)
    assert len(data) == wire.HEADER_SIZE + 100_000 * (9 if offsets else 13)
    pkt = wire.decode(data)
    assert pkt.header.seq == 99 and pkt.header.time_offsets == offsets
    for col in "xytp":
        assert np.array_equal(getattr(pkt.events, col), getattr(ev, col)), col
    # x, y, p are views of the packet bytes (and t too for absolute times)
    buf = np.frombuffer(data, np.uint8)
    assert np.shares_memory(pkt.events.x, buf) and np.shares_memory(pkt.events.p, buf)
    assert np.shares_memory(pkt.events.t, buf) == (not offsets)


def test_scan_round_trip_is_exact():
    pts = _scan(24_000)
    data = wire.encode_scan(pts, scan_id=5, stamp=123, seq=4)
    pkt = wire.decode(data)
    assert pkt.stamp == 123 and pkt.header.scan_id == 5
    assert np.array_equal(pkt.points.xyz, pts.xyz) and np.array_equal(pkt.points.t, pts.t)
    assert np.array_equal(pkt.points.reflectivity, pts.reflectivity)
    assert pkt.points.scan.tolist() == [5] * 24_000
    assert np.shares_memory(pkt.points.xyz, np.frombuffer(data, np.uint8))


def test_long_packets_fall_back_to_absolute_time():
    ev = EventArray([1, 2], [1, 2], [0, 5_000_000_000], [1, -1])  # 5 s span > uint32 ns
    pkt = wire.decode(wire.encode_events(ev, 10, 10))
    assert not pkt.header.time_offsets and pkt.events.t.tolist() == [0, 5_000_000_000]
    with pytest.raises(WireError, match="uint32"):
        wire.encode_events(ev, 10, 10, time_offsets=True)


def test_decode_accepts_memoryview_and_bytearray():
    data = wire.encode_events(_events(10), 346, 260)
    for buf in (bytearray(data), memoryview(data)):
        assert wire.decode(buf).events.x.tolist() == wire.decode(data).events.x.tolist()


def test_encoder_refuses_bad_input():
    ev = _events(10)
    with pytest.raises(WireError, match="outside"):
        wire.encode_events(ev, 100, 100)
    with pytest.raises(WireError, match="sorted"):
        wire.encode_events(ev[::-1], 346, 260)
    with pytest.raises(WireError, match="sensor size"):
        wire.encode_events(ev, 0, 260)
    pts = _scan(5)
    pts.xyz[2, 1] = np.nan
    with pytest.raises(WireError, match="non-finite"):
        wire.encode_scan(pts)


def _raw_events_header(**over):
    f = dict(magic=b"EVLW", version=1, kind=1, flags=0, hsize=64, w=346, h=260, count=0, psize=0)
    f.update(over)
    return struct.pack("<4sHBBHHHHIIQqqiIII", f["magic"], f["version"], f["kind"], f["flags"], f["hsize"],
                       f["w"], f["h"], 0, f["count"], f["psize"], 0, 0, 0, 0, 0, 0, 0)


def test_malformed_cases_generated_here():
    good = wire.encode_events(_events(1000), 346, 260)
    cases = {
        "truncated": good[:-1],
        "count_mismatch": _raw_events_header(count=4, psize=3 * 13) + b"\0" * 39,
        "bad_flags": _raw_events_header(flags=0x80),
        "bad_header": _raw_events_header(hsize=32),
        "oversized": _raw_events_header(count=10_000, psize=130_000),
    }
    for reason, data in cases.items():
        with pytest.raises(wire.MalformedPacket) as ei:
            wire.decode(data, max_payload=100_000)
        assert ei.value.reason == reason, (reason, str(ei.value))
    # the camera's sensor size is enforced when the caller knows it
    with pytest.raises(wire.MalformedPacket) as ei:
        wire.decode(good, sensor=(640, 480))
    assert ei.value.reason == "sensor_mismatch" and "640x480" in str(ei.value)
    # reflectivity must be finite too
    pts = _scan(4)
    data = bytearray(wire.encode_scan(pts))
    struct.pack_into("<f", data, wire.HEADER_SIZE + 4 * 4 + 12 * 4 + 4, float("inf"))
    with pytest.raises(wire.MalformedPacket) as ei:
        wire.decode(bytes(data))
    assert ei.value.reason == "nan_coordinates" and "reflectivity" in str(ei.value)

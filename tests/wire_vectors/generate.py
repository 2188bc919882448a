"""Regenerate the wire-format test vectors (``python tests/wire_vectors/generate.py``).

Independent of evlcal's encoder: every packet is packed here field by field with
``struct`` from the values in the JSON next to it, following docs/wire-format.md.
Valid vectors: ``<name>.bin`` + ``<name>.json`` (header fields and columns).
Malformed vectors: ``<name>.bin`` + ``<name>.json`` with ``{"error": reason}``.
"""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

HERE = Path(__file__).parent
HDR = "<4sHBBHHHHIIQqqiIII"


def header(kind, flags, width, height, count, psize, seq, t_base, stamp, scan_id, magic=b"EVLW", version=1,
           hsize=64):
    return struct.pack(HDR, magic, version, kind, flags, hsize, width, height, 0, count, psize, seq, t_base,
                       stamp, scan_id, 0, 0, 0)


def events_packet(d, **over):
    n = len(d["t"])
    off = d["flags"] & 1
    tb = b"".join(struct.pack("<I", t - d["t_base"]) for t in d["t"]) if off else \
        b"".join(struct.pack("<q", t) for t in d["t"])
    body = tb + struct.pack(f"<{n}H", *d["x"]) + struct.pack(f"<{n}H", *d["y"]) + struct.pack(f"<{n}b", *d["p"])
    h = dict(kind=1, flags=d["flags"], width=d["width"], height=d["height"], count=n, psize=len(body),
             seq=d["seq"], t_base=d["t_base"], stamp=d["stamp"], scan_id=0)
    h.update(over)
    return header(**h) + body


def scan_packet(d, **over):
    n = len(d["t"])
    off = d["flags"] & 1
    tb = b"".join(struct.pack("<I", t - d["t_base"]) for t in d["t"]) if off else \
        b"".join(struct.pack("<q", t) for t in d["t"])
    body = tb + b"".join(struct.pack("<3f", *p) for p in d["xyz"]) + struct.pack(f"<{n}f", *d["reflectivity"])
    h = dict(kind=2, flags=d["flags"], width=0, height=0, count=n, psize=len(body), seq=d["seq"],
             t_base=d["t_base"], stamp=d["stamp"], scan_id=d["scan_id"])
    h.update(over)
    return header(**h) + body


EVENTS_ABS = {"kind": "events", "flags": 0, "width": 346, "height": 260, "seq": 7,
              "t_base": 1_700_000_000_000_000_000, "stamp": 1_700_000_000_000_000_000,
              "x": [0, 345, 17, 200], "y": [0, 259, 130, 1],
              "t": [1_700_000_000_000_000_000, 1_700_000_000_000_001_000, 1_700_000_000_000_001_000,
                    1_700_000_000_123_456_789],
              "p": [1, -1, 1, -1]}
EVENTS_OFF = {"kind": "events", "flags": 1, "width": 640, "height": 480, "seq": 8,
              "t_base": 5_000_000_000, "stamp": 5_000_000_000,
              "x": [1, 2, 639, 3, 4], "y": [479, 0, 5, 6, 7],
              "t": [5_000_000_000, 5_000_000_010, 5_000_100_000, 6_000_000_000, 9_294_967_295],
              "p": [-1, -1, 1, 1, -1]}
EVENTS_EMPTY = {"kind": "events", "flags": 0, "width": 346, "height": 260, "seq": 0, "t_base": 0, "stamp": 0,
                "x": [], "y": [], "t": [], "p": []}
SCAN_OFF = {"kind": "scan", "flags": 1, "seq": 3, "scan_id": 42, "t_base": 2_000_000_000,
            "stamp": 2_100_000_000,
            "t": [2_000_000_000, 2_050_000_000, 2_100_000_000],
            "xyz": [[1.5, -2.25, 0.125], [10.0, 0.0, -1.0], [-3.5, 4.75, 2.0]],
            "reflectivity": [0.0, 127.5, 255.0]}
SCAN_ABS = {"kind": "scan", "flags": 0, "seq": 4, "scan_id": -1, "t_base": 10, "stamp": 20,
            "t": [20, 10], "xyz": [[0.5, 0.25, 8.0], [-0.5, -0.25, 16.0]], "reflectivity": [3.0, 4.0]}


def main() -> None:
    valid = {"events_absolute": (EVENTS_ABS, events_packet(EVENTS_ABS)),
             "events_offsets": (EVENTS_OFF, events_packet(EVENTS_OFF)),
             "events_empty": (EVENTS_EMPTY, events_packet(EVENTS_EMPTY)),
             "scan_offsets": (SCAN_OFF, scan_packet(SCAN_OFF)),
             "scan_absolute": (SCAN_ABS, scan_packet(SCAN_ABS))}
    good = events_packet(EVENTS_ABS)
    nan_scan = dict(SCAN_OFF, xyz=[[1.0, math.nan, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    outside = dict(EVENTS_ABS, x=[0, 346, 1, 2])
    backwards = dict(EVENTS_ABS, t=[5, 4, 6, 7])
    polarity = dict(EVENTS_ABS, p=[1, 0, 1, -1])
    bad = {
        "bad_magic": (b"EVLX" + good[4:], "bad_magic"),
        "bad_version": (good[:4] + struct.pack("<H", 2) + good[6:], "bad_version"),
        "bad_kind": (good[:6] + bytes([9]) + good[7:], "bad_kind"),
        "truncated_header": (good[:40], "truncated"),
        "truncated_payload": (good[:-3], "truncated"),
        "count_mismatch": (events_packet(EVENTS_ABS, count=5), "count_mismatch"),
        "trailing_bytes": (good + b"\0\0", "count_mismatch"),
        "nan_coordinates": (scan_packet(nan_scan), "nan_coordinates"),
        "pixel_outside_sensor": (events_packet(outside), "pixel_outside_sensor"),
        "unsorted_time": (events_packet(backwards), "unsorted_time"),
        "bad_polarity": (events_packet(polarity), "bad_polarity"),
        "no_sensor_size": (events_packet(EVENTS_ABS, width=0), "bad_sensor"),
        "oversized": (header(1, 0, 346, 260, 30_000_000, 390_000_000, 0, 0, 0, 0), "oversized"),
    }
    for name, (doc, data) in valid.items():
        (HERE / f"{name}.bin").write_bytes(data)
        (HERE / f"{name}.json").write_text(json.dumps(doc, indent=1) + "\n")
    for name, (data, reason) in bad.items():
        (HERE / f"{name}.bin").write_bytes(data)
        (HERE / f"{name}.json").write_text(json.dumps({"error": reason}) + "\n")


if __name__ == "__main__":
    main()

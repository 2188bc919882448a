"""Sustained ingest over loopback: events/s (plus LiDAR points/s) that the service accepts.

Run by hand:  .venv/bin/python benchmarks/bench_ingest.py [--seconds 3] [--packet-ms 1,10,40]

An ``evlcal serve`` process (peer mode, listening on 127.0.0.1, multicast off) receives;
this process streams synthetic events at 12 M events/s of data time and LiDAR scans of
24 000 points at 10 Hz (240 k points/s), as fast as zenoh (BLOCK congestion control)
lets it, with the SDK (encoding included).  The rate is the data sent divided by the
wall time from the first packet until the service reports everything accepted; the
service "keeps up" when nothing is rejected or dropped.  Prints one JSON line per
packet size and, with --append, appends a row to benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from evlcal.clients.sdk import Rig
from evlcal.clients.zenoh_config import loopback_config
from evlcal.service.camera import CameraModel
from evlcal.service.recording import EventArray, LidarPoints

ROOT = Path(__file__).resolve().parents[1]
CAMERA = CameraModel(346, 260, 250.0, 250.0, 173.0, 130.0)
EVENT_RATE = 12_000_000
SCAN_HZ, SCAN_POINTS = 10, 24_000


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def make_data(seconds: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    n = int(seconds * EVENT_RATE)
    t = np.sort(rng.integers(0, int(seconds * 1e9), n)) + 1_000_000_000
    ev = EventArray(rng.integers(0, 346, n).astype(np.uint16), rng.integers(0, 260, n).astype(np.uint16), t,
                    np.where(rng.random(n) < 0.5, 1, -1).astype(np.int8))
    scans = []
    period = int(1e9 / SCAN_HZ)
    for k in range(int(seconds * SCAN_HZ)):
        tt = 1_000_000_000 + k * period + np.sort(rng.integers(0, period, SCAN_POINTS))
        scans.append(LidarPoints(rng.normal(0, 5, (SCAN_POINTS, 3)).astype(np.float32),
                                 rng.uniform(0, 255, SCAN_POINTS).astype(np.float32), tt, k))
    return ev, scans


def run_once(rig: Rig, ev: EventArray, scans, packet_ms: float) -> dict:
    win = int(packet_ms * 1e6)
    t_lo, t_hi = int(ev.t[0]), int(ev.t[-1]) + 1
    bounds = np.searchsorted(ev.t, np.arange(t_lo, t_hi + win, win))
    scan_end = [int(s.t.max()) for s in scans]
    nxt = 0
    packets = 0
    t0 = time.perf_counter()
    for i in range(len(bounds) - 1):  # one packet per window
        a, b = int(bounds[i]), int(bounds[i + 1])
        w_end = t_lo + (i + 1) * win
        while nxt < len(scans) and scan_end[nxt] < w_end:
            rig.send_scan(scans[nxt], scan_id=nxt)
            nxt += 1
        if b > a:
            packets += rig.send_events(ev[a:b])
    for k in range(nxt, len(scans)):
        rig.send_scan(scans[k], scan_id=k)
    t_sent = time.perf_counter() - t0
    want_ev, want_sc = len(ev), len(scans)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        st = rig.status()
        acc = st["buffer"]["accepted"]
        if (acc["events"] >= want_ev and acc["scans"] >= want_sc) or st["rejected"]:
            break
        time.sleep(0.01)
    t_done = time.perf_counter() - t0
    st = rig.status()
    data_s = (t_hi - t_lo) / 1e9
    return {"packet_ms": packet_ms, "packets": packets, "events": want_ev, "points": want_sc * SCAN_POINTS,
            "accepted_events": st["buffer"]["accepted"]["events"], "accepted_scans": st["buffer"]["accepted"]["scans"],
            "rejected": st["rejected"], "dropped": st["buffer"]["dropped"],
            "send_s": round(t_sent, 3), "wall_s": round(t_done, 3),
            "events_per_s": round(want_ev / t_done), "points_per_s": round(want_sc * SCAN_POINTS / t_done),
            "realtime_factor": round(data_s / t_done, 2)}


def codec_speed(ev: EventArray, scans, packet_events: int = 120_000, repeats: int = 20) -> dict:
    """Encode / decode rates of the wire codec alone (one core, no zenoh)."""
    from evlcal.service.io import wire

    chunk = ev[:packet_events]
    t = time.perf_counter()
    for _ in range(repeats):
        data = wire.encode_events(chunk, 346, 260)
    enc = repeats * len(chunk) / (time.perf_counter() - t)
    t = time.perf_counter()
    for _ in range(repeats):
        wire.decode(data)
    dec = repeats * len(chunk) / (time.perf_counter() - t)
    sdata = wire.encode_scan(scans[0])
    t = time.perf_counter()
    for _ in range(repeats):
        wire.decode(sdata)
    sdec = repeats * len(scans[0]) / (time.perf_counter() - t)
    return {"mode": "codec", "packet_events": packet_events, "encode_events_per_s": round(enc),
            "decode_events_per_s": round(dec), "decode_points_per_s": round(sdec)}


def busy_engine(recording, params, progress):
    """Worst-case engine for --busy: pure Python (holds the GIL) for ``max_iterations`` seconds."""
    t_end = time.monotonic() + float(params.get("max_iterations") or 30)
    acc = 0
    while time.monotonic() < t_end:
        for i in range(10_000):
            acc += i * i
        progress(0.5, "busy")
    return {"acc": acc}


def run_latency(rig: Rig, ev: EventArray, scans, seconds: float, packet_ms: float = 1.0, every: int = 20) -> dict:
    """Real-time streaming (1x) of 1 ms packets; every ``every``-th packet, the time from its put()
    until the service reports it accepted (``buffer.last_seq``; includes one status round trip)."""
    win = int(packet_ms * 1e6)
    t_lo = int(ev.t[0])
    t_hi = min(int(ev.t[-1]) + 1, t_lo + int(seconds * 1e9))
    bounds = np.searchsorted(ev.t, np.arange(t_lo, t_hi + win, win))
    scan_end = [int(s.t.max()) for s in scans]
    nxt, lat, late = 0, [], 0.0
    wall0 = time.perf_counter()
    for i in range(len(bounds) - 1):
        w_end = t_lo + (i + 1) * win
        delay = wall0 + (w_end - t_lo) / 1e9 - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        else:
            late = max(late, -delay)
        while nxt < len(scans) and scan_end[nxt] < w_end:
            rig.send_scan(scans[nxt], scan_id=nxt)
            nxt += 1
        a, b = int(bounds[i]), int(bounds[i + 1])
        t_put = time.perf_counter()
        rig.send_events(ev[a:b])
        if i % every == 0:
            seq = rig._seq["events"]
            while (rig.status()["buffer"]["last_seq"]["events"] or 0) < seq:
                pass
            lat.append(time.perf_counter() - t_put)
    lat_ms = np.array(lat) * 1e3
    st = rig.status()
    return {"mode": "latency", "packet_ms": packet_ms, "samples": len(lat),
            "p50_ms": round(float(np.percentile(lat_ms, 50)), 2), "p90_ms": round(float(np.percentile(lat_ms, 90)), 2),
            "p99_ms": round(float(np.percentile(lat_ms, 99)), 2), "max_ms": round(float(lat_ms.max()), 2),
            "max_behind_real_time_ms": round(late * 1e3, 1), "rejected": st["rejected"]}


def _start_online_replay(session) -> Rig:
    """Replay the cached simulator recording to rig "online" at 0.25x in a thread; returns once its
    online estimator integrates (the static stage and warm-up behind it)."""
    import threading

    from evlcal.clients.replay import replay
    from evlcal.clients.simulate.cache import cached_simulation

    sim = cached_simulation(str(ROOT / ".pytest_cache" / "d" / "evlcal-sim"), scene="office", seed=0, static_s=1.0,
                            motion_s=6.0, lidar="avia")
    rig = Rig(session, "online")
    rig.wait_for_service(20)
    def stream():
        try:
            replay(sim.recording, rig, rate=0.25, progress=False)
        except Exception:  # the session closes under it at the end of the benchmark
            pass

    threading.Thread(target=stream, daemon=True).start()
    deadline = time.monotonic() + 60
    while (rig.status()["online"] or {}).get("stage") != "integrating" and time.monotonic() < deadline:
        time.sleep(0.2)
    return rig


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="data seconds per run (12 M events/s)")
    ap.add_argument("--packet-ms", default="1,10,40", help="data time per event packet, comma-separated")
    ap.add_argument("--latency-seconds", type=float, default=3.0,
                    help="real-time run measuring put() -> accepted latency (0: skip)")
    ap.add_argument("--busy", action="store_true",
                    help="keep a pure-Python (GIL-holding) calibration job running in the service meanwhile")
    ap.add_argument("--job-process", action="store_true",
                    help="the service runs calibration jobs in a child process (evlcal serve --job-process)")
    ap.add_argument("--online", action="store_true",
                    help="meanwhile the simulator's office recording (1 s static + 6 s motion) is replayed to another "
                         "rig at 0.25x real time, its online estimator integrating windows (and rebuilding its graph) "
                         "in the service during the runs")
    ap.add_argument("--append", action="store_true", help="append the results to benchmarks/RESULTS.md")
    args = ap.parse_args()
    load = os.getloadavg()[0]
    ev, scans = make_data(args.seconds)
    codec = codec_speed(ev, scans)
    print(json.dumps(codec), flush=True)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    tmp = Path(tempfile.mkdtemp(prefix="evlcal-bench-"))
    cfg = tmp / "service.json5"
    cfg.write_text(f'{{ mode: "peer", listen: {{ endpoints: ["{endpoint}"] }}, '
                   f'scouting: {{ multicast: {{ enabled: false }} }} }}\n')
    err = open(tmp / "serve.stderr", "wb")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "benchmarks"), os.environ.get("PYTHONPATH", "")]))
    svc = subprocess.Popen([sys.executable, "-m", "evlcal.clients.cli", "serve", "--config", str(cfg),
                            "--store", str(tmp / "s.sqlite"), "--buffer-mb", "4096"]
                           + (["--engine", "bench_ingest:busy_engine"] if args.busy else [])
                           + (["--job-process"] if args.job_process else []),
                           stderr=err, cwd=tmp, env=env)
    import zenoh

    session = None
    results = []
    try:
        deadline = time.monotonic() + 30
        while b"ready" not in (tmp / "serve.stderr").read_bytes():
            if svc.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"service did not start: {(tmp / 'serve.stderr').read_text()}")
            time.sleep(0.05)
        session = zenoh.open(loopback_config(connect=[endpoint]))
        online_note = ""
        if args.busy:
            busy = Rig(session, "busy")
            busy.wait_for_service(20)
            busy.start_calibration(max_iterations=600)
        online = None
        if args.online:
            online = _start_online_replay(session)
        for k, pm in enumerate(float(x) for x in args.packet_ms.split(",")):
            rig = Rig(session, f"bench{k}", packet_events=1 << 20)
            rig.wait_for_service(20)
            rig.send_camera_info(CAMERA)
            r = run_once(rig, ev, scans, pm)
            rig.reset()  # free the service's memory before the next run
            rig.close()
            print(json.dumps(r), flush=True)
            results.append(r)
        latency = None
        if args.latency_seconds > 0:
            rig = Rig(session, "latency", packet_events=1 << 20)
            rig.wait_for_service(20)
            rig.send_camera_info(CAMERA)
            latency = run_latency(rig, ev, scans, min(args.latency_seconds, args.seconds))
            rig.reset()
            rig.close()
            print(json.dumps(latency), flush=True)
        if online is not None:
            on = online.status()["online"]
            online_note = (f"; meanwhile the online rig was at {on['windows_integrated']} windows integrated, "
                           f"{on['published']} estimates published, stage {on['stage']}")
            print(json.dumps({"online": on}), flush=True)
    finally:
        if session is not None:
            session.close()
        svc.send_signal(signal.SIGTERM)
        try:
            svc.wait(15)
        except subprocess.TimeoutExpired:
            svc.kill()
    if args.append:
        stamp = subprocess.run(["date", "-u", "+%Y-%m-%d %H:%M UTC"], capture_output=True, text=True).stdout.strip()
        lines = [f"\n## bench_ingest.py{' --busy' if args.busy else ''}{' --job-process' if args.job_process else ''}"
                 f" — {stamp}\n",
                 f"Machine: {os.cpu_count()} cores, {platform.platform()}, Python {platform.python_version()}; "
                 f"service in its own process, client in another, zenoh peer over tcp/127.0.0.1; "
                 f"{args.seconds:g} s of data at 12 M events/s + 240 k points/s (24 k-point scans at 10 Hz); "
                 f"other engineers' jobs share the 2 cores (1-min load average at the start: {load:.1f})"
                 + "; online refinement on (each bench rig's estimator looks for a static stage in the random data)"
                 + ("; meanwhile the service runs a pure-Python (GIL-holding) calibration job" if args.busy else "")
                 + (online_note if args.online else "")
                 + (" in a child process (--job-process)" if args.job_process else "")
                 + ".\n",
                 "| packet (ms of data) | packets | events/s accepted | points/s | x real time | rejected/dropped |",
                 "|---:|---:|---:|---:|---:|---|"]
        for r in results:
            lines.append(f"| {r['packet_ms']:g} | {r['packets']} | {r['events_per_s'] / 1e6:.1f} M | "
                         f"{r['points_per_s'] / 1e3:.0f} k | {r['realtime_factor']} | "
                         f"{r['rejected'] or 'none'} / {r['dropped'] or 'none'} |")
        if latency:
            lines.append(f"\nReal time (1x, 1 ms packets of 12 k events, scans at 10 Hz), put() -> accepted by the "
                         f"service (includes one status query round trip), {latency['samples']} samples: "
                         f"p50 {latency['p50_ms']} ms, p90 {latency['p90_ms']} ms, p99 {latency['p99_ms']} ms, "
                         f"max {latency['max_ms']} ms; sender at most {latency['max_behind_real_time_ms']} ms "
                         f"behind real time; rejected {latency['rejected'] or 'none'}. (The window -> estimate "
                         f"latency of the online refinement is benchmarks/bench_online.py's.)")
        lines.append(f"\nWire codec alone (one core, 120 k-event packets, checks included): encode "
                     f"{codec['encode_events_per_s'] / 1e6:.0f} M events/s, decode {codec['decode_events_per_s'] / 1e6:.0f} "
                     f"M events/s, scan decode {codec['decode_points_per_s'] / 1e6:.0f} M points/s.")
        with open(ROOT / "benchmarks" / "RESULTS.md", "a") as f:
            f.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

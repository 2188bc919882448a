"""Whole ``evlcal calibrate`` time as a real-time factor (compute time / recording length).

The issue's benchmark: a simulated office, 3 s static + 4 s motion (Livox Avia-like LiDAR),
written as a native file, calibrated through the CLI entry point from the nominal; wall
time and process CPU time of the calibrate call (reading included; CPU of this process plus that of the helper
process, :mod:`evlcal.service.parallel`), the stage timings of the result, and the accuracy
against the simulator's truth.  The goal is a factor <= 1.0 on
2 cores.  The 1-minute load average is printed: on a shared machine it dominates.

    .venv/bin/python benchmarks/bench_calibrate.py [--static 3 --motion 4] [--append] [--timeline]
    .venv/bin/python benchmarks/bench_calibrate.py --repeat 8 [--against REV]

``--repeat N`` runs the benchmark N times, each in a fresh process (as the CLI starts, helper
included), and prints every run and the median (with ``--append`` into RESULTS.md too; not with
``--timeline``): this machine's speed varies so much from minute
to minute that one run says little.  ``--against REV`` interleaves each run with one of git
revision REV of this repository (its ``git archive`` in a temporary directory, imported through
``PYTHONPATH``; the harness is this file for both), and prints the median of the per-pair ratios
of wall time: a change is compared under the same minutes' speed.

Each run also times a fixed single-threaded workload first (the speed probe, a hint of this
machine's speed, which varies from minute to minute).  ``--timeline`` also prints wall-clock spans of the calibrator's
stages (this process) with the CPU that this process and the helper used inside each, and a strip chart of both processes' CPU
use per 0.25 s (sampled from /proc every 20 ms): which one is busy when.  The wrappers and the
sampler cost a few ms.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import io
import json
import os
import platform
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--static", type=float, default=3.0, help="static stage (s)")
    ap.add_argument("--motion", type=float, default=4.0, help="motion stage (s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "evlcal-bench-sim"),
                    help="simulation cache directory")
    ap.add_argument("--append", action="store_true", help="append the result to benchmarks/RESULTS.md")
    ap.add_argument("--timeline", action="store_true", help="print per-stage spans and both processes' CPU over time")
    ap.add_argument("--repeat", type=int, default=1, help="N runs, each in a fresh process, and their median")
    ap.add_argument("--against", metavar="REV", help="interleave the runs with git revision REV of this repository")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # one run's numbers, for --repeat
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error(f"--repeat: must be >= 1, got {args.repeat}")
    if (args.repeat > 1 or args.against) and args.timeline:
        ap.error("--timeline: one run's spans; not with --repeat > 1 or --against")
    if args.repeat > 1 or args.against:
        _series(args)
        return

    from evlcal.clients.cli import main as cli
    from evlcal.clients.robustness import extrinsic_error
    from evlcal.clients.simulate.cache import cached_simulation
    from evlcal.service.io import write_native
    from evlcal.service.parallel import helper_cpu_s

    sim = cached_simulation(args.cache, scene="office", seed=args.seed, static_s=args.static, motion_s=args.motion,
                            lidar="avia")
    t0, t1 = sim.recording.time_range()
    length_s = (t1 - t0) / 1e9
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "office.h5"
        write_native(path, sim.recording)
        out = Path(d) / "result.json"
        tl = _Timeline() if args.timeline else None
        probe_s = _speed_probe()
        load = os.getloadavg()[0]
        c0, w0, h0 = time.process_time(), time.perf_counter(), helper_cpu_s()
        if tl is not None:
            tl.start(w0)
        with contextlib.redirect_stdout(io.StringIO()):
            rc = cli(["calibrate", str(path), "--out", str(out), "--quiet"])
        wall, cpu, cpu_h = time.perf_counter() - w0, time.process_time() - c0, helper_cpu_s() - h0
        if tl is not None:
            tl.stop()
        load_end = os.getloadavg()[0]
        doc = json.loads(out.read_text())
    e = extrinsic_error(doc["T_lidar_camera"], sim.truth.T_lidar_camera)
    tm = doc["diagnostics"]["timings_s"]
    lines = [
        f"office seed {args.seed}, {args.static:g} s static + {args.motion:g} s motion (recording {length_s:.2f} s), "
        f"from the nominal; exit {rc}, status {doc['status']}",
        f"wall {wall:.1f} s -> real-time factor {wall / length_s:.2f}; CPU {cpu + cpu_h:.1f} s = this process "
        f"{cpu:.1f} + helper {cpu_h:.1f} (CPU / length {(cpu + cpu_h) / length_s:.2f}); 1-min load average at the "
        f"start {load:.1f}, at the end {load_end:.1f}; speed probe {probe_s:.2f} s (see _speed_probe)",
        "stages (s, wall): " + ", ".join(f"{k[:-2] if k.endswith('_s') else k} {v:.1f}" for k, v in tm.items())
        + (" (relocalisation is part of estimation)" if "relocalisation_s" in tm else ""),
        "starts run: " + ", ".join(f"{s_['start']} ({s_.get('rounds', '?')} rounds)" for s_ in doc["diagnostics"]["starts"])
        + (f"; skipped: {', '.join(doc['diagnostics']['starts_skipped'])}" if doc["diagnostics"].get("starts_skipped") else ""),
        f"error vs truth: {e[0]:.3f} deg, {100 * e[1]:.2f} cm; ppre {doc['ppre_px']:.3f} px, held out "
        f"{doc['ppre_holdout_px'] if doc['ppre_holdout_px'] is None else round(doc['ppre_holdout_px'], 3)} px; "
        f"{doc['windows_used']} windows",
    ]
    text = "\n".join(lines)
    if args.json:
        import evlcal.service

        print(json.dumps({"wall_s": wall, "cpu_s": cpu + cpu_h, "probe_s": probe_s, "length_s": length_s,
                          "rotation_deg": float(e[0]), "translation_m": float(e[1]), "status": doc["status"],
                          "package": str(Path(evlcal.service.__file__).parent.parent)}))
        return
    print(text)
    if tl is not None:
        print(tl.report())
    if args.append:
        _append_results("one run", text)


def _append_results(what: str, text: str) -> None:
    """Append ``text`` to benchmarks/RESULTS.md under a heading with the date and the machine."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    res = Path(__file__).with_name("RESULTS.md")
    with res.open("a") as f:
        f.write(f"\n## evlcal calibrate, whole (benchmarks/bench_calibrate.py, {what}) — {stamp}; {_machine()}, "
                f"Python {platform.python_version()}\n\n```\n{text}\n```\n")


def _machine() -> str:
    """"N cores, CPU model, M GiB" from /proc (Linux), else what ``platform`` knows."""
    model, mem = platform.processor() or platform.machine(), ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    with contextlib.suppress(OSError, ValueError, IndexError):
        kb = int(Path("/proc/meminfo").read_text().split("MemTotal:", 1)[1].split()[0])
        mem = f", {kb / 2**20:.0f} GiB"
    return f"{os.cpu_count()} cores, {model}{mem}"


def _series(args) -> None:
    """``--repeat`` / ``--against``: the runs, each ``python THIS --json`` in a fresh process, interleaved
    between this checkout and REV's archive (``PYTHONPATH`` to its packages laid out as ``evlcal.*``)."""
    import shutil
    import statistics
    import subprocess
    import sys

    here = Path(__file__).resolve()
    base = [sys.executable, str(here), "--json", "--static", str(args.static), "--motion", str(args.motion),
            "--seed", str(args.seed), "--cache", args.cache]
    trees = [("this checkout", None)]
    tmp = None
    try:
        if args.against:
            tmp = Path(tempfile.mkdtemp(prefix="evlcal-against-"))
            src, pkg = tmp / "src", tmp / "pkg" / "evlcal"
            src.mkdir()
            pkg.mkdir(parents=True)
            root = here.parent.parent
            arch = subprocess.run(["git", "-C", str(root), "archive", args.against], capture_output=True)
            if arch.returncode != 0:
                raise SystemExit(f"--against {args.against!r}: git archive failed: {arch.stderr.decode().strip()}")
            subprocess.run(["tar", "-x", "-C", str(src)], input=arch.stdout, check=True)
            for d in ("service", "factors", "clients"):
                (pkg / d).symlink_to(src / d)
            (pkg / "__init__.py").write_text("")
            trees.append((args.against, str(tmp / "pkg")))
        runs: dict = {name: [] for name, _ in trees}
        lines = []

        def say(line: str) -> None:
            print(line, flush=True)
            lines.append(line)

        for i in range(args.repeat):
            for name, path in trees:
                env = dict(os.environ)
                if path is not None:
                    env["PYTHONPATH"] = path + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
                out = subprocess.run(base, capture_output=True, text=True, env=env, cwd=tempfile.gettempdir())
                if out.returncode != 0 or not out.stdout.strip():
                    raise SystemExit(f"run {i + 1} of {name} failed (exit {out.returncode}):\n{out.stderr[-2000:]}")
                r = json.loads(out.stdout.strip().splitlines()[-1])
                if path is not None and not r["package"].startswith(path):
                    raise SystemExit(f"run of {name} imported evlcal from {r['package']}, not from {path}")
                runs[name].append(r)
                say(f"{i + 1:2d} {name:>14s}: wall {r['wall_s']:.2f} s (factor {r['wall_s'] / r['length_s']:.2f}), "
                    f"CPU {r['cpu_s']:.1f} s, probe {r['probe_s']:.2f} s; error {r['rotation_deg']:.3f} deg / "
                    f"{100 * r['translation_m']:.2f} cm, {r['status']}")
        for name, rs in runs.items():
            w = [r["wall_s"] for r in rs]
            L = rs[0]["length_s"]
            say(f"{name}: {len(w)} runs, wall median {statistics.median(w):.2f} s (factor "
                f"{statistics.median(w) / L:.2f}), range {min(w):.2f}-{max(w):.2f} s, CPU median "
                f"{statistics.median(r['cpu_s'] for r in rs):.1f} s")
        if args.against:
            a, b = runs[trees[0][0]], runs[args.against]
            ratio = statistics.median(x["wall_s"] / y["wall_s"] for x, y in zip(a, b))
            say(f"per-pair wall ratio this checkout / {args.against}: median {ratio:.3f}")
        if args.append:
            _append_results(f"{args.repeat} runs" + (f", interleaved with {args.against}" if args.against else ""),
                            "\n".join(lines))
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


def _speed_probe() -> float:
    """Seconds of a fixed single-threaded workload (a 20 M-step Python loop in a function), run just
    before the calibration.  This machine's speed varies from minute to minute with no load of its
    own; the probe catches only part of it: on 2026-12-14 the same loop at module level (slower: global
    variables) took 1.31-2.15 s in a slow hour, and this one 0.54-0.64 s while the calibration's wall
    time still ranged 7.1-8.6 s.  Compare wall times back to back, with the probe as a hint."""
    t = time.perf_counter()
    s = 0
    for i in range(20_000_000):
        s += i
    return time.perf_counter() - t


class _Timeline:
    """Wall-clock spans of the calibrator's stage functions (wrapped in this process) and both
    processes' CPU time sampled from /proc every ``dt`` s (Linux)."""

    # (module, attribute) of the functions whose calls become spans; "Class.method" for methods
    TARGETS = [("static_stage", "find_static_interval"), ("static_stage", "start_static_edges"),
               ("static_stage", "EdgesJob.result"),
               ("calibrator", "start_motion_stage"), ("calibrator", "finish_motion_stage"),
               ("registration", "StaticMap.__init__"), ("calibrator", "_localise"),
               ("calibrator", "_solve_round"), ("calibrator", "_AssociationShare.__call__"),
               ("calibrator", "_holdout_cost"), ("calibrator", "_dark_side_allowed"),
               ("calibrator", "extrinsic_covariance"), ("calibrator", "_refine"),
               ("calibrator", "_restarts_while_doubtful"), ("motion_stage", "_collect")]

    def __init__(self, dt: float = 0.02):
        import importlib
        import threading

        self.dt, self.spans, self.samples, self._stop = dt, [], [], threading.Event()
        self._depth = 0
        for mod_name, attr in self.TARGETS:
            mod = importlib.import_module(f"evlcal.service.{mod_name}")
            owner, name = mod, attr
            if "." in attr:
                cls, name = attr.split(".")
                owner = getattr(mod, cls)
            setattr(owner, name, self._wrap(getattr(owner, name), attr))

    def _wrap(self, f, label):
        import functools

        @functools.wraps(f)
        def w(*a, **k):
            t0, d = time.perf_counter(), self._depth
            self._depth += 1
            try:
                out = f(*a, **k)
                if label == "start_motion_stage":  # when the helper's contrast maximisation runs end
                    for i, (_ex, fut) in enumerate(getattr(out, "futs", [])):
                        fut.add_done_callback(lambda _f, i=i: self.spans.append(
                            (f"helper CMax run {i + 1} done", time.perf_counter(), time.perf_counter(), 0)))
                return out
            finally:
                self._depth -= 1
                self.spans.append((label, t0, time.perf_counter(), d))
        return w

    @staticmethod
    def _cpu(pid) -> float:
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            return float("nan")

    def _sample(self):
        from evlcal.service import parallel

        while not self._stop.is_set():
            pids = [pid for ex in list(parallel._helpers) for pid in list(getattr(ex, "_processes", None) or {})]
            h = sum(self._cpu(p) for p in pids) if pids else 0.0
            self.samples.append((time.perf_counter(), self._cpu("self"), h))
            self._stop.wait(self.dt)

    def start(self, t0: float) -> None:
        import threading

        self.t0 = t0
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def _cpu_at(self, t):
        import numpy as np

        s = np.array(self.samples)
        ok = np.isfinite(s[:, 2])
        return float(np.interp(t, s[:, 0], s[:, 1])), float(np.interp(t, s[ok, 0], s[ok, 2]))

    def report(self) -> str:
        import numpy as np

        out = ["timeline (s from the call; CPU s of this process / the helper inside each span):"]
        for label, a, b, d in sorted(self.spans, key=lambda x: x[1]):
            (m0, h0), (m1, h1) = self._cpu_at(a), self._cpu_at(b)
            out.append(f"  {'  ' * d}{label:<28s} {a - self.t0:6.2f} - {b - self.t0:6.2f}  wall {b - a:5.2f}  "
                       f"main {m1 - m0:5.2f}  helper {h1 - h0:5.2f}")
        s = np.array(self.samples)
        edges_t = np.arange(self.t0, s[-1, 0] + 0.25, 0.25)
        m = np.interp(edges_t, s[:, 0], s[:, 1])
        ok = np.isfinite(s[:, 2])
        h = np.interp(edges_t, s[ok, 0], s[ok, 2])
        bar = " .:-=+*#%@"
        um = np.clip(np.diff(m) / 0.25, 0, 1)
        uh = np.clip(np.diff(h) / 0.25, 0, 1)
        out.append("CPU use per 0.25 s (' '=idle ... '@'=one full core):")
        for i in range(0, len(um), 40):
            out.append(f"  t={i * 0.25:5.1f}  main   |" + "".join(bar[int(round(u * 9))] for u in um[i:i + 40]) + "|")
            out.append("           helper |" + "".join(bar[int(round(u * 9))] for u in uh[i:i + 40]) + "|")
        tot = edges_t[-1] - edges_t[0]
        out.append(f"  mean use over {tot:.1f} s: main {um.mean():.2f}, helper {uh.mean():.2f} of a core")
        return "\n".join(out)


if __name__ == "__main__":
    main()

"""One `evlcal calibrate --report` run on the simulated office, shared by the test modules of a
session (test_calibrate_cli.py and test_report.py): the start is 2 deg / 10 cm off the truth."""

from __future__ import annotations

import contextlib
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["CliRun", "calibrated_run", "start_near_truth"]

_CACHE: dict = {}


@dataclass
class CliRun:
    rc: int
    out: str
    err: str
    result_path: Path
    report_dir: Path
    truth: np.ndarray
    start: np.ndarray

    @property
    def doc(self) -> dict:
        return json.loads(self.result_path.read_text())


def _rot(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = np.radians(deg)
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def start_near_truth(truth: np.ndarray, deg: float = 2.0, m: float = 0.10, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    X = np.array(truth, float)
    X[:3, :3] = X[:3, :3] @ _rot(rng.normal(size=3), deg)
    d = rng.normal(size=3)
    X[:3, 3] += m * d / np.linalg.norm(d)
    return X


def calibrated_run(sim_office_file, tmp_path_factory) -> CliRun:
    """Run the CLI once per process (the first caller's fixtures are used)."""
    if "run" in _CACHE:
        return _CACHE["run"]
    from evlcal.clients.cli import main
    from evlcal.clients.simulate import Truth

    path, truth_path = sim_office_file
    truth = Truth.load(truth_path).T_lidar_camera
    d = tmp_path_factory.mktemp("calibrate_cli")
    start = start_near_truth(truth)
    init = d / "init.json"
    init.write_text(json.dumps({"T_lidar_camera": start.tolist()}))
    result = d / "out" / "result.json"
    report = d / "report"
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["calibrate", str(path), "--init", str(init), "--out", str(result), "--report", str(report)])
    out, err = out.getvalue(), err.getvalue()
    _CACHE["run"] = CliRun(rc, out, err, result, report, truth, start)
    return _CACHE["run"]

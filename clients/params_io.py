"""Calibration parameters from the command line: ``--params FILE.json`` and ``--param KEY=VALUE``.

``VALUE`` is read as JSON when it parses (``12``, ``0.5``, ``true``, ``[12, 6, 3]``), else as
a string.  Later ``--param`` override the file.  The keys are those of
:class:`evlcal.service.calibrator.CalibrateParams`; they are checked there (unknown or
ill-typed keys raise :class:`~evlcal.service.errors.CalibrationError` naming them).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from evlcal.service.errors import CalibrationError

__all__ = ["add_params_args", "params_from_args"]


def add_params_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", metavar="FILE.json", help="calibration parameters (a JSON object)")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="one calibration parameter, e.g. max_windows=30 (repeatable; overrides --params)")


def params_from_args(args, *, validate: bool = True) -> dict:
    """The parameter dict of ``args.params`` and ``args.param``, checked against CalibrateParams
    unless ``validate`` is False (a remote service checks its own parameters)."""
    from evlcal.service.calibrator import CalibrateParams

    out: dict = {}
    if getattr(args, "params", None):
        path = Path(args.params)
        try:
            doc = json.loads(path.read_text())
        except OSError as exc:
            raise CalibrationError(f"parameter file {path}: {exc.strerror or exc}") from None
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"parameter file {path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
        if not isinstance(doc, dict):
            raise CalibrationError(f"parameter file {path}: expected a JSON object, got {type(doc).__name__}")
        out.update(doc)
    for item in getattr(args, "param", None) or []:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise CalibrationError(f"--param {item!r}: expected KEY=VALUE")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        out[key] = value
    if validate:
        CalibrateParams.from_dict(out)  # check names and types now, before any work
    return out

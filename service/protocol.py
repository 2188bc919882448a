"""JSON control documents of the evlcal service (``docs/service.md``).

Every document the service sends carries ``"schema": "evlcal.<kind>/<version>"``.
This module builds them, parses what clients send (query parameters, camera
info) and validates parameters with messages that name the parameter and the
offending value.  No zenoh here: the node moves the bytes.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Any, Callable

from .camera import CameraModel
from .errors import CameraModelError, EvlcalError, ServiceError
from .recording import LidarInfo

__all__ = [
    "SCHEMA_VERSION", "schema", "Param", "CALIBRATE_PARAMETERS", "RESULT_PARAMETERS", "HISTORY_PARAMETERS",
    "NO_PARAMETERS", "merge_parameters", "params_from_dataclass", "JOB_STATES", "FINISHED_STATES", "validate_params", "parse_query", "error_doc",
    "job_doc", "result_doc", "dumps", "loads", "parse_camera_info", "camera_info_doc", "RIG_ID_RE",
    "check_rig_id", "check_schema",
]

SCHEMA_VERSION = 1
JOB_STATES = ("queued", "running", "done", "failed")
FINISHED_STATES = ("done", "failed")
RIG_ID_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


def schema(kind: str) -> str:
    """The schema tag of a document kind, e.g. ``evlcal.status/1``."""
    return f"evlcal.{kind}/{SCHEMA_VERSION}"


def check_schema(doc: dict, kind: str) -> None:
    """Raise :class:`ServiceError` unless ``doc['schema']`` is this kind (any version <= ours)."""
    tag = doc.get("schema") if isinstance(doc, dict) else None
    m = re.fullmatch(rf"evlcal\.{re.escape(kind)}/(\d+)", str(tag))
    if not m:
        raise ServiceError(f"document field 'schema' = {tag!r}, expected {schema(kind)!r}")
    if int(m.group(1)) > SCHEMA_VERSION:
        raise ServiceError(f"document schema {tag!r} is newer than this client understands ({schema(kind)})")


def check_rig_id(rig: str) -> str:
    """Rig ids are one zenoh key chunk: letters, digits, ``_ . -``; 1..64 characters."""
    if not isinstance(rig, str) or not RIG_ID_RE.match(rig):
        raise ServiceError(f"rig id {rig!r} is not valid (1-64 characters from A-Z a-z 0-9 _ . -)")
    return rig


def dumps(doc: dict) -> bytes:
    return json.dumps(doc, separators=(",", ":"), allow_nan=False, default=_json_default).encode()


def _json_default(o):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def loads(data: bytes | str, what: str = "document") -> Any:
    try:
        return json.loads(data)
    except (ValueError, UnicodeDecodeError) as exc:
        snippet = data[:60] if isinstance(data, (bytes, str)) else data
        raise ServiceError(f"{what} is not valid JSON ({exc}): {snippet!r}") from None


# ---------------------------------------------------------------------------------------------
# parameters
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Param:
    """One query parameter: its type (``int``, ``float``, ``bool``, ``str``, ``list``), default,
    help text and an optional extra check returning an error message or None."""

    type: type
    default: Any = None
    help: str = ""
    check: Callable[[Any], str | None] | None = None


def _positive(v):
    return None if v > 0 else "must be > 0"


def _pose6(v):
    if len(v) != 6 or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in v):
        return "must be 6 numbers [rx, ry, rz, tx, ty, tz] (rad, m)"
    return None


# used when the engine declares no parameters of its own (PARAMETERS, or the default engine's
# CalibrateParams); a parameter that is not given is not passed to the engine
CALIBRATE_PARAMETERS: dict[str, Param] = {
    "t0_ns": Param(int, None, "first timestamp to use (ns); default: the oldest buffered"),
    "t1_ns": Param(int, None, "end of the time range (ns, exclusive); default: the newest buffered"),
    "initial": Param(list, None, "initial T_lidar_camera as [rx, ry, rz, tx, ty, tz] (rad, m)", _pose6),
    "max_iterations": Param(int, None, "outer association iterations", _positive),
    "window_ms": Param(float, None, "motion window length (ms)", _positive),
    "seed": Param(int, None, "random seed of the engine"),
}
RESULT_PARAMETERS: dict[str, Param] = {
    "job": Param(str, None, "job id; default: the latest finished job of the rig"),
}
HISTORY_PARAMETERS: dict[str, Param] = {
    "limit": Param(int, 20, "how many past jobs, newest first", _positive),
}
NO_PARAMETERS: dict[str, Param] = {}

_TYPE_NAMES = {int: "an integer", float: "a number", bool: "a boolean", str: "a string", list: "a list"}


def params_from_dataclass(cls) -> dict[str, Param]:
    """Parameters named and typed after a dataclass's fields and defaults (the engine's
    ``CalibrateParams``): bool/int/float/str as they are, tuples and None defaults as lists.
    Defaults are left to the engine (``None`` here: a parameter not given is not passed)."""
    import dataclasses

    out = {}
    for f in dataclasses.fields(cls):
        d = f.default if f.default is not dataclasses.MISSING else None
        t = next((k for k in (bool, int, float, str) if type(d) is k), list)
        out[f.name] = Param(t, None, f"default {list(d) if isinstance(d, tuple) else d!r} (engine)")
    return out


def merge_parameters(base: dict[str, Param], extra) -> dict[str, Param]:
    """``base`` plus (or overridden by) an engine's parameters: a dict of name -> :class:`Param`
    or ``(type, default, help)`` tuples (so an engine module need not import this one)."""
    out = dict(base)
    if not extra:
        return out
    if not isinstance(extra, dict):
        raise ServiceError(f"engine PARAMETERS must be a dict, got {type(extra).__name__}")
    for name, spec in extra.items():
        if isinstance(spec, tuple):
            spec = Param(*spec)
        if not isinstance(spec, Param) or spec.type not in _TYPE_NAMES:
            raise ServiceError(f"engine parameter {name!r}: {spec!r} is not (type, default, help) with type in "
                               f"int, float, bool, str, list")
        out[name] = spec
    return out


def _coerce(name: str, value: Any, spec: Param, from_text: bool) -> Any:
    t = spec.type
    if from_text and isinstance(value, str):  # selector parameters arrive as text
        try:
            if t is int:
                value = int(value)
            elif t is float:
                value = float(value)
            elif t is bool:
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                value = value.lower() in ("true", "1")
            elif t is list:
                value = json.loads(value)
        except ValueError:
            raise ServiceError(f"parameter {name!r} must be {_TYPE_NAMES[t]}, got {value!r}") from None
    ok = (isinstance(value, t) and not (t in (int, float) and isinstance(value, bool)))
    if t is float and isinstance(value, int) and not isinstance(value, bool):
        value, ok = float(value), True
    if not ok:
        raise ServiceError(f"parameter {name!r} must be {_TYPE_NAMES[t]}, got {value!r} ({type(value).__name__})")
    if t is float and value != value:
        raise ServiceError(f"parameter {name!r} must be a finite number, got {value!r}")
    if spec.check is not None:
        msg = spec.check(value)
        if msg:
            raise ServiceError(f"parameter {name!r} {msg}, got {value!r}")
    return value


def validate_params(given: dict, spec: dict[str, Param], *, from_text: bool = False) -> dict:
    """Check ``given`` against ``spec``: unknown names and ill-typed values raise
    :class:`ServiceError` naming them; returns the parameters with defaults filled in."""
    if not isinstance(given, dict):
        raise ServiceError(f"parameters must be a JSON object, got {type(given).__name__}: {given!r}")
    unknown = sorted(set(given) - set(spec))
    if unknown:
        known = ", ".join(sorted(spec)) or "none"
        raise ServiceError(f"unknown parameter {unknown[0]!r} (known parameters: {known})")
    out = {}
    for name, p in spec.items():
        if name in given and given[name] is not None:
            out[name] = _coerce(name, given[name], p, from_text)
        else:
            out[name] = p.default
    return out


def parse_query(payload: bytes | None, selector_params: str, spec: dict[str, Param]) -> dict:
    """Parameters of a query: the JSON object in its payload and/or ``key=value;...`` selector
    parameters (payload wins on a clash), validated against ``spec``."""
    given: dict = {}
    from_text: set[str] = set()
    if selector_params:
        for part in selector_params.split(";"):
            if not part:
                continue
            k, _, v = part.partition("=")
            given[k] = v
            from_text.add(k)
    if payload:
        body = loads(payload, "query payload")
        if not isinstance(body, dict):
            raise ServiceError(f"query payload must be a JSON object, got {type(body).__name__}: {body!r}")
        for k, v in body.items():
            given[k] = v
            from_text.discard(k)
    text_part = {k: v for k, v in given.items() if k in from_text}
    json_part = {k: v for k, v in given.items() if k not in from_text}
    unknown = sorted(set(given) - set(spec))
    if unknown:
        validate_params({unknown[0]: None}, spec)
    out = validate_params(json_part, spec)
    if text_part:
        typed = validate_params(text_part, spec, from_text=True)
        out.update({k: typed[k] for k in text_part})
    return out


# ---------------------------------------------------------------------------------------------
# documents
# ---------------------------------------------------------------------------------------------
def error_doc(exc: BaseException | str, *, code: str | None = None, rig: str | None = None) -> dict:
    """``evlcal.error/1``: what went wrong, in one line."""
    if isinstance(exc, BaseException):
        message = str(exc)
        code = code or getattr(exc, "reason", None) or (type(exc).__name__ if isinstance(exc, EvlcalError)
                                                        else "internal")
    else:
        message = exc
    return {"schema": schema("error"), "code": code or "error", "message": message, "rig": rig}


def job_doc(job: dict) -> dict:
    """``evlcal.job/1``: a job's state and progress (``progress`` in [0, 1])."""
    return {"schema": schema("job"), **{k: job.get(k) for k in
            ("job_id", "rig", "state", "progress", "message", "params", "created", "started", "finished",
             "error")}}


def result_doc(job: dict) -> dict:
    """``evlcal.job_result/1``: a job and, once done, the engine's result document in ``result``
    (which carries its own ``schema``, ``evlcal.result/1`` for the calibration engine)."""
    return {"schema": schema("job_result"), "job_id": job.get("job_id"), "rig": job.get("rig"),
            "state": job.get("state"), "params": job.get("params"), "created": job.get("created"),
            "finished": job.get("finished"), "error": job.get("error"), "result": job.get("result")}


def camera_info_doc(camera: CameraModel, lidar: LidarInfo | None = None) -> dict:
    """``evlcal.camera_info/1``: what a client publishes on ``<rig>/camera_info``."""
    return {"schema": schema("camera_info"), "camera": camera.to_dict(),
            "lidar": lidar.to_dict() if lidar else None}


def parse_camera_info(payload: bytes) -> tuple[CameraModel, LidarInfo | None]:
    """Parse a camera_info document; a bare camera dict (``width``, ``height``, ``fx`` ...) is
    accepted too.  Raises :class:`ServiceError` naming the problem."""
    doc = loads(payload, "camera_info")
    if not isinstance(doc, dict):
        raise ServiceError(f"camera_info must be a JSON object, got {type(doc).__name__}")
    if "schema" in doc:
        check_schema(doc, "camera_info")
    cam = doc.get("camera", doc if "schema" not in doc else None)
    if not isinstance(cam, dict):
        raise ServiceError(f"camera_info field 'camera' must be an object, got {cam!r}")
    try:
        camera = CameraModel.from_dict(cam)
    except (CameraModelError, TypeError, ValueError) as exc:
        raise ServiceError(f"camera_info: {exc}") from None
    lid = doc.get("lidar")
    lidar = None
    if lid is not None:
        if not isinstance(lid, dict):
            raise ServiceError(f"camera_info field 'lidar' must be an object, got {lid!r}")
        try:
            lidar = LidarInfo.from_dict(lid)
        except (TypeError, ValueError) as exc:
            raise ServiceError(f"camera_info field 'lidar': {exc}") from None
    return camera, lidar

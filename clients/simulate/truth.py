"""Ground truth of a simulated recording, with JSON round trip.

Frames: world = the LiDAR frame during the static stage (so
``T_world_lidar(t) = I`` there and the static cloud is in world coordinates);
``T_world_camera(t) = T_world_lidar(t) @ T_lidar_camera``.  Times are int64 ns
(absolute), angles radians, lengths metres.

``omega_camera`` is the camera (body-frame) angular velocity in rad/s with
``R_wc(t + dt) = R_wc(t) Exp(omega dt)``.  Samples are at ``sample_rate_hz``
(>= 1 kHz); the ``*_at`` methods interpolate (rotation: geodesic, translation
and omega: linear), which is exact to ~1e-6 rad for this motion.

``edges`` are the true 3D edges, (M, 2, 3) in the world frame, cut into pieces
of at most ``edge_piece_m``; per piece:

* ``edge_types``: ``"depth"`` (geometric: occluding contour or crease, see
  ``edge_geometry`` = ``"occlusion"`` | ``"crease"``), ``"reflectivity"``
  (a NIR reflectivity edge the LiDAR sees; ``edge_also_albedo`` tells whether
  the camera sees it too) or ``"albedo"`` (a texture edge only the camera sees;
  ``edge_geometry = "texture"`` for both texture kinds);
* ``edge_visible``: True when unoccluded from both the LiDAR and the camera
  centre during the static stage.

``lidar_first_echo_idx`` / ``lidar_mixed_idx`` index the recording's points
(concatenated order) that are first-echo returns (a farther echo was dropped,
reflectivity reduced) or blend surfaces more than 5 cm apart: they are
deliberately not on one surface.  ``noise`` holds every noise parameter.
"""

from __future__ import annotations

import json
from dataclasses import MISSING, dataclass, field
from pathlib import Path

import numpy as np

from evlcal.service.errors import SimulationError

from .geometry import invert_pose, make_pose, so3_exp, so3_log

__all__ = ["Truth"]

_ARRAYS = {"T_lidar_camera": np.float64, "times_ns": np.int64, "T_world_camera": np.float64,
           "omega_camera": np.float64, "edges": np.float64, "edge_also_albedo": np.bool_,
           "edge_visible": np.bool_, "lidar_first_echo_idx": np.int64, "lidar_mixed_idx": np.int64}


@dataclass
class Truth:
    scene: str
    seed: int
    lidar: str
    T_lidar_camera: np.ndarray
    times_ns: np.ndarray
    T_world_camera: np.ndarray
    omega_camera: np.ndarray
    static_interval_ns: tuple[int, int]
    motion_interval_ns: tuple[int, int]
    edges: np.ndarray
    edge_types: list[str]
    edge_geometry: list[str]
    edge_also_albedo: np.ndarray
    edge_visible: np.ndarray
    lidar_first_echo_idx: np.ndarray
    lidar_mixed_idx: np.ndarray
    camera: dict
    noise: dict
    surfaces: list[dict] = field(default_factory=list)
    trajectory: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    sample_rate_hz: float = 1000.0
    edge_piece_m: float = 0.1

    # ---- interpolation --------------------------------------------------------------
    def _locate(self, t_ns):
        t = np.asarray(t_ns, np.int64)
        ts = self.times_ns
        i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 2)
        a = (t - ts[i]).astype(np.float64) / (ts[i + 1] - ts[i]).astype(np.float64)
        return i, np.clip(a, 0.0, 1.0)

    def T_world_camera_at(self, t_ns) -> np.ndarray:
        """Camera pose(s) at ``t_ns`` (scalar -> (4,4), array (N,) -> (N,4,4))."""
        i, a = self._locate(t_ns)
        T0, T1 = self.T_world_camera[i], self.T_world_camera[i + 1]
        R0, R1 = T0[..., :3, :3], T1[..., :3, :3]
        dR = so3_log(np.swapaxes(R0, -1, -2) @ R1)
        R = R0 @ so3_exp(dR * np.asarray(a)[..., None])
        p = T0[..., :3, 3] + np.asarray(a)[..., None] * (T1[..., :3, 3] - T0[..., :3, 3])
        return make_pose(R, p)

    def T_world_lidar_at(self, t_ns) -> np.ndarray:
        return self.T_world_camera_at(t_ns) @ invert_pose(self.T_lidar_camera)

    def omega_at(self, t_ns) -> np.ndarray:
        """Camera-frame angular velocity (rad/s) at ``t_ns``."""
        i, a = self._locate(t_ns)
        w0, w1 = self.omega_camera[i], self.omega_camera[i + 1]
        return w0 + np.asarray(a)[..., None] * (w1 - w0)

    # ---- serialisation ---------------------------------------------------------------
    def to_dict(self) -> dict:
        d = {}
        for k, v in self.__dict__.items():
            if isinstance(v, np.ndarray):
                d[k] = v.tolist()
            elif isinstance(v, tuple):
                d[k] = [int(x) for x in v]
            else:
                d[k] = v
        d["format"] = "evlcal-sim-truth"
        d["version"] = 1
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), separators=(",", ":"))

    @classmethod
    def from_dict(cls, d: dict) -> "Truth":
        if d.get("format") != "evlcal-sim-truth":
            raise SimulationError(f"not a simulator truth document (format={d.get('format')!r})")
        kw = {}
        for name in cls.__dataclass_fields__:
            if name not in d:
                f = cls.__dataclass_fields__[name]
                if f.default is not MISSING or f.default_factory is not MISSING:
                    continue
                raise SimulationError(f"truth document lacks field {name!r}")
            v = d[name]
            if name in _ARRAYS:
                v = np.asarray(v, dtype=_ARRAYS[name])
            elif name in ("static_interval_ns", "motion_interval_ns"):
                v = (int(v[0]), int(v[1]))
            kw[name] = v
        if "edges" in kw:
            kw["edges"] = kw["edges"].reshape(-1, 2, 3)
            kw["T_world_camera"] = kw["T_world_camera"].reshape(-1, 4, 4)
            kw["omega_camera"] = kw["omega_camera"].reshape(-1, 3)
        return cls(**kw)

    @classmethod
    def from_json(cls, text: str) -> "Truth":
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SimulationError(f"truth JSON does not parse: {exc}") from None
        return cls.from_dict(d)

    def save(self, path) -> Path:
        p = Path(path)
        p.write_text(self.to_json())
        return p

    @classmethod
    def load(cls, path) -> "Truth":
        p = Path(path)
        if not p.exists():
            raise SimulationError(f"{p}: no such truth file")
        return cls.from_json(p.read_text())

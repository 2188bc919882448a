"""Rig motion: a static stage, then smooth hand-held rotation about a pivot near the camera.

World frame = the LiDAR frame during the static stage.  The rig rotates by
``R(t) = Exp(theta(t))`` (a world-frame rotation) about the world point ``P``
(the pivot, a few cm from the camera centre), plus a few mm of smooth pivot drift
``d(t)``:

    T_world_lidar(t) = [ R(t) | P - R(t) P + d(t) ],   T_world_camera = T_world_lidar @ T_lidar_camera.

``theta(t) = w(tau) * sum_j a_j sin(2 pi f_j tau + phi_j)`` with ``tau`` seconds
since motion start and ``w`` a C2 ramp from 0 to 1 over ``ramp_s``, so motion
starts from rest.  The world angular velocity is analytic,
``omega_w = J_l(theta) theta'``, and the camera (body) rate is
``omega_c = R_wc^T omega_w`` so that ``R_wc(t+dt) = R_wc(t) Exp(omega_c dt)``.
Several frequencies per axis make the rotation axis wander.  Times: int64 ns
absolute on input, float seconds internally.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import left_jacobian, make_pose, so3_exp

__all__ = ["Trajectory", "make_trajectory"]


def _ramp(tau: np.ndarray, T: float):
    """C2 smoothstep 0->1 over [0, T] and its derivative."""
    x = np.clip(tau / T, 0.0, 1.0)
    w = x ** 3 * (10 - 15 * x + 6 * x * x)
    dw = np.where((tau > 0) & (tau < T), 30 * x * x * (1 - x) ** 2 / T, 0.0)
    return w, dw


@dataclass
class Trajectory:
    t_motion_ns: int          # absolute start of motion
    amp: np.ndarray           # (3, J) rad, rotation-vector sinusoids per world axis
    freq: np.ndarray          # (3, J) Hz
    phase: np.ndarray         # (3, J) rad
    drift_amp: np.ndarray     # (3, J) m
    drift_freq: np.ndarray    # (3, J) Hz
    drift_phase: np.ndarray   # (3, J)
    pivot_world: np.ndarray   # (3,)
    T_lidar_camera: np.ndarray
    ramp_s: float = 0.4

    def _tau(self, t_ns) -> np.ndarray:
        return (np.asarray(t_ns, np.int64) - np.int64(self.t_motion_ns)).astype(np.float64) * 1e-9

    def theta(self, t_ns):
        """Rotation vector (...,3) and its time derivative (rad, rad/s)."""
        tau = self._tau(t_ns)
        taup = np.maximum(tau, 0.0)[..., None, None]
        arg = 2 * np.pi * self.freq * taup + self.phase
        S = np.sum(self.amp * np.sin(arg), axis=-1)
        dS = np.sum(self.amp * 2 * np.pi * self.freq * np.cos(arg), axis=-1)
        w, dw = _ramp(tau, self.ramp_s)
        th = w[..., None] * S
        dth = dw[..., None] * S + w[..., None] * dS
        return th, dth

    def drift(self, t_ns) -> np.ndarray:
        tau = self._tau(t_ns)
        taup = np.maximum(tau, 0.0)[..., None, None]
        S = np.sum(self.drift_amp * np.sin(2 * np.pi * self.drift_freq * taup + self.drift_phase), axis=-1)
        w, _ = _ramp(tau, self.ramp_s)
        return w[..., None] * S

    def T_world_lidar(self, t_ns) -> np.ndarray:
        th, _ = self.theta(t_ns)
        R = so3_exp(th)
        P = self.pivot_world
        t = P - R @ P + self.drift(t_ns)
        return make_pose(R, t)

    def T_world_camera(self, t_ns) -> np.ndarray:
        return self.T_world_lidar(t_ns) @ self.T_lidar_camera

    def omega_world(self, t_ns) -> np.ndarray:
        th, dth = self.theta(t_ns)
        return (left_jacobian(th) @ dth[..., None])[..., 0]

    def omega_camera(self, t_ns) -> np.ndarray:
        """Camera-frame angular velocity (...,3) rad/s."""
        th, _ = self.theta(t_ns)
        R_wc = so3_exp(th) @ self.T_lidar_camera[:3, :3]
        return (np.swapaxes(R_wc, -1, -2) @ self.omega_world(t_ns)[..., None])[..., 0]

    def params(self) -> dict:
        return {"t_motion_ns": int(self.t_motion_ns), "amp": self.amp.tolist(), "freq": self.freq.tolist(),
                "phase": self.phase.tolist(), "drift_amp": self.drift_amp.tolist(),
                "drift_freq": self.drift_freq.tolist(), "drift_phase": self.drift_phase.tolist(),
                "pivot_world": self.pivot_world.tolist(), "ramp_s": self.ramp_s}


def make_trajectory(rng: np.random.Generator, t_motion_ns: int, motion_s: float, T_lidar_camera: np.ndarray,
                    peak_omega: float = 3.0, pivot_offset_m: tuple[float, float] = (0.03, 0.08),
                    drift_m: float = 0.003, J: int = 3) -> Trajectory:
    """Random smooth hand-held rotation whose peak camera rate is ``peak_omega`` rad/s."""
    freq = rng.uniform(0.4, 2.2, (3, J))
    phase = rng.uniform(0, 2 * np.pi, (3, J))
    amp = rng.uniform(0.3, 1.0, (3, J)) / (2 * np.pi * freq)
    amp *= np.array([[0.5], [1.0], [1.0]])  # less roll (about the optical axis, LiDAR x)
    amp = amp * rng.uniform(0.7, 1.3, (3, 1))
    d = rng.normal(size=3)
    off = d / np.linalg.norm(d) * rng.uniform(*pivot_offset_m)
    pivot = T_lidar_camera[:3, :3] @ off + T_lidar_camera[:3, 3]
    dfreq = rng.uniform(0.3, 1.5, (3, 2))
    tr = Trajectory(int(t_motion_ns), amp, freq, phase, rng.normal(0, drift_m / 2, (3, 2)), dfreq,
                    rng.uniform(0, 2 * np.pi, (3, 2)), pivot, T_lidar_camera)
    if motion_s > 0 and peak_omega > 0:
        ts = t_motion_ns + (np.arange(0.0, motion_s, 1e-3) * 1e9).astype(np.int64)
        for _ in range(3):
            peak = float(np.max(np.linalg.norm(tr.omega_world(ts), axis=1)))
            if peak <= 0:
                break
            tr.amp = tr.amp * (peak_omega / peak)
    return tr

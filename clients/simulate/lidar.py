"""LiDAR simulation: scan patterns, beam footprint, first echo, motion distortion.

LiDAR frame: x forward, y left, z up, metres.  Profiles (:data:`LIDAR_PROFILES`):

* ``avia`` - Livox Avia-like non-repetitive rosette: two counter-rotating Risley
  prisms give ``z(t) = (e^{i w1 t} + e^{i w2 t}) / 2`` (incommensurate rates), scaled
  to a 70.4 x 77.2 deg field of view, 6 emitters with small fixed offsets,
  240 000 points/s, messages every 100 ms;
* ``spinning32`` - Ouster/Velodyne-like 32 beams, uniform elevations -22.5..+22.5 deg,
  1024 columns per turn, 10 Hz (327 680 points/s), one message per turn.

Each point is simulated at its own time: the LiDAR pose ``T_world_lidar(t_i)`` of
the trajectory gives the beam origin and direction (motion distortion), the
beam has a divergence footprint sampled by sub-rays; sub-ray ranges that differ
by more than ``echo_separation_m`` form separate echoes and the sensor reports
the FIRST one: its range, and a reflectivity from the first echo's share of the
energy only, hence REDUCED at occlusion boundaries (the paper's first-echo effect).
Reflectivity = ``150 * nir * cos(incidence)`` (+ noise, 0..255, integer like
Livox's), range noise is Gaussian ``range_sigma_m`` along the beam.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from evlcal.service.errors import SimulationError
from evlcal.service.recording import LidarInfo, LidarPoints

from .geometry import so3_exp
from .scene import Scene

__all__ = ["LidarParams", "LIDAR_PROFILES", "lidar_profile", "simulate_scan", "pattern"]


@dataclass
class LidarParams:
    name: str
    kind: str                       # "solid_state" | "spinning"
    rate_hz: float                  # points per second
    scan_period_s: float            # message period
    fov_deg: tuple[float, float]    # horizontal, vertical
    divergence_deg: float           # full beam divergence (footprint diameter)
    range_sigma_m: float = 0.02
    reflectivity_sigma: float = 2.0
    echo_separation_m: float = 0.3
    min_range_m: float = 0.5
    max_range_m: float = 200.0
    subrays: int = 7
    # avia
    prism_hz: tuple[float, float] = (110.31, -89.69)  # 200 petals/s, each precessing 0.1031 pi: a flower in 0.1 s
    emitters: int = 6
    # spinning
    beams: int = 32
    columns: int = 1024

    def to_dict(self) -> dict:
        d = asdict(self)
        d["fov_deg"] = list(self.fov_deg)
        d["prism_hz"] = list(self.prism_hz)
        return d

    def info(self) -> LidarInfo:
        return LidarInfo(name=self.name, kind=self.kind, deskewable=True, fov_deg=tuple(self.fov_deg))


LIDAR_PROFILES = {
    "avia": LidarParams("livox_avia_sim", "solid_state", 240_000.0, 0.1, (70.4, 77.2), 0.2),
    "spinning32": LidarParams("spinning32_sim", "spinning", 32 * 1024 * 10.0, 0.1, (360.0, 45.0), 0.18),
}


def lidar_profile(name: str, **overrides) -> LidarParams:
    if name not in LIDAR_PROFILES:
        raise SimulationError(f"unknown lidar profile {name!r}; use one of {', '.join(sorted(LIDAR_PROFILES))}")
    d = LIDAR_PROFILES[name].to_dict()
    unknown = sorted(set(overrides) - set(d))
    if unknown:
        raise SimulationError(f"lidar parameter(s) {', '.join(map(repr, unknown))} unknown; "
                              f"known: {', '.join(sorted(d))}")
    d.update(overrides)
    d["fov_deg"] = tuple(d["fov_deg"])
    d["prism_hz"] = tuple(d["prism_hz"])
    return LidarParams(**d)


def pattern(params: LidarParams, t_rel_s: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Unit beam directions (N,3) in the LiDAR frame at times ``t_rel_s`` (s since the start)."""
    if params.kind == "solid_state":
        w1, w2 = 2 * np.pi * params.prism_hz[0], 2 * np.pi * params.prism_hz[1]
        z = 0.5 * (np.exp(1j * w1 * t_rel_s) + np.exp(1j * w2 * t_rel_s))
        e = index % params.emitters
        off = (e - (params.emitters - 1) / 2.0) * np.deg2rad(0.6)
        az = np.deg2rad(params.fov_deg[0] / 2) * z.real + off * 0.3
        el = np.deg2rad(params.fov_deg[1] / 2) * z.imag + off
    else:
        col = index // params.beams
        beam = index % params.beams
        az = -2 * np.pi * (col % params.columns) / params.columns + np.pi  # start behind, turn clockwise
        half = np.deg2rad(params.fov_deg[1] / 2)
        el = -half + 2 * half * beam / (params.beams - 1)
    ce = np.cos(el)
    return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], axis=1)


def _footprint(params: LidarParams):
    """Sub-ray offsets (K,2) in radians and weights (K,) of a Gaussian beam."""
    r = np.deg2rad(params.divergence_deg) / 2
    k = max(int(params.subrays), 1)
    if k == 1:
        return np.zeros((1, 2)), np.ones(1)
    ang = np.linspace(0, 2 * np.pi, k - 1, endpoint=False)
    off = np.concatenate([[[0.0, 0.0]], 0.6 * r * np.stack([np.cos(ang), np.sin(ang)], 1)])
    w = np.concatenate([[1.0], np.full(k - 1, np.exp(-2 * 0.6 ** 2))])
    return off, w / w.sum()


def simulate_scan(params: LidarParams, scene: Scene, textures, traj, t_ns: np.ndarray, index: np.ndarray,
                  t_start_ns: int, rng: np.random.Generator, scan_id: int):
    """Points of one message.  Returns (LidarPoints, flags) with flags bit 1 = first echo (a farther
    echo was dropped), bit 2 = mixed (the reported echo blends two surfaces > 5 cm apart)."""
    from .textures import sample_level

    t_rel = (t_ns - t_start_ns).astype(np.float64) * 1e-9
    d_l = pattern(params, t_rel, index)
    n = d_l.shape[0]
    # per-point rig pose (motion distortion)
    th, _ = traj.theta(t_ns)
    moving = np.any(th != 0, axis=1)
    R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    if moving.any():
        R[moving] = so3_exp(th[moving])
    P = traj.pivot_world
    origin = P - R @ P + traj.drift(t_ns)
    # sub-rays around the beam direction (lidar frame)
    off, w = _footprint(params)
    K = off.shape[0]
    helper = np.where(np.abs(d_l[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(d_l, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(d_l, e1)
    sub = d_l[:, None, :] + off[None, :, 0, None] * e1[:, None, :] + off[None, :, 1, None] * e2[:, None, :]
    sub /= np.linalg.norm(sub, axis=2, keepdims=True)
    sub_w = np.einsum("nij,nkj->nki", R, sub)  # (n, K, 3) world directions
    d_w = sub_w[:, 0]
    quads = scene.cull(origin, d_w, slack_rad=np.deg2rad(params.divergence_deg))
    # central beams against all candidate quads; footprints that may straddle a border get a full cast
    margin = np.tan(np.deg2rad(params.divergence_deg) / 2) * 1.5 + 1e-4
    tc, kc, _, _, amb = scene.cast(origin, d_w, quads=quads, margin_per_m=margin)
    t_hit = np.full((n, K), np.inf)
    q_hit = np.full((n, K), -1, np.int32)
    s_hit = np.zeros((n, K))
    r_hit = np.zeros((n, K))
    easy = ~amb & (kc >= 0)
    if easy.any():
        k = kc[easy]
        N_, U_, V_, O_ = scene.N[k], scene.U[k], scene.V[k], scene.O[k]
        co = origin[easy] - O_
        dd = sub_w[easy]
        dn = np.einsum("mkj,mj->mk", dd, N_)
        tt = -np.einsum("mj,mj->m", co, N_)[:, None] / dn
        t_hit[easy] = tt
        q_hit[easy] = k[:, None]
        s_hit[easy] = np.einsum("mj,mj->m", co, U_)[:, None] + tt * np.einsum("mkj,mj->mk", dd, U_)
        r_hit[easy] = np.einsum("mj,mj->m", co, V_)[:, None] + tt * np.einsum("mkj,mj->mk", dd, V_)
    hard = np.flatnonzero(~easy)
    if hard.size:
        th, qh, sh, rh = scene.cast(np.repeat(origin[hard], K, axis=0), sub_w[hard].reshape(-1, 3), quads=quads)
        t_hit[hard], q_hit[hard] = th.reshape(-1, K), qh.reshape(-1, K)
        s_hit[hard], r_hit[hard] = sh.reshape(-1, K), rh.reshape(-1, K)
    s_hit, r_hit = s_hit.ravel(), r_hit.ravel()
    sub_w = sub_w.reshape(-1, 3)
    # reflectivity per sub-ray: nir * cos(incidence)
    nir = np.zeros(n * K)
    qf = q_hit.ravel()
    for k in np.unique(qf[qf >= 0]):
        sel = np.flatnonzero(qf == k)
        nir[sel] = sample_level(textures[k].nir, textures[k].texel, 0, s_hit[sel], r_hit[sel])
    cos = np.zeros(n * K)
    hitm = qf >= 0
    cos[hitm] = np.abs(np.einsum("ij,ij->i", sub_w[hitm], scene.N[qf[hitm]]))
    rho = (nir * cos).reshape(n, K)
    valid = np.isfinite(t_hit)
    tmin = np.min(np.where(valid, t_hit, np.inf), axis=1)
    ok = np.isfinite(tmin) & (tmin >= params.min_range_m) & (tmin <= params.max_range_m)
    near = valid & (t_hit < tmin[:, None] + params.echo_separation_m)
    wn = near * w
    wsum = wn.sum(axis=1)
    rng_m = np.where(ok, (wn * np.where(near, t_hit, 0)).sum(axis=1) / np.maximum(wsum, 1e-12), np.nan)
    refl = 150.0 * (wn * rho).sum(axis=1)  # energy share of the first echo only (weights sum to 1)
    first_echo = ok & ((valid & ~near).any(axis=1))
    spread = np.max(np.where(near, t_hit, -np.inf), axis=1) - tmin
    q_first = q_hit[np.arange(n), np.argmin(np.where(valid, t_hit, np.inf), axis=1)]
    several = (near & (q_hit != q_first[:, None])).any(axis=1)
    mixed = ok & several & (spread > 0.05)  # a grazing footprint on ONE plane is not mixed
    # noise
    rng_m = rng_m + rng.normal(0.0, params.range_sigma_m, n)
    refl = np.clip(np.round(refl + rng.normal(0.0, params.reflectivity_sigma, n)), 0, 255)
    keep = ok & np.isfinite(rng_m)
    xyz = (d_l * rng_m[:, None])[keep]
    flags = (first_echo.astype(np.uint8) | (mixed.astype(np.uint8) << 1))[keep]
    pts = LidarPoints(xyz.astype(np.float32), refl[keep].astype(np.float32), t_ns[keep], scan_id)
    return pts, flags


def scan_times(params: LidarParams, t_start_ns: int, t_end_ns: int):
    """Per-message (t_ns, index) arrays of the points fired in ``[t_start, t_end)``."""
    period = int(round(params.scan_period_s * 1e9))
    dt = 1e9 / params.rate_hz
    out = []
    s = 0
    t0 = t_start_ns
    while t0 < t_end_ns:
        t1 = min(t0 + period, t_end_ns)
        i0 = int(np.ceil((t0 - t_start_ns) / dt))
        i1 = int(np.ceil((t1 - t_start_ns) / dt))
        idx = np.arange(i0, i1, dtype=np.int64)
        if params.kind == "spinning":
            # all beams of a column fire together
            col = idx // params.beams
            tt = t_start_ns + np.round(col * params.beams * dt).astype(np.int64)
        else:
            tt = t_start_ns + np.round(idx * dt).astype(np.int64)
        out.append((s, t0, tt, idx))
        s += 1
        t0 = t1
    return out

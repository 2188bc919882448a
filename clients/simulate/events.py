"""ESIM-style event generation from successive renders, plus DVS noise.

Per pixel the sensor keeps a reference log intensity ``ref``.  Between two
renders ``(t0, L0)`` and ``(t1, L1)`` the log intensity is taken as linear in
time; every crossing of ``ref + k C+`` (ON) or ``ref - k C-`` (OFF) is an event
whose timestamp is interpolated linearly inside ``[t0, t1]``.  Contrast
thresholds differ per pixel (normal spread, fixed for the sensor).  A
refractory period drops crossings closer than ``refractory_s`` to the pixel's
previous event.  Timestamps are quantised to the DAVIS clock (1 us).

Noise (independent of the scene): background activity at a per-pixel rate
(log-normal spread around ``bg_rate_hz``), and a few hot pixels firing at
``hot_rate_hz``.  Its expected total rate is :attr:`EventSensor.noise_rate_hz`.
``log(I + dark)`` is the photoreceptor response (``dark`` limits the contrast
in the dark, as in a real DVS).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from evlcal.service.recording import EventArray

__all__ = ["EventParams", "EventSensor"]


@dataclass
class EventParams:
    C_on: float = 0.25            # mean ON threshold (log intensity)
    C_off: float = 0.25           # mean OFF threshold
    C_sigma: float = 0.03         # per-pixel threshold spread (std)
    C_min: float = 0.08
    refractory_s: float = 1e-4
    bg_rate_hz: float = 0.1       # mean background-activity rate per pixel
    bg_rate_spread: float = 0.5   # std of log rate
    bg_on_fraction: float = 0.6   # leak noise is mostly ON
    hot_pixels: int = 12
    hot_rate_hz: float = 300.0
    dark: float = 0.02            # photoreceptor dark offset in image units
    timestamp_resolution_ns: int = 1000

    def to_dict(self) -> dict:
        return asdict(self)


class EventSensor:
    """The per-pixel state of a DVS sensor of ``width x height`` pixels."""

    def __init__(self, width: int, height: int, params: EventParams, rng: np.random.Generator):
        self.W, self.H = int(width), int(height)
        self.p = params
        self.rng = rng
        n = self.W * self.H
        self.C_on = np.maximum(rng.normal(params.C_on, params.C_sigma, n), params.C_min).astype(np.float64)
        self.C_off = np.maximum(rng.normal(params.C_off, params.C_sigma, n), params.C_min).astype(np.float64)
        rate = params.bg_rate_hz * np.exp(rng.normal(0.0, params.bg_rate_spread, n) - 0.5 * params.bg_rate_spread ** 2)
        self.hot = rng.choice(n, size=params.hot_pixels, replace=False) if params.hot_pixels else np.empty(0, np.int64)
        self.bg_rate = rate
        self.bg_total = float(rate.sum())
        self.bg_cdf = np.cumsum(rate) / rate.sum() if rate.sum() > 0 else None
        self.ref: np.ndarray | None = None
        self.last_t = np.full(n, -(10 ** 18), np.int64)
        self.C_min_pix = np.minimum(self.C_on, self.C_off)
        self.renders = 0
        self.max_crossings: list[float] = []
        self.crossings_p999: list[float] = []

    @property
    def noise_rate_hz(self) -> float:
        """Expected noise events per second over the whole sensor."""
        return float(self.bg_rate.sum() + len(self.hot) * self.p.hot_rate_hz)

    def log_intensity(self, img: np.ndarray) -> np.ndarray:
        return np.log(img.astype(np.float64).ravel() + self.p.dark)

    def reset(self, img: np.ndarray) -> np.ndarray:
        """Start from a render: references sit at a random phase below one threshold."""
        L = self.log_intensity(img)
        u = self.rng.uniform(-0.5, 0.5, L.size)
        self.ref = L + u * np.minimum(self.C_on, self.C_off)
        return L

    def step(self, L0: np.ndarray, L1: np.ndarray, t0: int, t1: int) -> EventArray:
        """Events between renders at ``t0`` and ``t1`` (int ns), sorted, noise included."""
        ref = self.ref
        dt = float(t1 - t0)
        d = L1 - ref
        if self.renders % 8 == 0:  # sampled statistics of the ESIM step-size criterion
            x = np.abs(L1 - L0) / self.C_min_pix
            self.crossings_p999.append(float(np.partition(x, x.size - 1 - x.size // 1000)[x.size - 1 - x.size // 1000]))
            self.max_crossings.append(float(x.max()))
        parts = []
        for sign, C in ((1, self.C_on), (-1, self.C_off)):
            pix = np.flatnonzero(d >= C) if sign > 0 else np.flatnonzero(d <= -C)
            if not pix.size:
                continue
            cnt = np.floor(np.abs(d[pix]) / C[pix]).astype(np.int64)
            rep = np.repeat(pix, cnt)
            # k = 1..cnt within each pixel
            starts = np.cumsum(cnt) - cnt
            k = np.arange(rep.size) - np.repeat(starts, cnt) + 1
            l0 = L0[pix]
            slope = L1[pix] - l0
            level = ref[rep] + sign * k * C[rep]
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = np.where(np.abs(slope) > 1e-12, 1.0 / slope, 0.0)
            frac = np.where(np.repeat(inv, cnt) != 0, (level - np.repeat(l0, cnt)) * np.repeat(inv, cnt), 1.0)
            tt = np.clip(frac, 0.0, 1.0) * dt  # ns after t0 (float64 cannot hold absolute ns exactly)
            ref[pix] += sign * cnt * C[pix]
            keep = self._refractory(t0, pix, cnt, starts, rep, k, tt, C[pix] * np.abs(inv) * dt)
            parts.append((rep[keep], tt[keep], np.full(int(keep.sum()), sign, np.int8)))
        events = self._assemble(parts, t0, t1)
        self.renders += 1
        return events

    def _refractory(self, t0: int, pix, cnt, starts, rep, k, tt, spacing) -> np.ndarray:
        """Keep-mask of the crossings of one polarity against the refractory period.

        Crossings of a pixel inside one render step are evenly spaced (``spacing`` ns,
        linear interpolation), so the greedy rule "keep the first crossing at least
        ``tau`` after the last kept one" keeps crossing ``j0`` and then every ``m``-th,
        ``m = ceil(tau / spacing)``.  Updates the per-pixel time of the last event.
        """
        tau = self.p.refractory_s * 1e9
        if tau <= 0:
            self.last_t[pix] = np.maximum(self.last_t[pix], t0 + tt[starts + cnt - 1].astype(np.int64))
            return np.ones(rep.size, bool)
        ok = tt >= (self.last_t[rep] - t0).astype(np.float64) + tau
        big = np.int64(1) << 40
        j0 = np.minimum.reduceat(np.where(ok, k, big), starts)
        m = np.maximum(np.ceil(tau / np.maximum(spacing, 1e-3)), 1).astype(np.int64)
        m = np.minimum(m, big)
        keep = ok & ((k - j0[np.repeat(np.arange(pix.size), cnt)]) % np.repeat(m, cnt) == 0)
        last = np.maximum.reduceat(np.where(keep, tt, -1e30), starts)
        has = last > -1e29
        self.last_t[pix[has]] = t0 + last[has].astype(np.int64)
        return keep

    def noise(self, t0: int, t1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Background and hot-pixel noise in ``[t0, t1)``: (pixel, ns after t0 (float), polarity)."""
        dt = (t1 - t0) * 1e-9
        rng = self.rng
        out_p, out_t, out_s = [], [], []
        if self.bg_cdf is not None:
            nb = rng.poisson(self.bg_total * dt)
            if nb:
                pix = np.minimum(np.searchsorted(self.bg_cdf, rng.uniform(size=nb)), self.bg_cdf.size - 1)
                out_p.append(pix)
                out_t.append(rng.uniform(size=nb) * (t1 - t0))
                out_s.append(np.where(rng.uniform(size=nb) < self.p.bg_on_fraction, 1, -1).astype(np.int8))
        if self.hot.size:
            nh = rng.poisson(self.p.hot_rate_hz * dt, self.hot.size)
            if nh.sum():
                pix = np.repeat(self.hot, nh)
                out_p.append(pix)
                out_t.append(rng.uniform(size=pix.size) * (t1 - t0))
                out_s.append(np.where(rng.uniform(size=pix.size) < 0.5, 1, -1).astype(np.int8))
        if not out_p:
            return np.empty(0, np.int64), np.empty(0), np.empty(0, np.int8)
        return np.concatenate(out_p), np.concatenate(out_t), np.concatenate(out_s)

    def _assemble(self, parts, t0: int, t1: int) -> EventArray:
        if parts:
            pix = np.concatenate([p[0] for p in parts])
            tt = np.concatenate([p[1] for p in parts])
            pol = np.concatenate([p[2] for p in parts])
        else:
            pix, tt, pol = np.empty(0, np.int64), np.empty(0), np.empty(0, np.int8)
        npix, nt, npol = self.noise(t0, t1)
        pix = np.concatenate([pix, npix])
        tt = np.concatenate([tt, nt])
        pol = np.concatenate([pol, npol])
        res = self.p.timestamp_resolution_ns
        rel = (np.floor(tt / res) * res).astype(np.int64) if res > 1 else tt.astype(np.int64)
        ti = np.clip(t0 + rel, t0, t1)
        order = np.argsort(ti, kind="stable")
        pix, ti, pol = pix[order], ti[order], pol[order]
        return EventArray((pix % self.W).astype(np.uint16), (pix // self.W).astype(np.uint16), ti, pol)

    def noise_only(self, t0: int, t1: int) -> EventArray:
        return self._assemble([], t0, t1)

    def stats(self) -> dict:
        """Sampled per-render threshold crossings |L1 - L0| / C (99.9th percentile over pixels, and max)."""
        mc = np.asarray(self.max_crossings) if self.max_crossings else np.zeros(1)
        pc = np.asarray(self.crossings_p999) if self.crossings_p999 else np.zeros(1)
        return {"renders": int(self.renders),
                "crossings_per_render_p999_median": float(np.median(pc)),
                "crossings_per_render_p999_p99": float(np.percentile(pc, 99)),
                "crossings_per_render_max_median": float(np.median(mc)),
                "crossings_per_render_max": float(mc.max())}

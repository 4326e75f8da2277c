"""Wind: a steady mean wind plus Dryden turbulence (MIL-F-8785C low-altitude form), seeded.

Steady wind: ``mean_speed_m_s`` from ``direction_from_rad`` (meteorological: the direction
the wind comes FROM, clockwise from north; 0 = from the north, blowing south). No shear:
the same mean wind at every height.

Gusts (spec §3), with h the height above ground in ft, clamped to
[``min_altitude_ft``, 1000 ft] (the low-altitude model is not defined at h → 0, where
L_w = h → 0), and W20 the wind speed at 20 ft (the mean wind speed unless given):

    σ_w = 0.1 W20,   σ_u = σ_v = σ_w / (0.177 + 0.000823 h)^0.4
    L_w = h,         L_u = L_v = h / (0.177 + 0.000823 h)^1.2

u (longitudinal, along the mean wind), v (lateral, to its right) and w (vertical, down)
come from the shaping filters H_u = σ_u√(2L_u/πV)/(1 + T_u s) and
H_{v,w} = σ√(L/πV)(1 + √3 T s)/(1 + T s)², T = L/V, driven by white noise. They are
discretised EXACTLY for whatever interval passes between updates: each filter runs on
a state normalised to unit stationary variance (output = σ · normalised output), with
the transition matrix Φ = e^{AΔt} in closed form and the process-noise covariance
Q = P∞ − Φ P∞ Φᵀ (exact for a linear time-invariant filter over Δt). The autocorrelations
are then exactly Dryden's: R_u(τ) = σ_u² e^{−τ/T_u}, R_{v,w}(τ) = σ² (1 − τ/2T) e^{−τ/T}.
Because the states are normalised, a change of height or airspeed changes σ and T
without upsetting the stationary variance.

V is the vehicle's airspeed as the caller gives it (|v − wind| of the previous step),
floored at ``min_airspeed_m_s`` (frozen turbulence is undefined at V = 0). The gust is
updated at ``update_rate_hz`` (default 100 Hz, far above the gust bandwidth V/L of a
few rad/s) and held between updates.

One implementation (issue 21): :func:`gust_update` advances the filters of N vehicles in a
plain scalar loop, compiled by numba (companion.jit), the random numbers drawn per vehicle in
Python into a block (sim_bridge.normals) that the kernel reads. :class:`DrydenGust` and
:class:`Wind` (one vehicle) and :class:`BatchedWind` (the batched simulator) own its arrays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from companion import jit
from companion.config import Field, Schema
from companion.frames import Vec3

from .normals import NormalBlocks

FT_PER_M = 1.0 / 0.3048
M_PER_FT = 0.3048
_SQRT3 = math.sqrt(3.0)

WIND_SCHEMA = Schema({
    "mean_speed_m_s": Field("float", default=0.0, min=0.0, max=40.0, doc="steady wind speed"),
    "direction_from_deg": Field("float", default=0.0, min=0.0, max=360.0,
                                doc="where the wind comes from, clockwise from north"),
    "gusts": Field("bool", default=False, doc="Dryden turbulence on top of the mean wind"),
    "w20_m_s": Field("float", default=None, min=0.0, max=40.0,
                     doc="wind speed at 20 ft for the gust intensities; default mean_speed_m_s"),
    "min_airspeed_m_s": Field("float", default=1.0, min=0.1, max=50.0, doc="floor of V in the gust filters"),
    "min_altitude_ft": Field("float", default=10.0, min=1.0, max=1000.0, doc="floor of h in the gust model"),
    "update_rate_hz": Field("float", default=100.0, min=1.0, max=10000.0, doc="gust update rate"),
})


@jit.njit_cached(inline="always")
def dryden_intensities(h_ft: float, w20: float) -> tuple[float, float, float]:
    """(σ_u, σ_v, σ_w), same units as ``w20``; h in ft (not clamped here)."""
    sw = 0.1 * w20
    su = sw / (0.177 + 0.000823 * h_ft) ** 0.4
    return su, su, sw


@jit.njit_cached(inline="always")
def dryden_scales_ft(h_ft: float) -> tuple[float, float, float]:
    """(L_u, L_v, L_w) in ft; h in ft (not clamped here)."""
    lu = h_ft / (0.177 + 0.000823 * h_ft) ** 1.2
    return lu, lu, h_ft


# Normalised 2nd-order filter: y1' = (n − y1)/T, y2' = (y1 − y2)/T, out = √3 y1 + (1 − √3) y2,
# white-noise intensity T: P∞ = [[1/2, 1/4], [1/4, 1/4]] and var(out) = 1 for every T.
_P11, _P12, _P22 = 0.5, 0.25, 0.25

# the kernels' arrays, one column per vehicle
# G (5, N): the normalised filter states x_u, x_v (2), x_w (2)
# WP (WP_ROWS, N): the parameters; HV (2, N): height above ground [m] and airspeed [m/s]
WP_W20, WP_MIN_ALT_FT, WP_MIN_V, WP_XW, WP_YW, WP_MEAN, WP_GUSTY = 0, 1, 2, 3, 5, 7, 9
WP_ROWS = 10
# OUT (12, N): the wind (NED) = mean + gust in the mean-wind axes; the gust (u, v, w) in
# those axes; the intensities σ and the scales L [m] of the last update
OUT_WIND, OUT_UVW, OUT_SIGMA, OUT_SCALE = 0, 3, 6, 9


@jit.njit_cached()
def gust_start(G, WP, buf, idx):
    """Each gusty vehicle's filters drawn from their stationary distribution (no transient):
    x_u, then x_v and x_w (2 numbers each, through the Cholesky factor of P∞)."""
    l11 = math.sqrt(_P11)
    l21 = _P12 / l11
    l22 = math.sqrt(_P22 - l21 * l21)
    for i in range(G.shape[1]):
        if WP[WP_GUSTY, i] == 0.0:
            continue
        k = idx[i]
        G[0, i] = buf[i, k]
        a, b = buf[i, k + 1], buf[i, k + 2]
        G[1, i], G[2, i] = l11 * a, l21 * a + l22 * b
        a, b = buf[i, k + 3], buf[i, k + 4]
        G[3, i], G[4, i] = l11 * a, l21 * a + l22 * b
        idx[i] = k + 5


@jit.njit_cached(inline="always")
def _step2(x0, x1, tau, a, b):
    """Exact transition of the normalised 2nd-order filter over Δt = τ T, plus its noise."""
    e = math.exp(-tau)
    e2 = e * e
    n0 = e * x0
    n1 = e * (tau * x0 + x1)
    q11 = -_P11 * math.expm1(-2.0 * tau)
    q12 = _P12 - e2 * (tau * _P11 + _P12)
    q22 = _P22 - e2 * (tau * tau * _P11 + 2.0 * tau * _P12 + _P22)
    # (written as Python's max(q, 0.0) decides: 0.0 only where 0.0 > q)
    l11 = math.sqrt(0.0 if 0.0 > q11 else q11)
    l21 = q12 / l11 if l11 > 0.0 else 0.0
    r = q22 - l21 * l21
    l22 = math.sqrt(0.0 if 0.0 > r else r)
    return n0 + l11 * a, n1 + (l21 * a + l22 * b)


@jit.njit_cached()
def gust_update(G, WP, dt_s, HV, buf, idx, OUT):
    """Advance every gusty vehicle's filters by ``dt_s`` (none if 0) at its height and
    airspeed (HV), 5 normals each from ``buf``; OUT gets the gust and the wind."""
    for i in range(G.shape[1]):
        if WP[WP_GUSTY, i] == 0.0:
            continue
        h_ft = HV[0, i] * FT_PER_M
        lo = WP[WP_MIN_ALT_FT, i]
        h_ft = h_ft if h_ft > lo else lo
        h_ft = h_ft if h_ft < 1000.0 else 1000.0
        v = HV[1, i]
        if not math.isfinite(v):
            v = 0.0
        v = v if v > WP[WP_MIN_V, i] else WP[WP_MIN_V, i]
        su, sv, sw = dryden_intensities(h_ft, WP[WP_W20, i])
        lu, lv, lw = dryden_scales_ft(h_ft)
        lu, lv, lw = lu * M_PER_FT, lv * M_PER_FT, lw * M_PER_FT
        if dt_s > 0.0:
            k = idx[i]
            a = math.exp(-v * dt_s / lu)
            G[0, i] = a * G[0, i] + math.sqrt(-math.expm1(-2.0 * v * dt_s / lu)) * buf[i, k]
            G[1, i], G[2, i] = _step2(G[1, i], G[2, i], v * dt_s / lv, buf[i, k + 1], buf[i, k + 2])
            G[3, i], G[4, i] = _step2(G[3, i], G[4, i], v * dt_s / lw, buf[i, k + 3], buf[i, k + 4])
            idx[i] = k + 5
        gu = su * G[0, i]
        gv = sv * (_SQRT3 * G[1, i] + (1.0 - _SQRT3) * G[2, i])
        gw = sw * (_SQRT3 * G[3, i] + (1.0 - _SQRT3) * G[4, i])
        OUT[OUT_UVW, i], OUT[OUT_UVW + 1, i], OUT[OUT_UVW + 2, i] = gu, gv, gw
        OUT[OUT_SIGMA, i], OUT[OUT_SIGMA + 1, i], OUT[OUT_SIGMA + 2, i] = su, sv, sw
        OUT[OUT_SCALE, i], OUT[OUT_SCALE + 1, i], OUT[OUT_SCALE + 2, i] = lu, lv, lw
        OUT[OUT_WIND, i] = WP[WP_MEAN, i] + gu * WP[WP_XW, i] + gv * WP[WP_YW, i]
        OUT[OUT_WIND + 1, i] = WP[WP_MEAN + 1, i] + gu * WP[WP_XW + 1, i] + gv * WP[WP_YW + 1, i]
        OUT[OUT_WIND + 2, i] = gw


def _wind_column(mean_speed_m_s: float, direction_from_rad: float, gusts: bool, w20_m_s: float | None,
                 min_airspeed_m_s: float, min_altitude_ft: float) -> np.ndarray:
    """One vehicle's column of WP: the mean wind and its axes, x_w along the flow (towards),
    y_w to its right, z_w down; the gusts' settings."""
    c = np.zeros(WP_ROWS)
    chi = direction_from_rad + math.pi
    c[WP_XW:WP_XW + 2] = math.cos(chi), math.sin(chi)
    c[WP_YW:WP_YW + 2] = -math.sin(chi), math.cos(chi)
    u = float(mean_speed_m_s)
    c[WP_MEAN:WP_MEAN + 2] = u * c[WP_XW], u * c[WP_XW + 1]
    c[WP_GUSTY] = 1.0 if gusts else 0.0
    c[WP_W20] = u if w20_m_s is None else float(w20_m_s)
    c[WP_MIN_V], c[WP_MIN_ALT_FT] = min_airspeed_m_s, min_altitude_ft
    return c


class DrydenGust:
    """Three Dryden gust components (u, v, w) in the mean-wind axes, m/s (one vehicle: the
    owner of :func:`gust_update`'s arrays)."""

    #: normals drawn per block (what the interpreted code drew: the same numbers either way)
    BLOCK = 3 * 4096

    def __init__(self, w20_m_s: float, rng: np.random.Generator, min_altitude_ft: float = 10.0,
                 min_airspeed_m_s: float = 1.0, backend: str | None = None, *, _column: np.ndarray | None = None):
        if not (math.isfinite(w20_m_s) and w20_m_s >= 0.0):
            raise ValueError(f"w20_m_s must be finite and >= 0, got {w20_m_s!r}")
        self.w20_m_s = float(w20_m_s)
        self.min_altitude_ft = float(min_altitude_ft)
        self.min_airspeed_m_s = float(min_airspeed_m_s)
        if _column is None:      # alone: no mean wind, the axes those of the world
            _column = _wind_column(0.0, -math.pi, True, w20_m_s, min_airspeed_m_s, min_altitude_ft)
        self._WP = _column[:, None].copy()
        self._update = jit.select(gust_update, backend)
        self._noise = NormalBlocks([rng], self.BLOCK)
        self._G = np.zeros((5, 1))
        self._HV = np.zeros((2, 1))
        self._hv = self._HV[:, 0]
        self._OUT = np.zeros((12, 1))
        jit.select(gust_start, backend)(self._G, self._WP, self._noise.buf, self._noise.idx)
        self.uvw_m_s: Vec3 = (0.0, 0.0, 0.0)
        self.sigma_m_s: Vec3 = (0.0, 0.0, 0.0)
        self.scale_m: Vec3 = (0.0, 0.0, 0.0)
        #: the mean wind plus the gust (NED) after the last update (what Wind returns)
        self.wind_ned_m_s: Vec3 = (0.0, 0.0, 0.0)

    def update(self, dt_s: float, height_m: float, airspeed_m_s: float) -> Vec3:
        """Advance the filters by ``dt_s`` at ``height_m`` above ground and airspeed V."""
        self._hv[0] = height_m
        self._hv[1] = airspeed_m_s
        noise = self._noise
        noise.ensure(5)
        self._update(self._G, self._WP, float(dt_s), self._HV, noise.buf, noise.idx, self._OUT)
        o = self._OUT[:, 0].tolist()
        self.wind_ned_m_s = (o[0], o[1], o[2])
        self.uvw_m_s = (o[3], o[4], o[5])
        self.sigma_m_s = (o[6], o[7], o[8])
        self.scale_m = (o[9], o[10], o[11])
        return self.uvw_m_s


class Wind:
    """Steady wind + optional Dryden gusts; ``sample()`` gives the wind velocity in NED."""

    def __init__(self, mean_speed_m_s: float, direction_from_rad: float, gusts: bool,
                 rng: np.random.Generator | None, dt_s: float, w20_m_s: float | None = None,
                 min_airspeed_m_s: float = 1.0, min_altitude_ft: float = 10.0, update_rate_hz: float = 100.0,
                 backend: str | None = None):
        for name, val in (("mean_speed_m_s", mean_speed_m_s), ("direction_from_rad", direction_from_rad),
                          ("dt_s", dt_s)):
            if not math.isfinite(val):
                raise ValueError(f"{name} must be finite, got {val!r}")
        if mean_speed_m_s < 0.0:
            raise ValueError(f"mean_speed_m_s must be >= 0, got {mean_speed_m_s!r}")
        self.mean_speed_m_s = float(mean_speed_m_s)
        self.direction_from_rad = float(direction_from_rad)
        self.dt_s = float(dt_s)
        col = _wind_column(self.mean_speed_m_s, self.direction_from_rad, gusts, w20_m_s, min_airspeed_m_s,
                           min_altitude_ft)
        self.mean_ned_m_s: Vec3 = (float(col[WP_MEAN]), float(col[WP_MEAN + 1]), 0.0)
        self.gust: DrydenGust | None = None
        if gusts:
            if rng is None:
                raise ValueError("gusts need a seeded rng")
            self.gust = DrydenGust(float(col[WP_W20]), rng, min_altitude_ft=min_altitude_ft,
                                   min_airspeed_m_s=min_airspeed_m_s, backend=backend, _column=col)
        self.update_period_s = 1.0 / float(update_rate_hz)
        self._t_last: float | None = None
        self._value: Vec3 = self.mean_ned_m_s

    @classmethod
    def from_config(cls, cfg: dict[str, Any], rng: np.random.Generator | None, dt_s: float,
                    source=None, backend: str | None = None) -> "Wind":
        """From a ``wind:`` scenario section (validated against WIND_SCHEMA here)."""
        c = WIND_SCHEMA.validate(cfg, source, "wind.")
        return cls(c["mean_speed_m_s"], math.radians(c["direction_from_deg"]), c["gusts"], rng, dt_s,
                   w20_m_s=c["w20_m_s"], min_airspeed_m_s=c["min_airspeed_m_s"],
                   min_altitude_ft=c["min_altitude_ft"], update_rate_hz=c["update_rate_hz"], backend=backend)

    def sample(self, t_s: float, pos_ned_m: Vec3, airspeed_m_s: float) -> Vec3:
        """Wind velocity (NED, m/s) at time ``t_s`` where the vehicle is."""
        g = self.gust
        if g is None:
            return self.mean_ned_m_s
        if self._t_last is None:
            self._t_last = t_s
            g.update(0.0, -pos_ned_m[2], airspeed_m_s)
            self._value = g.wind_ned_m_s
        elif t_s - self._t_last >= self.update_period_s - 1e-9:
            g.update(t_s - self._t_last, -pos_ned_m[2], airspeed_m_s)
            self._value = g.wind_ned_m_s
            self._t_last = t_s
        return self._value


class BatchedWind:
    """N vehicles' winds in :func:`gust_update`'s arrays: each vehicle's mean wind and (if its
    scenario has them) Dryden gusts from its own ``wind`` stream, sampled on a shared clock;
    column i is ``Wind.from_config(configs[i], rngs[i])``'s, to the bit."""

    #: normals per vehicle per block (memory N × block floats)
    BLOCK = 1024

    def __init__(self, configs: Sequence[dict], rngs: Sequence[np.random.Generator | None],
                 backend: str | None = None):
        cfgs = [WIND_SCHEMA.validate(c or {}, None, "wind.") for c in configs]
        n = len(cfgs)
        self.n = n
        self._WP = np.stack([_wind_column(c["mean_speed_m_s"], math.radians(c["direction_from_deg"]), c["gusts"],
                                          c["w20_m_s"], c["min_airspeed_m_s"], c["min_altitude_ft"])
                             for c in cfgs], axis=1)
        self.mean_ned_m_s = np.zeros((3, n))
        self.mean_ned_m_s[0:2] = self._WP[WP_MEAN:WP_MEAN + 2]
        self._OUT = np.zeros((12, n))
        self._OUT[OUT_WIND:OUT_WIND + 3] = self.mean_ned_m_s
        #: the wind now (3, N) [m/s NED]
        self.value = self._OUT[OUT_WIND:OUT_WIND + 3]
        self._gusty = np.array([c["gusts"] for c in cfgs], dtype=bool)
        self._t_last: float | None = None
        if not self._gusty.any():
            return
        rates = {c["update_rate_hz"] for c in cfgs if c["gusts"]}
        if len(rates) != 1:
            raise ValueError(f"the batch's gusts must share one update rate, got {sorted(rates)} Hz")
        self.update_period_s = 1.0 / rates.pop()
        if any(rngs[i] is None for i in np.flatnonzero(self._gusty)):
            raise ValueError("gusts need a seeded rng")
        self._update = jit.select(gust_update, backend)
        self._noise = NormalBlocks([g if gusty else None for g, gusty in zip(rngs, self._gusty)], self.BLOCK)
        self._G = np.zeros((5, n))
        self._HV = np.zeros((2, n))
        jit.select(gust_start, backend)(self._G, self._WP, self._noise.buf, self._noise.idx)

    def sample(self, t_s: float, x: np.ndarray) -> np.ndarray:
        """The wind (3, N) [m/s NED] at ``t_s`` where the vehicles (state ``x``, (12, N)) are,
        their airspeed taken against the previous sample, as SimulatedVehicle does."""
        if not self._gusty.any():
            return self.value
        if self._t_last is None:
            dt = 0.0
        elif t_s - self._t_last >= self.update_period_s - 1e-9:
            dt = t_s - self._t_last
        else:
            return self.value
        a = x[3:6] - self.value
        np.negative(x[2], out=self._HV[0])
        np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2], out=self._HV[1])
        self._noise.ensure(5)
        self._update(self._G, self._WP, dt, self._HV, self._noise.buf, self._noise.idx, self._OUT)
        self._t_last = t_s
        return self.value

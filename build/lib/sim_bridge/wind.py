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
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from companion.config import Field, Schema
from companion.frames import Vec3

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


def dryden_intensities(h_ft: float, w20: float) -> tuple[float, float, float]:
    """(σ_u, σ_v, σ_w), same units as ``w20``; h in ft (not clamped here)."""
    sw = 0.1 * w20
    su = sw / (0.177 + 0.000823 * h_ft) ** 0.4
    return su, su, sw


def dryden_scales_ft(h_ft: float) -> tuple[float, float, float]:
    """(L_u, L_v, L_w) in ft; h in ft (not clamped here)."""
    lu = h_ft / (0.177 + 0.000823 * h_ft) ** 1.2
    return lu, lu, h_ft


class _BlockNormal:
    """Standard normals from a Generator, drawn in blocks (cheap per sample, reproducible)."""

    def __init__(self, rng: np.random.Generator, block: int = 3 * 4096):
        self._rng = rng
        self._block = block
        self._buf: list[float] = []
        self._i = 0

    def next(self) -> float:
        if self._i >= len(self._buf):
            self._buf = self._rng.standard_normal(self._block).tolist()
            self._i = 0
        v = self._buf[self._i]
        self._i += 1
        return v


class DrydenGust:
    """Three Dryden gust components (u, v, w) in the mean-wind axes, m/s."""

    def __init__(self, w20_m_s: float, rng: np.random.Generator, min_altitude_ft: float = 10.0,
                 min_airspeed_m_s: float = 1.0):
        if not (math.isfinite(w20_m_s) and w20_m_s >= 0.0):
            raise ValueError(f"w20_m_s must be finite and >= 0, got {w20_m_s!r}")
        self.w20_m_s = float(w20_m_s)
        self.min_altitude_ft = float(min_altitude_ft)
        self.min_airspeed_m_s = float(min_airspeed_m_s)
        self._noise = _BlockNormal(rng)
        n = self._noise.next
        # Start in the stationary distribution so there is no transient.
        self._xu = n()
        self._xv = self._draw_stationary2(n)
        self._xw = self._draw_stationary2(n)
        self.uvw_m_s: Vec3 = (0.0, 0.0, 0.0)
        self.sigma_m_s: Vec3 = (0.0, 0.0, 0.0)
        self.scale_m: Vec3 = (0.0, 0.0, 0.0)

    # Normalised 2nd-order filter: y1' = (n − y1)/T, y2' = (y1 − y2)/T, out = √3 y1 + (1 − √3) y2,
    # white-noise intensity T: P∞ = [[1/2, 1/4], [1/4, 1/4]] and var(out) = 1 for every T.
    _P11, _P12, _P22 = 0.5, 0.25, 0.25

    @classmethod
    def _draw_stationary2(cls, n) -> list[float]:
        l11 = math.sqrt(cls._P11)
        l21 = cls._P12 / l11
        l22 = math.sqrt(cls._P22 - l21 * l21)
        a, b = n(), n()
        return [l11 * a, l21 * a + l22 * b]

    @staticmethod
    def _out2(x: Sequence[float]) -> float:
        return _SQRT3 * x[0] + (1.0 - _SQRT3) * x[1]

    def _step2(self, x: list[float], tau: float) -> None:
        """Exact transition of the normalised 2nd-order filter over Δt = tau·T."""
        e = math.exp(-tau)
        e2 = e * e
        p11, p12, p22 = self._P11, self._P12, self._P22
        x0, x1 = x
        x[0] = e * x0
        x[1] = e * (tau * x0 + x1)
        q11 = -p11 * math.expm1(-2.0 * tau)
        q12 = p12 - e2 * (tau * p11 + p12)
        q22 = p22 - e2 * (tau * tau * p11 + 2.0 * tau * p12 + p22)
        l11 = math.sqrt(max(q11, 0.0))
        l21 = q12 / l11 if l11 > 0.0 else 0.0
        l22 = math.sqrt(max(q22 - l21 * l21, 0.0))
        a, b = self._noise.next(), self._noise.next()
        x[0] += l11 * a
        x[1] += l21 * a + l22 * b

    def update(self, dt_s: float, height_m: float, airspeed_m_s: float) -> Vec3:
        """Advance the filters by ``dt_s`` at ``height_m`` above ground and airspeed V."""
        h_ft = min(1000.0, max(self.min_altitude_ft, height_m * FT_PER_M))
        v = airspeed_m_s if math.isfinite(airspeed_m_s) else 0.0
        v = max(self.min_airspeed_m_s, v)
        su, sv, sw = dryden_intensities(h_ft, self.w20_m_s)
        lu, lv, lw = (l * M_PER_FT for l in dryden_scales_ft(h_ft))
        if dt_s > 0.0:
            a = math.exp(-v * dt_s / lu)
            self._xu = a * self._xu + math.sqrt(-math.expm1(-2.0 * v * dt_s / lu)) * self._noise.next()
            self._step2(self._xv, v * dt_s / lv)
            self._step2(self._xw, v * dt_s / lw)
        self.sigma_m_s = (su, sv, sw)
        self.scale_m = (lu, lv, lw)
        self.uvw_m_s = (su * self._xu, sv * self._out2(self._xv), sw * self._out2(self._xw))
        return self.uvw_m_s


class Wind:
    """Steady wind + optional Dryden gusts; ``sample()`` gives the wind velocity in NED."""

    def __init__(self, mean_speed_m_s: float, direction_from_rad: float, gusts: bool,
                 rng: np.random.Generator | None, dt_s: float, w20_m_s: float | None = None,
                 min_airspeed_m_s: float = 1.0, min_altitude_ft: float = 10.0, update_rate_hz: float = 100.0):
        for name, val in (("mean_speed_m_s", mean_speed_m_s), ("direction_from_rad", direction_from_rad),
                          ("dt_s", dt_s)):
            if not math.isfinite(val):
                raise ValueError(f"{name} must be finite, got {val!r}")
        if mean_speed_m_s < 0.0:
            raise ValueError(f"mean_speed_m_s must be >= 0, got {mean_speed_m_s!r}")
        self.mean_speed_m_s = float(mean_speed_m_s)
        self.direction_from_rad = float(direction_from_rad)
        self.dt_s = float(dt_s)
        # Mean-wind axes: x_w along the flow (towards), y_w to its right, z_w down.
        chi = self.direction_from_rad + math.pi
        self._xw = (math.cos(chi), math.sin(chi))
        self._yw = (-math.sin(chi), math.cos(chi))
        u = self.mean_speed_m_s
        self.mean_ned_m_s: Vec3 = (u * self._xw[0], u * self._xw[1], 0.0)
        self.gust: DrydenGust | None = None
        if gusts:
            if rng is None:
                raise ValueError("gusts need a seeded rng")
            w20 = self.mean_speed_m_s if w20_m_s is None else float(w20_m_s)
            self.gust = DrydenGust(w20, rng, min_altitude_ft=min_altitude_ft, min_airspeed_m_s=min_airspeed_m_s)
        self.update_period_s = 1.0 / float(update_rate_hz)
        self._t_last: float | None = None
        self._value: Vec3 = self.mean_ned_m_s

    @classmethod
    def from_config(cls, cfg: dict[str, Any], rng: np.random.Generator | None, dt_s: float,
                    source=None) -> "Wind":
        """From a ``wind:`` scenario section (validated against WIND_SCHEMA here)."""
        c = WIND_SCHEMA.validate(cfg, source, "wind.")
        return cls(c["mean_speed_m_s"], math.radians(c["direction_from_deg"]), c["gusts"], rng, dt_s,
                   w20_m_s=c["w20_m_s"], min_airspeed_m_s=c["min_airspeed_m_s"],
                   min_altitude_ft=c["min_altitude_ft"], update_rate_hz=c["update_rate_hz"])

    def sample(self, t_s: float, pos_ned_m: Vec3, airspeed_m_s: float) -> Vec3:
        """Wind velocity (NED, m/s) at time ``t_s`` where the vehicle is."""
        g = self.gust
        if g is None:
            return self.mean_ned_m_s
        if self._t_last is None:
            self._t_last = t_s
            self._value = self._compose(g.update(0.0, -pos_ned_m[2], airspeed_m_s))
        elif t_s - self._t_last >= self.update_period_s - 1e-9:
            self._value = self._compose(g.update(t_s - self._t_last, -pos_ned_m[2], airspeed_m_s))
            self._t_last = t_s
        return self._value

    def _compose(self, uvw: Vec3) -> Vec3:
        u, v, w = uvw
        m = self.mean_ned_m_s
        return (m[0] + u * self._xw[0] + v * self._yw[0], m[1] + u * self._xw[1] + v * self._yw[1], w)

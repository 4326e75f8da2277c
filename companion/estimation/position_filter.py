"""Complementary position filter: follows the measured velocity and is pulled to the measured
position with gain L [1/s].

Noise on the position (the paper's z noise, σ = 0.14 m; a baro step on a real vehicle) is cut
to a bandwidth of L rad/s, σ·√(L·dt/2) per sample (≈ 9 mm for L = 2 s⁻¹ at 250 Hz), while the
velocity keeps the estimate without lag. The NDI-FTSMC's outer loop and the companion's
touchdown detection use it.
"""

from __future__ import annotations

from typing import Sequence

Vec3 = tuple[float, float, float]


class PositionFilter:
    def __init__(self, gain_1_s: float):
        if not gain_1_s >= 0.0:
            raise ValueError(f"position filter gain must be >= 0 1/s, got {gain_1_s!r}")
        self.gain_1_s = float(gain_1_s)
        self._p: list[float] | None = None

    def reset(self) -> None:
        """Start again from the next measured position."""
        self._p = None

    def update(self, pos_ned_m: Sequence[float], vel_ned_m_s: Sequence[float], dt_s: float) -> Vec3:
        """The filtered position after one step of ``dt_s``; the measurement itself while the
        gain is 0 or on the first call."""
        p = self._p
        if self.gain_1_s <= 0.0:
            return (pos_ned_m[0], pos_ned_m[1], pos_ned_m[2])
        if p is None:
            p = self._p = [pos_ned_m[0], pos_ned_m[1], pos_ned_m[2]]
        else:
            k = self.gain_1_s * dt_s
            if k > 1.0:
                k = 1.0
            for i in range(3):
                v = vel_ned_m_s[i] * dt_s
                p[i] += v + k * (pos_ned_m[i] - p[i] - v)
        return (p[0], p[1], p[2])

    @property
    def position(self) -> Vec3 | None:
        p = self._p
        return None if p is None else (p[0], p[1], p[2])

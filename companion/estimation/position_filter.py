"""Complementary position filter: follows the measured velocity and is pulled to the measured
position with gain L [1/s].

Noise on the position (the paper's z noise, σ = 0.14 m; a baro step on a real vehicle) is cut
to a bandwidth of L rad/s, σ·√(L·dt/2) per sample (≈ 9 mm for L = 2 s⁻¹ at 250 Hz), while the
velocity keeps the estimate without lag. The NDI-FTSMC's outer loop and the companion's
touchdown detection use it.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .. import jit

Vec3 = tuple[float, float, float]


@jit.njit_cached("void(float64[::1], int64, int64, float64, float64[::1], int64, float64[::1], int64, float64)",
                 inline="always")
def position_filter_step(st, i_p, i_ok, gain, pos, i_pos, vel, i_vel, dt):
    """One step in place: ``st[i_p:i_p+3]`` the filtered position, ``st[i_ok]`` 1.0 once it has
    one; ``pos[i_pos:i_pos+3]``, ``vel[i_vel:i_vel+3]`` the measurement (NED m, m/s); ``gain``
    [1/s] > 0 (with 0 the caller uses the measurement itself). The NDI-FTSMC's kernel and
    :class:`PositionFilter` both run it."""
    if st[i_ok] == 0.0:
        st[i_p] = pos[i_pos]
        st[i_p + 1] = pos[i_pos + 1]
        st[i_p + 2] = pos[i_pos + 2]
        st[i_ok] = 1.0
    else:
        k = gain * dt
        if k > 1.0:   # noqa: PLR1730
            k = 1.0
        for i in range(3):
            v = vel[i_vel + i] * dt
            st[i_p + i] += v + k * (pos[i_pos + i] - st[i_p + i] - v)


@jit.njit_cached("void(float64[::1], int64, int64, float64, float64, float64, float64)", inline="always")
def lowpass3_step(st, i, i_ok, k, x, y, z):
    """A first-order low-pass of a 3-vector in place: ``st[i:i+3]`` moves by ``k`` (0..1) of the
    way to (``x``, ``y``, ``z``); the first sample (``st[i_ok]`` 0.0) starts it there. The
    observer's low-passed gyro and the NDI-FTSMC's velocity while landed run it."""
    if st[i_ok] == 0.0:
        st[i] = x
        st[i + 1] = y
        st[i + 2] = z
        st[i_ok] = 1.0
    else:
        st[i] += k * (x - st[i])
        st[i + 1] += k * (y - st[i + 1])
        st[i + 2] += k * (z - st[i + 2])


class PositionFilter:
    def __init__(self, gain_1_s: float):
        if not gain_1_s >= 0.0:
            raise ValueError(f"position filter gain must be >= 0 1/s, got {gain_1_s!r}")
        self.gain_1_s = float(gain_1_s)
        self._st = np.zeros(4)          # p (3), 1.0 once it has one
        self._io = np.zeros(6)          # the step's measurement: pos (3), vel (3)

    def reset(self) -> None:
        """Start again from the next measured position."""
        self._st[3] = 0.0

    def update(self, pos_ned_m: Sequence[float], vel_ned_m_s: Sequence[float], dt_s: float) -> Vec3:
        """The filtered position after one step of ``dt_s``; the measurement itself while the
        gain is 0 or on the first call."""
        if self.gain_1_s <= 0.0:
            return (pos_ned_m[0], pos_ned_m[1], pos_ned_m[2])
        io, st = self._io, self._st
        io[0], io[1], io[2] = pos_ned_m[0], pos_ned_m[1], pos_ned_m[2]
        io[3], io[4], io[5] = vel_ned_m_s[0], vel_ned_m_s[1], vel_ned_m_s[2]
        position_filter_step(st, 0, 3, self.gain_1_s, io, 0, io, 3, float(dt_s))
        return (float(st[0]), float(st[1]), float(st[2]))

    @property
    def position(self) -> Vec3 | None:
        st = self._st
        return None if st[3] == 0.0 else (float(st[0]), float(st[1]), float(st[2]))

"""Sensors: the true state plus zero-mean Gaussian noise → companion.messages.Measurement.

Noise is white, independent per call and per axis; the variances are per sample, at
whatever rate ``measure()`` is called (the runner calls it once per control cycle). The
paper's Cases A–C put variance 0.02 on p, q, r (rad²/s²) and on z (m²); the other
channels are noise-free unless configured. Attitude noise is added to the Euler angles;
the quaternion is built from the noisy angles so both views agree. The accelerometer
reads the specific force the plant reports (companion frames: FRD, m/s²).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from companion.config import Field, Schema
from companion.frames import Vec3, euler_to_quat, wrap_pi
from companion.messages import Measurement, VehicleState

_VAR = dict(length=3, min=0.0, max=100.0)

NOISE_SCHEMA = Schema({
    "gyro_variance_rad2_s2": Field("vec", default=(0.0, 0.0, 0.0), doc="on p, q, r", **_VAR),
    "attitude_variance_rad2": Field("vec", default=(0.0, 0.0, 0.0), doc="on phi, theta, psi", **_VAR),
    "position_variance_m2": Field("vec", default=(0.0, 0.0, 0.0), doc="on north, east, down (z)", **_VAR),
    "velocity_variance_m2_s2": Field("vec", default=(0.0, 0.0, 0.0), doc="on v_north, v_east, v_down", **_VAR),
    "accel_variance_m2_s4": Field("vec", default=(0.0, 0.0, 0.0), doc="on the specific force, FRD", **_VAR),
})

_CHANNELS = ("gyro_variance_rad2_s2", "attitude_variance_rad2", "position_variance_m2",
             "velocity_variance_m2_s2", "accel_variance_m2_s4")


class Sensors:
    """Noisy measurements from the true state; every random number from ``rng``."""

    def __init__(self, noise_cfg: dict[str, Any] | None, rng: np.random.Generator | None, source=None):
        self.config = NOISE_SCHEMA.validate(noise_cfg or {}, source, "noise.")
        self._std = {k: tuple(math.sqrt(v) for v in self.config[k]) for k in _CHANNELS}
        self.noisy = any(s > 0.0 for k in _CHANNELS for s in self._std[k])
        if self.noisy and rng is None:
            raise ValueError("sensor noise needs a seeded rng")
        self._rng = rng
        self._buf: list[float] = []
        self._i = 0

    def _n(self) -> float:
        if self._i >= len(self._buf):
            self._buf = self._rng.standard_normal(15 * 1024).tolist()  # type: ignore[union-attr]
            self._i = 0
        v = self._buf[self._i]
        self._i += 1
        return v

    def _add(self, channel: str, v: Vec3) -> Vec3:
        s = self._std[channel]
        # Only noisy axes draw numbers: the stream is a function of the config and the seed.
        n = self._n
        return (v[0] + s[0] * n() if s[0] else v[0],
                v[1] + s[1] * n() if s[1] else v[1],
                v[2] + s[2] * n() if s[2] else v[2])

    def measure(self, state: VehicleState, specific_force_frd_m_s2: Vec3 | None) -> Measurement:
        if not self.noisy:
            eul = state.euler_rad
            return Measurement(t_s=state.t_s, euler_rad=eul, gyro_frd_rad_s=state.rates_frd_rad_s,
                               pos_ned_m=state.pos_ned_m, vel_ned_m_s=state.vel_ned_m_s,
                               accel_frd_m_s2=specific_force_frd_m_s2, quat=euler_to_quat(*eul))
        eul = self._add("attitude_variance_rad2", state.euler_rad)
        if abs(eul[0]) > math.pi or abs(eul[2]) > math.pi:   # (wrap_pi rounds in-range values)
            eul = (wrap_pi(eul[0]), eul[1], wrap_pi(eul[2]))
        acc = None
        gyro = self._add("gyro_variance_rad2_s2", state.rates_frd_rad_s)
        pos = self._add("position_variance_m2", state.pos_ned_m)
        vel = self._add("velocity_variance_m2_s2", state.vel_ned_m_s)
        if specific_force_frd_m_s2 is not None:
            acc = self._add("accel_variance_m2_s4", specific_force_frd_m_s2)
        return Measurement(t_s=state.t_s, euler_rad=eul, gyro_frd_rad_s=gyro, pos_ned_m=pos,
                           vel_ned_m_s=vel, accel_frd_m_s2=acc, quat=euler_to_quat(*eul))

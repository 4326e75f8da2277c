"""Sensors: the true state plus zero-mean Gaussian noise → companion.messages.Measurement.

Noise is white, independent per call and per axis; the variances are per sample, at
whatever rate ``measure()`` is called (the runner calls it once per control cycle). The
paper's Cases A–C put variance 0.02 on p, q, r (rad²/s²) and on z (m²); the other
channels are noise-free unless configured. Attitude noise is added to the Euler angles;
the quaternion is built from the noisy angles so both views agree. The accelerometer
reads the specific force the plant reports (companion frames: FRD, m/s²).

One implementation (issue 21): :func:`sensors_measure` adds the noise for N vehicles in a
plain scalar loop, compiled by numba (companion.jit), each vehicle's numbers from its own
stream (sim_bridge.normals). :class:`Sensors` (one vehicle) and :class:`BatchedSensors`
own its arrays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from companion import jit
from companion.config import Field, Schema
from companion.frames import Vec3, euler_to_quat
from companion.messages import Measurement, VehicleState

from .normals import NormalBlocks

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


#: the order the noise is drawn in, and each channel's first row in the kernel's arrays
#: (rows as the plant's state: position, velocity, Euler angles, body rates; then the
#: accelerometer)
DRAW_ORDER = (("attitude_variance_rad2", 6), ("gyro_variance_rad2_s2", 9), ("position_variance_m2", 0),
              ("velocity_variance_m2_s2", 3), ("accel_variance_m2_s4", 12))
#: numbers one measurement can take
MAX_DRAWS = 15
_PI = math.pi
_TWO_PI = 2.0 * math.pi


def _std_column(config: dict) -> np.ndarray:
    c = np.zeros(15)
    for ch, row in DRAW_ORDER:
        c[row:row + 3] = [math.sqrt(v) for v in config[ch]]
    return c


@jit.njit_cached()
def sensors_measure(X, ACC, STD, with_accel, buf, idx, OUT):
    """OUT (15, N) = the truth (X (12, N) as the plant's state, ACC (3, N) the specific
    force) plus each noisy axis' standard deviation × the vehicle's next normal. Only noisy
    axes draw (the stream is a function of the configuration and the seed), in DRAW_ORDER;
    the accelerometer's only ``with_accel``. Roll and yaw are wrapped to [−π, π) if either
    left [−π, π] (wrapping rounds in-range values)."""
    for i in range(X.shape[1]):
        k = idx[i]
        for c in range(5):
            row = 6 if c == 0 else (9 if c == 1 else (0 if c == 2 else (3 if c == 3 else 12)))
            for ax in range(3):
                r = row + ax
                v = X[r, i] if r < 12 else ACC[r - 12, i]
                s = STD[r, i]
                if s != 0.0 and (r < 12 or with_accel):
                    v = v + s * buf[i, k]
                    k += 1
                OUT[r, i] = v
        idx[i] = k
        phi, psi = OUT[6, i], OUT[8, i]
        if abs(phi) > _PI or abs(psi) > _PI:
            OUT[6, i] = (phi + _PI) % _TWO_PI - _PI
            OUT[8, i] = (psi + _PI) % _TWO_PI - _PI


class Sensors:
    """Noisy measurements from the true state; every random number from ``rng`` (one
    vehicle: the owner of :func:`sensors_measure`'s arrays)."""

    #: normals drawn per block (what the interpreted code drew: the same numbers either way)
    BLOCK = 15 * 1024

    def __init__(self, noise_cfg: dict[str, Any] | None, rng: np.random.Generator | None, source=None,
                 backend: str | None = None):
        self.config = NOISE_SCHEMA.validate(noise_cfg or {}, source, "noise.")
        self._STD = _std_column(self.config)[:, None].copy()
        self.noisy = bool((self._STD != 0.0).any())
        if self.noisy and rng is None:
            raise ValueError("sensor noise needs a seeded rng")
        if self.noisy:
            self._measure = jit.select(sensors_measure, backend)
            self._noise = NormalBlocks([rng], self.BLOCK)
            self._X = np.zeros((12, 1))
            self._x = self._X[:, 0]
            self._ACC = np.zeros((3, 1))
            self._acc = self._ACC[:, 0]
            self._OUT = np.zeros((15, 1))

    def measure(self, state: VehicleState, specific_force_frd_m_s2: Vec3 | None) -> Measurement:
        if not self.noisy:
            eul = state.euler_rad
            return Measurement(t_s=state.t_s, euler_rad=eul, gyro_frd_rad_s=state.rates_frd_rad_s,
                               pos_ned_m=state.pos_ned_m, vel_ned_m_s=state.vel_ned_m_s,
                               accel_frd_m_s2=specific_force_frd_m_s2, quat=euler_to_quat(*eul))
        self._x[:] = (*state.pos_ned_m, *state.vel_ned_m_s, *state.euler_rad, *state.rates_frd_rad_s)
        sf = specific_force_frd_m_s2
        if sf is not None:
            self._acc[:] = sf
        noise = self._noise
        noise.ensure(MAX_DRAWS)
        self._measure(self._X, self._ACC, self._STD, sf is not None, noise.buf, noise.idx, self._OUT)
        o = self._OUT[:, 0].tolist()
        eul = (o[6], o[7], o[8])
        return Measurement(t_s=state.t_s, euler_rad=eul, gyro_frd_rad_s=(o[9], o[10], o[11]),
                           pos_ned_m=(o[0], o[1], o[2]), vel_ned_m_s=(o[3], o[4], o[5]),
                           accel_frd_m_s2=None if sf is None else (o[12], o[13], o[14]),
                           quat=euler_to_quat(*eul))


class BatchedSensors:
    """N vehicles' sensors in :func:`sensors_measure`'s arrays, each vehicle's noise from its
    own ``sensors`` stream: column i is ``Sensors(configs[i], rngs[i])``'s, to the bit."""

    #: normals per vehicle per block (memory N × block floats)
    BLOCK = 1024

    def __init__(self, configs: Sequence[dict], rngs: Sequence[np.random.Generator | None],
                 backend: str | None = None):
        cfgs = [NOISE_SCHEMA.validate(c or {}, None, "noise.") for c in configs]
        self.n = n = len(cfgs)
        self._STD = np.stack([_std_column(c) for c in cfgs], axis=1) if n else np.zeros((15, 0))
        noisy = (self._STD != 0.0).any(axis=0)
        if any(rngs[i] is None for i in np.flatnonzero(noisy)):
            raise ValueError("sensor noise needs a seeded rng")
        self._noisy = bool(noisy.any())
        self._measure = jit.select(sensors_measure, backend)
        self._noise = NormalBlocks([g if y else None for g, y in zip(rngs, noisy)], self.BLOCK)
        self._ACC = np.zeros((3, n))

    def measure(self, x: np.ndarray) -> np.ndarray:
        """The measured (position, velocity, Euler angles, gyro) as (12, N), rows as the state.
        The accelerometer's numbers are drawn (to keep each stream in step) but not returned:
        the NDI-FTSMC does not read it."""
        if not self._noisy:
            return x.copy()
        out = np.empty((15, self.n))
        self._noise.ensure(MAX_DRAWS)
        self._measure(x, self._ACC, self._STD, True, self._noise.buf, self._noise.idx, out)
        return out[:12]

"""PX4 v1.15's sensor filter and control allocation, the pure parts both sides need: the
bridge's emulated PX4 flies with them (sim_bridge.px4_control) and the companion's model of
what PX4 makes of its setpoints (the NDI-FTSMC's observer torque) uses the same ones.

* :class:`LowPass2p`: PX4's 2nd-order Butterworth low pass (IMU_GYRO_CUTOFF, IMU_DGYRO_CUTOFF).
* :class:`Px4Allocator`: PX4's control allocator for this vehicle's rotors: the
  pseudo-inverse of the effectiveness with PX4's normalisation (for the X quad a roll or pitch
  torque of 1 moves each motor by 1/√2 and a yaw torque of 1 by 1, where companion.mixer's
  normalisation moves them by 1/2), the sequential desaturation of MC_AIRMODE, clipping and
  the saturation flags fed back to the rate integrators; then the output's thrust model
  THR_MDL_FAC.
"""

from __future__ import annotations

import math

import numpy as np

from ..mixer import Mixer

Vec3 = tuple[float, float, float]


class LowPass2p:
    """PX4's ``math::LowPassFilter2p``: a 2nd-order Butterworth biquad (bilinear transform),
    reset to the first sample; a pass-through if the cutoff is 0 or not below Nyquist."""

    def __init__(self, sample_rate_hz: float, cutoff_hz: float):
        self.enabled = cutoff_hz > 0.0 and cutoff_hz < 0.5 * sample_rate_hz
        if self.enabled:
            ohm = math.tan(math.pi * cutoff_hz / sample_rate_hz)
            c = 1.0 + 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm
            self.b0 = ohm * ohm / c
            self.b1 = 2.0 * self.b0
            self.b2 = self.b0
            self.a1 = 2.0 * (ohm * ohm - 1.0) / c
            self.a2 = (1.0 - 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm) / c
        self.d1: float | None = None
        self.d2 = 0.0

    def reset(self) -> None:
        self.d1 = None

    def apply(self, x: float) -> float:
        if not self.enabled:
            return x
        if self.d1 is None:   # start at rest on the first sample (PX4's reset(sample))
            self.d1 = self.d2 = x / (self.b0 + self.b1 + self.b2)
        d0 = x - self.d1 * self.a1 - self.d2 * self.a2
        if not math.isfinite(d0):   # PX4 resets a filter that went non-finite
            self.d1 = self.d2 = x / (self.b0 + self.b1 + self.b2) if math.isfinite(x) else 0.0
            return x
        y = d0 * self.b0 + self.d1 * self.b1 + self.d2 * self.b2
        self.d2, self.d1 = self.d1, d0
        return y


class Px4Allocator:
    """PX4 v1.15's multicopter control allocation (control_allocator: ActuatorEffectivenessRotors,
    ControlAllocationPseudoInverse, ControlAllocationSequentialDesaturation) for this vehicle's
    rotors, then the motor outputs' thrust model.

    Inputs in PX4's units: torque_norm (vehicle_torque_setpoint, normalised by PX4's allocation
    scale, see the module docstring) and the collective thrust 0..1. Output: motor commands
    u_i ∈ [0, 1] (PX4 order) and the saturation flags of the axes whose torque was not
    allocated (fed back to the rate integrators as PX4's control_allocator_status).
    """

    def __init__(self, mixer: Mixer, airmode: int = 0, thr_mdl_fac: float = 0.0):
        if airmode not in (0, 1, 2):
            raise ValueError(f"MC_AIRMODE must be 0, 1 or 2, got {airmode!r}")
        if not 0.0 <= thr_mdl_fac <= 1.0:
            raise ValueError(f"THR_MDL_FAC must be in 0..1, got {thr_mdl_fac!r}")
        self.airmode = int(airmode)
        self.thr_mdl_fac = float(thr_mdl_fac)
        # Effectiveness (PX4 axes roll, pitch, yaw, Fx, Fy, Fz) of rotor thrust, from the
        # mixer's geometry: PX4's moment = ct·(r × axis) − ct·km·axis with axis (0, 0, −1);
        # the scale of ct cancels in PX4's normalisation, so unit thrust is used.
        A = mixer.A      # rows T, τx, τy, τz per unit rotor thrust
        B = np.zeros((6, 4))
        B[0:3, :] = A[1:4, :]
        B[5, :] = -A[0, :]
        mix = np.linalg.pinv(B)
        # PX4's updateControlAllocationMatrixScale (normalize_rpy, as for multicopters)
        n = B.shape[1]
        s_rp = math.sqrt(max(float(mix[:, 0] @ mix[:, 0]), float(mix[:, 1] @ mix[:, 1])) / (n / 2.0))
        s_y = float(mix[:, 2].max())
        norms = np.linalg.norm(mix[:, 3:6], axis=1)
        s_t = float(norms[norms > 1e-7].mean())
        self.scale = (s_rp, s_rp, s_y, s_t, s_t, s_t)
        mix = mix / np.asarray(self.scale)
        mix[np.abs(mix) < 1e-3] = 0.0
        self.mix = mix
        self._roll = tuple(float(v) for v in mix[:, 0])
        self._pitch = tuple(float(v) for v in mix[:, 1])
        self._yaw = tuple(float(v) for v in mix[:, 2])
        self._tz = tuple(float(v) for v in mix[:, 5])
        # allocated control = scale ⊙ (B · u): rows for roll, pitch, yaw, in PX4's units
        self._alloc = tuple(tuple(float(v) * self.scale[j] for v in B[j]) for j in range(3))

    # -- PX4's ControlAllocationSequentialDesaturation -----------------------------------
    @staticmethod
    def _gain(vec, sp, lo=0.0, hi=1.0) -> float:
        k_min = k_max = 0.0
        for v, x in zip(vec, sp):
            if abs(v) < 1.2e-7:
                continue
            if x < lo:
                k = (lo - x) / v
                k_min, k_max = min(k_min, k), max(k_max, k)
            if x > hi:
                k = (hi - x) / v
                k_min, k_max = min(k_min, k), max(k_max, k)
        return k_min + k_max

    def _desaturate(self, sp: list[float], vec, increase_only: bool = False, hi: float = 1.0) -> None:
        for half in (1.0, 0.5):   # PX4 does it twice, the second time with half the gain
            g = half * self._gain(vec, sp, 0.0, hi)
            if increase_only and g < 0.0:
                return
            for i in range(4):
                sp[i] += g * vec[i]

    def _mix_yaw(self, sp: list[float], yaw: float) -> None:
        for i in range(4):
            sp[i] += self._yaw[i] * yaw
        # reduce yaw to unsaturate, allowing 15 % beyond the top for some yaw at full thrust
        self._desaturate(sp, self._yaw, hi=1.15)
        self._desaturate(sp, self._tz, increase_only=True)   # then only lower the thrust

    def allocate(self, thrust_norm: float, torque_norm: Vec3):
        """(collective thrust 0..1, PX4-normalised torque) → (u, positive-, negative-saturated axes)."""
        r, p, y = torque_norm
        tz = -thrust_norm          # thrust along body z (up is negative)
        R, P, Y, TZ = self._roll, self._pitch, self._yaw, self._tz
        if self.airmode == 2:
            sp = [R[i] * r + P[i] * p + Y[i] * y + TZ[i] * tz for i in range(4)]
            self._desaturate(sp, TZ)
            self._desaturate(sp, Y)
        else:
            sp = [R[i] * r + P[i] * p + TZ[i] * tz for i in range(4)]
            if self.airmode == 1:
                self._desaturate(sp, TZ)
            else:                          # airmode off: never raise the thrust to unsaturate
                self._desaturate(sp, TZ, increase_only=True)
                self._desaturate(sp, R)
                self._desaturate(sp, P)
            self._mix_yaw(sp, y)
        u = [min(1.0, max(0.0, v)) for v in sp]
        pos, neg = [False, False, False], [False, False, False]
        for j, want in enumerate((r, p, y)):
            a = self._alloc[j]
            got = a[0] * u[0] + a[1] * u[1] + a[2] * u[2] + a[3] * u[3]
            miss = want - got
            if miss > 1e-5:
                pos[j] = True
            elif miss < -1e-5:
                neg[j] = True
        return tuple(self.output(v) for v in u), tuple(pos), tuple(neg)

    def output(self, u: float) -> float:
        """PX4's motor thrust model (FunctionMotors): the command whose relative thrust
        f·c² + (1 − f)·c is ``u``."""
        f = self.thr_mdl_fac
        if f <= 0.0 or u <= 0.0:
            return u
        b = 1.0 - f
        return -b / (2.0 * f) + math.sqrt(b * b / (4.0 * f * f) + u / f)


# --- the same allocation compiled (numba), for the companion's per-cycle model of PX4 ---------
# Px4Allocator.allocate is ~10 interpreted loops (the sequential desaturation calls _gain up to
# ten times): 15-17 µs of the NDI-FTSMC's cycle in attitude/rates mode, where the controller
# models PX4's torque for the observer. The kernel below is the same scalar code, the same
# operations in the same order (min/max written out with Python's semantics), so its results are
# Px4Allocator's to the bit (tests/test_observer_fused.py, test_the_compiled_px4_allocation_is_the_interpreted_one_to_the_bit). The bridge's emulated PX4 keeps the
# interpreted class (the reference).
from .. import jit


def _gain_k(c, vrow, sp, lo, hi):
    k_min = 0.0
    k_max = 0.0
    for i in range(4):
        v = c[vrow, i]
        x = sp[i]
        if abs(v) < 1.2e-7:
            continue
        if x < lo:
            k = (lo - x) / v
            k_min = k if k < k_min else k_min      # noqa: FURB136 - min(k_min, k), as Python orders it
            k_max = k if k > k_max else k_max      # noqa: FURB136 - max(k_max, k)
        if x > hi:
            k = (hi - x) / v
            k_min = k if k < k_min else k_min      # noqa: FURB136
            k_max = k if k > k_max else k_max      # noqa: FURB136
    return k_min + k_max


def _desaturate_k(c, vrow, sp, increase_only, hi):
    for half in (1.0, 0.5):
        g = half * _gain_k(c, vrow, sp, 0.0, hi)
        if increase_only and g < 0.0:
            return
        for i in range(4):
            sp[i] += g * c[vrow, i]


def _allocate_k(c, airmode, thr_mdl_fac, thrust_norm, r, p, y, sp, u):
    """Px4Allocator.allocate on c = rows roll, pitch, yaw, tz, alloc roll, alloc pitch, alloc yaw;
    u gets the outputs; returns the saturation flags as bits (pos roll, pitch, yaw, neg ...)."""
    tz = -thrust_norm
    if airmode == 2:
        for i in range(4):
            sp[i] = c[0, i] * r + c[1, i] * p + c[2, i] * y + c[3, i] * tz
        _desaturate_k(c, 3, sp, False, 1.0)
        _desaturate_k(c, 2, sp, False, 1.0)
    else:
        for i in range(4):
            sp[i] = c[0, i] * r + c[1, i] * p + c[3, i] * tz
        if airmode == 1:
            _desaturate_k(c, 3, sp, False, 1.0)
        else:
            _desaturate_k(c, 3, sp, True, 1.0)
            _desaturate_k(c, 0, sp, False, 1.0)
            _desaturate_k(c, 1, sp, False, 1.0)
        for i in range(4):
            sp[i] += c[2, i] * y
        _desaturate_k(c, 2, sp, False, 1.15)
        _desaturate_k(c, 3, sp, True, 1.0)
    for i in range(4):
        v = sp[i]
        lo = v if v > 0.0 else 0.0                 # noqa: FURB136 - max(0.0, v) with NaN as Python
        u[i] = lo if lo < 1.0 else 1.0             # noqa: FURB136 - min(1.0, lo)
    flags = 0
    for j in range(3):
        want = r if j == 0 else (p if j == 1 else y)
        got = c[4 + j, 0] * u[0] + c[4 + j, 1] * u[1] + c[4 + j, 2] * u[2] + c[4 + j, 3] * u[3]
        miss = want - got
        if miss > 1e-5:
            flags |= 1 << j
        elif miss < -1e-5:
            flags |= 8 << j
    f = thr_mdl_fac
    if f > 0.0:
        b = 1.0 - f
        for i in range(4):
            if u[i] > 0.0:
                u[i] = -b / (2.0 * f) + math.sqrt(b * b / (4.0 * f * f) + u[i] / f)
    return flags


if jit.available():  # without numba the interpreted allocator is used
    _gain_k = jit.njit_cached("float64(float64[:, ::1], int64, float64[::1], float64, float64)")(_gain_k)
    _desaturate_k = jit.njit_cached("void(float64[:, ::1], int64, float64[::1], boolean, float64)")(_desaturate_k)
    _allocate_k = jit.njit_cached("int64(float64[:, ::1], int64, float64, float64, float64, float64, float64, "
                                  "float64[::1], float64[::1])")(_allocate_k)


def compiled_allocation_available() -> bool:
    return jit.available()


class CompiledPx4Allocator(Px4Allocator):
    """:class:`Px4Allocator` with :meth:`allocate` in the compiled kernel: the same results, to
    the bit."""

    def __init__(self, mixer: Mixer, airmode: int = 0, thr_mdl_fac: float = 0.0):
        if not jit.available():
            raise RuntimeError("the compiled allocator needs numba")
        super().__init__(mixer, airmode, thr_mdl_fac)
        self._c = np.array([self._roll, self._pitch, self._yaw, self._tz, *self._alloc], dtype=np.float64)
        self._sp = np.zeros(4)
        self._u = np.zeros(4)

    def allocate(self, thrust_norm: float, torque_norm: Vec3):
        r, p, y = torque_norm
        flags = _allocate_k(self._c, self.airmode, self.thr_mdl_fac, thrust_norm, r, p, y, self._sp, self._u)
        u = self._u.tolist()
        return ((u[0], u[1], u[2], u[3]), (bool(flags & 1), bool(flags & 2), bool(flags & 4)),
                (bool(flags & 8), bool(flags & 16), bool(flags & 32)))

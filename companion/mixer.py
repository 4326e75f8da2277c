"""The X-quad mixer in PX4's motor order: one allocation for the plant, the controllers and the bridge.

PX4 "Quadrotor X" (body FRD, a = l/√2):

====  ===========  =====  ==============
 #    position     spin   (x, y) [m]
====  ===========  =====  ==============
 1    front-right  CCW    ( a,  a)
 2    rear-left    CCW    (-a, -a)
 3    front-left   CW     ( a, -a)
 4    rear-right   CW     (-a,  a)
====  ===========  =====  ==============

A rotor at (x, y) pushing −T along body z gives τ = r × F = (−y·T, x·T, 0). A CCW rotor
(seen from above) spins about −z_FRD; the air's drag on it reacts on the body as +z_FRD
torque, k_τ·T. So:

    [T, τx, τy, τz]ᵀ = A · [T1, T2, T3, T4]ᵀ,
    A = [[ 1,   1,   1,   1 ],
         [-a,   a,   a,  -a ],
         [ a,  -a,   a,  -a ],
         [ kτ,  kτ, -kτ, -kτ]]

Normalised actuator controls (as SET_ACTUATOR_CONTROL_TARGET group 0 and PX4's
torque/thrust setpoints): thrust_norm ∈ [0, 1] is T / (4·T_max,i); torque_norm ∈ [−1, 1]
is τ / τ_max per axis, with τ_max the torque of one side's pair at full thrust and the
other at zero: 2·a·T_max,i (roll, pitch), 2·kτ·T_max,i (yaw). With the thrust-linear ESC
(companion.vehicle) the motor command of rotor i is u_i = T_i / T_max,i.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .vehicle import VehicleParams

# Spin direction in FRD: −1 = CCW seen from above (angular velocity along −z), +1 = CW.
ROTOR_SPIN = (-1, -1, 1, 1)
# Signs of each rotor's contribution to (roll, pitch, yaw) torque.
_ROLL = (-1.0, 1.0, 1.0, -1.0)
_PITCH = (1.0, -1.0, 1.0, -1.0)
_YAW = (1.0, 1.0, -1.0, -1.0)


class Mixer:
    """Allocation between rotor thrusts/speeds and the collective wrench (T, τ)."""

    def __init__(self, params: VehicleParams):
        self.params = params
        a = params.arm_offset_m
        k = params.torque_to_thrust_m
        self.A = np.array([[1.0, 1.0, 1.0, 1.0], [a * s for s in _ROLL], [a * s for s in _PITCH], [k * s for s in _YAW]])
        self.A_inv = np.linalg.inv(self.A)
        self._a = a
        self._k = k
        t_max = params.rotor_thrust_max_n
        self.thrust_max_n = 4.0 * t_max
        self.torque_max_nm = (2.0 * a * t_max, 2.0 * a * t_max, 2.0 * k * t_max)
        self._rotor_thrust_max = t_max
        self._inv = [tuple(float(v) for v in row) for row in self.A_inv]

    # Physical allocation --------------------------------------------------------------
    def wrench_from_thrusts(self, thrusts: Sequence[float]) -> tuple[float, float, float, float]:
        """Rotor thrusts [N] → (T [N], τx, τy, τz [N m])."""
        t1, t2, t3, t4 = thrusts
        a, k = self._a, self._k
        return (t1 + t2 + t3 + t4, a * (-t1 + t2 + t3 - t4), a * (t1 - t2 + t3 - t4), k * (t1 + t2 - t3 - t4))

    def thrusts_from_wrench(self, thrust_n: float, torque_nm: Sequence[float]) -> tuple[float, float, float, float]:
        """(T, τ) → rotor thrusts [N], unclipped (may be negative or above the maximum)."""
        w = (thrust_n, torque_nm[0], torque_nm[1], torque_nm[2])
        return tuple(sum(r[j] * w[j] for j in range(4)) for r in self._inv)  # type: ignore[return-value]

    def wrench_from_rotor_speeds(self, omega: Sequence[float]) -> tuple[float, float, float, float]:
        b = self.params.thrust_coeff_n_s2
        return self.wrench_from_thrusts([b * w * w for w in omega])

    def rotor_speeds_from_wrench(self, thrust_n: float, torque_nm: Sequence[float]) -> tuple[float, ...]:
        """(T, τ) → rotor speeds [rad/s], each thrust clipped to what the rotor can give."""
        p = self.params
        out = []
        for t in self.thrusts_from_wrench(thrust_n, torque_nm):
            t = min(max(t, 0.0), self._rotor_thrust_max)
            out.append(max(p.rotor_speed_min_rad_s, math.sqrt(t / p.thrust_coeff_n_s2)))
        return tuple(out)

    # Normalised controls ----------------------------------------------------------------
    def normalise(self, thrust_n: float, torque_nm: Sequence[float]) -> tuple[float, tuple[float, float, float]]:
        """Physical (T, τ) → (thrust_norm, torque_norm), not clipped."""
        tm = self.torque_max_nm
        return thrust_n / self.thrust_max_n, (torque_nm[0] / tm[0], torque_nm[1] / tm[1], torque_nm[2] / tm[2])

    def denormalise(self, thrust_norm: float, torque_norm: Sequence[float]) -> tuple[float, tuple[float, float, float]]:
        tm = self.torque_max_nm
        return thrust_norm * self.thrust_max_n, (torque_norm[0] * tm[0], torque_norm[1] * tm[1], torque_norm[2] * tm[2])

    def motor_commands(self, thrust_norm: float, torque_norm: Sequence[float]) -> tuple[float, float, float, float]:
        """Normalised (thrust, torque) → motor commands u_i ∈ [0, 1], desaturated as PX4 does.

        Priority: roll/pitch first, then collective thrust, yaw last. If roll/pitch alone do
        not fit in [0, 1], they are scaled down; the collective is shifted to keep them; yaw
        is then reduced until every motor fits.
        """
        # Unrolled for the 250 Hz loop (same arithmetic as the loop form, bit for bit).
        t = min(1.0, max(0.0, thrust_norm))
        r = min(1.0, max(-1.0, torque_norm[0]))
        p = min(1.0, max(-1.0, torque_norm[1]))
        y = min(1.0, max(-1.0, torque_norm[2]))
        rp0, rp1, rp2, rp3 = 0.5 * (p - r), 0.5 * (r - p), 0.5 * (r + p), 0.5 * (-r - p)
        hi = max(rp0, rp1, rp2, rp3)
        lo = min(rp0, rp1, rp2, rp3)
        span = hi - lo
        if span > 1.0:
            rp0, rp1, rp2, rp3 = rp0 / span, rp1 / span, rp2 / span, rp3 / span
            hi = max(rp0, rp1, rp2, rp3)
            lo = min(rp0, rp1, rp2, rp3)
        # Shift the collective so that roll/pitch fit (thrust gives way, as PX4's airmode off).
        t = min(max(t, -lo), 1.0 - hi)
        yp, yn = 0.5 * y, -0.5 * y          # yaw share of motors 1, 2 (yp) and 3, 4 (yn)
        scale = 1.0
        for base, ys in ((t + rp0, yp), (t + rp1, yp), (t + rp2, yn), (t + rp3, yn)):
            if ys > 0 and base + ys > 1.0:
                scale = min(scale, (1.0 - base) / ys)
            elif ys < 0 and base + ys < 0.0:
                scale = min(scale, -base / ys)
        scale = max(0.0, scale)
        return (min(1.0, max(0.0, t + rp0 + scale * yp)), min(1.0, max(0.0, t + rp1 + scale * yp)),
                min(1.0, max(0.0, t + rp2 + scale * yn)), min(1.0, max(0.0, t + rp3 + scale * yn)))

    def controls_from_commands(self, u: Sequence[float]) -> tuple[float, tuple[float, float, float]]:
        """Inverse of :meth:`motor_commands` where nothing saturated."""
        u0, u1, u2, u3 = u
        return (u0 + u1 + u2 + u3) / 4.0, (0.5 * (-u0 + u1 + u2 - u3), 0.5 * (u0 - u1 + u2 - u3),
                                           0.5 * (u0 + u1 - u2 - u3))


def motor_commands_batch(thrust_norm, torque_norm):
    """:meth:`Mixer.motor_commands` for N vehicles at once (numpy: thrust (N,), torques (3, N)
    → commands (4, N), one row per motor): the same desaturation, the same floating-point
    operations in the same order, so each column is what the scalar mixer gives for that
    vehicle (tests/test_batched_sim.py). The mixer's normalisation has no vehicle parameter
    in it, so one function serves every vehicle."""
    t = np.minimum(np.maximum(np.asarray(thrust_norm, dtype=float), 0.0), 1.0)
    tq = np.minimum(np.maximum(np.asarray(torque_norm, dtype=float), -1.0), 1.0)
    r, p, y = tq[0], tq[1], tq[2]
    rp = np.empty((4,) + r.shape)
    rp[0] = 0.5 * (p - r)
    rp[1] = 0.5 * (r - p)
    rp[2] = 0.5 * (r + p)
    rp[3] = 0.5 * (-r - p)
    hi = rp.max(axis=0)
    lo = rp.min(axis=0)
    span = hi - lo
    big = span > 1.0
    if big.any():
        # roll/pitch alone do not fit: scaled down (a division, as the scalar form)
        rp = np.where(big, rp / np.where(big, span, 1.0), rp)
        hi = rp.max(axis=0)
        lo = rp.min(axis=0)
    # the collective gives way so that roll/pitch fit (PX4's airmode off)
    t = np.minimum(np.maximum(t, -lo), 1.0 - hi)
    yp = 0.5 * y
    ys = np.empty_like(rp)
    ys[0] = yp
    ys[1] = yp
    ys[2] = -0.5 * y
    ys[3] = ys[2]
    base = t + rp
    over = base + ys
    up = (ys > 0.0) & (over > 1.0)
    down = (ys < 0.0) & (over < 0.0)
    scale = np.ones_like(t)
    if up.any() or down.any():
        # yaw last: scaled down until every motor fits
        with np.errstate(divide="ignore", invalid="ignore"):
            cand = np.where(up, (1.0 - base) / ys, np.where(down, -base / ys, 1.0))
        scale = np.maximum(0.0, np.minimum(1.0, cand.min(axis=0)))
    return np.minimum(np.maximum(base + scale * ys, 0.0), 1.0)

"""Frames and rotations: the one place that knows about them.

Convention inside the whole project (as PX4 and MAVLink):

* world frame NED (x north, y east, z down), body frame FRD (x forward, y right, z down);
* Euler angles are ZYX (yaw ψ, then pitch θ, then roll φ), the aerospace sequence that
  MAVLink's ATTITUDE message carries;
* quaternions are Hamilton, scalar first ``(w, x, y, z)``, rotating body vectors into the
  world frame (MAVLink's ATTITUDE_QUATERNION and SET_ATTITUDE_TARGET use the same);
* ``R = rotation_matrix(phi, theta, psi)`` maps body → world: ``v_ned = R @ v_frd``.

The paper works in a right-handed earth frame with z up, i.e. ENU: paper x = east,
paper y = north, paper z = up = −z_ned. Trajectories are written in the paper's frame
(x = 6 sin ωt, y = 6 cos ωt) and converted once, with :func:`paper_to_ned`; plots and
tables show the paper's view again through :func:`ned_to_paper`.

Functions that sit in the 1 kHz physics loop take and return plain floats/tuples, not
numpy arrays: for 3-vectors the interpreter is several times faster on floats than
numpy is on tiny arrays.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from . import jit

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


def wrap_pi(angle: float) -> float:
    """Wrap an angle in rad to [−π, π)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def tilt_rad(phi: float, theta: float) -> float:
    """The angle between the body's z axis and the vertical [rad], from roll and pitch:
    cos(tilt) = cos φ cos θ. NaN for a non-finite attitude (never a level 0)."""
    if not (math.isfinite(phi) and math.isfinite(theta)):
        return math.nan
    c = math.cos(phi) * math.cos(theta)
    return math.acos(1.0 if c > 1.0 else -1.0 if c < -1.0 else c)


@jit.njit_cached()
def rotation_matrix(phi: float, theta: float, psi: float) -> tuple[Vec3, Vec3, Vec3]:
    """Body(FRD) → world(NED) rotation for ZYX Euler angles, as three row tuples.

    A kernel: the plant (sim_bridge.dynamics) calls this one copy; from Python it is the
    compiled function (or, with ``jit.select``'s interpreted backend, this source). Not
    numba-inlined: inlined, its tuples broke the array analysis of the plant's threaded
    (prange) variant ("Dimension mismatch" in numba.parfors)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return (
        (ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp),
        (ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp),
        (-st, sf * ct, cf * ct),
    )


def rotation_matrix_np(phi: float, theta: float, psi: float) -> np.ndarray:
    """As :func:`rotation_matrix`, as a 3×3 numpy array."""
    return np.array(rotation_matrix(phi, theta, psi))


@jit.njit_cached()
def euler_rates(phi: float, theta: float, p: float, q: float, r: float) -> Vec3:
    """Euler-angle rates (φ̇, θ̇, ψ̇) from body rates (p, q, r): Θ̇ = R_W(φ, θ)·ω.

    Singular at θ = ±90°, as the paper's model is; callers keep the tilt limited. A kernel,
    called by the plant's derivative (tan θ as sin θ / cos θ, as the plant always had it).
    """
    sf, cf = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    qs = q * sf + r * cf
    return (p + st / ct * qs, q * cf - r * sf, qs / ct)


def body_rates_from_euler_rates(phi: float, theta: float, dphi: float, dtheta: float, dpsi: float) -> Vec3:
    """Inverse of :func:`euler_rates`: ω = R_W⁻¹·Θ̇."""
    sf, cf = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    return (dphi - st * dpsi, cf * dtheta + sf * ct * dpsi, -sf * dtheta + cf * ct * dpsi)


@jit.njit_cached("UniTuple(float64, 4)(float64, float64, float64)")
def euler_to_quat(phi: float, theta: float, psi: float) -> Quat:
    """ZYX Euler angles → unit quaternion (w, x, y, z); compiled, so that the kernels call it too."""
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def quat_to_euler(q: Sequence[float]) -> Vec3:
    """Unit quaternion (w, x, y, z) → ZYX Euler angles (φ, θ, ψ); θ is clamped at ±90°."""
    w, x, y, z = q
    phi = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2 * (w * y - z * x)))
    theta = math.asin(s)
    psi = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return (phi, theta, psi)


def quat_normalize(q: Sequence[float]) -> Quat:
    n = math.sqrt(sum(c * c for c in q))
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {tuple(q)} has no direction (norm {n})")
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_multiply(a: Sequence[float], b: Sequence[float]) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_conjugate(q: Sequence[float]) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


def quat_to_rotation_matrix(q: Sequence[float]) -> np.ndarray:
    """Unit quaternion → body→world rotation matrix."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def attitude_error_vector(q: Sequence[float], q_sp: Sequence[float]) -> Vec3:
    """Body-frame rotation vector (rad) that turns attitude ``q`` into ``q_sp``.

    As PX4's attitude controller: q_err = q⁻¹ ⊗ q_sp, shortest way round.
    """
    e = quat_multiply(quat_conjugate(q), q_sp)
    if e[0] < 0:
        e = (-e[0], -e[1], -e[2], -e[3])
    vn = math.sqrt(e[1] * e[1] + e[2] * e[2] + e[3] * e[3])
    if vn < 1e-12:
        return (0.0, 0.0, 0.0)
    angle = 2.0 * math.atan2(vn, e[0])
    k = angle / vn
    return (e[1] * k, e[2] * k, e[3] * k)


def ned_to_paper(v_ned: Sequence[float]) -> Vec3:
    """A world vector (position, velocity, …) in the paper's z-up frame (ENU)."""
    return (v_ned[1], v_ned[0], -v_ned[2])


def paper_to_ned(v_paper: Sequence[float]) -> Vec3:
    """A vector given in the paper's z-up frame (ENU) → NED."""
    return (v_paper[1], v_paper[0], -v_paper[2])


def quat_from_rotation_matrix(r: Sequence[Sequence[float]]) -> Quat:
    """Body→world rotation matrix (rows) → unit quaternion (w, x, y, z), w ≥ 0.

    Shepperd's method (as PX4's ``Quatf(Dcmf)``): pick the largest of w, x, y, z to divide
    by, so it stays accurate near 180° rotations.
    """
    r00, r01, r02 = r[0][0], r[0][1], r[0][2]
    r10, r11, r12 = r[1][0], r[1][1], r[1][2]
    r20, r21, r22 = r[2][0], r[2][1], r[2][2]
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2.0
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2.0
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = math.sqrt(1.0 + r22 - r00 - r11) * 2.0
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[0] < 0.0:
        n = -n
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)

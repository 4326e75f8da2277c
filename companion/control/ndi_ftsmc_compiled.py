"""The NDI-FTSMC's per-cycle arithmetic compiled (numba): the same numbers as
:class:`~companion.control.ndi_ftsmc.NdiFtsmc`, the reference and the specification, at a
fraction of its cost (docs/performance.md, "Control cycle").

Why: with the observer and PX4's allocation compiled, the interpreted controller was the
largest part of observer + controller + encode (~25 µs of 47 at load 4.6: three sliding
surfaces per loop, the saturations, the land detector, PX4's attitude P and rate PID in
attitude/rates mode, a 30-entry signals dict and four message objects per cycle).

How: :class:`CompiledNdiFtsmc` is an ``NdiFtsmc`` (same constructor, same methods, same
outputs) whose state lives in one preallocated float64 buffer and whose cycle is two calls
into machine code around the observer's own step: :func:`_pre` (input checks, the step, the
land detector) and :func:`_post` (the position filter, the outer and inner loops, the
saturations, anti-windup, the mixer's or PX4's realised wrench for the observer, the setpoint
and the 30 log signals into the buffer). Python then builds the setpoint and the estimate;
the signals are a :class:`CycleSignals` mapping over this cycle's values that becomes a dict
only when something reads it (the log formats its rows after the setpoint is sent).

Equivalence (tests/test_ndi_ftsmc_compiled.py): the kernels are the reference's scalar code
line by line, the same floating-point operations in the same order, Python's ``min``/``max``
written out with its semantics (NaN included), the same libm functions; measured equal to the
bit over closed-loop Case C flights in every output mode. What differs: a finite input so
large that CPython raises OverflowError in ``**`` (|error| ~1e150 m) gives inf here and is then
clipped like any other saturating value instead of becoming the safe setpoint; a division by
zero gives the safe setpoint with numba's message ("division by zero") instead of CPython's.

The observer stays a separate object (the fused kernel or the reference), called between the
two halves as the reference calls it, so the same controller object runs with either.
Without numba (``import numba`` fails) :func:`compiled_available` is False and
``make_ndi_ftsmc`` builds the reference; ``$COMPANION_CONTROLLER_BACKEND=reference`` asks for
it anywhere.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, MutableMapping
from typing import Any

import numpy as np

from .. import jit
from ..messages import (
    ActuatorTarget,
    AttitudeTarget,
    ControlOutput,
    Measurement,
    OutputMode,
    RatesTarget,
    StateEstimate,
    TrajectoryPoint,
)
from ..mixer import ROTOR_SPIN
from . import px4_allocation
from .ndi_ftsmc import (
    _DT_MAX_S,
    _DT_MIN_S,
    _DT_NOMINAL_S,
    LIFTOFF_CLEARANCE_M,
    RATE_LIMIT_GAIN_1_S,
    SIGNAL_NAMES,
    TAKEOFF_TILT_SLEW_RAD_S,
    NdiFtsmc,
    _finite3,
)

#: what make_ndi_ftsmc builds: "compiled" (this module, wherever numba imports), "reference"
#: (NdiFtsmc, interpreted: the specification), "auto". $COMPANION_CONTROLLER_BACKEND overrides.
CONTROLLER_BACKENDS = ("auto", "compiled", "reference")

# --- slots of the state (buf[0:N_STATE]) -------------------------------------------------------
S_T_PREV, S_T_PREV_OK = 0, 1
S_IPOS = 2            # ∫e of the position loop (3)
S_IATT = 5            # ∫e of the attitude loop (3)
S_ANGD_PREV = 8       # the previous commanded (φ_d, θ_d) (2) ...
S_ANGD_PREV_OK = 10   # ... 1.0 once there is one
S_DANGD = 11          # filtered Θ̇_d (2)
S_DDANGD = 13         # filtered Θ̈_d (2)
S_TAU = 15            # torque told to the observer (3)
S_THRUST = 18         # thrust told to the observer
S_OMEGA_R = 19        # net rotor speed (gyroscopic term)
S_YAW_SAFE = 20
S_Z_RESET, S_Z_RESET_OK = 21, 22
S_PF, S_PF_OK = 23, 26                 # the position filter's state (3), 1.0 once it has one
S_AIRBORNE, S_LANDED, S_TILT_NOW, S_CLIMB = 27, 28, 29, 30
S_CSL, S_CSL_OK = 31, 32               # climb since last landed (external detector)
S_FRESH = 33
S_RINT = 34           # PX4 model: rate integrator (3)
S_ANGACC = 37         # PX4 model: D-term angular acceleration (3)
S_LASTR, S_LASTR_OK = 40, 43           # PX4 model: previous rates (3)
S_SATP, S_SATN = 44, 47                # PX4 model: allocator saturation flags (3 + 3)
# this cycle's inputs, kept from _pre for _post
S_DT, S_GYRO_OK, S_T = 50, 51, 52
S_POS, S_VEL, S_EUL_M, S_GYRO = 53, 56, 59, 62
S_REF_P, S_REF_V, S_REF_A, S_REF_YAW, S_REF_YAW_RATE = 65, 68, 71, 74, 75
N_STATE = 76

# --- slots of the parameters (buf[O_PAR:O_PAR + N_PAR]) -----------------------------------------
(P_TILT_MAX, P_TAN_TILT, P_TILT_TAKEOFF, P_COS_TILT_FLOOR, P_T_MIN, P_T_MAX, P_A_MAX, P_NU_MAX,
 P_CANCEL_DRAG, P_GYRO_COMP, P_DAMP_COMP, P_FF_TAU, P_FF2, P_PF_GAIN, P_M, P_G, P_IR, P_B,
 P_ROT_T_MAX, P_THRUST_MAX_N, P_MIX_THRUST_MAX, P_MODE, P_PX4_MODEL, P_TILT80, P_YAW_W, P_RTAU_D,
 P_AIRMODE, P_THR_MDL_FAC) = range(28)
P_RATE_MAX = 28       # (3)
P_TAU_MAX = 31        # torque limit (3)
P_I = 34              # inertia (3)
P_CD1, P_CD2, P_CDAMP = 37, 40, 43     # drag and damping coefficients (3 each)
P_TAU_MAX_FULL = 46   # the mixer's torque range (3)
P_MIX_INV = 49        # (T, τ) → rotor thrust rows (4 × 4)
P_SPIN = 65           # rotor spin directions (4)
P_ATT_K, P_ATT_LIM = 69, 72            # PX4 attitude P gains, rate limits (3 each)
P_RP, P_RI, P_RD, P_RFF, P_RILIM = 75, 78, 81, 84, 87  # PX4 rate PID (3 each)
N_PAR = 90

# --- columns of one sliding-mode axis (buf[O_AX + 15 i ...], i = x, y, z, φ, θ, ψ) --------------
A_KP, A_KI, A_K, A_ETA, A_LAM, A_ALPHA, A_BETA, A_INV_PHI, A_K_IN, A_EPS, A_C1, A_C2, A_ILIM, A_IBAND, \
    A_VMAX = range(15)
N_AX = 15

# --- slots of the outputs (buf[O_OUT:O_OUT + N_OUT]) ------------------------------------------------
O_SIG = 0             # SIGNAL_NAMES, in order (30)
O_SP = 30             # the setpoint's vector: torque_norm, rates or the quaternion (4)
O_EST_POS, O_EST_VEL = 34, 37
N_OUT = 40
_N_SIG = len(SIGNAL_NAMES)

O_PAR = N_STATE
O_AX = O_PAR + N_PAR
O_OUT = O_AX + 6 * N_AX
O_WORK = O_OUT + N_OUT                 # the allocator's two 4-vectors
N_BUF = O_WORK + 8

# modes in P_MODE
M_ACTUATORS, M_RATES, M_ATTITUDE = 0, 1, 2
# what the kernels return
OK, NONFINITE_INPUT, OBSERVER_NOT_FINITE, NONFINITE_COMMAND = 0, 1, 2, 3
_FAULTS = {NONFINITE_INPUT: "non-finite input", OBSERVER_NOT_FINITE: "observer output not finite",
           NONFINITE_COMMAND: "non-finite command"}

_TWO_PI = 2.0 * math.pi
_DEG = math.pi / 180.0
assert _N_SIG == O_SP


def compiled_available() -> bool:
    """Whether the compiled kernels can be used here (numba importable)."""
    return jit.available()


# --- the kernels: the reference's code (ndi_ftsmc.py, cascaded_pid.py, mixer.py), scalar ---------
def _pmin(a, b):
    # Python's min(a, b): b only if b < a (NaN as Python orders it)
    return b if b < a else a     # noqa: FURB136


def _pmax(a, b):
    # Python's max(a, b): b only if b > a
    return b if b > a else a     # noqa: FURB136


def _clip(v, lo, hi):
    return lo if v < lo else (hi if v > hi else v)   # noqa: FURB136 - NaN passes, as the reference's


def _wrap_pi(a):
    return (a + math.pi) % _TWO_PI - math.pi


def _smc(ax, i, e, de, ie):
    """ndi_ftsmc._smc on axis i of the table ``ax``."""
    b = i * N_AX
    ae = e if e >= 0.0 else -e
    lam = ax[b + A_LAM]
    if lam != 0.0:
        if ae >= ax[b + A_EPS]:
            pa = ae ** ax[b + A_ALPHA]
            term = lam * (pa if e >= 0.0 else -pa)
            dterm = lam * ax[b + A_ALPHA] * pa / ae
        else:
            term = lam * (ax[b + A_C1] * e + ax[b + A_C2] * e * ae)
            dterm = lam * (ax[b + A_C1] + 2.0 * ax[b + A_C2] * ae)
    else:
        term = 0.0
        dterm = 0.0
    vpart = ax[b + A_KP] * e + ax[b + A_KI] * ie + term
    dpart = ax[b + A_KP] * de + ax[b + A_KI] * e + dterm * de
    vm = ax[b + A_VMAX]
    if vpart > vm:
        vpart = vm
        dpart = 0.0
    elif vpart < -vm:
        vpart = -vm
        dpart = 0.0
    s = de + vpart
    x = s * ax[b + A_INV_PHI]
    if x > 1.0:
        reach = ax[b + A_K] + ax[b + A_ETA] * s ** ax[b + A_BETA]
    elif x < -1.0:
        reach = -ax[b + A_K] - ax[b + A_ETA] * (-s) ** ax[b + A_BETA]
    else:
        reach = ax[b + A_K_IN] * x
    return s, vpart, dpart + reach


def _integrate(ax, i, e):
    """ndi_ftsmc._integrate (anti-windup: inside the band, the proportional part unclipped)."""
    b = i * N_AX
    if e > ax[b + A_IBAND] or e < -ax[b + A_IBAND]:
        return False
    v = ax[b + A_KP] * e
    return -ax[b + A_VMAX] < v < ax[b + A_VMAX]


def _integrate_into(st, slot, ax, i, e, dt):
    if _integrate(ax, i, e):
        lim = ax[i * N_AX + A_ILIM]
        st[slot] = _clip(st[slot] + e * dt, -lim, lim)


def _qmul(aw, ax_, ay, az, bw, bx, by, bz):
    return (aw * bw - ax_ * bx - ay * by - az * bz,
            aw * bx + ax_ * bw + ay * bz - az * by,
            aw * by - ax_ * bz + ay * bw + az * bx,
            aw * bz + ax_ * by - ay * bx + az * bw)


def _euler_to_quat(phi, theta, psi):
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _qnorm(w, x, y, z):
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (w / n, x / n, y / n, z / n)


def _quat_between(s0, s1, s2, d0, d1, d2):
    """cascaded_pid._quat_between: shortest rotation taking unit vector s to d."""
    cx = s1 * d2 - s2 * d1
    cy = s2 * d0 - s0 * d2
    cz = s0 * d1 - s1 * d0
    dot = s0 * d0 + s1 * d1 + s2 * d2
    if math.sqrt(cx * cx + cy * cy + cz * cz) < 1e-5 and dot < 0.0:
        a0, a1, a2 = abs(s0), abs(s1), abs(s2)
        if a0 < a1:
            if a0 < a2:
                v0, v1, v2 = 1.0, 0.0, 0.0
            else:
                v0, v1, v2 = 0.0, 0.0, 1.0
        elif a1 < a2:
            v0, v1, v2 = 0.0, 1.0, 0.0
        else:
            v0, v1, v2 = 0.0, 0.0, 1.0
        cx = s1 * v2 - s2 * v1
        cy = s2 * v0 - s0 * v2
        cz = s0 * v1 - s1 * v0
        return _qnorm(0.0, cx, cy, cz)
    return _qnorm(dot + 1.0, cx, cy, cz)


def _px4_attitude(par, w, x, y, z, dw, dx, dy, dz, yaw_rate_ff):
    """cascaded_pid.AttitudeController.update: (attitude q, setpoint qd, yaw-rate ff) → rates."""
    # e_z, e_z_d: body z axis in the world frame (third column of R(q))
    ez0, ez1, ez2 = 2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)
    ed0, ed1, ed2 = 2.0 * (dx * dz + dw * dy), 2.0 * (dy * dz - dw * dx), 1.0 - 2.0 * (dx * dx + dy * dy)
    r0, r1, r2, r3 = _quat_between(ez0, ez1, ez2, ed0, ed1, ed2)
    if abs(r1) > 1.0 - 1e-5 or abs(r2) > 1.0 - 1e-5:
        r0, r1, r2, r3 = dw, dx, dy, dz
    else:
        r0, r1, r2, r3 = _qmul(r0, r1, r2, r3, w, x, y, z)
    y0, y1, y2, y3 = _qmul(r0, -r1, -r2, -r3, dw, dx, dy, dz)
    if y0 < 0.0:
        y0, y1, y2, y3 = -y0, -y1, -y2, -y3
    c0 = _pmin(_pmax(y0, -1.0), 1.0)
    c3 = _pmin(_pmax(y3, -1.0), 1.0)
    yw = par[P_YAW_W]
    q0, q1, q2, q3 = _qmul(r0, r1, r2, r3, math.cos(yw * math.acos(c0)), 0.0, 0.0, math.sin(yw * math.asin(c3)))
    e0, e1, e2, e3 = _qmul(w, -x, -y, -z, q0, q1, q2, q3)
    s = 2.0 if e0 >= 0.0 else -2.0
    rx = s * e1 * par[P_ATT_K]
    ry = s * e2 * par[P_ATT_K + 1]
    rz = s * e3 * par[P_ATT_K + 2]
    if yaw_rate_ff != 0.0:
        rx += 2.0 * (x * z - w * y) * yaw_rate_ff
        ry += 2.0 * (y * z + w * x) * yaw_rate_ff
        rz += (1.0 - 2.0 * (x * x + y * y)) * yaw_rate_ff
    l0, l1, l2 = par[P_ATT_LIM], par[P_ATT_LIM + 1], par[P_ATT_LIM + 2]
    return (_pmin(_pmax(rx, -l0), l0), _pmin(_pmax(ry, -l1), l1), _pmin(_pmax(rz, -l2), l2))


def _px4_rate(st, par, g0, g1, g2, sp0, sp1, sp2, dt, landed):
    """cascaded_pid.RateController.update (the D term on the low-passed derivative made here)."""
    if st[S_LASTR_OK] != 0.0:
        b = dt / (dt + par[P_RTAU_D])
        st[S_ANGACC] += b * ((g0 - st[S_LASTR]) / dt - st[S_ANGACC])
        st[S_ANGACC + 1] += b * ((g1 - st[S_LASTR + 1]) / dt - st[S_ANGACC + 1])
        st[S_ANGACC + 2] += b * ((g2 - st[S_LASTR + 2]) / dt - st[S_ANGACC + 2])
    st[S_LASTR] = g0
    st[S_LASTR + 1] = g1
    st[S_LASTR + 2] = g2
    st[S_LASTR_OK] = 1.0
    e0, e1, e2 = sp0 - g0, sp1 - g1, sp2 - g2
    o0 = par[P_RP] * e0 + st[S_RINT] - par[P_RD] * st[S_ANGACC] + par[P_RFF] * sp0
    o1 = par[P_RP + 1] * e1 + st[S_RINT + 1] - par[P_RD + 1] * st[S_ANGACC + 1] + par[P_RFF + 1] * sp1
    o2 = par[P_RP + 2] * e2 + st[S_RINT + 2] - par[P_RD + 2] * st[S_ANGACC + 2] + par[P_RFF + 2] * sp2
    if not landed:
        inv400 = 1.0 / (400.0 * _DEG)
        for k in range(3):
            e = e0 if k == 0 else (e1 if k == 1 else e2)
            if st[S_SATP + k] != 0.0 and e > 0.0:
                e = 0.0
            if st[S_SATN + k] != 0.0 and e < 0.0:
                e = 0.0
            f = e * inv400
            f = 1.0 - f * f
            if f < 0.0:   # noqa: PLR1730 - the reference's code, line by line
                f = 0.0
            v = st[S_RINT + k] + f * par[P_RI + k] * e * dt
            if math.isfinite(v):
                lim = par[P_RILIM + k]
                st[S_RINT + k] = _pmin(_pmax(v, -lim), lim)
    return o0, o1, o2


def _motor_commands(thrust_norm, tq0, tq1, tq2):
    """Mixer.motor_commands: normalised (thrust, torque) → motor commands, desaturated."""
    t = _pmin(1.0, _pmax(0.0, thrust_norm))
    r = _pmin(1.0, _pmax(-1.0, tq0))
    p = _pmin(1.0, _pmax(-1.0, tq1))
    y = _pmin(1.0, _pmax(-1.0, tq2))
    rp0, rp1, rp2, rp3 = 0.5 * (p - r), 0.5 * (r - p), 0.5 * (r + p), 0.5 * (-r - p)
    hi = _pmax(_pmax(_pmax(rp0, rp1), rp2), rp3)
    lo = _pmin(_pmin(_pmin(rp0, rp1), rp2), rp3)
    span = hi - lo
    if span > 1.0:
        rp0, rp1, rp2, rp3 = rp0 / span, rp1 / span, rp2 / span, rp3 / span
        hi = _pmax(_pmax(_pmax(rp0, rp1), rp2), rp3)
        lo = _pmin(_pmin(_pmin(rp0, rp1), rp2), rp3)
    t = _pmin(_pmax(t, -lo), 1.0 - hi)
    yp, yn = 0.5 * y, -0.5 * y
    scale = 1.0
    for i in range(4):
        rp = rp0 if i == 0 else (rp1 if i == 1 else (rp2 if i == 2 else rp3))
        ys = yp if i < 2 else yn
        base = t + rp
        if ys > 0 and base + ys > 1.0:
            scale = _pmin(scale, (1.0 - base) / ys)
        elif ys < 0 and base + ys < 0.0:
            scale = _pmin(scale, -base / ys)
    scale = _pmax(0.0, scale)
    return (_pmin(1.0, _pmax(0.0, t + rp0 + scale * yp)), _pmin(1.0, _pmax(0.0, t + rp1 + scale * yp)),
            _pmin(1.0, _pmax(0.0, t + rp2 + scale * yn)), _pmin(1.0, _pmax(0.0, t + rp3 + scale * yn)))


def _land_detect(st, override, pz, vx, vy, vz, dt):
    """NdiFtsmc._land_detect; override −1 = None (the built-in heuristic), 0 = False, 1 = True."""
    if override >= 0:
        if override == 1:
            st[S_CSL] = 0.0
            st[S_CSL_OK] = 1.0
            return True
        if st[S_CSL_OK] != 0.0:
            c = st[S_CSL]
            c -= vz * dt
            if c < LIFTOFF_CLEARANCE_M and not (st[S_Z_RESET_OK] != 0.0 and st[S_Z_RESET] - pz > 0.5):
                st[S_CSL] = c
                return True
            st[S_CSL_OK] = 0.0
        return False
    if st[S_AIRBORNE] != 0.0:
        return False
    if st[S_Z_RESET_OK] == 0.0:
        st[S_Z_RESET] = pz
        st[S_Z_RESET_OK] = 1.0
    zr = st[S_Z_RESET]
    st[S_CLIMB] -= vz * dt
    if abs(vx) > 0.1 or abs(vy) > 0.1 or vz > 0.1 or st[S_CLIMB] > LIFTOFF_CLEARANCE_M or zr - pz > 0.5:
        st[S_AIRBORNE] = 1.0
        return False
    return True


def _pre(buf, full, override, t, px, py, pz, vx, vy, vz, e0, e1, e2, g0, g1, g2,
         r0, r1, r2, r3, r4, r5, r6, r7, r8, yaw, yaw_rate):
    """The cycle up to the observer (NdiFtsmc._update, or _update_attitude if not ``full``):
    input checks, the step, the land detector. r0..r8, yaw, yaw_rate: the reference's
    position, velocity, acceleration, yaw and yaw rate; for update_attitude (φ_d, θ_d, ψ_d,
    ψ̇_d, thrust_norm, 0 …). Returns (status, dt, landed, gyro_ok, the observer's τ, T)."""
    st = buf[0:N_STATE]
    fin = math.isfinite
    if not (fin(t) and fin(px) and fin(py) and fin(pz) and fin(vx) and fin(vy) and fin(vz)
            and fin(e0) and fin(e1) and fin(e2) and fin(r0) and fin(r1) and fin(r2) and fin(r3) and fin(r4)
            and fin(r5) and fin(r6) and fin(r7) and fin(r8) and fin(yaw) and fin(yaw_rate)):
        return (float(NONFINITE_INPUT), 0.0, 0.0, 0.0, st[S_TAU], st[S_TAU + 1], st[S_TAU + 2], st[S_THRUST])
    gyro_ok = fin(g0) and fin(g1) and fin(g2)
    # _step_dt (messages.elapsed_s: the interval rounded to the µs)
    tp_ok = st[S_T_PREV_OK] != 0.0
    if not tp_ok:
        dt = _DT_NOMINAL_S
    else:
        d = t - st[S_T_PREV]
        dt = round(d * 1e6) * 1e-6 if d == d and abs(d) < 1e9 else d   # noqa: PLR0124 - NaN test
    if not (dt >= _DT_MIN_S):
        dt = _DT_MIN_S if tp_ok and dt >= 0.0 else _DT_NOMINAL_S
    elif dt > _DT_MAX_S:
        dt = _DT_MAX_S
    st[S_T_PREV] = t
    st[S_T_PREV_OK] = 1.0
    if full:
        st[S_FRESH] = 0.0
    landed = _land_detect(st, override, pz, vx, vy, vz, dt)
    st[S_LANDED] = 1.0 if landed else 0.0
    if full and landed and override >= 0 and vz > 0.0:
        vz = 0.0     # the ground holds the vehicle: a measured descent is the estimator's error
    st[S_DT] = dt
    st[S_GYRO_OK] = 1.0 if gyro_ok else 0.0
    st[S_T] = t
    st[S_POS] = px
    st[S_POS + 1] = py
    st[S_POS + 2] = pz
    st[S_VEL] = vx
    st[S_VEL + 1] = vy
    st[S_VEL + 2] = vz
    st[S_EUL_M] = e0
    st[S_EUL_M + 1] = e1
    st[S_EUL_M + 2] = e2
    st[S_GYRO] = g0
    st[S_GYRO + 1] = g1
    st[S_GYRO + 2] = g2
    st[S_REF_P] = r0
    st[S_REF_P + 1] = r1
    st[S_REF_P + 2] = r2
    st[S_REF_V] = r3
    st[S_REF_V + 1] = r4
    st[S_REF_V + 2] = r5
    st[S_REF_A] = r6
    st[S_REF_A + 1] = r7
    st[S_REF_A + 2] = r8
    st[S_REF_YAW] = yaw
    st[S_REF_YAW_RATE] = yaw_rate
    return (float(OK), dt, 1.0 if landed else 0.0, 1.0 if gyro_ok else 0.0,
            st[S_TAU], st[S_TAU + 1], st[S_TAU + 2], st[S_THRUST])


def _inner(buf, alc, phi, th, psi, p, q, r, phi_d, theta_d, psi_d, dpsi_d, thrust, has_obs, obs_healthy,
           sx, sy, sz, ax_, ay_, az_, tilt_lim, thr_lim, has_quat, qw, qx, qy, qz):
    """NdiFtsmc._inner_loop (+ _model_px4_torque): the attitude loop, the setpoint, the
    wrench told to the observer; the signals and the setpoint into the output slots."""
    st = buf[0:N_STATE]
    par = buf[O_PAR:O_PAR + N_PAR]
    axt = buf[O_AX:O_AX + 6 * N_AX]
    out = buf[O_OUT:O_OUT + N_OUT]
    dt = st[S_DT]
    landed = st[S_LANDED] != 0.0
    gyro_ok = st[S_GYRO_OK] != 0.0
    cphi, sphi = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(th), math.sin(th)
    # Feed-forward Θ̇_d of the commanded roll/pitch: low-passed finite difference.
    ff_tau = par[P_FF_TAU]
    if ff_tau > 0.0 and st[S_ANGD_PREV_OK] != 0.0:
        k = dt / (ff_tau + dt)
        o0, o1 = st[S_DANGD], st[S_DANGD + 1]
        st[S_DANGD] += k * ((phi_d - st[S_ANGD_PREV]) / dt - o0)
        st[S_DANGD + 1] += k * ((theta_d - st[S_ANGD_PREV + 1]) / dt - o1)
        if par[P_FF2] != 0.0:
            st[S_DDANGD] += k * ((st[S_DANGD] - o0) / dt - st[S_DDANGD])
            st[S_DDANGD + 1] += k * ((st[S_DANGD + 1] - o1) / dt - st[S_DDANGD + 1])
    st[S_ANGD_PREV] = phi_d
    st[S_ANGD_PREV + 1] = theta_d
    st[S_ANGD_PREV_OK] = 1.0
    dd0, dd1 = st[S_DANGD], st[S_DANGD + 1]
    ddd0, ddd1 = st[S_DDANGD], st[S_DDANGD + 1]

    tth = sth / cth
    bq = q * sphi + r * cphi
    aq = q * cphi - r * sphi
    dphi = p + tth * bq
    dth = aq
    dpsi = bq / cth
    e1 = phi_d - phi
    e2 = theta_d - th
    e3 = _wrap_pi(psi_d - psi)
    s1, v1, n1 = _smc(axt, 3, e1, dd0 - dphi, st[S_IATT])
    s2, v2, n2 = _smc(axt, 4, e2, dd1 - dth, st[S_IATT + 1])
    s3, v3, n3 = _smc(axt, 5, e3, dpsi_d - dpsi, st[S_IATT + 2])
    d1c, d2c, d3c = dd0 + v1, dd1 + v2, dpsi_d + v3
    rm0, rm1, rm2 = par[P_RATE_MAX], par[P_RATE_MAX + 1], par[P_RATE_MAX + 2]
    p_cmd = _clip(d1c - sth * d3c, -rm0, rm0)
    q_cmd = _clip(cphi * d2c + sphi * cth * d3c, -rm1, rm1)
    r_cmd = _clip(-sphi * d2c + cphi * cth * d3c, -rm2, rm2)
    numax = par[P_NU_MAX]
    nu1 = _clip(ddd0 + n1, -numax, numax)
    nu2 = _clip(ddd1 + n2, -numax, numax)
    nu3 = _clip(n3, -numax, numax)
    c2t = cth * cth
    g1 = dphi * tth * aq + dth * bq / c2t
    g2 = -dphi * bq
    g3 = dphi * aq / cth + dth * bq * sth / c2t
    h1, h2, h3 = nu1 - g1, nu2 - g2, nu3 - g3
    wd1 = h1 - sth * h3
    wd2 = cphi * h2 + sphi * cth * h3
    wd3 = -sphi * h2 + cphi * cth * h3
    kr = RATE_LIMIT_GAIN_1_S
    wd1 = _clip(wd1, kr * (-rm0 - p), kr * (rm0 - p))
    wd2 = _clip(wd2, kr * (-rm1 - q), kr * (rm1 - q))
    wd3 = _clip(wd3, kr * (-rm2 - r), kr * (rm2 - r))
    ix, iy, iz = par[P_I], par[P_I + 1], par[P_I + 2]
    tx = ix * wd1 + q * r * (iz - iy)
    ty = iy * wd2 + p * r * (ix - iz)
    tz = iz * wd3 + p * q * (iy - ix)
    if par[P_GYRO_COMP] != 0.0:
        hr = par[P_IR] * st[S_OMEGA_R]
        tx += hr * q
        ty -= hr * p
    if par[P_DAMP_COMP] != 0.0:
        tx += par[P_CDAMP] * p
        ty += par[P_CDAMP + 1] * q
        tz += par[P_CDAMP + 2] * r
    tm0, tm1, tm2 = par[P_TAU_MAX], par[P_TAU_MAX + 1], par[P_TAU_MAX + 2]
    tq_lim = 0.0
    if tx > tm0 or tx < -tm0 or ty > tm1 or ty < -tm1 or tz > tm2 or tz < -tm2:
        tq_lim = 1.0
        tx = _clip(tx, -tm0, tm0)
        ty = _clip(ty, -tm1, tm1)
        tz = _clip(tz, -tm2, tm2)
    fin = math.isfinite
    if not (fin(tx) and fin(ty) and fin(tz) and fin(thrust) and fin(phi_d) and fin(theta_d)):
        return NONFINITE_COMMAND
    if landed:
        st[S_IATT] = 0.0
        st[S_IATT + 1] = 0.0
        st[S_IATT + 2] = 0.0
    elif tq_lim == 0.0:
        _integrate_into(st, S_IATT, axt, 3, e1, dt)
        _integrate_into(st, S_IATT + 1, axt, 4, e2, dt)
        _integrate_into(st, S_IATT + 2, axt, 5, e3, dt)
    px4_model = par[P_PX4_MODEL] != 0.0
    tmf0, tmf1, tmf2 = par[P_TAU_MAX_FULL], par[P_TAU_MAX_FULL + 1], par[P_TAU_MAX_FULL + 2]
    if not has_obs:
        st[S_TAU] = tx
        st[S_TAU + 1] = ty
        st[S_TAU + 2] = tz
        st[S_THRUST] = thrust
    elif not px4_model:
        # observer.realised_wrench: what the X mixer will really ask of the rotors
        mtm = par[P_MIX_THRUST_MAX]
        u0, u1, u2, u3 = _motor_commands(thrust / mtm, tx / tmf0, ty / tmf1, tz / tmf2)
        t_r = (u0 + u1 + u2 + u3) / 4.0
        st[S_THRUST] = t_r * mtm
        st[S_TAU] = 0.5 * (-u0 + u1 + u2 - u3) * tmf0
        st[S_TAU + 1] = 0.5 * (u0 - u1 + u2 - u3) * tmf1
        st[S_TAU + 2] = 0.5 * (u0 + u1 - u2 - u3) * tmf2
    if par[P_GYRO_COMP] != 0.0:
        b = par[P_B]
        trm = par[P_ROT_T_MAX]
        om = 0.0
        for i in range(4):
            o = P_MIX_INV + 4 * i
            ti = par[o] * thrust + par[o + 1] * tx + par[o + 2] * ty + par[o + 3] * tz
            ti = 0.0 if ti < 0.0 else (trm if ti > trm else ti)   # noqa: FURB136
            om += par[P_SPIN + i] * math.sqrt(ti / b)
        st[S_OMEGA_R] = om

    # --- setpoint ------------------------------------------------------------------------------
    thrust_norm = thrust / par[P_THRUST_MAX_N]
    mode = par[P_MODE]
    if mode == M_ACTUATORS:
        out[O_SP] = tx / tmf0
        out[O_SP + 1] = ty / tmf1
        out[O_SP + 2] = tz / tmf2
    elif mode == M_RATES:
        out[O_SP] = p_cmd
        out[O_SP + 1] = q_cmd
        out[O_SP + 2] = r_cmd
    else:
        a0, a1, a2, a3 = _euler_to_quat(phi_d, theta_d, psi_d)
        out[O_SP] = a0
        out[O_SP + 1] = a1
        out[O_SP + 2] = a2
        out[O_SP + 3] = a3
    if has_obs and px4_model:
        # _model_px4_torque: PX4's attitude P (attitude mode), rate PID and allocation
        if mode == M_ATTITUDE:
            if not has_quat:
                qw, qx, qy, qz = _euler_to_quat(st[S_EUL_M], st[S_EUL_M + 1], st[S_EUL_M + 2])
            rs0, rs1, rs2 = _px4_attitude(par, qw, qx, qy, qz, out[O_SP], out[O_SP + 1], out[O_SP + 2],
                                          out[O_SP + 3], dpsi_d)
        else:
            rs0, rs1, rs2 = p_cmd, q_cmd, r_cmd
        if gyro_ok:
            gr0, gr1, gr2 = st[S_GYRO], st[S_GYRO + 1], st[S_GYRO + 2]
        else:
            gr0, gr1, gr2 = p, q, r
        n0, n1_, n2_ = _px4_rate(st, par, gr0, gr1, gr2, rs0, rs1, rs2, dt, landed)
        work = buf[O_WORK:O_WORK + 8]
        sp_w = work[0:4]
        u_w = work[4:8]
        flags = px4_allocation._allocate_k(alc, int(par[P_AIRMODE]), par[P_THR_MDL_FAC],
                                           _pmin(1.0, _pmax(0.0, thrust_norm)), n0, n1_, n2_, sp_w, u_w)
        for j in range(3):
            st[S_SATP + j] = 1.0 if flags & (1 << j) else 0.0
            st[S_SATN + j] = 1.0 if flags & (8 << j) else 0.0
        u0, u1, u2, u3 = u_w[0], u_w[1], u_w[2], u_w[3]
        t_r = (u0 + u1 + u2 + u3) / 4.0
        st[S_THRUST] = t_r * par[P_THRUST_MAX_N]
        st[S_TAU] = 0.5 * (-u0 + u1 + u2 - u3) * tmf0
        st[S_TAU + 1] = 0.5 * (u0 - u1 + u2 - u3) * tmf1
        st[S_TAU + 2] = 0.5 * (u0 + u1 - u2 - u3) * tmf2

    # --- the signals, in SIGNAL_NAMES's order -------------------------------------------------
    out[0] = sx
    out[1] = sy
    out[2] = sz
    out[3] = s1
    out[4] = s2
    out[5] = s3
    out[6] = ax_
    out[7] = ay_
    out[8] = az_
    out[9] = nu1
    out[10] = nu2
    out[11] = nu3
    out[12] = phi_d
    out[13] = theta_d
    out[14] = psi_d
    out[15] = p_cmd
    out[16] = q_cmd
    out[17] = r_cmd
    out[18] = tx
    out[19] = ty
    out[20] = tz
    out[21] = thrust
    out[22] = thrust_norm
    out[23] = tilt_lim
    out[24] = thr_lim
    out[25] = tq_lim
    out[26] = 1.0 if landed else 0.0
    out[27] = obs_healthy
    out[28] = 0.0 if gyro_ok else 1.0
    out[29] = 1.0
    return OK


def _post(buf, alc, has_obs, obs_healthy, phi, th, psi, p, q, r, has_quat, qw, qx, qy, qz):
    """NdiFtsmc._update after the observer: the position filter, the outer loop, then _inner."""
    st = buf[0:N_STATE]
    par = buf[O_PAR:O_PAR + N_PAR]
    axt = buf[O_AX:O_AX + 6 * N_AX]
    out = buf[O_OUT:O_OUT + N_OUT]
    fin = math.isfinite
    if has_obs and not (fin(phi) and fin(th) and fin(psi) and fin(p) and fin(q) and fin(r)):
        return OBSERVER_NOT_FINITE
    st[S_YAW_SAFE] = psi
    dt = st[S_DT]
    landed = st[S_LANDED] != 0.0
    vx, vy, vz = st[S_VEL], st[S_VEL + 1], st[S_VEL + 2]
    # the position pre-filter (position_filter.PositionFilter.update)
    gain = par[P_PF_GAIN]
    if gain <= 0.0:
        fx, fy, fz = st[S_POS], st[S_POS + 1], st[S_POS + 2]
    else:
        if st[S_PF_OK] == 0.0:
            st[S_PF] = st[S_POS]
            st[S_PF + 1] = st[S_POS + 1]
            st[S_PF + 2] = st[S_POS + 2]
            st[S_PF_OK] = 1.0
        else:
            k = gain * dt
            if k > 1.0:   # noqa: PLR1730
                k = 1.0
            for i in range(3):
                v = st[S_VEL + i] * dt
                st[S_PF + i] += v + k * (st[S_POS + i] - st[S_PF + i] - v)
        fx, fy, fz = st[S_PF], st[S_PF + 1], st[S_PF + 2]
    out[O_EST_POS] = fx
    out[O_EST_POS + 1] = fy
    out[O_EST_POS + 2] = fz
    out[O_EST_VEL] = vx
    out[O_EST_VEL + 1] = vy
    out[O_EST_VEL + 2] = vz

    # --- outer loop: virtual accelerations -------------------------------------------------
    amax = par[P_A_MAX]
    ex, ey, ez = st[S_REF_P] - fx, st[S_REF_P + 1] - fy, st[S_REF_P + 2] - fz
    sx, _, ux = _smc(axt, 0, ex, st[S_REF_V] - vx, st[S_IPOS])
    sy, _, uy = _smc(axt, 1, ey, st[S_REF_V + 1] - vy, st[S_IPOS + 1])
    sz, _, uz = _smc(axt, 2, ez, st[S_REF_V + 2] - vz, st[S_IPOS + 2])
    ax_ = _clip(st[S_REF_A] + ux, -amax, amax)
    ay_ = _clip(st[S_REF_A + 1] + uy, -amax, amax)
    az_ = _clip(st[S_REF_A + 2] + uz, -amax, amax)
    m = par[P_M]
    wx, wy, wz = -m * ax_, -m * ay_, m * (par[P_G] - az_)
    if par[P_CANCEL_DRAG] != 0.0:
        wx += par[P_CD1] * vx + par[P_CD2] * abs(vx) * vx
        wy += par[P_CD1 + 1] * vy + par[P_CD2 + 1] * abs(vy) * vy
        wz += par[P_CD1 + 2] * vz + par[P_CD2 + 2] * abs(vz) * vz
    if landed:
        wx = 0.0
        wy = 0.0
    tilt_lim = 0.0
    thr_lim = 0.0
    t_min = par[P_T_MIN]
    tmax = par[P_T_MAX]
    if wz < t_min:
        wz = t_min
        thr_lim = 1.0
    if wz > tmax:
        wz = tmax
        thr_lim = 1.0
    tilt_max = par[P_TILT_MAX]
    if landed:
        st[S_TILT_NOW] = par[P_TILT_TAKEOFF]
        tan_tilt = math.tan(st[S_TILT_NOW])
    elif st[S_TILT_NOW] < tilt_max:
        st[S_TILT_NOW] = _pmin(tilt_max, st[S_TILT_NOW] + TAKEOFF_TILT_SLEW_RAD_S * dt)
        tan_tilt = math.tan(st[S_TILT_NOW])
    else:
        tan_tilt = par[P_TAN_TILT]
    wh = math.sqrt(wx * wx + wy * wy)
    wh_max = wz * tan_tilt
    h_room = math.sqrt(_pmax(0.0, tmax * tmax - wz * wz))
    if h_room < wh_max:   # noqa: PLR1730
        wh_max = h_room
    if wh > wh_max:
        k = wh_max / wh
        wx *= k
        wy *= k
        tilt_lim = 1.0
    tn = math.sqrt(wx * wx + wy * wy + wz * wz)
    psi_d = st[S_REF_YAW]
    cpd, spd = math.cos(psi_d), math.sin(psi_d)
    ux_n, uy_n, uz_n = wx / tn, wy / tn, wz / tn
    phi_d = math.asin(_clip(ux_n * spd - uy_n * cpd, -1.0, 1.0))
    theta_d = math.atan2(ux_n * cpd + uy_n * spd, uz_n)
    cc = math.cos(phi) * math.cos(th)
    if cc < par[P_COS_TILT_FLOOR]:   # noqa: PLR1730
        cc = par[P_COS_TILT_FLOOR]
    thrust = wz / cc
    if thrust > tmax:
        thrust = tmax
        thr_lim = 1.0
    elif thrust < t_min:
        thrust = t_min
        thr_lim = 1.0
    if landed:
        st[S_IPOS] = 0.0
        st[S_IPOS + 1] = 0.0
        st[S_IPOS + 2] = 0.0
    elif tilt_lim == 0.0:
        _integrate_into(st, S_IPOS, axt, 0, ex, dt)
        _integrate_into(st, S_IPOS + 1, axt, 1, ey, dt)
    if thr_lim == 0.0:
        _integrate_into(st, S_IPOS + 2, axt, 2, ez, dt)
    return _inner(buf, alc, phi, th, psi, p, q, r, phi_d, theta_d, psi_d, st[S_REF_YAW_RATE], thrust, has_obs,
                  obs_healthy, sx, sy, sz, ax_, ay_, az_, tilt_lim, thr_lim, has_quat, qw, qx, qy, qz)


def _post_attitude(buf, alc, has_obs, obs_healthy, phi, th, psi, p, q, r, has_quat, qw, qx, qy, qz):
    """NdiFtsmc._update_attitude after the observer: the commanded attitude and thrust (kept by
    _pre in the reference's slots: φ_d, θ_d, ψ_d, ψ̇_d, thrust_norm), then _inner."""
    st = buf[0:N_STATE]
    par = buf[O_PAR:O_PAR + N_PAR]
    fin = math.isfinite
    if has_obs and not (fin(phi) and fin(th) and fin(psi) and fin(p) and fin(q) and fin(r)):
        return OBSERVER_NOT_FINITE
    st[S_YAW_SAFE] = psi
    thr_lim = 0.0
    thrust = st[S_REF_V + 1] * par[P_THRUST_MAX_N]
    if thrust > par[P_T_MAX] or thrust < par[P_T_MIN]:
        thrust = _clip(thrust, par[P_T_MIN], par[P_T_MAX])
        thr_lim = 1.0
    tilt = par[P_TILT80]
    phi_d = _clip(st[S_REF_P], -tilt, tilt)
    theta_d = _clip(st[S_REF_P + 1], -tilt, tilt)
    return _inner(buf, alc, phi, th, psi, p, q, r, phi_d, theta_d, _wrap_pi(st[S_REF_P + 2]), st[S_REF_V], thrust,
                  has_obs, obs_healthy, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, thr_lim, has_quat, qw, qx, qy, qz)


_F = "float64"
_SIG_POST = f"int64(float64[::1], float64[:, ::1], boolean, {', '.join([_F] * 7)}, boolean, {', '.join([_F] * 4)})"
if jit.available():  # without numba make_ndi_ftsmc builds the reference
    _inl = {"inline": "always"}
    _pmin = jit.njit_cached("float64(float64, float64)", **_inl)(_pmin)
    _pmax = jit.njit_cached("float64(float64, float64)", **_inl)(_pmax)
    _clip = jit.njit_cached("float64(float64, float64, float64)", **_inl)(_clip)
    _wrap_pi = jit.njit_cached("float64(float64)", **_inl)(_wrap_pi)
    _smc = jit.njit_cached("UniTuple(float64, 3)(float64[::1], int64, float64, float64, float64)")(_smc)
    _integrate = jit.njit_cached("boolean(float64[::1], int64, float64)", **_inl)(_integrate)
    _integrate_into = jit.njit_cached("void(float64[::1], int64, float64[::1], int64, float64, float64)")(
        _integrate_into)
    _qmul = jit.njit_cached(f"UniTuple(float64, 4)({', '.join([_F] * 8)})", **_inl)(_qmul)
    _euler_to_quat = jit.njit_cached("UniTuple(float64, 4)(float64, float64, float64)")(_euler_to_quat)
    _qnorm = jit.njit_cached("UniTuple(float64, 4)(float64, float64, float64, float64)")(_qnorm)
    _quat_between = jit.njit_cached(f"UniTuple(float64, 4)({', '.join([_F] * 6)})")(_quat_between)
    _px4_attitude = jit.njit_cached(f"UniTuple(float64, 3)(float64[::1], {', '.join([_F] * 9)})")(_px4_attitude)
    _px4_rate = jit.njit_cached(f"UniTuple(float64, 3)(float64[::1], float64[::1], {', '.join([_F] * 7)}, "
                                "boolean)")(_px4_rate)
    _motor_commands = jit.njit_cached("UniTuple(float64, 4)(float64, float64, float64, float64)")(_motor_commands)
    _land_detect = jit.njit_cached("boolean(float64[::1], int64, float64, float64, float64, float64, float64)")(
        _land_detect)
    _pre = jit.njit_cached(f"UniTuple(float64, 8)(float64[::1], boolean, int64, {', '.join([_F] * 24)})")(_pre)
    _inner = jit.njit_cached(f"int64(float64[::1], float64[:, ::1], {', '.join([_F] * 11)}, boolean, "
                             f"{', '.join([_F] * 9)}, boolean, {', '.join([_F] * 4)})")(_inner)
    _post = jit.njit_cached(_SIG_POST)(_post)
    _post_attitude = jit.njit_cached(_SIG_POST)(_post_attitude)


# --- the log's signals, a dict only when read ----------------------------------------------------
class CycleSignals(MutableMapping):
    """One cycle's log signals: the controller's values (a list, in SIGNAL_NAMES's order) and
    the observer's (a dict, or a callable that makes it), made into a dict the first time
    anything reads them. Values are this cycle's: the list and the observer's dict are taken
    when the cycle runs, so a row the log formats later is the cycle's own."""

    __slots__ = ("_d", "_extra", "_values")

    def __init__(self, values: list[float], extra: Any = None):
        self._values = values
        self._extra = extra
        self._d: dict[str, float] | None = None

    def _dict(self) -> dict[str, float]:
        d = self._d
        if d is None:
            d = self._d = dict(zip(SIGNAL_NAMES, self._values))
            extra = self._extra
            if extra is not None:
                d.update(extra() if callable(extra) else extra)
        return d

    def __getitem__(self, key: str) -> float:
        return self._dict()[key]

    def get(self, key: str, default: Any = None) -> Any:
        return self._dict().get(key, default)

    def __setitem__(self, key: str, value: float) -> None:
        self._dict()[key] = value

    def __delitem__(self, key: str) -> None:
        del self._dict()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._dict())

    def __len__(self) -> int:
        return len(self._dict())

    def __contains__(self, key: object) -> bool:
        return key in self._dict()

    def __eq__(self, other: object) -> bool:
        return self._dict() == (dict(other) if isinstance(other, CycleSignals) else other)

    def __repr__(self) -> str:
        return f"CycleSignals({self._dict()!r})"

    def copy(self) -> dict[str, float]:
        return dict(self._dict())


def _frozen(cls, **fields):
    """A frozen dataclass's instance without its __init__'s object.__setattr__ per field
    (fused.py's _rate_estimate: a third of the cost); ``fields`` must name every field."""
    o = object.__new__(cls)
    o.__dict__.update(fields)
    return o


def _xyz(v: Any) -> tuple[float, float, float]:
    """v[0], v[1], v[2], or NaNs where the reference's _finite3 would say "not finite" for a
    malformed vector (None, too short)."""
    try:
        return v[0], v[1], v[2]
    except (TypeError, IndexError):
        return math.nan, math.nan, math.nan


class CompiledNdiFtsmc(NdiFtsmc):
    """:class:`NdiFtsmc` with its cycle in the compiled kernels; the same constructor, methods
    and outputs (setpoint, estimate, signals), the same numbers."""

    backend = "compiled"
    _buf: np.ndarray | None = None

    def __init__(self, *args: Any, **kwargs: Any):
        if not jit.available():
            raise RuntimeError("the compiled NDI-FTSMC needs numba")
        super().__init__(*args, **kwargs)

    # The buffers, from the reference's own precomputed constants (so both fly the same gains).
    def _setup_buffers(self) -> None:
        buf = self._buf = np.zeros(N_BUF)
        self._st = buf[0:N_STATE]
        par = self._par = buf[O_PAR:O_PAR + N_PAR]
        self._out = buf[O_OUT:O_OUT + N_OUT]
        axt = buf[O_AX:O_AX + 6 * N_AX]
        for i, a in enumerate(self._pos_ax + self._att_ax):
            axt[i * N_AX:(i + 1) * N_AX] = (a.kp, a.ki, a.K, a.eta, a.lam, a.alpha, a.beta, a.inv_phi, a.k_in,
                                             a.eps, a.c1, a.c2, a.ilim, a.iband, a.vmax)
        params = self.params
        mode = {OutputMode.ACTUATORS: M_ACTUATORS, OutputMode.RATES: M_RATES,
                OutputMode.ATTITUDE: M_ATTITUDE}[self.output_mode]
        px4_model = self._px4_rate is not None
        par[0:28] = (self._tilt_max, self._tan_tilt, self._tilt_takeoff, self._cos_tilt_floor, self._t_min,
                     self._t_max, self._a_max, self._nu_max, float(bool(self._cancel_drag)),
                     float(bool(self._gyro_comp)), float(bool(self._damp_comp)), self._ff_tau,
                     float(bool(self._ff2)), self._pos_filter.gain_1_s, self._m, self._g, self._Ir, self._b,
                     self._rot_thrust_max, params.thrust_max_n, self.mixer.thrust_max_n, mode, float(px4_model),
                     math.radians(80.0),
                     self._px4_att.yaw_w if px4_model else 0.0,
                     self._px4_rate._tau_d if px4_model else 0.0,
                     self._px4_alloc.airmode if px4_model else 0.0,
                     self._px4_alloc.thr_mdl_fac if px4_model else 0.0)
        par[P_RATE_MAX:P_RATE_MAX + 3] = self._rate_max
        par[P_TAU_MAX:P_TAU_MAX + 3] = self._tau_max
        par[P_I:P_I + 3] = self._I
        par[P_CD1:P_CD1 + 3] = self._cd1
        par[P_CD2:P_CD2 + 3] = self._cd2
        par[P_CDAMP:P_CDAMP + 3] = self._cdamp
        par[P_TAU_MAX_FULL:P_TAU_MAX_FULL + 3] = self._tau_max_full
        par[P_MIX_INV:P_MIX_INV + 16] = [v for row in self._mix_inv for v in row]
        par[P_SPIN:P_SPIN + 4] = ROTOR_SPIN
        if px4_model:
            par[P_ATT_K:P_ATT_K + 3] = self._px4_att._k
            par[P_ATT_LIM:P_ATT_LIM + 3] = self._px4_att._lim
            rc = self._px4_rate
            par[P_RP:P_RP + 3] = rc._p
            par[P_RI:P_RI + 3] = rc._i
            par[P_RD:P_RD + 3] = rc._d
            par[P_RFF:P_RFF + 3] = rc._ff
            par[P_RILIM:P_RILIM + 3] = rc.int_lim
            al = self._px4_alloc
            self._alc = np.array([al._roll, al._pitch, al._yaw, al._tz, *al._alloc], dtype=np.float64)
        else:
            self._alc = np.zeros((7, 4))
        self._quat_in = px4_model and self.output_mode is OutputMode.ATTITUDE

    # State the reference keeps in attributes, here in the buffer ------------------------------
    @property
    def _tau(self) -> tuple[float, float, float]:
        t = self._st[S_TAU:S_TAU + 3].tolist()
        return (t[0], t[1], t[2])

    @_tau.setter
    def _tau(self, v) -> None:
        self._st[S_TAU:S_TAU + 3] = v

    @property
    def _thrust(self) -> float:
        return float(self._st[S_THRUST])

    @_thrust.setter
    def _thrust(self, v: float) -> None:
        self._st[S_THRUST] = v

    @property
    def _yaw_safe(self) -> float:
        return float(self._st[S_YAW_SAFE])

    @_yaw_safe.setter
    def _yaw_safe(self, v: float) -> None:
        self._st[S_YAW_SAFE] = v

    @property
    def _landed(self) -> bool:
        return bool(self._st[S_LANDED])

    def _reset_state(self, t_s: float, yaw: float) -> None:
        if self._buf is None:
            self._setup_buffers()
        st = self._st
        st[:] = 0.0
        st[S_THRUST] = self.params.weight_n
        st[S_YAW_SAFE] = yaw
        st[S_TILT_NOW] = self._tilt_takeoff
        st[S_FRESH] = 1.0
        self._n_nonfinite = 0
        self.last_fault = ""

    def set_landed(self, landed: bool | None) -> None:
        self.landed_override = landed
        if landed is False and self._st[S_FRESH] != 0.0:
            self._st[S_TILT_NOW] = self._tilt_max

    def reset(self, meas: Measurement) -> None:
        yaw = meas.euler_rad[2] if _finite3(meas.euler_rad) else 0.0
        self._reset_state(meas.t_s, yaw)
        st = self._st
        st[S_T_PREV] = meas.t_s
        st[S_T_PREV_OK] = 1.0
        if _finite3(meas.pos_ned_m):
            st[S_Z_RESET] = meas.pos_ned_m[2]
            st[S_Z_RESET_OK] = 1.0
        if self.observer is not None:
            eul = meas.euler_rad if _finite3(meas.euler_rad) else (0.0, 0.0, 0.0)
            gyro = meas.gyro_frd_rad_s if _finite3(meas.gyro_frd_rad_s) else (0.0, 0.0, 0.0)
            self.observer.reset(tuple(eul), tuple(gyro))

    # The cycle -------------------------------------------------------------------------------
    def _update(self, meas: Measurement, ref: TrajectoryPoint) -> ControlOutput:
        pos, vel, eul_m, gyro = meas.pos_ned_m, meas.vel_ned_m_s, meas.euler_rad, meas.gyro_frd_rad_s
        rp, rv, ra = ref.pos_ned_m, ref.vel_ned_m_s, ref.acc_ned_m_s2
        try:
            inputs = (pos[0], pos[1], pos[2], vel[0], vel[1], vel[2], eul_m[0], eul_m[1], eul_m[2])
            refs = (rp[0], rp[1], rp[2], rv[0], rv[1], rv[2], ra[0], ra[1], ra[2])
        except (TypeError, IndexError):
            inputs = (*_xyz(pos), *_xyz(vel), *_xyz(eul_m))
            refs = (*_xyz(rp), *_xyz(rv), *_xyz(ra))
        return self._cycle(meas, True, inputs, refs, ref.yaw_rad, ref.yaw_rate_rad_s, gyro)

    def _update_attitude(self, meas, phi_d, theta_d, psi_d, yaw_rate_d, thrust_norm) -> ControlOutput:
        pos, vel, eul_m = meas.pos_ned_m, meas.vel_ned_m_s, meas.euler_rad
        inputs = (*_xyz(pos), *_xyz(vel), *_xyz(eul_m))
        return self._cycle(meas, False, inputs, (phi_d, theta_d, psi_d, yaw_rate_d, thrust_norm, 0.0, 0.0, 0.0, 0.0),
                           0.0, 0.0, meas.gyro_frd_rad_s)

    def _cycle(self, meas, full: bool, inputs, refs, yaw, yaw_rate, gyro) -> ControlOutput:
        buf = self._buf
        ov = self.landed_override
        try:
            g0, g1, g2 = gyro[0], gyro[1], gyro[2]
        except (TypeError, IndexError):
            g0 = g1 = g2 = math.nan
        status, dt, landed, gyro_ok, t0, t1, t2, thr = _pre(
            buf, full, -1 if ov is None else (1 if ov else 0), meas.t_s, *inputs, g0, g1, g2, *refs, yaw, yaw_rate)
        if status:
            return self._safe_output(meas, "non-finite input")
        obs = self.observer
        if obs is not None:
            est = obs.update(dt, meas.euler_rad, gyro if gyro_ok else None, (t0, t1, t2), landed != 0.0, thr)
            eh = getattr(est, "euler_rad", None) or getattr(est, "euler_hat", None)
            wh = getattr(est, "rates_frd_rad_s", None) or getattr(est, "rates_hat", None)
            obs_healthy = 1.0 if getattr(obs, "healthy", True) else 0.0
            try:
                phi, th, psi = eh[0], eh[1], eh[2]
                p, q, r = wh[0], wh[1], wh[2]
            except (TypeError, IndexError):
                return self._safe_output(meas, "observer output not finite")
        else:
            if not gyro_ok:
                return self._safe_output(meas, "non-finite gyro")
            phi, th, psi = inputs[6], inputs[7], inputs[8]
            p, q, r = g0, g1, g2
            obs_healthy = 1.0
        if self._quat_in and meas.quat is not None:
            qm = meas.quat
            status = (_post if full else _post_attitude)(buf, self._alc, obs is not None, obs_healthy, phi, th, psi,
                                                        p, q, r, True, qm[0], qm[1], qm[2], qm[3])
        else:
            status = (_post if full else _post_attitude)(buf, self._alc, obs is not None, obs_healthy, phi, th, psi,
                                                        p, q, r, False, 0.0, 0.0, 0.0, 0.0)
        if status:
            return self._safe_output(meas, _FAULTS[status])
        o = self._out.tolist()
        thrust_norm = o[22]
        mode = self.output_mode
        if mode is OutputMode.RATES:
            sp: Any = _frozen(RatesTarget, rates_frd_rad_s=(o[O_SP], o[O_SP + 1], o[O_SP + 2]), thrust_norm=thrust_norm)
        elif mode is OutputMode.ACTUATORS:
            sp = _frozen(ActuatorTarget, torque_norm=(o[O_SP], o[O_SP + 1], o[O_SP + 2]), thrust_norm=thrust_norm)
        else:
            sp = _frozen(AttitudeTarget, q=(o[O_SP], o[O_SP + 1], o[O_SP + 2], o[O_SP + 3]), thrust_norm=thrust_norm,
                         yaw_rate_ff_rad_s=refs[3] if not full else yaw_rate)
        extra = None
        if obs is not None:
            # the fused observer's signals as a deferred dict (its numbers copied now), else its dict
            osig = getattr(obs, "signals_deferred", None)
            if osig is None:
                osig = getattr(obs, "signals", None)
            if osig is not None:
                extra = osig()
        if full:
            pos_e = (o[O_EST_POS], o[O_EST_POS + 1], o[O_EST_POS + 2])
            vel_e = (o[O_EST_VEL], o[O_EST_VEL + 1], o[O_EST_VEL + 2])
        else:
            pos_e, vel_e = meas.pos_ned_m, meas.vel_ned_m_s
        est_msg = _frozen(StateEstimate, t_s=meas.t_s, pos_ned_m=pos_e, vel_ned_m_s=vel_e, euler_rad=(phi, th, psi),
                          rates_frd_rad_s=(p, q, r), healthy=bool(obs_healthy))
        return ControlOutput(sp, est_msg, CycleSignals(o[:_N_SIG], extra))


def controller_class(backend: str = "auto") -> type[NdiFtsmc]:
    """The NDI-FTSMC class for ``backend`` (see CONTROLLER_BACKENDS)."""
    backend = os.environ.get("COMPANION_CONTROLLER_BACKEND") or backend
    if backend not in CONTROLLER_BACKENDS:
        raise ValueError(f"controller backend {backend!r}: one of {', '.join(CONTROLLER_BACKENDS)}")
    if backend == "reference":
        return NdiFtsmc
    if compiled_available():
        return CompiledNdiFtsmc
    if backend == "compiled":
        raise RuntimeError("controller backend 'compiled' needs numba, which does not import here")
    return NdiFtsmc

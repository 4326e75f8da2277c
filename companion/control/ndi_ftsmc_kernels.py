"""The NDI-FTSMC's arithmetic, written once: scalar kernels over one vehicle's float64 buffer,
compiled by numba, and loops of them over N vehicles (rows of a 2-D array).

The controller (Akhtar et al. 2024 §3.3–3.4, corrected; derivation and the fixes of the
paper's defects: docs/control.md), per cycle:

* outer loop, per NED axis: e = p_ref − p, ė = v_ref − v, surface
  s = ė + k_p e + k_i ∫e + λ φ(e), φ(e) = sig(e)^α with a C¹ quadratic core |e| < ε;
  the NDI inversion of the double integrator plus the reaching law ṡ = −ρ(s)
  (ρ = K sign(s) + η sig(s)^β outside the boundary layer |s| ≤ Φ, linear inside) gives
  the virtual acceleration a = a_ref + k_p ė + k_i e + λ φ'(e) ė + ρ(s). Gravity (and the
  modelled drag) are cancelled: W = m (g e_z − a) − D̂ is the force the rotors must produce;
  its direction is the commanded attitude (φ_d, θ_d, ψ_ref), its projection on the current
  body axis the collective thrust T = W_z / (cφ cθ);
* inner loop, relative degree 2 (angles → torques), the same surface on the Euler angles
  with the observer's rate estimate: s = Θ̇_cmd − Θ̇, Θ̇_cmd = Θ̇_d + k_p e + k_i ∫e + λ φ(e),
  Θ̈_cmd = Θ̈_d + k_p ė + k_i e + λ φ'(e) ė + ρ(s), ω̇_cmd = R_W⁻¹ (Θ̈_cmd − Ṙ_W ω̂),
  τ = I ω̇_cmd + ω̂ × I ω̂ − τ̂_g + C ω̂. In ``rates`` mode the body-rate command
  ω_cmd = R_W⁻¹ Θ̇_cmd (the rate that puts the attitude on s = 0) goes to PX4's rate loop;
* around them: a complementary position filter (noisy position, clean velocity), the land
  detector and the take-off rules (level on the ground, the lift-off clearance, the take-off
  tilt limit slewed up after lift-off), anti-windup, the saturations of docs/control.md §2.3,
  the wrench told to the observer (the mixer's desaturation, or a model of PX4's attitude/rate
  loops and allocation in the PX4 modes), and the safe setpoint on non-finite input.

The cycle is two kernels around the observer's own step (the observer is a separate object,
called between them): :func:`_pre` (input checks, the step, the land detector) and
:func:`_post` / :func:`_post_attitude` (the rest, the setpoint and the 30 log signals into the
buffer's output slots); :func:`_safe` writes the safe setpoint instead. :func:`_pre_batch` and
:func:`_post_batch` run the same kernels for every row of an (N, N_BUF) array: the batch is the
N = 1 controller N times, to the bit. The owners: ``ndi_ftsmc.NdiFtsmc`` (one vehicle, what
flies) and ``ndi_ftsmc_batch.BatchedNdiFtsmc`` (the tuner's batch). ``companion.jit`` chooses
compiled (the default) or interpreted (the same source run by CPython; the kernels it calls
stay compiled unless NUMBA_DISABLE_JIT=1).

Floating point: the operations of the former interpreted reference (issue 21 removed it) in its
order, Python's ``min``/``max`` written out with its semantics (NaN included), libm's functions.
"""

from __future__ import annotations

import math

import numpy as np
from numba import prange

from .. import jit
from ..messages import OutputMode
from ..mixer import ROTOR_SPIN, Mixer, motor_commands
from ..mixer import pmax as _pmax
from ..mixer import pmin as _pmin
from ..estimation.position_filter import lowpass3_step, position_filter_step
from ..frames import euler_to_quat as _euler_to_quat
from ..vehicle import VehicleParams
from . import px4_loops as L
from .cascaded_pid import AttitudeController, Px4Gains, RateController
from .gains import Gains, LoopGains

_TWO_PI = 2.0 * math.pi
_DEG = math.pi / 180.0
_DT_NOMINAL_S = 1.0 / 250.0
_DT_MIN_S = 1.0e-4
_DT_MAX_S = 0.05
#: rate [rad/s] at which the tilt limit rises from the take-off value after lift-off (PX4's
#: MulticopterPositionControl: _tilt_limit_slew_rate.setSlewRate(.2f))
TAKEOFF_TILT_SLEW_RAD_S = 0.2
#: gain [1/s] of the approach to the body-rate limit: at the limit the angular acceleration
#: command is bounded by RATE_LIMIT_GAIN_1_S·(rate_max − ω), a 50 ms first-order approach
RATE_LIMIT_GAIN_1_S = 20.0
#: climb [m] (integrated vertical speed) after the last landed instant before "in air" is
#: taken as airborne: the legs are clear of the ground
LIFTOFF_CLEARANCE_M = 0.05
#: horizontal speed [m/s] (|v_n| or |v_e|) at which a vehicle still "on the ground" by the
#: other rules is taken as airborne: the ground no longer holds it, the wind is moving it
LIFTOFF_DRIFT_M_S = 0.1
#: time constant [s] of the mean of the measured velocity while an external detector says
#: "landed": the estimator's velocity error on the ground (the ground holds the vehicle), which
#: the lift-off rules take off what they measure after "in air"
LANDED_VEL_TAU_S = 0.2

SIGNAL_NAMES = (
    "s_x", "s_y", "s_z", "s_phi", "s_theta", "s_psi",
    "a_x", "a_y", "a_z", "nu_phi", "nu_theta", "nu_psi",
    "phi_d", "theta_d", "psi_d", "p_cmd", "q_cmd", "r_cmd",
    "tau_x", "tau_y", "tau_z", "thrust_n", "thrust_norm",
    "tilt_limited", "thrust_limited", "torque_limited",
    "landed", "observer_healthy", "nonfinite_input", "healthy",
)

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
S_FRESH = 33          # no update since the reset
S_RATE = 34           # PX4 model: the rate PID's state (px4_loops.RATE_*, N_RATE_ST = 16)
assert S_RATE + L.N_RATE_ST == 50
# this cycle's inputs, kept from _pre for _post
S_DT, S_GYRO_OK, S_T = 50, 51, 52
S_POS, S_VEL, S_EUL_M, S_GYRO = 53, 56, 59, 62
S_REF_P, S_REF_V, S_REF_A, S_REF_YAW, S_REF_YAW_RATE = 65, 68, 71, 74, 75
S_N_SAFE = 76         # safe setpoints since the reset
S_OVERRIDE = 77       # an external land detector's verdict: −1 none, 0 in air, 1 landed (kept by _reset)
S_VL, S_VL_OK = 78, 81  # the mean measured velocity while landed (3; LANDED_VEL_TAU_S), 1.0 once there is one
N_STATE = 82

# --- slots of the parameters (buf[O_PAR:O_PAR + N_PAR]) -----------------------------------------
(P_TILT_MAX, P_TAN_TILT, P_TILT_TAKEOFF, P_COS_TILT_FLOOR, P_T_MIN, P_T_MAX, P_A_MAX, P_NU_MAX,
 P_CANCEL_DRAG, P_GYRO_COMP, P_DAMP_COMP, P_FF_TAU, P_FF2, P_PF_GAIN, P_M, P_G, P_IR, P_B,
 P_ROT_T_MAX, P_THRUST_MAX_N, P_MIX_THRUST_MAX, P_MODE, P_PX4_MODEL, P_TILT80, P_AIRMODE, P_THR_MDL_FAC,
 P_HOVER_NORM, P_HOVER_THRUST, P_WEIGHT) = range(29)   # P_HOVER_*: the safe setpoint's thrust; m g
P_RATE_MAX = 29       # (3)
P_TAU_MAX = 32        # torque limit (3)
P_I = 35              # inertia (3)
P_CD1, P_CD2, P_CDAMP = 38, 41, 44     # drag and damping coefficients (3 each)
P_TAU_MAX_FULL = 47   # the mixer's torque range (3)
P_MIX_INV = 50        # (T, τ) → rotor thrust rows (4 × 4)
P_SPIN = 66           # rotor spin directions (4)
P_ATT = 70            # PX4 model: the attitude P law's parameters (px4_loops.ATT_*)
P_RATE = P_ATT + L.N_ATT_PAR           # PX4 model: the rate PID's (px4_loops.RATE_*)
P_ALC = P_RATE + L.N_RATE_PAR          # PX4 model: the allocator's table (px4_loops.ALLOC_*, 7 × 4)
N_PAR = P_ALC + 4 * L.N_ALLOC_ROWS

# --- columns of one sliding-mode axis (buf[O_AX + 15 i ...], i = x, y, z, φ, θ, ψ) --------------
A_KP, A_KI, A_K, A_ETA, A_LAM, A_ALPHA, A_BETA, A_INV_PHI, A_K_IN, A_EPS, A_C1, A_C2, A_ILIM, A_IBAND, \
    A_VMAX = range(15)
N_AX = 15

# --- slots of the outputs (buf[O_OUT:O_OUT + N_OUT]) ------------------------------------------------
O_SIG = 0             # SIGNAL_NAMES, in order (30)
O_SP = 30             # the setpoint's vector: torque_norm, rates or the quaternion (4)
O_EST_POS, O_EST_VEL = 34, 37
O_YAW_FF = 40         # the attitude setpoint's yaw-rate feed-forward
N_OUT = 41
_N_SIG = len(SIGNAL_NAMES)
#: where SIGNAL_NAMES[j] is in a buffer (O_OUT + j) and the setpoint's thrust
O_THRUST_NORM = SIGNAL_NAMES.index("thrust_norm")

O_PAR = N_STATE
O_AX = O_PAR + N_PAR
O_OUT = O_AX + 6 * N_AX
O_WORK = O_OUT + N_OUT                 # the allocator's two 4-vectors
N_BUF = O_WORK + 8

# modes in P_MODE
M_ACTUATORS, M_RATES, M_ATTITUDE = 0, 1, 2
MODES = {OutputMode.ACTUATORS: M_ACTUATORS, OutputMode.RATES: M_RATES, OutputMode.ATTITUDE: M_ATTITUDE}
# what the kernels return
OK, NONFINITE_INPUT, OBSERVER_NOT_FINITE, NONFINITE_COMMAND, NONFINITE_GYRO = 0, 1, 2, 3, 4
FAULTS = {NONFINITE_INPUT: "non-finite input", OBSERVER_NOT_FINITE: "observer output not finite",
          NONFINITE_COMMAND: "non-finite command", NONFINITE_GYRO: "non-finite gyro"}
#: columns of _pre_batch's input rows: t, position, velocity, Euler angles, gyro (3 each), the
#: reference's position, velocity, acceleration (3 each), yaw, yaw rate
N_IN = 24
#: columns of _pre's result (status, dt, landed, gyro_ok, the observer's τ (3) and T)
N_PRE = 8
assert _N_SIG == O_SP


# --- the kernels (PX4's loops and the mixer: px4_loops, companion.mixer), scalar --------------------
def _clip(v, lo, hi):
    return lo if v < lo else (hi if v > hi else v)   # noqa: FURB136 - NaN passes (then the safe setpoint)


def _wrap_pi(a):
    return (a + math.pi) % _TWO_PI - math.pi


def _smc(ax, i, e, de, ie):
    """(s, rate-command part k_p e + k_i ∫e + λφ(e), second-derivative command part) on axis i
    of the table ``ax``.

    The last value is k_p ė + k_i e + λ φ'(e) ė + K sat(s/Φ) + η sig(s)^β: what the
    inversion adds to the reference's second derivative so that ṡ follows the reaching law.
    """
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
    # Speed (rate) limit of the first-order command, as PX4's MPC_XY_VEL_MAX/MC_*RATE_MAX:
    # once clipped, the command is constant and its derivative is dropped.
    vm = ax[b + A_VMAX]
    if vpart > vm:
        vpart = vm
        dpart = 0.0
    elif vpart < -vm:
        vpart = -vm
        dpart = 0.0
    s = de + vpart
    # Inside the boundary layer |s| < Φ the whole reaching law is linear (no sign(s), and no
    # infinite slope of sig(s)^β at 0); outside it is the fast terminal law itself.
    x = s * ax[b + A_INV_PHI]
    if x > 1.0:
        reach = ax[b + A_K] + ax[b + A_ETA] * s ** ax[b + A_BETA]
    elif x < -1.0:
        reach = -ax[b + A_K] - ax[b + A_ETA] * (-s) ** ax[b + A_BETA]
    else:
        reach = ax[b + A_K_IN] * x
    return s, vpart, dpart + reach


def _integrate(ax, i, e):
    """Conditional integration (anti-windup): only while |e| is within the integral band (not
    during a large transient such as a step or a take-off from the ground) and the
    proportional part of the command is below its speed (rate) limit."""
    b = i * N_AX
    if e > ax[b + A_IBAND] or e < -ax[b + A_IBAND]:
        return False
    v = ax[b + A_KP] * e
    return -ax[b + A_VMAX] < v < ax[b + A_VMAX]


def _integrate_into(st, slot, ax, i, e, dt):
    if _integrate(ax, i, e):
        lim = ax[i * N_AX + A_ILIM]
        st[slot] = _clip(st[slot] + e * dt, -lim, lim)


def _land_detect(st, pz, vx, vy, vz, dt):
    """On the ground (for the observer, the integrators and the take-off rules)?

    With an external detector's verdict (S_OVERRIDE 0/1, set_landed): its "landed"; its "in
    air" comes a few mm above the ground, while a leg may still touch it and take the torque,
    so the ground's rules (level, observer held) hold until the vehicle has climbed
    LIFTOFF_CLEARANCE_M since it was last landed (climb and drift measured against the mean
    velocity the estimator showed while landed, LANDED_VEL_TAU_S), or is 0.5 m above where the controller was
    reset (PX4 SIH's EKF has shown a vertical velocity of +0.1-0.2 m/s (down) for seconds after
    a landing while its height rose: the climb integral alone kept the ground's rules, level
    and no position control, 12 s into a flight), or moves sideways (|v_n| or |v_e| >
    LIFTOFF_DRIFT_M_S, as the heuristic below): a vehicle the wind moves is not held by its
    legs. Without that rule, in Case C's 8 m/s wind through PX4, the vehicle light on its legs
    drifted downwind at 0.3-0.9 m/s for 0.3-0.4 s before its climb cleared, held level with
    the position loop off, and the release stepped the attitude reference to 8-10 deg with the
    rate command saturated (2 of 5 flights tripped the observer health check).

    Without one (S_OVERRIDE −1), the built-in heuristic, for runs that start on the ground:
    landed until the vehicle moves sideways or down (|v_n|, |v_e| > LIFTOFF_DRIFT_M_S or v_down >
    0.1 m/s), or has climbed LIFTOFF_CLEARANCE_M (legs clear of the ground), or is 0.5 m above
    where the controller was reset; never again after that. The climb is the integral of the measured vertical speed,
    not the measured height: a noisy height (the paper's z noise has σ = 0.14 m) would call the
    vehicle airborne at once. A controller reset in the air at rest calls itself landed until
    it moves, which only holds the observer at the measurement and the integrators at zero
    meanwhile."""
    override = st[S_OVERRIDE]
    if override >= 0.0:
        if override == 1.0:
            st[S_CSL] = 0.0
            st[S_CSL_OK] = 1.0
            lowpass3_step(st, S_VL, S_VL_OK, _pmin(1.0, dt / LANDED_VEL_TAU_S), vx, vy, vz)
            return True
        if st[S_CSL_OK] != 0.0:
            # Climb and drift are measured from the velocity the estimator showed while the ground
            # held the vehicle: PX4 SIH's EKF2 shows 0.1-0.33 m/s of horizontal and up to 0.25 m/s
            # of vertical velocity on the ground; taken at face value it released the vehicle at
            # PX4's "in air" while still on its legs, the attitude reference stepped to the take-off
            # tilt limit with the rate command saturated and the ground holding the vehicle, and the
            # observer, integrating that torque, tripped on the gyro (3 of 8 SIH take-offs).
            c = st[S_CSL]
            c -= (vz - st[S_VL + 2]) * dt
            if (c < LIFTOFF_CLEARANCE_M and abs(vx - st[S_VL]) <= LIFTOFF_DRIFT_M_S
                    and abs(vy - st[S_VL + 1]) <= LIFTOFF_DRIFT_M_S
                    and not (st[S_Z_RESET_OK] != 0.0 and st[S_Z_RESET] - pz > 0.5)):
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
    if (abs(vx) > LIFTOFF_DRIFT_M_S or abs(vy) > LIFTOFF_DRIFT_M_S or vz > 0.1 or st[S_CLIMB] > LIFTOFF_CLEARANCE_M
            or zr - pz > 0.5):
        st[S_AIRBORNE] = 1.0
        return False
    return True


def _pre(buf, full, t, px, py, pz, vx, vy, vz, e0, e1, e2, g0, g1, g2,
         r0, r1, r2, r3, r4, r5, r6, r7, r8, yaw, yaw_rate):
    """The cycle up to the observer (NdiFtsmc.update, or update_attitude if not ``full``):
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
    # The step since the previous update, clamped to [_DT_MIN_S, _DT_MAX_S] (nominal for the
    # first one or a clock gone back); messages.elapsed_s: the interval rounded to the µs.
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
    landed = _land_detect(st, pz, vx, vy, vz, dt)
    st[S_LANDED] = 1.0 if landed else 0.0
    if full and landed and st[S_OVERRIDE] >= 0.0 and vz > 0.0:
        # An external detector says "on the ground": the ground holds the vehicle, so a measured
        # descent is the estimator's error. PX4 SIH's EKF showed 0.2-0.35 m/s of it at the take-
        # off instant; the vertical loop answered with 0.6-0.7 thrust (hover 0.31) and hopped the
        # vehicle off the ground. (The built-in heuristic takes a descent for "airborne" instead.)
        vz = 0.0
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


def _inner(buf, phi, th, psi, p, q, r, phi_d, theta_d, psi_d, dpsi_d, thrust, has_obs, obs_healthy,
           sx, sy, sz, ax_, ay_, az_, tilt_lim, thr_lim, has_quat, qw, qx, qy, qz):
    """The inner (attitude) loop from the commanded attitude (φ_d, θ_d, ψ_d, ψ̇_d) and collective
    thrust [N], the setpoint, the wrench told to the observer; the signals (the outer loop's
    given: sx … thr_lim) and the setpoint into the output slots."""
    st = buf[0:N_STATE]
    par = buf[O_PAR:O_PAR + N_PAR]
    axt = buf[O_AX:O_AX + 6 * N_AX]
    out = buf[O_OUT:O_OUT + N_OUT]
    dt = st[S_DT]
    landed = st[S_LANDED] != 0.0
    gyro_ok = st[S_GYRO_OK] != 0.0
    cphi, sphi = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(th), math.sin(th)
    # Feed-forward Θ̇_d of the commanded roll/pitch: low-passed finite difference (and Θ̈_d: the
    # same filter on the derivative of the filtered Θ̇_d).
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
    # Euler-rate command (the rate that holds s = 0) and the body-rate command, ω = R_W⁻¹ Θ̇.
    s1, v1, n1 = _smc(axt, 3, e1, dd0 - dphi, st[S_IATT])
    s2, v2, n2 = _smc(axt, 4, e2, dd1 - dth, st[S_IATT + 1])
    s3, v3, n3 = _smc(axt, 5, e3, dpsi_d - dpsi, st[S_IATT + 2])
    d1c, d2c, d3c = dd0 + v1, dd1 + v2, dpsi_d + v3
    rm0, rm1, rm2 = par[P_RATE_MAX], par[P_RATE_MAX + 1], par[P_RATE_MAX + 2]
    p_cmd = _clip(d1c - sth * d3c, -rm0, rm0)
    q_cmd = _clip(cphi * d2c + sphi * cth * d3c, -rm1, rm1)
    r_cmd = _clip(-sphi * d2c + cphi * cth * d3c, -rm2, rm2)
    # Θ̈_cmd = Θ̈_d + (k_p ė + k_i e + λ φ'(e) ė) + reaching law; ω̇_cmd = R_W⁻¹ (Θ̈_cmd − Ṙ_W ω̂)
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
    # The body-rate limit (limits.rate_max_deg_s, PX4's MC_*RATE_MAX) holds in every mode: the
    # angular acceleration asked for may not drive a rate past it faster than a first-order
    # approach to the limit. Without this a large attitude error (a take-off with a position
    # error to make up) is flown bang-bang at several hundred deg/s.
    kr = RATE_LIMIT_GAIN_1_S
    wd1 = _clip(wd1, kr * (-rm0 - p), kr * (rm0 - p))
    wd2 = _clip(wd2, kr * (-rm1 - q), kr * (rm1 - q))
    wd3 = _clip(wd3, kr * (-rm2 - r), kr * (rm2 - r))
    # τ = I ω̇_cmd + ω̂ × I ω̂ − τ̂_g + C ω̂, τ_g = −ω × (I_r Ω_r e_z) = I_r Ω_r (−q, p, 0)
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
        # observer.realised_wrench: what the X mixer will really ask of the rotors (it gives
        # way on yaw, then thrust)
        mtm = par[P_MIX_THRUST_MAX]
        u0, u1, u2, u3 = motor_commands(thrust / mtm, tx / tmf0, ty / tmf1, tz / tmf2)
        t_r = (u0 + u1 + u2 + u3) / 4.0
        st[S_THRUST] = t_r * mtm
        st[S_TAU] = 0.5 * (-u0 + u1 + u2 - u3) * tmf0
        st[S_TAU + 1] = 0.5 * (u0 - u1 + u2 - u3) * tmf1
        st[S_TAU + 2] = 0.5 * (u0 + u1 - u2 - u3) * tmf2
    if par[P_GYRO_COMP] != 0.0:
        # the rotors' momentum the command asks for (mixer inverse), for the next τ̂_g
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
    out[O_YAW_FF] = dpsi_d
    if has_obs and px4_model:
        # The torque PX4 will make from our attitude/rates setpoint (a model of its attitude P,
        # rate PID and allocation with PX4's default gains), as the rotors realise it: what the
        # observer is told was applied. The allocator's commands are relative rotor thrusts here
        # (its thrust model left out: the F450's vehicle file is thrust-linear in the command).
        if mode == M_ATTITUDE:
            if not has_quat:
                qw, qx, qy, qz = _euler_to_quat(st[S_EUL_M], st[S_EUL_M + 1], st[S_EUL_M + 2])
            rs0, rs1, rs2 = L.attitude_rates(par[P_ATT:P_ATT + L.N_ATT_PAR], qw, qx, qy, qz, out[O_SP],
                                             out[O_SP + 1], out[O_SP + 2], out[O_SP + 3], dpsi_d)
        else:
            rs0, rs1, rs2 = p_cmd, q_cmd, r_cmd
        if gyro_ok:
            gr0, gr1, gr2 = st[S_GYRO], st[S_GYRO + 1], st[S_GYRO + 2]
        else:
            gr0, gr1, gr2 = p, q, r
        rst = st[S_RATE:S_RATE + L.N_RATE_ST]
        n0, n1_, n2_ = L.rate_torque(rst, par[P_RATE:P_RATE + L.N_RATE_PAR], gr0, gr1, gr2, rs0, rs1, rs2, dt,
                                     landed)
        work = buf[O_WORK:O_WORK + 8]
        sp_w = work[0:4]
        u_w = work[4:8]
        alc = par[P_ALC:P_ALC + 4 * L.N_ALLOC_ROWS].reshape((L.N_ALLOC_ROWS, 4))
        flags = L.allocate(alc, int(par[P_AIRMODE]), par[P_THR_MDL_FAC], _pmin(1.0, _pmax(0.0, thrust_norm)),
                           n0, n1_, n2_, sp_w, u_w)
        L.set_saturation_flags(rst, flags)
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
    out[29] = 1.0     # healthy: this cycle's command is the controller's own, not the safe setpoint
    return OK


def _post(buf, has_obs, obs_healthy, phi, th, psi, p, q, r, has_quat, qw, qx, qy, qz):
    """The cycle after the observer: its estimate (φ … r; without an observer, ``has_obs``
    False, the measurement kept by _pre), the position filter, the outer loop, then _inner.
    ``has_quat``: (qw … qz) is the measured attitude quaternion (PX4's attitude model in
    attitude mode; else it is made from the measured Euler angles). Returns OK or a fault."""
    st = buf[0:N_STATE]
    par = buf[O_PAR:O_PAR + N_PAR]
    axt = buf[O_AX:O_AX + 6 * N_AX]
    out = buf[O_OUT:O_OUT + N_OUT]
    if has_obs:
        fin = math.isfinite
        if not (fin(phi) and fin(th) and fin(psi) and fin(p) and fin(q) and fin(r)):
            return OBSERVER_NOT_FINITE
    else:
        # no observer: the measured attitude and the gyro
        if st[S_GYRO_OK] == 0.0:
            return NONFINITE_GYRO
        phi, th, psi = st[S_EUL_M], st[S_EUL_M + 1], st[S_EUL_M + 2]
        p, q, r = st[S_GYRO], st[S_GYRO + 1], st[S_GYRO + 2]
    st[S_YAW_SAFE] = psi
    dt = st[S_DT]
    landed = st[S_LANDED] != 0.0
    vx, vy, vz = st[S_VEL], st[S_VEL + 1], st[S_VEL + 2]
    # The position pre-filter (companion.estimation.position_filter): follow the measured
    # velocity, pulled to the measured position with gain L (noise on the position, e.g. the
    # paper's z noise, is cut to a bandwidth of L rad/s while the velocity keeps the damping).
    gain = par[P_PF_GAIN]
    if gain <= 0.0:
        fx, fy, fz = st[S_POS], st[S_POS + 1], st[S_POS + 2]
    else:
        position_filter_step(st, S_PF, S_PF_OK, gain, st, S_POS, st, S_VEL, dt)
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
    # NDI: force the rotors must give, W = m (g e_z − a) − D̂  (NED; W_z > 0 is "up" thrust); the
    # drag D = −(c1 v + c2 |v| v): the rotors must supply −D as well
    m = par[P_M]
    wx, wy, wz = -m * ax_, -m * ay_, m * (par[P_G] - az_)
    if par[P_CANCEL_DRAG] != 0.0:
        wx += par[P_CD1] * vx + par[P_CD2] * abs(vx) * vx
        wy += par[P_CD1 + 1] * vy + par[P_CD2 + 1] * abs(vy) * vy
        wz += par[P_CD1 + 2] * vz + par[P_CD2 + 2] * abs(vz) * vz
    if landed:
        # On the ground only vertical thrust, as PX4's position controller does before take-off
        # and on ground contact: the ground holds the attitude, so a tilt command there only
        # saturates the torques (one side's rotors at 0, the other's at 100 %) and throws the
        # vehicle into a roll at lift-off.
        wx = 0.0
        wy = 0.0
    # Saturation: vertical first (never ask for less than the minimum thrust), then tilt, then
    # magnitude.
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
    # PX4's take-off tilt handling: the limit starts at MPC_TILTMAX_LND at lift-off and slews up
    # to the air limit at 0.2 rad/s (MulticopterPositionControl), so the position error gathered
    # on the ground is made up without a violent bank just after lift-off.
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
    # Desired attitude: body −z along W, yaw from the reference (paper eq. 42, NED signs); the
    # collective thrust: the part of W along the current body axis (T = W_z/(cφ cθ)).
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
    # Anti-windup: integrate only on (near) the manifold, with the speed command unclipped and
    # no output saturation holding the axis (x, y: tilt; z: thrust); none on the ground, as PX4.
    if landed:
        st[S_IPOS] = 0.0
        st[S_IPOS + 1] = 0.0
        st[S_IPOS + 2] = 0.0
    elif tilt_lim == 0.0:
        _integrate_into(st, S_IPOS, axt, 0, ex, dt)
        _integrate_into(st, S_IPOS + 1, axt, 1, ey, dt)
    if thr_lim == 0.0:
        _integrate_into(st, S_IPOS + 2, axt, 2, ez, dt)
    return _inner(buf, phi, th, psi, p, q, r, phi_d, theta_d, psi_d, st[S_REF_YAW_RATE], thrust, has_obs,
                  obs_healthy, sx, sy, sz, ax_, ay_, az_, tilt_lim, thr_lim, has_quat, qw, qx, qy, qz)


def _post_attitude(buf, has_obs, obs_healthy, phi, th, psi, p, q, r, has_quat, qw, qx, qy, qz):
    """update_attitude after the observer (the arguments as _post's): the commanded attitude and
    thrust (kept by _pre in the S_REF_* slots: φ_d, θ_d, ψ_d, ψ̇_d, thrust_norm), then
    _inner; no position loop."""
    st = buf[0:N_STATE]
    par = buf[O_PAR:O_PAR + N_PAR]
    if has_obs:
        fin = math.isfinite
        if not (fin(phi) and fin(th) and fin(psi) and fin(p) and fin(q) and fin(r)):
            return OBSERVER_NOT_FINITE
    else:
        # no observer: the measured attitude and the gyro
        if st[S_GYRO_OK] == 0.0:
            return NONFINITE_GYRO
        phi, th, psi = st[S_EUL_M], st[S_EUL_M + 1], st[S_EUL_M + 2]
        p, q, r = st[S_GYRO], st[S_GYRO + 1], st[S_GYRO + 2]
    st[S_YAW_SAFE] = psi
    thr_lim = 0.0
    thrust = st[S_REF_V + 1] * par[P_THRUST_MAX_N]
    if thrust > par[P_T_MAX] or thrust < par[P_T_MIN]:
        thrust = _clip(thrust, par[P_T_MIN], par[P_T_MAX])
        thr_lim = 1.0
    tilt = par[P_TILT80]
    phi_d = _clip(st[S_REF_P], -tilt, tilt)
    theta_d = _clip(st[S_REF_P + 1], -tilt, tilt)
    return _inner(buf, phi, th, psi, p, q, r, phi_d, theta_d, _wrap_pi(st[S_REF_P + 2]), st[S_REF_V], thrust,
                  has_obs, obs_healthy, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, thr_lim, has_quat, qw, qx, qy, qz)




def _safe(buf, obs_healthy):
    """The safe setpoint into the output slots: level attitude at the last estimated yaw, hover
    thrust, no torque (what a flying vehicle does with bad input), its signals (nonfinite_input
    1, healthy 0), counted; in actuators mode the observer is told that no torque and the hover
    thrust were applied."""
    st = buf[0:N_STATE]
    par = buf[O_PAR:O_PAR + N_PAR]
    out = buf[O_OUT:O_OUT + N_OUT]
    st[S_N_SAFE] += 1.0
    psi = st[S_YAW_SAFE]
    for j in range(O_SP):
        out[j] = 0.0
    out[14] = psi                       # psi_d
    out[21] = par[P_HOVER_THRUST]       # thrust_n
    out[22] = par[P_HOVER_NORM]         # thrust_norm
    out[27] = obs_healthy
    out[28] = 1.0                       # nonfinite_input
    out[29] = 0.0                       # healthy
    out[O_YAW_FF] = 0.0
    mode = par[P_MODE]
    if mode == M_ATTITUDE:
        a0, a1, a2, a3 = _euler_to_quat(0.0, 0.0, psi)
        out[O_SP] = a0
        out[O_SP + 1] = a1
        out[O_SP + 2] = a2
        out[O_SP + 3] = a3
    else:
        for j in range(4):
            out[O_SP + j] = 0.0
        if mode == M_ACTUATORS:
            st[S_TAU] = 0.0
            st[S_TAU + 1] = 0.0
            st[S_TAU + 2] = 0.0
            st[S_THRUST] = par[P_HOVER_THRUST]


def _reset(buf, t, t_ok, yaw, pz):
    """Forget the state (integrators, filters, land detector, PX4 model), starting at vehicle
    time ``t`` (if ``t_ok``) with the yaw and the height (NaN: not known) of the reset; an
    external land detector's verdict is kept."""
    st = buf[0:N_STATE]
    par = buf[O_PAR:O_PAR + N_PAR]
    override = st[S_OVERRIDE]
    for j in range(N_STATE):
        st[j] = 0.0
    st[S_OVERRIDE] = override
    st[S_THRUST] = par[P_WEIGHT]
    st[S_YAW_SAFE] = yaw
    st[S_TILT_NOW] = par[P_TILT_TAKEOFF]
    st[S_FRESH] = 1.0
    if t_ok:
        st[S_T_PREV] = t
        st[S_T_PREV_OK] = 1.0
    if math.isfinite(pz):
        st[S_Z_RESET] = pz
        st[S_Z_RESET_OK] = 1.0


def _set_landed(buf, override):
    """An external land detector's verdict: 1 landed, 0 in air, −1 none (the heuristic). "In air"
    before the first update after a reset (a flight that starts in the air, as the paper's
    simulation does) starts with the full tilt limit, not the take-off's."""
    st = buf[0:N_STATE]
    st[S_OVERRIDE] = override
    if override == 0.0 and st[S_FRESH] != 0.0:
        st[S_TILT_NOW] = buf[O_PAR + P_TILT_MAX]


# --- N vehicles: row i of ``bufs`` is vehicle i's buffer --------------------------------------------
def _inputs_batch(inp, t_s, pos, vel, eul, gyro, ref_pos, ref_vel, ref_acc, ref_yaw, ref_yaw_rate):
    """``inp`` (N, N_IN) for _pre_batch: the time, the measurements (3, N), the references (3, N)
    or (3, 1) (shared) and the yaw references (N,) or (1,) (shared): the copies only."""
    sp = ref_pos.shape[1] > 1
    sv = ref_vel.shape[1] > 1
    sa = ref_acc.shape[1] > 1
    sy = ref_yaw.size > 1
    sr = ref_yaw_rate.size > 1
    for i in range(inp.shape[0]):
        x = inp[i]
        x[0] = t_s
        ip = i if sp else 0
        iv = i if sv else 0
        ia = i if sa else 0
        for j in range(3):
            x[1 + j] = pos[j, i]
            x[4 + j] = vel[j, i]
            x[7 + j] = eul[j, i]
            x[10 + j] = gyro[j, i]
            x[13 + j] = ref_pos[j, ip]
            x[16 + j] = ref_vel[j, iv]
            x[19 + j] = ref_acc[j, ia]
        x[22] = ref_yaw[i if sy else 0]
        x[23] = ref_yaw_rate[i if sr else 0]


def _pre_batch(bufs, full, inp, pre):
    """_pre for every row: ``inp`` (N, N_IN) the inputs in _pre's order from t on; ``pre`` (N,
    N_PRE) gets _pre's results. The rows are independent (jit.parallel runs them on threads)."""
    for i in prange(bufs.shape[0]):
        x = inp[i]
        s, dt, ld, gk, t0, t1, t2, thr = _pre(
            bufs[i], full, x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], x[8], x[9], x[10], x[11], x[12],
            x[13], x[14], x[15], x[16], x[17], x[18], x[19], x[20], x[21], x[22], x[23])
        r = pre[i]
        r[0] = s
        r[1] = dt
        r[2] = ld
        r[3] = gk
        r[4] = t0
        r[5] = t1
        r[6] = t2
        r[7] = thr


def _post_batch(bufs, full, has_obs, obs_healthy, est, has_quat, quat, pre, status, u):
    """_post (or _post_attitude if not ``full``) for every row whose _pre passed, else (or if it
    fails) _safe; ``est`` (N, 6) the observer's angles and rates, ``obs_healthy`` (N,) its
    health, ``quat`` (N, 4) the measured attitude if ``has_quat``. ``status`` (N,) gets each
    row's OK or fault; in actuators mode ``u`` (N, 4) the motor commands the setpoint mixes to
    (what PX4 makes of an ActuatorTarget). The rows are independent (jit.parallel)."""
    for i in prange(bufs.shape[0]):
        b = bufs[i]
        code = int(pre[i, 0])
        if code == OK:
            e = est[i]
            q = quat[i]
            if full:
                code = _post(b, has_obs, obs_healthy[i], e[0], e[1], e[2], e[3], e[4], e[5], has_quat,
                             q[0], q[1], q[2], q[3])
            else:
                code = _post_attitude(b, has_obs, obs_healthy[i], e[0], e[1], e[2], e[3], e[4], e[5], has_quat,
                                      q[0], q[1], q[2], q[3])
        if code != OK:
            _safe(b, obs_healthy[i])
        status[i] = code
        if b[O_PAR + P_MODE] == M_ACTUATORS:
            o = O_OUT + O_SP
            u0, u1, u2, u3 = motor_commands(b[O_OUT + O_THRUST_NORM], b[o], b[o + 1], b[o + 2])
            ui = u[i]
            ui[0] = u0
            ui[1] = u1
            ui[2] = u2
            ui[3] = u3


_F = "float64"


def _floats(n: int) -> str:
    return ", ".join([_F] * n)


_SIG_POST = f"int64(float64[::1], boolean, {_floats(7)}, boolean, {_floats(4)})"
_inl = {"inline": "always"}
_clip = jit.njit_cached("float64(float64, float64, float64)", **_inl)(_clip)
_wrap_pi = jit.njit_cached("float64(float64)", **_inl)(_wrap_pi)
_smc = jit.njit_cached("UniTuple(float64, 3)(float64[::1], int64, float64, float64, float64)")(_smc)
_integrate = jit.njit_cached("boolean(float64[::1], int64, float64)", **_inl)(_integrate)
_integrate_into = jit.njit_cached("void(float64[::1], int64, float64[::1], int64, float64, float64)")(
    _integrate_into)
_land_detect = jit.njit_cached("boolean(float64[::1], float64, float64, float64, float64, float64)")(_land_detect)
_pre = jit.njit_cached(f"UniTuple(float64, 8)(float64[::1], boolean, {_floats(24)})")(_pre)
_inner = jit.njit_cached(f"int64(float64[::1], {_floats(11)}, boolean, {_floats(9)}, boolean, {_floats(4)})")(_inner)
_post = jit.njit_cached(_SIG_POST)(_post)
_post_attitude = jit.njit_cached(_SIG_POST)(_post_attitude)
_safe = jit.njit_cached("void(float64[::1], float64)")(_safe)
_reset = jit.njit_cached("void(float64[::1], float64, boolean, float64, float64)")(_reset)
_set_landed = jit.njit_cached("void(float64[::1], float64)")(_set_landed)
_pre_batch = jit.njit_cached("void(float64[:, ::1], boolean, float64[:, ::1], float64[:, ::1])")(_pre_batch)
_inputs_batch = jit.njit_cached()(_inputs_batch)        # lazily: the references come in several layouts
_post_batch = jit.njit_cached("void(float64[:, ::1], boolean, boolean, float64[::1], float64[:, ::1], boolean, "
                              "float64[:, ::1], float64[:, ::1], int64[::1], float64[:, ::1])")(_post_batch)


# --- one vehicle's parameters ------------------------------------------------------------------
def loop_gains(gains: Gains, output_mode: OutputMode) -> tuple[LoopGains, LoopGains]:
    """The (position, attitude) loop gains the mode flies: in attitude/rates mode PX4's own
    (slower) loops are inside the outer loop, so those come from the position_px4_modes /
    attitude_px4_modes sections (docs/control.md §5)."""
    if output_mode is OutputMode.ACTUATORS:
        return gains.position, gains.attitude
    return gains.position_px4_modes, gains.attitude_px4_modes


def px4_model_used(gains: Gains, output_mode: OutputMode) -> bool:
    """Is the torque told to the observer PX4's (a model of its loops) rather than the NDI's own?"""
    return output_mode is not OutputMode.ACTUATORS and gains.model["observer_torque"] == "px4_model"


def fill_parameters(buf: np.ndarray, params: VehicleParams, gains: Gains, output_mode: OutputMode,
                    mixer: Mixer | None = None) -> None:
    """Write one vehicle's constants (gains, limits, model, PX4's loops) into its buffer ``buf``
    (N_BUF floats; the state is left alone)."""
    mixer = mixer or Mixer(params)
    par = buf[O_PAR:O_PAR + N_PAR]
    axt = buf[O_AX:O_AX + 6 * N_AX]
    lim = gains.limits
    vmax = (lim["speed_max_xy_m_s"], lim["speed_max_xy_m_s"], lim["speed_max_z_m_s"])
    pos_gains, att_gains = loop_gains(gains, output_mode)
    for i in range(6):
        g = pos_gains if i < 3 else att_gains
        k = i % 3
        phi = g.boundary_layer[k]
        eps, a = g.terminal_eps, g.alpha_f
        axt[i * N_AX:(i + 1) * N_AX] = (
            g.k_p[k], g.k_i[k], g.K_f[k], g.eta_f[k], g.lambda_f[k], a, g.beta_f, 1.0 / phi,
            # the reaching law at the layer's edge, K + η Φ^β: the slope inside is k_in / Φ
            g.K_f[k] + g.eta_f[k] * phi ** g.beta_f,
            # the C¹ quadratic core of sig(e)^α for |e| < ε: φ = c1 e + c2 e|e|, matching value
            # and slope at ε
            eps, (2.0 - a) * eps ** (a - 1.0), (a - 1.0) * eps ** (a - 2.0),
            g.integral_limit[k], g.integral_band[k],
            vmax[k] if i < 3 else math.radians(lim["rate_max_deg_s"][k]))
    tilt_max = math.radians(lim["tilt_max_deg"])
    model = gains.model
    pf_gain = model["position_filter_gain_1_s"]
    if not pf_gain >= 0.0:
        raise ValueError(f"position filter gain must be >= 0 1/s, got {pf_gain!r}")
    px4_model = px4_model_used(gains, output_mode)
    if px4_model:
        px4_gains = Px4Gains()
        att = AttitudeController(px4_gains)
        rate = RateController(px4_gains, 1.0 / _DT_NOMINAL_S)
        alloc = L.Px4Allocator(mixer, int(round(px4_gains.mc_airmode)))
    par[0:29] = (
        tilt_max, math.tan(tilt_max), min(tilt_max, math.radians(lim["tilt_max_takeoff_deg"])),
        math.cos(min(math.radians(80.0), tilt_max + math.radians(15.0))),
        params.normalised_to_thrust(lim["thrust_min_norm"]), params.normalised_to_thrust(lim["thrust_max_norm"]),
        lim["accel_max_m_s2"], lim["angular_accel_max_rad_s2"],
        float(bool(model["cancel_drag"])),
        float(bool(model["gyroscopic"] and params.rotor_inertia_kg_m2 > 0.0)),
        float(bool(model["rotational_damping"])), model["attitude_ff_time_constant_s"],
        float(bool(model["attitude_ff_second_derivative"])), float(pf_gain), params.mass_kg, params.gravity_m_s2,
        params.rotor_inertia_kg_m2, params.thrust_coeff_n_s2, params.rotor_thrust_max_n, params.thrust_max_n,
        mixer.thrust_max_n, MODES[output_mode], float(px4_model), math.radians(80.0),
        alloc.airmode if px4_model else 0.0, alloc.thr_mdl_fac if px4_model else 0.0,
        params.hover_thrust_normalised, params.normalised_to_thrust(params.hover_thrust_normalised),
        params.weight_n)
    par[P_RATE_MAX:P_RATE_MAX + 3] = [math.radians(v) for v in lim["rate_max_deg_s"]]
    frac = lim["torque_max_fraction"]
    par[P_TAU_MAX:P_TAU_MAX + 3] = [frac * v for v in mixer.torque_max_nm]
    par[P_I:P_I + 3] = params.inertia_kg_m2
    par[P_CD1:P_CD1 + 3] = params.drag_linear_n_s_m
    par[P_CD2:P_CD2 + 3] = params.drag_quadratic_n_s2_m2
    par[P_CDAMP:P_CDAMP + 3] = params.rotational_damping_n_m_s
    par[P_TAU_MAX_FULL:P_TAU_MAX_FULL + 3] = mixer.torque_max_nm
    par[P_MIX_INV:P_MIX_INV + 16] = [v for row in mixer._inv for v in row]
    par[P_SPIN:P_SPIN + 4] = ROTOR_SPIN
    if px4_model:
        par[P_ATT:P_ATT + L.N_ATT_PAR] = att.par
        par[P_RATE:P_RATE + L.N_RATE_PAR] = rate.par
        par[P_ALC:P_ALC + 4 * L.N_ALLOC_ROWS] = alloc.table.ravel()

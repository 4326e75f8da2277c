"""A PX4-like cascaded controller: position P → velocity PID → thrust vector/attitude →
attitude P → body-rate PID → normalised torques.

It follows PX4's multicopter controllers (v1.14/v1.15 sources) closely enough to stand in
for them, and serves twice:

* the bridge (sim_bridge.px4_control / sim_bridge.bridge) emulates PX4 with
  :class:`AttitudeController` + :class:`RateController` (the inner loops that track
  SET_ATTITUDE_TARGET) and :class:`PositionController` (PX4's own hold / takeoff / land);
* :class:`CascadedPid` is the classical baseline of the paper's comparison tables, a
  :class:`~companion.control.base.FlightController` named ``"cascaded_pid"``.

The pieces, as PX4 has them:

``PositionController`` (mc_pos_control ``PositionControl``)
    vel_sp = vel_ff + MPC_XY_P/MPC_Z_P · (pos_sp − pos), horizontal norm limited with the
    position part first (``constrainXY``), vertical limited to the climb/descent maxima;
    acc_sp = acc_ff + K_p·e_v + ∫K_i·e_v − K_d·v̇ (D on the measured acceleration, taken as
    the 5 Hz low-passed derivative of the measured velocity as PX4's ``MPC_VELD_LP``);
    body z from (−a_x, −a_y, g), tilt limited to MPC_TILTMAX_AIR; collective thrust
    scaled by MPC_THR_HOVER/g and projected on the tilted axis, at least MPC_THR_MIN;
    vertical thrust first, MPC_THR_XY_MARG kept for the horizontal part, the thrust vector
    limited to MPC_THR_MAX; anti-windup: vertical integrator frozen while the thrust is at
    a limit in the wrong direction, horizontal tracking anti-reset-windup (Rundqwist) with
    gain 2/K_p, vertical integrator bounded by g. ``thrustToAttitude`` /
    ``bodyzToAttitude`` turn the thrust vector and the yaw setpoint into a quaternion.

``AttitudeController`` (mc_att_control ``AttitudeControl``)
    reduced attitude first (tilt), yaw blended in with MC_YAW_WEIGHT; error
    e = 2·Im(q⁻¹ ⊗ q_d) (canonical), rates = K ⊙ e + yaw-rate feed-forward about the world
    z axis, limited to MC_*RATE_MAX.

``RateController`` (mc_rate_control ``RateControl``)
    torque_norm = K·(P·e + ∫I·e − D·ω̇) + FF·ω_sp, D on the measured angular
    acceleration (gyro derivative, 30 Hz low pass as IMU_DGYRO_CUTOFF), integrator frozen
    in the direction the mixer saturates, I reduced for large errors, limited to
    MC_*R_INT_LIM, no integration while landed.

PX4's rate gains act on NORMALISED torque (−1..1, the mixer's input); companion.mixer
defines the scaling: τ = torque_norm · Mixer.torque_max_nm, so the same gains give the
physical loop gain K·τ_max/I on this airframe (F450: ≈ 25 s⁻¹ roll rate bandwidth with
MC_ROLLRATE_P = 0.15).

Deviations from PX4 (on purpose): no hover-thrust estimator (the velocity integrator
absorbs a wrong MPC_THR_HOVER, which defaults to the vehicle's computed hover thrust); no
attitude reference model / yaw-torque low pass (off or new in PX4); the gyro is used as
measured (PX4 low-passes it) — so the baseline sees the same sensor noise as the paper's
controllers; the attitude error vector is PX4's 2·sin(α/2)·axis form, not
:func:`companion.frames.attitude_error_vector`'s α·axis (identical for small errors).

Hot path: the attitude P law and the rate PID are companion.control.px4_loops' compiled
kernels (their one implementation); the position loop is plain floats and tuples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Mapping

import numpy as np

from .. import jit
from ..config import ConfigError, Field, Schema, load_yaml
from ..frames import euler_to_quat, quat_from_rotation_matrix, quat_to_euler
from ..messages import (
    ActuatorTarget,
    AttitudeTarget,
    ControlOutput,
    elapsed_s,
    Measurement,
    OutputMode,
    RatesTarget,
    TrajectoryPoint,
)
from ..mixer import Mixer
from ..vehicle import VehicleParams
from . import px4_loops

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

_DEG = math.pi / 180.0


@dataclass(frozen=True)
class Px4Gains:
    """PX4 parameters the cascade honours, with PX4's defaults (names as PX4's, lower case).

    mpc_thr_hover = None means "the vehicle's computed hover thrust" (what PX4's hover
    thrust estimator converges to).
    """

    # mc_pos_control
    mpc_xy_p: float = 0.95
    mpc_z_p: float = 1.0
    mpc_xy_vel_p_acc: float = 1.8
    mpc_xy_vel_i_acc: float = 0.4
    mpc_xy_vel_d_acc: float = 0.2
    mpc_z_vel_p_acc: float = 4.0
    mpc_z_vel_i_acc: float = 2.0
    mpc_z_vel_d_acc: float = 0.0
    mpc_xy_vel_max: float = 12.0
    mpc_z_vel_max_up: float = 3.0
    mpc_z_vel_max_dn: float = 1.5
    mpc_tiltmax_air: float = 45.0      # deg
    mpc_tiltmax_lnd: float = 12.0      # deg, while landed / taking off
    mpc_thr_min: float = 0.12
    mpc_thr_max: float = 1.0
    mpc_thr_hover: float | None = None
    mpc_thr_xy_marg: float = 0.3
    mpc_veld_lp: float = 5.0           # Hz, low pass of the velocity derivative (D term)
    # mc_att_control
    mc_roll_p: float = 6.5
    mc_pitch_p: float = 6.5
    mc_yaw_p: float = 2.8
    mc_yaw_weight: float = 0.4
    mc_rollrate_max: float = 220.0     # deg/s
    mc_pitchrate_max: float = 220.0
    mc_yawrate_max: float = 200.0
    # mc_rate_control (normalised torque per rad/s)
    mc_rollrate_p: float = 0.15
    mc_rollrate_i: float = 0.2
    mc_rollrate_d: float = 0.003
    mc_rollrate_ff: float = 0.0
    mc_rollrate_k: float = 1.0
    mc_rr_int_lim: float = 0.3
    mc_pitchrate_p: float = 0.15
    mc_pitchrate_i: float = 0.2
    mc_pitchrate_d: float = 0.003
    mc_pitchrate_ff: float = 0.0
    mc_pitchrate_k: float = 1.0
    mc_pr_int_lim: float = 0.3
    mc_yawrate_p: float = 0.2
    mc_yawrate_i: float = 0.1
    mc_yawrate_d: float = 0.0
    mc_yawrate_ff: float = 0.0
    mc_yawrate_k: float = 1.0
    mc_yr_int_lim: float = 0.3
    imu_dgyro_cutoff: float = 30.0     # Hz, low pass of the gyro derivative (rate D term)
    # used by the emulated PX4 only (sim_bridge.px4_control), not by this module's loops
    imu_gyro_cutoff: float = 40.0      # Hz, PX4's gyro low pass before the rate loop
    mc_airmode: float = 0.0            # 0 off, 1 roll/pitch, 2 roll/pitch/yaw (control allocator)
    thr_mdl_fac: float = 0.0           # PX4's thrust model: rel_thrust = f·u² + (1 − f)·u

    @classmethod
    def from_params(cls, params: Mapping[str, float], source: str | None = None) -> "Px4Gains":
        """From PX4 parameter names (any case, e.g. a bridge parameter store); unknown names
        are ignored (a store holds many more), known ones are range-checked."""
        known = {f.name for f in fields(cls)}
        values = {}
        for k, v in params.items():
            name = k.lower()
            if name in known:
                values[name] = v
        return _gains_from_dict(values, source)

    @classmethod
    def load(cls, path) -> "Px4Gains":
        """A YAML file of PX4 parameter names (lower or upper case) → gains; unknown keys,
        wrong types and out-of-range values are ConfigError."""
        raw = load_yaml(path)
        return _gains_from_dict({str(k).lower(): v for k, v in raw.items()}, str(path), strict=True)


def _gains_schema() -> Schema:
    spec: dict[str, Field] = {}
    for f in fields(Px4Gains):
        default = f.default
        lo, hi = 0.0, 100.0
        if f.name.endswith("_max") and "rate" in f.name:
            lo, hi = 1.0, 1800.0
        elif f.name in ("mpc_tiltmax_air", "mpc_tiltmax_lnd"):
            lo, hi = 1.0, 89.0
        elif f.name.startswith("mpc_thr_") or f.name in ("mc_yaw_weight", "thr_mdl_fac"):
            lo, hi = 0.0, 1.0
        elif f.name == "mc_airmode":
            lo, hi = 0.0, 2.0
        elif f.name in ("imu_gyro_cutoff", "imu_dgyro_cutoff"):
            lo, hi = 0.0, 1000.0
        spec[f.name] = Field("float", default=default, min=lo, max=hi)
    return Schema(spec)


_SCHEMA = _gains_schema()


def _gains_from_dict(values: dict, source, strict: bool = False) -> Px4Gains:
    if not strict:
        values = {k: v for k, v in values.items() if k in _SCHEMA.fields}
    d = _SCHEMA.validate(values, source)
    g = Px4Gains(**d)
    if g.mpc_thr_min >= g.mpc_thr_max:
        raise ConfigError(source, "mpc_thr_min", f"{g.mpc_thr_min} must be below mpc_thr_max ({g.mpc_thr_max})")
    return g


# ---------------------------------------------------------------------------------------
# Small vector/quaternion helpers on tuples (hot path)

def body_z_to_attitude(body_z: Vec3, yaw_sp: float) -> Quat:
    """PX4 ``ControlMath::bodyzToAttitude``: desired body z axis (NED, pointing down through
    the vehicle, i.e. opposite to the thrust) and yaw → attitude quaternion."""
    bx_, by_, bz_ = body_z
    n2 = bx_ * bx_ + by_ * by_ + bz_ * bz_
    if n2 < 1.2e-7:
        bx_, by_, bz_, n2 = 0.0, 0.0, 1.0, 1.0
    n = math.sqrt(n2)
    bx_, by_, bz_ = bx_ / n, by_ / n, bz_ / n
    ycx, ycy = -math.sin(yaw_sp), math.cos(yaw_sp)
    # body_x = y_C × body_z
    xx = ycy * bz_
    xy = -ycx * bz_
    xz = ycx * by_ - ycy * bx_
    if bz_ < 0.0:
        xx, xy, xz = -xx, -xy, -xz
    if abs(bz_) < 1e-6:
        xx, xy, xz = 0.0, 0.0, 1.0
    nx = math.sqrt(xx * xx + xy * xy + xz * xz)
    xx, xy, xz = xx / nx, xy / nx, xz / nx
    # body_y = body_z × body_x
    yx = by_ * xz - bz_ * xy
    yy = bz_ * xx - bx_ * xz
    yz = bx_ * xy - by_ * xx
    return quat_from_rotation_matrix(((xx, yx, bx_), (xy, yy, by_), (xz, yz, bz_)))


def _constrain_xy(v0x: float, v0y: float, v1x: float, v1y: float, vmax: float) -> tuple[float, float]:
    """PX4 ``ControlMath::constrainXY``: limit |v0 + v1| to vmax, v0 (position part) first."""
    sx, sy = v0x + v1x, v0y + v1y
    if math.hypot(sx, sy) <= vmax:
        return sx, sy
    n0 = math.hypot(v0x, v0y)
    if n0 >= vmax:
        return v0x / n0 * vmax, v0y / n0 * vmax
    if math.hypot(v1x - v0x, v1y - v0y) < 0.001:
        return v0x / n0 * vmax, v0y / n0 * vmax
    n1 = math.hypot(v1x, v1y)
    if n0 < 0.001:
        return v1x / n1 * vmax, v1y / n1 * vmax
    ux, uy = v1x / n1, v1y / n1
    m = ux * v0x + uy * v0y
    c = v0x * v0x + v0y * v0y - vmax * vmax
    s = -m + math.sqrt(m * m - c)
    return v0x + ux * s, v0y + uy * s


def _finite(*values: float) -> bool:
    # nan, ±inf and inf − inf all make the plain sum non-finite
    return math.isfinite(sum(values))


# ---------------------------------------------------------------------------------------

class PositionController:
    """PX4's position and velocity loops: (measurement, reference) → AttitudeTarget.

    ``update(meas, ref)`` is all the bridge needs for PX4's own modes: hold (ref = the hold
    point, zero velocity), takeoff and land (ref moving vertically at MPC_TKO_SPEED /
    MPC_LAND_SPEED); the returned AttitudeTarget goes to :class:`Px4InnerLoops`.
    """

    def __init__(self, params: VehicleParams, gains: Px4Gains | None = None, rate_hz: float = 250.0):
        g = gains or Px4Gains()
        self.params = params
        self.gains = g
        self.default_dt_s = 1.0 / rate_hz
        self.g = params.gravity_m_s2
        self.hover_thrust = g.mpc_thr_hover if g.mpc_thr_hover is not None else params.hover_thrust_normalised
        self._kp = (g.mpc_xy_p, g.mpc_xy_p, g.mpc_z_p)
        self._kv = (g.mpc_xy_vel_p_acc, g.mpc_xy_vel_p_acc, g.mpc_z_vel_p_acc)
        self._ki = (g.mpc_xy_vel_i_acc, g.mpc_xy_vel_i_acc, g.mpc_z_vel_i_acc)
        self._kd = (g.mpc_xy_vel_d_acc, g.mpc_xy_vel_d_acc, g.mpc_z_vel_d_acc)
        self.tilt_max_rad = g.mpc_tiltmax_air * _DEG
        self.tilt_max_landed_rad = min(g.mpc_tiltmax_lnd, g.mpc_tiltmax_air) * _DEG
        self.thr_min = max(g.mpc_thr_min, 10e-4)
        self.thr_max = g.mpc_thr_max
        self.reset()

    def reset(self) -> None:
        self.vel_int: list[float] = [0.0, 0.0, 0.0]
        self._t_last: float | None = None
        self._vel_last: Vec3 | None = None
        self.vel_dot: list[float] = [0.0, 0.0, 0.0]
        # last outputs, for logging
        self.vel_sp: Vec3 = (0.0, 0.0, 0.0)
        self.acc_sp: Vec3 = (0.0, 0.0, 0.0)
        self.thr_sp: Vec3 = (0.0, 0.0, -self.hover_thrust)

    def _dt(self, t_s: float) -> float:
        dt = self.default_dt_s if self._t_last is None else elapsed_s(t_s, self._t_last)
        self._t_last = t_s
        # PX4 clamps the loop dt the same way: a stalled or repeated sample must not blow up the
        # integrator or the derivative
        if not (0.0005 <= dt <= 0.1):
            dt = self.default_dt_s
        return dt

    def update(self, meas: Measurement, ref: TrajectoryPoint, landed: bool = False) -> AttitudeTarget:
        """One cycle. ``landed`` (PX4's land detector, or the takeoff detection of
        :class:`CascadedPid`): tilt limited to MPC_TILTMAX_LND and the horizontal velocity
        integrator held at zero, as PX4 does until the vehicle is airborne."""
        dt = self._dt(meas.t_s)
        px, py, pz = meas.pos_ned_m
        vx, vy, vz = meas.vel_ned_m_s
        g = self.g

        # velocity derivative for the D term (PX4: BlockDerivative with MPC_VELD_LP)
        vd = self.vel_dot
        if self._vel_last is not None:
            b = dt / (dt + 1.0 / (2.0 * math.pi * self.gains.mpc_veld_lp))
            lx, ly, lz = self._vel_last
            vd[0] += b * ((vx - lx) / dt - vd[0])
            vd[1] += b * ((vy - ly) / dt - vd[1])
            vd[2] += b * ((vz - lz) / dt - vd[2])
        self._vel_last = (vx, vy, vz)

        # position P with velocity feed-forward
        kp = self._kp
        rpx, rpy, rpz = ref.pos_ned_m
        rvx, rvy, rvz = ref.vel_ned_m_s
        ppx, ppy, ppz = kp[0] * (rpx - px), kp[1] * (rpy - py), kp[2] * (rpz - pz)
        vsx, vsy = _constrain_xy(ppx, ppy, rvx, rvy, self.gains.mpc_xy_vel_max)
        vsz = min(max(rvz + ppz, -self.gains.mpc_z_vel_max_up), self.gains.mpc_z_vel_max_dn)
        self.vel_sp = (vsx, vsy, vsz)

        # velocity PID with acceleration feed-forward
        kv, ki, kd = self._kv, self._ki, self._kd
        vi = self.vel_int
        ex, ey, ez = vsx - vx, vsy - vy, vsz - vz
        rax, ray, raz = ref.acc_ned_m_s2
        ax = rax + kv[0] * ex + vi[0] - kd[0] * vd[0]
        ay = ray + kv[1] * ey + vi[1] - kd[1] * vd[1]
        az = raz + kv[2] * ez + vi[2] - kd[2] * vd[2]
        self.acc_sp = (ax, ay, az)

        # acceleration → thrust vector (PX4 _accelerationControl)
        bzx, bzy, bzz = -ax, -ay, g
        n = math.sqrt(bzx * bzx + bzy * bzy + bzz * bzz)
        bzx, bzy, bzz = bzx / n, bzy / n, bzz / n
        tilt = self.tilt_max_landed_rad if landed else self.tilt_max_rad
        cos_tilt = math.cos(tilt)
        if bzz < cos_tilt:   # limitTilt against the world's up axis (0, 0, 1)
            rn = math.hypot(bzx, bzy)
            if rn < 1e-7:
                bzx, bzy, rn = 1.0, 0.0, 1.0
            s = math.sin(tilt) / rn
            bzx, bzy, bzz = bzx * s, bzy * s, cos_tilt
        hover = self.hover_thrust
        collective = (az * (hover / g) - hover) / bzz
        collective = min(collective, -self.thr_min)
        tx, ty, tz = bzx * collective, bzy * collective, bzz * collective

        # vertical anti-windup: thrust at a limit and the error asks for more of it
        if (tz >= -self.thr_min and ez >= 0.0) or (tz <= -self.thr_max and ez <= 0.0):
            ez = 0.0

        # vertical first, keeping a horizontal margin; then the horizontal rest
        thr_max = self.thr_max
        txy = math.hypot(tx, ty)
        alloc_xy = min(txy, self.gains.mpc_thr_xy_marg)
        tz = max(tz, -math.sqrt(max(thr_max * thr_max - alloc_xy * alloc_xy, 0.0)))
        rest = thr_max * thr_max - tz * tz
        thr_max_xy = math.sqrt(rest) if rest > 0.0 else 0.0
        if txy > thr_max_xy:
            k = thr_max_xy / txy
            tx, ty = tx * k, ty * k
        self.thr_sp = (tx, ty, tz)

        # horizontal tracking anti-reset-windup (Rundqwist 1990), only while saturated
        scale = g / hover
        prx, pry = tx * scale, ty * scale
        if ax * ax + ay * ay > prx * prx + pry * pry:
            arw = 2.0 / kv[0]
            ex -= arw * (ax - prx)
            ey -= arw * (ay - pry)

        if _finite(ex, ey, ez):
            vi[0] += ex * ki[0] * dt
            vi[1] += ey * ki[1] * dt
            vi[2] += ez * ki[2] * dt
        vi[2] = max(-g, min(g, vi[2]))
        if landed:
            vi[0] = vi[1] = 0.0

        q_sp = body_z_to_attitude((-tx, -ty, -tz), ref.yaw_rad)
        thrust = math.sqrt(tx * tx + ty * ty + tz * tz)
        return AttitudeTarget(q=q_sp, thrust_norm=thrust, yaw_rate_ff_rad_s=ref.yaw_rate_rad_s)


class AttitudeController:
    """PX4's attitude P loop (:func:`~companion.control.px4_loops.attitude_rates`):
    (attitude, attitude setpoint, yaw-rate ff) → body-rate setpoint."""

    def __init__(self, gains: Px4Gains | None = None, backend: str | None = None):
        g = gains or Px4Gains()
        self.gains = g
        self.yaw_w = min(max(g.mc_yaw_weight, 0.0), 1.0)
        kyaw = g.mc_yaw_p / self.yaw_w if self.yaw_w > 1e-4 else g.mc_yaw_p
        self._k = (g.mc_roll_p, g.mc_pitch_p, kyaw)
        self._lim = (g.mc_rollrate_max * _DEG, g.mc_pitchrate_max * _DEG, g.mc_yawrate_max * _DEG)
        #: the kernel's parameters (px4_loops.ATT_*)
        self.par = np.zeros(px4_loops.N_ATT_PAR)
        self.par[px4_loops.ATT_K:px4_loops.ATT_K + 3] = self._k
        self.par[px4_loops.ATT_LIM:px4_loops.ATT_LIM + 3] = self._lim
        self.par[px4_loops.ATT_YAW_W] = self.yaw_w
        self._rates = jit.select(px4_loops.attitude_rates, backend)

    def update(self, q: Quat, q_sp: Quat, yaw_rate_ff_rad_s: float = 0.0) -> Vec3:
        """q, q_sp: body→NED, q_sp of unit length."""
        return self._rates(self.par, float(q[0]), float(q[1]), float(q[2]), float(q[3]), float(q_sp[0]),
                           float(q_sp[1]), float(q_sp[2]), float(q_sp[3]), float(yaw_rate_ff_rad_s))


class RateController:
    """PX4's body-rate PID on normalised torque (:func:`~companion.control.px4_loops.rate_pid`):
    (gyro, rate setpoint) → torque_norm (−1..1).

    Call :meth:`set_saturation` after mixing (PX4 feeds the allocator's saturation flags
    back) so the integrator does not wind up against a saturated mixer. ``state``: an array of
    px4_loops.N_RATE_ST float64 to keep the state in (a view into an owner's larger state, as
    sim_bridge.px4_control.Px4InnerLoops passes); default its own.
    """

    def __init__(self, gains: Px4Gains | None = None, rate_hz: float = 250.0, backend: str | None = None,
                 state: np.ndarray | None = None):
        g = gains or Px4Gains()
        self.gains = g
        self.default_dt_s = 1.0 / rate_hz
        kk = (g.mc_rollrate_k, g.mc_pitchrate_k, g.mc_yawrate_k)
        self._p = (kk[0] * g.mc_rollrate_p, kk[1] * g.mc_pitchrate_p, kk[2] * g.mc_yawrate_p)
        self._i = (kk[0] * g.mc_rollrate_i, kk[1] * g.mc_pitchrate_i, kk[2] * g.mc_yawrate_i)
        self._d = (kk[0] * g.mc_rollrate_d, kk[1] * g.mc_pitchrate_d, kk[2] * g.mc_yawrate_d)
        self._ff = (g.mc_rollrate_ff, g.mc_pitchrate_ff, g.mc_yawrate_ff)
        self.int_lim = (g.mc_rr_int_lim, g.mc_pr_int_lim, g.mc_yr_int_lim)
        self._tau_d = 1.0 / (2.0 * math.pi * g.imu_dgyro_cutoff) if g.imu_dgyro_cutoff > 0 else 0.0
        L = px4_loops
        #: the kernel's parameters (px4_loops.RATE_* of the parameters)
        self.par = np.zeros(L.N_RATE_PAR)
        for at, v in ((L.RATE_P, self._p), (L.RATE_I, self._i), (L.RATE_D, self._d), (L.RATE_FF, self._ff),
                      (L.RATE_ILIM, self.int_lim)):
            self.par[at:at + 3] = v
        self.par[L.RATE_TAU_D] = self._tau_d
        if state is None:
            state = np.zeros(L.N_RATE_ST)
        elif state.shape != (L.N_RATE_ST,) or state.dtype != np.float64:
            raise ValueError(f"RateController state: float64 array of {L.N_RATE_ST}, got {state.dtype} {state.shape}")
        #: the state (px4_loops.RATE_* of the state); rate_int and ang_acc are views into it
        self.state = state
        self.rate_int = state[L.RATE_INT:L.RATE_INT + 3]
        self.ang_acc = state[L.RATE_ACC:L.RATE_ACC + 3]
        self._torque = jit.select(L.rate_torque, backend)
        self._pid = jit.select(L.rate_pid, backend)
        self.reset()

    def reset(self) -> None:
        self.state[:] = 0.0

    @property
    def sat_pos(self) -> tuple[bool, bool, bool]:
        s = self.state[px4_loops.RATE_SAT_POS:px4_loops.RATE_SAT_POS + 3]
        return (bool(s[0]), bool(s[1]), bool(s[2]))

    @property
    def sat_neg(self) -> tuple[bool, bool, bool]:
        s = self.state[px4_loops.RATE_SAT_NEG:px4_loops.RATE_SAT_NEG + 3]
        return (bool(s[0]), bool(s[1]), bool(s[2]))

    def set_saturation(self, positive: tuple[bool, bool, bool], negative: tuple[bool, bool, bool]) -> None:
        st, p, n = self.state, px4_loops.RATE_SAT_POS, px4_loops.RATE_SAT_NEG
        st[p:p + 3] = [1.0 if v else 0.0 for v in positive]
        st[n:n + 3] = [1.0 if v else 0.0 for v in negative]

    def update(self, rates: Vec3, rates_sp: Vec3, dt_s: float | None = None, landed: bool = False,
               angular_accel: Vec3 | None = None) -> Vec3:
        """``angular_accel``: the D term's angular acceleration if the caller filters the gyro
        as PX4 does (sim_bridge.px4_control); None: the first-order low-passed derivative of
        ``rates`` made here."""
        dt = self.default_dt_s if dt_s is None else float(dt_s)
        args = (float(rates[0]), float(rates[1]), float(rates[2]), float(rates_sp[0]), float(rates_sp[1]),
                float(rates_sp[2]), dt, bool(landed))
        if angular_accel is None:
            return self._torque(self.state, self.par, *args)
        self.ang_acc[:] = angular_accel
        return self._pid(self.state, self.par, *args)


def mix_with_saturation(mixer: Mixer, thrust_norm: float, torque_norm: Vec3,
                        eps: float = 1e-6) -> tuple[tuple[float, float, float, float], tuple[bool, bool, bool], tuple[bool, bool, bool]]:
    """Mix like PX4 and report which torque axes were cut (PX4's saturation flags).

    Returns (motor commands, positive-saturated axes, negative-saturated axes): an axis is
    positively saturated when the mixer delivered less than asked in the + direction.
    """
    u = mixer.motor_commands(thrust_norm, torque_norm)
    _, got = mixer.controls_from_commands(u)
    pos = (got[0] < torque_norm[0] - eps, got[1] < torque_norm[1] - eps, got[2] < torque_norm[2] - eps)
    neg = (got[0] > torque_norm[0] + eps, got[1] > torque_norm[1] + eps, got[2] > torque_norm[2] + eps)
    return u, pos, neg


class CascadedPid:
    """The PX4-like cascade as a FlightController: the classical baseline.

    ``output_mode`` picks where the cascade is cut: ATTITUDE (the position loop's
    AttitudeTarget, PX4 does the rest), RATES (plus the attitude loop) or ACTUATORS (the
    whole cascade down to normalised torques, mixed by PX4 without control of its own).
    ATTITUDE and RATES give the same flight (the emulated PX4 runs the same attitude and rate
    code); ACTUATORS is close but not identical: this rate loop sees the raw gyro and mixes
    with companion.mixer, the emulated PX4 filters the gyro and allocates as PX4 does
    (sim_bridge.px4_control). No estimator: it flies on the measurement.
    """

    name = "cascaded_pid"

    #: takeoff detection: airborne once climbing faster than this, or this far above the start
    TAKEOFF_CLIMB_RATE_M_S = 0.2
    TAKEOFF_HEIGHT_M = 1.0
    #: at reset, landed if this close to the local origin's height (PX4's local frame starts on
    #: the ground) and at rest
    LANDED_HEIGHT_M = 0.5

    def __init__(self, params: VehicleParams, output_mode: OutputMode | str = OutputMode.ACTUATORS,
                 gains: Px4Gains | None = None, rate_hz: float = 250.0):
        self.params = params
        self.output_mode = OutputMode(output_mode)
        self.gains = gains or Px4Gains()
        self.position = PositionController(params, self.gains, rate_hz)
        self.attitude = AttitudeController(self.gains)
        self.rate = RateController(self.gains, rate_hz)
        self.mixer = Mixer(params)
        self.default_dt_s = 1.0 / rate_hz
        self._t_last: float | None = None
        self.rejected = 0
        self.landed = False
        self._z0 = 0.0
        #: an external land detector's verdict (set_landed), None = the take-off detection below
        self.landed_override: bool | None = None

    def set_landed(self, landed: bool | None) -> None:
        """An external land detector's verdict (PX4's land detector; the runner's airborne
        start): True/False overrides the take-off detection, None returns to it."""
        self.landed_override = landed
        if landed is not None:
            self.landed = bool(landed)

    def reset(self, meas: Measurement) -> None:
        self.position.reset()
        self.rate.reset()
        self._t_last = None
        self.rejected = 0
        # PX4 holds integrators and limits tilt until its land detector says airborne; the
        # companion has no land detector, so: on the ground at start if at the local origin's
        # height and at rest; airborne once it climbs.
        v = meas.vel_ned_m_s
        z = meas.pos_ned_m[2]
        at_rest = math.isfinite(v[0] + v[1] + v[2]) and math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2) < 0.1
        self.landed = bool(math.isfinite(z) and abs(z) < self.LANDED_HEIGHT_M and at_rest)
        self._z0 = z if math.isfinite(z) else 0.0

    def _update_landed(self, meas: Measurement) -> None:
        if self.landed_override is not None:
            self.landed = self.landed_override
            return
        if self.landed and (meas.vel_ned_m_s[2] < -self.TAKEOFF_CLIMB_RATE_M_S
                            or meas.pos_ned_m[2] < self._z0 - self.TAKEOFF_HEIGHT_M):
            self.landed = False

    def _safe_output(self, meas: Measurement) -> ControlOutput:
        """Non-finite input: level at hover thrust (or zero torque with hover thrust)."""
        self.rejected += 1
        hover = self.position.hover_thrust
        yaw = meas.euler_rad[2] if math.isfinite(meas.euler_rad[2]) else 0.0
        if self.output_mode is OutputMode.ATTITUDE:
            sp = AttitudeTarget(q=euler_to_quat(0.0, 0.0, yaw), thrust_norm=hover)
        elif self.output_mode is OutputMode.RATES:
            sp = RatesTarget(rates_frd_rad_s=(0.0, 0.0, 0.0), thrust_norm=hover)
        else:
            sp = ActuatorTarget(torque_norm=(0.0, 0.0, 0.0), thrust_norm=hover)
        return ControlOutput(setpoint=sp, estimate=None, signals={"healthy": 0.0, "rejected": float(self.rejected)})

    def update(self, meas: Measurement, ref: TrajectoryPoint) -> ControlOutput:
        e, w, p, v = meas.euler_rad, meas.gyro_frd_rad_s, meas.pos_ned_m, meas.vel_ned_m_s
        if not _finite(*e, *w, *p, *v, meas.t_s):
            return self._safe_output(meas)
        self._update_landed(meas)
        landed = self.landed
        att_sp = self.position.update(meas, ref, landed)
        phi_d, theta_d, psi_d = quat_to_euler(att_sp.q)
        signals = {"phi_d": phi_d, "theta_d": theta_d, "psi_d": psi_d, "thrust_norm": att_sp.thrust_norm,
                   "landed": 1.0 if landed else 0.0}
        if self.output_mode is OutputMode.ATTITUDE:
            return ControlOutput(setpoint=att_sp, estimate=None, signals=signals)

        q = meas.quat if meas.quat is not None else euler_to_quat(*e)
        rates_sp = self.attitude.update(q, att_sp.q, att_sp.yaw_rate_ff_rad_s)
        signals["p_d"], signals["q_d"], signals["r_d"] = rates_sp
        if self.output_mode is OutputMode.RATES:
            return ControlOutput(setpoint=RatesTarget(rates_sp, att_sp.thrust_norm), estimate=None, signals=signals)

        t = meas.t_s
        dt = self.default_dt_s if self._t_last is None else elapsed_s(t, self._t_last)
        if not (0.0005 <= dt <= 0.1):
            dt = self.default_dt_s
        self._t_last = t
        torque = self.rate.update(w, rates_sp, dt, landed)
        _, pos, neg = mix_with_saturation(self.mixer, att_sp.thrust_norm, torque)
        self.rate.set_saturation(pos, neg)
        return ControlOutput(setpoint=ActuatorTarget(torque, att_sp.thrust_norm), estimate=None, signals=signals)


def load_px4_gains(path=None) -> Px4Gains:
    """PX4 defaults, or a YAML file of PX4 parameter names overriding some of them."""
    return Px4Gains() if path is None else Px4Gains.load(path)


__all__ = [
    "Px4Gains",
    "PositionController",
    "AttitudeController",
    "RateController",
    "CascadedPid",
    "body_z_to_attitude",
    "mix_with_saturation",
    "load_px4_gains",
]

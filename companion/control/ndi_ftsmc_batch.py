"""The NDI-FTSMC of :mod:`companion.control.ndi_ftsmc` for N vehicles at once (numpy).

:class:`BatchedNdiFtsmc` is the same controller's maths, vectorised over a batch: every
vehicle has its own gains (a tuner flies N gain sets in one batch), its own integrators,
filters, land detector and take-off tilt. Each row does the same floating-point
operations in the same order as :meth:`NdiFtsmc.update` does for that vehicle, so the
two agree to rounding (numpy's sin/cos/pow may differ from libm's in the last ulp;
tests/test_batched_sim.py states and checks the tolerance).

What it covers, and what it does not (docs/performance.md, "Batched simulator"):

* output mode ``actuators`` only (the whole paper controller: outer position loop, inner
  attitude loop, torque NDI); the ``attitude``/``rates`` modes need PX4's loops in the batch;
* the observer batched too (:class:`companion.estimation.observer_batch.BatchedNNObserver`,
  the MLNN or the single-layer network, each vehicle adapting its own copy), or none: then
  the controller flies on the measured attitude and gyro, as ``NdiFtsmc(observer=None)``;
* the built-in land detector, or "in the air" from the start (``set_landed(False)``, the
  paper's airborne set-up); not an external detector's "landed";
* no safe setpoint: a vehicle whose inputs or commands are not finite is reported in
  ``faulted`` (the batched simulator stops it) instead of flying on at hover.

Pure numpy: no MAVLink, no asyncio (the import contract of pyproject.toml).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..estimation.observer_batch import BatchedNNObserver
from ..messages import elapsed_s
from ..mixer import ROTOR_SPIN, Mixer, motor_commands_batch
from ..vehicle import VehicleParams
from .gains import Gains, LoopGains, load_gains
from .ndi_ftsmc import (
    _DT_MAX_S,
    _DT_MIN_S,
    _DT_NOMINAL_S,
    LIFTOFF_CLEARANCE_M,
    RATE_LIMIT_GAIN_1_S,
    TAKEOFF_TILT_SLEW_RAD_S,
)

_TWO_PI = 2.0 * math.pi


class _BatchedAxes:
    """The constants of one sliding-mode loop for N vehicles: arrays (3, N), one row per axis;
    the loop's exponents and ε are plain floats where the whole batch shares them (the usual
    case: a scalar power is cheaper than a broadcast one), else (N,) arrays. The same
    precomputation as ``ndi_ftsmc._Axis`` (c1, c2, k_in), row by row."""

    def __init__(self, loops: Sequence[LoopGains], vmax: np.ndarray):
        def vec(name):
            return np.array([getattr(g, name) for g in loops], dtype=float).T.copy()

        def col(name):
            vals = [float(getattr(g, name)) for g in loops]
            return vals[0] if len(set(vals)) == 1 else np.array(vals)

        self.vmax = vmax
        self.kp = vec("k_p")
        self.ki = vec("k_i")
        self.K = vec("K_f")
        self.eta = vec("eta_f")
        self.lam = vec("lambda_f")
        self.alpha = col("alpha_f")
        self.beta = col("beta_f")
        phi = vec("boundary_layer")
        self.inv_phi = 1.0 / phi
        self.k_in = self.K + self.eta * phi ** self.beta
        self.eps = col("terminal_eps")
        a, eps = self.alpha, self.eps
        self.c1 = (2.0 - a) * eps ** (a - 1.0)
        self.c2 = (a - 1.0) * eps ** (a - 2.0)
        # products the scalar law forms first (lam·α, 2·c2): the same values, formed once
        self.lam_alpha = self.lam * a
        self.two_c2 = 2.0 * self.c2
        self.ilim = vec("integral_limit")
        self.iband = vec("integral_band")


def smc_batch(ax: _BatchedAxes, e: np.ndarray, de: np.ndarray, ie: np.ndarray):
    """``ndi_ftsmc._smc`` on (3, N) arrays: (s, rate-command part, second-derivative part)."""
    ae = np.abs(e)
    outer = ae >= ax.eps
    lam = ax.lam
    # the power branch where |e| ≥ ε; elsewhere a placeholder ≥ ε (no 0**α, no 0/0), discarded
    ae_p = np.maximum(ae, ax.eps)
    pa = ae_p ** ax.alpha
    term = np.where(outer, lam * np.copysign(pa, e), lam * (ax.c1 * e + ax.c2 * e * ae))
    dterm = np.where(outer, ax.lam_alpha * pa / ae_p, lam * (ax.c1 + ax.two_c2 * ae))
    vpart = ax.kp * e + ax.ki * ie + term
    dpart = ax.kp * de + ax.ki * e + dterm * de
    vm = ax.vmax
    clipped = (vpart > vm) | (vpart < -vm)
    if clipped.any():
        # speed (rate) limit of the first-order command: constant there, its derivative dropped
        vpart = np.minimum(np.maximum(vpart, -vm), vm)
        dpart = np.where(clipped, 0.0, dpart)
    s = de + vpart
    x = s * ax.inv_phi
    reach = ax.k_in * x
    hi, lo = x > 1.0, x < -1.0
    out = hi | lo
    if out.any():
        # outside the boundary layer: the fast terminal reaching law itself
        pb = np.abs(s) ** ax.beta
        reach = np.where(hi, ax.K + ax.eta * pb, np.where(lo, -ax.K - ax.eta * pb, reach))
    return s, vpart, dpart + reach


def _integrate_mask(ax: _BatchedAxes, e: np.ndarray) -> np.ndarray:
    """``ndi_ftsmc._integrate``: |e| within the band and k_p e below the speed (rate) limit."""
    v = ax.kp * e
    return (e <= ax.iband) & (e >= -ax.iband) & (-ax.vmax < v) & (v < ax.vmax)


def _clip(v, lo, hi):
    """min(max(v, lo), hi): np.clip's result, without its Python-level overhead."""
    return np.minimum(np.maximum(v, lo), hi)


class BatchedNdiFtsmc:
    """N NDI-FTSMC controllers (``actuators`` mode) stepped together, on a batched observer
    or on the measurements.

    ``gains``: one :class:`Gains` (or name/path) for every vehicle, or a sequence of N.
    ``params``: the controllers' nominal vehicle (their model, not the perturbed plant).
    :meth:`update` takes the measurements as arrays and returns the motor commands of the
    mixer (4, N), what ``Px4InnerLoops`` makes of the ActuatorTarget.
    """

    def __init__(self, params: VehicleParams, gains: Gains | str | Sequence[Gains | str] | None, n: int,
                 observer: BatchedNNObserver | None = None):
        """``observer``: the batched MLNN/single-layer rate observer the controller flies on
        (as ``NdiFtsmc(..., observer=...)``), or None: the measured attitude and gyro."""
        if n < 1:
            raise ValueError(f"a batch needs at least one vehicle, got n = {n}")
        if gains is None or isinstance(gains, (Gains, str)):
            gl = [gains if isinstance(gains, Gains) else load_gains(gains)] * n
        else:
            loaded: dict[str, Gains] = {}   # a name given N times is read once
            gl = []
            for g in gains:
                if not isinstance(g, Gains):
                    key = str(g)
                    if key not in loaded:
                        loaded[key] = load_gains(g)
                    g = loaded[key]
                gl.append(g)
            if len(gl) != n:
                raise ValueError(f"{len(gl)} gain sets for {n} vehicles")
        self.n = n
        self.params = params
        self.gains = gl
        if observer is not None and observer.n != n:
            raise ValueError(f"an observer batch of {observer.n} for {n} vehicles")
        self.observer = observer
        models = {tuple(sorted((k, v) for k, v in g.model.items() if k in ("cancel_drag", "gyroscopic",
                                                                             "rotational_damping",
                                                                             "attitude_ff_second_derivative")))
                  for g in gl}
        if len(models) != 1:
            raise ValueError("the model switches (cancel_drag, gyroscopic, rotational_damping, "
                             "attitude_ff_second_derivative) must be the same for the whole batch")
        model = gl[0].model
        self._cancel_drag = bool(model["cancel_drag"])
        self._gyro_comp = bool(model["gyroscopic"]) and params.rotor_inertia_kg_m2 > 0.0
        self._damp_comp = bool(model["rotational_damping"])
        self._ff2 = bool(model["attitude_ff_second_derivative"])
        self._ff_tau = np.array([float(g.model["attitude_ff_time_constant_s"]) for g in gl])
        self._pos_gain = np.array([float(g.model["position_filter_gain_1_s"]) for g in gl])

        def lim(name):
            return np.array([float(g.limits[name]) for g in gl])

        vmax_pos = np.stack((lim("speed_max_xy_m_s"), lim("speed_max_xy_m_s"), lim("speed_max_z_m_s")))
        self._rate_max = np.radians(np.array([g.limits["rate_max_deg_s"] for g in gl], dtype=float)).T.copy()
        # actuators mode: the `position` section (the PX4 modes' section is for attitude/rates)
        self._pos_ax = _BatchedAxes([g.position for g in gl], vmax_pos)
        self._att_ax = _BatchedAxes([g.attitude for g in gl], self._rate_max)
        self._tilt_max = np.radians(lim("tilt_max_deg"))
        self._tilt_takeoff = np.minimum(self._tilt_max, np.radians(lim("tilt_max_takeoff_deg")))
        self._cos_tilt_floor = np.cos(np.minimum(math.radians(80.0), self._tilt_max + math.radians(15.0)))
        self._t_min = lim("thrust_min_norm") * params.thrust_max_n
        self._t_max = lim("thrust_max_norm") * params.thrust_max_n
        self._a_max = lim("accel_max_m_s2")
        self.mixer = Mixer(params)
        self._tau_max = lim("torque_max_fraction")[None, :] * np.array(self.mixer.torque_max_nm)[:, None]
        self._nu_max = lim("angular_accel_max_rad_s2")
        self._tau_max_full = np.array(self.mixer.torque_max_nm)[:, None]
        # mixer inverse by column, (4 wrench components, 4 rotors, 1): T_i = Σ_j inv[i][j] w_j
        self._mix_inv_cols = np.array(self.mixer._inv).T[:, :, None].copy()
        self._spin_col = np.array(ROTOR_SPIN, dtype=float)[:, None]
        self._tan_tilt_max = np.tan(self._tilt_max)
        self._never_landed = np.zeros(n, dtype=bool)
        self._ff_on = self._ff_tau > 0.0
        self._ff_all = bool(self._ff_on.all())
        self._pos_filtered_all = bool((self._pos_gain > 0.0).all())
        p = params
        self._m, self._g = p.mass_kg, p.gravity_m_s2
        self._I = p.inertia_kg_m2
        self._Ir = p.rotor_inertia_kg_m2
        self._b = p.thrust_coeff_n_s2
        self._cd1 = p.drag_linear_n_s_m
        self._cd2 = p.drag_quadratic_n_s2_m2
        self._cdamp = p.rotational_damping_n_m_s
        self._rot_thrust_max = p.rotor_thrust_max_n
        self.reset(np.zeros((3, n)), 0.0)

    # ------------------------------------------------------------------------------
    def reset(self, pos_ned_m: np.ndarray, t_s: float, in_air: bool = False, euler_rad: np.ndarray | None = None,
              gyro_rad_s: np.ndarray | None = None) -> None:
        """As ``NdiFtsmc.reset(meas)`` for every vehicle at ``t_s`` (the measured positions,
        angles and gyro (3, N); the last two start the observer); ``in_air``: then
        ``set_landed(False)`` (the paper's airborne start)."""
        n = self.n
        # the wrench the observer is told was applied before the first command
        self._tau_applied = np.zeros((3, n))
        self._thrust_applied = np.full(n, self.params.weight_n)
        if self.observer is not None:
            zeros = np.zeros((3, n))
            self.observer.reset(zeros if euler_rad is None else euler_rad, zeros if gyro_rad_s is None else gyro_rad_s)
        self._t_prev: float | None = float(t_s)
        self._ipos = np.zeros((3, n))
        self._iatt = np.zeros((3, n))
        self._ang_d_prev: np.ndarray | None = None
        self._dang_d = np.zeros((2, n))
        self._ddang_d = np.zeros((2, n))
        self._omega_r = np.zeros(n)
        self._z_reset = np.array(pos_ned_m, dtype=float)[2].copy()
        self._pos_f: np.ndarray | None = None
        self._airborne = np.zeros(n, dtype=bool)
        self._climb_m = np.zeros(n)
        self._in_air = bool(in_air)
        self._tilt_now = (self._tilt_max if in_air else self._tilt_takeoff).copy()
        self._tilt_rising = bool((self._tilt_now < self._tilt_max).any())
        #: vehicles whose input or command was not finite (the scalar controller's safe setpoint)
        self.faulted = np.zeros(n, dtype=bool)
        self.landed = np.zeros(n, dtype=bool)

    def _step_dt(self, t: float) -> float:
        """``NdiFtsmc._step_dt``: one clock for the batch (its vehicles share the time)."""
        tp = self._t_prev
        dt = _DT_NOMINAL_S if tp is None else elapsed_s(t, tp)
        if not (dt >= _DT_MIN_S):
            dt = _DT_MIN_S if tp is not None and dt >= 0.0 else _DT_NOMINAL_S
        elif dt > _DT_MAX_S:
            dt = _DT_MAX_S
        self._t_prev = t
        return dt

    def _land_detect(self, pos: np.ndarray, vel: np.ndarray, dt: float) -> np.ndarray:
        """The built-in heuristic of ``NdiFtsmc._land_detect`` (or never landed when in the air
        from the start): landed until the vehicle moves sideways or down, climbs
        LIFTOFF_CLEARANCE_M or rises 0.5 m above its reset height; never again after that."""
        if self._in_air or self._airborne.all():
            return self._never_landed
        ground = ~self._airborne
        self._climb_m = np.where(ground, self._climb_m - vel[2] * dt, self._climb_m)
        lift = ((np.abs(vel[0]) > 0.1) | (np.abs(vel[1]) > 0.1) | (vel[2] > 0.1)
                | (self._climb_m > LIFTOFF_CLEARANCE_M) | (self._z_reset - pos[2] > 0.5))
        self._airborne |= ground & lift
        return ~self._airborne

    def _filter_position(self, pos: np.ndarray, vel: np.ndarray, dt: float) -> np.ndarray:
        """``PositionFilter.update`` per vehicle (gain 0 = the measurement itself)."""
        if self._pos_f is None:
            self._pos_f = pos.copy()
        else:
            k = np.minimum(self._pos_gain * dt, 1.0)
            v = vel * dt
            self._pos_f = self._pos_f + (v + k * (pos - self._pos_f - v))
        if self._pos_filtered_all:
            return self._pos_f
        return np.where(self._pos_gain > 0.0, self._pos_f, pos)

    # ------------------------------------------------------------------------------
    def update(self, t_s: float, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray, euler_rad: np.ndarray,
               gyro_frd_rad_s: np.ndarray, ref_pos_ned_m, ref_vel_ned_m_s, ref_acc_ned_m_s2,
               ref_yaw_rad, ref_yaw_rate_rad_s) -> np.ndarray:
        """One control cycle at vehicle time ``t_s`` for the whole batch: measurements (3, N),
        one row per axis as the plant's state; references broadcastable to (3, N) (a shared
        one as (3, 1)) / (N,) → motor commands u ∈ [0, 1], (4, N).

        Branches that only matter for some vehicles (on the ground, at a limit) are skipped
        when no vehicle is there: the result is the same, the batch is cheaper."""
        n = self.n
        pos, vel = pos_ned_m, vel_ned_m_s
        dt = self._step_dt(t_s)
        landed = self._land_detect(pos, vel, dt)
        self.landed = landed
        any_landed = bool(landed.any())
        if self.observer is not None:
            # the observer's estimate (its fallback's where it has tripped), from the wrench
            # the mixer realised over the last step
            eul, rates = self.observer.update(dt, euler_rad, gyro_frd_rad_s, self._tau_applied, landed,
                                              self._thrust_applied)
        else:
            eul, rates = euler_rad, gyro_frd_rad_s
        phi, th, psi = eul[0], eul[1], eul[2]
        p, q, r = rates[0], rates[1], rates[2]
        posf = self._filter_position(pos, vel, dt)

        # --- outer loop: virtual accelerations (per NED axis) ----------------------------
        pax = self._pos_ax
        e = np.asarray(ref_pos_ned_m, dtype=float) - posf
        de = np.asarray(ref_vel_ned_m_s, dtype=float) - vel
        s_pos, _, u = smc_batch(pax, e, de, self._ipos)
        amax = self._a_max
        acc = _clip(np.asarray(ref_acc_ned_m_s2, dtype=float) + u, -amax, amax)
        m = self._m
        wx, wy, wz = -m * acc[0], -m * acc[1], m * (self._g - acc[2])
        if self._cancel_drag:
            # the rotors must supply −D as well, D = −(c1 v + c2 |v| v) at the measured velocity
            c1, c2 = self._cd1, self._cd2
            vx, vy, vz = vel[0], vel[1], vel[2]
            wx = wx + (c1[0] * vx + c2[0] * np.abs(vx) * vx)
            wy = wy + (c1[1] * vy + c2[1] * np.abs(vy) * vy)
            wz = wz + (c1[2] * vz + c2[2] * np.abs(vz) * vz)
        if any_landed:
            # on the ground only vertical thrust (PX4's take-off rule, docs/control.md §2.1)
            wx = np.where(landed, 0.0, wx)
            wy = np.where(landed, 0.0, wy)
        tmin, tmax = self._t_min, self._t_max
        thr_lim = (wz < tmin) | (wz > tmax)
        wz = _clip(wz, tmin, tmax)
        # take-off tilt: MPC_TILTMAX_LND while landed, slewed up at 0.2 rad/s after lift-off
        if any_landed or self._tilt_rising:
            tn_ = self._tilt_now
            tn_ = np.minimum(self._tilt_max, np.where(tn_ < self._tilt_max, tn_ + TAKEOFF_TILT_SLEW_RAD_S * dt, tn_))
            if any_landed:
                tn_ = np.where(landed, self._tilt_takeoff, tn_)
            self._tilt_now = tn_
            self._tilt_rising = bool((tn_ < self._tilt_max).any())
            tan_tilt = np.tan(tn_)
        else:
            tan_tilt = self._tan_tilt_max
        wh = np.sqrt(wx * wx + wy * wy)
        wh_max = np.minimum(wz * tan_tilt, np.sqrt(np.maximum(0.0, tmax * tmax - wz * wz)))
        tilt_lim = wh > wh_max
        if tilt_lim.any():
            k = wh_max / np.where(tilt_lim, wh, 1.0)
            wx = np.where(tilt_lim, wx * k, wx)
            wy = np.where(tilt_lim, wy * k, wy)
        tn = np.sqrt(wx * wx + wy * wy + wz * wz)
        psi_d = np.broadcast_to(np.asarray(ref_yaw_rad, dtype=float), (n,))
        cpd, spd = np.cos(psi_d), np.sin(psi_d)
        ux_n, uy_n, uz_n = wx / tn, wy / tn, wz / tn
        phi_d = np.arcsin(_clip(ux_n * spd - uy_n * cpd, -1.0, 1.0))
        theta_d = np.arctan2(ux_n * cpd + uy_n * spd, uz_n)
        cphi, sphi = np.cos(phi), np.sin(phi)
        cth, sth = np.cos(th), np.sin(th)
        cc = np.maximum(cphi * cth, self._cos_tilt_floor)
        thrust = wz / cc
        thr_lim |= (thrust > tmax) | (thrust < tmin)
        thrust = _clip(thrust, tmin, tmax)
        # anti-windup as the scalar controller: x, y only off the ground and off the tilt
        # limit; z whenever the thrust is not limited (after the ground's reset to 0)
        ip = np.where(landed, 0.0, self._ipos) if any_landed else self._ipos
        integ = _integrate_mask(pax, e)
        hold_xy = landed | tilt_lim
        integ[0] &= ~hold_xy
        integ[1] &= ~hold_xy
        integ[2] &= ~thr_lim
        ilim = pax.ilim
        self._ipos = np.where(integ, _clip(ip + e * dt, -ilim, ilim), ip)

        # --- inner loop: attitude (relative degree 2) -------------------------------------
        dd, ddd = self._dang_d, self._ddang_d
        prev = self._ang_d_prev
        ang_d = np.empty((2, n))
        ang_d[0] = phi_d
        ang_d[1] = theta_d
        if prev is not None:
            # Θ̇_d of the commanded roll/pitch: a low-passed finite difference (τ = ff_tau)
            kf = dt / (self._ff_tau + dt)
            dd_new = dd + kf * ((ang_d - prev) / dt - dd)
            if self._ff2:
                ddd_new = ddd + kf * ((dd_new - dd) / dt - ddd)
                ddd = ddd_new if self._ff_all else np.where(self._ff_on, ddd_new, ddd)
            dd = dd_new if self._ff_all else np.where(self._ff_on, dd_new, dd)
        self._dang_d, self._ddang_d, self._ang_d_prev = dd, ddd, ang_d
        tth = sth / cth
        bq = q * sphi + r * cphi
        aq = q * cphi - r * sphi
        dphi = p + tth * bq
        dth = aq
        dpsi = bq / cth
        dpsi_d = np.broadcast_to(np.asarray(ref_yaw_rate_rad_s, dtype=float), (n,))
        e_att = np.empty((3, n))
        e_att[0] = phi_d - phi
        e_att[1] = theta_d - th
        e_att[2] = (psi_d - psi + math.pi) % _TWO_PI - math.pi
        de_att = np.empty((3, n))
        de_att[0] = dd[0] - dphi
        de_att[1] = dd[1] - dth
        de_att[2] = dpsi_d - dpsi
        aax = self._att_ax
        s_att, _, nu_raw = smc_batch(aax, e_att, de_att, self._iatt)
        numax = self._nu_max
        nu1 = _clip(ddd[0] + nu_raw[0], -numax, numax)
        nu2 = _clip(ddd[1] + nu_raw[1], -numax, numax)
        nu3 = _clip(nu_raw[2], -numax, numax)
        # ω̇_cmd = R_W⁻¹ (Θ̈_cmd − Ṙ_W ω̂)
        c2t = cth * cth
        g1 = dphi * tth * aq + dth * bq / c2t
        g2 = -dphi * bq
        g3 = dphi * aq / cth + dth * bq * sth / c2t
        h1, h2, h3 = nu1 - g1, nu2 - g2, nu3 - g3
        wd1 = h1 - sth * h3
        wd2 = cphi * h2 + sphi * cth * h3
        wd3 = -sphi * h2 + cphi * cth * h3
        # the body-rate limit: a first-order approach to ±rate_max (RATE_LIMIT_GAIN_1_S)
        kr = RATE_LIMIT_GAIN_1_S
        rm = self._rate_max
        wd1 = _clip(wd1, kr * (-rm[0] - p), kr * (rm[0] - p))
        wd2 = _clip(wd2, kr * (-rm[1] - q), kr * (rm[1] - q))
        wd3 = _clip(wd3, kr * (-rm[2] - r), kr * (rm[2] - r))
        # τ = I ω̇_cmd + ω̂ × I ω̂ − τ̂_g + C ω̂
        ix, iy, iz = self._I
        tau = np.empty((3, n))
        tx = ix * wd1 + q * r * (iz - iy)
        ty = iy * wd2 + p * r * (ix - iz)
        tz = iz * wd3 + p * q * (iy - ix)
        if self._gyro_comp:
            hr = self._Ir * self._omega_r
            tx = tx + hr * q
            ty = ty - hr * p
        if self._damp_comp:
            cd = self._cdamp
            tx = tx + cd[0] * p
            ty = ty + cd[1] * q
            tz = tz + cd[2] * r
        tau[0] = tx
        tau[1] = ty
        tau[2] = tz
        tm = self._tau_max
        tq_lim = ((tau > tm) | (tau < -tm)).any(axis=0)
        tau = _clip(tau, -tm, tm)
        ok = np.isfinite(tau[0] + tau[1] + tau[2] + thrust + phi_d + theta_d)
        self.faulted |= ~ok
        ia = np.where(landed, 0.0, self._iatt) if any_landed else self._iatt
        integ = _integrate_mask(aax, e_att) & ~(landed | tq_lim)
        self._iatt = np.where(integ, _clip(ia + e_att * dt, -aax.ilim, aax.ilim), ia)
        if self._gyro_comp:
            # the rotors' momentum the command asks for (mixer inverse), for the next τ̂_g
            mi = self._mix_inv_cols
            ti = mi[0] * thrust + mi[1] * tau[0] + mi[2] * tau[1] + mi[3] * tau[2]   # (4, N)
            om = np.sqrt(_clip(ti, 0.0, self._rot_thrust_max) / self._b) * self._spin_col
            self._omega_r = om[0] + om[1] + om[2] + om[3]
        self.signals = {"s_pos": s_pos, "s_att": s_att, "phi_d": phi_d, "theta_d": theta_d,
                        "thrust_n": thrust, "torque_nm": tau,
                        "tilt_limited": tilt_lim, "thrust_limited": thr_lim, "torque_limited": tq_lim}
        # --- setpoint: ActuatorTarget, mixed as PX4 (the bridge) does -----------------------
        thrust_norm = thrust / self.params.thrust_max_n
        torque_norm = tau / self._tau_max_full
        u = motor_commands_batch(thrust_norm, torque_norm)
        if self.observer is not None:
            # observer.realised_wrench: what the mixer asks of the rotors (Mixer.controls_from_commands)
            u0, u1, u2, u3 = u
            self._thrust_applied = (u0 + u1 + u2 + u3) / 4.0 * self.params.thrust_max_n
            tq = np.stack((0.5 * (-u0 + u1 + u2 - u3), 0.5 * (u0 - u1 + u2 - u3), 0.5 * (u0 + u1 - u2 - u3)))
            self._tau_applied = tq * self._tau_max_full
            self.faulted |= ~(np.isfinite(eul).all(axis=0) & np.isfinite(rates).all(axis=0))
        return u

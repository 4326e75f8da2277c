"""NDI + fast terminal sliding-mode controller (Akhtar et al. 2024, §3.3–3.4, corrected).

Structure (derivation and the fixes of the paper's defects: ``docs/control.md``):

* Outer loop, per NED axis: e = p_ref − p, ė = v_ref − v, surface
  s = ė + k_p e + k_i ∫e + λ φ(e), φ(e) = sig(e)^α with a C¹ quadratic core |e| < ε;
  the NDI inversion of the double integrator plus the reaching law ṡ = −ρ(s)
  (ρ = K sign(s) + η sig(s)^β outside the boundary layer |s| ≤ Φ, linear inside) gives
  the virtual acceleration a = a_ref + k_p ė + k_i e + λ φ'(e) ė + ρ(s).
  Gravity (and the modelled drag) are cancelled: W = m (g e_z − a) − D̂ is the force the
  rotors must produce; its direction is the commanded attitude (φ_d, θ_d, ψ_ref), its
  projection on the current body axis the collective thrust T = W_z / (cφ cθ).
* Inner loop, relative degree 2 (angles → torques), the same surface on the Euler angles
  with the rate estimate of the observer: s = Θ̇_cmd − Θ̇, Θ̇_cmd = Θ̇_d + k_p e + k_i ∫e + λ φ(e),
  Θ̈_cmd = Θ̈_d + k_p ė + k_i e + λ φ'(e) ė + ρ(s),
  ω̇_cmd = R_W⁻¹ (Θ̈_cmd − Ṙ_W ω̂),  τ = I ω̇_cmd + ω̂ × I ω̂ − τ̂_g + C ω̂.
  In ``rates`` mode the body-rate command ω_cmd = R_W⁻¹ Θ̇_cmd (the rate that puts the
  attitude on s = 0) goes to PX4's rate loop.
* Around them: a complementary position filter (noisy position, clean velocity), a land
  detector for the observer and the integrators, anti-windup, the saturations of
  docs/control.md §2.3, and the safe setpoint on non-finite input.

Hot path: plain floats, no numpy (see benchmarks/controller_step.py).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from ..frames import euler_to_quat
from ..messages import (
    ActuatorTarget,
    AttitudeTarget,
    ControlOutput,
    elapsed_s,
    Measurement,
    OutputMode,
    RatesTarget,
    StateEstimate,
    TrajectoryPoint,
)
from ..estimation.observer import realised_wrench  # (T, τ) as the mixer's desaturation realises them
from ..estimation.position_filter import PositionFilter
from ..mixer import ROTOR_SPIN, Mixer
from ..vehicle import VehicleParams
from .gains import Gains, LoopGains, load_gains

_TWO_PI = 2.0 * math.pi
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

SIGNAL_NAMES = (
    "s_x", "s_y", "s_z", "s_phi", "s_theta", "s_psi",
    "a_x", "a_y", "a_z", "nu_phi", "nu_theta", "nu_psi",
    "phi_d", "theta_d", "psi_d", "p_cmd", "q_cmd", "r_cmd",
    "tau_x", "tau_y", "tau_z", "thrust_n", "thrust_norm",
    "tilt_limited", "thrust_limited", "torque_limited",
    "landed", "observer_healthy", "nonfinite_input", "healthy",
)


def _finite3(v: Any) -> bool:
    try:
        return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])
    except (TypeError, IndexError):
        return False


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % _TWO_PI - math.pi


class _Axis:
    """Precomputed constants of one axis of a sliding-mode loop."""

    __slots__ = ("kp", "ki", "K", "eta", "lam", "alpha", "beta", "inv_phi", "k_in", "eps", "c1", "c2", "ilim", "iband", "vmax")

    def __init__(self, g: LoopGains, i: int, vmax: float):
        self.vmax = vmax
        self.kp = g.k_p[i]
        self.ki = g.k_i[i]
        self.K = g.K_f[i]
        self.eta = g.eta_f[i]
        self.lam = g.lambda_f[i]
        self.alpha = g.alpha_f
        self.beta = g.beta_f
        phi = g.boundary_layer[i]
        self.inv_phi = 1.0 / phi
        # reaching law at the layer's edge, K + η Φ^β: the slope inside is k_in / Φ
        self.k_in = self.K + self.eta * phi ** g.beta_f
        eps = g.terminal_eps
        self.eps = eps
        a = g.alpha_f
        # C¹ quadratic core of sig(e)^α for |e| < ε: φ = c1 e + c2 e|e|, matching value and slope at ε.
        self.c1 = (2.0 - a) * eps ** (a - 1.0)
        self.c2 = (a - 1.0) * eps ** (a - 2.0)
        self.ilim = g.integral_limit[i]
        self.iband = g.integral_band[i]


def _smc(ax: _Axis, e: float, de: float, ie: float) -> tuple[float, float, float]:
    """(s, rate-command part k_p e + k_i ∫e + λφ(e), second-derivative command part).

    The last value is k_p ė + k_i e + λ φ'(e) ė + K sat(s/Φ) + η sig(s)^β: what the
    inversion adds to the reference's second derivative so that ṡ follows the reaching law.
    """
    ae = e if e >= 0.0 else -e
    lam = ax.lam
    if lam != 0.0:
        if ae >= ax.eps:
            pa = ae ** ax.alpha
            term = lam * (pa if e >= 0.0 else -pa)
            dterm = lam * ax.alpha * pa / ae
        else:
            term = lam * (ax.c1 * e + ax.c2 * e * ae)
            dterm = lam * (ax.c1 + 2.0 * ax.c2 * ae)
    else:
        term = 0.0
        dterm = 0.0
    vpart = ax.kp * e + ax.ki * ie + term
    dpart = ax.kp * de + ax.ki * e + dterm * de
    # Speed (rate) limit of the first-order command, as PX4's MPC_XY_VEL_MAX/MC_*RATE_MAX:
    # once clipped, the command is constant and its derivative is dropped.
    vm = ax.vmax
    if vpart > vm:
        vpart = vm
        dpart = 0.0
    elif vpart < -vm:
        vpart = -vm
        dpart = 0.0
    s = de + vpart
    # Inside the boundary layer |s| < Φ the whole reaching law is linear (no sign(s), and no
    # infinite slope of sig(s)^β at 0); outside it is the fast terminal law itself.
    x = s * ax.inv_phi
    if x > 1.0:
        reach = ax.K + ax.eta * s ** ax.beta
    elif x < -1.0:
        reach = -ax.K - ax.eta * (-s) ** ax.beta
    else:
        reach = ax.k_in * x
    return s, vpart, dpart + reach


def _integrate(ax: _Axis, s: float, e: float) -> bool:
    """Conditional integration (anti-windup): only while |e| is within the integral band
    (not during a large transient such as a step or a take-off from the ground) and the
    proportional part of the command is below its speed (rate) limit."""
    if e > ax.iband or e < -ax.iband:
        return False
    v = ax.kp * e
    return -ax.vmax < v < ax.vmax


def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else (hi if v > hi else v)


class NdiFtsmc:
    """The paper's controller (NDI + fast terminal SMC, outer position + inner attitude loop),
    with an optional rate observer (``companion.estimation``), in one of three output modes.

    This interpreted class is the reference and the specification; ``make_ndi_ftsmc`` builds
    :class:`~companion.control.ndi_ftsmc_compiled.CompiledNdiFtsmc` (the same numbers, its cycle
    compiled) wherever numba imports."""

    backend = "reference"

    def __init__(
        self,
        params: VehicleParams,
        gains: Gains | str | Path | None = None,
        output_mode: OutputMode | str = OutputMode.ACTUATORS,
        observer: Any = None,
        name: str = "ndi_ftsmc",
    ):
        if not isinstance(gains, Gains):
            gains = load_gains(gains)
        self.params = params
        self.gains = gains
        self.output_mode = OutputMode(output_mode)
        self.observer = observer
        self.name = name
        self.mixer = Mixer(params)
        #: set by set_landed(): an external land detector's verdict, None = built-in heuristic
        self.landed_override: bool | None = None

        lim = gains.limits
        vmax = (lim["speed_max_xy_m_s"], lim["speed_max_xy_m_s"], lim["speed_max_z_m_s"])
        # In attitude/rates mode PX4's own (slower) loops are inside the outer loop: its gains
        # come from the position_px4_modes / attitude_px4_modes sections (docs/control.md §5).
        px4_inside = self.output_mode is not OutputMode.ACTUATORS
        pos_gains = gains.position_px4_modes if px4_inside else gains.position
        att_gains = gains.attitude_px4_modes if px4_inside else gains.attitude
        self.position_gains = pos_gains
        self.attitude_gains = att_gains
        self._pos_ax = tuple(_Axis(pos_gains, i, vmax[i]) for i in range(3))
        self._att_ax = tuple(_Axis(att_gains, i, math.radians(lim["rate_max_deg_s"][i])) for i in range(3))
        self._tilt_max = math.radians(lim["tilt_max_deg"])
        self._tan_tilt = math.tan(self._tilt_max)
        self._tilt_takeoff = min(self._tilt_max, math.radians(lim["tilt_max_takeoff_deg"]))
        self._cos_tilt_floor = math.cos(min(math.radians(80.0), self._tilt_max + math.radians(15.0)))
        self._t_min = params.normalised_to_thrust(lim["thrust_min_norm"])
        self._t_max = params.normalised_to_thrust(lim["thrust_max_norm"])
        self._a_max = lim["accel_max_m_s2"]
        self._rate_max = tuple(math.radians(v) for v in lim["rate_max_deg_s"])
        frac = lim["torque_max_fraction"]
        self._tau_max = tuple(frac * v for v in self.mixer.torque_max_nm)
        self._nu_max = lim["angular_accel_max_rad_s2"]
        model = gains.model
        self._cancel_drag = model["cancel_drag"]
        self._gyro_comp = model["gyroscopic"] and params.rotor_inertia_kg_m2 > 0.0
        self._damp_comp = model["rotational_damping"]
        self._ff_tau = model["attitude_ff_time_constant_s"]
        self._ff2 = model["attitude_ff_second_derivative"]
        self._pos_filter = PositionFilter(model["position_filter_gain_1_s"])
        self._m = params.mass_kg
        self._g = params.gravity_m_s2
        self._I = params.inertia_kg_m2
        self._Ir = params.rotor_inertia_kg_m2
        self._b = params.thrust_coeff_n_s2
        self._cd1 = params.drag_linear_n_s_m
        self._cd2 = params.drag_quadratic_n_s2_m2
        self._cdamp = params.rotational_damping_n_m_s
        self._mix_inv = self.mixer._inv  # (T, τ) → rotor thrusts rows, plain floats
        self._rot_thrust_max = params.rotor_thrust_max_n
        self._hover_norm = params.hover_thrust_normalised
        self._tau_max_full = self.mixer.torque_max_nm
        # Torque fed to the observer when PX4 makes it (attitude/rates modes): a model of
        # PX4's attitude P + rate PID with PX4's default gains (companion.control.cascaded_pid)
        # and PX4's control allocation (companion.control.px4_allocation), the same code the
        # baseline and the emulated PX4 run, or the NDI's own torque.
        self._px4_att = self._px4_rate = self._px4_alloc = None
        if self.output_mode is not OutputMode.ACTUATORS and model["observer_torque"] == "px4_model":
            from .cascaded_pid import AttitudeController, Px4Gains, RateController  # noqa: PLC0415

            px4_gains = Px4Gains()
            from .px4_allocation import CompiledPx4Allocator, Px4Allocator, compiled_allocation_available  # noqa: PLC0415

            self._px4_att = AttitudeController(px4_gains)
            self._px4_rate = RateController(px4_gains, 1.0 / _DT_NOMINAL_S)
            # the compiled allocation where numba is there: the same results to the bit, 1/10 of the cost
            alloc = CompiledPx4Allocator if compiled_allocation_available() else Px4Allocator
            self._px4_alloc = alloc(self.mixer, int(round(px4_gains.mc_airmode)))
        self._reset_state(0.0, 0.0)

    # ------------------------------------------------------------------------------------
    def _reset_state(self, t_s: float, yaw: float) -> None:
        self._t_prev: float | None = None
        self._ipos = [0.0, 0.0, 0.0]
        self._iatt = [0.0, 0.0, 0.0]
        self._ang_d_prev: tuple[float, float] | None = None
        self._dang_d = [0.0, 0.0]
        self._ddang_d = [0.0, 0.0]
        self._tau = (0.0, 0.0, 0.0)
        self._thrust = self.params.weight_n
        self._omega_r = 0.0
        self._yaw_safe = yaw
        self._n_nonfinite = 0
        self.last_fault = ""
        if self._px4_rate is not None:
            self._px4_rate.reset()
        self._z_reset: float | None = None
        self._pos_filter.reset()
        self._airborne = False
        self._landed = False
        self._tilt_now = self._tilt_takeoff
        self._climb_m = 0.0
        self._climb_since_landed: float | None = None
        self._fresh = True     # no update since the reset

    def set_landed(self, landed: bool | None) -> None:
        """An external land detector's verdict (e.g. PX4's EXTENDED_SYS_STATE landed_state):
        True/False overrides the built-in heuristic, None returns to it. `companion fly` does
        not call it (it flies on the heuristic, as the in-process runner does); the ground's
        rules still hold after "in air" until the climb clears LIFTOFF_CLEARANCE_M.
        "In air" before the first update after a reset (a flight that starts in the air, as
        the paper's simulation does) starts with the full tilt limit, not the take-off's."""
        self.landed_override = landed
        if landed is False and self._fresh:
            self._tilt_now = self._tilt_max

    def _land_detect(self, pos, vel, dt: float) -> bool:
        """On the ground (for the observer, the integrators and the take-off rules)? The
        built-in heuristic, for runs that start on the ground: landed until the vehicle moves
        sideways or down (|v_xy| or v_down > 0.1 m/s), or has climbed LIFTOFF_CLEARANCE_M
        (legs clear of the ground), or is 0.5 m above where the controller was reset; never
        again after that. The climb is the integral of the measured vertical speed, not the
        measured height: a noisy height (the paper's z noise has σ = 0.14 m) would call the
        vehicle airborne at once. A controller reset in the air at rest calls itself landed
        until it moves, which only holds the observer at the measurement and the integrators
        at zero meanwhile."""
        ov = self.landed_override
        if ov is not None:
            # An external detector's "in air" comes a few mm above the ground, while a leg may
            # still touch it and take the torque: keep the ground's rules (level, observer
            # held) until the vehicle has climbed LIFTOFF_CLEARANCE_M since it was last landed.
            if ov:
                self._climb_since_landed = 0.0
                return True
            c = self._climb_since_landed
            if c is not None:
                c -= vel[2] * dt
                # or 0.5 m above where the controller was reset, as the heuristic: PX4 SIH's EKF
                # has shown a vertical velocity of +0.1-0.2 m/s (down) for seconds after a landing
                # while its height rose, and the climb integral alone kept the ground's rules
                # (level, no position control) 12 s into a flight
                zr = self._z_reset
                if c < LIFTOFF_CLEARANCE_M and not (zr is not None and zr - pos[2] > 0.5):
                    self._climb_since_landed = c
                    return True
                self._climb_since_landed = None
            return False
        if self._airborne:
            return False
        zr = self._z_reset
        if zr is None:
            self._z_reset = zr = pos[2]
        self._climb_m -= vel[2] * dt
        if (abs(vel[0]) > 0.1 or abs(vel[1]) > 0.1 or vel[2] > 0.1 or self._climb_m > LIFTOFF_CLEARANCE_M
                or zr - pos[2] > 0.5):
            self._airborne = True
            return False
        return True

    def reset(self, meas: Measurement) -> None:
        yaw = meas.euler_rad[2] if _finite3(meas.euler_rad) else 0.0
        self._reset_state(meas.t_s, yaw)
        self._t_prev = meas.t_s
        if _finite3(meas.pos_ned_m):
            self._z_reset = meas.pos_ned_m[2]
        if self.observer is not None:
            eul = meas.euler_rad if _finite3(meas.euler_rad) else (0.0, 0.0, 0.0)
            gyro = meas.gyro_frd_rad_s if _finite3(meas.gyro_frd_rad_s) else (0.0, 0.0, 0.0)
            self.observer.reset(tuple(eul), tuple(gyro))

    # ------------------------------------------------------------------------------------
    def _safe_output(self, meas: Measurement, reason: str) -> ControlOutput:
        """Level attitude, hover thrust, no torque: what a flying vehicle does with bad input."""
        self._n_nonfinite += 1
        self.last_fault = reason
        hover = self._hover_norm
        psi = self._yaw_safe
        if self.output_mode is OutputMode.ATTITUDE:
            sp: Any = AttitudeTarget(euler_to_quat(0.0, 0.0, psi), hover)
        elif self.output_mode is OutputMode.RATES:
            sp = RatesTarget((0.0, 0.0, 0.0), hover)
        else:
            sp = ActuatorTarget((0.0, 0.0, 0.0), hover)
            self._tau = (0.0, 0.0, 0.0)   # what the observer will be told was applied
            self._thrust = self.params.normalised_to_thrust(hover)
        sig = {k: 0.0 for k in SIGNAL_NAMES}
        sig.update(phi_d=0.0, theta_d=0.0, psi_d=psi, thrust_norm=hover,
                   thrust_n=self.params.normalised_to_thrust(hover),
                   nonfinite_input=1.0, healthy=0.0,
                   observer_healthy=float(bool(getattr(self.observer, "healthy", True))),
                   nonfinite_count=float(self._n_nonfinite))
        return ControlOutput(sp, None, sig)

    def _model_px4_torque(self, sp: Any, meas: Measurement, gyro, dt: float, landed: bool,
                          thrust_norm: float) -> None:
        """The torque PX4 will make from our attitude/rates setpoint (model of its loops,
        PX4 default gains, PX4's allocation), as the rotors realise it: what the observer is
        told was applied. The allocator's commands are relative rotor thrusts here (its thrust
        model left out: the F450's vehicle file is thrust-linear in the command)."""
        if isinstance(sp, AttitudeTarget):
            qm = meas.quat if meas.quat is not None else euler_to_quat(*meas.euler_rad)
            rates_sp = self._px4_att.update(qm, sp.q, sp.yaw_rate_ff_rad_s)
        else:
            rates_sp = sp.rates_frd_rad_s
        tn = self._px4_rate.update(gyro, rates_sp, dt, landed)
        u, pos_sat, neg_sat = self._px4_alloc.allocate(min(1.0, max(0.0, thrust_norm)), tn)
        self._px4_rate.set_saturation(pos_sat, neg_sat)
        t_r, tq = self.mixer.controls_from_commands(u)
        tm = self._tau_max_full
        self._thrust = t_r * self.params.thrust_max_n
        self._tau = (tq[0] * tm[0], tq[1] * tm[1], tq[2] * tm[2])

    # ------------------------------------------------------------------------------------
    def update(self, meas: Measurement, ref: TrajectoryPoint) -> ControlOutput:
        try:
            return self._update(meas, ref)
        except (ValueError, ZeroDivisionError, OverflowError, TypeError, IndexError) as exc:
            # Never die in flight: anything unexpected becomes the safe setpoint, flagged.
            return self._safe_output(meas, f"{type(exc).__name__}: {exc}")

    def _step_dt(self, t: float) -> float:
        """The step since the previous update at vehicle time ``t`` (s), clamped to
        [_DT_MIN_S, _DT_MAX_S] (nominal for the first one or a clock gone back); remembers ``t``."""
        tp = self._t_prev
        dt = _DT_NOMINAL_S if tp is None else elapsed_s(t, tp)
        if not (dt >= _DT_MIN_S):
            dt = _DT_MIN_S if tp is not None and dt >= 0.0 else _DT_NOMINAL_S
        elif dt > _DT_MAX_S:
            dt = _DT_MAX_S
        self._t_prev = t
        return dt

    def _update(self, meas: Measurement, ref: TrajectoryPoint) -> ControlOutput:
        t = meas.t_s
        pos = meas.pos_ned_m
        vel = meas.vel_ned_m_s
        eul_m = meas.euler_rad
        gyro = meas.gyro_frd_rad_s
        if not (math.isfinite(t) and _finite3(pos) and _finite3(vel) and _finite3(eul_m)
                and _finite3(ref.pos_ned_m) and _finite3(ref.vel_ned_m_s) and _finite3(ref.acc_ned_m_s2)
                and math.isfinite(ref.yaw_rad) and math.isfinite(ref.yaw_rate_rad_s)):
            return self._safe_output(meas, "non-finite input")
        gyro_ok = _finite3(gyro)
        dt = self._step_dt(t)
        self._fresh = False

        # --- attitude and rate estimate -------------------------------------------------
        landed = self._land_detect(pos, vel, dt)
        self._landed = landed
        if landed and self.landed_override is not None and vel[2] > 0.0:
            # An external detector says "on the ground": the ground holds the vehicle, so a
            # measured descent is the estimator's error. PX4 SIH's EKF showed 0.2-0.35 m/s of it
            # at the take-off instant; the vertical loop answered with 0.6-0.7 thrust (hover
            # 0.31) and hopped the vehicle off the ground. (The built-in heuristic takes a
            # descent for "airborne" instead.)
            vel = (vel[0], vel[1], 0.0)
        obs = self.observer
        obs_healthy = 1.0
        if obs is not None:
            # the wrench applied over the last step, as the mixer realised it (desaturation)
            est = obs.update(dt, eul_m, gyro if gyro_ok else None, self._tau, landed, self._thrust)
            eh = getattr(est, "euler_rad", None) or getattr(est, "euler_hat", None)
            wh = getattr(est, "rates_frd_rad_s", None) or getattr(est, "rates_hat", None)
            obs_healthy = 1.0 if getattr(obs, "healthy", True) else 0.0
            if not (_finite3(eh) and _finite3(wh)):
                return self._safe_output(meas, "observer output not finite")
            phi, th, psi = eh
            p, q, r = wh
        else:
            if not gyro_ok:
                return self._safe_output(meas, "non-finite gyro")
            phi, th, psi = eul_m
            p, q, r = gyro
        self._yaw_safe = psi

        # --- position pre-filter: follow the measured velocity, pulled to the measured
        # position with gain L (noise on the position, e.g. the paper's z noise, is cut to a
        # bandwidth of L rad/s while the velocity keeps the loop's damping).
        pos = self._pos_filter.update(pos, vel, dt)

        # --- outer loop: virtual accelerations ----------------------------------------
        rp, rv, ra = ref.pos_ned_m, ref.vel_ned_m_s, ref.acc_ned_m_s2
        ip = self._ipos
        amax = self._a_max
        pax = self._pos_ax
        ex, ey, ez = rp[0] - pos[0], rp[1] - pos[1], rp[2] - pos[2]
        sx, _, ux = _smc(pax[0], ex, rv[0] - vel[0], ip[0])
        sy, _, uy = _smc(pax[1], ey, rv[1] - vel[1], ip[1])
        sz, _, uz = _smc(pax[2], ez, rv[2] - vel[2], ip[2])
        ax_ = _clip(ra[0] + ux, -amax, amax)
        ay_ = _clip(ra[1] + uy, -amax, amax)
        az_ = _clip(ra[2] + uz, -amax, amax)

        # NDI: force the rotors must give, W = m (g e_z − a) − D̂  (NED; W_z > 0 is "up" thrust)
        m = self._m
        wx, wy, wz = -m * ax_, -m * ay_, m * (self._g - az_)
        if self._cancel_drag:
            c1, c2 = self._cd1, self._cd2
            vx, vy, vz = vel
            # drag D = −(c1 v + c2 |v| v); the rotors must supply −D as well
            wx += c1[0] * vx + c2[0] * abs(vx) * vx
            wy += c1[1] * vy + c2[1] * abs(vy) * vy
            wz += c1[2] * vz + c2[2] * abs(vz) * vz
        if landed:
            # On the ground only vertical thrust, as PX4's position controller does before
            # take-off and on ground contact: the ground holds the attitude, so a tilt command
            # there only saturates the torques (one side's rotors at 0, the other's at 100 %)
            # and throws the vehicle into a roll at lift-off.
            wx = wy = 0.0
        # Saturation: vertical first (never ask for less than the minimum thrust), then tilt, then magnitude.
        tilt_lim = 0.0
        thr_lim = 0.0
        if wz < self._t_min:
            wz = self._t_min
            thr_lim = 1.0
        if wz > self._t_max:
            wz = self._t_max
            thr_lim = 1.0
        # PX4's take-off tilt handling: the limit starts at MPC_TILTMAX_LND at lift-off and
        # slews up to the air limit at 0.2 rad/s (MulticopterPositionControl), so the position
        # error gathered on the ground is made up without a violent bank just after lift-off.
        if landed:
            self._tilt_now = self._tilt_takeoff
            tan_tilt = math.tan(self._tilt_now)
        elif self._tilt_now < self._tilt_max:
            self._tilt_now = min(self._tilt_max, self._tilt_now + TAKEOFF_TILT_SLEW_RAD_S * dt)
            tan_tilt = math.tan(self._tilt_now)
        else:
            tan_tilt = self._tan_tilt
        wh = math.sqrt(wx * wx + wy * wy)
        wh_max = wz * tan_tilt
        tmax = self._t_max
        h_room = math.sqrt(max(0.0, tmax * tmax - wz * wz))
        if h_room < wh_max:
            wh_max = h_room
        if wh > wh_max:
            k = wh_max / wh
            wx *= k
            wy *= k
            tilt_lim = 1.0
        tn = math.sqrt(wx * wx + wy * wy + wz * wz)
        # Desired attitude: body −z along W, yaw from the reference (paper eq. 42, NED signs).
        psi_d = ref.yaw_rad
        cpd, spd = math.cos(psi_d), math.sin(psi_d)
        ux_n, uy_n, uz_n = wx / tn, wy / tn, wz / tn
        phi_d = math.asin(_clip(ux_n * spd - uy_n * cpd, -1.0, 1.0))
        theta_d = math.atan2(ux_n * cpd + uy_n * spd, uz_n)
        # Collective thrust: the part of W along the current body axis (T = W_z/(cφ cθ)).
        cphi, sphi = math.cos(phi), math.sin(phi)
        cth, sth = math.cos(th), math.sin(th)
        cc = cphi * cth
        if cc < self._cos_tilt_floor:
            cc = self._cos_tilt_floor
        thrust = wz / cc
        if thrust > tmax:
            thrust = tmax
            thr_lim = 1.0
        elif thrust < self._t_min:
            thrust = self._t_min
            thr_lim = 1.0

        # Anti-windup: integrate only on (near) the manifold, |s| ≤ Φ, with the speed command
        # unclipped, and when no output saturation holds the axis; the sum is clamped as well.
        if landed:
            ip[0] = ip[1] = ip[2] = 0.0   # as PX4: no integration on the ground
        elif not tilt_lim:
            if _integrate(pax[0], sx, ex):
                ip[0] = _clip(ip[0] + ex * dt, -pax[0].ilim, pax[0].ilim)
            if _integrate(pax[1], sy, ey):
                ip[1] = _clip(ip[1] + ey * dt, -pax[1].ilim, pax[1].ilim)
        if not thr_lim and _integrate(pax[2], sz, ez):
            ip[2] = _clip(ip[2] + ez * dt, -pax[2].ilim, pax[2].ilim)

        return self._inner_loop(meas, t, pos, vel, (phi, th, psi), (p, q, r), phi_d, theta_d, psi_d,
                                ref.yaw_rate_rad_s, thrust, dt, landed, gyro_ok, obs, obs_healthy,
                                (sx, sy, sz, ax_, ay_, az_, tilt_lim, thr_lim))

    def _inner_loop(self, meas, t, pos, vel, eul, rates, phi_d, theta_d, psi_d, dpsi_d, thrust, dt, landed,
                    gyro_ok, obs, obs_healthy, outer) -> ControlOutput:
        """The inner (attitude) loop and the setpoint, from the commanded attitude (φ_d, θ_d,
        ψ_d, ψ̇_d) and collective thrust [N]; ``outer`` = the outer loop's signals."""
        sx, sy, sz, ax_, ay_, az_, tilt_lim, thr_lim = outer
        gyro = meas.gyro_frd_rad_s
        phi, th, psi = eul
        p, q, r = rates
        cphi, sphi = math.cos(phi), math.sin(phi)
        cth, sth = math.cos(th), math.sin(th)
        # --- inner loop: attitude (relative degree 2) ---------------------------------
        # Feed-forward Θ̇_d of the commanded roll/pitch: low-passed finite difference.
        dd = self._dang_d
        prev = self._ang_d_prev
        ddd = self._ddang_d
        if self._ff_tau > 0.0 and prev is not None:
            k = dt / (self._ff_tau + dt)
            o0, o1 = dd[0], dd[1]
            dd[0] += k * ((phi_d - prev[0]) / dt - o0)
            dd[1] += k * ((theta_d - prev[1]) / dt - o1)
            if self._ff2:
                # Θ̈_d: the same filter on the derivative of the filtered Θ̇_d
                ddd[0] += k * ((dd[0] - o0) / dt - ddd[0])
                ddd[1] += k * ((dd[1] - o1) / dt - ddd[1])
        self._ang_d_prev = (phi_d, theta_d)

        tth = sth / cth
        bq = q * sphi + r * cphi            # (q sφ + r cφ)
        aq = q * cphi - r * sphi            # (q cφ − r sφ) = θ̇
        dphi = p + tth * bq                 # Θ̇ = R_W ω̂
        dth = aq
        dpsi = bq / cth
        e1 = phi_d - phi
        e2 = theta_d - th
        e3 = _wrap_pi(psi_d - psi)
        ia = self._iatt
        aax = self._att_ax
        s1, v1, n1 = _smc(aax[0], e1, dd[0] - dphi, ia[0])
        s2, v2, n2 = _smc(aax[1], e2, dd[1] - dth, ia[1])
        s3, v3, n3 = _smc(aax[2], e3, dpsi_d - dpsi, ia[2])
        # Euler-rate command (the rate that holds s = 0) and the body-rate command, ω = R_W⁻¹ Θ̇.
        d1c, d2c, d3c = dd[0] + v1, dd[1] + v2, dpsi_d + v3
        rm = self._rate_max
        p_cmd = _clip(d1c - sth * d3c, -rm[0], rm[0])
        q_cmd = _clip(cphi * d2c + sphi * cth * d3c, -rm[1], rm[1])
        r_cmd = _clip(-sphi * d2c + cphi * cth * d3c, -rm[2], rm[2])
        # Θ̈_cmd = Θ̈_d + (k_p ė + k_i e + λ φ'(e) ė) + reaching law
        numax = self._nu_max
        nu1 = _clip(ddd[0] + n1, -numax, numax)
        nu2 = _clip(ddd[1] + n2, -numax, numax)
        nu3 = _clip(n3, -numax, numax)
        # Ṙ_W ω̂ and ω̇_cmd = R_W⁻¹ (Θ̈_cmd − Ṙ_W ω̂)
        c2t = cth * cth
        g1 = dphi * tth * aq + dth * bq / c2t
        g2 = -dphi * bq
        g3 = dphi * aq / cth + dth * bq * sth / c2t
        h1, h2, h3 = nu1 - g1, nu2 - g2, nu3 - g3
        wd1 = h1 - sth * h3
        wd2 = cphi * h2 + sphi * cth * h3
        wd3 = -sphi * h2 + cphi * cth * h3
        # The body-rate limit (limits.rate_max_deg_s, PX4's MC_*RATE_MAX) holds in every mode:
        # the angular acceleration asked for may not drive a rate past it faster than a first-
        # order approach to the limit. Without this a large attitude error (a take-off with a
        # position error to make up) is flown bang-bang at several hundred deg/s.
        kr = RATE_LIMIT_GAIN_1_S
        wd1 = _clip(wd1, kr * (-rm[0] - p), kr * (rm[0] - p))
        wd2 = _clip(wd2, kr * (-rm[1] - q), kr * (rm[1] - q))
        wd3 = _clip(wd3, kr * (-rm[2] - r), kr * (rm[2] - r))
        # τ = I ω̇_cmd + ω̂ × I ω̂ − τ̂_g + C ω̂
        ix, iy, iz = self._I
        tx = ix * wd1 + q * r * (iz - iy)
        ty = iy * wd2 + p * r * (ix - iz)
        tz = iz * wd3 + p * q * (iy - ix)
        if self._gyro_comp:
            # τ_g = −ω × (I_r Ω_r e_z) = I_r Ω_r (−q, p, 0)
            hr = self._Ir * self._omega_r
            tx += hr * q
            ty -= hr * p
        if self._damp_comp:
            cd = self._cdamp
            tx += cd[0] * p
            ty += cd[1] * q
            tz += cd[2] * r
        tm = self._tau_max
        tq_lim = 0.0
        if tx > tm[0] or tx < -tm[0] or ty > tm[1] or ty < -tm[1] or tz > tm[2] or tz < -tm[2]:
            tq_lim = 1.0
            tx = _clip(tx, -tm[0], tm[0])
            ty = _clip(ty, -tm[1], tm[1])
            tz = _clip(tz, -tm[2], tm[2])
        if not (math.isfinite(tx) and math.isfinite(ty) and math.isfinite(tz) and math.isfinite(thrust)
                and math.isfinite(phi_d) and math.isfinite(theta_d)):
            return self._safe_output(meas, "non-finite command")
        if landed:
            ia[0] = ia[1] = ia[2] = 0.0
        elif not tq_lim:
            if _integrate(aax[0], s1, e1):
                ia[0] = _clip(ia[0] + e1 * dt, -aax[0].ilim, aax[0].ilim)
            if _integrate(aax[1], s2, e2):
                ia[1] = _clip(ia[1] + e2 * dt, -aax[1].ilim, aax[1].ilim)
            if _integrate(aax[2], s3, e3):
                ia[2] = _clip(ia[2] + e3 * dt, -aax[2].ilim, aax[2].ilim)
        if obs is None:
            self._tau = (tx, ty, tz)
            self._thrust = thrust
        elif self._px4_rate is None:
            # what the X mixer will really ask of the rotors (it gives way on yaw, then thrust)
            self._thrust, self._tau = realised_wrench(self.mixer, thrust, (tx, ty, tz))
        if self._gyro_comp:
            mi = self._mix_inv
            b = self._b
            trm = self._rot_thrust_max
            om = 0.0
            for i in range(4):
                row = mi[i]
                ti = row[0] * thrust + row[1] * tx + row[2] * ty + row[3] * tz
                ti = 0.0 if ti < 0.0 else (trm if ti > trm else ti)
                om += ROTOR_SPIN[i] * math.sqrt(ti / b)
            self._omega_r = om

        # --- setpoint ------------------------------------------------------------------
        thrust_norm = thrust / self.params.thrust_max_n
        mode = self.output_mode
        if mode is OutputMode.ACTUATORS:
            tmn = self._tau_max_full
            sp: Any = ActuatorTarget((tx / tmn[0], ty / tmn[1], tz / tmn[2]), thrust_norm)
        elif mode is OutputMode.RATES:
            sp = RatesTarget((p_cmd, q_cmd, r_cmd), thrust_norm)
        else:
            sp = AttitudeTarget(euler_to_quat(phi_d, theta_d, psi_d), thrust_norm, dpsi_d)
        if obs is not None and self._px4_rate is not None:
            self._model_px4_torque(sp, meas, gyro if gyro_ok else (p, q, r), dt, landed, thrust_norm)

        # healthy: this cycle's command is the controller's own (not the safe setpoint); the
        # observer's state (MLNN or its fallback estimator) is reported separately.
        healthy = 1.0
        signals = {
            "s_x": sx, "s_y": sy, "s_z": sz, "s_phi": s1, "s_theta": s2, "s_psi": s3,
            "a_x": ax_, "a_y": ay_, "a_z": az_, "nu_phi": nu1, "nu_theta": nu2, "nu_psi": nu3,
            "phi_d": phi_d, "theta_d": theta_d, "psi_d": psi_d,
            "p_cmd": p_cmd, "q_cmd": q_cmd, "r_cmd": r_cmd,
            "tau_x": tx, "tau_y": ty, "tau_z": tz, "thrust_n": thrust, "thrust_norm": thrust_norm,
            "tilt_limited": tilt_lim, "thrust_limited": thr_lim, "torque_limited": tq_lim,
            "landed": 1.0 if landed else 0.0,
            "observer_healthy": obs_healthy, "nonfinite_input": 0.0 if gyro_ok else 1.0, "healthy": healthy,
        }
        if obs is not None:
            osig = getattr(obs, "signals", None)
            if osig is not None:
                signals.update(osig())
        est_msg = StateEstimate(t, pos, vel, (phi, th, psi), (p, q, r), bool(obs_healthy))
        return ControlOutput(sp, est_msg, signals)

    # ------------------------------------------------------------------------------------
    def update_attitude(self, meas: Measurement, phi_d: float, theta_d: float, psi_d: float,
                        yaw_rate_d: float, thrust_norm: float) -> ControlOutput:
        """Attitude only (the test rig, paper §4.5): the observer and the inner NDI-FTSMC loop on
        a commanded attitude (rad) and yaw rate (rad/s), with the collective thrust given
        (normalised 0..1); no position loop. The land detector is the caller's (``set_landed``;
        on a stand there is no ground contact: ``set_landed(False)``)."""
        try:
            return self._update_attitude(meas, phi_d, theta_d, psi_d, yaw_rate_d, thrust_norm)
        except (ValueError, ZeroDivisionError, OverflowError, TypeError, IndexError) as exc:
            return self._safe_output(meas, f"{type(exc).__name__}: {exc}")

    def _update_attitude(self, meas, phi_d, theta_d, psi_d, yaw_rate_d, thrust_norm) -> ControlOutput:
        t = meas.t_s
        pos, vel, eul_m, gyro = meas.pos_ned_m, meas.vel_ned_m_s, meas.euler_rad, meas.gyro_frd_rad_s
        if not (math.isfinite(t) and _finite3(pos) and _finite3(vel) and _finite3(eul_m)
                and _finite3((phi_d, theta_d, psi_d)) and math.isfinite(yaw_rate_d) and math.isfinite(thrust_norm)):
            return self._safe_output(meas, "non-finite input")
        gyro_ok = _finite3(gyro)
        dt = self._step_dt(t)
        landed = self._land_detect(pos, vel, dt)
        self._landed = landed
        obs = self.observer
        obs_healthy = 1.0
        if obs is not None:
            est = obs.update(dt, eul_m, gyro if gyro_ok else None, self._tau, landed, self._thrust)
            eh = getattr(est, "euler_rad", None) or getattr(est, "euler_hat", None)
            wh = getattr(est, "rates_frd_rad_s", None) or getattr(est, "rates_hat", None)
            obs_healthy = 1.0 if getattr(obs, "healthy", True) else 0.0
            if not (_finite3(eh) and _finite3(wh)):
                return self._safe_output(meas, "observer output not finite")
            eul, rates = tuple(eh), tuple(wh)
        else:
            if not gyro_ok:
                return self._safe_output(meas, "non-finite gyro")
            eul, rates = tuple(eul_m), tuple(gyro)
        self._yaw_safe = eul[2]
        thr_lim = 0.0
        thrust = self.params.normalised_to_thrust(thrust_norm)
        if thrust > self._t_max or thrust < self._t_min:
            thrust = _clip(thrust, self._t_min, self._t_max)
            thr_lim = 1.0
        tilt = math.radians(80.0)
        phi_d, theta_d = _clip(phi_d, -tilt, tilt), _clip(theta_d, -tilt, tilt)
        return self._inner_loop(meas, t, pos, vel, eul, rates, phi_d, theta_d, _wrap_pi(psi_d), yaw_rate_d, thrust,
                                dt, landed, gyro_ok, obs, obs_healthy, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, thr_lim))



def make_ndi_ftsmc(vehicle: VehicleParams, gains_path: str | Path | None = None,
                   output_mode: OutputMode | str = OutputMode.ACTUATORS, variant: str = "mlnn",
                   backend: str = "auto") -> NdiFtsmc:
    """The registry's factory: NDI-FTSMC with the gains file's observer section.

    ``variant`` "mlnn" (the paper's scheme, registered as ``ndi_ftsmc``) uses the model the
    gains file names (default ``mlnn_f450``); "slnn" (``ndi_ftsmc_slnn``, the paper's
    single-hidden-layer ANNESO comparison) the same observer code and gains with the
    shipped single-layer model. "none" flies on the gyro (no observer).

    ``backend``: "auto" (the compiled cycle where numba imports), "compiled" or "reference"
    (this module's NdiFtsmc); $COMPANION_CONTROLLER_BACKEND overrides (ndi_ftsmc_compiled)."""
    from ..estimation import build_observer  # the estimation package is the observer's one home
    from .ndi_ftsmc_compiled import controller_class  # imports numba where it is there

    cls = controller_class(backend)
    gains = load_gains(gains_path)
    if variant == "none":
        return cls(vehicle, gains, output_mode, None, name="ndi_ftsmc_gyro")
    cfg = dict(gains.observer or {})
    if variant == "slnn":
        cfg["model"] = "slnn_f450"
        name = "ndi_ftsmc_slnn"
    elif variant == "mlnn":
        cfg.setdefault("model", "mlnn_f450")
        name = "ndi_ftsmc"
    else:
        raise ValueError(f"observer variant {variant!r} unknown; one of mlnn, slnn, none")
    observer = build_observer(cfg, vehicle, gains.source)
    return cls(vehicle, gains, output_mode, observer, name=name)

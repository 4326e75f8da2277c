"""The emulated PX4 inner loops: a setpoint as the companion sends it → four motor commands.

Used by the in-process runner (sim_bridge.runner) and by the MAVLink bridge, so both fly the
setpoints through exactly the same code. Built from the PX4-like pieces in
companion.control.cascaded_pid (attitude P, body-rate PID, PX4 gains) and companion.mixer.

Setpoint semantics (as PX4 in OFFBOARD, see docs/bridge.md and the MAVLink spec):

* :class:`~companion.messages.AttitudeTarget` (SET_ATTITUDE_TARGET, attitude): quaternion
  body→NED tracked by the attitude loop, ``yaw_rate_ff_rad_s`` added about the world z axis,
  the rate loop then makes torques; ``thrust_norm`` is PX4's normalised collective thrust
  0..1 (companion.vehicle: thrust_norm = T / thrust_max_n).
* :class:`~companion.messages.RatesTarget` (SET_ATTITUDE_TARGET, body rates): straight to
  the rate loop.
* :class:`~companion.messages.ActuatorTarget` (SET_ACTUATOR_CONTROL_TARGET group 0): torques
  and thrust already normalised, mixed directly (the rate loop's state is left alone).

Invalid setpoints (non-finite numbers, a quaternion without direction) are rejected and
counted (``rejected``); the last good one stays in force, or, if there never was one, a
level attitude at hover thrust. A flying process must not die on bad input.

What runs, as PX4 v1.15 (measured against PX4 SIH: benchmarks/px4_loops.py, docs/bridge.md
"inner loops vs PX4"):

* the gyro through PX4's sensor pipeline: a 2nd-order Butterworth low pass at
  IMU_GYRO_CUTOFF (40 Hz) for the rate loop, the D term's angular acceleration the raw
  gyro's derivative low-passed at IMU_DGYRO_CUTOFF (30 Hz, 2nd order);
* the attitude P law (AttitudeControl.cpp) and the rate PID (RateControl.cpp) of
  companion.control.cascaded_pid, PX4's default MC_* gains;
* :class:`Px4Allocator`, PX4's control allocator: the pseudo-inverse of the rotors'
  effectiveness with PX4's normalisation (for the X quad a roll or pitch torque of 1 moves
  each motor by 1/√2 and a yaw torque of 1 by 1, where companion.mixer's normalisation
  moves them by 1/2), the sequential desaturation of MC_AIRMODE, clipping, the unallocated
  torque fed back to the rate integrators; then the output's thrust model THR_MDL_FAC (the
  simulated ESC is thrust-linear, as SIH's: THR_MDL_FAC = 0, PX4's default, describes it).

The PX4 parameters come from :class:`~companion.control.cascaded_pid.Px4Gains` (PX4 names, see
``Px4Gains.from_params``), so one PX4 parameter file configures PX4 and the emulation
(:meth:`Px4InnerLoops.apply_params`).

For PX4's own modes (hold, takeoff, land) the bridge runs
:class:`companion.control.cascaded_pid.PositionController` (``.position`` here, PX4
defaults) and feeds its AttitudeTarget to :meth:`Px4InnerLoops.motor_commands`.
"""

from __future__ import annotations

import math

from companion.control.cascaded_pid import (
    AttitudeController,
    PositionController,
    Px4Gains,
    RateController,
)
from companion.frames import euler_to_quat
from companion.messages import ActuatorTarget, AttitudeTarget, Measurement, RatesTarget, Setpoint, elapsed_s
from companion.control.px4_allocation import LowPass2p, Px4Allocator  # noqa: F401  (tests import them from here)
from companion.mixer import Mixer
from companion.vehicle import VehicleParams

Vec3 = tuple[float, float, float]


def setpoint_is_valid(sp: Setpoint) -> bool:
    """True if every number in ``sp`` is finite (and a quaternion has a direction)."""
    try:
        if isinstance(sp, AttitudeTarget):
            q = sp.q
            n = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]
            return math.isfinite(n + sp.thrust_norm + sp.yaw_rate_ff_rad_s) and n > 1e-6
        if isinstance(sp, RatesTarget):
            r = sp.rates_frd_rad_s
            return math.isfinite(r[0] + r[1] + r[2] + sp.thrust_norm)
        if isinstance(sp, ActuatorTarget):
            t = sp.torque_norm
            return math.isfinite(t[0] + t[1] + t[2] + sp.thrust_norm)
    except (TypeError, IndexError):
        return False
    return False


class Px4InnerLoops:
    """PX4's gyro filters + attitude P + rate PID + control allocation, driven at ``rate_hz``."""

    def __init__(self, params: VehicleParams, rate_hz: float = 250.0, gains: Px4Gains | None = None):
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"inner-loop rate must be positive, got {rate_hz}")
        self.params = params
        self.rate_hz = float(rate_hz)
        self.dt_s = 1.0 / self.rate_hz
        self.mixer = Mixer(params)
        self.position = PositionController(params, gains or Px4Gains(), self.rate_hz)
        self.hover_thrust = self.position.hover_thrust
        self._configure(gains or Px4Gains())
        self.reset()

    def _configure(self, gains: Px4Gains) -> None:
        old = getattr(self, "gains", None)
        self.gains = gains
        self.attitude = AttitudeController(gains)
        rate = RateController(gains, self.rate_hz)
        if old is not None:
            # as PX4 on a parameter change: the integrators carry on (within the new limits)
            rate.rate_int = [min(max(v, -lim), lim) for v, lim in zip(self.rate.rate_int, rate.int_lim)]
            rate.ang_acc = list(self.rate.ang_acc)
            rate.set_saturation(tuple(self.rate.sat_pos), tuple(self.rate.sat_neg))
        self.rate = rate
        self.allocator = Px4Allocator(self.mixer, int(round(gains.mc_airmode)), gains.thr_mdl_fac)
        if old is None or old.imu_gyro_cutoff != gains.imu_gyro_cutoff:
            self._gyro_lp = [LowPass2p(self.rate_hz, gains.imu_gyro_cutoff) for _ in range(3)]
        if old is None or old.imu_dgyro_cutoff != gains.imu_dgyro_cutoff:
            self._dgyro_lp = [LowPass2p(self.rate_hz, gains.imu_dgyro_cutoff) for _ in range(3)]

    def apply_params(self, values, source: str | None = None) -> None:
        """Take PX4 parameter values for the attitude, rate, filter and allocation stages: a
        mapping of PX4 names (any case; e.g. ``dict`` of the bridge's ParamStore), unknown
        names ignored, known ones range-checked (ConfigError naming the parameter; nothing
        changes then). In flight, as PX4: integrators and the setpoint in force carry on."""
        merged = {f: getattr(self.gains, f) for f in self.gains.__dataclass_fields__}
        merged.update({str(k).lower(): v for k, v in dict(values).items()})
        self._configure(Px4Gains.from_params(merged, source))

    def reset(self) -> None:
        self.rate.reset()
        self.position.reset()
        for f in self._gyro_lp + self._dgyro_lp:
            f.reset()
        self._gyro_raw_last: Vec3 | None = None
        self._t_last: float | None = None
        self._last_good: Setpoint | None = None
        self.rejected = 0
        # last loop outputs, for logging and for the bridge's ATTITUDE_TARGET stream
        self.rates_sp: Vec3 = (0.0, 0.0, 0.0)
        self.torque_norm: Vec3 = (0.0, 0.0, 0.0)   # PX4's normalisation (Px4Allocator)
        self.thrust_norm: float = 0.0
        self.rates_filtered: Vec3 = (0.0, 0.0, 0.0)

    def _accept(self, sp: Setpoint | None, meas: Measurement) -> Setpoint:
        if sp is not None and setpoint_is_valid(sp):
            self._last_good = sp
            return sp
        if sp is not None:
            self.rejected += 1
        if self._last_good is not None:
            return self._last_good
        yaw = meas.euler_rad[2] if math.isfinite(meas.euler_rad[2]) else 0.0
        return AttitudeTarget(q=euler_to_quat(0.0, 0.0, yaw), thrust_norm=self.hover_thrust)

    def _filter_gyro(self, gyro: Vec3, dt: float) -> tuple[Vec3, Vec3]:
        """PX4's VehicleAngularVelocity: (low-passed rates, low-passed raw derivative)."""
        if not math.isfinite(gyro[0] + gyro[1] + gyro[2]):
            # a bad sample: PX4 drops non-finite gyro samples; hold the last output
            return self.rates_filtered, tuple(self.rate.ang_acc)  # type: ignore[return-value]
        last = self._gyro_raw_last if self._gyro_raw_last is not None else gyro
        self._gyro_raw_last = gyro
        g, d = self._gyro_lp, self._dgyro_lp
        w = (g[0].apply(gyro[0]), g[1].apply(gyro[1]), g[2].apply(gyro[2]))
        acc = (d[0].apply((gyro[0] - last[0]) / dt), d[1].apply((gyro[1] - last[1]) / dt),
               d[2].apply((gyro[2] - last[2]) / dt))
        self.rates_filtered = w
        return w, acc

    def motor_commands(self, setpoint: Setpoint | None, state_like: Measurement,
                       landed: bool = False) -> tuple[float, float, float, float]:
        """One inner-loop cycle (dt = 1/rate_hz): setpoint + measurement → motor commands u_i ∈ [0, 1]."""
        sp = self._accept(setpoint, state_like)
        # dt from the sample times, as PX4 (and CascadedPid) do; the nominal period if odd
        t = state_like.t_s
        dt = self.dt_s if self._t_last is None else elapsed_s(t, self._t_last)
        self._t_last = t
        if not (0.2 * self.dt_s <= dt <= 5.0 * self.dt_s):
            dt = self.dt_s
        # the gyro pipeline runs whatever the setpoint, as PX4's sensors module does
        rates, ang_acc = self._filter_gyro(state_like.gyro_frd_rad_s, self.dt_s)
        if isinstance(sp, ActuatorTarget):
            # the bridge's SET_ACTUATOR_CONTROL_TARGET (not PX4 v1.15): companion.mixer's normalisation
            self.torque_norm = sp.torque_norm
            self.thrust_norm = sp.thrust_norm
            return self.mixer.motor_commands(sp.thrust_norm, sp.torque_norm)
        if isinstance(sp, AttitudeTarget):
            q = state_like.quat
            if q is None:
                q = euler_to_quat(*state_like.euler_rad)
            qn = sp.q
            n = math.sqrt(qn[0] * qn[0] + qn[1] * qn[1] + qn[2] * qn[2] + qn[3] * qn[3])
            if abs(n - 1.0) > 1e-9:
                qn = (qn[0] / n, qn[1] / n, qn[2] / n, qn[3] / n)
            rates_sp = self.attitude.update(q, qn, sp.yaw_rate_ff_rad_s)
        else:
            rates_sp = sp.rates_frd_rad_s
        self.rates_sp = rates_sp
        thrust = min(max(sp.thrust_norm, 0.0), 1.0)
        torque = self.rate.update(rates, rates_sp, dt, landed, angular_accel=ang_acc)
        u, pos, neg = self.allocator.allocate(thrust, torque)
        self.rate.set_saturation(pos, neg)
        self.torque_norm = torque
        self.thrust_norm = thrust
        return u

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
    mix_with_saturation,
)
from companion.frames import euler_to_quat
from companion.messages import ActuatorTarget, AttitudeTarget, Measurement, RatesTarget, Setpoint, elapsed_s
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
    """PX4's attitude P + rate PID + allocation, PX4 default gains, driven at ``rate_hz``."""

    def __init__(self, params: VehicleParams, rate_hz: float = 250.0, gains: Px4Gains | None = None):
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"inner-loop rate must be positive, got {rate_hz}")
        self.params = params
        self.rate_hz = float(rate_hz)
        self.dt_s = 1.0 / self.rate_hz
        self.gains = gains or Px4Gains()
        self.mixer = Mixer(params)
        self.attitude = AttitudeController(self.gains)
        self.rate = RateController(self.gains, self.rate_hz)
        self.position = PositionController(params, self.gains, self.rate_hz)
        self.hover_thrust = self.position.hover_thrust
        self.reset()

    def reset(self) -> None:
        self.rate.reset()
        self.position.reset()
        self._t_last: float | None = None
        self._last_good: Setpoint | None = None
        self.rejected = 0
        # last loop outputs, for logging and for the bridge's ATTITUDE_TARGET stream
        self.rates_sp: Vec3 = (0.0, 0.0, 0.0)
        self.torque_norm: Vec3 = (0.0, 0.0, 0.0)
        self.thrust_norm: float = 0.0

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

    def motor_commands(self, setpoint: Setpoint | None, state_like: Measurement,
                       landed: bool = False) -> tuple[float, float, float, float]:
        """One inner-loop cycle (dt = 1/rate_hz): setpoint + measurement → motor commands u_i ∈ [0, 1]."""
        sp = self._accept(setpoint, state_like)
        if isinstance(sp, ActuatorTarget):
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
        # dt from the sample times, as PX4 (and CascadedPid) do; the nominal period if odd
        t = state_like.t_s
        dt = self.dt_s if self._t_last is None else elapsed_s(t, self._t_last)
        self._t_last = t
        if not (0.2 * self.dt_s <= dt <= 5.0 * self.dt_s):
            dt = self.dt_s
        torque = self.rate.update(state_like.gyro_frd_rad_s, rates_sp, dt, landed)
        u, pos, neg = mix_with_saturation(self.mixer, thrust, torque)
        self.rate.set_saturation(pos, neg)
        self.torque_norm = torque
        self.thrust_norm = thrust
        return u

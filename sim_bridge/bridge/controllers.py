"""What flies the vehicle each period (PX4's flight-mode manager and multicopter position
control): the offboard setpoint or PX4's own modes through the PX4-like position controller.
"""

from __future__ import annotations

from companion.frames import euler_to_quat
from companion.messages import (
    AttitudeTarget,
    Setpoint,
    TrajectoryPoint,
)

from .px4_defs import PositionTarget


class Controllers:
    """What flies the vehicle each period (PX4's flight-mode manager and multicopter position control)."""

    def _idle(self, meas) -> AttitudeTarget:
        """Armed on the ground in a PX4 mode: motors at idle, integrators reset."""
        self.position.reset()
        self._pos_ctl_active = False
        return AttitudeTarget(q=euler_to_quat(0.0, 0.0, meas.euler_rad[2]), thrust_norm=0.0)

    def _flight_setpoint(self) -> Setpoint | None:
        if not self.armed:
            self._pos_ctl_active = False
            self._last_target = None
            return None
        meas = self.sim.measurement
        if self.mode == "OFFBOARD":
            sp = self.ob_setpoint
            if isinstance(sp, PositionTarget):
                return self._position_control(meas, self._offboard_position_ref(meas, sp))
            self._pos_ctl_active = False
            self._last_target = None
            if sp is None:   # armed in OFFBOARD before any setpoint (start_in_offboard only)
                return self._idle(meas) if self.landed else AttitudeTarget(
                    q=euler_to_quat(0.0, 0.0, meas.euler_rad[2]), thrust_norm=self.position.hover_thrust)
            self.counters.setpoints_flown += 1
            return sp
        if self.mode == "STABILIZED":
            self._pos_ctl_active = False
            sticks = self._stabilized_from_sticks(meas)     # the pilot's sticks, with RC (rc_input.py)
            if sticks is not None:
                return sticks
            if self.landed:
                return self._idle(meas)
            return AttitudeTarget(q=euler_to_quat(0.0, 0.0, self._hold[3]), thrust_norm=self.position.hover_thrust)
        ref = self._position_ref(meas)
        if ref is None:
            self._last_target = None
            return self._idle(meas)
        return self._position_control(meas, ref)

    def _offboard_position_ref(self, meas, sp: PositionTarget) -> TrajectoryPoint:
        dt = self.period_us * 1e-6
        yaw = sp.yaw_rad if sp.yaw_rad is not None else self._hold[3]
        if sp.yaw_rad is None and sp.yaw_rate_rad_s:
            self._hold = (*self._hold[:3], self._hold[3] + sp.yaw_rate_rad_s * dt)
            yaw = self._hold[3]
        if sp.pos_ned_m is not None:
            pos = sp.pos_ned_m
        else:
            # velocity only: PX4 holds no position; a carrot that moves with the setpoint
            last = self._last_target.pos_ned_m if self._last_target is not None else meas.pos_ned_m
            pos = (last[0] + sp.vel_ned_m_s[0] * dt, last[1] + sp.vel_ned_m_s[1] * dt,
                   last[2] + sp.vel_ned_m_s[2] * dt)
            # never let the carrot run away from the vehicle
            err = [pos[i] - meas.pos_ned_m[i] for i in range(3)]
            if max(abs(x) for x in err) > 1.0:
                pos = meas.pos_ned_m
        return TrajectoryPoint(t_s=meas.t_s, pos_ned_m=pos, vel_ned_m_s=sp.vel_ned_m_s,
                               acc_ned_m_s2=sp.acc_ned_m_s2, yaw_rad=yaw, yaw_rate_rad_s=sp.yaw_rate_rad_s)

    def _position_control(self, meas, ref: TrajectoryPoint) -> AttitudeTarget:
        if not self._pos_ctl_active:
            self.position.reset()
            self._pos_ctl_active = True
        self._last_target = ref
        return self.position.update(meas, ref)

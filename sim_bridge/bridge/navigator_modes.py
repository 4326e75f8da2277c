"""PX4's navigator: the references of its own modes (takeoff, hold, land, RTL, reposition) and the
commands that start them.
"""

from __future__ import annotations

import math

from companion.messages import (
    Measurement,
    TrajectoryPoint,
)

from .navigator import (
    XY_BRAKE_FRACTION,
    land_speed_m_s,
    takeoff_up_speed_limit_m_s,
)
from .px4_defs import (
    EARTH_RADIUS_M,
    HOME_ALT_AMSL_M,
    HOME_LAT_DEG,
    HOME_LON_DEG,
    MAX_POS_M,
    M,
    _finite,
)


class NavigatorModes:
    """PX4's navigator."""

    def _cmd_takeoff(self, link, msg, p):
        alt_amsl = p[6]
        if _finite(alt_amsl):
            rel = alt_amsl - HOME_ALT_AMSL_M
            if not 0.5 <= rel <= 1000.0:
                self.statustext(f"Takeoff denied: {alt_amsl:.1f} m AMSL not above home", M.MAV_SEVERITY_CRITICAL)
                return M.MAV_RESULT_DENIED
            self._takeoff_req = rel
        else:
            self._takeoff_req = None
        self._enter_mode("AUTO_TAKEOFF")
        self._user_mode("AUTO_TAKEOFF")
        return M.MAV_RESULT_ACCEPTED

    def _cmd_land(self, link, msg, p):
        self._enter_mode("AUTO_LAND")
        self._user_mode("AUTO_LAND")
        return M.MAV_RESULT_ACCEPTED

    def _cmd_rtl(self, link, msg, p):
        self._enter_mode("AUTO_RTL")
        self._user_mode("AUTO_RTL")
        return M.MAV_RESULT_ACCEPTED

    def _cmd_reposition(self, link, msg, p):
        """MAV_CMD_DO_REPOSITION as PX4 v1.15: param2 must ask for the mode change (bit 0, and
        nothing else) or the answer is UNSUPPORTED; then Hold, flying to lat/lon (param5/6) at
        altitude param7 (AMSL; NaN = keep), yaw param4 (NaN = keep), ground speed param1
        (> 0, capped at MPC_XY_VEL_MAX; else MPC_XY_CRUISE). Armed only (PX4's navigator ignores
        it disarmed); landed it holds on the ground."""
        flags = int(p[1]) if _finite(p[1]) else 0
        if not flags & 1 or flags & ~1:
            return M.MAV_RESULT_UNSUPPORTED
        result = self._request_mode("AUTO_LOITER")
        if result != M.MAV_RESULT_ACCEPTED or not self.armed or self.landed:
            return result
        meas = self.sim.measurement
        n, e, d = meas.pos_ned_m
        yaw = p[3] if _finite(p[3]) else meas.euler_rad[2]
        if _finite(p[4], p[5]):
            tn = math.radians(p[4] - HOME_LAT_DEG) * EARTH_RADIUS_M
            te = math.radians(p[5] - HOME_LON_DEG) * EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))
        else:
            tn, te = n, e
        td = HOME_ALT_AMSL_M - p[6] if _finite(p[6]) else d
        if max(abs(tn - n), abs(te - e), abs(td - d)) > MAX_POS_M:
            self.statustext("Reposition denied: target too far", M.MAV_SEVERITY_CRITICAL)
            return M.MAV_RESULT_DENIED
        speed = min(p[0], self.params["MPC_XY_VEL_MAX"]) if _finite(p[0]) and p[0] > 0 else self.params["MPC_XY_CRUISE"]
        self._goto = (n, e, tn, te, td, yaw, speed)
        self._ax_path.reset(0.0)
        self._ax_z.reset(d, meas.vel_ned_m_s[2])
        return M.MAV_RESULT_ACCEPTED

    def _cmd_loiter(self, link, msg, p):
        return self._request_mode("AUTO_LOITER")

    def _position_ref(self, meas: Measurement) -> TrajectoryPoint | None:
        """The reference PX4's position controller tracks in the current mode (None: idle)."""
        dt = self.period_us * 1e-6
        hn, he, hd, hyaw = self._hold
        mode = self.mode
        p = self.params
        if mode == "AUTO_TAKEOFF":
            return self._takeoff_ref(meas, dt)
        if mode == "AUTO_MISSION":
            return self._mission_ref(meas, dt)          # mission.py
        if mode == "AUTO_LAND":
            if self.landed:
                return None
            return self._land_ref(meas, hn, he, hyaw)
        if mode == "AUTO_LOITER" and not self.landed:
            if self._goto is not None:
                return self._goto_ref(meas, dt)
            # Hold: PX4's trajectory brings the vehicle to the hold altitude smoothly (after a
            # takeoff that the navigator called done NAV_MC_ALT_RAD short of it)
            up = hd < self._ax_z.pos
            z, vz = self._ax_z.step(hd, p["MPC_Z_VEL_MAX_UP"] if up else p["MPC_Z_VEL_MAX_DN"],
                                    p["MPC_ACC_UP_MAX"] if up else p["MPC_ACC_DOWN_MAX"], p["MPC_JERK_AUTO"], dt)
            return TrajectoryPoint(t_s=meas.t_s, pos_ned_m=(hn, he, z), vel_ned_m_s=(0.0, 0.0, vz), yaw_rad=hyaw)
        if mode == "AUTO_RTL":
            return self._rtl_ref(meas, dt)
        if self.landed:
            return None
        return TrajectoryPoint(t_s=meas.t_s, pos_ned_m=(hn, he, hd), yaw_rad=hyaw)

    def _takeoff_ref(self, meas, dt):
        """PX4's takeoff: spool-up, the TakeoffHandling ramp of the upward speed limit, a smooth
        climb at MPC_TKO_SPEED; done (→ Hold at the takeoff altitude) within NAV_MC_ALT_RAD."""
        p = self.params
        hn, he, _, hyaw = self._hold
        target = self._takeoff_target_d
        v_up = min(p["MPC_TKO_SPEED"], p["MPC_Z_VEL_MAX_UP"])
        if self._tko_ramp_t0_us is not None:
            v_up = min(v_up, takeoff_up_speed_limit_m_s((self.t_us - self._tko_ramp_t0_us) * 1e-6, p))
        if v_up <= 0.0:
            # spooling up, then PX4's thrust ramp still below hover: the vehicle stays down
            self._ax_z.reset(self._ax_z.pos)
            if self.landed:
                return None
            z, vz = self._ax_z.pos, 0.0
        else:
            # FlightTaskAuto near the ground in a takeoff: the climb acceleration is capped at
            # MPC_TKO_SPEED / MPC_TKO_RAMP_T ("to emulate the motor ramp")
            a_up = p["MPC_ACC_UP_MAX"]
            if self.home_ned[2] - meas.pos_ned_m[2] < p["MPC_LAND_ALT1"] and p["MPC_TKO_RAMP_T"] > 0:
                a_up = min(a_up, p["MPC_TKO_SPEED"] / p["MPC_TKO_RAMP_T"])
            z, vz = self._ax_z.step(target, v_up, a_up, p["MPC_JERK_AUTO"], dt)
        if abs(meas.pos_ned_m[2] - target) <= p["NAV_MC_ALT_RAD"]:
            self._enter_mode("AUTO_LOITER")   # PX4's navigator: takeoff done → Hold there
            self._user_mode("AUTO_LOITER")    # (a mode command of the navigator's: the user's mode)
            self._hold = (hn, he, target, hyaw)
            self._ax_z.reset(z, vz)
            return TrajectoryPoint(t_s=meas.t_s, pos_ned_m=(hn, he, z), vel_ned_m_s=(0.0, 0.0, vz), yaw_rad=hyaw)
        return TrajectoryPoint(t_s=meas.t_s, pos_ned_m=(hn, he, z), vel_ned_m_s=(0.0, 0.0, vz), yaw_rad=hyaw)

    def _land_ref(self, meas, n, e, yaw):
        """Descend at PX4's land speed for the height above home (velocity reference; the
        position term cancels)."""
        v = land_speed_m_s(self.home_ned[2] - meas.pos_ned_m[2], self.params)
        return TrajectoryPoint(t_s=meas.t_s, pos_ned_m=(n, e, meas.pos_ned_m[2]), vel_ned_m_s=(0.0, 0.0, v),
                               yaw_rad=yaw)

    def _goto_ref(self, meas, dt):
        """Hold flying to a DO_REPOSITION target: a straight line at the reposition speed
        (MPC_ACC_HOR, MPC_JERK_AUTO), the altitude on its own axis."""
        p = self.params
        n0, e0, n1, e1, d1, yaw, speed = self._goto
        length = math.hypot(n1 - n0, e1 - e0)
        s, v = self._ax_path.step(length, speed, p["MPC_ACC_HOR"], p["MPC_JERK_AUTO"], dt, XY_BRAKE_FRACTION)
        up = d1 < self._ax_z.pos
        z, vz = self._ax_z.step(d1, p["MPC_Z_VEL_MAX_UP"] if up else p["MPC_Z_VEL_MAX_DN"],
                                p["MPC_ACC_UP_MAX"] if up else p["MPC_ACC_DOWN_MAX"], p["MPC_JERK_AUTO"], dt)
        ux, uy = ((n1 - n0) / length, (e1 - e0) / length) if length > 1e-6 else (0.0, 0.0)
        n, e = n0 + ux * s, e0 + uy * s
        if s >= length and z == d1:
            self._goto = None
            self._hold = (n1, e1, d1, yaw)
        a = self._ax_path.acc
        return TrajectoryPoint(t_s=meas.t_s, pos_ned_m=(n, e, z), vel_ned_m_s=(ux * v, uy * v, vz),
                               acc_ned_m_s2=(ux * a, uy * a, self._ax_z.acc), yaw_rad=yaw)

    def _rtl_ref(self, meas, dt):
        """PX4's Return: climb to the return altitude (rtl_return_alt_m), fly home at
        MPC_XY_CRUISE, descend to the loiter altitude, wait RTL_LAND_DELAY, land. A phase ends
        as PX4's navigator calls an item reached: the vehicle within NAV_MC_ALT_RAD of the
        altitude and NAV_ACC_RAD of the position; both reference axes keep converging across
        phases (no jumps)."""
        p = self.params
        hn, he, hd, hyaw = self._hold
        home_n, home_e, home_d = self.home_ned
        jerk = p["MPC_JERK_AUTO"]
        phase = self._mode_phase
        # the path home (from where Return began) and the altitude for this phase
        dn, de = home_n - hn, home_e - he
        dist = math.hypot(dn, de)
        ux, uy = (dn / dist, de / dist) if dist > 1e-6 else (0.0, 0.0)
        if phase in ("cruise", "descend", "delay", "land"):
            s_, v = self._ax_path.step(dist, p["MPC_XY_CRUISE"], p["MPC_ACC_HOR"], jerk, dt, XY_BRAKE_FRACTION)
        else:
            s_, v = self._ax_path.pos, 0.0
        n, e = hn + ux * s_, he + uy * s_
        a_xy = self._ax_path.acc if phase != "climb" else 0.0
        z_target = self._rtl_cruise_d if phase in ("climb", "cruise") else self._rtl_loiter_d
        up = z_target < self._ax_z.pos
        alt_rad = p["NAV_MC_ALT_RAD"]
        off_home = math.hypot(meas.pos_ned_m[0] - home_n, meas.pos_ned_m[1] - home_e)
        if phase == "land":
            if self.landed:
                return None
            ref = self._land_ref(meas, n, e, hyaw)
            return TrajectoryPoint(t_s=meas.t_s, pos_ned_m=ref.pos_ned_m, vel_ned_m_s=(ux * v, uy * v, ref.vel_ned_m_s[2]),
                                   acc_ned_m_s2=(ux * a_xy, uy * a_xy, 0.0), yaw_rad=hyaw)
        z, vz = self._ax_z.step(z_target, p["MPC_Z_VEL_MAX_UP"] if up else p["MPC_Z_VEL_MAX_DN"],
                                p["MPC_ACC_UP_MAX"] if up else p["MPC_ACC_DOWN_MAX"], jerk, dt)
        at_alt = abs(meas.pos_ned_m[2] - z_target) < alt_rad
        if phase == "climb" and at_alt:
            self._mode_phase = "cruise"
            self._ax_path.reset(0.0)
        elif phase == "cruise" and at_alt and off_home < p["NAV_ACC_RAD"] and s_ >= dist - p["NAV_ACC_RAD"]:
            self._mode_phase = "descend"
        elif phase == "descend" and at_alt:
            self._mode_phase = "delay"
            self._delay_t0 = self.t_us
        elif phase == "delay":
            delay = p["RTL_LAND_DELAY"]
            if delay >= 0 and self.t_us - self._delay_t0 >= delay * 1e6:
                self._mode_phase = "land"
        return TrajectoryPoint(t_s=meas.t_s, pos_ned_m=(n, e, z), vel_ned_m_s=(ux * v, uy * v, vz),
                               acc_ned_m_s2=(ux * a_xy, uy * a_xy, self._ax_z.acc), yaw_rad=hyaw)

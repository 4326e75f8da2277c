"""PX4's commander: arming and its checks, mode changes, the land detector and auto-disarm,
failsafes (offboard loss, battery), flight termination.
"""

from __future__ import annotations

import math

from .modes import DISPLAY, FLOWN, NOT_KEPT_AFTER_DISARM, OFFBOARD_LOSS_ACTIONS, mode_from_command
from .navigator import (
    rtl_return_alt_m,
)
from .px4_defs import FORCE_MAGIC, M, _finite


class Commander:
    """PX4's commander."""

    def _offboard_fresh(self) -> bool:
        if self.ob_last_us is None:
            return False
        return self.t_us - self.ob_last_us < self.params["COM_OF_LOSS_T"] * 1e6

    def arm_check(self) -> str | None:
        """Why arming would be refused now (PX4's preflight and mode checks), or None."""
        if self.terminated:
            return "Arming denied: flight termination active"
        if self.mode not in FLOWN:
            return f"Arming denied: {DISPLAY.get(self.mode, self.mode)} mode not available"
        if self.mode in ("AUTO_LAND", "AUTO_RTL"):
            return f"Arming denied: not possible in {DISPLAY[self.mode]} mode"
        if self.mode == "OFFBOARD" and not self._offboard_fresh():
            return "Arming denied: no offboard signal"
        if self.killed or self.rc_switch_kill:
            return "Arming denied: kill switch engaged"
        if self.battery.fraction < self.params["BAT_LOW_THR"]:
            return f"Arming denied: low battery ({100 * self.battery.fraction:.0f}% remaining)"
        st = self.sim.state
        if math.cos(st.euler_rad[0]) * math.cos(st.euler_rad[1]) < math.cos(math.radians(60.0)):
            return "Arming denied: vehicle not level"
        return None

    def _cmd_arm(self, link, msg, p):
        force = _finite(p[1]) and int(round(p[1])) == FORCE_MAGIC
        if p[0] >= 0.5:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED
            reason = None if force else self.arm_check()
            if reason is not None:
                self.statustext(reason, M.MAV_SEVERITY_CRITICAL)
                return M.MAV_RESULT_TEMPORARILY_REJECTED
            self._arm()
            return M.MAV_RESULT_ACCEPTED
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED
        if not self.landed and not force:
            self.statustext("Disarming denied: not landed", M.MAV_SEVERITY_CRITICAL)
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        self._disarm("Disarmed by external command")
        return M.MAV_RESULT_ACCEPTED

    def _arm(self) -> None:
        self.armed = True
        self._armed_at_us = self.t_us
        self._took_off = not self.landed
        if self.landed:
            st = self.sim.state
            self.home_ned = tuple(st.pos_ned_m)   # PX4 sets home at arming
            self.home_yaw = st.euler_rad[2]
        self.sim.inner.reset()
        self._enter_mode(self.mode, announce=False)
        self.statustext("Armed by external command", M.MAV_SEVERITY_INFO)

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.statustext(why, M.MAV_SEVERITY_INFO)
        # PX4 (UserModeIntention::onDisarm): back to the last mode the user chose that one can
        # arm in; a failsafe's mode, or a Land or Return the user asked for, is left (measured:
        # the offboard-loss Hold, NAV_LAND, landed and disarmed: PX4 shows OFFBOARD again)
        if self.mode != self.mode_after_disarm:
            self._enter_mode(self.mode_after_disarm)

    def _user_mode(self, name: str) -> None:
        """A mode change the user (a command, the RC switch, the navigator on their behalf) made:
        PX4's user intention, which a failsafe does not touch."""
        if name not in NOT_KEPT_AFTER_DISARM:
            self.mode_after_disarm = name

    def _cmd_set_mode(self, link, msg, p):
        if not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self.statustext("Mode change denied: custom modes only", M.MAV_SEVERITY_WARNING)
            return M.MAV_RESULT_DENIED
        name = mode_from_command(int(p[1]), int(p[2]))
        if name is None:
            return M.MAV_RESULT_DENIED
        return self._request_mode(name)

    def _request_mode(self, name: str) -> int:
        if name not in FLOWN:
            self.statustext(f"{DISPLAY.get(name, name)} mode not available in sim-bridge", M.MAV_SEVERITY_CRITICAL)
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        if self.terminated:
            self.statustext("Mode change denied: flight termination active", M.MAV_SEVERITY_CRITICAL)
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        if name == "OFFBOARD" and self.armed and not self._offboard_fresh():
            # Disarmed on the ground PX4 v1.15 accepts OFFBOARD without a stream (observed);
            # armed it needs the stream.
            self.statustext("Offboard denied: no offboard signal", M.MAV_SEVERITY_CRITICAL)
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        self._takeoff_req = None     # a mode switch to Takeoff uses MIS_TAKEOFF_ALT
        self._enter_mode(name)
        self._user_mode(name)
        return M.MAV_RESULT_ACCEPTED

    def _cmd_flight_termination(self, link, msg, p):
        if p[0] >= 0.5:
            self.terminated = True
            self.armed = False
            self.statustext("Flight termination active: motors off", M.MAV_SEVERITY_EMERGENCY)
        return M.MAV_RESULT_ACCEPTED

    # Modes ---------------------------------------------------------------------------------------
    def _enter_mode(self, name: str, announce: bool = True) -> None:
        meas = self.sim.measurement
        n, e, d = meas.pos_ned_m
        yaw = meas.euler_rad[2]
        prev = self.mode
        self.mode = name
        self._mode_t0_us = self.t_us
        self._mode_phase = None
        self._hold = (n, e, d, yaw)
        self._goto = None
        self._ax_z.reset(d, 0.0 if self.landed else meas.vel_ned_m_s[2])
        if name == "AUTO_TAKEOFF":
            alt = self._takeoff_req
            if alt is None:
                alt = self.params["MIS_TAKEOFF_ALT"]
            self._takeoff_target_d = self.home_ned[2] - alt
            if not self.landed:   # in the air: climb from here, no ramp (PX4: already in flight)
                self._takeoff_target_d = min(self._takeoff_target_d, d)
                self._tko_ramp_t0_us = None
            else:
                # PX4's TakeoffHandling: the ramp starts once the motors have spooled up
                spool_us = int(self.params["MPC_SPOOLUP_TIME"] * 1e6)
                self._tko_ramp_t0_us = max(self.t_us, self._armed_at_us + spool_us)
        if name == "AUTO_RTL":
            self._mode_phase = "climb"
            hn, he, hd = self.home_ned
            dist = math.hypot(n - hn, e - he)
            self._rtl_alt = rtl_return_alt_m(dist, hd - d, self.params)
            self._rtl_cruise_d = hd - self._rtl_alt
            self._rtl_loiter_d = hd - min(self.params["RTL_DESCEND_ALT"], self._rtl_alt)
            self._ax_path.reset(0.0)
        if announce and prev != name:
            pass  # PX4 does not announce commanded mode changes on STATUSTEXT

    def _commander(self, st) -> None:
        now = self.t_us
        p = self.params
        # land detector: the plant's ground contact held LNDMC_TRIG_TIME (PX4's ground contact →
        # maybe landed → landed, a third of it each, on thrust and motion; this is its outcome)
        if st.on_ground:
            if self._ground_since_us is None:
                self._ground_since_us = now
            if not self.landed and (now - self._ground_since_us) >= p["LNDMC_TRIG_TIME"] * 1e6 \
                    and abs(st.vel_ned_m_s[2]) < p["LNDMC_Z_VEL_MAX"]:
                self.landed = True
                self._landed_since_us = now
        else:
            self._ground_since_us = None
            if self.landed:
                self.landed = False
                self._took_off = True
        if self.armed:
            if self.landed:
                if self._took_off:
                    dl = p["COM_DISARM_LAND"]
                    if dl > 0 and now - self._landed_since_us >= dl * 1e6:
                        self._disarm("Disarmed by landing")   # a Return: back to the mode before it
                else:
                    dp = p["COM_DISARM_PRFLT"]
                    if dp > 0 and now - self._armed_at_us >= dp * 1e6:
                        self._disarm("Disarmed by auto preflight disarming")
            if self.armed and self.mode == "OFFBOARD" and not self._offboard_fresh():
                self._offboard_lost()
        self.battery.update(self.period_us * 1e-6, self._rotor_thrusts(st), self.armed)
        self._battery_checks()

    def _offboard_lost(self) -> None:
        act = int(self.params["COM_OBL_RC_ACT"])
        if act == 6:
            self.statustext("Failsafe: no offboard signal, terminating", M.MAV_SEVERITY_EMERGENCY)
            self.terminated = True
            self.armed = False
            return
        if act == 7:
            self.statustext("Failsafe: no offboard signal, disarming", M.MAV_SEVERITY_CRITICAL)
            self.armed = False
            return
        name = OFFBOARD_LOSS_ACTIONS.get(act, "POSCTL")
        self.statustext(f"Failsafe: no offboard signal, {DISPLAY[name]} mode", M.MAV_SEVERITY_CRITICAL)
        self._enter_mode(name)

    def _battery_checks(self) -> None:
        f = self.battery.fraction
        p = self.params
        if f < p["BAT_CRIT_THR"] and self._battery_warned < 2:
            self._battery_warned = 2
            self.statustext("Critical battery level!", M.MAV_SEVERITY_CRITICAL)
            act = int(p["COM_LOW_BAT_ACT"])
            if self.armed and not self.landed and act in (2, 3) and self.mode != "AUTO_LAND":
                self._enter_mode("AUTO_LAND" if act == 2 else "AUTO_RTL")
        elif f < p["BAT_LOW_THR"] and self._battery_warned < 1:
            self._battery_warned = 1
            self.statustext("Low battery level! Return advised", M.MAV_SEVERITY_WARNING)

    def landed_state(self) -> int:
        if self.landed:
            return M.MAV_LANDED_STATE_ON_GROUND
        if self.armed and self.mode == "AUTO_TAKEOFF":
            return M.MAV_LANDED_STATE_TAKEOFF
        if self.armed and (self.mode == "AUTO_LAND" or (self.mode == "AUTO_RTL" and self._mode_phase == "land")):
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

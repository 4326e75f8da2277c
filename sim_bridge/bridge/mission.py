"""PX4's navigator in AUTO.MISSION (mission.cpp, mission_block.cpp): the stored mission
(mavlink_mission.py) flown by the emulated position controller, item by item.

* NAV_TAKEOFF: straight up at MPC_TKO_SPEED to the item's altitude; reached within
  NAV_MC_ALT_RAD. Armed on the ground with another first item, a take-off to that item's
  altitude (at least MIS_TAKEOFF_ALT) comes first, as PX4 adds one.
* NAV_WAYPOINT / NAV_LOITER_TIME: a straight line to the point at MPC_XY_CRUISE (or the
  DO_CHANGE_SPEED speed), the altitude on its own axis (the shapes of navigator.py); reached
  within the acceptance radius (param2 > 0, else NAV_ACC_RAD) and NAV_MC_ALT_RAD; then the
  hold time (param1) there; MISSION_ITEM_REACHED at the reach, the next item current after
  the hold.
* NAV_LAND: to above the point, then PX4's land descent; reached (and the mission complete)
  when the land detector says landed; the commander disarms (COM_DISARM_LAND).
* NAV_RETURN_TO_LAUNCH: reached, then Return (AUTO_RTL).
* NAV_DELAY (MAVSDK's loiter time): Hold for param1 s.
* DO_CHANGE_SPEED (param2 > 0): the cruise speed from there; other commands without a
  position (camera, ROI …): reached at once, nothing flown.
* after the last item without LAND: Hold there (PX4: "mission finished, loitering").

Positions: lat/lon about the bridge's home with its flat projection (as its GPS), relative
altitude above home, AMSL about HOME_ALT_AMSL_M.
"""

from __future__ import annotations

import math

from companion.messages import TrajectoryPoint

from .navigator import XY_BRAKE_FRACTION
from .px4_defs import EARTH_RADIUS_M, HOME_ALT_AMSL_M, HOME_LAT_DEG, HOME_LON_DEG, M

_REL = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
_POS_CMDS = (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LAND,
             M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_DELAY)


class MissionNavigator:
    """PX4's navigator mission mode."""

    def _mission_uploaded(self) -> None:
        self._mnav = None           # a new (or cleared) mission: start again from its current item

    def _mission_jump_to(self, seq: int) -> None:
        self.set_mission_current(seq)
        self._mnav = None

    def _item_ned(self, it) -> tuple[float, float, float]:
        if isinstance(it.x, int):
            lat, lon = it.x * 1e-7, it.y * 1e-7
        else:
            lat, lon = float(it.x), float(it.y)
        if lat == 0.0 and lon == 0.0:
            n, e = self.sim.measurement.pos_ned_m[:2]
        else:
            n = math.radians(lat - HOME_LAT_DEG) * EARTH_RADIUS_M
            e = math.radians(lon - HOME_LON_DEG) * EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))
        d = self.home_ned[2] - it.z if it.frame in _REL else HOME_ALT_AMSL_M - it.z
        if not math.isfinite(d):            # no altitude: keep the current one
            d = self._ax_z.pos
        return n, e, d

    def _mission_ref(self, meas, dt: float) -> TrajectoryPoint | None:
        s = self.mis
        items = s.items[0]
        p = self.params
        if self._mnav is None or self._mnav.get("mode_t0") != self._mode_t0_us:
            self._mnav = {"mode_t0": self._mode_t0_us, "phase": None, "seq": None,
                          "speed": p["MPC_XY_CRUISE"], "takeoff_done": not self.landed}
        nav = self._mnav
        if not items or s.finished:
            return None if self.landed else TrajectoryPoint(t_s=meas.t_s, pos_ned_m=self._hold[:3], yaw_rad=self._hold[3])
        if not self.armed:
            return None
        s.started = True
        # items without a position: reached at once
        while s.current_seq < len(items) and items[s.current_seq].command not in _POS_CMDS \
                and items[s.current_seq].command != M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            it = items[s.current_seq]
            if it.command == M.MAV_CMD_DO_CHANGE_SPEED and math.isfinite(it.params[1]) and it.params[1] > 0 \
                    and it.params[0] in (0.0, 1.0):
                nav["speed"] = min(it.params[1], p["MPC_XY_VEL_MAX"])
            self.mission_item_reached(s.current_seq)
            self._mission_next()
        if s.current_seq >= len(items):
            return self._mission_finished(meas)
        it = items[s.current_seq]
        if it.command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self.mission_item_reached(s.current_seq)
            s.finished = True
            self._enter_mode("AUTO_RTL")
            return self._rtl_ref(meas, dt)
        if it.command == M.MAV_CMD_NAV_DELAY:      # wait where the vehicle is (MAVSDK's loiter time)
            if nav["seq"] != s.current_seq:
                nav["seq"], nav["delay_t0"] = s.current_seq, self.t_us
            if self.t_us - nav["delay_t0"] >= max(it.params[0], 0.0) * 1e6:
                self.mission_item_reached(s.current_seq)
                self._mission_next()
            return self._hold_ref(meas)
        n, e, d = self._item_ned(it)
        if nav["seq"] != s.current_seq:        # a new item: its legs start from the reference now
            nav["seq"] = s.current_seq
            nav["phase"] = "go"
            last = self._last_target.pos_ned_m if self._last_target is not None else meas.pos_ned_m
            nav["from"] = (last[0], last[1])
            nav["yaw"] = self._last_target.yaw_rad if self._last_target is not None else meas.euler_rad[2]
            self._ax_path.reset(0.0)
            if self._last_target is None:
                self._ax_z.reset(meas.pos_ned_m[2], 0.0 if self.landed else meas.vel_ned_m_s[2])
        if not nav["takeoff_done"]:
            alt = max(self.home_ned[2] - d, p["MIS_TAKEOFF_ALT"]) if it.command != M.MAV_CMD_NAV_TAKEOFF \
                else self.home_ned[2] - d
            target_d = self.home_ned[2] - alt
            ref = self._climb_ref(meas, dt, target_d, nav)
            if abs(meas.pos_ned_m[2] - target_d) <= p["NAV_MC_ALT_RAD"]:
                nav["takeoff_done"] = True
                nav["from"] = (ref.pos_ned_m[0], ref.pos_ned_m[1])
                if it.command == M.MAV_CMD_NAV_TAKEOFF:
                    self.mission_item_reached(s.current_seq)
                    self._mission_next()
            return ref
        if it.command == M.MAV_CMD_NAV_TAKEOFF:      # in the air already: reached
            self.mission_item_reached(s.current_seq)
            self._mission_next()
            return self._hold_ref(meas)
        if it.command == M.MAV_CMD_NAV_LAND:
            if nav["phase"] == "go":
                ref = self._line_ref(meas, dt, n, e, meas.pos_ned_m[2] if self._last_target is None
                                     else self._last_target.pos_ned_m[2], nav)
                if math.hypot(meas.pos_ned_m[0] - n, meas.pos_ned_m[1] - e) <= p["NAV_ACC_RAD"] \
                        and self._ax_path.vel == 0.0:
                    nav["phase"] = "land"
                    nav["land_ne"] = (n, e)
                return ref
            if self.landed:
                self.mission_item_reached(s.current_seq)
                s.finished = True
                return None
            ln, le = nav["land_ne"]
            return self._land_ref(meas, ln, le, nav["yaw"])
        # waypoint, loiter time (LOITER_UNLIM: hold there for good)
        acc = it.params[1] if it.command == M.MAV_CMD_NAV_WAYPOINT and it.params[1] > 0 else p["NAV_ACC_RAD"]
        ref = self._line_ref(meas, dt, n, e, d, nav)
        if nav["phase"] == "go":
            if math.hypot(meas.pos_ned_m[0] - n, meas.pos_ned_m[1] - e) <= acc \
                    and abs(meas.pos_ned_m[2] - d) <= p["NAV_MC_ALT_RAD"]:
                self.mission_item_reached(s.current_seq)
                nav["phase"] = "hold"
                nav["hold_t0"] = self.t_us
        elif nav["phase"] == "hold" and it.command != M.MAV_CMD_NAV_LOITER_UNLIM:
            hold = it.params[0] if math.isfinite(it.params[0]) else 0.0
            if self.t_us - nav["hold_t0"] >= max(hold, 0.0) * 1e6:
                self._mission_next()
        return ref

    def _mission_next(self) -> None:
        s = self.mis
        if s.current_seq + 1 < len(s.items[0]):
            self.set_mission_current(s.current_seq + 1)
        else:
            s.current_seq = len(s.items[0])       # past the end (not announced: PX4 keeps the last)

    def _mission_finished(self, meas) -> TrajectoryPoint | None:
        s = self.mis
        s.finished = True
        s.current_seq = len(s.items[0]) - 1
        self._enter_mode("AUTO_LOITER")          # PX4: mission finished → Hold
        self._user_mode("AUTO_LOITER")
        return None if self.landed else self._hold_ref(meas)

    def _hold_ref(self, meas) -> TrajectoryPoint:
        t = self._last_target
        if t is None:
            return TrajectoryPoint(t_s=meas.t_s, pos_ned_m=meas.pos_ned_m, yaw_rad=meas.euler_rad[2])
        return TrajectoryPoint(t_s=meas.t_s, pos_ned_m=t.pos_ned_m, yaw_rad=t.yaw_rad)

    def _climb_ref(self, meas, dt, target_d, nav) -> TrajectoryPoint:
        p = self.params
        fn, fe = nav["from"]
        v_up = min(p["MPC_TKO_SPEED"], p["MPC_Z_VEL_MAX_UP"])
        z, vz = self._ax_z.step(target_d, v_up, p["MPC_ACC_UP_MAX"], p["MPC_JERK_AUTO"], dt)
        return TrajectoryPoint(t_s=meas.t_s, pos_ned_m=(fn, fe, z), vel_ned_m_s=(0.0, 0.0, vz), yaw_rad=nav["yaw"])

    def _line_ref(self, meas, dt, n1, e1, d1, nav) -> TrajectoryPoint:
        """A straight line from where the item began to (n1, e1), the altitude on its own axis."""
        p = self.params
        n0, e0 = nav["from"]
        length = math.hypot(n1 - n0, e1 - e0)
        s_, v = self._ax_path.step(length, nav["speed"], p["MPC_ACC_HOR"], p["MPC_JERK_AUTO"], dt, XY_BRAKE_FRACTION)
        up = d1 < self._ax_z.pos
        z, vz = self._ax_z.step(d1, p["MPC_Z_VEL_MAX_UP"] if up else p["MPC_Z_VEL_MAX_DN"],
                                p["MPC_ACC_UP_MAX"] if up else p["MPC_ACC_DOWN_MAX"], p["MPC_JERK_AUTO"], dt)
        ux, uy = ((n1 - n0) / length, (e1 - e0) / length) if length > 1e-6 else (0.0, 0.0)
        if length > 1.0 and nav["phase"] == "go":
            nav["yaw"] = math.atan2(uy, ux)        # MPC_YAW_MODE 0: towards the waypoint
        a = self._ax_path.acc
        return TrajectoryPoint(t_s=meas.t_s, pos_ned_m=(n0 + ux * s_, e0 + uy * s_, z), vel_ned_m_s=(ux * v, uy * v, vz),
                               acc_ned_m_s2=(ux * a, uy * a, self._ax_z.acc), yaw_rad=nav["yaw"])

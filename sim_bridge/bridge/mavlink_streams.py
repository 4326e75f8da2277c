"""PX4's mavlink streams: the telemetry each link's profile and SET_MESSAGE_INTERVAL ask for,
built from the simulated vehicle.
"""

from __future__ import annotations

import math

from companion.frames import euler_to_quat, rotation_matrix
from companion.messages import (
    AttitudeTarget,
)

from .modes import custom_mode
from .px4_defs import (
    _SENSORS,
    ATT_ATTITUDE_IGNORE,
    ATT_PITCH_RATE_IGNORE,
    ATT_ROLL_RATE_IGNORE,
    EARTH_RADIUS_M,
    HOME_ALT_AMSL_M,
    HOME_LAT_DEG,
    HOME_LON_DEG,
    MAG_NED_GAUSS,
    NAN,
    M,
    StreamTable,
)


class MavlinkStreams:
    """PX4's mavlink streams."""

    def add_link(self, profile: str = "onboard") -> int:
        self.links.append(StreamTable(profile))
        return len(self.links) - 1

    # Telemetry -----------------------------------------------------------------------------------
    def send_telemetry(self, force_all: bool = False) -> None:
        now = self.t_us
        cache: dict[str, object] = {}
        for i, table in enumerate(self.links):
            nd = table.next_due
            for name, interval in table.intervals.items():
                if interval is None:
                    continue
                due = nd.get(name)
                if due is None:
                    due = nd[name] = now
                if now < due and not force_all:
                    continue
                nxt = due + interval
                nd[name] = nxt if nxt > now else now + interval
                msg = cache.get(name)
                if msg is None:
                    msg = cache[name] = self._build(name)
                if msg is not False:
                    self.emit(i, msg)

    def heartbeat(self):
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        if self.terminated:
            status = M.MAV_STATE_FLIGHT_TERMINATION
        elif self.battery.fraction < self.params["BAT_CRIT_THR"]:
            status = M.MAV_STATE_CRITICAL
        elif self.armed:
            status = M.MAV_STATE_ACTIVE
        else:
            status = M.MAV_STATE_STANDBY
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base,
                                           custom_mode(self.mode), status, 3)

    def _global(self, n: float, e: float, d: float) -> tuple[int, int, float]:
        lat = HOME_LAT_DEG + math.degrees(n / EARTH_RADIUS_M)
        lon = HOME_LON_DEG + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
        return int(round(lat * 1e7)), int(round(lon * 1e7)), HOME_ALT_AMSL_M - d

    def _build(self, name: str):
        """The message of stream ``name`` now, or False if its source has nothing new."""
        meas = self.sim.measurement
        t_ms = self.time_boot_ms
        t_us = self.t_us
        if name == "HEARTBEAT":
            return self.heartbeat()
        if name == "RC_CHANNELS":
            return self._rc_channels_message()
        if name == "ATTITUDE":
            r, p, y = meas.euler_rad
            g = meas.gyro_frd_rad_s
            return M.MAVLink_attitude_message(t_ms, r, p, y, g[0], g[1], g[2])
        if name == "ATTITUDE_QUATERNION":
            q = meas.quat if meas.quat is not None else euler_to_quat(*meas.euler_rad)
            g = meas.gyro_frd_rad_s
            return M.MAVLink_attitude_quaternion_message(t_ms, q[0], q[1], q[2], q[3], g[0], g[1], g[2],
                                                         [0.0, 0.0, 0.0, 0.0])
        if name == "HIGHRES_IMU":
            return self._highres_imu(meas, t_us)
        if name == "SCALED_IMU":
            a = meas.accel_frd_m_s2 or (0.0, 0.0, -9.80665)
            g = meas.gyro_frd_rad_s
            mg = self._mag_body()
            return M.MAVLink_scaled_imu_message(t_ms, *(int(round(v / 9.80665 * 1000)) for v in a),
                                                *(int(round(v * 1000)) for v in g),
                                                *(int(round(v * 1000)) for v in mg), 2500)
        if name == "LOCAL_POSITION_NED":
            pn, v = meas.pos_ned_m, meas.vel_ned_m_s
            return M.MAVLink_local_position_ned_message(t_ms, pn[0], pn[1], pn[2], v[0], v[1], v[2])
        if name == "ODOMETRY":
            return self._odometry(meas, t_us)
        if name == "GLOBAL_POSITION_INT":
            pn, v = meas.pos_ned_m, meas.vel_ned_m_s
            lat, lon, alt = self._global(*pn)
            hdg = int(round(math.degrees(meas.euler_rad[2]) % 360.0 * 100)) % 36000
            return M.MAVLink_global_position_int_message(
                t_ms, lat, lon, int(round(alt * 1000)), int(round((self.home_ned[2] - pn[2]) * 1000)),
                *(int(round(max(-32767, min(32767, x * 100)))) for x in v), hdg)
        if name == "GPS_RAW_INT":
            st = self.sim.state
            lat, lon, alt = self._global(*st.pos_ned_m)
            vn, ve, _ = st.vel_ned_m_s
            gs = math.hypot(vn, ve)
            cog = int(round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100)) % 36000 if gs > 0.2 else 65535
            return M.MAVLink_gps_raw_int_message(t_us, M.GPS_FIX_TYPE_3D_FIX, lat, lon, int(round(alt * 1000)),
                                                 80, 120, int(round(gs * 100)), cog, 12,
                                                 int(round((alt + 47.0) * 1000)), 500, 800, 100, 0, 0)
        if name == "EXTENDED_SYS_STATE":
            return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, self.landed_state())
        if name == "SYS_STATUS":
            return self._sys_status()
        if name == "BATTERY_STATUS":
            return self._battery_status()
        if name == "HOME_POSITION":
            hn, he, hd = self.home_ned
            lat, lon, alt = self._global(hn, he, hd)
            q = euler_to_quat(0.0, 0.0, self.home_yaw)
            return M.MAVLink_home_position_message(lat, lon, int(round(alt * 1000)), hn, he, hd, list(q),
                                                   0.0, 0.0, 0.0, t_us)
        if name == "TIMESYNC":
            return M.MAVLink_timesync_message(0, t_us * 1000)
        if name == "ALTITUDE":
            d = meas.pos_ned_m[2]
            amsl = HOME_ALT_AMSL_M - d
            rel = self.home_ned[2] - d
            return M.MAVLink_altitude_message(t_us, amsl, amsl, -d, rel, NAN, rel)
        if name == "ATTITUDE_TARGET":
            sp = self.flown_setpoint
            if sp is None:
                return False
            inner = self.sim.inner
            if isinstance(sp, AttitudeTarget):
                q, mask = sp.q, ATT_ROLL_RATE_IGNORE | ATT_PITCH_RATE_IGNORE
            else:
                q, mask = (1.0, 0.0, 0.0, 0.0), ATT_ATTITUDE_IGNORE
            r = inner.rates_sp
            return M.MAVLink_attitude_target_message(t_ms, mask, list(q), r[0], r[1], r[2], inner.thrust_norm)
        if name == "POSITION_TARGET_LOCAL_NED":
            ref = self._last_target
            if ref is None or not self.armed:
                return False
            pn, v, a = ref.pos_ned_m, ref.vel_ned_m_s, ref.acc_ned_m_s2
            return M.MAVLink_position_target_local_ned_message(t_ms, M.MAV_FRAME_LOCAL_NED, 0, pn[0], pn[1], pn[2],
                                                               v[0], v[1], v[2], a[0], a[1], a[2], ref.yaw_rad,
                                                               ref.yaw_rate_rad_s)
        if name == "SERVO_OUTPUT_RAW":
            u = self.sim.cycle_motor_commands if self.armed else (0.0, 0.0, 0.0, 0.0)
            pwm = [int(round(1000 + 1000 * x)) if self.armed else 900 for x in u]
            return M.MAVLink_servo_output_raw_message(t_us & 0xFFFFFFFF, 0, *pwm, 0, 0, 0, 0)
        if name == "VFR_HUD":
            v = meas.vel_ned_m_s
            gs = math.hypot(v[0], v[1])
            w = self.sim.wind_ned_m_s
            air = math.sqrt((v[0] - w[0]) ** 2 + (v[1] - w[1]) ** 2 + (v[2] - w[2]) ** 2)
            hdg = int(round(math.degrees(meas.euler_rad[2]) % 360.0)) % 360
            thr = int(round(100 * self.sim.inner.thrust_norm)) if self.armed else 0
            return M.MAVLink_vfr_hud_message(air, gs, hdg, thr, HOME_ALT_AMSL_M - meas.pos_ned_m[2], -v[2])
        if name == "ESTIMATOR_STATUS":
            flags = (M.ESTIMATOR_ATTITUDE | M.ESTIMATOR_VELOCITY_HORIZ | M.ESTIMATOR_VELOCITY_VERT
                     | M.ESTIMATOR_POS_HORIZ_REL | M.ESTIMATOR_POS_HORIZ_ABS | M.ESTIMATOR_POS_VERT_ABS
                     | M.ESTIMATOR_PRED_POS_HORIZ_REL | M.ESTIMATOR_PRED_POS_HORIZ_ABS)
            return M.MAVLink_estimator_status_message(t_us, flags, 0.05, 0.05, 0.05, 0.05, 0.0, 0.0, 0.5, 0.8)
        if name == "SYSTEM_TIME":
            unix = (self.boot_unix_us or 0) + t_us
            return M.MAVLink_system_time_message(unix, t_ms & 0xFFFFFFFF)
        raise KeyError(name)

    def _mag_body(self):
        st = self.sim.state
        R = rotation_matrix(*st.euler_rad)
        m = MAG_NED_GAUSS
        return tuple(R[0][i] * m[0] + R[1][i] * m[1] + R[2][i] * m[2] for i in range(3))

    def _highres_imu(self, meas, t_us):
        a = meas.accel_frd_m_s2 or (0.0, 0.0, -9.80665)
        g = meas.gyro_frd_rad_s
        mg = self._mag_body()
        alt = HOME_ALT_AMSL_M - meas.pos_ned_m[2]
        press = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
        return M.MAVLink_highres_imu_message(t_us, a[0], a[1], a[2], g[0], g[1], g[2], mg[0], mg[1], mg[2],
                                             press, 0.0, alt, 25.0, 0x1BFF, 0)

    def _odometry(self, meas, t_us):
        q = meas.quat if meas.quat is not None else euler_to_quat(*meas.euler_rad)
        R = rotation_matrix(*meas.euler_rad)
        v = meas.vel_ned_m_s
        vb = tuple(R[0][i] * v[0] + R[1][i] * v[1] + R[2][i] * v[2] for i in range(3))
        g = meas.gyro_frd_rad_s
        pn = meas.pos_ned_m
        cov = [NAN] + [0.0] * 20
        return M.MAVLink_odometry_message(t_us, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD, pn[0], pn[1], pn[2],
                                          list(q), vb[0], vb[1], vb[2], g[0], g[1], g[2], cov, list(cov), 0,
                                          M.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)

    def _sys_status(self):
        health = _SENSORS
        if self.arm_check() is not None and not self.armed:
            health &= ~M.MAV_SYS_STATUS_PREARM_CHECK
        if self.battery.fraction < self.params["BAT_LOW_THR"]:
            health &= ~M.MAV_SYS_STATUS_SENSOR_BATTERY
        b = self.battery
        return M.MAVLink_sys_status_message(_SENSORS, _SENSORS, health, 150, int(round(b.voltage_v * 1000)),
                                            int(round(b.current_a * 100)), int(round(100 * b.fraction)),
                                            0, 0, 0, 0, 0, 0, 0, 0, 0)

    def _battery_status(self):
        b = self.battery
        n = b.cells
        cell_mv = int(round(b.voltage_v / n * 1000))
        volts = [cell_mv] * min(n, 10) + [65535] * (10 - min(n, 10))
        f = b.fraction
        p = self.params
        if f < p["BAT_EMERGEN_THR"]:
            charge = M.MAV_BATTERY_CHARGE_STATE_EMERGENCY
        elif f < p["BAT_CRIT_THR"]:
            charge = M.MAV_BATTERY_CHARGE_STATE_CRITICAL
        elif f < p["BAT_LOW_THR"]:
            charge = M.MAV_BATTERY_CHARGE_STATE_LOW
        else:
            charge = M.MAV_BATTERY_CHARGE_STATE_OK
        return M.MAVLink_battery_status_message(0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767,
                                                volts, int(round(b.current_a * 100)), int(round(b.consumed_mah)),
                                                -1, int(round(100 * f)), b.time_remaining_s(), charge,
                                                [0, 0, 0, 0], 0, 0)

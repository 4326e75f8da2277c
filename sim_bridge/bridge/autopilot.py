"""EmulatedPx4: the synchronous core of the bridge — what a PX4 Pixhawk does with MAVLink.

It owns a :class:`sim_bridge.simulation.SimulatedVehicle` (plant, wind, sensors, PX4 inner
loops — the same object the in-process runner steps) and, per control period
(:meth:`EmulatedPx4.tick`), decides the setpoint to fly (OFFBOARD: the client's; PX4's own
modes: the PX4-like position controller of companion.control.cascaded_pid), advances the
vehicle, runs the commander (land detector, auto-disarm, offboard-loss failsafe, battery)
and emits the telemetry due. Incoming messages go to :meth:`EmulatedPx4.handle`.

It knows nothing of sockets or asyncio: messages go out through ``self.emit(link_index or
None, msg)``, which the server (sim_bridge.bridge.server) connects to its links. Time is
the vehicle clock only (``t_us``: control periods × period), so the same message sequence
gives the same flight whatever the wall clock does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink2

from companion.frames import euler_to_quat, rotation_matrix
from companion.messages import ActuatorTarget, AttitudeTarget, Measurement, RatesTarget, Setpoint, TrajectoryPoint

from ..params import (
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    ParamError,
    ParamStore,
    decode_wire,
    encode_wire,
)
from .battery import Battery
from .modes import DISPLAY, FLOWN, OFFBOARD_LOSS_ACTIONS, custom_mode, mode_from_command
from .navigator import XY_BRAKE_FRACTION, SmoothAxis, land_speed_m_s, rtl_return_alt_m, takeoff_up_speed_limit_m_s

M = mavlink2
NAN = float("nan")
FORCE_MAGIC = 21196
# PX4 SITL's default home (Zurich, the one every PX4 user has seen in QGC)
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_AMSL_M = 47.397742, 8.545594, 488.0
EARTH_RADIUS_M = 6371000.0
# Earth's field at the home location (NED, gauss), for HIGHRES_IMU's magnetometer
MAG_NED_GAUSS = (0.2102, 0.0146, 0.4283)
#: flight_custom_version in AUTOPILOT_VERSION: how a client tells the bridge from stock PX4
#: (e.g. that it takes SET_ACTUATOR_CONTROL_TARGET, which stock PX4 >= 1.14 does not)
BRIDGE_CUSTOM_VERSION = b"simbrdg1"
#: middleware_custom_version in AUTOPILOT_VERSION while the bridge runs in lockstep: the
#: whole instant's telemetry comes in one burst and time waits for the answer, so a client
#: may wait for all of it instead of flying on a partial instant after a stall
LOCKSTEP_CUSTOM_VERSION = b"lockstep"
PX4_VERSION = (1, 15, 0)
FIRMWARE_VERSION_TYPE_OFFICIAL = 255

# SET_ATTITUDE_TARGET type_mask bits
ATT_ROLL_RATE_IGNORE, ATT_PITCH_RATE_IGNORE, ATT_YAW_RATE_IGNORE = 1, 2, 4
ATT_THRUST_BODY_SET, ATT_THROTTLE_IGNORE, ATT_ATTITUDE_IGNORE = 32, 64, 128
# SET_POSITION_TARGET_LOCAL_NED type_mask bits
POS_IGNORE = 1 | 2 | 4
VEL_IGNORE = 8 | 16 | 32
ACC_IGNORE = 64 | 128 | 256
YAW_IGNORE, YAW_RATE_IGNORE = 1024, 2048
# Limits beyond which a setpoint is refused (not clipped): no vehicle can mean them
MAX_RATE_RAD_S = 20.0
MAX_POS_M = 10000.0
MAX_VEL_M_S = 30.0

# PX4's MAVLink profiles (v1.15 mavlink_main.cpp): stream → Hz
ONBOARD_PROFILE = {
    "ATTITUDE": 100.0, "ATTITUDE_QUATERNION": 50.0, "HIGHRES_IMU": 50.0, "GLOBAL_POSITION_INT": 50.0,
    "LOCAL_POSITION_NED": 30.0, "ODOMETRY": 30.0, "TIMESYNC": 10.0, "ALTITUDE": 10.0,
    "ATTITUDE_TARGET": 10.0, "POSITION_TARGET_LOCAL_NED": 10.0, "SERVO_OUTPUT_RAW": 10.0, "VFR_HUD": 10.0,
    "EXTENDED_SYS_STATE": 5.0, "SYS_STATUS": 5.0, "GPS_RAW_INT": 5.0, "ESTIMATOR_STATUS": 1.0,
    "SYSTEM_TIME": 1.0, "HEARTBEAT": 1.0, "BATTERY_STATUS": 0.5, "HOME_POSITION": 0.5,
}
NORMAL_PROFILE = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0, "ATTITUDE": 15.0, "ATTITUDE_TARGET": 2.0,
    "BATTERY_STATUS": 0.5, "ESTIMATOR_STATUS": 0.5, "GLOBAL_POSITION_INT": 5.0, "GPS_RAW_INT": 1.0,
    "HOME_POSITION": 0.5, "LOCAL_POSITION_NED": 1.0, "POSITION_TARGET_LOCAL_NED": 1.5, "SERVO_OUTPUT_RAW": 1.0,
    "VFR_HUD": 4.0, "ALTITUDE": 1.0, "SYSTEM_TIME": 1.0, "TIMESYNC": 10.0,
}
PROFILES = {"onboard": ONBOARD_PROFILE, "normal": NORMAL_PROFILE}

STREAM_IDS = {
    "HEARTBEAT": M.MAVLINK_MSG_ID_HEARTBEAT, "SYS_STATUS": M.MAVLINK_MSG_ID_SYS_STATUS,
    "SYSTEM_TIME": M.MAVLINK_MSG_ID_SYSTEM_TIME, "GPS_RAW_INT": M.MAVLINK_MSG_ID_GPS_RAW_INT,
    "SCALED_IMU": M.MAVLINK_MSG_ID_SCALED_IMU,
    "ATTITUDE": M.MAVLINK_MSG_ID_ATTITUDE, "ATTITUDE_QUATERNION": M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "LOCAL_POSITION_NED": M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "GLOBAL_POSITION_INT": M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "SERVO_OUTPUT_RAW": M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, "VFR_HUD": M.MAVLINK_MSG_ID_VFR_HUD,
    "ATTITUDE_TARGET": M.MAVLINK_MSG_ID_ATTITUDE_TARGET,
    "POSITION_TARGET_LOCAL_NED": M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    "HIGHRES_IMU": M.MAVLINK_MSG_ID_HIGHRES_IMU, "TIMESYNC": M.MAVLINK_MSG_ID_TIMESYNC,
    "ALTITUDE": M.MAVLINK_MSG_ID_ALTITUDE, "BATTERY_STATUS": M.MAVLINK_MSG_ID_BATTERY_STATUS,
    "ESTIMATOR_STATUS": M.MAVLINK_MSG_ID_ESTIMATOR_STATUS, "HOME_POSITION": M.MAVLINK_MSG_ID_HOME_POSITION,
    "EXTENDED_SYS_STATE": M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, "ODOMETRY": M.MAVLINK_MSG_ID_ODOMETRY,
}
STREAM_NAMES = {v: k for k, v in STREAM_IDS.items()}
_SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
            | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
            | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY | M.MAV_SYS_STATUS_PREARM_CHECK)
_POSITION_MODES = frozenset({"ALTCTL", "POSCTL", "AUTO_TAKEOFF", "AUTO_LOITER", "AUTO_RTL", "AUTO_LAND"})


@dataclass
class StreamTable:
    """One link's stream intervals (µs; None = off) on the vehicle clock."""

    profile: str
    intervals: dict[str, int | None] = field(default_factory=dict)
    next_due: dict[str, int] = field(default_factory=dict)

    def __post_init__(self):
        self.defaults = {k: int(round(1e6 / hz)) for k, hz in PROFILES[self.profile].items()}
        self.intervals = dict(self.defaults)

    def set_interval(self, name: str, interval_us: float, now_us: int) -> None:
        if interval_us < 0:
            self.intervals[name] = None
        elif interval_us == 0:
            self.intervals[name] = self.defaults.get(name)
        else:
            self.intervals[name] = max(1, int(interval_us))
        iv = self.intervals[name]
        # On the vehicle clock's own grid of the interval (the first one at the next multiple
        # after the request, so the rate is right from the start): when a stream comes does
        # not depend on when it was asked for, so a lockstep flight whose client connected a
        # step earlier or later sees the same messages at the same instants. (PX4 phases a
        # stream from its first send; nothing relies on the phase.)
        self.next_due[name] = (now_us // iv + 1) * iv if iv else now_us


@dataclass
class PositionTarget:
    pos_ned_m: tuple | None
    vel_ned_m_s: tuple
    acc_ned_m_s2: tuple
    yaw_rad: float | None
    yaw_rate_rad_s: float


@dataclass
class Counters:
    setpoints_accepted: int = 0
    setpoints_flown: int = 0         # ticks whose setpoint came from the client
    setpoints_rejected: int = 0      # non-finite, out of range, unusable type_mask
    setpoints_ignored: int = 0       # MAV_FWDEXTSP = 0, other target component
    commands: int = 0
    commands_unsupported: int = 0
    commands_other_component: int = 0
    commands_bad_params: int = 0
    params_set: int = 0
    params_refused: int = 0
    heartbeats_rx: int = 0
    messages_rx: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


def _finite(*xs) -> bool:
    try:
        return all(math.isfinite(x) for x in xs)
    except TypeError:
        return False


class EmulatedPx4:
    """PX4 in front of a SimulatedVehicle. ``emit(link_index | None, msg)`` sends."""

    def __init__(self, sim, params: ParamStore, *, sysid: int = 1, compid: int = 1,
                 start_in_offboard: bool = False, battery_start_fraction: float = 1.0,
                 recorder=None):
        self.sim = sim
        self.params = params
        self.sysid = sysid
        self.compid = compid
        #: set by the server in lockstep; AUTOPILOT_VERSION says so (middleware_custom_version)
        self.lockstep = False
        self.emit: Callable[[int | None, object], None] = lambda link, msg: None
        #: called with (key | None, initial_timestamp) on an accepted SETUP_SIGNING
        self.on_signing_key: Callable[[bytes | None, int], None] = lambda key, ts: None
        self.links: list[StreamTable] = []
        self.period_us = int(round(1e6 * sim.control_dt_s))
        self.cycles = 0
        self.counters = Counters()
        self.recorder = recorder
        self.battery = Battery(params, battery_start_fraction)
        self.boot_unix_us = None    # set by the server (wall clock at start) for SYSTEM_TIME
        self.position = sim.inner.position   # PX4's position controller, shared with the inner loops
        params.on_change.append(self._param_changed)
        self._param_changed("MPC_THR_HOVER", params["MPC_THR_HOVER"])

        st = sim.state
        self.home_ned = tuple(st.pos_ned_m)
        self.home_yaw = st.euler_rad[2]
        self.armed = False
        self.mode = "AUTO_LOITER"
        self.terminated = False
        self.landed = st.on_ground
        self._ground_since_us = 0 if st.on_ground else None
        self._landed_since_us = 0
        self._armed_at_us = 0
        self._took_off = False
        # offboard
        self.ob_setpoint: Setpoint | PositionTarget | None = None
        self.ob_last_us: int | None = None
        self.ob_kind: str | None = None
        self._last_thrust = 0.0
        # PX4 mode references
        self._hold = (*st.pos_ned_m, st.euler_rad[2])   # (n, e, d, yaw) of the mode's reference
        self._mode_phase = None
        self._mode_t0_us = 0
        self._pos_ctl_active = False
        self._last_target: TrajectoryPoint | None = None
        self.flown_setpoint: Setpoint | None = None
        self._battery_warned = 0
        self._takeoff_req: float | None = None
        # the auto modes' references (PX4's trajectory shapes, navigator.py)
        self._ax_z = SmoothAxis(st.pos_ned_m[2])
        self._ax_path = SmoothAxis(0.0)
        self._tko_ramp_t0_us: int | None = None
        self._goto: tuple | None = None      # DO_REPOSITION in Hold: (from n, e, to n, e, d, yaw, speed)
        if start_in_offboard:
            # As if the companion had already armed and switched to OFFBOARD at t = 0 (for
            # lockstep comparisons with the in-process runner): not a PX4 behaviour.
            self.armed = True
            self.mode = "OFFBOARD"
            self.ob_last_us = 0
            self._took_off = not self.landed

    # ----------------------------------------------------------------------------------
    @property
    def t_us(self) -> int:
        return self.cycles * self.period_us

    @property
    def time_boot_ms(self) -> int:
        return self.t_us // 1000

    def add_link(self, profile: str = "onboard") -> int:
        self.links.append(StreamTable(profile))
        return len(self.links) - 1

    def _param_changed(self, name: str, value) -> None:
        if name == "MPC_THR_HOVER":
            self.position.hover_thrust = float(value)
            self.sim.inner.hover_thrust = float(value)

    # Outgoing helpers --------------------------------------------------------------------
    def statustext(self, text: str, severity: int = M.MAV_SEVERITY_INFO) -> None:
        """STATUSTEXT to every link, chunked as MAVLink 2 does for > 50 characters."""
        data = text.encode("utf-8")[:50 * 20]
        if len(data) <= 50:
            self.emit(None, M.MAVLink_statustext_message(severity, data, 0, 0))
            return
        self._text_id = (getattr(self, "_text_id", 0) % 65535) + 1
        for seq, i in enumerate(range(0, len(data), 50)):
            self.emit(None, M.MAVLink_statustext_message(severity, data[i:i + 50], self._text_id, seq))
        if len(data) % 50 == 0:
            self.emit(None, M.MAVLink_statustext_message(severity, b"", self._text_id, seq + 1))

    def _ack(self, link: int, msg, command: int, result: int) -> None:
        self.emit(link, M.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(),
                                                      msg.get_srcComponent()))

    # Incoming ------------------------------------------------------------------------------
    def handle(self, link: int, msg) -> str | None:
        """Process one received message. Returns "setpoint" for an accepted setpoint and
        "heartbeat" for a HEARTBEAT (the server's lockstep clock), else None."""
        self.counters.messages_rx += 1
        t = msg.get_type()
        h = self._handlers.get(t)
        if h is None:
            return None
        return h(self, link, msg)

    def _targets_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.sysid) and tc in (0, self.compid)

    def _on_heartbeat(self, link, msg):
        self.counters.heartbeats_rx += 1
        return "heartbeat"

    # Setpoints -----------------------------------------------------------------------------
    def _setpoint_gate(self, msg) -> bool:
        if not self._targets_us(msg) or not self.params["MAV_FWDEXTSP"]:
            self.counters.setpoints_ignored += 1
            return False
        return True

    def _accept_setpoint(self, sp, kind: str) -> str:
        self.ob_setpoint = sp
        self.ob_kind = kind
        self.ob_last_us = self.t_us
        self.counters.setpoints_accepted += 1
        return "setpoint"

    def _reject(self) -> None:
        self.counters.setpoints_rejected += 1
        return None

    def _on_set_attitude_target(self, link, msg):
        if not self._setpoint_gate(msg):
            return None
        tm = msg.type_mask
        q = tuple(msg.q)
        rr, pr, yr = msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate
        thrust_body = getattr(msg, "thrust_body", None) or (0.0, 0.0, 0.0)   # MAVLink 2 extension
        if not _finite(*q, rr, pr, yr, msg.thrust, *thrust_body):
            return self._reject()
        if not tm & ATT_THROTTLE_IGNORE:
            thrust = msg.thrust
        elif tm & ATT_THRUST_BODY_SET and not tm & ATT_ATTITUDE_IGNORE:
            thrust = -thrust_body[2]
        else:
            thrust = self._last_thrust     # PX4 keeps the previous thrust
        if not 0.0 <= thrust <= 1.0:
            return self._reject()
        if not tm & ATT_ATTITUDE_IGNORE:
            n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
            if not 0.9 <= n <= 1.1:
                return self._reject()
            yaw_ff = 0.0 if tm & ATT_YAW_RATE_IGNORE else yr
            if abs(yaw_ff) > MAX_RATE_RAD_S:
                return self._reject()
            sp = AttitudeTarget(q=q, thrust_norm=thrust, yaw_rate_ff_rad_s=yaw_ff)
            kind = "attitude"
        elif not tm & ATT_ROLL_RATE_IGNORE and not tm & ATT_PITCH_RATE_IGNORE:
            rates = (rr, pr, 0.0 if tm & ATT_YAW_RATE_IGNORE else yr)
            if max(abs(r) for r in rates) > MAX_RATE_RAD_S:
                return self._reject()
            sp = RatesTarget(rates_frd_rad_s=rates, thrust_norm=thrust)
            kind = "rates"
        else:
            return self._reject()      # neither attitude nor body rates: PX4 ignores it
        self._last_thrust = thrust
        return self._accept_setpoint(sp, kind)

    def _on_set_actuator_control_target(self, link, msg):
        if not self._setpoint_gate(msg):
            return None
        if msg.group_mlx != 0:
            return self._reject()
        c = msg.controls
        if not _finite(c[0], c[1], c[2], c[3]):
            return self._reject()
        if max(abs(c[0]), abs(c[1]), abs(c[2])) > 1.0 or not 0.0 <= c[3] <= 1.0:
            return self._reject()
        return self._accept_setpoint(ActuatorTarget(torque_norm=(c[0], c[1], c[2]), thrust_norm=c[3]), "actuators")

    def _on_set_position_target_local_ned(self, link, msg):
        if not self._setpoint_gate(msg):
            return None
        if msg.coordinate_frame != M.MAV_FRAME_LOCAL_NED:
            return self._reject()
        tm = msg.type_mask
        pos = None if tm & POS_IGNORE == POS_IGNORE else (msg.x, msg.y, msg.z)
        vel = (0.0, 0.0, 0.0) if tm & VEL_IGNORE == VEL_IGNORE else (msg.vx, msg.vy, msg.vz)
        acc = (0.0, 0.0, 0.0) if tm & ACC_IGNORE == ACC_IGNORE else (msg.afx, msg.afy, msg.afz)
        if pos is None and tm & VEL_IGNORE == VEL_IGNORE:
            return self._reject()      # no position, no velocity: nothing to fly
        if (pos is not None and tm & POS_IGNORE) or (tm & VEL_IGNORE and tm & VEL_IGNORE != VEL_IGNORE):
            return self._reject()      # partial axes: not supported by the bridge
        nums = list(vel) + list(acc) + ([] if pos is None else list(pos))
        yaw = None if tm & YAW_IGNORE else msg.yaw
        yaw_rate = 0.0 if tm & YAW_RATE_IGNORE else msg.yaw_rate
        if not _finite(*nums, yaw if yaw is not None else 0.0, yaw_rate):
            return self._reject()
        if (pos is not None and max(abs(v) for v in pos) > MAX_POS_M) or max(abs(v) for v in vel) > MAX_VEL_M_S \
                or max(abs(v) for v in acc) > 50.0 or abs(yaw_rate) > MAX_RATE_RAD_S:
            return self._reject()
        return self._accept_setpoint(PositionTarget(pos, vel, acc, yaw, yaw_rate), "position")

    # Commands ------------------------------------------------------------------------------
    def _on_command_long(self, link, msg):
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        return self._command(link, msg, msg.command, p)

    def _on_command_int(self, link, msg):
        # x, y are degE7 (lat/lon) for the NAV commands; 0/0 and INT32_MAX mean "not set" (NaN).
        # z is AMSL in MAV_FRAME_GLOBAL(_INT), above home in the relative-altitude frames.
        unset = (msg.x == 0 and msg.y == 0) or msg.x == 0x7FFFFFFF or msg.y == 0x7FFFFFFF
        lat = NAN if unset else msg.x * 1e-7
        lon = NAN if unset else msg.y * 1e-7
        z = msg.z
        if msg.frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT) and _finite(z):
            z = z + HOME_ALT_AMSL_M - self.home_ned[2]
        p = (msg.param1, msg.param2, msg.param3, msg.param4, lat, lon, z)
        return self._command(link, msg, msg.command, p)

    def _command(self, link, msg, cmd, p):
        if not self._targets_us(msg):
            self.counters.commands_other_component += 1
            return None
        self.counters.commands += 1
        fn = self._commands.get(cmd)
        if fn is None:
            self.counters.commands_unsupported += 1
            self._ack(link, msg, cmd, M.MAV_RESULT_UNSUPPORTED)
            return None
        try:
            result = fn(self, link, msg, p)
        except (ValueError, TypeError, OverflowError):
            # a NaN or out-of-range parameter where a number is needed: refuse, keep going
            self.counters.commands_bad_params += 1
            result = M.MAV_RESULT_DENIED
        if result is not None:
            self._ack(link, msg, cmd, result)
        return None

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
        return M.MAV_RESULT_ACCEPTED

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
        return M.MAV_RESULT_ACCEPTED

    def _cmd_land(self, link, msg, p):
        self._enter_mode("AUTO_LAND")
        return M.MAV_RESULT_ACCEPTED

    def _cmd_rtl(self, link, msg, p):
        self._enter_mode("AUTO_RTL")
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

    def _cmd_set_message_interval(self, link, msg, p):
        name = STREAM_NAMES.get(int(p[0]))
        if name is None or not _finite(p[1]):
            self.statustext(f"Stream for message {int(p[0])} not available", M.MAV_SEVERITY_WARNING)
            return M.MAV_RESULT_DENIED
        self.links[link].set_interval(name, p[1], self.t_us)
        return M.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, link, msg, p):
        mid = int(p[0])
        if mid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            out = self._autopilot_version()
        elif mid in STREAM_NAMES:
            out = self._build(STREAM_NAMES[mid])
        else:
            return M.MAV_RESULT_DENIED
        self._ack(link, msg, M.MAV_CMD_REQUEST_MESSAGE, M.MAV_RESULT_ACCEPTED)
        if out is not None:
            self.emit(link, out)
        return None

    def _cmd_request_autopilot_capabilities(self, link, msg, p):
        self._ack(link, msg, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, M.MAV_RESULT_ACCEPTED)
        self.emit(link, self._autopilot_version())
        return None

    def _cmd_get_home(self, link, msg, p):
        self._ack(link, msg, M.MAV_CMD_GET_HOME_POSITION, M.MAV_RESULT_ACCEPTED)
        self.emit(link, self._build("HOME_POSITION"))
        return None

    def _cmd_flight_termination(self, link, msg, p):
        if p[0] >= 0.5:
            self.terminated = True
            self.armed = False
            self.statustext("Flight termination active: motors off", M.MAV_SEVERITY_EMERGENCY)
        return M.MAV_RESULT_ACCEPTED

    def _autopilot_version(self):
        major, minor, patch = PX4_VERSION
        ver = (major << 24) | (minor << 16) | (patch << 8) | FIRMWARE_VERSION_TYPE_OFFICIAL
        caps = (M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
        return M.MAVLink_autopilot_version_message(
            caps, ver, ver, 0, 0, list(BRIDGE_CUSTOM_VERSION),
            list(LOCKSTEP_CUSTOM_VERSION) if self.lockstep else [0] * 8, [0] * 8, 0, 0, 0x5349_4D42_5249_4447,
            [0] * 18)

    # Signing ---------------------------------------------------------------------------------
    def _on_setup_signing(self, link, msg):
        """PX4's rule: refused while armed; the link layer already dropped it unless it is the
        first key (links unsigned) or signed with the current key. All-zero key = off."""
        if not self._targets_us(msg):
            return None
        if self.armed:
            self.statustext("SETUP_SIGNING rejected: vehicle armed", M.MAV_SEVERITY_WARNING)
            return None
        key = bytes(msg.secret_key)
        if len(key) != 32:
            return None
        self.on_signing_key(key if any(key) else None, int(msg.initial_timestamp))
        self.statustext("MAVLink signing " + ("key set" if any(key) else "disabled"), M.MAV_SEVERITY_INFO)
        return None

    # TIMESYNC / PING -------------------------------------------------------------------------
    def _on_timesync(self, link, msg):
        if msg.tc1 == 0:   # a request: answer with our clock, in ns (PX4)
            self.emit(link, M.MAVLink_timesync_message(self.t_us * 1000, msg.ts1))
        return None

    def _on_ping(self, link, msg):
        if msg.target_system == 0 and msg.target_component == 0:
            self.emit(link, M.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                   msg.get_srcComponent()))
        return None

    def _on_mission_request_list(self, link, msg):
        # No missions in the bridge: an empty plan, so a ground station does not time out.
        if self._targets_us(msg):
            self.emit(link, M.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                           getattr(msg, "mission_type", 0)))
        return None

    # Parameters --------------------------------------------------------------------------------
    def _param_value(self, index: int):
        d, v = self.params.entry(index)
        return M.MAVLink_param_value_message(d.name.encode(), encode_wire(v, d.type), d.type,
                                             len(self.params), index)

    def _on_param_request_list(self, link, msg):
        if self._targets_us(msg):
            for i in range(len(self.params)):
                self.emit(link, self._param_value(i))
        return None

    def _on_param_request_read(self, link, msg):
        if not self._targets_us(msg):
            return None
        if msg.param_index >= 0:
            if msg.param_index < len(self.params):
                self.emit(link, self._param_value(msg.param_index))
            return None
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
        i = self.params.index(name)
        if i is not None:     # unknown names get no answer, as PX4
            self.emit(link, self._param_value(i))
        return None

    def _on_param_set(self, link, msg):
        if not self._targets_us(msg):
            return None
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
        i = self.params.index(name)
        if i is None:
            self.counters.params_refused += 1
            self.statustext(f"[pm] unknown param: {name}", M.MAV_SEVERITY_WARNING)
            return None
        d = self.params.defs[i]
        if msg.param_type != d.type:
            # PX4 v1.15 drops a PARAM_SET whose type is not the parameter's: no PARAM_VALUE
            # (measured, tests/test_px4_differential.py); the bridge also says why
            self.counters.params_refused += 1
            self.statustext(f"[pm] {name} is {'INT32' if d.type == MAV_PARAM_TYPE_INT32 else 'REAL32'}, "
                            f"got type {msg.param_type}", M.MAV_SEVERITY_WARNING)
            return None
        try:
            value = decode_wire(msg.param_value, msg.param_type)
            self.params.set(name, value, msg.param_type)
            self.counters.params_set += 1
        except ParamError as exc:
            self.counters.params_refused += 1
            self.statustext(f"[pm] {exc}", M.MAV_SEVERITY_WARNING)
            self.emit(link, self._param_value(i))   # the unchanged value says "not set"
            return None
        self.emit(None, self._param_value(i))       # PX4 announces a change on every link
        return None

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

    def _position_ref(self, meas: Measurement) -> TrajectoryPoint | None:
        """The reference PX4's position controller tracks in the current mode (None: idle)."""
        dt = self.period_us * 1e-6
        hn, he, hd, hyaw = self._hold
        mode = self.mode
        p = self.params
        if mode == "AUTO_TAKEOFF":
            return self._takeoff_ref(meas, dt)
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

    # The control period -------------------------------------------------------------------------
    def tick(self) -> None:
        """Advance one control period: fly, then commander, then the telemetry due."""
        sim = self.sim
        state = sim.state
        meas = sim.measurement
        sp = self._flight_setpoint()
        self.flown_setpoint = sp
        wind_k = sim.wind_ned_m_s
        rec = self.recorder
        wrench_k = rec.wrench_now(sim) if rec is not None else None
        state_next, _ = sim.advance(sp)
        self.cycles += 1
        if rec is not None:
            rec.record(self, state, meas, sp, wind_k, wrench_k)
        self._commander(state_next)
        self.send_telemetry()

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
                        self._disarm("Disarmed by landing")
                        if self.mode == "AUTO_RTL":
                            self._enter_mode("AUTO_LOITER")   # PX4: Return completed → Hold
                else:
                    dp = p["COM_DISARM_PRFLT"]
                    if dp > 0 and now - self._armed_at_us >= dp * 1e6:
                        self._disarm("Disarmed by auto preflight disarming")
            if self.armed and self.mode == "OFFBOARD" and not self._offboard_fresh():
                self._offboard_lost()
        self.battery.update(self.period_us * 1e-6, self._rotor_thrusts(st), self.armed)
        self._battery_checks()

    def _rotor_thrusts(self, st):
        b = self.sim.plant_params.thrust_coeff_n_s2
        return [b * w * w for w in st.rotor_speeds_rad_s]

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

    def landed_state(self) -> int:
        if self.landed:
            return M.MAV_LANDED_STATE_ON_GROUND
        if self.armed and self.mode == "AUTO_TAKEOFF":
            return M.MAV_LANDED_STATE_TAKEOFF
        if self.armed and (self.mode == "AUTO_LAND" or (self.mode == "AUTO_RTL" and self._mode_phase == "land")):
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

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

    _handlers = {
        "HEARTBEAT": _on_heartbeat,
        "SET_ATTITUDE_TARGET": _on_set_attitude_target,
        "SET_ACTUATOR_CONTROL_TARGET": _on_set_actuator_control_target,
        "SET_POSITION_TARGET_LOCAL_NED": _on_set_position_target_local_ned,
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "TIMESYNC": _on_timesync,
        "PING": _on_ping,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "MISSION_REQUEST_LIST": _on_mission_request_list,
        "SETUP_SIGNING": _on_setup_signing,
    }
    _commands = {
        M.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm,
        M.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        M.MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        M.MAV_CMD_NAV_LAND: _cmd_land,
        M.MAV_CMD_NAV_RETURN_TO_LAUNCH: _cmd_rtl,
        M.MAV_CMD_NAV_LOITER_UNLIM: _cmd_loiter,
        M.MAV_CMD_DO_REPOSITION: _cmd_reposition,
        M.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_message_interval,
        M.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_request_autopilot_capabilities,
        M.MAV_CMD_GET_HOME_POSITION: _cmd_get_home,
        M.MAV_CMD_DO_FLIGHTTERMINATION: _cmd_flight_termination,
    }

"""What the emulated PX4's modules share: PX4's versions and home, MAVLink type_mask bits,
setpoint limits, the stream profiles, small records.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink2

M = mavlink2
NAN = float("nan")
#: MAV_CMD_COMPONENT_ARM_DISARM param2 that forces arming/disarming (MAVLink's spec; no enum)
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

# SET_ATTITUDE_TARGET type_mask bits: one place, the flight stack's encoder of them
from companion.app.setpoints import (  # noqa: E402, F401  (the bridge's modules import them from here)
    IGNORE_ATTITUDE as ATT_ATTITUDE_IGNORE,
    IGNORE_PITCH_RATE as ATT_PITCH_RATE_IGNORE,
    IGNORE_ROLL_RATE as ATT_ROLL_RATE_IGNORE,
    IGNORE_THRUST as ATT_THROTTLE_IGNORE,
    IGNORE_YAW_RATE as ATT_YAW_RATE_IGNORE,
    THRUST_BODY_SET as ATT_THRUST_BODY_SET,
)

# SET_POSITION_TARGET_LOCAL_NED type_mask bits
POS_IGNORE = M.POSITION_TARGET_TYPEMASK_X_IGNORE | M.POSITION_TARGET_TYPEMASK_Y_IGNORE | M.POSITION_TARGET_TYPEMASK_Z_IGNORE
VEL_IGNORE = M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE
ACC_IGNORE = M.POSITION_TARGET_TYPEMASK_AX_IGNORE | M.POSITION_TARGET_TYPEMASK_AY_IGNORE | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
YAW_IGNORE = M.POSITION_TARGET_TYPEMASK_YAW_IGNORE
YAW_RATE_IGNORE = M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE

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
    "VFR_HUD": 4.0, "ALTITUDE": 1.0, "SYSTEM_TIME": 1.0, "TIMESYNC": 10.0, "RC_CHANNELS": 5.0,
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
    "RC_CHANNELS": M.MAVLINK_MSG_ID_RC_CHANNELS,
}
STREAM_NAMES = {v: k for k, v in STREAM_IDS.items()}
_SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
            | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
            | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY | M.MAV_SYS_STATUS_PREARM_CHECK)
_POSITION_MODES = frozenset({"ALTCTL", "POSCTL", "AUTO_TAKEOFF", "AUTO_LOITER", "AUTO_MISSION", "AUTO_RTL", "AUTO_LAND"})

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


"""MAVLink telemetry → what the controller needs: pure, synchronous, no I/O.

:class:`Telemetry` keeps the freshest ATTITUDE, HIGHRES_IMU and LOCAL_POSITION_NED (with
the local arrival time, for the input-age check), the autopilot's HEARTBEAT state
(PX4 mode, armed), the landed state, and counts what it rejected. Odd messages (wrong
lengths, non-finite values, time going backwards) are counted and ignored, never raised.
"""

from __future__ import annotations

import math
import operator
import struct
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink2

from ..messages import Measurement
from ..px4_modes import (  # noqa: F401  (px4_custom_mode, px4_mode_name, is_offboard: used from here)
    MAIN_AUTO,
    MAIN_OFFBOARD,
    SUB_AUTO_LAND,
    SUB_AUTO_LOITER,
    is_offboard,
    px4_custom_mode,
    px4_mode_name,
)

# PX4's own mode encoding (one place: companion.px4_modes); the rest is MAVLink's dialect
SUB_LOITER = SUB_AUTO_LOITER
SUB_LAND = SUB_AUTO_LAND
MAV_AUTOPILOT_PX4 = mavlink2.MAV_AUTOPILOT_PX4
MAV_TYPE_GCS = mavlink2.MAV_TYPE_GCS
MAV_MODE_FLAG_SAFETY_ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
MAV_LANDED_STATE_ON_GROUND = mavlink2.MAV_LANDED_STATE_ON_GROUND
MAV_PARAM_TYPE_UINT32 = mavlink2.MAV_PARAM_TYPE_UINT32
MAV_PARAM_TYPE_INT32 = mavlink2.MAV_PARAM_TYPE_INT32


def decode_sw_version(v: int) -> tuple[int, int, int, int]:
    """PX4's flight_sw_version: major << 24 | minor << 16 | patch << 8 | type (255 = release)."""
    return ((v >> 24) & 0xFF, (v >> 16) & 0xFF, (v >> 8) & 0xFF, v & 0xFF)


@dataclass
class Firmware:
    """Who the autopilot says it is (AUTOPILOT_VERSION)."""

    version: tuple[int, int, int]
    version_type: int
    capabilities: int
    vendor_id: int
    product_id: int
    custom_version: bytes
    is_hil_bridge: bool
    #: the HIL bridge in lockstep (middleware_custom_version "lockstep"): time waits for us
    lockstep: bool = False

    @property
    def text(self) -> str:
        kind = {255: "", 192: " rc", 128: " beta", 64: " alpha", 0: " dev"}.get(self.version_type,
                                                                               f" type{self.version_type}")
        who = (" (sim-bridge HIL emulation, lockstep)" if self.lockstep else
               " (sim-bridge HIL emulation)" if self.is_hil_bridge else "")
        return "PX4 {}.{}.{}{}{}".format(*self.version, kind, who)

    def accepts_actuator_setpoints(self) -> tuple[bool, str]:
        """Can this firmware fly SET_ACTUATOR_CONTROL_TARGET group 0?

        Stock PX4 removed the MAVLink actuator setpoint in v1.14 (direct motors are DDS-only)
        while it may still advertise the old capability bit, so the bit alone proves nothing:
        we accept PX4 < 1.14 that advertises it, or the HIL bridge, which identifies itself.
        """
        cap = bool(self.capabilities & 256)  # MAV_PROTOCOL_CAPABILITY_SET_ACTUATOR_TARGET
        if self.is_hil_bridge:
            return True, "the sim-bridge HIL emulation takes SET_ACTUATOR_CONTROL_TARGET group 0"
        if self.version >= (1, 14, 0):
            return False, (f"{self.text} takes no actuator setpoints over MAVLink (SET_ACTUATOR_CONTROL_TARGET "
                           "was removed in PX4 v1.14; direct motor control is DDS-only). "
                           "Use --output attitude or --output rates")
        if not cap:
            return False, f"{self.text} does not advertise MAV_PROTOCOL_CAPABILITY_SET_ACTUATOR_TARGET"
        return True, f"{self.text} < 1.14 advertises actuator setpoints"


def firmware_from_autopilot_version(msg, bridge_markers: tuple[bytes, ...]) -> Firmware:
    major, minor, patch, vtype = decode_sw_version(int(msg.flight_sw_version))
    custom = bytes(int(b) & 0xFF for b in msg.flight_custom_version)
    middleware = bytes(int(b) & 0xFF for b in msg.middleware_custom_version)
    is_bridge = any(m and (m in custom or m in middleware) for m in bridge_markers)
    return Firmware((major, minor, patch), vtype, int(msg.capabilities), int(msg.vendor_id),
                    int(msg.product_id), custom, is_bridge, is_bridge and middleware.startswith(b"lockstep"))


_isfinite = math.isfinite

#: a stream's clock going back by more than this [s] is the autopilot restarting (a reordered
#: or late datagram is milliseconds old)
REBOOT_CLOCK_STEP_S = 2.0


@dataclass
class Sample:
    """One kind of telemetry: its freshest value, vehicle time and local arrival time."""

    value: tuple = ()
    t_vehicle_s: float = -1.0
    t_local_s: float = -math.inf
    count: int = 0
    # for stream-rate checks: vehicle times of the last arrivals
    window: list = field(default_factory=list)

    def age_s(self, now_local_s: float) -> float:
        return now_local_s - self.t_local_s


class Telemetry:
    """Freshest vehicle data and the autopilot's state, updated by :meth:`handle`."""

    def __init__(self, target_system: int = 0):
        self.target_system = target_system
        self.target_component = 0
        self.attitude = Sample()   # (roll, pitch, yaw, p, q, r)
        self.imu = Sample()        # (gx, gy, gz, ax, ay, az)
        self.position = Sample()   # (x, y, z, vx, vy, vz)
        self.heartbeat_count = 0
        self.custom_mode = 0
        self.base_mode = 0
        self.system_status = 0
        self.autopilot_type = None
        self.vehicle_type = None
        self.landed_state = 0
        self.last_heartbeat_local_s = -math.inf
        self.mode_changes: list[tuple[float, int, int]] = []   # (local t, old, new)
        self.rejected: dict[str, int] = {}
        #: (stream, old vehicle time, new vehicle time) each time a stream's clock went back by
        #: more than REBOOT_CLOCK_STEP_S: the autopilot restarted
        self.reboots: list[tuple[str, float, float]] = []
        self.statustexts: list[str] = []
        self.battery_v: float | None = None
        self.autopilot_version = None
        self.acks: list = []
        self.timesync: list = []
        self.params: dict[str, float] = {}     # PARAM_VALUE answers, PX4's int32 decoded
        self.last_param = ""

    # ------------------------------------------------------------------ state
    @property
    def armed(self) -> bool:
        return bool(self.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode_name(self) -> str:
        return px4_mode_name(self.custom_mode) if self.heartbeat_count else "?"

    @property
    def offboard(self) -> bool:
        return is_offboard(self.custom_mode)

    def _reject(self, why: str) -> None:
        self.rejected[why] = self.rejected.get(why, 0) + 1

    # ------------------------------------------------------------------ input
    def handle(self, msg, now_local_s: float) -> str | None:
        """Take one decoded message; return its type if it was used, None if ignored."""
        try:
            mtype = msg.get_type()
        except Exception:   # noqa: BLE001 - anything not a MAVLink message is just counted
            self._reject("not_a_message")
            return None
        if mtype == "BAD_DATA":
            self._reject("bad_data")
            return None
        src = msg.get_srcSystem()
        if mtype == "HEARTBEAT":
            return self._heartbeat(msg, src, now_local_s)
        if self.target_system and src != self.target_system:
            self._reject("other_system")
            return None
        try:
            handler = _HANDLERS.get(mtype)
            if handler is None:
                return None
            return handler(self, msg, now_local_s)
        except (AttributeError, TypeError, ValueError, OverflowError):
            self._reject(f"malformed_{mtype}")
            return None

    def handle_frame(self, frame, now_local_s: float) -> str | None:
        """:meth:`handle` of ``frame.message()`` (a companion.link.TelemetryFrame of one of
        FRAME_MESSAGES) from its values, without the message object: the same state, the same
        counts, the same answer (tests/test_fast_decode.py)."""
        if self.target_system and frame.src_system != self.target_system:
            self._reject("other_system")
            return None
        r = _FRAME_READERS.get(frame.msg_id)
        if r is None:
            return None
        sample, t_at, t_scale, pick, name = r
        v = frame.values
        return self._update(getattr(self, sample), pick(v), v[t_at] * t_scale, now_local_s, name)

    def _heartbeat(self, msg, src: int, now: float) -> str | None:
        if msg.autopilot != MAV_AUTOPILOT_PX4 or msg.type == MAV_TYPE_GCS:
            return None   # a GCS, another companion, a camera …: not the autopilot
        if self.target_system == 0:
            self.target_system = src
            self.target_component = msg.get_srcComponent()
        elif src != self.target_system:
            self._reject("other_system")
            return None
        if self.heartbeat_count and msg.custom_mode != self.custom_mode:
            self.mode_changes.append((now, self.custom_mode, int(msg.custom_mode)))
        self.custom_mode = int(msg.custom_mode)
        self.base_mode = int(msg.base_mode)
        self.system_status = int(msg.system_status)
        self.autopilot_type = int(msg.autopilot)
        self.vehicle_type = int(msg.type)
        self.heartbeat_count += 1
        self.last_heartbeat_local_s = now
        return "HEARTBEAT"

    def _update(self, s: Sample, value: tuple, t_vehicle_s: float, now: float, name: str) -> str | None:
        if not (all(map(_isfinite, value)) and _isfinite(t_vehicle_s)):   # (map: 1/4 of a generator's cost)
            self._reject(f"nonfinite_{name}")
            return None
        if t_vehicle_s < s.t_vehicle_s:
            # older than what we have: a reordered datagram or the vehicle rebooted
            self._reject(f"stale_{name}")
            if s.t_vehicle_s - t_vehicle_s > REBOOT_CLOCK_STEP_S:
                # a reboot: accept the new clock from now on, and say so (the flight decides)
                self.reboots.append((name, s.t_vehicle_s, t_vehicle_s))
                s.t_vehicle_s = t_vehicle_s
            return None
        s.value = value
        s.t_vehicle_s = t_vehicle_s
        s.t_local_s = now
        s.count += 1
        w = s.window
        w.append(t_vehicle_s)
        if len(w) > 2048:
            del w[:1024]
        return name

    def _attitude(self, msg, now: float):
        return self._update(self.attitude, (float(msg.roll), float(msg.pitch), float(msg.yaw),
                                            float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed)),
                            msg.time_boot_ms * 1e-3, now, "ATTITUDE")

    def _imu(self, msg, now: float):
        return self._update(self.imu, (float(msg.xgyro), float(msg.ygyro), float(msg.zgyro),
                                       float(msg.xacc), float(msg.yacc), float(msg.zacc)),
                            msg.time_usec * 1e-6, now, "HIGHRES_IMU")

    def _position(self, msg, now: float):
        return self._update(self.position, (float(msg.x), float(msg.y), float(msg.z),
                                            float(msg.vx), float(msg.vy), float(msg.vz)),
                            msg.time_boot_ms * 1e-3, now, "LOCAL_POSITION_NED")

    def _ext_state(self, msg, now: float):
        self.landed_state = int(msg.landed_state)
        return "EXTENDED_SYS_STATE"

    def _statustext(self, msg, now: float):
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
        self.statustexts.append(text.rstrip("\x00"))
        del self.statustexts[:-50]
        return "STATUSTEXT"

    def _sys_status(self, msg, now: float):
        if msg.voltage_battery not in (0, 65535):
            self.battery_v = msg.voltage_battery * 1e-3
        return "SYS_STATUS"

    def _autopilot_version(self, msg, now: float):
        self.autopilot_version = msg
        return "AUTOPILOT_VERSION"

    def _ack(self, msg, now: float):
        self.acks.append((int(msg.command), int(msg.result)))
        del self.acks[:-50]
        return "COMMAND_ACK"

    def _param_value(self, msg, now: float):
        name = msg.param_id if isinstance(msg.param_id, str) else bytes(msg.param_id).decode("ascii", "replace")
        name = name.rstrip("\x00")
        value = float(msg.param_value)
        if int(msg.param_type) in (MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_UINT32):
            # PX4 sends integer parameters as their bytes in the float field
            value = float(struct.unpack("<i", struct.pack("<f", value))[0])
        self.params[name] = value
        self.last_param = name
        return "PARAM_VALUE"

    def _timesync(self, msg, now: float):
        self.timesync.append((int(msg.tc1), int(msg.ts1), now))
        del self.timesync[:-50]
        return "TIMESYNC"

    # ------------------------------------------------------------------ output
    def have_all(self) -> bool:
        return self.attitude.count > 0 and self.imu.count > 0 and self.position.count > 0

    def measurement(self) -> Measurement:
        """The freshest data as one Measurement at the attitude's vehicle time."""
        a, g, p = self.attitude.value, self.imu.value, self.position.value
        # every field set without the frozen dataclass's __init__ (object.__setattr__ per field:
        # 2/3 of the cost, once per control cycle); equal to Measurement(...) (test_companion_units)
        m = object.__new__(Measurement)
        m.__dict__.update(t_s=self.attitude.t_vehicle_s, euler_rad=(a[0], a[1], a[2]),
                          gyro_frd_rad_s=(g[0], g[1], g[2]), pos_ned_m=(p[0], p[1], p[2]),
                          vel_ned_m_s=(p[3], p[4], p[5]), accel_frd_m_s2=(g[3], g[4], g[5]), quat=None)
        return m

    def max_input_age_s(self, now_local_s: float) -> tuple[float, str]:
        worst, which = -math.inf, ""
        for name, s in (("attitude", self.attitude), ("imu", self.imu), ("position", self.position)):
            a = s.age_s(now_local_s)
            if a > worst:
                worst, which = a, name
        return worst, which

    @staticmethod
    def rate_hz(s: Sample, window_s: float) -> float:
        """Arrival rate in vehicle time over the last ``window_s`` vehicle seconds."""
        if len(s.window) < 2:
            return 0.0
        t_end = s.window[-1]
        n = 0
        t_first = t_end
        for t in reversed(s.window):
            if t_end - t > window_s:
                break
            n += 1
            t_first = t
        span = t_end - t_first
        return (n - 1) / span if span > 0 else 0.0


_HANDLERS = {
    "ATTITUDE": Telemetry._attitude,
    "HIGHRES_IMU": Telemetry._imu,
    "LOCAL_POSITION_NED": Telemetry._position,
    "EXTENDED_SYS_STATE": Telemetry._ext_state,
    "STATUSTEXT": Telemetry._statustext,
    "SYS_STATUS": Telemetry._sys_status,
    "AUTOPILOT_VERSION": Telemetry._autopilot_version,
    "COMMAND_ACK": Telemetry._ack,
    "TIMESYNC": Telemetry._timesync,
    "PARAM_VALUE": Telemetry._param_value,
}


def _frame_reader(name: str, sample: str, time_field: str, time_scale: float, fields: tuple[str, ...]):
    """How :meth:`Telemetry.handle_frame` reads ``name``'s values (in wire order, pymavlink's
    unpacker: an array as its elements): the Sample it updates, where its time is and its scale,
    the value's fields in the order :meth:`Telemetry.handle` builds it."""
    cls = mavlink2.mavlink_map[getattr(mavlink2, "MAVLINK_MSG_ID_" + name)]
    at, k = {}, 0
    for f, n in zip(cls.ordered_fieldnames, cls.array_lengths):
        at[f] = k if n == 0 else None        # (arrays are not read here)
        k += max(1, n)
    return sample, at[time_field], time_scale, operator.itemgetter(*(at[f] for f in fields)), name


#: what handle_frame reads, as _attitude, _imu and _position read the messages
_FRAME_READERS = {
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: _frame_reader("ATTITUDE", "attitude", "time_boot_ms", 1e-3, (
        "roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")),
    mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU: _frame_reader("HIGHRES_IMU", "imu", "time_usec", 1e-6, (
        "xgyro", "ygyro", "zgyro", "xacc", "yacc", "zacc")),
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _frame_reader("LOCAL_POSITION_NED", "position", "time_boot_ms", 1e-3, (
        "x", "y", "z", "vx", "vy", "vz")),
}
#: the messages handle_frame takes (companion.link.MavlinkLink.set_telemetry_handler's names)
FRAME_MESSAGES = ("ATTITUDE", "HIGHRES_IMU", "LOCAL_POSITION_NED")

"""PX4's mavlink_receiver: incoming messages, offboard setpoints (SET_ATTITUDE_TARGET,
SET_ACTUATOR_CONTROL_TARGET, SET_POSITION_TARGET_LOCAL_NED), commands and their ACKs, message
intervals, signing, time sync.
"""

from __future__ import annotations

import math

from companion.messages import (
    ActuatorTarget,
    AttitudeTarget,
    RatesTarget,
)

from .px4_defs import (
    ACC_IGNORE,
    ATT_ATTITUDE_IGNORE,
    ATT_PITCH_RATE_IGNORE,
    ATT_ROLL_RATE_IGNORE,
    ATT_THROTTLE_IGNORE,
    ATT_THRUST_BODY_SET,
    ATT_YAW_RATE_IGNORE,
    BRIDGE_CUSTOM_VERSION,
    FIRMWARE_VERSION_TYPE_OFFICIAL,
    HOME_ALT_AMSL_M,
    LOCKSTEP_CUSTOM_VERSION,
    MAX_POS_M,
    MAX_RATE_RAD_S,
    MAX_VEL_M_S,
    NAN,
    POS_IGNORE,
    PX4_VERSION,
    STREAM_NAMES,
    VEL_IGNORE,
    YAW_IGNORE,
    YAW_RATE_IGNORE,
    M,
    PositionTarget,
    _finite,
)


class MavlinkReceiver:
    """PX4's mavlink_receiver."""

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

    def _autopilot_version(self):
        major, minor, patch = PX4_VERSION
        ver = (major << 24) | (minor << 16) | (patch << 8) | FIRMWARE_VERSION_TYPE_OFFICIAL
        caps = (M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT)   # mavlink_mission.py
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

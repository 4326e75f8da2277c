"""One MAVLink client script, run against real PX4 SITL and against ``sim-bridge run``, that
records what the autopilot answers: the differential test (tests/test_px4_differential.py)
requires the same answers from both, and ``python -m sim_bridge.bridge.px4_probe`` prints the
record (JSON) and the flight timings for either.

    python -m sim_bridge.bridge.px4_probe --target bridge [--speed 2]
    python -m sim_bridge.bridge.px4_probe --target px4-hil [--speed 2]   # PX4 flying the bridge's F450
    python -m sim_bridge.bridge.px4_probe --target px4       # starts PX4 SIH (F450), ~3 min

Everything is timed on the vehicle clock (the latest ``time_boot_ms`` received), never on the
wall clock, so a bridge running faster than real time gives the same figures; the wall clock
only bounds waits (timeouts). pymavlink only, synchronous.

The script, in order (each step waits for an event, with a timeout):

1. *probe* (on the ground, disarmed): boot mode, stream rates, PARAM_REQUEST_READ of a known
   and an unknown name, PARAM_SET with the wrong type, an unknown command, REQUEST_MESSAGE
   (AUTOPILOT_VERSION), SET_MESSAGE_INTERVAL (ATTITUDE at 4 ms: the rate it gives; HEARTBEAT),
   arming in OFFBOARD without a stream, OFFBOARD with a stream, arm, stop the stream → the
   offboard-loss failsafe (when, which mode), disarm; NAV_LAND and RTL on the ground; forced
   arming (21196) and disarm;
2. *flight* in PX4's own modes, as a ground station flies it: arm, NAV_TAKEOFF (NaN =
   MIS_TAKEOFF_ALT), hold, DO_REPOSITION 15 m north (speed −1, altitude and yaw NaN: keep),
   hold, Return to landing and auto-disarm (with the descent's vertical speed per metre of
   height); arm again, take off, Return over home.

Heights are above the first sample after arming / the landing point, since PX4's altitude
estimate drifts by decimetres per flight. ``attitude_gaps`` in the record says whether the
ATTITUDE clock had gaps (a PX4 SIH that fell behind real time).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

NAN = float("nan")
OFFBOARD_MODE = 6 << 16
MODE_NAMES = {(1, 0): "MANUAL", (2, 0): "ALTCTL", (3, 0): "POSCTL", (4, 1): "AUTO_READY", (4, 2): "AUTO_TAKEOFF",
              (4, 3): "AUTO_LOITER", (4, 4): "AUTO_MISSION", (4, 5): "AUTO_RTL", (4, 6): "AUTO_LAND",
              (5, 0): "ACRO", (6, 0): "OFFBOARD", (7, 0): "STABILIZED", (4, 0): "AUTO"}
RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
                5: "IN_PROGRESS", 6: "CANCELLED"}
RATE_STREAMS = ("ATTITUDE", "HIGHRES_IMU", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "HEARTBEAT",
                "SYS_STATUS", "EXTENDED_SYS_STATE", "ODOMETRY", "ATTITUDE_QUATERNION")
REPOSITION_NORTH_M = 15.0     # beyond RTL_MIN_DIST (10 m): Return climbs to RTL_RETURN_ALT


def mode_name(custom: int) -> str:
    return MODE_NAMES.get(((custom >> 16) & 0xFF, (custom >> 24) & 0xFF), f"custom {custom}")


class ProbeError(RuntimeError):
    pass


class Client:
    """A pymavlink connection plus what arrived: vehicle time, mode changes, acks, texts."""

    def __init__(self, url: str, wall_timeout_scale: float = 1.0):
        self.m = mavutil.mavlink_connection(url, source_system=245, source_component=190, dialect="common")
        self.t_ms = 0                 # latest time_boot_ms received (vehicle clock)
        self.mode: str | None = None
        self.armed: bool | None = None
        self.modes: list[tuple[int, str, bool]] = []     # (t_ms, mode, armed) at every change
        self.acks: list[tuple[int, int, int]] = []       # (t_ms, command, result)
        self.texts: list[tuple[int, str]] = []
        self.params: list[tuple[int, str, float, int]] = []
        self.counts: dict[str, int] = {}
        # t_ms, north, east, altitude above home, climb rate, ground speed
        self.samples: list[tuple[int, float, float, float, float, float]] = []
        self.target = (1, 1)
        self.on_tick = None           # called between receives (setpoint streams)
        self.scale = wall_timeout_scale
        self.yaw_rad = 0.0
        self._att_ms: int | None = None
        self.att_gap_max_ms = 0
        self.att_gaps_over_50ms = 0
        # (t_ms, servo 1-4) at every change of the motor outputs (SERVO_OUTPUT_RAW, on PX4's
        # clock): the disarm shows there at the stream's rate, in HEARTBEAT only at 1 Hz
        self.outputs: list[tuple[int, tuple[int, int, int, int]]] = []

    # ---------------------------------------------------------------- receive
    def _take(self, msg) -> None:
        t = msg.get_type()
        if t == "BAD_DATA":
            return
        self.counts[t] = self.counts.get(t, 0) + 1
        tb = getattr(msg, "time_boot_ms", None)
        if tb is not None and t in ("ATTITUDE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"):
            self.t_ms = max(self.t_ms, tb)
        if t == "HEARTBEAT" and msg.get_srcComponent() == 1 and msg.autopilot == M.MAV_AUTOPILOT_PX4:
            self.target = (msg.get_srcSystem(), msg.get_srcComponent())
            mode = mode_name(msg.custom_mode)
            armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            if (mode, armed) != (self.mode, self.armed):
                self.mode, self.armed = mode, armed
                self.modes.append((self.t_ms, mode, armed))
        elif t == "COMMAND_ACK":
            self.acks.append((self.t_ms, msg.command, msg.result))
        elif t == "STATUSTEXT":
            self.texts.append((self.t_ms, msg.text if isinstance(msg.text, str) else msg.text.decode()))
        elif t == "PARAM_VALUE":
            pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            self.params.append((self.t_ms, pid, msg.param_value, msg.param_type))
        elif t == "GLOBAL_POSITION_INT":
            self._last_gpi = msg
        elif t == "ATTITUDE":
            self.yaw_rad = msg.yaw
            # gaps in the 100 Hz ATTITUDE clock: PX4 SIH falling behind real time (machine load)
            last = self._att_ms
            if last is not None and msg.time_boot_ms > last:
                gap = msg.time_boot_ms - last
                self.att_gap_max_ms = max(self.att_gap_max_ms, gap)
                self.att_gaps_over_50ms += gap > 50
            self._att_ms = msg.time_boot_ms
        elif t == "SERVO_OUTPUT_RAW":
            pwm = (msg.servo1_raw, msg.servo2_raw, msg.servo3_raw, msg.servo4_raw)
            if not self.outputs or self.outputs[-1][1] != pwm:
                self.outputs.append((msg.time_usec // 1000, pwm))
        elif t == "LOCAL_POSITION_NED":
            gpi = getattr(self, "_last_gpi", None)
            rel = gpi.relative_alt * 1e-3 if gpi is not None else -msg.z
            self.samples.append((msg.time_boot_ms, msg.x, msg.y, rel, -msg.vz, math.hypot(msg.vx, msg.vy)))

    def pump(self, until=None, wall_s: float = 10.0, what: str = "event"):
        """Receive until ``until()`` is true (returns True) or the wall timeout (raises)."""
        deadline = time.monotonic() + wall_s * self.scale
        while True:
            if until is not None and until():
                return True
            if time.monotonic() > deadline:
                if until is None:
                    return False
                raise ProbeError(f"timed out after {wall_s * self.scale:.0f} s wall waiting for {what} "
                                 f"(mode {self.mode}, armed {self.armed}, t {self.t_ms} ms)")
            msg = self.m.recv_match(blocking=True, timeout=0.02)
            while msg is not None:
                self._take(msg)
                msg = self.m.recv_match(blocking=False)
            if self.on_tick is not None:
                self.on_tick()

    def wait_vehicle_s(self, seconds: float, wall_s: float | None = None) -> None:
        end = self.t_ms + seconds * 1000
        self.pump(lambda: self.t_ms >= end, wall_s or seconds * 3 + 10, f"{seconds} s of vehicle time")

    # ---------------------------------------------------------------- send
    def command(self, cmd: int, *p: float, wall_s: float = 5.0) -> int:
        p = list(p) + [0.0] * (7 - len(p))
        n = len(self.acks)
        self.m.mav.command_long_send(*self.target, cmd, 0, *p)

        def got():
            return any(a[1] == cmd for a in self.acks[n:])
        self.pump(got, wall_s, f"COMMAND_ACK {cmd}")
        return next(a[2] for a in self.acks[n:] if a[1] == cmd)

    def command_int(self, cmd: int, p1, p2, p3, p4, lat_e7: int, lon_e7: int, z: float, wall_s: float = 5.0) -> int:
        n = len(self.acks)
        self.m.mav.command_int_send(*self.target, M.MAV_FRAME_GLOBAL, cmd, 0, 0, p1, p2, p3, p4, lat_e7, lon_e7, z)
        self.pump(lambda: any(a[1] == cmd for a in self.acks[n:]), wall_s, f"COMMAND_ACK {cmd}")
        return next(a[2] for a in self.acks[n:] if a[1] == cmd)

    def set_mode(self, custom: int) -> int:
        main, sub = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
        return self.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def attitude_setpoint(self) -> None:
        # level, thrust 0: a stream that keeps OFFBOARD alive without flying (the vehicle stays down)
        self.m.mav.set_attitude_target_send(self.t_ms, *self.target, 0b00000111, [1.0, 0.0, 0.0, 0.0],
                                            0.0, 0.0, 0.0, 0.0)

    def stream(self, hz: float):
        """on_tick that sends a level, zero-thrust SET_ATTITUDE_TARGET at ``hz`` (wall)."""
        state = {"next": 0.0}

        def tick():
            now = time.monotonic()
            if now >= state["next"]:
                state["next"] = now + 1.0 / hz
                self.attitude_setpoint()
        return tick

    def home(self) -> tuple[int, int, int]:
        self.m.mav.command_long_send(*self.target, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_HOME_POSITION,
                                     0, 0, 0, 0, 0, 0)
        box = {}

        def got():
            return "h" in box
        old = self._take

        def take(msg):
            old(msg)
            if msg.get_type() == "HOME_POSITION":
                box["h"] = msg
        self._take = take
        try:
            self.pump(got, 5.0, "HOME_POSITION")
        finally:
            self._take = old
        h = box["h"]
        return h.latitude, h.longitude, h.altitude


def _rates(c: Client, seconds: float) -> dict[str, float]:
    """Messages per vehicle second of each stream over ``seconds`` of vehicle time."""
    c0, t0 = dict(c.counts), c.t_ms
    c.wait_vehicle_s(seconds)
    dt = (c.t_ms - t0) * 1e-3
    return {k: round((c.counts.get(k, 0) - c0.get(k, 0)) / dt, 1) for k in RATE_STREAMS}


def _ack_or_none(c, send) -> str:
    """The result's name of a command ``send`` sends, or "NO_ACK" if none came within its wait."""
    try:
        return RESULT_NAMES[send()]
    except ProbeError:
        return "NO_ACK"


def _disarm_instant_ms(c: Client, t_from_ms: int) -> tuple[int, str, list]:
    """When the vehicle disarmed after ``t_from_ms`` (vehicle ms), how that was seen and the
    motor outputs (servo 1-4) before and after. The 1 Hz HEARTBEAT only brackets it, within the
    second before the first disarmed one; the motor outputs (SERVO_OUTPUT_RAW at 50 Hz) change
    to their disarmed values at the instant and hold them: their last change in that bracket.
    Else (no output stream) the heartbeat's, said so."""
    t_hb = c.modes[-1][0]                     # the first disarmed heartbeat
    changes = [o for o in c.outputs if t_from_ms <= o[0] <= t_hb + 60]
    if len(changes) >= 2 and t_hb - 1100 < changes[-1][0] and c.outputs[-1] == changes[-1]:
        return changes[-1][0], "outputs", [list(changes[-2][1]), list(changes[-1][1])]
    return t_hb, "heartbeat", []


def _texts_since(c: Client, n: int) -> list[str]:
    return [t for _, t in c.texts[n:]]


def probe(c: Client) -> dict:
    """Part 1: on the ground, disarmed. Returns the record."""
    r: dict = {}
    c.pump(lambda: c.mode is not None and c.t_ms > 0, 30, "first HEARTBEAT")
    r["boot_mode"] = c.mode
    r["rates_hz"] = _rates(c, 3.0)

    # parameters
    n = len(c.params)
    c.m.mav.param_request_read_send(*c.target, b"MIS_TAKEOFF_ALT", -1)
    c.pump(lambda: any(p[1] == "MIS_TAKEOFF_ALT" for p in c.params[n:]), 5, "PARAM_VALUE MIS_TAKEOFF_ALT")
    p = next(p for p in c.params[n:] if p[1] == "MIS_TAKEOFF_ALT")
    r["param_read_known"] = {"value": round(p[2], 3), "type": p[3]}
    r["mis_takeoff_alt_m"] = p[2]
    n = len(c.params)
    c.m.mav.param_request_read_send(*c.target, b"NO_SUCH_PARAM", -1)
    c.wait_vehicle_s(1.0)
    r["param_read_unknown_answers"] = sum(1 for p in c.params[n:] if p[1] == "NO_SUCH_PARAM")
    n, nt = len(c.params), len(c.texts)
    # MIS_TAKEOFF_ALT is REAL32; send it as INT32 (bytewise 5)
    import struct
    c.m.mav.param_set_send(*c.target, b"MIS_TAKEOFF_ALT", struct.unpack("<f", struct.pack("<i", 5))[0],
                           M.MAV_PARAM_TYPE_INT32)
    c.wait_vehicle_s(1.0)
    answers = [p for p in c.params[n:] if p[1] == "MIS_TAKEOFF_ALT"]
    r["param_set_wrong_type"] = {"answers": len(answers),
                                 "value_after": round(answers[-1][2], 3) if answers else None,
                                 "texts": _texts_since(c, nt)}
    n = len(c.params)
    c.m.mav.param_request_read_send(*c.target, b"MIS_TAKEOFF_ALT", -1)
    c.pump(lambda: any(p[1] == "MIS_TAKEOFF_ALT" for p in c.params[n:]), 5, "PARAM_VALUE MIS_TAKEOFF_ALT")
    r["param_after_wrong_type"] = round(next(p for p in c.params[n:] if p[1] == "MIS_TAKEOFF_ALT")[2], 3)

    # commands
    acks = r["acks"] = {}
    acks["unknown_command_31010"] = RESULT_NAMES[c.command(31010)]   # MAV_CMD_USER_1 … nobody's
    acks["request_message_autopilot_version"] = RESULT_NAMES[
        c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)]
    c.pump(lambda: c.counts.get("AUTOPILOT_VERSION", 0) > 0, 5, "AUTOPILOT_VERSION")
    acks["set_message_interval_attitude_4ms"] = RESULT_NAMES[
        c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 4000)]
    r["attitude_hz_at_4ms"] = _rates(c, 2.0)["ATTITUDE"]
    acks["set_message_interval_default"] = RESULT_NAMES[
        c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 0)]
    r["attitude_hz_default_again"] = _rates(c, 2.0)["ATTITUDE"]
    acks["set_message_interval_heartbeat_100ms"] = RESULT_NAMES[
        c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 100000)]
    r["heartbeat_hz_at_100ms"] = _rates(c, 2.0)["HEARTBEAT"]
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 0)

    # offboard without a stream, arming there
    acks["offboard_no_stream"] = RESULT_NAMES[c.set_mode(OFFBOARD_MODE)]
    c.pump(lambda: c.mode == "OFFBOARD", 5, "OFFBOARD in the heartbeat")
    nt = len(c.texts)
    acks["arm_offboard_no_stream"] = RESULT_NAMES[c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)]
    c.wait_vehicle_s(0.5)
    r["arm_refusal_texts"] = _texts_since(c, nt)
    acks["hold_again"] = RESULT_NAMES[c.set_mode(4 << 16 | 3 << 24)]
    c.pump(lambda: c.mode == "AUTO_LOITER", 5, "Hold")

    # offboard with a stream, armed; then the stream stops: COM_OF_LOSS_T → COM_OBL_RC_ACT
    c.on_tick = c.stream(20.0)
    c.wait_vehicle_s(1.5)
    acks["offboard_with_stream"] = RESULT_NAMES[c.set_mode(OFFBOARD_MODE)]
    acks["arm_offboard_with_stream"] = RESULT_NAMES[c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)]
    c.pump(lambda: c.armed and c.mode == "OFFBOARD", 5, "armed in OFFBOARD")
    # OFFBOARD asked for again while in it (a companion's retry): PX4 acknowledges it
    acks["offboard_again_in_offboard"] = _ack_or_none(c, lambda: c.set_mode(OFFBOARD_MODE))
    # Stop the stream half a heartbeat period after a HEARTBEAT: the mode is seen at 1 Hz only
    # (PX4 refuses a faster HEARTBEAT), so the change shows at the first heartbeat after it,
    # i.e. at 0.5, 1.5, 2.5 s … after the stop: that tells ≤ 1.5 s from ≤ 2.5 s.
    n_hb = c.counts.get("HEARTBEAT", 0)
    c.pump(lambda: c.counts.get("HEARTBEAT", 0) > n_hb, 5, "a HEARTBEAT")
    c.wait_vehicle_s(0.5)
    c.on_tick = None
    t_last = c.t_ms
    nt, nm = len(c.texts), len(c.modes)
    c.pump(lambda: c.mode != "OFFBOARD" or not c.armed, 15, "the offboard-loss failsafe")
    r["offboard_loss"] = {"after_s": round((c.modes[-1][0] - t_last) * 1e-3, 2), "mode": c.mode,
                          "armed": c.armed}
    c.wait_vehicle_s(0.5)
    r["offboard_loss"]["texts"] = _texts_since(c, nt)
    # Left armed on the ground by the failsafe: NAV_LAND there lands and disarms (PX4's land
    # detector, then COM_DISARM_LAND); when, in vehicle seconds, or None if still armed after 30
    if c.armed:
        t_land, nm = c.t_ms, len(c.modes)
        acks["land_after_failsafe"] = _ack_or_none(c, lambda: c.command(M.MAV_CMD_NAV_LAND))
        try:
            c.pump(lambda: not c.armed and c.t_ms - t_land >= 0, 30, "disarmed after NAV_LAND")
            after = round((c.t_ms - t_land) * 1e-3, 1)
        except ProbeError:
            after = None
        r["land_after_failsafe"] = {"disarmed_after_s": after,
                                    "modes": [f"{m[1]}{'' if m[2] else ' disarmed'}" for m in c.modes[nm:]]}
    if c.armed:
        acks["disarm_on_ground"] = RESULT_NAMES[c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)]
    c.pump(lambda: not c.armed, 5, "disarmed")
    acks["hold_after_failsafe"] = RESULT_NAMES[c.set_mode(4 << 16 | 3 << 24)]
    c.pump(lambda: c.mode == "AUTO_LOITER", 5, "Hold")

    # Land and Return commanded on the ground, disarmed: the ack and the mode they leave
    for key, cmd in (("land_on_ground", M.MAV_CMD_NAV_LAND), ("rtl_on_ground", M.MAV_CMD_NAV_RETURN_TO_LAUNCH)):
        acks[key] = RESULT_NAMES[c.command(cmd, 0, 0, 0, NAN, NAN, NAN, NAN)]
        c.wait_vehicle_s(1.5)
        r[f"mode_after_{key}"] = c.mode
        c.set_mode(4 << 16 | 3 << 24)
        c.pump(lambda: c.mode == "AUTO_LOITER", 5, "Hold")
    # force-arming (21196) skips the checks; disarm on the ground
    acks["arm_forced"] = RESULT_NAMES[c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196)]
    c.pump(lambda: c.armed, 5, "armed")
    acks["disarm_forced_arm"] = RESULT_NAMES[c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)]
    c.pump(lambda: not c.armed, 5, "disarmed")
    return r


def flight(c: Client) -> dict:
    """Part 2: a ground station's flight in PX4's modes; timings on the vehicle clock."""
    r: dict = {}
    acks = r["acks"] = {}
    alt_target = None
    n = len(c.params)
    c.m.mav.param_request_read_send(*c.target, b"MIS_TAKEOFF_ALT", -1)
    c.pump(lambda: any(p[1] == "MIS_TAKEOFF_ALT" for p in c.params[n:]), 5, "MIS_TAKEOFF_ALT")
    alt_target = next(p for p in c.params[n:] if p[1] == "MIS_TAKEOFF_ALT")[2]
    acks["servo_output_raw_20ms"] = RESULT_NAMES[
        c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 20000)]
    acks["arm"] = RESULT_NAMES[c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)]
    r["takeoff"] = _takeoff(c, acks, alt_target)
    home_lat, home_lon, home_alt_mm = c.home()      # set at arming

    # DO_REPOSITION: 10 m north, same altitude (NaN), default speed (−1), keep yaw (NaN)
    n0, e0 = c.samples[-1][1], c.samples[-1][2]
    lat_e7 = home_lat + int(round(math.degrees((n0 + REPOSITION_NORTH_M) / 6371000.0) * 1e7))
    lon_e7 = home_lon + int(round(math.degrees(e0 / (6371000.0 * math.cos(math.radians(home_lat * 1e-7)))) * 1e7))
    nm = len(c.modes)
    yaw0 = c.yaw_rad
    acks["reposition"] = RESULT_NAMES[c.command_int(M.MAV_CMD_DO_REPOSITION, -1, M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE,
                                                    0, NAN, lat_e7, lon_e7, NAN)]
    t0 = c.t_ms
    s0 = len(c.samples)
    target_n = n0 + REPOSITION_NORTH_M
    if acks["reposition"] == "ACCEPTED":
        c.pump(lambda: math.hypot(c.samples[-1][1] - target_n, c.samples[-1][2] - e0) < 0.5
               and c.samples[-1][5] < 0.3, 60, "the reposition target (0.5 m, below 0.3 m/s)")
        seg = c.samples[s0:]
        vmax = max(s[5] for s in seg)
        r["reposition"] = {"to_0p5m_s": round((c.samples[-1][0] - t0) * 1e-3, 2),
                           "modes": [m[1] for m in c.modes[nm - 1:]], "max_ground_speed_m_s": round(vmax, 1),
                           "alt_change_m": round(c.samples[-1][3] - seg[0][3], 2),
                           "yaw_change_deg": round(math.degrees(math.remainder(c.yaw_rad - yaw0, math.tau)))}
        c.wait_vehicle_s(2.0)

    # RTL from the hold: to landed and disarmed
    r["rtl"], seg = _rtl(c, acks, "rtl")
    t_top = max(seg, key=lambda s: s[3])
    # the descent profile: vertical speed against height above where it landed (the
    # estimate's altitude drifts by decimetres over a flight), after the highest point
    top = seg.index(t_top)
    ground = seg[-1][3]
    bands = {}
    for s in seg[top:]:
        h = s[3] - ground
        for lo, hi in ((12.0, 25.0), (6.0, 9.0), (1.0, 4.0)):
            if lo <= h < hi:
                bands.setdefault(f"{lo:g}-{hi:g}m", []).append(-s[4])
    r["descent_m_s"] = {k: round(sorted(v)[len(v) // 2], 2) for k, v in bands.items()}
    prof = {}
    for s in seg[top:]:
        h = s[3] - ground
        if 0.5 <= h < 30.0:
            prof.setdefault(int(h), []).append(-s[4])
    r["descent_profile_m_s"] = {f"{k}-{k + 1}m": round(sorted(v)[len(v) // 2], 2) for k, v in sorted(prof.items())}

    # a second flight: Return from a hold over home (home is set again at arming)
    acks["arm2"] = RESULT_NAMES[c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)]
    r["takeoff2"] = _takeoff(c, acks, alt_target, "takeoff2")
    r["rtl_at_home"], _ = _rtl(c, acks, "rtl_at_home")
    return r


def _takeoff(c: Client, acks: dict, alt_target: float, key: str = "takeoff") -> dict:
    """NAV_TAKEOFF right after the arming ack (as MAVSDK's takeoff after arm); times from the
    arming ack (PX4's spool-up counts from arming)."""
    t_arm = c.acks[-1][0]
    nm = len(c.modes)
    acks[key] = RESULT_NAMES[c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, NAN)]
    t_cmd = c.t_ms
    t0 = t_arm
    s0 = len(c.samples)
    a0 = c.samples[-1][3] if c.samples else 0.0    # the estimate's height on the ground
    c.pump(lambda: c.samples[-1][3] - a0 >= 0.3, 60, "lift-off (0.3 m)")
    t_lift = c.samples[-1][0]
    c.pump(lambda: c.mode == "AUTO_LOITER" and c.t_ms > t0 + 500, 60, "Hold after the takeoff")
    t_hold = c.modes[-1][0]
    alt_hold = c.samples[-1][3]
    c.wait_vehicle_s(3.0)
    climb = [s[4] for s in c.samples[s0:]]
    return {"arm_to_command_s": round((t_cmd - t_arm) * 1e-3, 2), "to_liftoff_s": round((t_lift - t0) * 1e-3, 2), "to_hold_s": round((t_hold - t0) * 1e-3, 2),
            "alt_at_hold_m": round(alt_hold - a0, 2), "alt_3s_later_m": round(c.samples[-1][3] - a0, 2),
            "modes": [m[1] for m in c.modes[nm:]], "max_climb_m_s": round(max(climb), 2),
            "target_alt_m": round(alt_target, 2)}


def _rtl(c: Client, acks: dict, key: str):
    nm = len(c.modes)
    acks[key] = RESULT_NAMES[c.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH)]
    t0 = c.t_ms
    s0 = len(c.samples)
    alt0 = c.samples[-1][3]
    c.pump(lambda: not c.armed, 240, f"disarm after {key}")
    c.wait_vehicle_s(0.1)                 # the outputs after the disarmed heartbeat
    t_disarm, seen_by, outputs = _disarm_instant_ms(c, t0)
    seg = c.samples[s0:]
    return {"to_disarm_s": round((t_disarm - t0) * 1e-3, 2), "disarm_seen_by": seen_by, "disarm_outputs": outputs,
            "heartbeat_to_disarm_s": round((c.modes[-1][0] - t0) * 1e-3, 1),
            "max_alt_m": round(max(s[3] for s in seg), 1),
            "climb_m": round(max(s[3] for s in seg) - alt0, 1),
            "modes": [f"{m[1]}{'' if m[2] else ' disarmed'}" for m in c.modes[nm:]],
            "landed_from_home_m": round(math.hypot(seg[-1][1], seg[-1][2]), 2)}, seg


def run(url: str, wall_timeout_scale: float = 1.0) -> dict:
    c = Client(url, wall_timeout_scale)
    try:
        rec = {"probe": probe(c)}
        rec["flight"] = flight(c)
        rec["texts"] = [t for _, t in c.texts]
        rec["attitude_gaps"] = {"max_ms": c.att_gap_max_ms, "over_50ms": c.att_gaps_over_50ms}
        return rec
    finally:
        c.m.close()


def record_bridge(speed: float = 2.0, scenario: str = "hover", script=None, params_file=None) -> dict:
    """Run the script (``script(url)``, this module's :func:`run` by default) against a fresh
    ``sim-bridge run`` (real time × ``speed``, free UDP port; ``params_file``: a QGC .params
    file it loads at start, as PX4 is given it)."""
    import os
    import signal
    import subprocess

    from ..processes import free_udp_port
    from .harness import REPO

    port = free_udp_port()
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.cli", "run", "--scenario", scenario,
                             "--speed", str(speed), "--link", f"udpout://127.0.0.1:{port}"]
                            + (["--load-params", str(params_file)] if params_file else []),
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        return (script or run)(f"udpin:127.0.0.1:{port}")
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.communicate()


def record_px4(px4=None, script=None) -> dict:
    """Run the script (``script(url)``, this module's :func:`run` by default) against PX4 SITL:
    ``px4`` a running ``Px4Sitl`` (EKF aligned), or None to start PX4 SIH with the F450
    settings here (and stop it after)."""
    from sim_bridge.px4_sitl import OFFBOARD_UDP_PORT, Px4Sitl
    url = f"udpin:127.0.0.1:{OFFBOARD_UDP_PORT}"
    if px4 is not None:
        return (script or run)(url)
    px4 = Px4Sitl("sih", f450=True).start()
    try:
        px4.wait_ekf(90)
        return (script or run)(url)
    finally:
        px4.stop()


def record_px4_hil(speed: float = 2.0, scenario: str = "hover", script=None, out_dir=None) -> dict:
    """Run the script against PX4 v1.15 SITL (extsim) flying the bridge's vehicle in lockstep
    (``sim-bridge hil --lockstep --speed``, firmware_params/px4_sitl_f450.params): PX4's clock is
    the simulator's, so its timings do not depend on the machine's load as PX4 SIH's do."""
    import tempfile
    from pathlib import Path

    from sim_bridge.px4_session import Px4HilSession
    from sim_bridge.px4_sitl import OFFBOARD_UDP_PORT

    out = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="px4-probe-hil."))
    with Px4HilSession(out, scenario=scenario, speed=speed):
        return (script or run)(f"udpin:127.0.0.1:{OFFBOARD_UDP_PORT}")


def main(argv=None) -> int:
    from sim_bridge.px4_session import DEFAULT_PARAMS

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--target", choices=("px4-hil", "px4", "bridge"), required=True,
                    help="px4-hil: PX4 SITL flying the bridge's F450 in lockstep (the differential test's); "
                         "px4: PX4 SIH (F450), real time; bridge: sim-bridge run")
    ap.add_argument("--speed", type=float, default=2.0, help="bridge speed (vehicle s per wall s)")
    a = ap.parse_args(argv)
    try:
        if a.target == "px4":
            rec = record_px4()
        elif a.target == "px4-hil":
            rec = record_px4_hil(a.speed)
        else:
            rec = record_bridge(a.speed, params_file=DEFAULT_PARAMS)
    except ProbeError as exc:
        print(f"px4_probe: {exc}", file=sys.stderr)
        return 1
    json.dump(rec, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())

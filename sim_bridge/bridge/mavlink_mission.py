"""PX4's mavlink_mission (v1.15 ``src/modules/mavlink/mavlink_mission.cpp``): the MAVLink mission
protocol: upload (MISSION_COUNT → MISSION_REQUEST(_INT) per item → MISSION_ACK), download
(MISSION_REQUEST_LIST → MISSION_COUNT → MISSION_ITEM(_INT) per request → the client's ACK),
MISSION_CLEAR_ALL, MISSION_SET_CURRENT, MISSION_CURRENT, MISSION_ITEM_REACHED; the navigator's
AUTO.MISSION flight is mission.py.

As PX4: one transfer at a time for the vehicle; items are parsed as PX4 parses them (the same
commands and frames; UNSUPPORTED, UNSUPPORTED_FRAME, INVALID_PARAM1 as PX4 answers) and stored
as PX4 stores them, so a download gives back what PX4 would (e.g. NAV_TAKEOFF's param1-3 as 0);
a refused upload leaves the stored mission as it was; an upload of count 0 clears. A link
starts in float mode (the first request of an upload is MISSION_REQUEST, observed on PX4
v1.15.3 SITL) and switches to int mode for good on a MISSION_ITEM_INT or MISSION_REQUEST_INT.
Retries (the request again after 250 ms) and the 5 s protocol timeout run on the vehicle
clock. MISSION_CURRENT goes out every 1 s (PX4 SITL's onboard link: 1 Hz, observed) and at once on a
change; MISSION_ITEM_REACHED on a change, then again with each MISSION_CURRENT, 10 times.
MAV_CMD_DO_SET_MISSION_CURRENT is answered UNSUPPORTED (PX4 v1.15.3 SITL on its onboard
link, observed). Where it differs: MISSION_ACK / MISSION_COUNT carry no opaque_id (the pymavlink dialect the
project uses predates it), the storage is in memory (PX4: dataman on the SD card).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .px4_defs import M

RETRY_US = 250_000
PROTOCOL_TIMEOUT_US = 5_000_000
MISSION_CURRENT_INTERVAL_US = 1_000_000
#: PX4 SITL's dataman takes more than 60000 items (observed); MAX_COUNT here
MAX_COUNT = 65534

_GLOBAL = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT)
_GLOBAL_INT = (M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
_GLOBAL_CMDS = {
    M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_LAND,
    M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LOITER_TO_ALT, M.MAV_CMD_NAV_ROI, M.MAV_CMD_DO_SET_ROI,
    M.MAV_CMD_DO_SET_ROI_LOCATION, M.MAV_CMD_NAV_VTOL_TAKEOFF, M.MAV_CMD_NAV_VTOL_LAND, M.MAV_CMD_CONDITION_GATE,
    M.MAV_CMD_NAV_FENCE_RETURN_POINT, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
    M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION, M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
    M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, M.MAV_CMD_NAV_RALLY_POINT,
}
_MISSION_FRAME_CMDS = {
    M.MAV_CMD_DO_JUMP, M.MAV_CMD_NAV_ROI, M.MAV_CMD_DO_SET_ROI, M.MAV_CMD_DO_WINCH, M.MAV_CMD_DO_GRIPPER,
    M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_DO_SET_HOME, M.MAV_CMD_DO_LAND_START, M.MAV_CMD_DO_TRIGGER_CONTROL,
    M.MAV_CMD_DO_DIGICAM_CONTROL, M.MAV_CMD_DO_MOUNT_CONFIGURE, M.MAV_CMD_DO_MOUNT_CONTROL, 1000,   # gimbal pitch/yaw
    534, 1001, M.MAV_CMD_IMAGE_START_CAPTURE, M.MAV_CMD_IMAGE_STOP_CAPTURE, M.MAV_CMD_VIDEO_START_CAPTURE,
    M.MAV_CMD_VIDEO_STOP_CAPTURE, M.MAV_CMD_DO_CONTROL_VIDEO, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST,
    M.MAV_CMD_OBLIQUE_SURVEY, M.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL, M.MAV_CMD_SET_CAMERA_MODE, 534,
    M.MAV_CMD_DO_VTOL_TRANSITION, M.MAV_CMD_NAV_DELAY, M.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    M.MAV_CMD_DO_SET_ROI_WPNEXT_OFFSET, M.MAV_CMD_DO_SET_ROI_NONE, M.MAV_CMD_CONDITION_DELAY,
    M.MAV_CMD_CONDITION_DISTANCE, 187,   # DO_SET_ACTUATOR
}


def _wrap_deg(deg: float) -> float:
    """PX4 stores yaw as wrap_2pi(radians(param4)) and gives back degrees of it."""
    if not math.isfinite(deg):
        return deg
    r = math.radians(deg) % (2.0 * math.pi)
    return math.degrees(r)


@dataclass
class StoredItem:
    command: int
    frame: int
    params: tuple[float, float, float, float]
    x: int | float
    y: int | float
    z: float
    autocontinue: int


def _int(v: float) -> int:
    return int(v) if math.isfinite(v) else -1


def parse_item(msg, int_mode: bool) -> tuple[int, StoredItem | None]:
    """PX4's parse_mavlink_mission_item + format_mavlink_mission_item: (MAV_MISSION_RESULT, what
    a download gives back)."""
    fr, cmd = msg.frame, msg.command
    p1, p2, p3, p4 = msg.param1, msg.param2, msg.param3, msg.param4
    if fr in _GLOBAL or (int_mode and fr in _GLOBAL_INT):
        if cmd not in _GLOBAL_CMDS:
            return M.MAV_MISSION_UNSUPPORTED, None
        if cmd in (M.MAV_CMD_NAV_ROI, M.MAV_CMD_DO_SET_ROI) and _int(p1) not in (M.MAV_ROI_LOCATION, M.MAV_ROI_NONE):
            return M.MAV_MISSION_INVALID_PARAM1, None
        if cmd == M.MAV_CMD_NAV_WAYPOINT:
            params = (p1, p2, 0.0, _wrap_deg(p4))
        elif cmd == M.MAV_CMD_NAV_LOITER_UNLIM:
            params = (0.0, 0.0, p3, _wrap_deg(p4))
        elif cmd == M.MAV_CMD_NAV_LOITER_TIME:
            params = (p1, float(p2 > 0), p3, float(p4 > 0))
        elif cmd == M.MAV_CMD_NAV_LAND:
            params = (0.0, p2, 0.0, _wrap_deg(p4))
        elif cmd in (M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_VTOL_TAKEOFF, M.MAV_CMD_NAV_VTOL_LAND):
            params = (0.0, 0.0, 0.0, _wrap_deg(p4))
        elif cmd == M.MAV_CMD_NAV_LOITER_TO_ALT:
            params = (float(p1 > 0), p2, 0.0, float(p4 > 0))
        elif cmd in (M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
            params = (float(_int(p1 + 0.5)), 0.0, 0.0, 0.0)
        elif cmd in (M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION):
            params = (p1, 0.0, 0.0, 0.0)
        else:
            params = (0.0, 0.0, 0.0, 0.0)
        rel = fr in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        if int_mode or fr in _GLOBAL_INT:
            x, y = int(msg.x), int(msg.y)
            frame = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT if rel else M.MAV_FRAME_GLOBAL_INT
        else:
            x, y = float(msg.x), float(msg.y)
            frame = M.MAV_FRAME_GLOBAL_RELATIVE_ALT if rel else M.MAV_FRAME_GLOBAL
        return M.MAV_MISSION_ACCEPTED, StoredItem(cmd, frame, params, x, y, float(msg.z), int(msg.autocontinue))
    if fr == M.MAV_FRAME_MISSION:
        if cmd not in _MISSION_FRAME_CMDS:
            return M.MAV_MISSION_UNSUPPORTED, None
        if cmd in (M.MAV_CMD_NAV_ROI, M.MAV_CMD_DO_SET_ROI) and _int(p1) not in (
                M.MAV_ROI_NONE, M.MAV_ROI_WPNEXT, M.MAV_ROI_WPINDEX):
            return M.MAV_MISSION_INVALID_PARAM1, None
        return M.MAV_MISSION_ACCEPTED, StoredItem(cmd, fr, (p1, p2, p3, p4), msg.x, msg.y, float(msg.z),
                                                  int(msg.autocontinue))
    return M.MAV_MISSION_UNSUPPORTED_FRAME, None


@dataclass
class MissionState:
    """The vehicle's missions (per MAV_MISSION_TYPE) and the one transfer in progress."""

    items: dict[int, list[StoredItem]] = field(default_factory=lambda: {0: [], 1: [], 2: []})
    current_seq: int = 0
    state: str = "idle"              # idle | getlist (upload) | sendlist (download)
    link: int | None = None
    partner: tuple[int, int] = (0, 0)
    mission_type: int = 0
    transfer_seq: int = 0
    transfer_count: int = 0
    transfer_items: list[StoredItem] = field(default_factory=list)
    transfer_current: int = -1
    last_sent_us: int = 0
    last_recv_us: int = 0
    int_mode: dict[int, bool] = field(default_factory=dict)
    next_current_us: dict[int, int] = field(default_factory=dict)
    last_reached: int = -1
    reached_repeats: int = 0
    #: mission progress as the navigator reports it (mission.py): started / finished
    started: bool = False
    finished: bool = False


class MavlinkMission:
    """PX4's MavlinkMissionManager (one per vehicle here: the bridge's links share it, as PX4's
    instances share the dataman)."""

    def _mission_init(self) -> None:
        self.mis = MissionState()

    # ---------------------------------------------------------------- helpers
    def _mis_targets_us(self, msg) -> bool:
        return msg.target_system == self.sysid and msg.target_component in (self.compid, M.MAV_COMP_ID_MISSIONPLANNER,
                                                                             M.MAV_COMP_ID_ALL)

    def _mis_ack(self, link, sysid, compid, result, mission_type=None) -> None:
        mt = self.mis.mission_type if mission_type is None else mission_type
        self.emit(link, M.MAVLink_mission_ack_message(sysid, compid, result, mt))

    def _mis_int(self, link) -> bool:
        return self.mis.int_mode.get(link, False)

    def _mis_request(self, seq: int) -> None:
        s = self.mis
        s.last_sent_us = self.t_us
        sysid, compid = s.partner
        if self._mis_int(s.link):
            self.emit(s.link, M.MAVLink_mission_request_int_message(sysid, compid, seq, s.mission_type))
        else:
            self.emit(s.link, M.MAVLink_mission_request_message(sysid, compid, seq, s.mission_type))

    def mission_state_code(self) -> int:
        """MISSION_CURRENT.mission_state as PX4 v1.15 reports it (0 until the mission has been
        started: PX4's mission result is not valid before, observed)."""
        s = self.mis
        if not s.items[0] or not s.started:
            return M.MISSION_STATE_UNKNOWN
        if s.finished:
            return M.MISSION_STATE_COMPLETE
        if self.mode == "AUTO_MISSION":
            return M.MISSION_STATE_ACTIVE
        if self.mode == "AUTO_LOITER":
            return M.MISSION_STATE_PAUSED
        return M.MISSION_STATE_UNKNOWN

    def _mission_current_msg(self):
        n = len(self.mis.items[0])
        return M.MAVLink_mission_current_message(self.mis.current_seq, n if n > 0 else 65535,
                                                 self.mission_state_code(), 0)

    def set_mission_current(self, seq: int) -> None:
        """The navigator's (or a client's) new current item: MISSION_CURRENT at once."""
        if seq != self.mis.current_seq:
            self.mis.current_seq = seq
            self.emit(None, self._mission_current_msg())

    def mission_item_reached(self, seq: int) -> None:
        s = self.mis
        s.last_reached = seq
        s.reached_repeats = 0
        self.emit(None, M.MAVLink_mission_item_reached_message(seq))

    def _mission_send(self) -> None:
        """Per control period: the periodic MISSION_CURRENT (+ reached repeats), retries, timeouts."""
        s = self.mis
        now = self.t_us
        for i in range(len(self.links)):
            due = s.next_current_us.get(i, 0)
            if now >= due:
                s.next_current_us[i] = (now // MISSION_CURRENT_INTERVAL_US + 1) * MISSION_CURRENT_INTERVAL_US
                self.emit(i, self._mission_current_msg())
                if s.items[0] and s.last_reached >= 0 and s.reached_repeats < 10:
                    self.emit(i, M.MAVLink_mission_item_reached_message(s.last_reached))
                    if i == len(self.links) - 1:
                        s.reached_repeats += 1
        if s.state == "getlist" and s.last_sent_us and now - s.last_sent_us > RETRY_US:
            self._mis_request(s.transfer_seq)
        elif s.state != "idle" and s.last_recv_us and now - s.last_recv_us > PROTOCOL_TIMEOUT_US:
            self.statustext("Operation timeout", M.MAV_SEVERITY_CRITICAL)
            s.state = "idle"

    # ---------------------------------------------------------------- handlers
    def _on_mission_request_list(self, link, msg):
        if not self._mis_targets_us(msg):
            return None
        s = self.mis
        if s.state == "sendlist" and s.transfer_seq == s.transfer_count:
            s.state = "idle"            # all sent, the client's ACK lost: a new list may start
        mt = getattr(msg, "mission_type", 0)
        if s.state == "idle" or (s.state == "sendlist" and s.mission_type == mt and s.link == link
                                 and s.partner == (msg.get_srcSystem(), msg.get_srcComponent())):
            s.last_recv_us = self.t_us
            s.state = "sendlist"
            s.mission_type = mt
            s.link = link
            s.partner = (msg.get_srcSystem(), msg.get_srcComponent())
            s.transfer_seq = 0
            s.transfer_count = len(s.items.get(mt, []))
            s.last_sent_us = self.t_us
            self.emit(link, M.MAVLink_mission_count_message(*s.partner, s.transfer_count, mt))
        else:
            self.statustext("Mission download request ignored, already active", M.MAV_SEVERITY_INFO)
        return None

    def _on_mission_request(self, link, msg):
        self.mis.int_mode[link] = False
        return self._mission_request_both(link, msg)

    def _on_mission_request_int(self, link, msg):
        self.mis.int_mode[link] = True
        return self._mission_request_both(link, msg)

    def _mission_request_both(self, link, msg):
        if not self._mis_targets_us(msg):
            return None
        s = self.mis
        if (msg.get_srcSystem(), msg.get_srcComponent()) != s.partner:
            self.statustext("WPM: REJ. CMD: partner id mismatch", M.MAV_SEVERITY_CRITICAL)
            return None
        if s.state == "idle":
            return None                 # PX4 ignores it silently
        if s.state != "sendlist":
            self.statustext("WPM: REJ. CMD: Busy", M.MAV_SEVERITY_CRITICAL)
            return None
        if getattr(msg, "mission_type", 0) != s.mission_type:
            return None
        s.last_recv_us = self.t_us
        seq = msg.seq
        if seq == s.transfer_seq and s.transfer_seq < s.transfer_count:
            s.transfer_seq += 1
        elif seq == s.transfer_seq - 1:
            pass                        # again
        else:
            s.state = "idle"
            self._mis_ack(link, *s.partner, M.MAV_MISSION_ERROR)
            self.statustext("WPM: REJ. CMD: Req. WP was unexpected", M.MAV_SEVERITY_CRITICAL)
            return None
        items = s.items.get(s.mission_type, [])
        if seq >= len(items):
            s.state = "idle"
            self._mis_ack(link, *s.partner, M.MAV_MISSION_ERROR)
            return None
        it = items[seq]
        cur = int(s.current_seq == seq)
        args = (*s.partner, seq, it.frame, it.command, cur, it.autocontinue, *it.params)
        if self._mis_int(link):
            x = it.x if isinstance(it.x, int) else int(round(it.x * 1e7)) if it.frame in _GLOBAL else int(round(it.x))
            y = it.y if isinstance(it.y, int) else int(round(it.y * 1e7)) if it.frame in _GLOBAL else int(round(it.y))
            frame = it.frame
            if it.frame == M.MAV_FRAME_GLOBAL:
                frame = M.MAV_FRAME_GLOBAL_INT
            elif it.frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT:
                frame = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
            args = (*s.partner, seq, frame, it.command, cur, it.autocontinue, *it.params)
            self.emit(link, M.MAVLink_mission_item_int_message(*args, x, y, it.z, s.mission_type))
        else:
            x = it.x * 1e-7 if isinstance(it.x, int) and it.frame in _GLOBAL_INT else float(it.x)
            y = it.y * 1e-7 if isinstance(it.y, int) and it.frame in _GLOBAL_INT else float(it.y)
            frame = {M.MAV_FRAME_GLOBAL_INT: M.MAV_FRAME_GLOBAL,
                     M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: M.MAV_FRAME_GLOBAL_RELATIVE_ALT}.get(it.frame, it.frame)
            args = (*s.partner, seq, frame, it.command, cur, it.autocontinue, *it.params)
            self.emit(link, M.MAVLink_mission_item_message(*args, x, y, it.z, s.mission_type))
        s.last_sent_us = self.t_us
        return None

    def _on_mission_count(self, link, msg):
        if not self._mis_targets_us(msg):
            return None
        s = self.mis
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        mt = getattr(msg, "mission_type", 0)
        if s.state == "idle":
            s.last_recv_us = self.t_us
            s.link, s.partner, s.mission_type = link, src, mt
            if mt not in (0, 1, 2):
                self._mis_ack(link, *src, M.MAV_MISSION_INVALID)
                return None
            if msg.count > MAX_COUNT:
                self._mis_ack(link, *src, M.MAV_MISSION_NO_SPACE)
                return None
            if msg.count == 0:
                s.items[mt] = []
                if mt == 0:
                    s.current_seq = 0
                    s.started = s.finished = False
                    s.last_reached = -1
                self._mis_ack(link, *src, M.MAV_MISSION_ACCEPTED)
                return None
            s.state = "getlist"
            s.transfer_seq = 0
            s.transfer_count = msg.count
            s.transfer_items = []
            s.transfer_current = -1
        elif s.state == "getlist":
            s.last_recv_us = self.t_us
            if src != s.partner:
                self._mis_ack(link, *src, M.MAV_MISSION_ERROR)
                return None
            if s.transfer_seq != 0:
                self.statustext("WPM: REJ. CMD: Busy", M.MAV_SEVERITY_CRITICAL)
                self._mis_ack(link, *s.partner, M.MAV_MISSION_ERROR)
                return None
        else:
            self.statustext("WPM: IGN MISSION_COUNT: Busy", M.MAV_SEVERITY_CRITICAL)
            self._mis_ack(link, *src, M.MAV_MISSION_ERROR)
            return None
        self._mis_request(s.transfer_seq)
        return None

    def _on_mission_item(self, link, msg):
        self.mis.int_mode[link] = False
        return self._mission_item_both(link, msg)

    def _on_mission_item_int(self, link, msg):
        self.mis.int_mode[link] = True
        return self._mission_item_both(link, msg)

    def _mission_item_both(self, link, msg):
        if not self._mis_targets_us(msg):
            return None
        s = self.mis
        if (msg.get_srcSystem(), msg.get_srcComponent()) != s.partner:
            self.statustext("REJ. MIS ITEM: partner id mismatch", M.MAV_SEVERITY_CRITICAL)
            return None
        if getattr(msg, "mission_type", 0) != s.mission_type:
            self._mis_ack(link, *s.partner, M.MAV_MISSION_ERROR)
            return None
        if s.state == "getlist":
            s.last_recv_us = self.t_us
            if msg.seq != s.transfer_seq:
                return None             # not the expected one: ignored
        elif s.state == "idle":
            if s.transfer_seq == msg.seq + 1:
                self._mis_ack(link, *s.partner, M.MAV_MISSION_ACCEPTED)    # our last ACK was lost
            else:
                self.statustext("IGN MISSION_ITEM: No transfer", M.MAV_SEVERITY_CRITICAL)
                self._mis_ack(link, *s.partner, M.MAV_MISSION_ERROR)
            return None
        else:
            self.statustext("IGN MISSION_ITEM: Busy", M.MAV_SEVERITY_CRITICAL)
            self._mis_ack(link, *s.partner, M.MAV_MISSION_ERROR)
            return None
        result, item = parse_item(msg, self._mis_int(link))
        if result != M.MAV_MISSION_ACCEPTED:
            self.statustext("IGN MISSION_ITEM: Invalid item", M.MAV_SEVERITY_CRITICAL)
            self._mis_ack(link, *s.partner, result)
            s.state = "idle"
            return None
        if s.mission_type == 0 and item.command in (
                M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
                M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, M.MAV_CMD_NAV_RALLY_POINT):
            self._mis_ack(link, *s.partner, M.MAV_MISSION_ERROR)
            s.state = "idle"
            return None
        s.transfer_items.append(item)
        if msg.current:
            s.transfer_current = msg.seq
        s.transfer_seq = msg.seq + 1
        if s.transfer_seq == s.transfer_count:
            s.items[s.mission_type] = s.transfer_items
            if s.mission_type == 0:
                s.current_seq = max(s.transfer_current, 0)
                s.started = s.finished = False
                s.last_reached = -1
                self._mission_uploaded()
            s.state = "idle"
            self._mis_ack(link, *s.partner, M.MAV_MISSION_ACCEPTED)
        else:
            self._mis_request(s.transfer_seq)
        return None

    def _on_mission_ack(self, link, msg):
        if not self._mis_targets_us(msg):
            return None
        s = self.mis
        if (msg.get_srcSystem(), msg.get_srcComponent()) != s.partner:
            self.statustext("REJ. WP CMD: partner id mismatch", M.MAV_SEVERITY_CRITICAL)
            return None
        if s.state == "sendlist" and s.mission_type == getattr(msg, "mission_type", 0):
            s.last_recv_us = self.t_us
            s.state = "idle"
        elif s.state == "getlist":
            if msg.type == M.MAV_MISSION_UNSUPPORTED:
                s.int_mode[link] = not self._mis_int(link)
                self._mis_request(s.transfer_seq)
            elif msg.type == M.MAV_MISSION_OPERATION_CANCELLED:
                s.state = "idle"
        return None

    def _on_mission_clear_all(self, link, msg):
        if not self._mis_targets_us(msg):
            return None
        s = self.mis
        if s.state != "idle":
            self.statustext("WPM: IGN CLEAR CMD: Busy", M.MAV_SEVERITY_CRITICAL)
            return None
        mt = getattr(msg, "mission_type", 0)
        s.mission_type = mt
        for k in ((0, 1, 2) if mt == M.MAV_MISSION_TYPE_ALL else (mt,)):
            if k in s.items:
                s.items[k] = []
        if mt in (0, M.MAV_MISSION_TYPE_ALL):
            s.current_seq = 0
            s.started = s.finished = False
            s.last_reached = -1
            self._mission_uploaded()
        self._mis_ack(link, msg.get_srcSystem(), msg.get_srcComponent(), M.MAV_MISSION_ACCEPTED, mt)
        return None

    def _on_mission_set_current(self, link, msg):
        if not self._mis_targets_us(msg):
            return None
        s = self.mis
        if s.state != "idle":
            self.statustext("WPM: IGN WP CURR CMD: Busy", M.MAV_SEVERITY_CRITICAL)
            return None
        if msg.seq < len(s.items[0]):
            self._mission_jump_to(msg.seq)
        else:
            self.statustext("WPM: WP CURR CMD: Not in list", M.MAV_SEVERITY_CRITICAL)
        return None

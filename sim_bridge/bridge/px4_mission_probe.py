"""One mission-protocol script, run against real PX4 SITL and against ``sim-bridge run``: the
differential test (tests/test_px4_differential.py) requires the same answers from both.

    python -m sim_bridge.bridge.px4_mission_probe --target bridge
    python -m sim_bridge.bridge.px4_mission_probe --target px4     # starts PX4 SIH (F450)

What it records (pymavlink, as a ground station speaks the protocol; every step waits for the
answer, wall time only bounds the waits), on the ground and disarmed:

* clear (MISSION_CLEAR_ALL) → its MISSION_ACK; an empty download (MISSION_COUNT 0);
* an upload of a small mission (takeoff, waypoint with hold, loiter-time, land; MISSION_ITEM_INT,
  MAV_FRAME_GLOBAL_RELATIVE_ALT_INT): what the vehicle requests (MISSION_REQUEST_INT / MISSION_REQUEST
  and the seqs, in order) and the final MISSION_ACK; then its download, item by item, compared
  field by field with what was sent;
* refused uploads: an unsupported command (DO_SET_SERVO), an unsupported frame (LOCAL_NED), too many
  items; what the vehicle keeps afterwards (the previous mission, still whole);
* a MISSION_ITEM_INT with no transfer; a download request out of range;
* MISSION_SET_CURRENT and MAV_CMD_DO_SET_MISSION_CURRENT: the MISSION_CURRENT that follows (seq,
  total, mission_state), and MISSION_CURRENT's rate;
* DO_SET_MODE to AUTO.MISSION with a mission (disarmed) and, after an upload of count 0, without.

pymavlink's common dialect has no opaque_id / mission_id fields (MAVLink 2 extensions newer
than it), so those are not compared.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

HOME_LAT_E7, HOME_LON_E7 = 473977420, 85455940      # PX4 SITL's default home (Zurich)

MISSION_RESULTS = {i: e.name.replace("MAV_MISSION_", "") for i, e in M.enums["MAV_MISSION_RESULT"].items()}
CMD_RESULTS = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED"}
GLOBAL_REL_INT = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


class ProbeError(RuntimeError):
    pass


def small_mission(lat_e7: int = HOME_LAT_E7, lon_e7: int = HOME_LON_E7) -> list[dict]:
    """takeoff 3 m, a waypoint 4 m north (hold 1 s, acceptance 0.5 m), loiter 2 s 4 m north-east, land."""
    dlat = int(round(4.0 / 111194.9 * 1e7))          # 4 m of latitude
    dlon = int(round(4.0 / (111194.9 * math.cos(math.radians(lat_e7 * 1e-7))) * 1e7))
    nan = float("nan")
    return [
        dict(command=M.MAV_CMD_NAV_TAKEOFF, frame=GLOBAL_REL_INT, params=(0.0, 0.0, 0.0, nan), x=lat_e7, y=lon_e7, z=3.0),
        dict(command=M.MAV_CMD_NAV_WAYPOINT, frame=GLOBAL_REL_INT, params=(1.0, 0.5, 0.0, nan), x=lat_e7 + dlat, y=lon_e7,
             z=3.0),
        dict(command=M.MAV_CMD_NAV_LOITER_TIME, frame=GLOBAL_REL_INT, params=(2.0, 0.0, 0.0, 0.0), x=lat_e7 + dlat,
             y=lon_e7 + dlon, z=3.0),
        dict(command=M.MAV_CMD_NAV_LAND, frame=GLOBAL_REL_INT, params=(0.0, 0.0, 0.0, nan), x=lat_e7 + dlat,
             y=lon_e7 + dlon, z=0.0),
    ]


class MissionClient:
    def __init__(self, url: str, wall_timeout_scale: float = 1.0):
        self.m = mavutil.mavlink_connection(url, source_system=245, source_component=190, dialect="common")
        self.scale = wall_timeout_scale
        self.target = (1, 1)
        self.inbox: list = []
        self.t_ms = 0
        self.custom_mode = None

    def _take(self, msg) -> None:
        t = msg.get_type()
        if t == "BAD_DATA":
            return
        tb = getattr(msg, "time_boot_ms", None)
        if tb is not None and t in ("ATTITUDE", "LOCAL_POSITION_NED"):
            self.t_ms = max(self.t_ms, tb)
        if t == "HEARTBEAT" and msg.get_srcComponent() == 1 and msg.autopilot == M.MAV_AUTOPILOT_PX4:
            self.target = (msg.get_srcSystem(), 1)
            self.custom_mode = msg.custom_mode
        if t.startswith("MISSION_") or t in ("COMMAND_ACK", "STATUSTEXT"):
            self.inbox.append(msg)

    def wait(self, pred, wall_s: float, what: str):
        """The first message in the inbox (arrived since the last clear) for which pred is true."""
        deadline = time.monotonic() + wall_s * self.scale
        while True:
            for i, msg in enumerate(self.inbox):
                if pred(msg):
                    del self.inbox[: i + 1]
                    return msg
            if time.monotonic() > deadline:
                return None
            msg = self.m.recv_match(blocking=True, timeout=0.05)
            while msg is not None:
                self._take(msg)
                msg = self.m.recv_match(blocking=False)

    def drain(self) -> None:
        msg = self.m.recv_match(blocking=False)
        while msg is not None:
            self._take(msg)
            msg = self.m.recv_match(blocking=False)
        self.inbox = [m for m in self.inbox if m.get_type() == "MISSION_CURRENT"][-1:]

    def connect(self, wall_s: float = 30.0) -> None:
        if self.wait(lambda m: False, 0.0, "") is None and self.custom_mode is None:
            deadline = time.monotonic() + wall_s
            while self.custom_mode is None and time.monotonic() < deadline:
                msg = self.m.recv_match(blocking=True, timeout=0.1)
                if msg is not None:
                    self._take(msg)
        if self.custom_mode is None:
            raise ProbeError("no PX4 heartbeat")

    # --------------------------------------------------------------------------- helpers
    def ack_of(self, wall_s=3.0):
        a = self.wait(lambda m: m.get_type() == "MISSION_ACK", wall_s, "MISSION_ACK")
        return None if a is None else MISSION_RESULTS.get(a.type, a.type)

    def upload(self, items: list[dict], count: int | None = None, mission_type: int = 0,
               max_requests: int = 50) -> dict:
        """A ground station's upload: MISSION_COUNT, then each requested item; what the vehicle asked."""
        self.drain()
        n = len(items) if count is None else count
        self.m.mav.mission_count_send(*self.target, n, mission_type, 0)
        requests: list[tuple[str, int]] = []
        for _ in range(n + 2):
            if len(requests) >= max_requests:       # a ground station gives up: MISSION_ACK CANCELLED
                self.m.mav.mission_ack_send(*self.target, M.MAV_MISSION_OPERATION_CANCELLED, mission_type)
                return {"requests": requests[:3], "ack": f"cancelled by us after {len(requests)} requests"}
            msg = self.wait(lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"),
                            3.0, "request/ack")
            if msg is None:
                return {"requests": requests, "ack": None}
            if msg.get_type() == "MISSION_ACK":
                return {"requests": requests, "ack": MISSION_RESULTS.get(msg.type, msg.type),
                        "ack_mission_type": msg.mission_type}
            requests.append((msg.get_type(), msg.seq))
            it = items[msg.seq] if msg.seq < len(items) else items[-1]
            p = it["params"]
            self.m.mav.mission_item_int_send(*self.target, msg.seq, it["frame"], it["command"], int(msg.seq == 0), 1,
                                             p[0], p[1], p[2], p[3], it["x"], it["y"], it["z"], mission_type)
        return {"requests": requests, "ack": "no end"}

    def download(self, mission_type: int = 0, bad_seq: bool = False) -> dict:
        self.drain()
        self.m.mav.mission_request_list_send(*self.target, mission_type)
        c = self.wait(lambda m: m.get_type() == "MISSION_COUNT", 3.0, "MISSION_COUNT")
        if c is None:
            return {"count": None}
        out = {"count": c.count, "count_mission_type": c.mission_type, "items": []}
        if bad_seq:
            self.m.mav.mission_request_int_send(*self.target, c.count + 3, mission_type)
            out["bad_seq_answer"] = self.ack_of()
            return out
        for seq in range(c.count):
            self.m.mav.mission_request_int_send(*self.target, seq, mission_type)
            it = self.wait(lambda m: m.get_type() in ("MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK"), 3.0, "item")
            if it is None or it.get_type() == "MISSION_ACK":
                out["items"].append(None if it is None else ("ACK", MISSION_RESULTS.get(it.type, it.type)))
                break
            out["items"].append({"type": it.get_type(), "seq": it.seq, "command": it.command, "frame": it.frame,
                                 "current": it.current, "autocontinue": it.autocontinue,
                                 "params": [None if math.isnan(v) else round(v, 4)
                                            for v in (it.param1, it.param2, it.param3, it.param4)],
                                 "x": it.x, "y": it.y, "z": round(it.z, 3)})
        self.m.mav.mission_ack_send(*self.target, M.MAV_MISSION_ACCEPTED, mission_type, 0)
        return out

    def mission_current(self, wall_s=3.0) -> dict | None:
        self.inbox = [m for m in self.inbox if m.get_type() != "MISSION_CURRENT"]
        mc = self.wait(lambda m: m.get_type() == "MISSION_CURRENT", wall_s, "MISSION_CURRENT")
        if mc is None:
            return None
        return {"seq": mc.seq, "total": mc.total, "mission_state": getattr(mc, "mission_state", None), "mission_mode": getattr(mc, "mission_mode", None),
}

    def command(self, cmd, *p, wall_s=3.0) -> str | None:
        p = list(p) + [0.0] * (7 - len(p))
        self.inbox = [m for m in self.inbox if m.get_type() != "COMMAND_ACK"]
        self.m.mav.command_long_send(*self.target, cmd, 0, *p)
        a = self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, wall_s, "COMMAND_ACK")
        return None if a is None else CMD_RESULTS.get(a.result, a.result)

    def mission_current_rate_hz(self, wall_s: float = 5.0) -> float:
        """1 / the median interval between MISSION_CURRENTs, on the vehicle clock (ATTITUDE's)."""
        stamps = []
        deadline = time.monotonic() + wall_s * self.scale
        while time.monotonic() < deadline:
            msg = self.m.recv_match(blocking=True, timeout=0.05)
            if msg is None:
                continue
            self._take(msg)
            if msg.get_type() == "MISSION_CURRENT":
                stamps.append(self.t_ms)
        iv = sorted(b - a for a, b in zip(stamps, stamps[1:]) if b > a)
        self.mission_current_intervals_ms = iv
        return 1000.0 / iv[len(iv) // 2] if iv else 0.0


def record(c: MissionClient) -> dict:
    rec: dict = {}
    c.connect()
    c.drain()
    c.m.mav.mission_clear_all_send(*c.target, 0)
    rec["clear_ack"] = c.ack_of()
    rec["empty_download"] = c.download()
    rec["mission_current_empty"] = c.mission_current()
    mission = small_mission()
    rec["upload"] = c.upload(mission)
    down = c.download()
    rec["download"] = down
    rec["download_matches_upload"] = (
        down["count"] == len(mission) and all(
            isinstance(d, dict) and d["command"] == s["command"] and d["frame"] == s["frame"] and d["x"] == s["x"]
            and d["y"] == s["y"] and abs(d["z"] - s["z"]) < 1e-3 for d, s in zip(down["items"], mission)))
    rec["mission_current_loaded"] = c.mission_current()
    rec["mission_current_rate_hz"] = round(c.mission_current_rate_hz(), 2)
    rec["mission_current_intervals_ms"] = c.mission_current_intervals_ms
    # refusals: the stored mission stays
    bad_cmd = [dict(mission[0]), dict(mission[1], command=M.MAV_CMD_DO_SET_SERVO, frame=M.MAV_FRAME_MISSION), mission[3]]
    rec["upload_unsupported_command"] = c.upload(bad_cmd)
    bad_frame = [mission[0], dict(mission[1], frame=M.MAV_FRAME_LOCAL_NED), mission[3]]
    rec["upload_unsupported_frame"] = c.upload(bad_frame)
    rec["upload_too_many"] = c.upload(mission, count=65535, max_requests=5)
    rec["upload_after_cancel"] = c.upload(mission)
    rec["count_after_refusals"] = c.download()["count"]
    c.drain()
    c.m.mav.mission_item_int_send(*c.target, 0, GLOBAL_REL_INT, M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                  HOME_LAT_E7, HOME_LON_E7, 3.0, 0)
    rec["item_without_transfer"] = c.ack_of()
    rec["download_out_of_range"] = c.download(bad_seq=True).get("bad_seq_answer")
    c.drain()
    c.m.mav.mission_set_current_send(*c.target, 2)
    rec["set_current_2"] = c.mission_current()
    # the MISSION_CURRENT right after may be one sent before the change: wait for the new seq
    if rec["set_current_2"] and rec["set_current_2"]["seq"] != 2:
        rec["set_current_2"] = c.mission_current()
    rec["do_set_mission_current_1"] = c.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, 1.0)
    mc = c.mission_current()
    if mc and mc["seq"] != 1:
        mc = c.mission_current()
    rec["after_do_set_mission_current_1"] = mc
    rec["mode_mission_with_mission"] = c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4)
    rec["mode_after"] = c.custom_mode
    rec["mode_loiter_back"] = c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)
    rec["upload_count_0"] = c.upload([], count=0)
    rec["count_after_count_0"] = c.download()["count"]
    rec["mission_current_after_count_0"] = c.mission_current()
    rec["mode_mission_without_mission"] = c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4)
    c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)
    rec["fence_download"] = c.download(mission_type=M.MAV_MISSION_TYPE_FENCE)
    rec["texts"] = [m.text for m in c.inbox if m.get_type() == "STATUSTEXT"]
    return rec


def run(url: str, wall_timeout_scale: float = 1.0) -> dict:
    c = MissionClient(url, wall_timeout_scale)
    try:
        return record(c)
    finally:
        c.m.close()


def record_bridge(speed: float = 2.0, scenario: str = "hover") -> dict:
    """The mission script against a fresh ``sim-bridge run`` (px4_probe's harness)."""
    from . import px4_probe
    return px4_probe.record_bridge(speed, scenario, script=run)


def record_px4(px4=None) -> dict:
    """The mission script against PX4 SITL (px4_probe's harness)."""
    from . import px4_probe
    return px4_probe.record_px4(px4, script=run)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--target", choices=("px4", "bridge"), required=True)
    a = ap.parse_args(argv)
    rec = record_px4() if a.target == "px4" else record_bridge()
    json.dump(rec, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())

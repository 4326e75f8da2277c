"""Missions in ``companion fly --mission``: the vehicle's mission downloaded over MAVLink (or a
QGroundControl ``.plan``), planned into the reference (companion.mission, pure) before anything
flies, and the progress reported as PX4 reports it (MISSION_CURRENT, MISSION_ITEM_REACHED).

The download is the MAVLink mission protocol as a ground station speaks it: HOME_POSITION
(REQUEST_MESSAGE), MISSION_REQUEST_LIST → MISSION_COUNT → MISSION_REQUEST_INT per item →
MISSION_ITEM_INT → MISSION_ACK; each request retried (link.command_retries, command_timeout_s).
A mission that will not fly (empty, unsupported commands, unreachable altitudes, outside the
geofence, …) is refused with the item and the reason: exit 4, before the pre-stream.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as M

from ..mission import Home, MissionError, MissionItem, MissionLimits, MissionProgress, plan_mission
from .flight_defs import FlightRefused
from .telemetry import FRAME_MESSAGES


@dataclass
class PendingMission:
    """What ``--mission`` asked for, planned once the vehicle is known (its home, where it stands)."""

    source: str                                   # "vehicle" or the .plan path
    items: list[MissionItem] | None = None        # a .plan's items (checked at load)
    limits: MissionLimits | None = None
    #: the mission's own take-off is the climb: no extra lift first (flight.takeoff)
    vertical_takeoff = True
    duration_s = 0.0
    name = "mission"

    def sample(self, t_s: float):
        raise RuntimeError("the mission is planned after the connection (companion.app.flight_mission)")


def mission_limits(cfg: dict) -> MissionLimits:
    """The ``mission:`` section and the geofence as the planner's limits."""
    m = cfg["mission"]
    g = cfg["safety"]["geofence"]
    return MissionLimits(
        cruise_speed_m_s=m["cruise_speed_m_s"], max_speed_m_s=m["max_speed_m_s"], up_speed_m_s=m["up_speed_m_s"],
        down_speed_m_s=m["down_speed_m_s"], acc_hor_m_s2=m["acc_hor_m_s2"], acc_vert_m_s2=m["acc_vert_m_s2"],
        jerk_m_s3=m["jerk_m_s3"], max_tilt_deg=m["max_tilt_deg"], yaw_rate_deg_s=m["yaw_rate_deg_s"],
        min_alt_m=m["min_alt_m"], max_alt_m=-g["min_ned_m"][2], box_min_ne_m=tuple(g["min_ned_m"][:2]),
        box_max_ne_m=tuple(g["max_ned_m"][:2]), acceptance_radius_m=m["acceptance_radius_m"],
        alt_acceptance_m=m["alt_acceptance_m"], max_home_offset_m=m["max_home_offset_m"],
        reach_timeout_s=m["reach_timeout_s"]).check("companion config: mission")


class MissionPhases:
    """Download, planning and progress of a mission."""

    _mission_progress: MissionProgress | None = None
    _mission_waiting: bool = False
    _mission_info: dict | None = None

    # ------------------------------------------------------------------ before the flight
    async def _prepare_mission(self) -> None:
        pm = self.base_trajectory
        if not isinstance(pm, PendingMission):
            return
        box: dict[str, Any] = {"items": {}}
        orig = self.link.on_message
        got = asyncio.Event()

        def tap(msg):
            t = msg.get_type()
            if t in ("HOME_POSITION", "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ACK", "LOCAL_POSITION_NED",
                     "ATTITUDE"):
                if t == "MISSION_ITEM_INT":
                    box["items"][msg.seq] = msg
                else:
                    box[t] = msg
                got.set()
            orig(msg)

        self.link.on_message = tap
        # ATTITUDE and LOCAL_POSITION_NED as messages to the tap while it listens
        telemetry_handler = self.link.telemetry_handler
        self.link.set_telemetry_handler(None)
        try:
            def request(msg_id):     # REQUEST_MESSAGE: a lockstep vehicle standing still streams nothing
                return lambda: self.link.send(self.link.mav.command_long_encode(
                    self.telem.target_system, self.telem.target_component, M.MAV_CMD_REQUEST_MESSAGE, 0, msg_id,
                    0, 0, 0, 0, 0, 0))
            home_msg = await self._wait_for(box, "HOME_POSITION", got, request(M.MAVLINK_MSG_ID_HOME_POSITION),
                                            "HOME_POSITION (the mission's home)")
            pos = await self._wait_for(box, "LOCAL_POSITION_NED", got, request(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
                                       "LOCAL_POSITION_NED")
            att = await self._wait_for(box, "ATTITUDE", got, request(M.MAVLINK_MSG_ID_ATTITUDE), "ATTITUDE")
            home = Home(home_msg.latitude * 1e-7, home_msg.longitude * 1e-7, home_msg.altitude * 1e-3)
            mission_id = 0
            if pm.source == "vehicle":
                items = await self._download_mission(box, got)
                source = "the vehicle's mission"
            else:
                items, source = pm.items, pm.source
        finally:
            self.link.on_message = orig
            self.link.set_telemetry_handler(telemetry_handler, FRAME_MESSAGES)
        start = (pos.x - home_msg.x, pos.y - home_msg.y)
        try:
            traj = plan_mission(items, home, pm.limits, source, start_ne_from_home_m=start, start_yaw_rad=att.yaw,
                                mission_id=mission_id)
        except MissionError as exc:
            raise FlightRefused(f"mission refused: {exc}") from None
        self.base_trajectory = self.trajectory = traj
        self.duration_s = traj.duration_s
        self._mission_progress = MissionProgress(traj.marks, traj.total_items, reach_timeout_s=traj.limits.reach_timeout_s)
        self._mission_info = {"source": source, "items": len(items), "home": [home.lat_deg, home.lon_deg, home.alt_amsl_m],
                              "start_from_home_ne_m": list(start), **traj.summary()}
        self.event("mission", f"{source}: {len(items)} items, "
                              + ", ".join(f"{i.seq} {i.name}" for i in items)
                              + f"; reference {traj.duration_s:.1f} s, peak tilt {traj.max_tilt_deg:.1f} deg",
                   **self._mission_info)
        self._spawn(self._mission_current_task())

    async def _ask_until(self, got: asyncio.Event, ask, answer, check=None):
        """``ask()``, then wait (woken by ``got``) until ``answer()`` is not None, for
        link.command_timeout_s; again up to link.command_retries times. The answer, or None.
        ``check()`` runs at each wake-up (it may raise FlightRefused)."""
        lc = self.cfg["link"]
        loop = asyncio.get_running_loop()
        for _ in range(lc["command_retries"] + 1):
            ask()
            deadline = loop.time() + lc["command_timeout_s"]
            while answer() is None:
                if check is not None:
                    check()
                got.clear()
                left = deadline - loop.time()
                if left <= 0:
                    break
                try:
                    await asyncio.wait_for(got.wait(), left)
                except asyncio.TimeoutError:
                    break
            value = answer()
            if value is not None:
                return value
        return None

    async def _wait_for(self, box, key, got: asyncio.Event, ask, what: str):
        def ask_fresh():
            if key in ("HOME_POSITION", "MISSION_COUNT"):
                box.pop(key, None)
            ask()
        value = await self._ask_until(got, ask_fresh, lambda: box.get(key))
        if value is None:
            raise FlightRefused(f"no {what} from the vehicle after {self.cfg['link']['command_retries'] + 1} attempts")
        return value

    async def _download_mission(self, box, got) -> list[MissionItem]:
        ts, tc = self.telem.target_system, self.telem.target_component
        mav = self.link.mav
        count = await self._wait_for(box, "MISSION_COUNT", got, lambda: self.link.send(
            mav.mission_request_list_encode(ts, tc, M.MAV_MISSION_TYPE_MISSION)), "MISSION_COUNT")
        n = count.count
        if n == 0:
            raise FlightRefused("mission refused: the vehicle has no mission (MISSION_COUNT 0); upload one first")
        items = []
        for seq in range(n):
            key = seq

            def ask(seq=seq):
                self.link.send(mav.mission_request_int_encode(ts, tc, seq, M.MAV_MISSION_TYPE_MISSION))
            m = await self._wait_item(box, key, got, ask)
            items.append(MissionItem(seq=m.seq, command=m.command, frame=m.frame, param1=m.param1, param2=m.param2,
                                     param3=m.param3, param4=m.param4, x=m.x, y=m.y, z=m.z,
                                     autocontinue=m.autocontinue, current=m.current))
        self.link.send(mav.mission_ack_encode(ts, tc, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_MISSION))
        return items

    async def _wait_item(self, box, seq, got, ask):
        def refused():
            ack = box.pop("MISSION_ACK", None)
            if ack is not None and ack.type != M.MAV_MISSION_ACCEPTED:
                raise FlightRefused(f"mission download refused by the vehicle at item {seq}: MISSION_ACK "
                                    f"{M.enums['MAV_MISSION_RESULT'][ack.type].name}")
        item = await self._ask_until(got, ask, lambda: box["items"].get(seq), refused)
        if item is None:
            raise FlightRefused(f"mission download: no MISSION_ITEM_INT {seq} after "
                                f"{self.cfg['link']['command_retries'] + 1} requests")
        return item

    # ------------------------------------------------------------------ in flight
    def _mission_clock(self, meas, t_traj: float) -> float:
        """In FLY: the mission's progress on this measurement (MISSION_CURRENT / ITEM_REACHED)
        and the time to sample its reference at (it waits at an item not yet reached:
        companion.mission.MissionProgress). Without a mission, ``t_traj``."""
        pr = self._mission_progress
        if pr is None:
            return t_traj
        if self.anchor is not None:
            pr.offset_ned_m = self.anchor.offset_ned_m
        waited = pr.waited_s
        self._mission_events(pr.update(t_traj, meas.pos_ned_m))
        if pr.waited_s > waited and not self._mission_waiting:
            self._mission_waiting = True
            self.event("mission_wait", f"mission item {pr.current_seq}: the reference waits at it until the vehicle "
                                       "is within its acceptance radius", seq=pr.current_seq)
        elif pr.waited_s == waited:
            self._mission_waiting = False
        return pr.t_ref

    def _mission_cycle(self, meas, ref) -> None:
        """In LAND (FLY's progress is _mission_clock's): the items after the trajectory's end."""
        pr = self._mission_progress
        if pr is None or self.phase != "LAND":
            return
        if self.anchor is not None:
            pr.offset_ned_m = self.anchor.offset_ned_m
        self._mission_events(pr.update(meas.t_s - self._t0, meas.pos_ned_m))

    def _mission_phase(self, phase: str) -> None:
        pr = self._mission_progress
        if pr is None:
            return
        if phase == "LANDED" and self._last_meas is not None:
            self._mission_events(pr.update(math.inf, self._last_meas.pos_ned_m, landed=True))

    def _mission_events(self, events) -> None:
        mav = self.link.mav
        for kind, seq, extra in events:
            if kind == "reached":
                self.link.send(mav.mission_item_reached_encode(seq))
                self._mission_reached_repeats = 0
                self.event("mission_reached", f"mission item {seq} reached", seq=seq)
            elif kind == "current":
                self._send_mission_current()
                self.event("mission_current", f"mission item {seq} current", seq=seq)
            elif kind == "missed":
                self.event("warning", f"mission item {seq} not reached: the vehicle came within {extra:.2f} m only; "
                                      f"the reference went on", seq=seq, closest_m=extra)

    def _send_mission_current(self) -> None:
        pr = self._mission_progress
        state = (M.MISSION_STATE_COMPLETE if pr.finished else
                 M.MISSION_STATE_ACTIVE if self.phase in ("TAKEOFF", "FLY", "LAND") else M.MISSION_STATE_NOT_STARTED)
        self.link.send(self.link.mav.mission_current_encode(pr.current_seq, pr.total, state, 1))

    async def _mission_current_task(self) -> None:
        """MISSION_CURRENT at 1 Hz (and the last reached item again, 10 times, as PX4 does)."""
        self._mission_reached_repeats = 10
        while True:
            await asyncio.sleep(1.0)
            pr = self._mission_progress
            self._send_mission_current()
            if pr.reached and self._mission_reached_repeats < 10:
                self.link.send(self.link.mav.mission_item_reached_encode(pr.reached[-1]))
                self._mission_reached_repeats += 1

    def _mission_summary(self) -> dict | None:
        pr = self._mission_progress
        if pr is None:
            return None
        return {**(self._mission_info or {}), "reached": pr.reached, "missed": pr.missed, "finished": pr.finished}

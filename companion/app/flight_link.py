"""The flight's MAVLink plumbing: the receive path, commands and their ACKs, the heartbeat and
time sync, the take-off command sequence.
"""

from __future__ import annotations

import asyncio
import math
import time

from .flight_defs import (
    COMMANDING,
    MAV_AUTOPILOT_INVALID,
    MAV_CMD_DO_SET_MODE,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_IN_PROGRESS,
    MAV_RESULT_NAMES,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_STATE_ACTIVE,
    MAV_TYPE_ONBOARD_CONTROLLER,
)


class FlightLink:
    """The flight's MAVLink plumbing."""

    # ------------------------------------------------------------------ receive path
    def _on_message(self, msg) -> None:
        now = time.perf_counter()
        self._last_rx_any = now
        if msg.get_msgId() == 0 and self.link.signing_key is not None and not msg.get_signed():
            # The link takes HEARTBEATs unsigned, as PX4 does (a radio or a ground station
            # without the key is still seen). With a key, the autopilot signs its own; an
            # unsigned one "from the autopilot" is forged (one showing POSCTL would end the
            # flight as a takeover): never let it decide mode or armed state.
            self.telem.rejected["unsigned_HEARTBEAT"] = self.telem.rejected.get("unsigned_HEARTBEAT", 0) + 1
            return
        n_reboots = len(self.telem.reboots)
        typ = self.telem.handle(msg, now)
        if len(self.telem.reboots) > n_reboots:
            self._autopilot_restarted()
        if typ is None:
            return
        if typ == "ATTITUDE" or typ == "HIGHRES_IMU" or typ == "LOCAL_POSITION_NED":
            self._on_sample(typ, now)
        elif typ == "HEARTBEAT":
            self._check_takeover()
        elif typ == "COMMAND_ACK":
            cmd, result = self.telem.acks[-1]
            if result != MAV_RESULT_IN_PROGRESS:
                self._ack_results[cmd] = result
            fut = self._acks.get(cmd)
            if fut is not None and not fut.done() and result != MAV_RESULT_IN_PROGRESS:
                fut.set_result(result)
        elif typ == "TIMESYNC":
            self._on_timesync(msg, now)
        elif typ == "PARAM_VALUE":
            name = self.telem.last_param
            fut = self._param_waiters.get(name)
            if fut is not None and not fut.done():
                fut.set_result(self.telem.params[name])
        elif typ == "STATUSTEXT":
            self.event("statustext", self.telem.statustexts[-1])

    def _on_telemetry(self, frame) -> None:
        """_on_message for the control-rate telemetry (the link's TelemetryFrame: the values
        without pymavlink's message object; telemetry.FRAME_MESSAGES)."""
        now = time.perf_counter()
        self._last_rx_any = now
        telem = self.telem
        n_reboots = len(telem.reboots)
        typ = telem.handle_frame(frame, now)
        if len(telem.reboots) > n_reboots:
            self._autopilot_restarted()
        if typ is not None:
            self._on_sample(typ, now)

    def _on_sample(self, typ: str, now: float) -> None:
        """A new ATTITUDE, HIGHRES_IMU or LOCAL_POSITION_NED taken: the cycle may run."""
        if typ == "ATTITUDE":
            self._pending_att_t = self.telem.attitude.t_vehicle_s
            self._pending_att_local = now
        self._maybe_trigger()

    def _link_diagnosis(self, now: float) -> str:
        """Why the inputs went stale, for the safety trip's message: the whole link went quiet,
        or the autopilot still talks but a stream stopped."""
        last = getattr(self, "_last_rx_any", None)
        silence = (now - last) if last is not None else math.inf
        # (half the limit: the streams arrive in bursts, the last of a burst after the stale one,
        # and with the link up something comes at least at the 10 Hz heartbeat)
        if silence >= 0.5 * self.cfg["safety"]["input_max_age_s"]:
            return (f"; nothing at all received for {silence * 1e3:.0f} ms: the link is lost (an outage, the "
                    f"autopilot restarted, or on UDP another sender took the autopilot's link: it answers "
                    f"the newest sender)")
        return "; other messages still arrive: the autopilot stopped sending this stream"

    def _autopilot_restarted(self) -> None:
        name, old, new = self.telem.reboots[-1]
        self.event("autopilot", f"the autopilot restarted: its clock ({name}) went back from {old:.3f} s to "
                                f"{new:.3f} s")
        if self.phase in COMMANDING:
            # whatever it is now, it is not the vehicle the flight was commanding: stop
            self._safe_action(f"the autopilot restarted (its clock went back from {old:.1f} s to {new:.1f} s)")

    # ------------------------------------------------------------------ a device that comes back
    def _on_link_lost(self, why: str) -> None:
        self.event("link", f"link lost: {why}; reopening it")

    def _on_link_back(self) -> None:
        """The serial device is back (the link reopened it): ask for the streams again, since
        the autopilot may have rebooted or reset its rates meanwhile."""
        self.event("link", "link back: the device reopened; requesting the streams again")
        self._spawn(self._rerequest_streams())

    async def _rerequest_streams(self) -> None:
        from .flight_defs import MAV_CMD_SET_MESSAGE_INTERVAL, MSG_IDS

        results = {}
        for name, hz in self.cfg["streams"].items():
            if hz > 0:
                res = await self.command(MAV_CMD_SET_MESSAGE_INTERVAL, float(MSG_IDS[name]), 1e6 / hz)
                results[name] = MAV_RESULT_NAMES.get(res, "no answer")
        self.event("link", "streams requested again: " + ", ".join(f"{k} {v}" for k, v in results.items()),
                   results=results)

    # ------------------------------------------------------------------ commands
    async def command(self, cmd: int, *params: float, name: str = "") -> int | None:
        """COMMAND_LONG with retries; the MAV_RESULT, or None if never acknowledged."""
        p = list(params) + [0.0] * (7 - len(params))
        lc = self.cfg["link"]
        result = None
        for attempt in range(lc["command_retries"] + 1):
            fut = self._loop.create_future()
            self._acks[cmd] = fut
            self.link.send(self.link.mav.command_long_encode(self.telem.target_system, self.telem.target_component,
                                                             cmd, attempt, *p))
            try:
                result = await asyncio.wait_for(fut, lc["command_timeout_s"])
                break
            except asyncio.TimeoutError:
                continue
            finally:
                self._acks.pop(cmd, None)
        return result

    async def set_mode(self, main: int, sub: int = 0) -> int | None:
        return await self.command(MAV_CMD_DO_SET_MODE, 1.0, float(main), float(sub))

    def _spawn(self, coro) -> asyncio.Task:
        task = self._loop.create_task(coro)
        self._tasks.append(task)
        return task

    async def _heartbeat_task(self) -> None:
        period = 1.0 / self.cfg["link"]["heartbeat_rate_hz"]
        while True:
            self.link.send(self.link.mav.heartbeat_encode(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID,
                                                          0, 0, MAV_STATE_ACTIVE))
            await asyncio.sleep(period)

    # ------------------------------------------------------------------ time sync
    def _on_timesync(self, msg, now_perf: float) -> None:
        now_ns = time.monotonic_ns()
        tc1, ts1 = int(msg.tc1), int(msg.ts1)
        if tc1 == 0 and ts1 not in self._ts_pending:
            # the autopilot syncs to us (PX4 does): answer with our clock
            self.link.send(self.link.mav.timesync_encode(now_ns, ts1))
            return
        if ts1 in self._ts_pending:
            self._ts_pending.pop(ts1)
            rtt = now_ns - ts1
            offset = tc1 - (ts1 + now_ns) / 2.0
            self.timesync_rtt_ms = rtt * 1e-6
            # low-pass the estimate; the fastest round trips are the most trustworthy
            if self.timesync_offset_ns is None:
                self.timesync_offset_ns = offset
            else:
                self.timesync_offset_ns += 0.2 * (offset - self.timesync_offset_ns)

    async def _timesync_task(self) -> None:
        n = 0
        while True:
            ts = time.monotonic_ns()
            self._ts_pending[ts] = 1
            if len(self._ts_pending) > 20:
                self._ts_pending.pop(next(iter(self._ts_pending)))
            self.link.send(self.link.mav.timesync_encode(0, ts))
            n += 1
            await asyncio.sleep(0.1 if n < 10 else 1.0)   # a quick first estimate, then 1 Hz

    def _seq_send(self, cmd: int, *params: float, attempt: int = 0) -> None:
        """Send a command of the flight sequence now (from the cycle); the cycle watches the ack."""
        self._ack_results.pop(cmd, None)
        p = list(params) + [0.0] * (7 - len(params))
        self.link.send(self.link.mav.command_long_encode(self.telem.target_system, self.telem.target_component,
                                                         cmd, attempt, *p))
        self._seq_cmd = (cmd, tuple(params), attempt, time.perf_counter())

    def _seq_check(self, what: str, fatal: bool = True) -> None:
        if self._seq_cmd is None:
            return
        cmd, params, attempt, t_sent = self._seq_cmd
        res = self._ack_results.get(cmd)
        lc = self.cfg["link"]
        if res == MAV_RESULT_TEMPORARILY_REJECTED and attempt < lc["command_retries"]:
            # MAVLink: valid, but not now, "fixed just by waiting" (PX4 SIH refused an arming
            # 8 ms after the request, a few seconds after the previous flight's disarm, with no
            # STATUSTEXT): asked again after link.command_timeout_s, up to command_retries
            self._ack_results.pop(cmd, None)
            self.event("warning", f"{what} temporarily rejected {self._last_statustext()}; asking again in "
                                  f"{lc['command_timeout_s']:g} s ({attempt + 1} of {lc['command_retries']})")
            self._seq_cmd = (cmd, params, attempt, time.perf_counter())
            return
        if res is not None and res != MAV_RESULT_ACCEPTED:
            why = f"{what} refused: {MAV_RESULT_NAMES.get(res, res)} {self._last_statustext()}"
            if fatal:
                self._refuse(why)
            else:
                self.event("warning", why + "; PX4 will auto-disarm")
                self._ack_results.pop(cmd, None)       # said once, not every cycle
                self._seq_cmd = (cmd, params, lc["command_retries"] + 1, math.inf)
            return
        if res is None and time.perf_counter() - t_sent > lc["command_timeout_s"]:
            if attempt < lc["command_retries"]:
                self._seq_send(cmd, *params, attempt=attempt + 1)
            elif fatal:
                self._refuse(f"{what}: no answer after {attempt + 1} attempts")
            else:
                self._seq_cmd = (cmd, params, attempt, math.inf)

"""The asyncio shell around EmulatedPx4: links, pacing, truth log, shutdown.

Pacing (``BridgeServer.clock``):

* ``realtime`` (default): one control period per 1/control_rate_hz of wall time, on absolute
  deadlines (no drift); ``speed`` > 1 runs faster than real time. Lateness of each tick is
  measured and reported (jitter), a tick more than 0.25 s late resynchronises (counted).
* ``lockstep``: simulated time advances only when the client says so:
  - every accepted setpoint (SET_ATTITUDE_TARGET, SET_ACTUATOR_CONTROL_TARGET,
    SET_POSITION_TARGET_LOCAL_NED) received on an offboard link advances one control
    period (then the telemetry due in it is sent), unless it is stamped (time_boot_ms,
    or time_usec in ms, not 0) with an instant before the latest one the bridge has sent.
    The companion stamps each setpoint with the time of the ATTITUDE it answers, so a late
    or repeated answer (a watchdog's keep-alive, two answers in flight) is taken as the
    command but adds no step: exactly one step per answered instant, which makes a
    lockstep flight over MAVLink the same every time, whatever the machine's load. A
    client that stamps 0 ("no time") steps on every setpoint;
  - a HEARTBEAT from an offboard link advances one period only if no setpoint stepped since
    the previous HEARTBEAT. A companion streaming setpoints (with its usual 1 Hz heartbeat)
    is therefore clocked by its setpoints alone — bit-for-bit the in-process runner — while
    a client that stops sending setpoints, or sends only answers to past instants, but keeps
    sending heartbeats keeps time going, so the COM_OF_LOSS_T failsafe fires in simulated
    time as it would on a vehicle, and a client and a bridge never wait on each other;
  - nothing else advances time; whenever simulated time gives no HEARTBEAT for a wall-clock
    second (it stands still, or crawls), the bridge sends one, so that a client connecting
    late finds it.
"""

from __future__ import annotations

import array
import asyncio
import math
import signal
import sys
import time

import numpy as np
from pymavlink.dialects.v20 import common as M

from companion import jsonio
from companion.app.flight_defs import StreamingQuantiles
from companion.link import MavlinkLink

from ..runner import COLUMNS, FlightLog, columns_from_rows, setpoint_fields
from .autopilot import EmulatedPx4
from .modes import MODES

NAN = float("nan")
_N3 = (NAN, NAN, NAN)
_WIDTH = sum(COLUMNS.values())
_SIGNALS = ("mode_main", "mode_sub", "armed", "landed", "battery_fraction", "offboard_fresh", "terminated")

#: every JSON line the bridge prints (ready, status, summary) says how to read it
EVENT_FORMAT = "sim-bridge event v1"


class TruthRecorder:
    """The vehicle's truth per control period, in the runner's FlightLog columns (.npz).

    Reference and estimate columns are NaN (the bridge does not know what the companion
    wants); the setpoint columns hold what the vehicle flew (the client's in OFFBOARD, the
    position controller's in PX4 modes); signals hold mode, armed, landed, battery.
    """

    def __init__(self):
        self.rows = array.array("d")
        self.sig = array.array("d")

    @staticmethod
    def wrench_now(sim):
        """(T, τ) the rotors produce now (before the period is flown), as the runner logs it."""
        plant = sim.plant
        w = getattr(plant, "wrench", None)
        return tuple(w) if w is not None else plant.mixer.wrench_from_rotor_speeds(plant.state.rotor_speeds_rad_s)

    def record(self, ap: EmulatedPx4, state, meas, sp, wind_k, wrench) -> None:
        sim = ap.sim
        inner = sim.inner
        self.rows.extend((
            state.t_s, *state.pos_ned_m, *state.vel_ned_m_s, *state.euler_rad, *state.rates_frd_rad_s,
            *state.rotor_speeds_rad_s, 1.0 if state.on_ground else 0.0,
            *meas.pos_ned_m, *meas.vel_ned_m_s, *meas.euler_rad, *meas.gyro_frd_rad_s,
            *_N3, *_N3, *_N3, NAN,
            *_N3, *_N3, *_N3, *_N3, NAN,
            *setpoint_fields(sp),
            *inner.rates_sp, *inner.torque_norm,
            *sim.cycle_motor_commands, *wrench, *wind_k,
            0.0,
        ))
        main, sub = MODES[ap.mode]
        self.sig.extend((main, sub, float(ap.armed), float(ap.landed), ap.battery.fraction,
                         float(ap._offboard_fresh()), float(ap.terminated)))

    def flight_log(self, meta: dict) -> FlightLog:
        n = len(self.rows) // _WIDTH
        arr = np.frombuffer(self.rows, dtype=float).reshape(n, _WIDTH) if n else np.zeros((0, _WIDTH))
        data = columns_from_rows(arr)
        s = np.frombuffer(self.sig, dtype=float).reshape(n, len(_SIGNALS)) if n else np.zeros((0, len(_SIGNALS)))
        signals = {k: s[:, i].copy() for i, k in enumerate(_SIGNALS)}
        return FlightLog(data, signals, meta)


class SetpointLatency:
    """Bridge sends ATTITUDE → bridge receives the setpoint that answers it (issue 5's latency).

    The companion stamps its setpoint with the vehicle time of the ATTITUDE it answers
    (SET_ATTITUDE_TARGET.time_boot_ms, SET_ACTUATOR_CONTROL_TARGET.time_usec / 1000), so the
    pair is matched by that time. Counted only for attitudes sent while armed in OFFBOARD (the
    instants a companion is expected to answer). O(1) per message and no growing Python
    objects: a fixed histogram of 10 µs bins (1 s range; beyond it lands in the last bin, the
    exact maximum is kept) and a bounded dict of pending stamps.
    """

    BIN_S = 10e-6
    BINS = 100_000

    def __init__(self, period_s: float):
        self.period_s = period_s
        self.hist = array.array("I", bytes(4 * self.BINS))
        # time_boot_ms -> (wall time sent, sent on time); counted attitudes only
        self.pending: dict[int, tuple[float, bool]] = {}
        self.attitudes = 0                    # ATTITUDEs sent armed in OFFBOARD
        self.answered = 0
        self.within_period = 0
        self.attitudes_on_time = 0            # ... of which the bridge sent on time
        self.within_period_on_time = 0
        self.max_s = 0.0

    def sent(self, time_boot_ms: int, wall_s: float, counted: bool, on_time: bool = True) -> None:
        """``on_time``: the bridge's tick was less than one period late (not catching up after
        the bridge itself was stalled, when it sends instants back to back faster than real
        time and nobody could answer each within a period)."""
        if not counted or time_boot_ms in self.pending:   # the same instant to a second link
            return
        self.attitudes += 1
        self.attitudes_on_time += on_time
        self.pending[time_boot_ms] = (wall_s, on_time)
        if len(self.pending) > 1000:
            self.pending.pop(next(iter(self.pending)))

    def received(self, time_boot_ms: int, wall_s: float) -> None:
        p = self.pending.pop(time_boot_ms, None)
        if p is None:
            return          # not an answer to a counted ATTITUDE, or a second answer
        t, on_time = p
        d = wall_s - t
        self.answered += 1
        if d <= self.period_s:
            self.within_period += 1
            self.within_period_on_time += on_time
        if d > self.max_s:
            self.max_s = d
        k = int(d / self.BIN_S)
        self.hist[k if k < self.BINS else self.BINS - 1] += 1

    def _quantile(self, q: float) -> float:
        cum = np.cumsum(np.frombuffer(self.hist, dtype=np.uint32), dtype=np.int64)
        k = int(np.searchsorted(cum, q * self.answered))
        return min(k + 0.5, self.BINS) * self.BIN_S

    def summary(self) -> dict:
        misses = self.attitudes - self.within_period
        return {
            "attitudes": self.attitudes, "answered": self.answered,
            "median_ms": self._quantile(0.5) * 1e3 if self.answered else None,
            "p99_ms": self._quantile(0.99) * 1e3 if self.answered else None,
            "max_ms": self.max_s * 1e3 if self.answered else None,
            "period_ms": self.period_s * 1e3,
            # not answered within one control period (late, or never): a missed deadline
            "misses": misses, "miss_percent": 100.0 * misses / self.attitudes if self.attitudes else None,
            # the same over the ATTITUDEs the bridge sent on time (real time: excludes the
            # instants it sent back to back while catching up after a stall of its own)
            "on_time": {"attitudes": self.attitudes_on_time,
                        "misses": self.attitudes_on_time - self.within_period_on_time,
                        "miss_percent": (100.0 * (self.attitudes_on_time - self.within_period_on_time)
                                         / self.attitudes_on_time) if self.attitudes_on_time else None},
        }


class BridgeServer:
    def __init__(self, ap: EmulatedPx4, *, clock: str = "realtime", speed: float = 1.0,
                 duration_s: float | None = None, status_interval_s: float = 10.0, out=sys.stdout):
        if clock not in ("realtime", "lockstep"):
            raise ValueError(clock)
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be > 0, got {speed}")
        self.ap = ap
        self.clock = clock
        ap.lockstep = clock == "lockstep"
        self.speed = speed
        self.duration_us = None if duration_s is None else int(round(duration_s * 1e6))
        self.status_interval_s = status_interval_s
        self.out = out
        self.links: list[MavlinkLink] = []
        self.clock_links: set[int] = set()
        self.stop_event: asyncio.Event | None = None
        self._sp_since_hb = False
        self.stale_not_stepped = 0
        self._last_tick_wall = 0.0
        self._last_heartbeat_wall = 0.0
        #: tick lateness [s], in fixed memory (a list of every tick was 29 MB an hour, capped at 64)
        self.lateness_s = StreamingQuantiles(bin_width=1e-5, bins=100_000)
        self.resyncs = 0
        self.wall_start = 0.0
        self.wall_end = 0.0
        self.tick_errors = 0
        ap.emit = self._emit
        self.latency = SetpointLatency(ap.period_us * 1e-6 / speed)
        self._tick_on_time = True
        ap.on_signing_key = self._set_signing_key
        self.signing_key_file: str | None = None

    # Links ------------------------------------------------------------------------------
    async def add_link(self, url: str, profile: str, **kw) -> MavlinkLink:
        link = await MavlinkLink.open(url, source_system=self.ap.sysid, source_component=self.ap.compid, **kw)
        idx = self.ap.add_link(profile)
        assert idx == len(self.links)
        self.links.append(link)
        if profile == "onboard":
            self.clock_links.add(idx)
        link.on_message = lambda m, i=idx: self._on_message(i, m)
        return link

    def _set_signing_key(self, key: bytes | None, initial_timestamp: int) -> None:
        # after the ACK-less SETUP_SIGNING: every link, and the key file (PX4: the SD card)
        for lk in self.links:
            lk.set_signing_key(key, initial_timestamp)
        if self.signing_key_file:
            from companion.signing import write_key_file

            write_key_file(self.signing_key_file, key)     # 0600, atomic

    def _emit(self, link, msg) -> None:
        mid = msg.get_msgId()
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            self._last_heartbeat_wall = time.monotonic()
        elif mid == M.MAVLINK_MSG_ID_ATTITUDE:   # the start of a control instant for the companion
            ap = self.ap
            self.latency.sent(msg.time_boot_ms, time.perf_counter(), ap.armed and ap.mode == "OFFBOARD",
                              self._tick_on_time)
        if link is None:
            for lk in self.links:
                lk.send(msg)
        else:
            self.links[link].send(msg)

    def _on_message(self, i: int, msg) -> None:
        now = time.perf_counter()
        r = self.ap.handle(i, msg)
        stamp_ms = None
        if r == "setpoint":
            mid = msg.get_msgId()
            stamp_ms = (msg.time_usec // 1000 if mid == M.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET
                        else getattr(msg, "time_boot_ms", None))
            if mid in (M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, M.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET):
                self.latency.received(stamp_ms, now)
        if self.clock != "lockstep" or i not in self.clock_links or r is None:
            return
        if r == "setpoint":
            # one step per control instant answered (module docstring): a setpoint stamped
            # with an instant before the latest one is taken as the command, no step; only
            # a setpoint that stepped keeps the next HEARTBEAT from stepping, or a client whose
            # answers all lag (its keep-alives repeating an instant the clock has passed) and
            # the bridge would wait for each other for ever
            if not stamp_ms or stamp_ms >= self.ap.time_boot_ms:
                self._sp_since_hb = True
                self._tick()
            else:
                self.stale_not_stepped += 1
        elif r == "heartbeat":
            if self._sp_since_hb:
                self._sp_since_hb = False
            else:
                self._tick()

    def _tick(self) -> None:
        if self.stop_event.is_set():
            return
        try:
            self.ap.tick()
        except Exception as exc:   # the plant diverged, or a bug: stop cleanly, say why
            self.tick_errors += 1
            self._print({"event": "error", "t_s": self.ap.t_us * 1e-6, "error": f"{type(exc).__name__}: {exc}"})
            self.stop_event.set()
            return
        self._last_tick_wall = time.monotonic()
        if self.duration_us is not None and self.ap.t_us >= self.duration_us:
            self.stop_event.set()

    # Running --------------------------------------------------------------------------
    def _print(self, obj) -> None:
        print(jsonio.dumps({"format": EVENT_FORMAT, **obj}), file=self.out, flush=True)

    def ready_info(self) -> dict:
        return {
            "event": "ready", "sysid": self.ap.sysid, "clock": self.clock, "speed": self.speed,
            "control_rate_hz": self.ap.sim.control_rate_hz, "physics_rate_hz": self.ap.sim.physics_rate_hz,
            "links": [{"url": lk.endpoint.url, "profile": self.ap.links[i].profile,
                       "local": list(lk.local_address) if lk.local_address else None,
                       "pty": lk.pty_name} for i, lk in enumerate(self.links)],
        }

    async def run(self) -> dict:
        loop = asyncio.get_running_loop()
        self.stop_event = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, self.stop_event.set)
            except (NotImplementedError, RuntimeError):
                pass
        self.ap.boot_unix_us = int(time.time() * 1e6)
        self.wall_start = time.monotonic()
        self._last_tick_wall = self.wall_start
        self._print(self.ready_info())
        self.ap.send_telemetry()          # t = 0: every stream once
        tasks = [asyncio.create_task(self._status_loop())]
        if self.clock == "realtime":
            tasks.append(asyncio.create_task(self._realtime_loop()))
        else:
            tasks.append(asyncio.create_task(self._keepalive_loop()))
        try:
            await self.stop_event.wait()
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            self.wall_end = time.monotonic()
        return self.summary()

    async def _realtime_loop(self) -> None:
        loop = asyncio.get_running_loop()
        period = self.ap.period_us * 1e-6 / self.speed
        t0 = loop.time()
        k = 0
        late = self.lateness_s
        while not self.stop_event.is_set():
            k += 1
            target = t0 + k * period
            delay = target - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            else:
                await asyncio.sleep(0)     # let received messages in even when behind
            now = loop.time()
            lat = now - target
            if lat > 0.25:
                self.resyncs += 1
                t0, k = now, 0
            late.append(lat)
            self._tick_on_time = lat <= period
            self._tick()

    async def _keepalive_loop(self) -> None:
        while True:
            await asyncio.sleep(1.0)
            # Simulated time may crawl (a client ticking only with its 1 Hz heartbeats
            # advances 4 ms a wall second): a HEARTBEAT at least once per wall second
            # keeps the vehicle discoverable whatever the clock does.
            if time.monotonic() - self._last_heartbeat_wall >= 1.0:
                self._emit(None, self.ap.heartbeat())

    async def _status_loop(self) -> None:
        while True:
            await asyncio.sleep(self.status_interval_s)
            s = self.summary()
            s["event"] = "status"
            self._print(s)

    def summary(self) -> dict:
        wall = (self.wall_end or time.monotonic()) - self.wall_start
        sim_s = self.ap.t_us * 1e-6
        ap = self.ap
        out = {
            "event": "summary", "clock": self.clock, "sim_time_s": sim_s, "wall_time_s": wall,
            "achieved_speed": sim_s / wall if wall > 0 else None,
            "control_periods": ap.cycles, "physics_steps": ap.cycles * ap.sim.steps_per_cycle,
            "control_periods_per_s": ap.cycles / wall if wall > 0 else None,
            "mode": ap.mode, "armed": ap.armed, "counters": ap.counters.as_dict(),
            "rc": {**ap.rc_counters, "source": ap.rc_source, "killed": ap.killed},
            "links": [lk.stats.as_dict() for lk in self.links], "tick_errors": self.tick_errors,
            "lockstep_stale_not_stepped": self.stale_not_stepped,
            # wall clock; in lockstep the companion's answer is what clocks the vehicle, so
            # there the figures are the companion's response time, not a real-time deadline
            "setpoint_latency": self.latency.summary(),
        }
        if self.lateness_s:
            lat = self.lateness_s
            out["tick_lateness_ms"] = {"p50": lat.percentile(50) * 1e3, "p99": lat.percentile(99) * 1e3,
                                       "max": lat.max * 1e3}
            out["resyncs"] = self.resyncs
        return out

    async def close(self) -> None:
        for lk in self.links:
            await lk.close()

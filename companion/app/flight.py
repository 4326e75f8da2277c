"""The asyncio shell of ``companion fly``: handshake, streams, time sync, the flight state machine.

Everything numerical is delegated to pure objects (the FlightController with its observer,
:class:`~.telemetry.Telemetry`, :class:`~.safety.SafetyMonitor`, the trajectory); this module
only moves messages and keeps time. Messages are delivered synchronously from the link's
receive callback (``link.on_message``), so a pilot's mode change is acted on before the next
cycle can run, and the freshest data is in place when a cycle starts.

Phases::

    CONNECT → IDENTIFY → STREAMS → PRESTREAM ─(auto)→ OFFBOARD_REQ → ARMING ─┐
                                        └─(pilot)→ WAIT_PILOT ───────────────┴→ FLY → LAND → LANDED → DONE
    any commanding phase ─(pilot/autopilot takes over)→ TAKEN_OVER    (never commands again)
    any commanding phase ─(safety trip)→ HELD  (asked PX4 to hold or land; never commands again)
"""

from __future__ import annotations

import asyncio
import gc
from collections import deque
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from ..link import MavlinkLink
from ..signing import read_key_file
from ..estimation.position_filter import PositionFilter
from ..messages import Measurement, TrajectoryPoint, elapsed_s
from ..trajectories import Anchor, AnchoredTrajectory
from .safety import SafetyMonitor, observer_healthy
from .sdnotify import Notifier
from .setpoints import encode_setpoint, idle_setpoint, setpoint_fields
from .signals import EventLog, SignalLog
from .telemetry import (MAIN_AUTO, MAIN_OFFBOARD, MAV_LANDED_STATE_ON_GROUND, SUB_LAND, SUB_LOITER,
                        Firmware, Telemetry, firmware_from_autopilot_version, px4_mode_name)

# MAVLink ids used here: pymavlink's common dialect
MAV_CMD_COMPONENT_ARM_DISARM = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM
MAV_CMD_DO_SET_MODE = mavlink2.MAV_CMD_DO_SET_MODE
MAV_CMD_REQUEST_MESSAGE = mavlink2.MAV_CMD_REQUEST_MESSAGE
MAV_CMD_SET_MESSAGE_INTERVAL = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
MAV_RESULT_ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
MAV_RESULT_IN_PROGRESS = mavlink2.MAV_RESULT_IN_PROGRESS
MAV_RESULT_NAMES = {k: v.name.removeprefix("MAV_RESULT_") for k, v in mavlink2.enums["MAV_RESULT"].items()
                    if v.name != "MAV_RESULT_ENUM_END"}
MSG_IDS = {name: getattr(mavlink2, f"MAVLINK_MSG_ID_{name}") for name in
           ("HEARTBEAT", "SYS_STATUS", "ATTITUDE", "LOCAL_POSITION_NED", "HIGHRES_IMU", "BATTERY_STATUS",
            "AUTOPILOT_VERSION", "EXTENDED_SYS_STATE")}
REQUIRED_STREAMS = ("ATTITUDE", "HIGHRES_IMU", "LOCAL_POSITION_NED")
PARAM_INDEX_BY_NAME = -1                   # PARAM_REQUEST_READ param_index: look up by name

#: What a control stream is made from on PX4, and how fast that source updates, from the
#: autopilot's own parameters (v1.15 mavlink streams: ATTITUDE from vehicle_attitude, which
#: EKF2 publishes for every IMU sample; HIGHRES_IMU from sensor_combined, one per IMU sample;
#: LOCAL_POSITION_NED from vehicle_local_position, one per EKF2 prediction). PX4 sends a stream
#: only when its source has updated, so asking for more gets the source's rate.
PX4_STREAM_SOURCES = {
    "ATTITUDE": ("IMU_INTEG_RATE", lambda v: v, "IMU_INTEG_RATE {:g} Hz"),
    "HIGHRES_IMU": ("IMU_INTEG_RATE", lambda v: v, "IMU_INTEG_RATE {:g} Hz"),
    "LOCAL_POSITION_NED": ("EKF2_PREDICT_US", lambda v: 1e6 / v if v > 0 else math.inf,
                           "EKF2_PREDICT_US {:g} us"),
}
MAV_TYPE_ONBOARD_CONTROLLER = mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
MAV_AUTOPILOT_INVALID = mavlink2.MAV_AUTOPILOT_INVALID
MAV_STATE_ACTIVE = mavlink2.MAV_STATE_ACTIVE

# Exit codes of `companion fly`
EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_ENDED_BY_TAKEOVER_OR_SAFETY = 3
EXIT_REFUSED = 4   # no autopilot, a refusal (mode, arming, output mode), streams missing

# What the AUTOPILOT_VERSION of the HIL bridge carries so we can tell it from stock PX4.
BRIDGE_MARKERS = (b"simbrdg", b"sim-bri", b"simbrid")

COMMANDING = {"PRESTREAM", "OFFBOARD_REQ", "ARMING", "WAIT_PILOT", "TAKEOFF", "FLY", "LAND", "LANDED"}
FLYING = {"TAKEOFF", "FLY", "LAND"}

#: the pre-stream may be this much shorter than loop.prestream_s [s] (see _ground_step)
PRESTREAM_SLACK_S = 0.05

#: the anchor's ground height is the mean measured height over this last stretch before the
#: take-off [s]: not the complementary-filtered height, which follows the measured velocity,
#: and PX4 SIH's EKF has shown +0.1-0.2 m/s of vertical velocity on the ground after a landing
#: while its height went the other way (the filtered ground came 13 cm below the vehicle)
ANCHOR_HEIGHT_WINDOW_S = 0.5

#: a measured heading step beyond the gyro's turn by more than this in one sample [deg] is an
#: estimator reset (MC_YAWRATE_MAX 200 deg/s turns 0.8 deg in a 4 ms sample)
HEADING_RESET_DEG = 3.0

#: gain [1/s] of the complementary filter on the height used for the ground height and the
#: touchdown (companion.estimation.position_filter; the NDI-FTSMC's own default)
HEIGHT_FILTER_GAIN_1_S = 2.0


def _fault_hang_at_s() -> float | None:
    """$COMPANION_FAULT_HANG_S: a test-only fault (the control loop hangs at that vehicle time)."""
    v = os.environ.get("COMPANION_FAULT_HANG_S")
    if not v:
        return None
    try:
        t = float(v)
    except ValueError:
        return None
    return t if math.isfinite(t) and t >= 0.0 else None


def _stamp_ms(t_vehicle_s: float) -> int:
    """The time_boot_ms a setpoint carries for the instant it answers: rounded, because the
    float of a whole ms (time_boot_ms · 1e-3) times 1000 truncates to the ms below for
    thousands of values (1.001 s → 1000), and a lockstep bridge takes a setpoint stamped
    before its latest instant as a repeat, without a step."""
    return int(round(t_vehicle_s * 1000.0))


class FlightRefused(Exception):
    """The vehicle cannot or will not fly this: exit 4 with the message."""


@dataclass
class LoopStats:
    cycles: int = 0
    commanded: int = 0
    misses: int = 0                 # cycles that started later than one period after the previous
    timeouts: int = 0               # watchdog wake-ups without new attitude
    grace_cycles: int = 0           # cycles run without the IMU/position of their instant
    cycle_us: list = field(default_factory=list)
    latency_us: list = field(default_factory=list)
    intervals_s: list = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        def pct(a, q):
            return float(np.percentile(a, q)) if len(a) else math.nan
        iv = np.asarray(self.intervals_s)
        return {
            "cycles": self.cycles, "commanded_cycles": self.commanded, "deadline_misses": self.misses,
            "watchdog_timeouts": self.timeouts, "grace_cycles": self.grace_cycles,
            "cycle_us_median": pct(self.cycle_us, 50), "cycle_us_p99": pct(self.cycle_us, 99),
            "latency_us_median": pct(self.latency_us, 50), "latency_us_p99": pct(self.latency_us, 99),
            "loop_rate_hz": float(1.0 / iv.mean()) if len(iv) else math.nan,
        }


class Flight:
    def __init__(self, cfg: dict, controller, trajectory, duration_s: float, log_dir: Path,
                 status: Callable[[dict], None] | None = None, vehicle_params=None):
        self.cfg = cfg
        self.controller = controller
        #: systemd's notify protocol (a no-op outside a Type=notify unit): READY when the link
        #: is open, STATUS per phase, the watchdog fed by every completed control cycle
        self.notifier = Notifier()
        #: fault injection for the tests of that watchdog (docs/companion.md): the control loop
        #: stops completing cycles at this vehicle time, while the rest of the process runs on
        self._fault_hang_at_s = _fault_hang_at_s()
        #: the trajectory as configured (its own frame: first point at the vehicle, ground at
        #: down = 0); self.trajectory becomes it anchored at the take-off point (local frame)
        self.base_trajectory = trajectory
        self.trajectory = trajectory
        self.anchor: Anchor | None = None
        self.heading_resets: list[tuple[float, float]] = []   # (vehicle t, step rad)
        self.duration_s = duration_s
        self.log_dir = Path(log_dir)
        self.status_cb = status
        self.vehicle_params = vehicle_params
        self.output = cfg["controller"]["output"]
        self.telem = Telemetry(cfg["link"]["target_system"])
        self.safety = SafetyMonitor(cfg["safety"])
        self.stats = LoopStats()
        self.phase = "CONNECT"
        self.exit_code = EXIT_OK
        self.end_reason = ""
        self.firmware: Firmware | None = None
        self.timesync_offset_ns: float | None = None
        self.timesync_rtt_ms: float | None = None
        self.stream_rates: dict[str, float] = {}
        #: per control stream: the rate its source updates at on the autopilot (inf = unknown)
        self.stream_ceilings_hz: dict[str, float] = {}
        self._stream_ceiling_why: dict[str, str] = {}
        self.link: MavlinkLink | None = None
        self.events = EventLog(self.log_dir / "events.jsonl")
        self.signals = SignalLog(self.log_dir / "signals.csv")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Future | None = None
        self._wake_reason = ""
        self._pending_att_t = -1.0
        self._pending_att_local = 0.0
        self._last_cycle_att_t = -1.0
        self._grace_handle = None
        self._acks: dict[int, asyncio.Future] = {}
        self._param_waiters: dict[str, asyncio.Future] = {}
        self._ack_results: dict[int, int] = {}
        self._seq_cmd: tuple | None = None     # (cmd, params, attempt, wall time sent)
        self._ts_pending: dict[int, int] = {}
        self._tasks: list[asyncio.Task] = []
        self._phase_t0_vehicle = 0.0
        self._phase_t0_local = 0.0
        self._t0 = 0.0                      # vehicle time the trajectory started
        self._z_ground = 0.0
        # Touchdown and the ground height are judged on a filtered height, never on one raw
        # sample: with the paper's z noise (σ 0.14 m) a single sample "within 5 cm of the
        # ground" came 27 cm up, and the idle setpoints of LANDED dropped the vehicle.
        self._height_filter = PositionFilter(HEIGHT_FILTER_GAIN_1_S)
        self._z_filtered = 0.0
        self._pos_filtered: tuple[float, float, float] | None = None
        self._prestream_pos: tuple[float, float, float] | None = None   # filtered, at its start
        self._z_window: deque = deque()        # (vehicle t, measured down) before take-off
        self._land_from: TrajectoryPoint | None = None
        self._land_t0 = 0.0
        self._landed_since: float | None = None
        self._last_cycle_local: float | None = None
        self._last_ref: TrajectoryPoint | None = None
        self._last_meas: Measurement | None = None
        self._last_out = None
        self._track_err_m = math.nan
        self._healthy = True
        rate = cfg["loop"]["rate_hz"]
        self.period_s = 1.0 / rate
        self._sync_imu = self._sync_pos = False    # decided once the firmware is known
        self._use_autopilot_landed = False         # ditto (flight.land_detector)
        self._takeoff_lift_m = 0.0                 # ditto (flight.takeoff)
        self._takeoff_t0 = 0.0
        self._idle = idle_setpoint(self.output)
        self._stop_requested = False
        self._prestream_sent = 0
        self._sync_grace_s = float(self.cfg["loop"]["sync_grace_s"])
        self._prestream_end_s: float | None = None
        self._main_task: asyncio.Task | None = None

    # ------------------------------------------------------------------ events
    def event(self, kind: str, message: str, **extra) -> None:
        t = self.telem.attitude.t_vehicle_s if self.telem.attitude.count else None
        self.events.add(kind, message, t, phase=self.phase, **extra)
        if self.status_cb is not None:
            self.status_cb({"event": kind, "message": message})

    def set_phase(self, phase: str) -> None:
        if phase == self.phase:
            return
        self.event("phase", f"{self.phase} -> {phase}", new_phase=phase)
        self.phase = phase
        self.notifier.status(f"phase {phase}")
        self.notifier.loop_alive()         # a phase change is progress (the start-up phases have no cycles)
        # vehicle time the phase began: now, or (no data yet) the first cycle's
        self._phase_t0_vehicle = self.telem.attitude.t_vehicle_s if self.telem.attitude.count else None
        self._phase_t0_local = time.perf_counter()

    # ------------------------------------------------------------------ receive path
    def _on_message(self, msg) -> None:
        now = time.perf_counter()
        typ = self.telem.handle(msg, now)
        if typ is None:
            return
        if typ == "ATTITUDE" or typ == "HIGHRES_IMU" or typ == "LOCAL_POSITION_NED":
            if typ == "ATTITUDE":
                self._pending_att_t = self.telem.attitude.t_vehicle_s
                self._pending_att_local = now
            self._maybe_trigger()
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

    def _maybe_trigger(self) -> None:
        if self.cfg["loop"]["trigger"] != "attitude":
            return
        t = self._pending_att_t
        if t <= self._last_cycle_att_t:
            return
        if self._instant_incomplete():
            self._arm_grace()
            return
        self._wakeup("attitude")

    def _instant_incomplete(self) -> bool:
        """A new ATTITUDE has come but the synced streams (IMU, position) of its instant not yet."""
        t = self._pending_att_t
        if t <= self._last_cycle_att_t:
            return False
        tol = 0.0011   # time_boot_ms has 1 ms resolution
        return bool((self._sync_imu and self.telem.imu.t_vehicle_s < t - tol)
                    or (self._sync_pos and self.telem.position.t_vehicle_s < t - tol))

    def _arm_grace(self) -> None:
        # the rest of this instant's data is probably in the next datagram; don't wait long
        if self._grace_handle is None and self._loop is not None:
            self._grace_handle = self._loop.call_later(self._sync_grace_s, self._grace_hop, 4)

    def _grace_hop(self, hops: int) -> None:
        # Timers run after the I/O of their loop iteration, and a datagram transport reads one
        # datagram per iteration: give datagrams already waiting in the socket a few
        # iterations to come in before the cycle runs without them.
        if hops > 0 and self._loop is not None:
            self._grace_handle = self._loop.call_soon(self._grace_hop, hops - 1)
            return
        self._wakeup("grace")

    def _wakeup(self, reason: str) -> None:
        w = self._wake
        if w is not None and not w.done():
            self._wake_reason = reason
            w.set_result(None)

    def _check_takeover(self) -> None:
        t = self.telem
        ph = self.phase
        if ph == "LAND" and not t.armed and t.landed_state == MAV_LANDED_STATE_ON_GROUND:
            self._finish_landed()     # PX4 auto-disarmed on touchdown before we saw it
        elif ph in FLYING:
            if not t.offboard:
                self._taken_over(f"mode changed to {t.mode_name} (pilot or autopilot took over)")
            elif not t.armed:
                self._taken_over("vehicle disarmed by the pilot or the autopilot")
        elif ph == "LANDED":
            if not t.armed:
                self._finish_landed()
            elif not t.offboard:
                self._taken_over(f"mode changed to {t.mode_name} after touchdown")
        elif ph == "ARMING" and not t.offboard:
            self._taken_over(f"mode changed to {t.mode_name} before arming")

    def request_stop(self, why: str = "signal") -> None:
        """SIGINT/SIGTERM: in the air, hand the vehicle to PX4's safe action; else just end."""
        first = not self._stop_requested
        self._stop_requested = True
        self.event("stop", f"{why} received")
        if first and self.phase in FLYING | {"LANDED", "ARMING"} and self.telem.armed:
            self._safe_action(f"stopped by {why}")
            return
        self.end_reason = self.end_reason or f"stopped by {why}"
        if self.exit_code == EXIT_OK:
            self.exit_code = EXIT_ENDED_BY_TAKEOVER_OR_SAFETY
        if self.phase in COMMANDING or self.phase in ("TAKEN_OVER", "HELD"):
            self.set_phase("DONE")
            self._wakeup("stop")
        elif self._main_task is not None:
            self._main_task.cancel()

    def _taken_over(self, why: str) -> None:
        # Synchronous, inside the receive callback: no setpoint can leave after this.
        self.set_phase("TAKEN_OVER")
        self.end_reason = why
        self.exit_code = EXIT_ENDED_BY_TAKEOVER_OR_SAFETY
        self.event("takeover", why + "; companion stopped commanding and will not take control back")

    def _finish_landed(self) -> None:
        self.set_phase("DONE")
        self.end_reason = "landed and disarmed"
        self._wakeup("done")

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

    # ------------------------------------------------------------------ the run
    async def run(self) -> int:
        self._loop = asyncio.get_running_loop()
        lc = self.cfg["link"]
        key = None
        if lc["signing_key_file"]:
            key = read_key_file(lc["signing_key_file"], "link.signing_key_file")
        tlog = str(self.log_dir / "flight.tlog") if lc["tlog"] else None
        try:
            self.link = await MavlinkLink.open(lc["url"], source_system=lc["source_system"],
                                               source_component=lc["source_component"], tlog_path=tlog,
                                               signing_key=key)
        except (OSError, ValueError) as exc:
            self.event("refused", str(exc))
            self.end_reason = str(exc)
            self.exit_code = EXIT_REFUSED
            return self.exit_code
        self.link.on_message = self._on_message
        self._main_task = asyncio.current_task()
        self.event("link", f"opened {lc['url']}")
        self.notifier.ready(f"link {lc['url']} open, waiting for the autopilot")
        try:
            self._spawn(self._heartbeat_task())
            await self._connect()
            self._spawn(self._timesync_task())
            self._spawn(self._status_task())
            await self._identify()
            await self._request_streams()
            await self._control_loop()
        except FlightRefused as exc:
            self.end_reason = str(exc)
            self.exit_code = EXIT_REFUSED
            self.event("refused", str(exc))
        except asyncio.CancelledError:
            if not self._stop_requested:
                raise
        finally:
            for t in self._tasks:
                t.cancel()
            for t in self._tasks:
                try:
                    await t
                except (asyncio.CancelledError, Exception):
                    pass
            if self._grace_handle is not None:
                self._grace_handle.cancel()
            self.signals.close()
            self.event("end", self.end_reason or self.phase, exit_code=self.exit_code,
                       link_stats=self.link.stats.as_dict(), rejected=dict(self.telem.rejected))
            await self.link.close()
            self.events.close()
            self.notifier.stopping(f"{self.end_reason or self.phase} (exit {self.exit_code})")
            self.notifier.close()
        return self.exit_code

    async def _connect(self) -> None:
        self.set_phase("CONNECT")
        t_start = time.perf_counter()
        deadline = t_start + self.cfg["link"]["heartbeat_timeout_s"]
        next_ask = t_start + 1.0
        while self.telem.heartbeat_count == 0:
            now = time.perf_counter()
            if now > deadline:
                raise FlightRefused(f"no PX4 autopilot heartbeat on {self.cfg['link']['url']} within "
                                    f"{self.cfg['link']['heartbeat_timeout_s']:g} s")
            if now > next_ask:
                # A heartbeat is 1 Hz of vehicle time; a lockstep simulator's clock may stand
                # still. Ask for one (broadcast), which PX4 answers like any requested message.
                next_ask = now + 1.0
                self.link.send(self.link.mav.command_long_encode(0, 0, MAV_CMD_REQUEST_MESSAGE, 0,
                                                                 float(MSG_IDS["HEARTBEAT"]), 0, 0, 0, 0, 0, 0))
            self.notifier.loop_alive()
            await asyncio.sleep(0.02)
        t = self.telem
        self.event("autopilot", f"PX4 autopilot: system {t.target_system}, component {t.target_component}, "
                                f"type {t.vehicle_type}, mode {t.mode_name}, {'armed' if t.armed else 'disarmed'}")

    async def _identify(self) -> None:
        self.set_phase("IDENTIFY")
        res = await self.command(MAV_CMD_REQUEST_MESSAGE, float(MSG_IDS["AUTOPILOT_VERSION"]))
        # the message itself may come just before or after the ACK
        for _ in range(50):
            if self.telem.autopilot_version is not None:
                break
            await asyncio.sleep(0.01)
        if self.telem.autopilot_version is None:
            raise FlightRefused(f"the autopilot did not send AUTOPILOT_VERSION "
                                f"(REQUEST_MESSAGE result {MAV_RESULT_NAMES.get(res, res)})")
        self.firmware = firmware_from_autopilot_version(self.telem.autopilot_version, BRIDGE_MARKERS)
        self.event("firmware", self.firmware.text, capabilities=self.firmware.capabilities)
        sync = self.cfg["loop"]["sync_inputs"]
        if sync == "on" or (sync == "auto" and self.firmware.is_hil_bridge):
            # Streams at least as fast as ATTITUDE must be of the attitude's instant before a
            # cycle runs; slower ones are used as they are.
            att_rate = self.cfg["streams"]["ATTITUDE"] or self.cfg["loop"]["rate_hz"]
            self._sync_imu = self.cfg["streams"]["HIGHRES_IMU"] >= att_rate
            self._sync_pos = self.cfg["streams"]["LOCAL_POSITION_NED"] >= att_rate
            if self.firmware.lockstep:
                # A lockstep bridge sends the whole instant in one burst and its time waits
                # for our answer: wait for all of it (up to the input-age limit, where the
                # safety layer takes over) rather than fly on a partial instant after a
                # stall of this machine, which would make the flight differ from run to run.
                self._sync_grace_s = max(self._sync_grace_s, self.cfg["safety"]["input_max_age_s"])
        fl = self.cfg["flight"]
        if fl["takeoff"] == "climb" or (fl["takeoff"] == "auto" and not self.firmware.is_hil_bridge):
            self._takeoff_lift_m = fl["takeoff_height_m"]
        ld = self.cfg["flight"]["land_detector"]
        self._use_autopilot_landed = ld == "autopilot" or (ld == "auto" and not self.firmware.is_hil_bridge)
        if self.output == "actuators":
            ok, why = self.firmware.accepts_actuator_setpoints()
            if not ok:
                raise FlightRefused(f"output mode 'actuators' refused: {why}")
            self.event("output", why)
        if not self.firmware.capabilities & 64 and self.output in ("attitude", "rates"):
            self.event("warning", "autopilot does not advertise SET_ATTITUDE_TARGET; trying anyway")

    async def _read_param(self, name: str) -> float | None:
        """One PX4 parameter by name (PARAM_REQUEST_READ); None if there is no answer (PX4 does
        not answer an unknown name)."""
        lc = self.cfg["link"]
        for _ in range(lc["command_retries"] + 1):
            self.telem.params.pop(name, None)
            self.link.send(self.link.mav.param_request_read_encode(
                self.telem.target_system, self.telem.target_component, name.encode("ascii"),
                PARAM_INDEX_BY_NAME))
            fut = self._loop.create_future()
            self._param_waiters[name] = fut
            try:
                return await asyncio.wait_for(fut, lc["command_timeout_s"])
            except asyncio.TimeoutError:
                continue
            finally:
                self._param_waiters.pop(name, None)
        return None

    async def _stream_ceilings(self) -> None:
        """How fast each control stream's source updates on this autopilot: PX4's parameters;
        the HIL bridge gives what is asked (its streams are timed by its own clock)."""
        for name in REQUIRED_STREAMS:
            self.stream_ceilings_hz[name] = math.inf
        if self.firmware is None or self.firmware.is_hil_bridge:
            return
        values: dict[str, float | None] = {}
        for name, (param, to_hz, text) in PX4_STREAM_SOURCES.items():
            if param not in values:
                values[param] = await self._read_param(param)
            v = values[param]
            if v is None or not math.isfinite(v) or v <= 0:
                self.event("warning", f"{param} not readable: the {name} rate is checked against the "
                                      f"asked rate only")
                continue
            self.stream_ceilings_hz[name] = float(to_hz(v))
            self._stream_ceiling_why[name] = text.format(v)
        self.event("streams", "sources on the autopilot: " + ", ".join(
            f"{k} <= {v:.0f} Hz ({self._stream_ceiling_why[k]})" for k, v in self.stream_ceilings_hz.items()
            if math.isfinite(v)), ceilings_hz=self.stream_ceilings_hz)

    async def _request_streams(self) -> None:
        self.set_phase("STREAMS")
        await self._stream_ceilings()
        for name, hz in self.cfg["streams"].items():
            if hz <= 0:
                continue
            res = await self.command(MAV_CMD_SET_MESSAGE_INTERVAL, float(MSG_IDS[name]), 1e6 / hz)
            if res != MAV_RESULT_ACCEPTED:
                msg = f"SET_MESSAGE_INTERVAL {name} {hz:g} Hz: {MAV_RESULT_NAMES.get(res, 'no answer')}"
                if name in REQUIRED_STREAMS:
                    raise FlightRefused(msg)
                self.event("warning", msg)

    def stream_expectation(self, name: str) -> tuple[float, float, str]:
        """For a control stream: the rate the controller needs (loop.stream_min_hz: slower is
        refused), the rate it should reach on a healthy link ((1 − stream_rate_tolerance) ×
        the asked rate capped by its source's update rate on the autopilot: slower is a
        warning), and what was asked of whom, for the messages."""
        lc = self.cfg["loop"]
        asked = self.cfg["streams"][name]
        ceiling = self.stream_ceilings_hz.get(name, math.inf)
        expect = min(asked if asked > 0 else math.inf, ceiling)
        healthy = (1.0 - lc["stream_rate_tolerance"]) * expect if math.isfinite(expect) else 0.0
        src = (f", its source gives <= {ceiling:.0f} Hz ({self._stream_ceiling_why[name]})"
               if ceiling < (asked if asked > 0 else math.inf) else "")
        return lc["stream_min_hz"][name], healthy, f"asked {asked:g} Hz{src}"

    def _verify_streams(self) -> None:
        """A stream slower than the controller needs is refused (exit 4); one slower than a
        healthy link would give is flown with a warning: PX4 over a serial link shares its
        TX budget (baud/20 B/s) among its streams and sends them slower than asked, by design."""
        window = self.cfg["loop"]["stream_check_s"]
        problems, slow = [], []
        for name, s in (("ATTITUDE", self.telem.attitude), ("HIGHRES_IMU", self.telem.imu),
                        ("LOCAL_POSITION_NED", self.telem.position)):
            rate = self.telem.rate_hz(s, window)
            self.stream_rates[name] = rate
            floor, healthy, asked = self.stream_expectation(name)
            if rate < floor:
                problems.append(f"{name} arrives at {rate:.0f} Hz ({asked}); the controller needs >= "
                                f"{floor:g} Hz (loop.stream_min_hz)")
            elif rate < healthy:
                slow.append(f"{name} arrives at {rate:.0f} Hz ({asked}; a healthy link gives >= "
                            f"{healthy:.0f} Hz): a link budget or losses; flying, the controller needs "
                            f">= {floor:g} Hz")
        self.event("streams", ", ".join(f"{k} {v:.0f} Hz" for k, v in self.stream_rates.items()),
                   rates=self.stream_rates)
        if problems:
            raise FlightRefused("streams too slow (vehicle time): " + "; ".join(problems))
        for w in slow:
            self.event("warning", w)

    # ------------------------------------------------------------------ the loop
    async def _control_loop(self) -> None:
        self.set_phase("PRESTREAM")
        # Everything built so far (modules, controller, observer weights) is long-lived: move it
        # out of the collector's sight so a collection in the 250 Hz loop has little to walk.
        gc.collect()
        gc.freeze()
        loop = self._loop
        timer = self.cfg["loop"]["trigger"] == "timer"
        next_tick = time.perf_counter()
        self._end_deadline_local = math.inf
        while self.phase not in ("DONE",):
            self._wake = loop.create_future()
            if timer:
                next_tick += self.period_s
                delay = next_tick - time.perf_counter()
                if delay < -self.period_s:
                    self.stats.misses += 1
                    next_tick = time.perf_counter()
                    delay = 0.0
                h = loop.call_later(max(0.0, delay), self._wakeup, "timer")
            else:
                # watchdog: wake even without new attitude, to check input ages
                h = loop.call_later(1.5 * self.period_s, self._wakeup, "timeout")
            await self._wake
            h.cancel()
            if self._wake_reason == "timeout" and self._grace_handle is not None and self._instant_incomplete():
                # The rest of this instant (IMU, position) is on its way and the grace timer
                # is running: the watchdog must not run the cycle on the previous instant's
                # data (it would command on a position one step old).
                continue
            if self._grace_handle is not None:
                self._grace_handle.cancel()
                self._grace_handle = None
            self._cycle(self._wake_reason)
            self.notifier.loop_alive()
            if self._fault_hang_at_s is not None and self.telem.attitude.t_vehicle_s >= self._fault_hang_at_s:
                self.event("fault", f"injected: the control loop hangs at vehicle t = "
                                    f"{self.telem.attitude.t_vehicle_s:.3f} s ($COMPANION_FAULT_HANG_S)")
                await asyncio.Event().wait()     # never set: the loop stops, the other tasks go on
            if self.phase in ("TAKEN_OVER", "HELD") and self._monitor_done():
                break

    def _monitor_done(self) -> bool:
        # After handing control back we only watch: until disarmed, or end_wait_s passed
        # (vehicle time, or the same in wall time if the vehicle's clock stopped).
        t = self.telem
        wait = self.cfg["flight"]["end_wait_s"]
        if not t.armed:
            return True
        if self._phase_t0_vehicle is not None and t.attitude.t_vehicle_s - self._phase_t0_vehicle >= wait:
            return True
        return time.perf_counter() - self._phase_t0_local >= wait

    def _cycle(self, reason: str) -> None:
        now = time.perf_counter()
        t = self.telem
        st = self.stats
        phase = self.phase
        new_data = t.attitude.t_vehicle_s > self._last_cycle_att_t
        if reason in ("timeout", "grace") and not new_data:
            st.timeouts += 1
        elif reason == "grace":
            st.grace_cycles += 1
        if phase not in COMMANDING:
            return
        if not t.have_all():
            if phase == "PRESTREAM":
                # also starts a lockstep bridge; stamped with the latest instant seen, so
                # that a lockstep bridge steps once for it however many kicks go out
                self._send(self._idle, _stamp_ms(t.attitude.t_vehicle_s) if t.attitude.count else 0)
            return
        age, which = t.max_input_age_s(now)
        if phase in FLYING:
            bad = self.safety.check_inputs(age, which)
            if bad:
                self._safe_action(bad)
                return
        if not new_data and self.cfg["loop"]["trigger"] == "attitude":
            if phase in FLYING:
                return      # nothing new to act on; a repeated command would add a lockstep step
            self._send(self._idle, _stamp_ms(t.attitude.t_vehicle_s))
            return
        # one cycle on fresh data
        if self._last_cycle_local is not None:
            iv = now - self._last_cycle_local
            st.intervals_s.append(iv)
            if iv > 1.5 * self.period_s and phase in FLYING and self.cfg["loop"]["trigger"] == "timer":
                st.misses += 1
        self._last_cycle_local = now
        self._last_cycle_att_t = t.attitude.t_vehicle_s
        st.cycles += 1
        meas = t.measurement()
        prev = self._last_meas
        self._last_meas = meas
        dt = elapsed_s(meas.t_s, prev.t_s) if prev is not None else 0.0
        if not 0.0 <= dt <= 0.1:
            self._height_filter.reset()
            dt = 0.0
        self._pos_filtered = self._height_filter.update(meas.pos_ned_m, meas.vel_ned_m_s, dt)
        self._z_filtered = self._pos_filtered[2]
        if phase == "PRESTREAM" and self._prestream_pos is None:
            self._prestream_pos = self._pos_filtered
        if phase not in FLYING:
            # the measured heights of the last ANCHOR_HEIGHT_WINDOW_S, for the anchor's ground
            zw = self._z_window
            zw.append((meas.t_s, meas.pos_ned_m[2]))
            while zw and meas.t_s - zw[0][0] > ANCHOR_HEIGHT_WINDOW_S:
                zw.popleft()
        tb_ms = _stamp_ms(meas.t_s)
        if phase in FLYING:
            if prev is not None and dt > 0.0:
                self._check_heading_reset(prev, meas, dt)
            self._fly_cycle(meas, now, age, tb_ms)
        else:
            self._ground_cycle(meas, now, age, tb_ms)

    def _send(self, sp, time_boot_ms: int) -> None:
        self.link.send(encode_setpoint(self.link.mav, sp, time_boot_ms, self.telem.target_system,
                                       self.telem.target_component))

    # ---------------------------------------------------------- on the ground
    def _ground_cycle(self, meas: Measurement, now: float, age: float, tb_ms: int) -> None:
        self._ground_step(meas)
        if self.phase in FLYING:
            # take-off: the controller's first cycle is on the measurement it was reset with
            # (trajectory time 0), as in the in-process runner
            self._fly_cycle(meas, now, age, tb_ms)
        elif self.phase in COMMANDING:
            if self.phase == "PRESTREAM":
                # answers to new instants only (not the watchdog's repeats), so that the
                # pre-stream is the same length in vehicle time however the machine is loaded
                self._prestream_sent += 1
            self._send(self._idle, tb_ms)
            self._log_row(meas, None, None, self._idle, now, age, sent=True)

    def _ground_step(self, meas: Measurement) -> None:
        t = self.telem
        phase = self.phase
        if self._phase_t0_vehicle is None:
            self._phase_t0_vehicle = meas.t_s
        elapsed = meas.t_s - self._phase_t0_vehicle
        if phase == "PRESTREAM":
            # counted in answered instants and ended at a vehicle time (below), never in
            # wall time, so a lockstep start is the same whichever process started first
            need = max(self.cfg["loop"]["prestream_s"], self.cfg["loop"]["stream_check_s"])
            if self._prestream_end_s is None:
                # At least need − PRESTREAM_SLACK_S of streaming, and not before vehicle time
                # `need`: a lockstep simulator that starts at 0 may have taken a step or two
                # before our first answer (its t = 0 samples lost before we listened, a kick),
                # and this ends the pre-stream at the same instant whatever those were, so
                # the flight meets the same seeded noise every time.
                self._prestream_end_s = max(need, meas.t_s + need - PRESTREAM_SLACK_S)
            if (self._prestream_sent >= math.ceil((need - PRESTREAM_SLACK_S) * self.cfg["loop"]["rate_hz"])
                    and meas.t_s >= self._prestream_end_s - 1e-6):
                try:
                    self._verify_streams()
                    self._check_start(meas)
                except FlightRefused as exc:
                    self.end_reason = str(exc)
                    self.exit_code = EXIT_REFUSED
                    self.event("refused", str(exc))
                    self.set_phase("DONE")
                    return
                if t.armed and t.offboard:
                    self._start_flight(meas)
                elif self.cfg["flight"]["arming"] == "auto":
                    if t.armed:
                        self._refuse("the vehicle is already armed and not in OFFBOARD; the companion "
                                     "will not take control of an armed vehicle by itself")
                        return
                    self.set_phase("OFFBOARD_REQ")
                    self._seq_send(MAV_CMD_DO_SET_MODE, 1.0, float(MAIN_OFFBOARD), 0.0)
                else:
                    self.set_phase("WAIT_PILOT")
                    self.event("info", "waiting for the pilot to arm and switch to OFFBOARD")
        elif phase == "WAIT_PILOT":
            if t.armed and t.offboard:
                try:
                    self._check_start(meas)     # the pilot may hand over anywhere
                except FlightRefused as exc:
                    self._safe_action(f"handed over away from the trajectory's start: {exc}")
                    return
                self._start_flight(meas)
            elif elapsed > self.cfg["flight"]["pilot_wait_s"]:
                self._refuse(f"the pilot did not arm and switch to OFFBOARD within "
                             f"{self.cfg['flight']['pilot_wait_s']:g} s")
        elif phase == "OFFBOARD_REQ":
            # Decisions are taken here, in the cycle, on what the messages say (not on when a
            # task wakes up), so a lockstep flight is the same every time.
            if t.offboard:
                self.set_phase("ARMING")
                self._seq_send(MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            else:
                self._seq_check("OFFBOARD")
        elif phase == "ARMING":
            if t.armed and t.offboard:
                self._start_flight(meas)
            else:
                self._seq_check("arming")
        elif phase == "LANDED":
            if not t.armed:
                self._finish_landed()
            elif elapsed >= self.cfg["flight"]["landed_hold_s"]:
                if self._seq_cmd is None:
                    self._seq_send(MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
                else:
                    self._seq_check("disarm", fatal=False)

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

    def _refuse(self, why: str) -> None:
        self.end_reason = why
        self.exit_code = EXIT_REFUSED
        self.event("refused", why)
        self.set_phase("DONE")

    def _check_start(self, meas: Measurement) -> None:
        """The vehicle must stand still where the pre-take-off checks found it, and the
        trajectory must start on the ground. Not the EKF origin: the trajectory is anchored
        at the take-off point (:class:`~companion.trajectories.Anchor`)."""
        tol = self.cfg["safety"]["start_tolerance_m"]
        p0 = self.base_trajectory.sample(0.0).pos_ned_m
        if abs(p0[2]) > tol:
            raise FlightRefused(f"the trajectory starts {-p0[2]:.2f} m above the ground (its down = "
                                f"{p0[2]:g} m at t = 0; the take-off is from the ground, limit "
                                f"safety.start_tolerance_m = {tol:g} m)")
        s, p = self._prestream_pos, self._pos_filtered
        if s is None or p is None:
            raise FlightRefused("no position before take-off")
        d = math.dist(s, p)
        if d > tol:
            raise FlightRefused(f"the vehicle moved {d:.2f} m since the pre-take-off checks began "
                                f"(NED {tuple(round(v, 2) for v in s)} -> {tuple(round(v, 2) for v in p)} m, "
                                f"filtered; limit safety.start_tolerance_m = {tol:g} m): it must stand "
                                f"still on the ground to take off")

    def _last_statustext(self) -> str:
        return f"({self.telem.statustexts[-1]})" if self.telem.statustexts else ""

    def _start_flight(self, meas: Measurement) -> None:
        self.controller.reset(meas)
        self.safety.reset()
        lift = self._takeoff_lift_m
        # a vertical take-off first (flight.takeoff), then the trajectory's clock starts
        self._takeoff_t0 = meas.t_s
        self._t0 = meas.t_s + (self.cfg["flight"]["takeoff_time_s"] if lift > 0.0 else 0.0)
        self._z_ground = self._z_filtered     # averaged over the pre-stream on the ground
        # The take-off point: north/east and heading as measured now, the position the
        # controller flies on (PX4's EKF wanders by 0.1-0.2 m on the ground, so a filtered
        # point would start the flight with that error, anchored at a place the estimate has
        # already left); the ground height the mean measured height of the last 0.5 s (noise
        # on the height, as the paper's σ 0.14 m, is averaged out). On the bridge's exact,
        # noise-free start this is that point to the bit: the reference is then the configured
        # trajectory unchanged.
        zs = [z for _, z in self._z_window] or [meas.pos_ned_m[2]]
        # (equal samples give that value exactly, which a float sum divided back need not)
        z_anchor = zs[0] if min(zs) == max(zs) else math.fsum(zs) / len(zs)
        self.anchor = Anchor(meas.pos_ned_m[0], meas.pos_ned_m[1], z_anchor, meas.euler_rad[2],
                             self.base_trajectory.sample(0.0), keep_heading=self.cfg["flight"]["anchor_heading"],
                             lift_m=lift)
        self.trajectory = AnchoredTrajectory(self.base_trajectory, self.anchor)
        self.safety.set_origin(self.anchor.north_m, self.anchor.east_m, self.anchor.ground_down_m)
        a = self.anchor
        self.event("anchor", f"trajectory anchored at the take-off point NED ({a.north_m:.3f}, {a.east_m:.3f}, "
                             f"{a.ground_down_m:.3f}) m, heading {math.degrees(a.yaw_rad):.2f} deg: reference = "
                             f"trajectory + ({a.offset_ned_m[0]:.3f}, {a.offset_ned_m[1]:.3f}, "
                             f"{a.offset_ned_m[2]:.3f}) m, yaw + {math.degrees(a.yaw_offset_rad):.2f} deg"
                             + (f", after a {lift:g} m vertical take-off" if lift > 0.0 else ""),
                   **a.as_dict())
        self._seq_cmd = None
        self.set_phase("TAKEOFF" if lift > 0.0 else "FLY")
        self.event("flight", f"flying {getattr(self.trajectory, 'name', type(self.trajectory).__name__)} "
                             f"for {self.duration_s:g} s with {self.controller.name} ({self.output})")

    # ---------------------------------------------------------- in the air
    def _reference(self, meas: Measurement) -> TrajectoryPoint:
        t_traj = elapsed_s(meas.t_s, self._t0)
        if self.phase == "TAKEOFF":
            if t_traj < 0.0:
                return self._takeoff_reference(elapsed_s(meas.t_s, self._takeoff_t0), t_traj)
            self.set_phase("FLY")
        if self.phase == "FLY" and t_traj >= self.duration_s:
            self._land_from = self.trajectory.sample(self.duration_s)
            self._land_t0 = meas.t_s
            self.set_phase("LAND")
        if self.phase == "FLY":
            return self.trajectory.sample(t_traj)
        return self._land_reference(elapsed_s(meas.t_s, self._land_t0), t_traj)

    def _takeoff_reference(self, tau: float, t_traj: float) -> TrajectoryPoint:
        """TAKEOFF: straight up from the ground below the trajectory's first point to it
        (lifted by takeoff_height_m), minimum jerk over takeoff_time_s, at its heading. Why:
        the paper's circle moves off at 1.26 m/s from the ground; on PX4 SIH, whose EKF
        wanders on the ground by 0.1-0.3 m/s, that chase a few cm above the ground banked the
        vehicle 20 deg into the ground and the EKF lost its height (docs/companion.md)."""
        from ..trajectories import min_jerk

        p = self.trajectory.sample(0.0)
        T = self.cfg["flight"]["takeoff_time_s"]
        z_g = self.anchor.ground_down_m
        dz = p.pos_ned_m[2] - z_g
        s, s1, s2, s3 = min_jerk(tau / T)
        return TrajectoryPoint(t_s=t_traj, pos_ned_m=(p.pos_ned_m[0], p.pos_ned_m[1], z_g + dz * s),
                               vel_ned_m_s=(0.0, 0.0, dz * s1 / T), acc_ned_m_s2=(0.0, 0.0, dz * s2 / T ** 2),
                               jerk_ned_m_s3=(0.0, 0.0, dz * s3 / T ** 3), yaw_rad=p.yaw_rad)

    def _land_reference(self, tau: float, t_traj: float) -> TrajectoryPoint:
        """LAND: from the trajectory's last point, brake to rest and go down at land_speed to
        just below the ground (so the vehicle settles with the thrust reduced and the landed
        detection takes over). Both are smoothstep blends (3u² − 2u³ of the velocity), so the
        reference's velocity and acceleration have no steps — a step at 5 m would be a jolt the
        controller answers with a tilt: braking peaks at 1 m/s² over at least 1.5 s, the
        descent speed comes in over 2 s."""
        lf = self._land_from
        v_land = self.cfg["flight"]["land_speed_m_s"]
        (px, py, pz), (vx, vy, vz0) = lf.pos_ned_m, lf.vel_ned_m_s
        T = max(1.5, 1.5 * math.hypot(vx, vy) / 1.0)
        u = min(1.0, tau / T)
        k_pos = T * (u - u ** 3 + 0.5 * u ** 4)            # ∫ (1 − s) dτ
        k_vel = 1.0 - (3 * u * u - 2 * u ** 3)
        k_acc = -6 * u * (1 - u) / T
        Tr = 2.0
        w = min(1.0, tau / Tr)
        dv = v_land - vz0
        if tau < Tr:
            z = pz + vz0 * tau + dv * Tr * (w ** 3 - 0.5 * w ** 4)
            vz = vz0 + dv * (3 * w * w - 2 * w ** 3)
            az = dv * 6 * w * (1 - w) / Tr
        else:
            z = pz + vz0 * Tr + dv * Tr * 0.5 + v_land * (tau - Tr)
            vz, az = v_land, 0.0
        z_end = self._z_ground + 0.3
        if z >= z_end:
            z, vz, az = z_end, 0.0, 0.0
        return TrajectoryPoint(t_s=t_traj, pos_ned_m=(px + vx * k_pos, py + vy * k_pos, z),
                               vel_ned_m_s=(vx * k_vel, vy * k_vel, vz),
                               acc_ned_m_s2=(vx * k_acc, vy * k_acc, az), yaw_rate_rad_s=0.0,
                               yaw_rad=lf.yaw_rad)

    def _fly_cycle(self, meas: Measurement, now: float, age: float, tb_ms: int) -> None:
        ref = self._reference(meas)
        bad = self.safety.check_measurement(meas)
        if bad:
            self._safe_action(bad)
            return
        if self._use_autopilot_landed and self.telem.landed_state:
            # PX4's land detector, not the controller's heuristic: on PX4 SIH the EKF's
            # velocity on the ground is 0.1-0.3 m/s of noise, which the heuristic (|v| > 0.1
            # m/s = airborne) took for a lift-off at t = 0, so the controller banked the
            # vehicle on the ground (docs/companion.md, "PX4 SIH").
            set_landed = getattr(self.controller, "set_landed", None)
            if set_landed is not None:
                set_landed(self.telem.landed_state == MAV_LANDED_STATE_ON_GROUND)
        try:
            out = self.controller.update(meas, ref)
        except Exception as exc:   # noqa: BLE001 - the numerical core must not take the process down
            self._safe_action(f"controller raised {type(exc).__name__}: {exc}")
            return
        touchdown = self.phase == "LAND" and (self._z_filtered > self._z_ground - 0.5
                                              or self._stalled_on_ground(meas, ref))
        bad = self.safety.check_output(out, meas.t_s, check_observer=not touchdown)
        if bad:
            self._safe_action(bad)
            return
        self._send(out.setpoint, tb_ms)
        sent = time.perf_counter()
        st = self.stats
        st.commanded += 1
        st.cycle_us.append((sent - now) * 1e6)
        st.latency_us.append((sent - self._pending_att_local) * 1e6)
        self._last_ref, self._last_out = ref, out
        self._track_err_m = math.dist(ref.pos_ned_m, meas.pos_ned_m)
        self._healthy = observer_healthy(out)
        self._log_row(meas, ref, out, out.setpoint, now, age, sent=True, cycle_us=(sent - now) * 1e6,
                      latency_us=(sent - self._pending_att_local) * 1e6)
        if self.phase == "LAND":
            self._check_landed(meas)

    def _check_heading_reset(self, prev: Measurement, meas: Measurement, dt: float) -> None:
        """An estimator heading reset: the measured yaw steps by more than HEADING_RESET_DEG
        beyond what the gyro turned in one sample (PX4 SIH's EKF2 realigned its heading by
        10 deg, in one 4 ms sample, about 1 m after take-off). Shift the reference's heading
        by the same step, as PX4's own position control applies the EKF's heading-reset delta
        to its yaw setpoint, instead of yawing the vehicle back to the old heading."""
        a = self.anchor
        if a is None or not self.cfg["flight"]["anchor_heading"]:
            return
        d_meas = math.remainder(meas.euler_rad[2] - prev.euler_rad[2], 2.0 * math.pi)
        # yaw rate from the body rates (ψ̇ = (q sφ + r cφ)/cθ), over the sample
        phi, th = meas.euler_rad[0], meas.euler_rad[1]
        g = meas.gyro_frd_rad_s
        c_th = math.cos(th)
        if not (math.isfinite(d_meas) and all(math.isfinite(v) for v in g)) or abs(c_th) < 0.2:
            return
        step = d_meas - (g[1] * math.sin(phi) + g[2] * math.cos(phi)) / c_th * dt
        if abs(step) <= math.radians(HEADING_RESET_DEG):
            return
        a.yaw_offset_rad = math.remainder(a.yaw_offset_rad + step, 2.0 * math.pi)
        if self._land_from is not None:
            lf = self._land_from
            self._land_from = TrajectoryPoint(t_s=lf.t_s, pos_ned_m=lf.pos_ned_m, vel_ned_m_s=lf.vel_ned_m_s,
                                              acc_ned_m_s2=lf.acc_ned_m_s2, jerk_ned_m_s3=lf.jerk_ned_m_s3,
                                              yaw_rad=math.remainder(lf.yaw_rad + step, 2.0 * math.pi),
                                              yaw_rate_rad_s=lf.yaw_rate_rad_s)
        self.heading_resets.append((meas.t_s, step))
        self.event("heading_reset", f"the autopilot's heading stepped by {math.degrees(step):.2f} deg in one "
                                    f"sample (an estimator reset, not a turn): reference yaw shifted with it",
                   step_rad=step, yaw_offset_rad=a.yaw_offset_rad)

    def _stalled_on_ground(self, meas: Measurement, ref: TrajectoryPoint) -> bool:
        """With the autopilot's land detector (PX4): PX4 says it is on the ground, or, landing,
        the reference descends at the full land speed 0.2 m below the vehicle and the vehicle
        does not descend (in the air it follows at that speed; at the start of the descent the
        reference is slower, so a vehicle lagging there is not taken for one on the ground: it
        was, once, and the idle setpoints dropped it from 1 m). Why: PX4 SIH's EKF height
        drifted 0.2-0.3 m over a 20 s flight and kept drifting on the ground, so "back at the
        take-off height" never came, the landing was not seen and the observer, outside its
        free-flight model in ground contact, tripped the safety before PX4's detector spoke."""
        if not self._use_autopilot_landed or ref is None:
            return False
        if self.telem.landed_state == MAV_LANDED_STATE_ON_GROUND:
            return True
        # "does not descend": v_down < 0.25 m/s; SIH's EKF has also shown a vehicle sitting on
        # the ground at minimum thrust "rising" at 0.4 m/s
        return (ref.vel_ned_m_s[2] >= 0.9 * self.cfg["flight"]["land_speed_m_s"]
                and ref.pos_ned_m[2] - meas.pos_ned_m[2] > 0.2 and meas.vel_ned_m_s[2] < 0.25)

    def _check_landed(self, meas: Measurement) -> None:
        t = self.telem
        fl = self.cfg["flight"]
        z = self._z_filtered
        low = z > self._z_ground - 0.15
        near = (low and abs(meas.vel_ned_m_s[2]) < 0.25) or self._stalled_on_ground(meas, self._last_ref)
        # PX4's own verdict is the authority on PX4 (it disarms on it); on the bridge it must
        # agree with the height
        px4_landed = t.landed_state == MAV_LANDED_STATE_ON_GROUND and (low or self._use_autopilot_landed)
        # On the ground the controller only winds up against it (its reference is below the
        # ground); with actuator setpoints the mixer's desaturation can even lift the vehicle
        # off again. So contact (within 5 cm of the take-off height) ends the descent at once.
        contact = z > self._z_ground - 0.05 and abs(meas.vel_ned_m_s[2]) < 0.25
        if px4_landed or near or contact:
            if self._landed_since is None:
                self._landed_since = meas.t_s
            if px4_landed or contact or meas.t_s - self._landed_since >= fl["landed_hold_s"]:
                self.event("landed", f"touchdown at NED z {z:.2f} m, filtered (measured "
                                     f"{meas.pos_ned_m[2]:.2f} m, landed_state {t.landed_state})")
                self._seq_cmd = None
                self.set_phase("LANDED")
                return
        else:
            self._landed_since = None
        if meas.t_s - self._land_t0 > fl["land_timeout_s"]:
            self._safe_action(f"not landed after {fl['land_timeout_s']:g} s", force="land")

    def _safe_action(self, reason: str, force: str | None = None) -> None:
        # while landing, "hold" would park the vehicle in the air: PX4 finishes the landing
        action = force or ("land" if self.phase == "LAND" else self.cfg["safety"]["action"])
        self.safety.count(reason)
        self.set_phase("HELD")
        self.end_reason = f"safety: {reason}"
        self.exit_code = EXIT_ENDED_BY_TAKEOVER_OR_SAFETY
        main, sub, name = (MAIN_AUTO, SUB_LOITER, "HOLD (AUTO_LOITER)") if action == "hold" else \
            (MAIN_AUTO, SUB_LAND, "LAND (AUTO_LAND)")
        self.event("safety", f"{reason}; asking PX4 for {name}; companion stopped commanding",
                   action=action)
        self._spawn(self._safe_mode(main, sub, name))

    async def _safe_mode(self, main: int, sub: int, name: str) -> None:
        res = await self.set_mode(main, sub)
        self.event("safety", f"{name} request: {MAV_RESULT_NAMES.get(res, 'no answer')}")

    # ---------------------------------------------------------- logging and status
    def _log_row(self, meas, ref, out, sp, now, age, sent, cycle_us=math.nan, latency_us=math.nan) -> None:
        nan = math.nan
        row: dict[str, Any] = {
            "t_s": meas.t_s, "t_traj_s": elapsed_s(meas.t_s, self._t0) if self.phase in FLYING else nan,
            "t_local_s": now, "phase": self.phase,
            "meas_x": meas.pos_ned_m[0], "meas_y": meas.pos_ned_m[1], "meas_z": meas.pos_ned_m[2],
            "meas_vx": meas.vel_ned_m_s[0], "meas_vy": meas.vel_ned_m_s[1], "meas_vz": meas.vel_ned_m_s[2],
            "meas_phi": meas.euler_rad[0], "meas_theta": meas.euler_rad[1], "meas_psi": meas.euler_rad[2],
            "meas_p": meas.gyro_frd_rad_s[0], "meas_q": meas.gyro_frd_rad_s[1], "meas_r": meas.gyro_frd_rad_s[2],
            "input_age_ms": age * 1e3, "cycle_us": cycle_us, "latency_us": latency_us, "sent": int(sent),
            "landed_state": self.telem.landed_state,
        }
        if ref is not None:
            row.update(ref_x=ref.pos_ned_m[0], ref_y=ref.pos_ned_m[1], ref_z=ref.pos_ned_m[2],
                       ref_vx=ref.vel_ned_m_s[0], ref_vy=ref.vel_ned_m_s[1], ref_vz=ref.vel_ned_m_s[2],
                       ref_yaw=ref.yaw_rad)
        est = out.estimate if out is not None else None
        if est is not None:
            row.update(est_x=est.pos_ned_m[0], est_y=est.pos_ned_m[1], est_z=est.pos_ned_m[2],
                       est_vx=est.vel_ned_m_s[0], est_vy=est.vel_ned_m_s[1], est_vz=est.vel_ned_m_s[2],
                       est_phi=est.euler_rad[0], est_theta=est.euler_rad[1], est_psi=est.euler_rad[2],
                       est_p=est.rates_frd_rad_s[0], est_q=est.rates_frd_rad_s[1], est_r=est.rates_frd_rad_s[2],
                       est_healthy=int(est.healthy))
        row.update(setpoint_fields(sp))
        self.signals.append(row, out.signals if out is not None else {})

    def status(self) -> dict[str, Any]:
        t = self.telem
        iv = self.stats.intervals_s[-250:]
        return {
            "link": self.cfg["link"]["url"], "phase": self.phase, "mode": t.mode_name, "armed": t.armed,
            "t_vehicle_s": t.attitude.t_vehicle_s,
            "t_traj_s": (t.attitude.t_vehicle_s - self._t0) if self.phase in FLYING else None,
            "loop_hz": (len(iv) / sum(iv)) if iv and sum(iv) > 0 else 0.0,
            "misses": self.stats.misses, "track_err_m": self._track_err_m, "observer_healthy": self._healthy,
            "rx": self.link.stats.rx_packets if self.link else 0,
            "timesync_ms": (self.timesync_offset_ns * 1e-6) if self.timesync_offset_ns is not None else None,
        }

    async def _status_task(self) -> None:
        period = self.cfg["loop"]["status_period_s"]
        while True:
            await asyncio.sleep(period)
            self.signals.flush()
            if self.status_cb is not None:
                self.status_cb(self.status())

    def summary(self) -> dict[str, Any]:
        return {
            "exit_code": self.exit_code, "end_reason": self.end_reason, "final_phase": self.phase,
            "firmware": self.firmware.text if self.firmware else None,
            "output": self.output, "controller": getattr(self.controller, "name", "?"),
            "link": self.cfg["link"]["url"], "stream_rates_hz": self.stream_rates,
            "anchor": self.anchor.as_dict() if self.anchor is not None else None,
            "heading_resets": self.heading_resets,
            "timesync_offset_ms": (self.timesync_offset_ns * 1e-6) if self.timesync_offset_ns is not None else None,
            "timesync_rtt_ms": self.timesync_rtt_ms,
            "loop": self.stats.summary(), "safety_trips": self.safety.trips,
            "rejected_messages": dict(self.telem.rejected),
            "link_stats": self.link.stats.as_dict() if self.link else {},
            "mode_changes": [(px4_mode_name(a), px4_mode_name(b)) for _, a, b in self.telem.mode_changes],
        }

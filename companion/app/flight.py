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

Where each part lives (the Flight class is put together from them):

    flight_link.py      receive path, commands and ACKs, heartbeat, time sync
    flight_startup.py   CONNECT, IDENTIFY (firmware, refusals), STREAMS (asked, checked)
    flight_loop.py      the control loop: wake-ups, the cycle, the setpoint sent, the log row
    flight_ground.py    PRESTREAM, OFFBOARD_REQ, ARMING / WAIT_PILOT, the anchor, the start
    flight_airborne.py  TAKEOFF, FLY, LAND: the reference, the flying cycle, touchdown, LANDED
    flight_safety.py    TAKEN_OVER, HELD: takeovers, stop requests, the safe action
    flight_mission.py   --mission: download and planning (after IDENTIFY), MISSION_CURRENT / ITEM_REACHED
    flight_defs.py      what they share: MAVLink ids, exit codes, phase sets, loop statistics
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable

from ..estimation.position_filter import PositionFilter
from ..dds.link import DdsLink, is_dds_url
from ..link import MavlinkLink
from ..messages import DDS_ACTUATOR_OUTPUTS, Measurement, TrajectoryPoint
from ..signing import read_key_file
from ..trajectories import Anchor
from .flight_airborne import AirbornePhases
from .flight_defs import (  # noqa: F401  (BRIDGE_MARKERS, FlightRefused: imported from here)
    BRIDGE_MARKERS,
    COMMANDING,
    EXIT_OK,
    EXIT_REFUSED,
    FLYING,
    HEIGHT_FILTER_GAIN_1_S,
    FlightRefused,
    LoopStats,
)
from .flight_ground import GroundPhases
from .flight_link import FlightLink
from .flight_loop import ControlLoop
from .flight_mission import MissionPhases
from .flight_safety import TakeoverAndSafety
from .flight_startup import FlightStartup
from .fault_injection import InjectedFault
from .guard import Guard
from .safety import SafetyMonitor
from .sdnotify import Notifier
from .setpoints import idle_setpoint
from .signals import SIGNALS_FILE, EventLog, SignalLog
from .telemetry import FRAME_MESSAGES, Firmware, Telemetry, px4_mode_name


#: how often the signal log and the .tlog are handed to their writer threads [s]
LOG_FLUSH_S = 0.25


class Flight(FlightLink, FlightStartup, ControlLoop, GroundPhases, AirbornePhases, TakeoverAndSafety, MissionPhases):
    def __init__(self, cfg: dict, controller, trajectory, duration_s: float, log_dir: Path,
                 status: Callable[[dict], None] | None = None, vehicle_params=None,
                 fault: InjectedFault | None = None):
        self.cfg = cfg
        self.controller = controller
        #: systemd's notify protocol (a no-op outside a Type=notify unit): READY when the link
        #: is open, STATUS per phase, the watchdog fed by every completed control cycle
        self.notifier = Notifier()
        #: once the control loop runs, only its completed cycles feed the watchdog
        self._cycles_feed_watchdog = False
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
        self.link: MavlinkLink | DdsLink | None = None
        self.events = EventLog(self.log_dir / "events.jsonl")
        self.signals = SignalLog(self.log_dir / SIGNALS_FILE)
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
        self._land_creep_tau: float | None = None  # LAND's time its reference reached the creep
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
        self._takeoff = None                       # companion.takeoff.Takeoff of the TAKEOFF phase
        self._idle = idle_setpoint(self.output)
        self._stop_requested = False
        self._prestream_sent = 0
        self._sync_grace_s = float(self.cfg["loop"]["sync_grace_s"])
        self._prestream_end_s: float | None = None
        self._clock_wait_said = False              # the pre-stream's wait for the link's clock, said
        self._main_task: asyncio.Task | None = None
        #: the independent guard (companion/app/guard.py): its own thread, its own send path
        self.guard = Guard(cfg["safety"], self.telem, self._guard_send, self._guard_tripped_threadsafe,
                           torque_path=self.output in DDS_ACTUATOR_OUTPUTS)
        self._guard_sender = None
        #: a fault injected on purpose (companion fly --test-mode --test-fault; tests only)
        self._fault = fault if fault is not None else InjectedFault()
        if self._fault.kind is not None:
            self.event("test_mode", f"test mode: fault {self._fault} armed (--test-fault)")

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
        was_flying = self.phase in FLYING
        self.phase = phase
        if phase in FLYING and not was_flying:
            self.guard.engage(lambda: self.safety.origin_ned_m)
        elif phase not in FLYING:
            self.guard.release()
        self._mission_phase(phase)
        self.notifier.status(f"phase {phase}")
        if not self._cycles_feed_watchdog:
            # a phase change is progress (the start-up phases have no cycles); later a change
            # may come from outside the loop (the guard's trip on a hung loop): not a feed
            self.notifier.loop_alive()
        # vehicle time the phase began: now, or (no data yet) the first cycle's
        self._phase_t0_vehicle = self.telem.attitude.t_vehicle_s if self.telem.attitude.count else None
        self._phase_t0_local = time.perf_counter()

    def _fault_event(self) -> None:
        self.event("fault", f"injected ({self._fault}, --test-fault): {self._fault.what()} at vehicle t = "
                            f"{self.telem.attitude.t_vehicle_s:.3f} s")

    # ------------------------------------------------------------------ the guard
    def _guard_send(self, action: str) -> None:
        """From the guard's thread: the safe action, whatever the event loop is doing."""
        from .telemetry import MAIN_AUTO, SUB_LAND, SUB_LOITER

        from .flight_defs import MAV_CMD_DO_SET_MODE

        sub = SUB_LOITER if action == "hold" else SUB_LAND
        msg = self.link.mav.command_long_encode(self.telem.target_system, self.telem.target_component,
                                                MAV_CMD_DO_SET_MODE, 0, 1.0, float(MAIN_AUTO), float(sub), 0, 0, 0, 0)
        if self._guard_sender is not None:
            self._guard_sender(msg)
        elif self._loop is not None:
            self._loop.call_soon_threadsafe(self.link.send, msg)

    def _guard_tripped_threadsafe(self, why: str) -> None:
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._guard_tripped, why)

    def _guard_tripped(self, why: str) -> None:
        self.event("guard", f"the guard took over: {why}; it asked PX4 for "
                            f"{'HOLD' if self.cfg['safety']['action'] == 'hold' else 'LAND'} itself")
        if self.phase in FLYING:
            self._safe_action(f"guard: {why}")

    # ------------------------------------------------------------------ the run
    async def run(self) -> int:
        self._loop = asyncio.get_running_loop()
        lc = self.cfg["link"]
        key = None
        if lc["signing_key_file"]:
            key = read_key_file(lc["signing_key_file"], "link.signing_key_file")
        tlog = str(self.log_dir / "flight.tlog") if lc["tlog"] else None
        try:
            opener = DdsLink if is_dds_url(lc["url"]) else MavlinkLink
            self.link = await opener.open(lc["url"], source_system=lc["source_system"],
                                          source_component=lc["source_component"], tlog_path=tlog,
                                          signing_key=key, drain=True)
        except (OSError, ValueError) as exc:
            self.event("refused", str(exc))
            self.end_reason = str(exc)
            self.exit_code = EXIT_REFUSED
            return self.exit_code
        if lc["tlog"] and lc["tlog_control_rate_hz"] > 0:
            self.link.set_tlog_decimation(self._tlog_decimation(lc["tlog_control_rate_hz"]))
        self.link.on_message = self._on_message
        self.link.set_telemetry_handler(self._on_telemetry, FRAME_MESSAGES)
        self.link.on_disconnect = self._on_link_lost
        self.link.on_reconnect = self._on_link_back
        self._guard_sender = self.link.threadsafe_sender()
        self.guard.start()
        self._main_task = asyncio.current_task()
        self.event("link", f"opened {lc['url']}")
        if isinstance(self.link, DdsLink):
            self.event("link", f"PX4 over uXRCE-DDS: {self.link.format_check}")
        self.notifier.ready(f"link {lc['url']} open, waiting for the autopilot")
        try:
            self._spawn(self._heartbeat_task())
            await self._connect()
            self._spawn(self._timesync_task())
            self._spawn(self._status_task())
            self._spawn(self._log_flush_task())
            await self._identify()
            await self._check_autopilot_params()   # before anything streams or arms
            await self._prepare_mission()          # --mission: planned before anything flies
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
            self.guard.stop()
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

    def _tlog_decimation(self, hz: float) -> dict[int, int]:
        """Message id -> keep 1 in n in the .tlog: the streams asked faster than ``hz`` and the
        setpoints (sent at the loop rate); signals.mcap has their values at the full rate."""
        from pymavlink.dialects.v20 import common as mavlink2

        from .flight_defs import MSG_IDS

        keep = {MSG_IDS[name]: round(rate / hz) for name, rate in self.cfg["streams"].items()
                if name in MSG_IDS and rate > hz}
        n = round(self.cfg["loop"]["rate_hz"] / hz)
        for mid in (mavlink2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, mavlink2.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET,
                    mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED):
            keep[mid] = n
        return keep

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

    async def _log_flush_task(self) -> None:
        # What was logged reaches the kernel within LOG_FLUSH_S, so a SIGKILL (or an OOM kill)
        # loses at most that much: the .tlog's 64 KiB chunks were 1.4 s of traffic.
        while True:
            await asyncio.sleep(LOG_FLUSH_S)
            self.signals.flush()
            self.link.flush_log()

    async def _status_task(self) -> None:
        period = self.cfg["loop"]["status_period_s"]
        while True:
            await asyncio.sleep(period)
            if self.status_cb is not None:
                self.status_cb(self.status())

    def summary(self) -> dict[str, Any]:
        return {
            "exit_code": self.exit_code, "end_reason": self.end_reason, "final_phase": self.phase,
            "firmware": self.firmware.text if self.firmware else None,
            "output": self.output, "controller": getattr(self.controller, "name", "?"),
            # the observer's kernels: compiled (the default) or interpreted (companion.jit)
            "observer_backend": getattr(getattr(self.controller, "observer", None), "backend", None),
            # compiled (the NDI-FTSMC's cycle in numba, the default) or reference (interpreted)
            "controller_backend": getattr(self.controller, "backend", None),
            "link": self.cfg["link"]["url"], "stream_rates_hz": self.stream_rates,
            "anchor": self.anchor.as_dict() if self.anchor is not None else None,
            "heading_resets": self.heading_resets,
            "timesync_offset_ms": (self.timesync_offset_ns * 1e-6) if self.timesync_offset_ns is not None else None,
            "timesync_rtt_ms": self.timesync_rtt_ms,
            "loop": self.stats.summary(), "safety_trips": self.safety.trips,
            "rejected_messages": dict(self.telem.rejected),
            "link_stats": self.link.stats.as_dict() if self.link else {},
            "mode_changes": [(px4_mode_name(a), px4_mode_name(b)) for _, a, b in self.telem.mode_changes],
            "mission": self._mission_summary(),
        }

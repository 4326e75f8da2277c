"""The HIL session through a real PX4: PX4 v1.15 SITL flies the simulated F450.

``sim-bridge px4-session`` (and ``bin/demo --px4``) runs, each a process of its own, stopped by
PID at the end:

1. ``sim-bridge hil --lockstep`` on TCP 127.0.0.1:4560 (the F450 physics, wind, gusts and
   noise of the scenario; its truth log);
2. PX4 SITL ``extsim`` (airframe 10016, which connects to 127.0.0.1:4560) with the F450
   parameters of ``firmware_params/px4_sitl_f450.params`` set before arming; the session waits
   for PX4's EKF (attitude and local position);
3. the flight, either
   * ``--flight companion``: ``companion fly --link udpin://0.0.0.0:14540 --output rates``
     (PX4's offboard port; PX4's estimator, rate controller and mixer run, its
     HIL_ACTUATOR_CONTROLS fly the simulated F450), or
   * ``--flight px4-position``: PX4's own position controller flies the same reference
     (sim_bridge/px4_position_flight.py: SET_POSITION_TARGET_LOCAL_NED with position,
     velocity, acceleration and yaw at every ATTITUDE, anchored at the take-off point after
     the companion config's vertical take-off; PX4's AUTO_LAND), the baseline, or
   * ``--flight px4``: PX4's own modes over MAVLink (takeoff, hold, land, disarm);
4. the score (companion and px4-position alike, :func:`score_flight`): the bridge's truth is
   brought into PX4's local frame (PX4's local origin is where its EKF started, not the
   bridge's origin): the offset is measured as the mean of truth minus PX4's LOCAL_POSITION_NED
   at the same vehicle time while the vehicle stands on the ground (in lockstep PX4's clock is
   HIL_SENSOR.time_usec, the truth's clock); then the MSE table (the trajectory's whole time,
   and from FROM_S on) and the plots as ``bin/demo`` prints them for the emulated bridge.

PX4 SITL uses fixed ports (UDP 14540/14550 out, TCP 4560 to the simulator), so one session at a
time per network namespace.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion import jsonio
from companion.config import ConfigError
from companion.messages import DDS_ACTUATOR_OUTPUTS

from .session_progress import BridgeLines, SessionProgress, expected_session_s
from .px4_sitl import OFFBOARD_UDP_PORT, SIMULATOR_TCP_PORT, Px4Sitl, Px4SitlError
from .px4_ulog import UlogError, clock_offset_s, estimate_errors, plot_px4_against_truth, read_px4_ulog, session_ulogs
from .processes import (BRIDGE_RT_PRIORITY, COMPANION_RT_PRIORITY, RELAY_RT_PRIORITY, fifo_preexec,
                        free_udp_port, rt_permitted, stop_process)
from .sensor_model import DEFAULT_SENSOR_MODEL, NOISE_PLACEMENTS

REPO = Path(__file__).resolve().parents[1]
DEFAULT_PARAMS = REPO / "firmware_params" / "px4_sitl_f450.params"
DEFAULT_TRAJECTORY = REPO / "configs" / "trajectories" / "px4_circle_from_origin.yaml"
#: the companion's configuration for PX4 SITL (the stream rates PX4 gives; configs/companion_px4_hil.yaml)
DEFAULT_COMPANION_CONFIG = REPO / "configs" / "companion_px4_hil.yaml"
#: the DDS namespace of the measurement-noise relay's side (the companion's link reads it)
DDS_RELAY_NAMESPACE = "relay"
#: the companion's link file over DDS (its URL replaced by the session's)
DDS_LINK_FILE = "dds_sitl"
#: the second score window starts here (trajectory seconds): after PX4's own take-off logic
FROM_S = 20.0


class SessionError(RuntimeError):
    pass


def _print(text: str) -> None:
    print(text, flush=True)


@dataclass
class Px4HilSession:
    """The bridge (``sim-bridge hil --lockstep``) + PX4 SITL extsim, started and stopped together."""

    out_dir: Path
    scenario: str = "nominal"
    seed: int | None = None             # the bridge's --seed (default: the scenario file's)
    vehicle: str | None = None          # the bridge's --vehicle (default: the scenario's)
    params_file: Path | None = DEFAULT_PARAMS
    speed: float | None = None          # the bridge's --speed (None: as fast as PX4 answers)
    #: the bridge steps once per PX4 actuator message (PX4's clock is the simulation's); False:
    #: it steps on the wall clock and holds PX4's last motor commands between them, as a
    #: vehicle's motors do (a torque or motor setpoint from the companion over DDS: PX4's
    #: allocator then outputs only when the companion's setpoint comes, and a lockstep
    #: simulation would wait on the companion's own round trip every step)
    lockstep: bool = True
    #: the companion flies over PX4's uXRCE-DDS bridge (thrust_torque, motors, or rates and
    #: attitude over DDS): the session starts the Micro XRCE-DDS Agent before PX4, has PX4 stamp
    #: its topics in its own clock (UXRCE_DDS_SYNCT 0: the simulation's, which the truth log
    #: shares), and runs the bridge on the wall clock (whatever ``lockstep`` says)
    dds: bool = False
    #: over DDS: a relay holds every sample this long each way (the torque loop's delay margin)
    dds_delay_ms: float = 0.0
    agent: object | None = None             # sim_bridge.xrce_agent.XrceAgent (dds)
    _companion_link: str | None = field(default=None, init=False, repr=False)   # companion_link()
    ekf_timeout_s: int = 90
    rig: str | None = None              # the bridge's --rig CONFIG (the vehicle on the test stand)
    sticks: Path | None = None          # the bridge's --sticks FILE (RC_CHANNELS to PX4's simulator_mavlink)
    extra_params_files: tuple = ()      # loaded after params_file (e.g. the rig's RC setup)
    #: where the scenario's measurement noise goes (sim_bridge.sensor_model.NOISE_PLACEMENTS):
    #: "controller" (the paper's: on the companion's measurements, by the relay of
    #: :meth:`companion_link`; PX4's sensors carry only the sensor model's noise) or "px4-imu"
    #: (into PX4's sensors: a stress case)
    noise_at: str = "controller"
    sensors: str = DEFAULT_SENSOR_MODEL  # the bridge's sensor model (configs/sensors/)
    bridge: subprocess.Popen | None = None
    relay: subprocess.Popen | None = None   # the measurement-noise relay (companion_link)
    relay_ready: dict | None = None
    relay_summary: dict | None = None
    px4: Px4Sitl | None = None
    params: dict = field(default_factory=dict)
    ready: dict | None = None
    bridge_summary: dict | None = None
    settle_s: float | None = None       # wall seconds from EKF2's alignment to its height at rest

    @property
    def truth_path(self) -> Path:
        return self.out_dir / "bridge_truth.npz"

    def start(self) -> "Px4HilSession":
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if self.dds:
            from .xrce_agent import XrceAgent

            # default scheduling, not the deployed unit's FIFO 20 (AGENT_RT_PRIORITY): under it the
            # matrix's torque cells tripped their guard beside a second session all the same
            # (2026-12-25, docs/evaluation.md)
            self.agent = XrceAgent(log_path=self.out_dir / "xrce_agent.log").start()
        lockstep = self.lockstep and not self.dds
        cmd = [sys.executable, "-m", "sim_bridge.cli", "hil", *(["--lockstep"] if lockstep else []),
               "--scenario", self.scenario, "--link", f"tcpin://127.0.0.1:{SIMULATOR_TCP_PORT}", "--log", str(self.truth_path),
               "--status-interval", "1"]     # its simulated time, for the progress line
        if self.seed is not None:
            cmd += ["--seed", str(self.seed)]
        if self.speed:
            cmd += ["--speed", f"{self.speed:g}"]
        if self.vehicle:
            cmd += ["--vehicle", self.vehicle]
        if self.rig:
            cmd += ["--rig", str(self.rig)]
        if self.sticks:
            cmd += ["--sticks", str(self.sticks)]
        if self.noise_at not in NOISE_PLACEMENTS:
            raise SessionError(f"noise_at must be one of {', '.join(NOISE_PLACEMENTS)}, got {self.noise_at!r}")
        cmd += ["--noise-at", self.noise_at, "--sensors", str(self.sensors)]
        self._bridge_out = open(self.out_dir / "bridge.out", "w")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        # on the wall clock the bridge is the world's clock: under SCHED_FIFO where permitted
        rt = not lockstep and rt_permitted()
        self.bridge = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._bridge_out, text=True,
                                       env=env, cwd=REPO, preexec_fn=fifo_preexec(BRIDGE_RT_PRIORITY) if rt else None)
        line = self.bridge.stdout.readline()
        try:
            self.ready = json.loads(line)
        except ValueError:
            self.stop()
            raise SessionError(f"sim-bridge hil did not start: {line!r} "
                               f"(see {self.out_dir / 'bridge.out'})") from None
        self._bridge_lines = BridgeLines(self.bridge.stdout)
        try:
            # PX4's own logs (px4.log, its ULogs as PX4 names them) stay in the session's folder
            self.px4 = Px4Sitl("extsim", keep_logs=self.out_dir / "px4")
            self.px4.start()
            if self.params_file:
                # before PX4's EKF aligns and long before arming; the control allocator and the
                # controllers take CA_*/MC_*/MPC_* changes while running
                self.params = self.px4.load_params_file(self.params_file)
            for f in self.extra_params_files:
                self.params.update(self.px4.load_params_file(f))
            if self.dds:
                self._dds_on_px4_clock()
            self.px4.wait_ekf(self.ekf_timeout_s)
            # nobody flies before EKF2's height has stopped converging: the scoring takes PX4's
            # frame from the ground before the lift-off (frame_offset), and a flight started in
            # the convergence carries the rest of it as an error in the air
            self.settle_s = self.px4.wait_settled(self.ekf_timeout_s, max_dz_m=HEIGHT_SETTLED_M)
            if self.dds:
                from .xrce_agent import wait_for_px4

                wait_for_px4(60.0)
        except BaseException:
            self.stop()          # no PX4 or bridge left behind
            raise
        return self

    def _dds_on_px4_clock(self) -> None:
        """PX4's bridge stamps its topics in the agent's (wall) clock while its time sync holds
        (UXRCE_DDS_SYNCT 1, the default); the session scores the companion's log against the
        truth on PX4's clock, which is the simulation's. The client reads the parameter when it
        starts: started again with SITL's own arguments (rcS)."""
        from .xrce_agent import PX4_SITL_AGENT_PORT

        self.px4.param_set("UXRCE_DDS_SYNCT", 0)
        try:
            self.px4.cmd("uxrce_dds_client", "stop")
        except Px4SitlError as exc:
            # a client still pinging for its agent does not stop in time and is stopped by force
            # ("timeout, forcing stop", exit 1): stopped all the same
            if "forcing stop" not in str(exc):
                raise
        self.px4.cmd("uxrce_dds_client", "start", "-t", "udp", "-h", "127.0.0.1", "-p", str(PX4_SITL_AGENT_PORT))

    def companion_link(self) -> str:
        """The link a companion flies this session's PX4 on: PX4's offboard port, or, with the
        scenario's noise at the controller, a relay in front of it (``sim-bridge faultlink
        --measurement-noise``, started here, stopped by :meth:`stop`) that puts the noise on the
        HIGHRES_IMU, ATTITUDE and LOCAL_POSITION_NED PX4 sends. The relay, not the companion,
        because the flight stack flies what it reads and never simulates anything; PX4's sensors
        and estimator then see only the sensor model, as on a real Pixhawk. Over DDS: see
        :meth:`_dds_companion_link`. Made once (its relay started once), then the same."""
        if self._companion_link is None:
            self._companion_link = self._dds_companion_link() if self.dds else self._mavlink_companion_link()
        return self._companion_link

    def _mavlink_companion_link(self) -> str:
        from .scenario import load_scenario

        direct = f"udpin://0.0.0.0:{OFFBOARD_UDP_PORT}"
        if self.noise_at != "controller" or not load_scenario(self.scenario).uses_noise:
            return direct
        port = free_udp_port()
        cmd = [sys.executable, "-m", "sim_bridge.cli", "faultlink",
               "--vehicle", f"udpin://127.0.0.1:{OFFBOARD_UDP_PORT}", "--companion", f"udpout://127.0.0.1:{port}",
               "--measurement-noise", self.scenario]
        if self.seed is not None:
            cmd += ["--noise-seed", str(self.seed)]
        self._start_relay(cmd)
        return f"udpin://127.0.0.1:{port}"

    def _dds_companion_link(self) -> str:
        """Over DDS, a link file (configs/links/dds_sitl.yaml: PX4's 100 Hz streams and loop)
        written in the session's folder: PX4's topics, or, with the scenario's noise at the
        controller, those of a ``sim-bridge dds-relay`` that puts it on vehicle_odometry and
        sensor_combined (as the MAVLink relay does on the messages made of them); PX4's MAVLink
        port is the side link for its parameters and version either way."""
        import yaml

        from companion.config import load_yaml, resolve_config_path

        from .scenario import load_scenario

        side = f"mavlink=udpin://0.0.0.0:{OFFBOARD_UDP_PORT}"
        url = f"dds://0?{side}"
        noise = self.noise_at == "controller" and load_scenario(self.scenario).uses_noise
        if noise or self.dds_delay_ms > 0.0:
            cmd = [sys.executable, "-m", "sim_bridge.cli", "dds-relay", "--namespace", DDS_RELAY_NAMESPACE,
                   "--delay-ms", f"{self.dds_delay_ms:g}"]
            if noise:
                cmd += ["--measurement-noise", self.scenario]
            if noise and self.seed is not None:
                cmd += ["--noise-seed", str(self.seed)]
            self._start_relay(cmd)
            url = f"dds://0?namespace={DDS_RELAY_NAMESPACE}&{side}"
        data = load_yaml(resolve_config_path(DDS_LINK_FILE, "links"))
        data["link"]["url"] = url
        path = self.out_dir / "companion_link.yaml"
        path.write_text(f"# written by sim-bridge px4-session from configs/links/{DDS_LINK_FILE}.yaml\n"
                        + yaml.safe_dump(data, sort_keys=False))
        return str(path)

    def _start_relay(self, cmd: list[str]) -> dict:
        self._relay_out = open(self.out_dir / "relay.out", "w")
        # Under SCHED_FIFO above the companion where permitted: the relay is the wire. Under default
        # scheduling on a loaded machine it queued the setpoints 0.2-0.3 s (PX4's ULog against the
        # companion's log, Case A, 2026-12-24) and the companion's loop, with that delay, tipped the
        # vehicle past its tilt limit; a wire does not queue.
        self.relay = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._relay_out, text=True, cwd=REPO,
                                      env=dict(os.environ, PYTHONUNBUFFERED="1"),
                                      preexec_fn=fifo_preexec(RELAY_RT_PRIORITY) if rt_permitted() else None)
        line = self.relay.stdout.readline()
        try:
            ready = json.loads(line)
        except ValueError:
            self._stop_relay()
            raise SessionError(f"the measurement-noise relay did not start: {line!r} "
                               f"(see {self.out_dir / 'relay.out'})") from None
        self.relay_ready = ready
        return ready

    def _stop_relay(self) -> None:
        if self.relay is None:
            return
        stop_process(self.relay)
        for line in (self.relay.stdout.read().splitlines() if self.relay.stdout else []):
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            if msg.get("event") == "summary":
                self.relay_summary = msg.get("measurement_noise")
        (self.out_dir / "measurement_noise.json").write_text(jsonio.dumps(self.relay_summary, indent=1) + "\n")
        self._relay_out.close()
        self.relay = None

    def stop(self) -> None:
        self._stop_relay()
        if self.px4 is not None:
            self.px4.stop()
        if self.agent is not None:
            self.agent.stop()
            self.agent = None
        if self.bridge is not None:
            stop_process(self.bridge)
            lines = getattr(self, "_bridge_lines", None)
            rest = lines.finish() if lines is not None else (self.bridge.stdout.read().splitlines()
                                                              if self.bridge.stdout else [])
            for line in rest:
                try:
                    msg = json.loads(line)
                except ValueError:
                    continue
                if msg.get("event") == "summary":
                    self.bridge_summary = msg
            (self.out_dir / "bridge_summary.json").write_text(jsonio.dumps(self.bridge_summary, indent=1) + "\n")
            self._bridge_out.close()
            self.bridge = None

    @property
    def sim_time_s(self) -> float:
        """The bridge's simulated time, as of its last status line (0 before it started)."""
        lines = getattr(self, "_bridge_lines", None)
        return lines.sim_time_s if lines is not None else 0.0

    def __enter__(self) -> "Px4HilSession":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


# ---------------------------------------------------------------------------------- PX4 modes
ROLL_PRE_S, ROLL_STEP_S, ROLL_STEP_AFTER_S = 1.5, 0.25, 2.0


def fly_px4_modes(takeoff_alt_m: float = 2.5, hold_s: float = 10.0, timeout_s: float = 180.0,
                  url: str = f"udpin:0.0.0.0:{OFFBOARD_UDP_PORT}", step_north_m: float = 0.0,
                  roll_rate_step_rad_s: float = 0.0, hover_thrust: float = 0.31) -> dict:
    """Arm and fly PX4's own modes: MAV_CMD_NAV_TAKEOFF to ``takeoff_alt_m``, hold (AUTO_LOITER)
    ``hold_s`` vehicle seconds, optionally MAV_CMD_DO_REPOSITION ``step_north_m`` north and hold
    ``hold_s`` more (a step response of PX4's loops), optionally a roll-rate step of PX4's rate
    loop in OFFBOARD (body rates 0, then ``roll_rate_step_rad_s`` for ROLL_STEP_S, then 0, at
    ``hover_thrust``; back to hold after ROLL_STEP_AFTER_S), MAV_CMD_NAV_LAND, wait for the
    auto-disarm. Returns PX4's LOCAL_POSITION_NED series (t_s on PX4's clock), the events
    with their vehicle times and ``ground_z_m``, PX4's local z where it armed: heights are
    judged from there, not from PX4's local origin, which EKF2 sets where its height estimate
    was when GPS was first fused (measured 1.0-1.05 m above the ground in HIL, up to 2.7 m on
    SIH).
    Raises SessionError if PX4 refuses a command or stops talking."""
    from pymavlink import mavutil

    mav = mavutil.mavlink_connection(url, source_system=245, source_component=190)
    try:
        hb = mav.wait_heartbeat(timeout=30)
        if hb is None:
            raise SessionError("no HEARTBEAT from PX4 on its offboard port within 30 s")
        sysid, compid = hb.get_srcSystem(), hb.get_srcComponent()
        L = mavutil.mavlink
        mav.mav.command_long_send(sysid, compid, L.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                  L.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20_000, 0, 0, 0, 0, 0)

        def command(cmd, *p, busy_s: float = 0.0):
            """Send until acknowledged; TEMPORARILY_REJECTED (PX4's pre-flight checks not yet
            passed just after the EKF aligned) is retried for ``busy_s`` wall seconds."""
            p = list(p) + [0.0] * (7 - len(p))
            busy_end = time.monotonic() + busy_s
            tries = 0
            while tries < 3:
                tries += 1
                mav.mav.command_long_send(sysid, compid, cmd, 0, *p)
                ack = mav.recv_match(type="COMMAND_ACK", blocking=True, timeout=3,
                                     condition=f"COMMAND_ACK.command=={cmd}")
                if ack is not None:
                    if ack.result == L.MAV_RESULT_TEMPORARILY_REJECTED and time.monotonic() < busy_end:
                        tries = 0
                        mav.recv_match(type="STATUSTEXT", blocking=True, timeout=1.0)
                        continue
                    if ack.result != L.MAV_RESULT_ACCEPTED:
                        raise SessionError(f"PX4 refused command {cmd}: result {ack.result} "
                                           f"(statustexts: {texts[-5:]})")
                    return
            raise SessionError(f"PX4 did not acknowledge command {cmd}")

        texts: list[str] = []
        nan = float("nan")
        # param 7 of NAV_TAKEOFF is an AMSL altitude; NaN = MIS_TAKEOFF_ALT above home, which
        # the caller sets to takeoff_alt_m
        command(L.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, nan, busy_s=30.0)
        command(L.MAV_CMD_COMPONENT_ARM_DISARM, 1, busy_s=30.0)
        lpos: list[tuple] = []
        ground_z = None           # PX4's local z where it armed (the first sample after arming)
        gpos = None
        events: dict[str, float] = {}
        t_now = 0.0
        wall_end = time.monotonic() + timeout_s
        while True:
            if time.monotonic() > wall_end:
                raise SessionError(f"PX4 flight not finished within {timeout_s} s wall (events {events}, "
                                   f"statustexts {texts[-5:]})")
            m = mav.recv_match(type=["LOCAL_POSITION_NED", "STATUSTEXT", "HEARTBEAT", "GLOBAL_POSITION_INT"],
                               blocking=True, timeout=10)
            if m is None:
                raise SessionError(f"PX4 silent for 10 s (events {events})")
            kind = m.get_type()
            if kind == "STATUSTEXT":
                texts.append(m.text)
            elif kind == "LOCAL_POSITION_NED":
                t_now = m.time_boot_ms * 1e-3
                lpos.append((t_now, m.x, m.y, m.z, m.vx, m.vy, m.vz))
                if ground_z is None:
                    ground_z = m.z
                if "armed" in events and "land_cmd" not in events and "hover" not in events \
                        and m.z - ground_z < -(takeoff_alt_m - 0.3) and abs(m.vz) < 0.2:
                    events["hover"] = t_now
                if step_north_m and "hover" in events and "step" not in events \
                        and t_now - events["hover"] >= hold_s and gpos is not None:
                    lat = gpos.lat + int(round(math.degrees(step_north_m / 6378137.0) * 1e7))
                    mav.mav.command_int_send(sysid, compid, L.MAV_FRAME_GLOBAL, L.MAV_CMD_DO_REPOSITION, 0, 0,
                                             -1.0, 1.0, 0.0, nan, lat, gpos.lon, gpos.alt * 1e-3)
                    events["step"] = t_now
                held_from = events.get("step", events.get("hover")) if (not step_north_m or "step" in events) \
                    else None
                if roll_rate_step_rad_s and held_from is not None:
                    # the rate step: stream rate setpoints (PX4 wants a stream before OFFBOARD)
                    if "rate_stream" not in events and t_now - held_from >= hold_s:
                        events["rate_stream"] = t_now
                    if "rate_stream" in events and "rate_done" not in events:
                        ts = t_now - events["rate_stream"]
                        p = roll_rate_step_rad_s if ROLL_PRE_S <= ts < ROLL_PRE_S + ROLL_STEP_S else 0.0
                        if p and "rate_step" not in events:
                            events["rate_step"] = t_now
                        mav.mav.set_attitude_target_send(int(t_now * 1e3), sysid, compid, 0b10000000,
                                                         [1.0, 0.0, 0.0, 0.0], p, 0.0, 0.0, hover_thrust)
                        if ts >= 0.5 and "offboard" not in events:
                            events["offboard"] = t_now
                            mav.mav.command_long_send(sysid, compid, L.MAV_CMD_DO_SET_MODE, 0,
                                                      L.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0)
                        if ts >= ROLL_PRE_S + ROLL_STEP_S + ROLL_STEP_AFTER_S:
                            events["rate_done"] = t_now
                            mav.mav.command_long_send(sysid, compid, L.MAV_CMD_DO_SET_MODE, 0,
                                                      L.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3, 0, 0, 0, 0)
                    held_from = events.get("rate_done") and events["rate_done"] - hold_s + 1.0
                if held_from is not None and "land_cmd" not in events and t_now - held_from >= hold_s:
                    command(L.MAV_CMD_NAV_LAND, 0, 0, 0, nan, nan, nan, nan)
                    events["land_cmd"] = t_now
            elif kind == "GLOBAL_POSITION_INT":
                gpos = m
            elif kind == "HEARTBEAT" and m.get_srcSystem() == sysid and m.get_srcComponent() == compid:
                armed = bool(m.base_mode & L.MAV_MODE_FLAG_SAFETY_ARMED)
                if armed and "armed" not in events:
                    events["armed"] = t_now
                if not armed and "land_cmd" in events:
                    events["disarmed"] = t_now
                    break
                if not armed and "armed" in events:
                    raise SessionError(f"PX4 disarmed before the landing at t = {t_now:.2f} s "
                                       f"(statustexts: {texts[-5:]})")
        return {"lpos": np.array(lpos), "events": events, "statustexts": texts, "ground_z_m": ground_z}
    finally:
        mav.close()


# ---------------------------------------------------------------------------------- scoring
#: How far PX4's height estimate may still move over Px4Sitl.wait_settled's 2 s when a session
#: lets a flight start [m]. In a Case C stock-PX4 cell (2026-12-25, a fresh-clone CI run) EKF2's
#: height ran off 2.1 m before its tilt alignment and came back at 1.2 then 0.6 cm/s at 5-8 s,
#: when the flight lifted off; the flight then carried the last 1.5 cm of it (z RMS 0.014 m
#: against 0.003-0.008 in 13 cells). 4 mm in 2 s leaves ~0.6 cm of a tail with the ~4 s time
#: constant seen; the estimate's own noise on the ground (sd 2 mm a sample) is averaged out.
HEIGHT_SETTLED_M = 0.004
#: The ground samples frame_offset averages: the last second before the lift-off. PX4's EKF2
#: calls its height valid while it still converges: in a Case C stock-PX4 cell (2026-12-24) truth
#: minus PX4 z read -1.448 +- 0.121 m over the first second of validity, -1.430 +- 0.001 m over
#: the last second on the ground and -1.429 m in the climb; averaged from the first valid sample
#: the offset came out 2.4 cm off, and the cell's z RMS read 0.030 m where its flight was 0.005.
ALIGN_WINDOW_S = 1.0


def frame_offset(truth, t_s: np.ndarray, px4_pos_ned: np.ndarray) -> dict:
    """Truth position minus PX4's local position at the same vehicle times (``t_s``, PX4's clock
    = the truth's in lockstep), over the samples where the truth says the vehicle stands on the
    ground in the ALIGN_WINDOW_S before it next lifts off (a NaN position is left out): the
    bridge-frame position of PX4's local origin. Raises SessionError if there are too few."""
    tt = np.asarray(truth["t"], dtype=float)
    ground = np.asarray(truth["on_ground"], dtype=float).reshape(-1) > 0.5
    t_s = np.asarray(t_s, dtype=float)
    ok = np.isfinite(px4_pos_ned).all(axis=1) & np.isfinite(t_s)
    if not ok.any():
        raise SessionError("no PX4 positions to align PX4's local frame with the truth")
    t_first = t_s[ok][0]
    after = (tt >= t_first) & ~ground
    lift = tt[np.argmax(after)] if after.any() else tt[-1]
    sel = ok & (t_s >= max(tt[0], t_first, lift - 0.1 - ALIGN_WINDOW_S)) & (t_s < lift - 0.1)
    if sel.sum() < 5:
        raise SessionError(f"only {int(sel.sum())} PX4 positions on the ground before the lift-off at "
                           f"t = {lift:.2f} s to align PX4's local frame with the truth")
    tp = np.stack([np.interp(t_s[sel], tt, truth["pos"][:, j]) for j in range(3)], axis=1)
    d = tp - px4_pos_ned[sel]
    return {"offset_ned_m": d.mean(axis=0).tolist(), "std_ned_m": d.std(axis=0).tolist(),
            "samples": int(sel.sum()), "t_window_s": [float(t_s[sel][0]), float(t_s[sel][-1])]}


def truth_in_px4_frame(truth_path: Path, offset_ned_m, out_path: Path) -> Path:
    """The truth log with its positions in PX4's local frame (truth - offset)."""
    from .runner import FlightLog

    log = FlightLog.load(truth_path)
    data = dict(log.data)
    data["pos"] = np.asarray(data["pos"], dtype=float) - np.asarray(offset_ned_m, dtype=float)
    meta = dict(log.meta)
    meta["frame"] = f"PX4 local NED (bridge position minus {list(offset_ned_m)})"
    return FlightLog(data, log.signals, meta).save(out_path)


def px4_tracking_figures(truth_path: Path, lpos: np.ndarray, events: dict, step_north_m: float = 0.0,
                         roll_rate_step_rad_s: float = 0.0) -> dict:
    """What the truth did in a PX4-mode flight: lift-off, climb, hold error, tilt, landing."""
    from .runner import FlightLog

    log = FlightLog.load(truth_path)
    t, pos = log["t"], log["pos"]
    eul = log["euler"]
    ground = np.asarray(log["on_ground"], dtype=float).reshape(-1) > 0.5
    air = ~ground
    out: dict = {"events_t_s": events}
    if not air.any():
        out["left_ground"] = False
        return out
    i0 = int(np.argmax(air))
    i1 = len(t) - 1 - int(np.argmax(air[::-1]))
    out.update(left_ground=True, liftoff_t_s=float(t[i0]), touchdown_t_s=float(t[i1]),
               landed_at_end=bool(ground[-1]), max_height_m=float(pos[max(i0 - 1, 0), 2] - pos[air, 2].min()),
               max_tilt_deg=float(np.degrees(np.abs(eul[air, :2]).max())))
    if "step" in events and "land_cmd" in events:
        k = int(np.searchsorted(t, events["step"]))
        w = (t >= events["step"]) & (t <= events["land_cmd"])
        n0 = pos[k, 0]
        target = n0 + step_north_m
        n = pos[w, 0]
        out["step"] = {"north_m": step_north_m, "overshoot_m": float(n.max() - target),
                       "overshoot_pct": float(100.0 * (n.max() - target) / step_north_m),
                       "final_error_m": float(n[-1] - target),
                       "rise_10_90_s": float(t[w][np.argmax(n >= n0 + 0.9 * step_north_m)]
                                             - t[w][np.argmax(n >= n0 + 0.1 * step_north_m)]),
                       "peak_pitch_deg": float(np.degrees(np.abs(eul[w, 1]).max())),
                       "pitch_rate_rms_rad_s": float(np.sqrt((log["rates"][w, 1] ** 2).mean()))}
    if "rate_step" in events:
        k0 = int(np.searchsorted(t, events["rate_step"] - 0.1))
        k1 = int(np.searchsorted(t, events["rate_step"] + ROLL_STEP_S + ROLL_STEP_AFTER_S))
        tt, pr = t[k0:k1], log["rates"][k0:k1, 0]
        k_on = int(np.argmax(pr > 0.1 * roll_rate_step_rad_s))
        on = (tt >= tt[k_on]) & (tt < tt[k_on] + ROLL_STEP_S)
        after = tt >= tt[k_on] + ROLL_STEP_S + 0.5
        out["roll_rate_step"] = {
            "p_rad_s": roll_rate_step_rad_s, "peak_p_rad_s": float(pr[on].max()),
            "overshoot_pct": float(100.0 * (pr[on].max() - roll_rate_step_rad_s) / roll_rate_step_rad_s),
            "t_90_s": float(tt[int(np.argmax(pr >= 0.9 * roll_rate_step_rad_s))] - tt[k_on])
            if (pr >= 0.9 * roll_rate_step_rad_s).any() else None,
            "undershoot_after_rad_s": float(pr[tt >= tt[k_on] + ROLL_STEP_S].min()),
            "p_rms_from_0.5_s_after_rad_s": float(np.sqrt((pr[after] ** 2).mean())) if after.any() else None,
            "peak_roll_deg": float(np.degrees(np.abs(eul[k0:k1, 0]).max()))}
    if "hover" in events and "land_cmd" in events:
        hold_end = min(events.get(k, math.inf) for k in ("step", "rate_stream", "land_cmd"))
        h = (t >= events["hover"]) & (t <= hold_end)
        if h.any():
            p = pos[h]
            out["hold"] = {"s": float(hold_end - events["hover"]),
                           "pos_std_ned_m": p.std(axis=0).tolist(),
                           "tilt_rms_deg": float(np.degrees(np.sqrt((eul[h, :2] ** 2).mean()))),
                           "rate_rms_rad_s": np.sqrt((log["rates"][h] ** 2).mean(axis=0)).tolist()}
    return out


# ---------------------------------------------------------------------------------- the session
def companion_command(args, link: str, log_dir: Path) -> list[str]:
    cmd = [sys.executable, "-m", "companion.cli", "fly", "--link", link, "--output", args.output,
           "--log", str(log_dir), "--no-plots", "--input-max-age", "1.0"]
    if args.trajectory:
        cmd += ["--trajectory", str(args.trajectory)]
    else:
        cmd += ["--scenario", args.scenario]
    for opt, val in (("--config", args.config), ("--controller", args.controller), ("--gains", args.gains),
                     ("--duration", args.duration)):
        if val is not None:
            cmd += [opt, str(val)]
    if args.quiet:
        cmd.append("--quiet")
    return cmd


def score_flight(out_dir: Path, truth_path: Path, comp_dir: Path, plots: bool = True, from_s: float = FROM_S) -> dict:
    """Align the truth with PX4's local frame by measurement, then the MSE table (over the
    trajectory, and from ``from_s`` on: ``mse_from``) and plots, of a flight logged in the
    companion's format in ``comp_dir`` (``companion fly``'s or px4_position_flight's)."""
    from companion.app.evaluation import evaluate_log_dir, stream_flight
    from companion.app.signals import read_signals

    from .runner import FlightLog

    truth = FlightLog.load(truth_path)
    # PX4's own local position from its ULog where the session kept it: the companion's input
    # carries the scenario's measurement noise (--noise-at controller: sigma 0.14 m on z), and a
    # second of it on the ground left the offset up to 3 cm off in z (a Case C cell's true z MSE
    # 1.5e-3 against 2.3-4.4e-4 in the runs beside it, 2026-12-24: the offset's error squared)
    ulogs = session_ulogs(out_dir)
    ulog = read_px4_ulog(ulogs) if ulogs else None
    if ulog is not None and ulog.has("vehicle_local_position"):
        align = frame_offset(truth, ulog.t("vehicle_local_position"),
                             ulog.stack("vehicle_local_position", ("x", "y", "z")))
        align["source"] = "PX4's ULog (vehicle_local_position)"
    else:
        cols = read_signals(comp_dir, columns=["meas_x", "meas_y", "meas_z"])
        meas = np.stack([cols["meas_x"], cols["meas_y"], cols["meas_z"]], axis=1)
        align = frame_offset(truth, np.asarray(cols["t_s"], dtype=float), meas)
        align["source"] = "the flight log's measured position (no PX4 ULog kept)"
    aligned = truth_in_px4_frame(truth_path, align["offset_ned_m"], out_dir / "bridge_truth_px4_frame.npz")
    metrics = evaluate_log_dir(comp_dir, truth=str(aligned), plots=plots)
    metrics["frame_alignment"] = align
    later, _ = stream_flight(comp_dir, aligned, t0_s=from_s, keep_max_rows=0)
    if later["samples"]:
        metrics["mse_from"] = {"t0_s": from_s, **later}
    (comp_dir / "metrics.json").write_text(jsonio.dumps(metrics, indent=2) + "\n")
    return metrics


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "px4-session", help="PX4 v1.15 SITL flies the simulated F450 (sim-bridge hil --lockstep + PX4 extsim)",
        description=__doc__)
    add_arguments(p)
    p.set_defaults(func=handler)
    q = subparsers.add_parser(
        "px4-log", help="PX4's ULog of a px4-session folder against the bridge's truth (and the companion's log)",
        description="Reads the ULog PX4 wrote in a finished `sim-bridge px4-session` (its folder's "
                    "px4/log/<date>/<time>.ulg) with pyulog and sets PX4's estimate (position, attitude, "
                    "rates) and motor outputs beside the bridge's truth and the companion's log on PX4's "
                    "clock (in lockstep, the simulation's): px4_estimate.json and px4_estimate_vs_truth.png "
                    "in the folder, as the session itself writes them.")
    q.add_argument("session_dir", help="the px4-session's output folder")
    q.add_argument("--no-plots", action="store_true")
    q.set_defaults(func=_px4_log_handler)


def _px4_log_handler(args) -> int:
    d = Path(args.session_dir)
    from companion.app.signals import has_signal_log

    comp = next((d / n for n in ("companion", "px4_position") if has_signal_log(d / n)), None)
    return 0 if report_px4_estimate(d, plots=not args.no_plots, companion_dir=comp) is not None else 1


def add_arguments(p) -> None:
    p.add_argument("--flight", choices=("companion", "px4-position", "px4"), default="companion",
                   help="companion: companion fly on PX4's offboard port; px4-position: PX4's own position "
                        "control flies the same reference (the baseline); px4: PX4's takeoff/hold/land")
    p.add_argument("--scenario", default="nominal", help="the bridge's scenario (wind, gusts, noise, start)")
    p.add_argument("--seed", type=int, default=None,
                   help="the scenario's seed (its wind, gusts and noise; default: the scenario file's)")
    p.add_argument("--noise-at", choices=NOISE_PLACEMENTS, default="controller",
                   help="where the scenario's measurement noise goes: controller (default; the paper's placement: "
                        "on the HIGHRES_IMU, ATTITUDE and LOCAL_POSITION_NED the companion reads, by a relay between "
                        "PX4 and the companion; PX4's sensors carry the sensor model only) or px4-imu (into PX4's "
                        "HIL_SENSOR/HIL_GPS: PX4's estimator reads it; a stress case)")
    p.add_argument("--sensors", default=DEFAULT_SENSOR_MODEL, metavar="CONFIG",
                   help=f"the sensor model of PX4's sensors (configs/sensors/; default {DEFAULT_SENSOR_MODEL})")
    p.add_argument("--trajectory", default=str(DEFAULT_TRAJECTORY),
                   help="the trajectory YAML (default: the paper's circle starting at PX4's "
                        "local origin); '' to fly the scenario's own; anchored at the take-off point")
    p.add_argument("--params", default=str(DEFAULT_PARAMS), help="PX4 parameters (QGC .params); '' for PX4's own")
    p.add_argument("--output", choices=("attitude", "rates", *DDS_ACTUATOR_OUTPUTS), default="rates",
                   help="the companion's setpoints: rates or attitude (over MAVLink, or DDS with --dds), or "
                        "thrust_torque / motors (over PX4's uXRCE-DDS bridge, the agent started by the session)")
    p.add_argument("--dds", action="store_true",
                   help="the companion flies over PX4's uXRCE-DDS bridge (implied by thrust_torque and motors)")
    p.add_argument("--dds-delay-ms", type=float, default=0.0, metavar="MS",
                   help="over DDS: the relay holds every sample MS milliseconds each way (a round trip of "
                        "2 x MS more: the torque loop's link-delay margin); default 0")
    p.add_argument("--controller", default=None)
    p.add_argument("--gains", default=None)
    p.add_argument("--config", default=str(DEFAULT_COMPANION_CONFIG),
                   help="companion config (px4-position: its flight.takeoff settings too)")
    p.add_argument("--duration", type=float, default=None, help="seconds on the trajectory")
    p.add_argument("--speed", type=float, default=None,
                   help="simulation speed cap (x real time); default 1.0 with the companion and px4-position, "
                        "which run on the wall clock, none for PX4's own modes")
    p.add_argument("--takeoff-alt", type=float, default=2.5, help="--flight px4: take-off altitude [m]")
    p.add_argument("--hold", type=float, default=10.0, help="--flight px4: hold time [s]")
    p.add_argument("--step-north", type=float, default=0.0, metavar="M",
                   help="--flight px4: after the hold, reposition M metres north and hold again (step response)")
    p.add_argument("--roll-rate-step", type=float, default=0.0, metavar="RAD_S",
                   help="--flight px4: after the hold, a roll-rate step of PX4's rate loop in OFFBOARD "
                        f"({ROLL_STEP_S} s long; use --speed 1: the setpoints come from this process)")
    p.add_argument("--out", default=None, help="output directory (default logs/px4_session/<time>)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true")


def handler(args) -> int:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    out_dir = Path(args.out or f"logs/px4_session/{stamp}").absolute()
    speed = args.speed if args.speed is not None else (None if args.flight == "px4" else 1.0)
    if args.seed is not None and not 0 <= args.seed <= 2 ** 63 - 1:
        print(f"px4-session: --seed must be in 0..2^63-1, got {args.seed}", file=sys.stderr)
        return 2
    dds = args.flight == "companion" and (getattr(args, "dds", False) or args.output in DDS_ACTUATOR_OUTPUTS)
    if dds:
        from .xrce_agent import skip_reason as agent_missing

        why = agent_missing()
        if why:
            print(f"px4-session: --output {args.output}{' --dds' if args.dds else ''} needs the Micro XRCE-DDS "
                  f"Agent and CycloneDDS: {why}", file=sys.stderr)
            return 2
    session = Px4HilSession(out_dir, scenario=args.scenario, seed=args.seed,
                            params_file=Path(args.params) if args.params else None,
                            speed=speed, noise_at=args.noise_at, sensors=args.sensors, dds=dds,
                            dds_delay_ms=getattr(args, "dds_delay_ms", 0.0))
    if session.dds_delay_ms and not dds:
        print("px4-session: --dds-delay-ms applies to a flight over DDS (--dds, thrust_torque, motors)", file=sys.stderr)
        return 2
    if not 0.0 <= session.dds_delay_ms <= 1000.0:
        print(f"px4-session: --dds-delay-ms must be in 0..1000, got {session.dds_delay_ms:g}", file=sys.stderr)
        return 2
    print(f"px4-session: scenario {args.scenario}" + (f" seed {args.seed}" if args.seed is not None else "")
          + f", flight {args.flight}, PX4 params "
          f"{args.params or 'PX4 defaults (iris)'}, speed {speed or 'unlimited'}, sensors {args.sensors}, "
          f"scenario noise at {args.noise_at}"
          + ("; over uXRCE-DDS (the agent started here), the bridge on the wall clock (no lockstep)" if dds else "")
          + f"; out {out_dir}", flush=True)
    if args.noise_at == "controller" and args.flight != "companion":
        print("px4-session: --noise-at controller: PX4's own control reads PX4's estimate, so this flight has the "
              "sensor model's noise only (the scenario's measurement noise goes on a companion's input)", flush=True)
    wall0 = time.monotonic()
    code = 0
    result: dict = {}
    # simulated seconds done / expected, elapsed, ETA, on a terminal only (session_progress.py)
    traj_s = args.duration
    if traj_s is None and args.flight != "px4":
        from companion.trajectories import load_trajectory_file

        try:
            traj_s = load_trajectory_file(args.trajectory, "trajectories")[1] if args.trajectory else \
                load_trajectory_file(args.scenario, "scenarios")[1]
        except ConfigError:
            traj_s = None        # the flight says so itself; the estimate takes a 100 s trajectory
    progress = SessionProgress(lambda: session.sim_time_s,
                               expected_session_s(args.flight, traj_s, args.hold, args.step_north,
                                                  getattr(args, "roll_rate_step", 0.0)))
    comp_dir = out_dir / ("px4_position" if args.flight == "px4-position" else "companion")
    try:
        plan = position_plan(args) if args.flight == "px4-position" else None
    except (ConfigError, ValueError) as exc:
        print(f"px4-session: {exc}", file=sys.stderr)
        return 2
    say = progress.say
    try:
        progress.__enter__()
        try:
            session.start()
        except (Px4SitlError, SessionError) as exc:
            say(f"px4-session: {exc}", file=sys.stderr)
            return 1
        say(f"px4-session: PX4 SITL {session.px4.dir} (pid {session.px4.pid}), bridge pid {session.bridge.pid}; "
            f"EKF aligned and its height at rest after {time.monotonic() - wall0:.1f} s wall "
            f"({session.settle_s:.1f} s of it waiting for the height); {len(session.params)} parameters set")
        if args.flight == "companion" and args.output in DDS_ACTUATOR_OUTPUTS:
            # the torque path flies only with a short offboard-loss time (PX4 holds its last motor
            # outputs open-loop until that failsafe; companion/autopilot_fit.py refuses above it),
            # as firmware_params' DDS files set it
            from companion.autopilot_fit import TORQUE_PATH_MAX_OF_LOSS_S

            session.px4.param_set("COM_OF_LOSS_T", TORQUE_PATH_MAX_OF_LOSS_S)
            say(f"px4-session: COM_OF_LOSS_T {TORQUE_PATH_MAX_OF_LOSS_S:g} s for output {args.output} "
                f"(the torque path's offboard-loss time)")
        if args.flight == "px4":
            try:
                session.px4.param_set("MIS_TAKEOFF_ALT", args.takeoff_alt)
                result = fly_px4_modes(args.takeoff_alt, args.hold, step_north_m=args.step_north,
                                       roll_rate_step_rad_s=getattr(args, "roll_rate_step", 0.0))
            except SessionError as exc:
                say(f"px4-session: {exc}", file=sys.stderr)
                code = 3
        elif args.flight == "px4-position":
            code = fly_px4_position(session, plan, comp_dir, quiet=args.quiet, say=say)
            say(f"px4-session: PX4 position flight {'done' if code == 0 else 'failed'}")
        else:
            try:
                link = session.companion_link()
            except SessionError as exc:
                say(f"px4-session: {exc}", file=sys.stderr)
                return 1
            if session.relay is not None:
                say(f"px4-session: the scenario's measurement noise on the companion's input: relay pid "
                    f"{session.relay.pid}, {json.dumps(session.relay_ready.get('measurement_noise'))}")
            code = fly_companion(session, companion_command(args, link, comp_dir), progress=progress)
            say(f"px4-session: companion exit {code}")
    except KeyboardInterrupt:
        say("px4-session: interrupted; stopping PX4 and the bridge", file=sys.stderr)
        code = 130
    finally:
        progress.__exit__(None, None, None)
        session.stop()
    print(f"px4-session: stopped PX4 and the bridge; {time.monotonic() - wall0:.1f} s wall; bridge "
          f"{json.dumps({k: (session.bridge_summary or {}).get(k) for k in ('sim_time_s', 'steps', 'free_run_steps', 'stall_steps', 'actuator_msgs')})}")
    if session.relay_summary is not None:
        r = session.relay_summary
        print("px4-session: measurement noise added on the companion's input: "
              + ", ".join(f"{k} {v}" for k, v in r["noised"].items()) + " messages; variance "
              + ", ".join(f"{k} {v:.4f}" for k, v in r["added_variance"].items())
              + (f"; {r['passed_unchanged']} candidate frames left unchanged (not a valid frame, or signed)"
                 if "passed_unchanged" in r else ""))
    report_px4_estimate(out_dir, plots=not args.no_plots,
                        companion_dir=None if args.flight == "px4" else comp_dir)
    if args.flight == "px4":
        if result:
            figs = px4_tracking_figures(session.truth_path, result["lpos"], result["events"], args.step_north,
                                        getattr(args, "roll_rate_step", 0.0))
            (out_dir / "px4_flight.json").write_text(jsonio.dumps({"format": "px4-session flight v1", **figs}, indent=1) + "\n")
            print("px4-session: PX4 modes flight (truth):", json.dumps(figs))
            if not figs.get("left_ground") or not figs.get("landed_at_end"):
                code = code or 3
        return code
    if not report_flight(session, comp_dir, plots=not args.no_plots):
        return code or 1
    return code


def fly_companion(session: Px4HilSession, cmd: list[str], progress: SessionProgress | None = None) -> int:
    """Run ``companion fly`` (``cmd``) against the session's PX4 until it exits; its exit code.
    Under a drawn progress line the companion's stderr (its events) is passed on line by line
    above it, and its own live status line is off (--quiet): two lines would overwrite each other."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    relay = progress is not None and progress.active
    if relay and "--quiet" not in cmd:
        cmd = [*cmd, "--quiet"]
    # As deployed (systemd/companion.service), where permitted: under default scheduling on a
    # loaded machine the companion fell 0.2-0.44 s behind PX4 and tripped its tilt limit
    # (docs/evaluation.md); a user's session should not measure the machine's load.
    rt = rt_permitted()
    (session.out_dir / "companion_scheduling.txt").write_text(
        f"SCHED_FIFO {COMPANION_RT_PRIORITY}\n" if rt else "default (SCHED_OTHER): SCHED_FIFO not permitted\n")
    with open(session.out_dir / "companion.out", "w") as out:
        comp = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=out, stderr=subprocess.PIPE if relay else None,
                                text=True, preexec_fn=fifo_preexec(COMPANION_RT_PRIORITY) if rt else None)
        try:
            if relay:
                for line in comp.stderr:
                    progress.say(line.rstrip("\n"), file=sys.stderr)
            return comp.wait()
        finally:
            stop_process(comp)


def report_flight(session: Px4HilSession, comp_dir: Path, plots: bool = True, out=None) -> dict | None:
    """After ``session.stop()`` (the truth log is written then): align, score, print the MSE
    tables and the plots of the flight logged in ``comp_dir`` (the companion's or PX4's
    position control's); the metrics (None if there is nothing to score)."""
    from companion.app.evaluation import print_table

    from companion.app.signals import has_signal_log

    out = out or sys.stdout
    if not has_signal_log(comp_dir) or not session.truth_path.exists():
        print("px4-session: no flight log or truth log to score", file=sys.stderr)
        return None
    try:
        metrics = score_flight(session.out_dir, session.truth_path, comp_dir, plots=plots)
    except SessionError as exc:
        print(f"px4-session: cannot score: {exc}", file=sys.stderr)
        return None
    a = metrics["frame_alignment"]
    print(f"px4-session: PX4's local origin at bridge NED {np.round(a['offset_ned_m'], 3).tolist()} m "
          f"(std {np.round(a['std_ned_m'], 3).tolist()}, {a['samples']} samples on the ground, from "
          f"{a['source']})", file=out)
    print(file=out)
    print_table(metrics, out)
    if "mse_from" in metrics:
        print(file=out)
        t = metrics["mse_from"]
        print(f"from t = {t['t0_s']:g} s on ({t['samples']} cycles): MSE x, y, z (m^2) true "
              + ", ".join(f"{t['true'][a]:.3e}" for a in ("x", "y", "z")) + "; estimated "
              + ", ".join(f"{t['estimated'][a]:.3e}" for a in ("x", "y", "z")), file=out)
    print(f"px4-session: metrics {comp_dir / 'metrics.json'}", file=out)
    for p in metrics.get("plots", []):
        print(f"px4-session: plot {p}", file=out)
    return metrics


def report_px4_estimate(out_dir: Path, plots: bool = True, out=None,
                        companion_dir: Path | None = None) -> dict | None:
    """A stopped session's folder ``out_dir``: PX4's own estimate from the ULog PX4 wrote in the session
    (sim_bridge.px4_ulog), against the bridge's truth in PX4's local frame, while airborne: the
    position, attitude (heading) and rate errors, the clock check, and the figure
    ``px4_estimate_vs_truth.png`` (with the companion's reference when its log is given);
    written to ``px4_estimate.json`` in the session folder. None, with a line saying why, where
    there is no ULog or truth to read."""
    from companion.app.signals import has_signal_log, read_signals

    from .runner import FlightLog

    out = out or sys.stdout
    out_dir = Path(out_dir)
    truth_path = out_dir / "bridge_truth.npz"
    ulogs = session_ulogs(out_dir)
    if not ulogs or not truth_path.exists():
        print("px4-session: no PX4 ULog or truth log: PX4's estimate not scored", file=sys.stderr)
        return None
    try:
        ulog = read_px4_ulog(ulogs)
        truth = FlightLog.load(truth_path)
        # PX4's valid estimate only: from its boot the ULog has the EKF running in before it
        # calls its position valid (truth minus PX4 z -1.5 to -1.9 m in the first second of a
        # fresh-clone CI's Case C cell, against -0.98 to -1.04 m after); with it the offset's z
        # was 0.1 m off, which the check of PX4's estimate took for PX4's error (z RMS 0.084 m
        # against its 0.012 m bound; 0.008 m without)
        align = frame_offset(truth, ulog.t("vehicle_local_position"), ulog.position_ned_m(valid_only=True))
        aligned = FlightLog.load(truth_in_px4_frame(truth_path, align["offset_ned_m"],
                                                    out_dir / "bridge_truth_px4_frame_ulog.npz"))
        res = {"ulogs": [str(u.relative_to(out_dir)) for u in ulogs], "frame_alignment": align,
               "clock_offset_s": clock_offset_s(ulog, truth),
               "logging_period_s": {k: ulog.logging_period_s(k) for k in ulog.topics},
               **estimate_errors(ulog, aligned)}
        if plots:
            cols = read_signals(companion_dir) \
                if companion_dir is not None and has_signal_log(companion_dir) else None
            res["plot"] = str(plot_px4_against_truth(ulog, aligned, out_dir / "px4_estimate_vs_truth.png", cols))
    except (UlogError, SessionError) as exc:
        print(f"px4-session: PX4's estimate not scored: {exc}", file=sys.stderr)
        return None
    (out_dir / "px4_estimate.json").write_text(jsonio.dumps(res, indent=1) + "\n")
    p, a = res["position_m"]["rms"], res["attitude_deg"]["rms"]
    print(f"px4-session: PX4's estimate against the truth in flight (its ULog, {len(ulogs)} file(s) in px4/log): position RMS "
          f"x, y, z {p['x']:.3f}, {p['y']:.3f}, {p['z']:.3f} m; heading RMS {a['heading']:.2f} deg, "
          f"roll/pitch {a['roll']:.2f}/{a['pitch']:.2f} deg", file=out)
    return res


# ---------------------------------------------------------------------------------- PX4 position
def position_plan(args):
    """The px4-position flight's plan: the trajectory and duration ``companion fly`` would fly
    with these arguments (--trajectory, else the scenario's; --duration), and the companion
    config's vertical take-off (flight.takeoff: auto and climb climb on PX4, none does not)."""
    from companion.app.settings import load_settings
    from companion.trajectories import load_trajectory_file

    from .px4_position_flight import PositionFlightPlan

    cfg = load_settings(args.config or None)
    if args.trajectory:
        traj, duration, name = load_trajectory_file(args.trajectory, "trajectories")
    else:
        traj, duration, name = load_trajectory_file(args.scenario, "scenarios")
    fl = cfg["flight"]
    lift = fl["takeoff_height_m"] if fl["takeoff"] in ("auto", "climb") else 0.0
    try:
        setattr(traj, "name", name)
    except AttributeError:
        pass
    return PositionFlightPlan(traj, float(args.duration or duration), takeoff_height_m=lift,
                              takeoff_time_s=fl["takeoff_time_s"],
                              takeoff_settle_radius_m=fl["takeoff_settle_radius_m"],
                              takeoff_timeout_s=fl["takeoff_timeout_s"])


def fly_px4_position(session: Px4HilSession, plan, log_dir: Path, quiet: bool = False,
                     url: str = f"udpin://0.0.0.0:{OFFBOARD_UDP_PORT}", say=None) -> int:
    """PX4's own position control flies ``plan`` on the session's PX4 (in this process, on the
    wall clock like the companion); the log in the companion's format in ``log_dir`` (signals.mcap,
    summary.json, config.json, events.json). 0, or 3 if PX4 refused or failed the flight."""
    import asyncio

    from companion.app.signals import SIGNALS_FILE
    from companion.link import MavlinkLink

    from .px4_position_flight import PositionFlightError, fly_position_targets

    log_dir.mkdir(parents=True, exist_ok=True)

    async def run():
        link = await MavlinkLink.open(url, source_system=1, source_component=191)
        try:
            hb = await link.recv_match("HEARTBEAT", 30.0)
            if hb is None:
                raise PositionFlightError("no HEARTBEAT from PX4 on its offboard port within 30 s")
            return await fly_position_targets(
                link, plan, (hb.get_srcSystem(), hb.get_srcComponent()), signals_path=log_dir / SIGNALS_FILE,
                status=None if quiet else (lambda text: (say or _print)(f"px4-session: {text}")))
        finally:
            await link.close()

    code, why, result = 0, "landed and disarmed", {}
    try:
        result = asyncio.run(run())
    except PositionFlightError as exc:
        code, why = 3, str(exc)
        print(f"px4-session: {exc}", file=sys.stderr)
    summary = {"controller": "px4_position (PX4 v1.15 mc_pos_control)",
               "output": "position+velocity+acceleration+yaw (SET_POSITION_TARGET_LOCAL_NED)",
               "link": url, "firmware": "PX4", "exit_code": code, "end_reason": why,
               "events_t_s": result.get("events"), "anchor": result.get("anchor"),
               "statustexts": result.get("statustexts"),
               "plan": {"trajectory": getattr(plan.trajectory, "name", None), "duration_s": plan.duration_s,
                        "takeoff_height_m": plan.takeoff_height_m, "takeoff_time_s": plan.takeoff_time_s,
                        "type_mask": plan.type_mask}}
    (log_dir / "summary.json").write_text(jsonio.dumps(summary, indent=1) + "\n")
    (log_dir / "config.json").write_text(jsonio.dumps({"flight": {"scenario": session.scenario}}, indent=1) + "\n")
    return code

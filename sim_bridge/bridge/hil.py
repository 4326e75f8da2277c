"""``sim-bridge hil``: the bridge as PX4's physics — the simulator side of PX4 SITL / HITL.

A real PX4 connects here (PX4 SITL's simulator_mavlink connects to TCP 4560; a Pixhawk in
HITL, SYS_HITL = 1, airframe 1001, talks over USB serial at 921600) and flies the simulated
F450 with its own estimator and controllers:

* simulator → PX4: HIL_SENSOR every step (accel m/s² and gyro rad/s FRD, mag gauss,
  abs_pressure hPa, pressure_alt m, temperature °C; fields_updated ACCEL|GYRO|MAG|BARO),
  HIL_GPS at 10 Hz (lat/lon 1e7 deg, alt mm, eph/epv cm, velocities cm/s, cog cdeg or
  65535), HIL_STATE_QUATERNION at 50 Hz (ground truth), HEARTBEAT at 1 Hz;
* PX4 → simulator: HIL_ACTUATOR_CONTROLS, controls[0..3] = motor commands 0..1 in PX4's
  Quad-X order, applied only while ``mode`` has MAV_MODE_FLAG_SAFETY_ARMED (128).

``--lockstep`` (PX4 SITL): HIL_SENSOR.time_usec is PX4's clock. PX4 answers only once its
sensors, EKF and rate controller run, so the clock starts when PX4 connects and runs in real
time (motors off) until PX4's first lockstep HIL_ACTUATOR_CONTROLS, as Gazebo's PX4 plugin
does; from then on every HIL_ACTUATOR_CONTROLS advances one step of ``--step-us`` (PX4 SITL
assumes 4000 µs) and the sensors of the new instant go out. ``--speed`` caps that at a
multiple of real time (an offboard companion runs on the wall clock). Without it (HITL on a
Pixhawk) the simulator runs in real time at 1/step and uses the latest motor commands. The
physics runs at the scenario's rate within each step.

Status: flies PX4 v1.15.3 SITL (tests/test_px4_hil.py, sim_bridge/px4_session.py); units,
frames and motor order are also checked with a PX4-like client (tests/test_bridge_hil.py).
HITL on a Pixhawk 6X has not been tried. docs/bridge.md has what PX4 needed and why.
"""

from __future__ import annotations

import asyncio
import math
import signal
import sys
import time

import numpy as np
from pymavlink.dialects.v20 import common as M

from companion import jsonio
from companion.frames import euler_to_quat, rotation_matrix
from companion.link import MavlinkLink
from companion.vehicle import load_vehicle

from ..rig import add_rig_arguments, load_rig_and_sticks
from ..runner import COLUMNS, SP_NONE
from ..scenario import load_scenario, without_noise
from ..sensor_model import DEFAULT_SENSOR_MODEL, NOISE_PLACEMENTS, SensorModel, SensorNoise, load_sensor_model
from ..simulation import SimulatedVehicle
from .px4_defs import EARTH_RADIUS_M, HOME_ALT_AMSL_M, HOME_LAT_DEG, HOME_LON_DEG
from .server import EVENT_FORMAT, TruthRecorder

# HIL_SENSOR.fields_updated (HIL_SENSOR_UPDATED_FLAGS): what this sample carries
FIELDS_ACCEL = M.HIL_SENSOR_UPDATED_XACC | M.HIL_SENSOR_UPDATED_YACC | M.HIL_SENSOR_UPDATED_ZACC
FIELDS_GYRO = M.HIL_SENSOR_UPDATED_XGYRO | M.HIL_SENSOR_UPDATED_YGYRO | M.HIL_SENSOR_UPDATED_ZGYRO
FIELDS_MAG = M.HIL_SENSOR_UPDATED_XMAG | M.HIL_SENSOR_UPDATED_YMAG | M.HIL_SENSOR_UPDATED_ZMAG
FIELDS_BARO = (M.HIL_SENSOR_UPDATED_ABS_PRESSURE | M.HIL_SENSOR_UPDATED_PRESSURE_ALT
               | M.HIL_SENSOR_UPDATED_TEMPERATURE)
GPS_PERIOD_US = 100_000
STATE_PERIOD_US = 20_000
TOUCHDOWN_ACCEL_MAX_M_S2 = 4.0 * 9.80665   # a touchdown's peak on the IMU (legs' compliance)
STALL_S = 0.25                      # lockstep: wall time without an actuator message before free-running
HIL_SYSID, HIL_COMPID = 1, 51     # PX4 SITL's simulators use the vehicle's system id


# The sensors PX4 reads carry the sensor model's noise (sim_bridge.sensor_model; configs/sensors/,
# default the Pixhawk 6X's), always on top of the scenario's where that goes to PX4's IMU: PX4's
# sensor validators declare a sensor STALE (failed) when its samples repeat exactly, so noise-free
# sensors are a dead IMU, mag and baro to PX4 (measured: v1.15.3 SITL on the noise-free `hover`
# scenario, "MAG #0 failed: STALE!", accel/gyro failsafe).

# The earth's field at PX4 SITL's home as PX4 v1.15's world magnetic model has it (read from
# PX4 itself: estimator_status.mag_strength_ref_gs 0.4822 G, mag_inclination_ref_deg 63.15°,
# and the declination its EKF2 holds the earth-field states to on the ground, 3.38°), as
# Gazebo's PX4 magnetometer uses PX4's model; the emulated bridge's field (0.478 G, 63.8°,
# 4.0°) differs from it by PX4's own mag-field check margins only, but a simulator for PX4
# should not make it learn a world that is not its own.
_B, _INC, _DEC = 0.4822, math.radians(63.15), math.radians(3.38)
HIL_MAG_NED_GAUSS = (_B * math.cos(_INC) * math.cos(_DEC), _B * math.cos(_INC) * math.sin(_DEC), _B * math.sin(_INC))
RC_PERIOD_US = 20000                # a receiver's frame rate (50 Hz)
HIL_NOISE_SEED_OFFSET = 107         # the simulator's own stream, so the scenario's is unchanged


class HilSimulator:
    """Synchronous core: motor commands in, sensor messages out (no I/O)."""

    def __init__(self, sim: SimulatedVehicle, step_us: int = 4000, sensor_noise: bool = True,
                 seed: int = 0, rc_track=None, sensor_model: SensorModel | None = None):
        """``rc_track`` (companion.rc.StickTrack): the pilot's receiver; its channels go to PX4
        as RC_CHANNELS every RC_PERIOD_US (PX4 v1.15 SimulatorMavlink ``handle_message_rc_channels``
        publishes them as input_rc, the RC port's topic; it takes no HIL_RC_INPUTS_RAW).
        ``sensor_model`` (sim_bridge.sensor_model; default the Pixhawk 6X's): the noise of the
        IMU, magnetometer and barometer PX4 reads, on top of ``sim``'s sensors (the scenario's
        noise, unless the caller took it out: --noise-at controller)."""
        self.sim = sim
        self.rc_track = rc_track
        self._next_rc = 0
        self.rc_msgs = 0
        self.sensor_noise = bool(sensor_noise)
        self.step_us = int(step_us)
        self.sensor_model = sensor_model if sensor_model is not None else load_sensor_model()
        self.noise = SensorNoise(self.sensor_model, self.step_us * 1e-6,
                                 np.random.default_rng(int(seed) + HIL_NOISE_SEED_OFFSET))
        self.steps_per = max(1, int(round(self.step_us * 1e-6 / sim.physics_dt_s)))
        if abs(self.steps_per * sim.physics_dt_s - self.step_us * 1e-6) > 1e-9:
            raise ValueError(f"--step-us {step_us} is not a whole number of physics steps "
                             f"({sim.physics_dt_s * 1e6:g} us)")
        self.t_us = 0
        self.motors = (0.0, 0.0, 0.0, 0.0)
        self.armed = False
        self.first_armed_us: int | None = None      # when PX4 first armed (a stick track's time_from: armed)
        self.steps = 0
        self._next_gps = 0
        self._next_state = 0
        self.actuator_msgs = 0
        self.bad_actuator_msgs = 0
        self._gravity_m_s2 = sim.plant.params.gravity_m_s2
        self._accel_carry = [0.0, 0.0, 0.0]   # velocity change [m/s] still to report (touchdown)
        self.accel_mean_frd_m_s2 = None  # mean specific force over the last step (the IMU's)
        self.lockstep_engaged = False   # True from the first lockstep actuator message on
        self.last_actuator_wall_s = 0.0
        self.stall_steps = 0            # lockstep steps taken without an actuator message
        self.late_steps = 0             # wall-clock steps (no lockstep) taken over a step late
        self.stall_t_s: list[float] = []    # simulated times at which PX4 went quiet
        self.free_run_steps = 0         # steps before the first actuator message
        self.sensor_sent_us: int | None = None  # time_usec of the newest HIL_SENSOR out
        self.awaiting_answer = False    # that HIL_SENSOR has not been answered yet
        self.stale_actuator_msgs = 0    # lockstep answers to an older HIL_SENSOR (no step)

    def on_actuators(self, msg) -> bool:
        """Take a HIL_ACTUATOR_CONTROLS; True if it asks for a lockstep step."""
        self.actuator_msgs += 1
        c = msg.controls
        u = tuple(float(x) for x in c[:4])
        if not all(math.isfinite(x) for x in u):
            self.bad_actuator_msgs += 1
            return bool(msg.flags & 1)
        self.armed = bool(msg.mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        if self.armed and self.first_armed_us is None:
            self.first_armed_us = self.t_us
        self.motors = tuple(min(1.0, max(0.0, x)) for x in u) if self.armed else (0.0, 0.0, 0.0, 0.0)
        return bool(msg.flags & 1)

    def answers_newest_sensor(self, msg) -> bool:
        """Does this lockstep HIL_ACTUATOR_CONTROLS answer the newest HIL_SENSOR (so the clock
        may step)? Only one answer per HIL_SENSOR steps, and answers to older ones do not (their
        motor commands are still taken): while the clock free-runs (before PX4's first answer,
        or after STALL_S of silence) HIL_SENSORs go out unanswered, and stepping once per
        late answer would keep all of them in flight, the motor commands that many steps
        behind the state. PX4 stamps its answer with its clock, which is the newest
        HIL_SENSOR's time_usec; a time_usec of 0 (a peer that does not stamp) answers the newest."""
        if not self.awaiting_answer or self.sensor_sent_us is None:
            self.stale_actuator_msgs += 1
            return False
        if 0 < msg.time_usec < self.sensor_sent_us:
            self.stale_actuator_msgs += 1
            return False
        self.awaiting_answer = False
        return True

    def step(self) -> None:
        """One HIL step with the motor commands held (the plant, wind and clock advance)."""
        sim = self.sim
        st = sim.plant.state
        dt = sim.physics_dt_s
        g = self._gravity_m_s2
        f = [0.0, 0.0, 0.0]
        for _ in range(self.steps_per):
            v0 = st.vel_ned_m_s
            st = sim.physics_step(self.motors, st)
            v1 = st.vel_ned_m_s
            # specific force from the velocity change, so that the touchdown's impulse (the
            # legs stop the descent within one physics step) is in the IMU's output as a real
            # IMU's integrated delta velocity has it; an instantaneous sample misses it and
            # PX4's EKF then believes the vehicle sinks on through the ground
            R = rotation_matrix(*st.euler_rad)
            fw = ((v1[0] - v0[0]) / dt, (v1[1] - v0[1]) / dt, (v1[2] - v0[2]) / dt - g)
            for i in range(3):
                f[i] += R[0][i] * fw[0] + R[1][i] * fw[1] + R[2][i] * fw[2]
        # The plant's touchdown is inelastic within one physics step; real legs stop the descent
        # over some 10-20 ms at a few g. The accelerometer gets the same velocity change (the
        # EKF needs it) at no more than TOUCHDOWN_ACCEL_MAX_M_S2 beyond the rest of the step's
        # specific force, the excess carried into the next samples.
        out = []
        for i in range(3):
            x = f[i] / self.steps_per + self._accel_carry[i] / (self.steps_per * dt)
            lim = TOUCHDOWN_ACCEL_MAX_M_S2
            y = min(lim, max(-lim, x))
            self._accel_carry[i] = (x - y) * self.steps_per * dt
            out.append(y)
        self.accel_mean_frd_m_s2 = tuple(out)
        sim.motor_commands = sim.cycle_motor_commands = self.motors
        self.t_us += self.step_us
        self.steps += 1

    def _global(self, n, e, d):
        lat = HOME_LAT_DEG + math.degrees(n / EARTH_RADIUS_M)
        lon = HOME_LON_DEG + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
        return int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((HOME_ALT_AMSL_M - d) * 1000))

    def messages(self) -> list:
        """The sensor messages of the current instant."""
        plant = self.sim.plant
        st = plant.state
        meas = self.sim.sensors.measure(st, plant.specific_force_frd_m_s2)   # the scenario's noise
        sf = plant.specific_force_frd_m_s2
        a = self.accel_mean_frd_m_s2 or sf
        if meas.accel_frd_m_s2 is not None:       # the scenario's accelerometer noise
            a = tuple(a[i] + meas.accel_frd_m_s2[i] - sf[i] for i in range(3))
        g = meas.gyro_frd_rad_s
        R = rotation_matrix(*st.euler_rad)
        m = HIL_MAG_NED_GAUSS
        mag = tuple(R[0][i] * m[0] + R[1][i] * m[1] + R[2][i] * m[2] for i in range(3))
        # the scenario's position / velocity noise is the GNSS's and (down) the barometer's: the
        # measurements PX4 has of them (the paper's Cases A-C put theirs on the measured z)
        pm, vm = meas.pos_ned_m, meas.vel_ned_m_s
        alt = HOME_ALT_AMSL_M - pm[2]
        press = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
        if self.sensor_noise:
            na, ng, nm, nb = self.noise.sample()
            a = tuple(a[i] + float(na[i]) for i in range(3))
            g = tuple(g[i] + float(ng[i]) for i in range(3))
            mag = tuple(mag[i] + float(nm[i]) for i in range(3))
            press = press + nb
        out = []
        self.sensor_sent_us, self.awaiting_answer = self.t_us, True
        sensor = M.MAVLink_hil_sensor_message(self.t_us, a[0], a[1], a[2], g[0], g[1], g[2], mag[0], mag[1], mag[2],
                                              press, 0.0, alt, 25.0,
                                              FIELDS_ACCEL | FIELDS_GYRO | FIELDS_MAG | FIELDS_BARO, 0)
        if self.t_us >= self._next_gps:
            self._next_gps = self.t_us + GPS_PERIOD_US
            lat, lon, alt_mm = self._global(*pm)
            gvn, gve, gvd = vm
            gs = math.hypot(gvn, gve)
            cog = int(round(math.degrees(math.atan2(gve, gvn)) % 360.0 * 100)) % 36000 if gs > 0.2 else 65535
            out.append(M.MAVLink_hil_gps_message(self.t_us, 3, lat, lon, alt_mm, 30, 40, int(round(gs * 100)),
                                                 int(round(gvn * 100)), int(round(gve * 100)), int(round(gvd * 100)),
                                                 cog, 12, 0, 0))
        n, e, d = st.pos_ned_m
        vn, ve, vd = st.vel_ned_m_s
        if self.t_us >= self._next_state:
            self._next_state = self.t_us + STATE_PERIOD_US
            lat, lon, alt_mm = self._global(n, e, d)
            q = euler_to_quat(*st.euler_rad)
            sf = plant.specific_force_frd_m_s2
            r = st.rates_frd_rad_s
            out.append(M.MAVLink_hil_state_quaternion_message(
                self.t_us, list(q), r[0], r[1], r[2], lat, lon, alt_mm,
                int(round(vn * 100)), int(round(ve * 100)), int(round(vd * 100)), 0, 0,
                *(int(max(-32767, min(32767, round(x / 9.80665 * 1000)))) for x in sf)))
        if self.rc_track is not None and self.t_us >= self._next_rc:
            self._next_rc = self.t_us + RC_PERIOD_US
            armed_at = self.first_armed_us * 1e-6 if self.first_armed_us is not None else None
            pwm = self.rc_track.pwm_at(self.rc_track.track_time(self.t_us * 1e-6, armed_at))
            ch = [65535] * 18
            for i, v in enumerate(pwm[:18]):
                ch[i] = int(v)
            out.append(M.MAVLink_rc_channels_message(self.t_us // 1000, len(pwm), *ch, 254))
            self.rc_msgs += 1
        out.append(sensor)      # last: PX4 runs its loop on HIL_SENSOR, GPS/state already in
        return out


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "hil", help="be PX4's simulator (HIL_SENSOR / HIL_GPS out, HIL_ACTUATOR_CONTROLS in)",
        description="The simulated F450 as the physics of a real PX4: PX4 SITL connects to TCP 4560 "
                    "(--lockstep), a Pixhawk in HITL over USB serial (real time). See docs/bridge.md.")
    p.add_argument("--link", default="tcpin://0.0.0.0:4560", metavar="URL",
                   help="where PX4 connects (default tcpin://0.0.0.0:4560; HITL: serial:///dev/ttyACM0:921600)")
    p.add_argument("--scenario", default="hover")
    p.add_argument("--seed", type=int, default=None,
                   help="the scenario with this seed (its wind, gusts and noise; default: the scenario file's)")
    p.add_argument("--vehicle", default=None)
    p.add_argument("--lockstep", action="store_true", help="one step per HIL_ACTUATOR_CONTROLS (PX4 SITL)")
    p.add_argument("--step-us", type=int, default=4000, help="simulation step per exchange [us] (PX4 SITL: 4000)")
    p.add_argument("--speed", type=float, default=None, metavar="X",
                   help="lockstep: at most X times real time (default: as fast as PX4 answers; 1.0 with an "
                        "offboard companion, which runs on the wall clock)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S simulated seconds")
    p.add_argument("--log", default=None, metavar="PATH", help="truth log (FlightLog .npz)")
    p.add_argument("--tlog", default=None, metavar="PATH")
    p.add_argument("--status-interval", type=float, default=None, metavar="S",
                   help="print a JSON status line (simulated time, armed) every S wall-clock seconds "
                        "(default none; sim-bridge px4-session reads them for its progress line)")
    add_rig_arguments(p)
    p.add_argument("--no-sensor-noise", action="store_true",
                   help="only the scenario's noise (PX4 fails sensors whose samples repeat exactly)")
    p.add_argument("--sensors", default=DEFAULT_SENSOR_MODEL, metavar="CONFIG",
                   help=f"the sensor model PX4 reads (configs/sensors/ name or a path; default {DEFAULT_SENSOR_MODEL}: "
                        "the Pixhawk 6X's IMU from its data sheet)")
    p.add_argument("--noise-at", choices=NOISE_PLACEMENTS, default="px4-imu",
                   help="where the scenario's measurement noise goes: px4-imu (default here: into HIL_SENSOR/HIL_GPS, "
                        "PX4's estimator reads it; a stress case) or controller (not into PX4: whoever relays PX4's "
                        "telemetry to the companion adds it, as sim-bridge px4-session does; the paper's placement)")
    p.set_defaults(func=hil_command)


def hil_command(args) -> int:
    from companion.link import parse_connection
    try:
        parse_connection(args.link)
    except ValueError as exc:
        print(f"sim-bridge hil: {exc}", file=sys.stderr)
        return 2
    if args.speed is not None and not (math.isfinite(args.speed) and 0.01 <= args.speed <= 100.0):
        print(f"sim-bridge hil: --speed must be in 0.01..100, got {args.speed}", file=sys.stderr)
        return 2
    if not 100 <= args.step_us <= 50000:
        print(f"sim-bridge hil: --step-us must be in 100..50000, got {args.step_us}", file=sys.stderr)
        return 2
    if args.status_interval is not None and not (math.isfinite(args.status_interval) and args.status_interval > 0):
        print(f"sim-bridge hil: --status-interval must be > 0 s, got {args.status_interval}", file=sys.stderr)
        return 2
    scenario = load_scenario(args.scenario)
    if args.seed is not None:
        try:
            scenario = scenario.with_seed(args.seed)
        except ValueError as exc:
            print(f"sim-bridge hil: --seed: {exc}", file=sys.stderr)
            return 2
    if args.noise_at == "controller":
        scenario = without_noise(scenario)          # the companion's relay adds it, not PX4's sensors
    vehicle = load_vehicle(args.vehicle or scenario.vehicle)
    rig, track = load_rig_and_sticks(args)          # ConfigError → exit 2
    sensor_model = load_sensor_model(args.sensors)      # ConfigError → exit 2
    return asyncio.run(_hil_main(args, scenario, vehicle, rig, track, sensor_model))


async def _hil_main(args, scenario, vehicle, rig=None, track=None, sensor_model: SensorModel | None = None) -> int:
    sim = SimulatedVehicle(scenario, vehicle, rig=rig)
    try:
        hil = HilSimulator(sim, args.step_us, sensor_noise=not args.no_sensor_noise, seed=scenario.seed,
                           rc_track=track, sensor_model=sensor_model)
    except ValueError as exc:
        print(f"sim-bridge hil: {exc}", file=sys.stderr)
        return 2
    try:
        link = await MavlinkLink.open(args.link, source_system=HIL_SYSID, source_component=HIL_COMPID,
                                      tlog_path=args.tlog, filter_target=False)
    except OSError as exc:
        print(f"sim-bridge hil: {exc}", file=sys.stderr)
        return 1
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):
            pass
    rows = TruthRecorder() if args.log else None
    dur_us = None if args.duration is None else int(round(args.duration * 1e6))

    def send_all():
        for m in hil.messages():
            link.send(m)

    def advance():
        state = sim.plant.state
        wind_k = sim.wind_ned_m_s
        wrench_k = TruthRecorder.wrench_now(sim) if rows is not None else None
        hil.step()
        if rows is not None:
            _record(rows, sim, state, wind_k, wrench_k)
        if dur_us is not None and hil.t_us >= dur_us:
            stop.set()

    pace = [0.0, 0]     # wall time and simulated time when the lockstep engaged

    def step_and_send():
        if not stop.is_set():
            advance()
            send_all()

    def on_message(m):
        if m.get_type() == "HIL_ACTUATOR_CONTROLS":
            lock = hil.on_actuators(m)
            hil.last_actuator_wall_s = time.monotonic()
            if args.lockstep and lock and not stop.is_set() and hil.answers_newest_sensor(m):
                if not hil.lockstep_engaged:
                    hil.lockstep_engaged = True
                    pace[0], pace[1] = loop.time(), hil.t_us
                if args.speed:
                    # no faster than --speed x real time: a companion on the wall clock (PX4's
                    # offboard peer) is not in the lockstep and must keep up with PX4's clock
                    due = pace[0] + (hil.t_us - pace[1]) * 1e-6 / args.speed
                    if due > loop.time():
                        loop.call_at(due, step_and_send)
                        return
                step_and_send()

    link.on_message = on_message
    print(jsonio.dumps({"format": EVENT_FORMAT, "event": "ready", "mode": "hil", "lockstep": args.lockstep, "step_us": hil.step_us,
                      "link": args.link, "local": list(link.local_address) if link.local_address else None,
                      "noise_at": getattr(args, "noise_at", "px4-imu"),
                      "sensors": hil.sensor_model.describe(hil.step_us * 1e-6) if hil.sensor_noise else None,
                      "pty": link.pty_name}), flush=True)
    wall0 = time.monotonic()

    async def heartbeat():
        while True:
            link.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GENERIC, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
            await asyncio.sleep(1.0)

    async def realtime():
        period = hil.step_us * 1e-6
        # as lockstep_start: the clock starts when PX4 (a TCP client) is there, not at our start
        while not stop.is_set() and not _peer_connected(link):
            await asyncio.sleep(0.01)
        t0 = loop.time()
        k = 0
        while not stop.is_set():
            k += 1
            delay = t0 + k * period - loop.time()
            if delay < -period:
                hil.late_steps += 1         # more than a step behind the wall clock: caught up at once
            await asyncio.sleep(delay if delay > 0 else 0)
            advance()
            send_all()

    async def lockstep_start():
        # PX4 SITL sets its clock from each HIL_SENSOR.time_usec and drops IMU samples whose time
        # does not advance; it sends no HIL_ACTUATOR_CONTROLS until its sensor pipeline, estimator
        # and rate controller have run for a while. So, as Gazebo's PX4 plugin does, the clock
        # runs (in real time, motors off) until PX4's first lockstep actuator message; from then
        # on one step per HIL_ACTUATOR_CONTROLS (on_message).
        period = hil.step_us * 1e-6
        # the clock starts when the simulator's peer is there (PX4 connects to TCP 4560 as a
        # client), not at our start: PX4 would otherwise begin with seconds of skipped time
        while not stop.is_set() and not _peer_connected(link):
            await asyncio.sleep(0.01)
        t0 = loop.time()
        k = 0
        while not hil.lockstep_engaged and not stop.is_set():
            hil.free_run_steps += 1
            advance()
            send_all()
            k += 1
            delay = t0 + k * period - loop.time()
            await asyncio.sleep(delay if delay > 0 else 0)

    async def lockstep_watchdog():
        # PX4 sends HIL_ACTUATOR_CONTROLS only when its mixer output updates: in OFFBOARD before
        # the first setpoint (and when PX4 stops) it goes quiet, and a pure lockstep would stall
        # with it (PX4's clock is ours). After STALL_S of wall time without one the simulator
        # free-runs at its pace (real time × --speed, the last motor commands held), as it does
        # before PX4's first lockstep answer, until PX4 answers again; each such step is counted
        # and each silence's start time kept, so it shows in the summary.
        period = hil.step_us * 1e-6 / (args.speed or 1.0)
        quiet_before = False
        while not stop.is_set():
            quiet = hil.lockstep_engaged and time.monotonic() - hil.last_actuator_wall_s > STALL_S
            if not quiet:
                quiet_before = False
                await asyncio.sleep(STALL_S / 4)
                continue
            if not quiet_before:
                hil.stall_t_s.append(round(hil.t_us * 1e-6, 3))
                quiet_before = True
            hil.stall_steps += 1
            advance()
            send_all()
            await asyncio.sleep(period)

    async def status():
        while True:
            await asyncio.sleep(args.status_interval)
            print(jsonio.dumps({"format": EVENT_FORMAT, "event": "status", "sim_time_s": hil.t_us * 1e-6,
                                "wall_time_s": time.monotonic() - wall0, "armed": hil.armed,
                                "lockstep_engaged": hil.lockstep_engaged}), flush=True)

    tasks = [asyncio.create_task(heartbeat()),
             asyncio.create_task(lockstep_start() if args.lockstep else realtime())]
    if getattr(args, "status_interval", None):
        tasks.append(asyncio.create_task(status()))
    if args.lockstep:
        tasks.append(asyncio.create_task(lockstep_watchdog()))
    try:
        await stop.wait()
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await link.close()
    wall = time.monotonic() - wall0
    summary = {"event": "summary", "mode": "hil", "lockstep": bool(args.lockstep),
               "sim_time_s": hil.t_us * 1e-6, "wall_time_s": wall, "late_steps": hil.late_steps,
               "steps": hil.steps, "free_run_steps": hil.free_run_steps, "stall_steps": hil.stall_steps,
               "rig": rig.name if rig is not None else None, "rc_channels_sent": hil.rc_msgs,
               "first_armed_s": hil.first_armed_us * 1e-6 if hil.first_armed_us is not None else None,
               "stall_t_s": hil.stall_t_s[:20],
               "actuator_msgs": hil.actuator_msgs, "bad_actuator_msgs": hil.bad_actuator_msgs,
               "lockstep_stale_not_stepped": hil.stale_actuator_msgs,
               "armed": hil.armed, "link": link.stats.as_dict()}
    if rows is not None:
        meta = {"source": "sim-bridge hil", "scenario": scenario.name, "seed": scenario.seed,
                "vehicle": vehicle.name, "step_us": hil.step_us, "physics_rate_hz": sim.physics_rate_hz}
        summary["log"] = str(rows.flight_log(meta).save(args.log))
    print(jsonio.dumps({"format": EVENT_FORMAT, **summary}), flush=True)
    return 0


def _peer_connected(link: MavlinkLink) -> bool:
    """A TCP server link: has a client connected? Other links (serial, UDP) have no connect
    event: True."""
    streams = getattr(link, "_streams", None)
    if link.endpoint.kind == "tcpin" and streams is not None:
        return bool(streams)
    return True


def _record(rows: TruthRecorder, sim, state, wind_k, wrench_k) -> None:
    """A truth row in the FlightLog columns; measurement, reference, estimate and setpoint
    columns NaN (PX4 has them), sp_kind = none."""
    nan = float("nan")
    known = {
        "t": (state.t_s,), "pos": state.pos_ned_m, "vel": state.vel_ned_m_s, "euler": state.euler_rad,
        "rates": state.rates_frd_rad_s, "rotor_speeds": state.rotor_speeds_rad_s,
        "on_ground": (1.0 if state.on_ground else 0.0,), "sp_kind": (float(SP_NONE),),
        "motor_cmd": sim.cycle_motor_commands, "wrench": wrench_k, "wind": wind_k, "fallback": (0.0,),
    }
    row = []
    for name, width in COLUMNS.items():
        row.extend(known.get(name, (nan,) * width))
    rows.rows.extend(row)
    rows.sig.extend((nan,) * 7)

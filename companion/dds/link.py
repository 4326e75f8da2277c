"""The flight's link over PX4's uXRCE-DDS bridge: companion.link.MavlinkLink's interface, PX4's
DDS topics behind it.

The flight process speaks MAVLink's vocabulary (HEARTBEAT, COMMAND_LONG, SET_ATTITUDE_TARGET
...); this link keeps that vocabulary and carries it over DDS, so the same flight code flies
over MAVLink and over DDS:

=========================  ======================================================================
the flight receives        from
=========================  ======================================================================
HEARTBEAT                  /fmu/out/vehicle_status (armed, nav_state → PX4's custom mode)
ATTITUDE                   /fmu/out/vehicle_odometry (quaternion → Euler, angular_velocity)
LOCAL_POSITION_NED         /fmu/out/vehicle_odometry (position, velocity; NED frame)
HIGHRES_IMU                /fmu/out/sensor_combined (gyro, accelerometer)
COMMAND_ACK                /fmu/out/vehicle_command_ack (those addressed to us)
=========================  ======================================================================

=========================  ======================================================================
the flight sends           goes to
=========================  ======================================================================
SET_ATTITUDE_TARGET        /fmu/in/offboard_control_mode (attitude or body_rate) and
                           /fmu/in/vehicle_attitude_setpoint or /fmu/in/vehicle_rates_setpoint
SET_ACTUATOR_CONTROL_      output ``thrust_torque``: offboard_control_mode (thrust_and_torque),
TARGET (group 0)           vehicle_thrust_setpoint and vehicle_torque_setpoint, the torque in
                           PX4's allocator's normalisation; output ``motors``: offboard_control_
                           mode (direct_actuator) and actuator_motors (companion.mixer)
COMMAND_LONG               /fmu/in/vehicle_command (PX4's vehicle commands are MAVLink's)
=========================  ======================================================================

PX4 v1.15 has no parameter service, no AUTOPILOT_VERSION and no land detector over DDS. With a
MAVLink side link (``dds://?mavlink=udpin://0.0.0.0:14540``) parameters, AUTOPILOT_VERSION,
STATUSTEXT, HEARTBEAT and TIMESYNC of ours go over it; without one the link answers
REQUEST_MESSAGE(AUTOPILOT_VERSION) with the version of its message set, checked against PX4
by message hashes where the set allows it, and parameters cannot be read (the flight refuses
unless told to accept PX4's parameters). SET_MESSAGE_INTERVAL of the three control streams is
accepted: PX4 sends them at its own DDS rate, which the flight's stream check measures.

The DDS side runs in CycloneDDS's threads; samples are handed to the asyncio loop, so the
flight sees one thread as over MAVLink. Writers are thread-safe: the guard sends from its own.
"""

from __future__ import annotations

import asyncio
import collections
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from urllib.parse import parse_qs, urlsplit

from pymavlink.dialects.v20 import common as mavlink2

from ..frames import quat_to_euler
from ..link import LinkStats
from ..messages import DDS_ACTUATOR_OUTPUTS, stamp_ms
from ..px4_modes import nav_state_custom_mode
from .px4_msgs import Px4MessageError, Px4MessageSet

MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_QUADROTOR = 2
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL = 3, 4, 5
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_RESULT_ACCEPTED, MAV_RESULT_UNSUPPORTED = 0, 3
MSG_HEARTBEAT, MSG_AUTOPILOT_VERSION = 0, 148
#: the streams the DDS topics give (SET_MESSAGE_INTERVAL accepted, at PX4's rate)
DDS_STREAMS = frozenset((mavlink2.MAVLINK_MSG_ID_ATTITUDE, mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU,
                         mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED))
#: what a MAVLink side link hands to the flight (the rest comes over DDS)
SIDE_LINK_MESSAGES = frozenset(("AUTOPILOT_VERSION", "PARAM_VALUE", "STATUSTEXT", "TIMESYNC"))
SIDE_LINK_COMMANDS = frozenset((MAV_CMD_REQUEST_MESSAGE,))
#: odometry frames (VehicleOdometry.POSE_FRAME_NED / VELOCITY_FRAME_NED)
FRAME_NED = 1
#: PX4's arm_disarm_reason_t by value, as its commander writes vehicle_status.latest_disarming_reason
#: (PX4 v1.14/v1.15, src/lib/events/enums.json). Not vehicle_status.msg's ARM_DISARM_REASON_*
#: constants: those are older (SAFETY_BUTTON 6, AUTO_DISARM_LAND 7) and PX4 does not use them;
#: PX4 SITL's auto-disarm on landing reads 6 (tests/test_px4_companion.py -k dds).
PX4_DISARM_REASONS = ("transition_to_standby", "rc_stick", "rc_switch", "command_internal", "command_external",
                      "mission_start", "auto_disarm_land", "auto_disarm_preflight", "kill_switch", "lockdown",
                      "failure_detector", "shutdown", "unit_test", "rc_button", "failsafe")
#: a step of PX4's DDS timestamps beyond this against the local clock is a clock switch [s]
CLOCK_JUMP_S = 0.5
#: the window over which clock_rate_error compares PX4's DDS stamps with the local clock [s]
CLOCK_RATE_WINDOW_S = 1.0
#: how long the start waits for PX4's answers to the message format requests [s]
FORMAT_CHECK_S = 5.0
#: the PX4 topics the link reads (PX4 publishes them) and writes (PX4 subscribes to them), and
#: the pair of the start's message format check (request written, response read)
PX4_TOPICS_READ = ("/fmu/out/vehicle_status", "/fmu/out/vehicle_odometry", "/fmu/out/sensor_combined",
                   "/fmu/out/vehicle_command_ack")
PX4_TOPICS_WRITTEN = ("/fmu/in/offboard_control_mode", "/fmu/in/vehicle_command", "/fmu/in/vehicle_rates_setpoint",
                      "/fmu/in/vehicle_attitude_setpoint", "/fmu/in/vehicle_thrust_setpoint",
                      "/fmu/in/vehicle_torque_setpoint", "/fmu/in/actuator_motors")
FORMAT_REQUEST_TOPIC, FORMAT_RESPONSE_TOPIC = "/fmu/in/message_format_request", "/fmu/out/message_format_response"


def reader_qos(depth: int = 4):
    """PX4's writers are best effort (its bridge's default); a best-effort reader matches any."""
    from cyclonedds.core import Policy, Qos

    return Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile, Policy.History.KeepLast(depth))


def writer_qos(depth: int = 1):
    """A reliable, volatile writer matches PX4's readers whichever reliability they ask; it never
    blocks (max_blocking_time 0): a full history drops the oldest, as a control stream should."""
    from cyclonedds.core import Policy, Qos

    return Qos(Policy.Reliability.Reliable(max_blocking_time=0), Policy.Durability.Volatile,
               Policy.History.KeepLast(depth))


DDS_URL_HELP = ("dds://[DOMAIN][?px4_msgs=DIR][&namespace=NS][&mavlink=MAVLINK_URL], e.g. dds:// (domain 0, "
                "PX4 v1.15.3's messages) or dds://0?mavlink=udpin://0.0.0.0:14540")


@dataclass(frozen=True)
class DdsEndpoint:
    url: str
    domain: int = 0
    px4_msgs: str | None = None      # a PX4 tree or msg/ folder; None: the bundled v1.15.3 set
    namespace: str = ""              # PX4's UXRCE_DDS_NS ("" or e.g. "px4_1")
    mavlink: str | None = None       # the MAVLink side link, if any


def is_dds_url(url: str) -> bool:
    return url.startswith("dds:")


def parse_dds_url(url: str) -> DdsEndpoint:
    """``dds://[DOMAIN][?px4_msgs=DIR&namespace=NS&mavlink=URL]`` → :class:`DdsEndpoint`; a
    ValueError naming what is wrong and what is allowed."""
    def bad(why: str) -> ValueError:
        return ValueError(f"bad DDS link {url!r}: {why}; allowed: {DDS_URL_HELP}")

    parts = urlsplit(url)
    if parts.scheme != "dds":
        raise bad("not dds://")
    domain = 0
    if parts.netloc:
        try:
            domain = int(parts.netloc)
        except ValueError:
            raise bad(f"domain {parts.netloc!r} is not an integer") from None
        if not 0 <= domain <= 232:
            raise bad(f"domain {domain} out of range 0..232")
    if parts.path not in ("", "/"):
        raise bad(f"unexpected path {parts.path!r}")
    q = parse_qs(parts.query, keep_blank_values=True)
    unknown = sorted(set(q) - {"px4_msgs", "namespace", "mavlink"})
    if unknown:
        raise bad(f"unknown option(s) {', '.join(unknown)}")
    one = {k: v[-1] for k, v in q.items()}
    ns = one.get("namespace", "").strip("/")
    return DdsEndpoint(url, domain, one.get("px4_msgs") or None, ns, one.get("mavlink") or None)


class ActuatorScaling:
    """companion.mixer's normalised torques (roll, pitch, yaw of one side's pair at full
    thrust) → the torque PX4's control allocator expects on vehicle_torque_setpoint: its
    pseudo-inverse is normalised (companion.control.px4_loops.px4_allocation_mix), so PX4's
    unit torque about axis j is 1/scale_j of (B·u)_j, B its effectiveness at unit rotor
    thrust. The collective (mean motor command) is the same in both."""

    def __init__(self, vehicle) -> None:
        from ..control.px4_loops import Px4Allocator
        from ..mixer import Mixer

        self.mixer = Mixer(vehicle)
        # PX4's allocation scales for this vehicle's rotors, as the emulated PX4 has them
        scale = Px4Allocator(self.mixer).scale
        t_max = self.mixer.thrust_max_n / 4.0
        #: PX4's torque per companion unit torque, per axis: companion's unit is torque_max_nm,
        #: PX4's B·u is in N·m per newton of T_max,i
        self.torque_gain = tuple(float(self.mixer.torque_max_nm[j] / t_max * scale[j]) for j in range(3))

    def px4_torque(self, torque_norm) -> list[float]:
        return [float(torque_norm[j]) * self.torque_gain[j] for j in range(3)]

    def motors(self, thrust_norm: float, torque_norm) -> list[float]:
        return list(self.mixer.motor_commands(thrust_norm, torque_norm))


class DdsLink:
    """MavlinkLink's interface (what companion.app.flight uses) over PX4's uXRCE-DDS topics."""

    def __init__(self, endpoint: DdsEndpoint, source_system: int, source_component: int,
                 messages: Px4MessageSet):
        self.endpoint = endpoint
        self.source_system = source_system
        self.source_component = source_component
        self.px4 = messages
        self.mav = mavlink2.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self.signing_key = None
        self.stats = LinkStats()
        self.on_message: Callable | None = None
        self.on_disconnect: Callable[[str], None] | None = None
        self.on_reconnect: Callable[[], None] | None = None
        self.drain = True
        self.has_land_detector = False          # PX4 v1.15 does not publish vehicle_land_detected
        #: SET_ACTUATOR_CONTROL_TARGET's transport: "thrust_torque" or "motors" (configure_actuators)
        self.actuator_output: str | None = None
        self._scaling: ActuatorScaling | None = None
        self._side = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closed = False
        self._last_status = None
        self._target = (1, 1)
        self.rejected: dict[str, int] = {}
        self.format_check = "not checked"
        self._dp = None
        self._clock_offset_us = 0.0
        self._last_vehicle_us: float | None = None
        self._last_local_s = 0.0
        #: steps of PX4's DDS timestamps taken out (_vehicle_us)
        self.clock_jumps = 0
        #: (local clock [s], PX4's odometry stamp [µs]) of the last few seconds (clock_rate_error)
        self._clock_hist: collections.deque = collections.deque(maxlen=1024)
        #: the newest odometry's (time_boot_ms as the flight stamps its answer, PX4's raw
        #: timestamp_sample): a torque or motor setpoint that answers it carries that sample time
        self._answered: tuple[int, int] = (-1, 0)
        self._readers: list = []
        self._writers: dict[str, object] = {}
        self._telemetry_handler = None

    # ------------------------------------------------------------------ opening
    @classmethod
    async def open(cls, url: str, *, source_system: int, source_component: int, tlog_path: str | None = None,
                   signing_key=None, drain: bool = True, **_ignored) -> "DdsLink":
        ep = parse_dds_url(url)
        if signing_key is not None:
            raise ValueError(f"{url}: MAVLink signing does not apply to a DDS link (secure DDS is PX4's "
                             f"and the agent's configuration); drop link.signing_key_file or sign the side "
                             f"link's own URL")
        try:
            messages = Px4MessageSet(ep.px4_msgs) if ep.px4_msgs else Px4MessageSet()
        except Px4MessageError as exc:
            raise ValueError(f"{url}: {exc}") from None
        link = cls(ep, source_system, source_component, messages)
        link._loop = asyncio.get_running_loop()
        link._start_dds()
        try:
            await link.check_formats()
        except ValueError:
            await link.close()
            raise
        if ep.mavlink:
            from ..link import MavlinkLink

            link._side = await MavlinkLink.open(ep.mavlink, source_system=source_system,
                                                source_component=source_component, tlog_path=tlog_path,
                                                drain=drain)
            link._side.on_message = link._from_side
        return link

    def _topic(self, name: str) -> str:
        return (f"/{self.endpoint.namespace}" if self.endpoint.namespace else "") + name

    def _start_dds(self) -> None:
        try:
            from cyclonedds.core import Listener
            from cyclonedds.domain import DomainParticipant
            from cyclonedds.internal import InvalidSample
            from cyclonedds.pub import DataWriter
            from cyclonedds.sub import DataReader
            from cyclonedds.topic import Topic
        except ImportError as exc:
            raise ValueError(f"the DDS link needs CycloneDDS's Python binding (pip install 'cyclonedds==11.0.1', "
                             f"the project's [dds] extra): {exc}") from None
        self._dp = DomainParticipant(self.endpoint.domain)
        rqos, wqos = reader_qos(), writer_qos()
        handlers = dict(zip(PX4_TOPICS_READ, (self._on_status, self._on_odometry, self._on_imu, self._on_ack)))
        self._reads = tuple(handlers)
        for topic, handler in handlers.items():
            _, msg = self.px4.topic_type(topic, "publish")
            t = Topic(self._dp, "rt" + self._topic(topic), self.px4.dds_type(msg))

            def on_data(reader, handler=handler) -> None:
                # an instance's life-cycle event (InvalidSample: a writer gone) carries no data
                samples = [s for s in reader.take(N=16) if not isinstance(s, InvalidSample)]
                if samples and not self._closed:
                    try:
                        self._loop.call_soon_threadsafe(self._deliver_samples, handler, samples)
                    except RuntimeError:
                        pass          # the loop closed under us: the link is going away

            self._readers.append(DataReader(self._dp, t, qos=rqos, listener=Listener(on_data_available=on_data)))
        for topic in PX4_TOPICS_WRITTEN:
            _, msg = self.px4.topic_type(topic, "subscribe")
            t = Topic(self._dp, "rt" + self._topic(topic), self.px4.dds_type(msg))
            self._writers[topic] = DataWriter(self._dp, t, qos=wqos)
        self._status_consts = self.px4.constants("VehicleStatus")

    async def check_formats(self, timeout_s: float = FORMAT_CHECK_S) -> None:
        """Ask PX4 (MessageFormatRequest) for the hash of each topic this link reads or writes
        and compare it with the message set's (companion.dds.msg_hash): a ValueError naming the
        topics on a mismatch. A PX4 that does not answer within ``timeout_s`` (one without the
        check, or not connected yet) is recorded in :attr:`format_check`, not refused: the
        stream check still sees a topic that never arrives."""
        from cyclonedds.internal import InvalidSample
        from cyclonedds.pub import DataWriter
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        from .msg_hash import check_message_formats, expected_hashes

        topics = {**{k: self.px4.published[k] for k in self._reads},
                  **{k: self.px4.subscribed[k] for k in self._writers}}
        expected = expected_hashes(self.px4.msg_dir, topics)
        req_t = self.px4.dds_type("MessageFormatRequest")
        version = int(self.px4.constants("MessageFormatRequest")["LATEST_PROTOCOL_VERSION"])
        _, resp_name = self.px4.topic_type(FORMAT_RESPONSE_TOPIC, "publish")
        reader = DataReader(self._dp, Topic(self._dp, "rt" + self._topic(FORMAT_RESPONSE_TOPIC),
                                            self.px4.dds_type(resp_name)), qos=reader_qos(64))
        writer = DataWriter(self._dp, Topic(self._dp, "rt" + self._topic(FORMAT_REQUEST_TOPIC), req_t),
                            qos=writer_qos(len(topics)))
        answers: dict[str, tuple[bool, int]] = {}
        deadline = time.monotonic() + timeout_s
        next_ask = 0.0
        while time.monotonic() < deadline and len(answers) < len(topics):
            now = time.monotonic()
            # PX4's reader exists from its session's start, its response writer only once it
            # answers: wait for ours to match theirs, then ask (again) for what is unanswered
            if now >= next_ask and writer.get_matched_subscriptions():
                for topic in topics:
                    if topic not in answers:
                        name = topic.encode()[:50]
                        writer.write(req_t(timestamp=self._now_us(), protocol_version=version,
                                           topic_name=list(name) + [0] * (50 - len(name))))
                next_ask = now + 0.5
            for r in reader.take(N=64):
                if isinstance(r, InvalidSample):
                    continue
                if int(r.protocol_version) != version:
                    raise ValueError(f"{self.endpoint.url}: PX4 answers message format protocol version "
                                     f"{int(r.protocol_version)}, ours is {version} ({self.px4.msg_dir})")
                topic = bytes(int(b) for b in r.topic_name).split(b"\0")[0].decode(errors="replace")
                answers[topic] = (bool(r.success), int(r.message_hash))
            await asyncio.sleep(0.02)
        problems = check_message_formats(answers, expected, self.px4.msg_dir)
        bad = [p for p in problems if p.kind != "no_answer"]
        if bad:
            raise ValueError(f"{self.endpoint.url}: PX4's message formats differ from the companion's "
                             f"(PX4 messages {self.px4.version}): " + "; ".join(p.message for p in bad))
        missing = [p.topic for p in problems if p.kind == "no_answer"]
        self.format_check = (f"{len(topics) - len(missing)} of {len(topics)} topics' formats confirmed by PX4"
                             + (f"; no answer for {', '.join(missing)} within {timeout_s:g} s" if missing else ""))

    def configure_actuators(self, output: str, vehicle) -> None:
        """How SET_ACTUATOR_CONTROL_TARGET is carried: ``thrust_torque`` or ``motors``, with the
        vehicle's geometry for PX4's torque normalisation (ActuatorScaling)."""
        if output not in DDS_ACTUATOR_OUTPUTS:
            raise ValueError(f"DDS actuator output {output!r}: allowed {', '.join(DDS_ACTUATOR_OUTPUTS)}")
        self.actuator_output = output
        self._scaling = ActuatorScaling(vehicle)

    # ------------------------------------------------------------------ receive path
    def set_telemetry_handler(self, handler, names: Iterable[str] = ()) -> None:
        """MavlinkLink's fast path for raw frames; there are none here: every sample reaches
        on_message as a message object."""
        self._telemetry_handler = handler

    @property
    def telemetry_handler(self):
        return self._telemetry_handler

    def _deliver_samples(self, handler, samples) -> None:
        for s in samples:
            try:
                handler(s)
            except Exception as exc:        # a flying process never dies on one bad sample
                self.stats.handler_errors += 1
                self._reject(f"{type(exc).__name__}")

    def _reject(self, why: str) -> None:
        self.rejected[why] = self.rejected.get(why, 0) + 1

    def _emit(self, msg) -> None:
        """Hand ``msg`` (built here, as if the autopilot had sent it) to the flight."""
        msg._header = mavlink2.MAVLink_header(msg.get_msgId(), srcSystem=self._target[0],
                                              srcComponent=self._target[1])
        self.stats.rx_packets += 1
        if self.on_message is not None:
            try:
                self.on_message(msg)
            except Exception:
                self.stats.handler_errors += 1

    def _on_status(self, s) -> None:
        self._last_status = s
        self._target = (int(s.system_id) or 1, int(s.component_id) or 1)
        self._emit(self._heartbeat_from(s))

    @property
    def disarmed_on_landing(self) -> bool:
        """PX4's last vehicle_status: disarmed by its land detector (COM_DISARM_LAND)."""
        s, c = self._last_status, self._status_consts
        return (s is not None and int(s.arming_state) != c["ARMING_STATE_ARMED"]
                and int(s.latest_disarming_reason) == PX4_DISARM_REASONS.index("auto_disarm_land"))

    @property
    def disarm_reason(self) -> str:
        """PX4's latest_disarming_reason (vehicle_status) by its name, "" before any status."""
        s = self._last_status
        if s is None:
            return ""
        v = int(s.latest_disarming_reason)
        return PX4_DISARM_REASONS[v] if 0 <= v < len(PX4_DISARM_REASONS) else str(v)

    def _heartbeat_from(self, s):
        c = self._status_consts
        armed = int(s.arming_state) == c["ARMING_STATE_ARMED"]
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        state = MAV_STATE_CRITICAL if s.failsafe else MAV_STATE_ACTIVE if armed else MAV_STATE_STANDBY
        return self.mav.heartbeat_encode(MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base,
                                         nav_state_custom_mode(int(s.nav_state)), state)

    def _vehicle_us(self, raw_us: int) -> float:
        """PX4's sample time as one continuous clock [µs]. PX4's bridge stamps its topics in the
        agent's time while its time sync has converged and in its own boot time while it has
        not, and switches between the two in flight (PX4 SITL: "time sync no longer
        converged", a 1.8e9 s step): a step of more than CLOCK_JUMP_S against the local clock's
        elapsed time is taken out and counted (clock_jumps), the samples' spacing kept."""
        now = time.perf_counter()
        t = raw_us - self._clock_offset_us
        if self._last_vehicle_us is not None:
            predicted = self._last_vehicle_us + (now - self._last_local_s) * 1e6
            if abs(t - predicted) > CLOCK_JUMP_S * 1e6:
                self._clock_offset_us = raw_us - predicted
                self.clock_jumps += 1
                t = predicted
        if self._last_vehicle_us is None or t >= self._last_vehicle_us:
            self._last_vehicle_us, self._last_local_s = t, now
        return t

    def clock_rate_error(self) -> float | None:
        """How far PX4's odometry stamps run from the local clock over the last
        CLOCK_RATE_WINDOW_S: |Δstamp / Δlocal − 1| (None before a window's worth). Near 0 while
        PX4's uXRCE-DDS time sync holds its offset; after the sync resets ("time jump detected
        ... time sync no longer converged", PX4 SITL after a flight) and while it converges
        again, PX4's stamps in the agent's clock slew: 0.33 measured (the stream checks read 75
        Hz for 100), which steps below CLOCK_JUMP_S do not show."""
        h = list(self._clock_hist)
        if len(h) < 2:
            return None
        l1, v1 = h[-1]
        old = [x for x in h if l1 - x[0] >= CLOCK_RATE_WINDOW_S]
        if not old:
            return None
        l0, v0 = old[-1]
        return abs((v1 - v0) * 1e-6 / (l1 - l0) - 1.0)

    def _on_odometry(self, s) -> None:
        if int(s.pose_frame) != FRAME_NED or int(s.velocity_frame) != FRAME_NED:
            self._reject("odometry_not_ned")
            return
        raw = int(s.timestamp_sample)
        t_us = self._vehicle_us(raw)
        self._clock_hist.append((time.perf_counter(), t_us))
        t_ms = t_us * 1e-3                       # PX4's sample time [ms]
        self._answered = (stamp_ms(t_ms * 1e-3), raw)
        roll, pitch, yaw = quat_to_euler(s.q)
        p, q, r = s.angular_velocity
        att = self.mav.attitude_encode(0, roll, pitch, yaw, p, q, r)
        att.time_boot_ms = t_ms                      # a float: the 32-bit field would wrap
        x, y, z = s.position
        vx, vy, vz = s.velocity
        pos = self.mav.local_position_ned_encode(0, x, y, z, vx, vy, vz)
        pos.time_boot_ms = t_ms
        self._emit(pos)           # the position first: a cycle runs on the attitude (loop.trigger)
        self._emit(att)

    def _on_imu(self, s) -> None:
        g, a = s.gyro_rad, s.accelerometer_m_s2
        imu = self.mav.highres_imu_encode(0, a[0], a[1], a[2], g[0], g[1], g[2],
                                          0, 0, 0, 0, 0, 0, 0, 0b111111)
        imu.time_usec = self._vehicle_us(int(s.timestamp))
        self._emit(imu)

    def _on_ack(self, s) -> None:
        if int(s.target_system) not in (0, self.source_system) or \
                int(s.target_component) not in (0, self.source_component):
            return
        self._emit(self.mav.command_ack_encode(int(s.command), int(s.result)))

    def _from_side(self, msg) -> None:
        typ = msg.get_type()
        if typ in SIDE_LINK_MESSAGES or (typ == "COMMAND_ACK" and msg.command in SIDE_LINK_COMMANDS):
            if self.on_message is not None:
                self.on_message(msg)

    # ------------------------------------------------------------------ send path
    @staticmethod
    def _now_us() -> int:
        # the agent's clock: PX4's bridge converts it to PX4's own (UXRCE_DDS_SYNCT)
        return time.time_ns() // 1000

    def _write(self, topic: str, msg: str, **values) -> bool:
        """Publish a ``msg`` with ``values`` (other fields zero) on PX4's ``topic``; a failure is
        counted (tx_dropped, rejected["tx_<Exception>"]), never raised: the flight goes on."""
        try:
            self._writers[topic].write(self.px4.make(msg, **values))
        except Exception as exc:
            self.stats.tx_dropped += 1
            self._reject(f"tx_{type(exc).__name__}")
            return False
        self.stats.tx_packets += 1
        return True

    def _offboard(self, **flags: bool) -> None:
        self._write("/fmu/in/offboard_control_mode", "OffboardControlMode", timestamp=self._now_us(), **flags)

    def send_set_attitude_target(self, time_boot_ms: int, target_system: int, target_component: int,
                                 type_mask: int, q, roll_rate: float, pitch_rate: float, yaw_rate: float,
                                 thrust: float) -> None:
        now = self._now_us()
        if type_mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
            self._offboard(body_rate=True)
            self._write("/fmu/in/vehicle_rates_setpoint", "VehicleRatesSetpoint", timestamp=now,
                        roll=float(roll_rate), pitch=float(pitch_rate), yaw=float(yaw_rate),
                        thrust_body=[0.0, 0.0, -float(thrust)])
            return
        self._offboard(attitude=True)
        ff = 0.0 if type_mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE else float(yaw_rate)
        qd = [float(v) for v in q]
        roll, pitch, yaw = quat_to_euler(qd)
        self._write("/fmu/in/vehicle_attitude_setpoint", "VehicleAttitudeSetpoint", timestamp=now,
                    roll_body=roll, pitch_body=pitch, yaw_body=yaw, yaw_sp_move_rate=ff, q_d=qd,
                    thrust_body=[0.0, 0.0, -float(thrust)])

    def _send_actuators(self, msg) -> None:
        if self._scaling is None:
            self._reject("actuator_setpoint_unconfigured")
            return
        torque, thrust = msg.controls[0:3], float(msg.controls[3])
        now = self._now_us()
        # timestamp_sample: the PX4 sample this setpoint answers, in the clock PX4 sent it in (its
        # bridge takes the same time offset off again), so PX4's allocator, which copies it into
        # actuator_motors beside its own time of allocation, logs the whole round trip
        # (px4_ulog.setpoint_round_trip); the time of writing where the flight answered another
        answered_ms, raw = self._answered
        sample = raw if int(msg.time_usec) // 1000 == answered_ms else now
        if self.actuator_output == "thrust_torque":
            self._offboard(thrust_and_torque=True)
            self._write("/fmu/in/vehicle_thrust_setpoint", "VehicleThrustSetpoint", timestamp=now,
                        timestamp_sample=sample, xyz=[0.0, 0.0, -thrust])
            self._write("/fmu/in/vehicle_torque_setpoint", "VehicleTorqueSetpoint", timestamp=now,
                        timestamp_sample=sample, xyz=self._scaling.px4_torque(torque))
            return
        self._offboard(direct_actuator=True)
        u = self._scaling.motors(thrust, torque)
        control = [float(v) for v in u] + [math.nan] * (12 - len(u))
        self._write("/fmu/in/actuator_motors", "ActuatorMotors", timestamp=now, timestamp_sample=sample,
                    control=control)

    def _vehicle_command(self, msg) -> bool:
        """COMMAND_LONG ``msg`` as PX4's vehicle_command (PX4's commands are MAVLink's)."""
        p = [float(v) for v in (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                                msg.param7)]
        return self._write("/fmu/in/vehicle_command", "VehicleCommand", timestamp=self._now_us(),
                           param1=p[0], param2=p[1], param3=p[2], param4=p[3], param5=p[4], param6=p[5],
                           param7=p[6], command=int(msg.command),
                           target_system=int(msg.target_system) or self._target[0],
                           target_component=int(msg.target_component) or self._target[1],
                           source_system=self.source_system, source_component=self.source_component,
                           confirmation=int(msg.confirmation) & 0xFF, from_external=True)

    def send(self, msg) -> None:
        typ = msg.get_type()
        if typ == "SET_ATTITUDE_TARGET":
            self.send_set_attitude_target(msg.time_boot_ms, msg.target_system, msg.target_component,
                                          msg.type_mask, msg.q, msg.body_roll_rate, msg.body_pitch_rate,
                                          msg.body_yaw_rate, msg.thrust)
        elif typ == "SET_ACTUATOR_CONTROL_TARGET":
            self._send_actuators(msg)
        elif typ == "COMMAND_LONG":
            self._command_long(msg)
        elif self._side is not None and typ in ("HEARTBEAT", "TIMESYNC", "PARAM_REQUEST_READ",
                                                "PARAM_REQUEST_LIST", "PARAM_SET", "STATUSTEXT"):
            self._side.send(msg)
        else:
            self._reject(f"unsent_{typ}")

    def _command_long(self, msg) -> None:
        cmd = int(msg.command)
        if cmd == MAV_CMD_REQUEST_MESSAGE and int(msg.param1) == MSG_HEARTBEAT:
            if self._last_status is not None:
                self._loop.call_soon(self._emit, self._heartbeat_from(self._last_status))
            return
        if cmd == MAV_CMD_REQUEST_MESSAGE and int(msg.param1) == MSG_AUTOPILOT_VERSION:
            if self._side is not None:
                self._side.send(msg)
            else:
                self._loop.call_soon(self._answer_version, msg)
            return
        if cmd == MAV_CMD_SET_MESSAGE_INTERVAL:
            res = MAV_RESULT_ACCEPTED if int(msg.param1) in DDS_STREAMS else MAV_RESULT_UNSUPPORTED
            self._loop.call_soon(self._emit, self.mav.command_ack_encode(cmd, res))
            return
        self._vehicle_command(msg)

    def _answer_version(self, msg) -> None:
        """AUTOPILOT_VERSION of the message set's PX4 (no such topic over DDS in v1.15)."""
        v = self.px4.version.lstrip("v").split(".")
        try:
            major, minor, patch = (int(x) for x in (v + ["0", "0"])[:3])
        except ValueError:
            major = minor = patch = 0
        sw = major << 24 | minor << 16 | patch << 8 | 255
        custom = b"dds"
        self._emit(self.mav.command_ack_encode(MAV_CMD_REQUEST_MESSAGE, MAV_RESULT_ACCEPTED))
        self._emit(self.mav.autopilot_version_encode(
            mavlink2.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET, sw, 0, 0, 0, list(custom.ljust(8, b"\0")),
            [0] * 8, [0] * 8, 0, 0, 0))

    def threadsafe_sender(self, link_id: int = 1) -> Callable | None:
        """A send() for another thread (the guard): the DDS writers are thread-safe."""
        def send(msg) -> bool:
            return msg.get_type() == "COMMAND_LONG" and self._vehicle_command(msg)
        return send

    def set_tlog_decimation(self, keep_every) -> None:
        if self._side is not None:
            self._side.set_tlog_decimation(keep_every)

    def flush_log(self) -> None:
        if self._side is not None:
            self._side.flush_log()

    @property
    def can_read_params(self) -> bool:
        """PX4's parameters are read over the MAVLink side link; there is none over DDS."""
        return self._side is not None

    @property
    def peer(self):
        return self.endpoint.url

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._side is not None:
            await self._side.close()
        for r in self._readers:
            try:
                r.set_listener(None)
            except Exception:
                pass
        self._readers = []
        self._writers = {}
        self._dp = None

    def __repr__(self) -> str:
        return (f"DdsLink({self.endpoint.url!r}, PX4 messages {self.px4.version} from {self.px4.root}: "
                f"{self.format_check})")


def dds_link_available() -> str | None:
    """None if CycloneDDS's Python binding imports, else why not."""
    try:
        import cyclonedds.domain  # noqa: F401
    except ImportError as exc:
        return f"no CycloneDDS Python binding (the [dds] extra: pip install 'cyclonedds==11.0.1'): {exc}"
    return None



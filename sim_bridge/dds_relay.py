"""PX4's uXRCE-DDS topics relayed to another DDS namespace, with the scenario's measurement noise
on what the companion reads: the DDS counterpart of ``sim-bridge faultlink --measurement-noise``.

    sim-bridge dds-relay --namespace relay --measurement-noise case_c [--noise-seed 7]
    companion fly --link "dds://0?namespace=relay&mavlink=udpin://0.0.0.0:14540" ...

PX4's topics (``rt/fmu/out/*``, ``rt/fmu/in/*``, as its bridge names them in the agent) and the
companion's (``rt/<namespace>/fmu/...``) are joined by this process: each topic the companion's
DDS link reads (companion.dds.link.PX4_TOPICS_READ, and the message-format response) is taken
from PX4's name and written under the companion's, vehicle_odometry and sensor_combined with
noise; each topic the link writes (PX4_TOPICS_WRITTEN, the format request) goes the other way
unchanged. The paper puts its noise on the controller's measurements, not in PX4's sensors
(docs/bridge.md, "Where the noise goes"): a relay, not the companion, because the flight stack
flies what it reads and simulates nothing. PX4's estimator then sees only the HIL sensor model.

Prints one JSON line when its readers and writers exist (``"event": "ready"``) and one at exit
(SIGINT/SIGTERM: ``"event": "summary"``, the noise added per field), as faultlink does.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
from collections import deque

import numpy as np

from companion import frames

from .faultlink import AddedNoise

#: the companion's measurement fields in PX4's DDS messages, with their scenario noise channel
#: (sim_bridge.sensors.NOISE_SCHEMA): as faultlink.NOISY_FIELDS on the MAVLink messages the DDS
#: link builds from them (vehicle_odometry → ATTITUDE and LOCAL_POSITION_NED, sensor_combined →
#: HIGHRES_IMU); the attitude's noise on its Euler angles, as ATTITUDE's
DDS_NOISY_FIELDS = {
    "VehicleOdometry": (("position_variance_m2", "position"), ("velocity_variance_m2_s2", "velocity"),
                        ("attitude_variance_rad2", "q"), ("gyro_variance_rad2_s2", "angular_velocity")),
    "SensorCombined": (("gyro_variance_rad2_s2", "gyro_rad"), ("accel_variance_m2_s4", "accelerometer_m_s2")),
}


class DdsMeasurementNoise:
    """The scenario's measurement noise on a PX4 DDS sample, in place: independent zero-mean
    Gaussian noise of the scenario's per-sample variance on each component of the fields of
    :data:`DDS_NOISY_FIELDS` (the quaternion through its roll, pitch and yaw). Pure: no clock,
    no I/O; ``noise`` is a scenario's ``noise`` section."""

    def __init__(self, noise: dict, rng: np.random.Generator):
        from .sensors import NOISE_SCHEMA

        cfg = NOISE_SCHEMA.validate(noise or {}, None, "noise.")
        self._rng = rng
        self._plan = {msg: [(f, np.sqrt(np.asarray(cfg[ch], dtype=float))) for ch, f in fields
                            if any(v > 0.0 for v in cfg[ch])]
                      for msg, fields in DDS_NOISY_FIELDS.items()}
        self._plan = {k: v for k, v in self._plan.items() if v}
        self.noised: dict[str, int] = {}
        self._added = AddedNoise()

    @property
    def active(self) -> bool:
        return bool(self._plan)

    def apply(self, msg_name: str, sample) -> None:
        plan = self._plan.get(msg_name)
        if not plan:
            return
        for field, sd in plan:
            e = sd * self._rng.standard_normal(3)
            if field == "q":
                roll, pitch, yaw = frames.quat_to_euler(sample.q)
                sample.q = list(frames.euler_to_quat(roll + e[0], pitch + e[1], yaw + e[2]))
            else:
                v = getattr(sample, field)
                setattr(sample, field, [float(v[j]) + float(e[j]) for j in range(3)])
            for j in range(3):
                self._added.add(f"{msg_name}.{field}[{j}]", float(e[j]))
        self.noised[msg_name] = self.noised.get(msg_name, 0) + 1

    def summary(self) -> dict:
        return {"noised": dict(self.noised),
                "added_variance": self._added.variances(),
                "fields": {k: [f for f, _ in v] for k, v in self._plan.items()}}


class _Delay:
    """Writes held for ``delay_s`` of the wall clock, in order, by one thread (a wire's latency:
    the link-delay margin of a loop across it)."""

    def __init__(self, delay_s: float, errors: dict[str, int]):
        self.delay_s = delay_s
        self.errors = errors
        # one delay for all, stamped under the lock: the order of arrival is the order due
        self._q: deque = deque()
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="dds-relay-delay", daemon=True)
        self._thread.start()

    def put(self, writer, sample) -> None:
        with self._cv:
            self._q.append((time.monotonic() + self.delay_s, writer, sample))
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._stop and (not self._q or self._q[0][0] > time.monotonic()):
                    self._cv.wait(None if not self._q else max(0.0, self._q[0][0] - time.monotonic()))
                if self._stop:
                    return
                _, writer, sample = self._q.popleft()
            try:
                writer.write(sample)
            except Exception as exc:        # counted; the wire goes on
                self.errors[type(exc).__name__] = self.errors.get(type(exc).__name__, 0) + 1

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(2.0)


class DdsRelay:
    """PX4's namespace ↔ ``namespace``: readers on one side, writers on the other (cyclonedds
    listeners: each sample is written out in the listener's thread as it comes, or after
    ``delay_s`` each way)."""

    def __init__(self, namespace: str, domain: int = 0, px4_namespace: str = "",
                 noise: DdsMeasurementNoise | None = None, messages=None, delay_s: float = 0.0):
        from companion.dds.link import (FORMAT_REQUEST_TOPIC, FORMAT_RESPONSE_TOPIC, PX4_TOPICS_READ,
                                        PX4_TOPICS_WRITTEN)
        from companion.dds.px4_msgs import Px4MessageSet

        if not namespace.strip("/") or namespace.strip("/") == px4_namespace.strip("/"):
            raise ValueError(f"the relay's namespace must differ from PX4's ({px4_namespace!r}), got {namespace!r}")
        self.namespace, self.px4_namespace = namespace.strip("/"), px4_namespace.strip("/")
        self.domain = domain
        self.noise = noise
        if not 0.0 <= delay_s <= 1.0:
            raise ValueError(f"the relay's delay must be in 0..1 s each way, got {delay_s:g}")
        self.delay_s = delay_s
        self.errors: dict[str, int] = {}
        self._delay = _Delay(delay_s, self.errors) if delay_s > 0.0 else None
        self.px4 = messages or Px4MessageSet()
        self.routes = ([(t, "publish", "to_companion") for t in (*PX4_TOPICS_READ, FORMAT_RESPONSE_TOPIC)]
                       + [(t, "subscribe", "to_px4") for t in (*PX4_TOPICS_WRITTEN, FORMAT_REQUEST_TOPIC)])
        self.counts: dict[str, int] = {}
        self._lock = threading.Lock()
        self._keep: list = []
        self._dp = None

    @staticmethod
    def _name(ns: str, topic: str) -> str:
        return "rt" + (f"/{ns}" if ns else "") + topic

    def start(self) -> "DdsRelay":
        from cyclonedds.core import Listener
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.internal import InvalidSample
        from cyclonedds.pub import DataWriter
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        from companion.dds.link import reader_qos, writer_qos

        self._dp = DomainParticipant(self.domain)
        for topic, direction, way in self.routes:
            _, msg = self.px4.topic_type(topic, direction)
            typ = self.px4.dds_type(msg)
            src_ns, dst_ns = ((self.px4_namespace, self.namespace) if way == "to_companion"
                              else (self.namespace, self.px4_namespace))
            writer = DataWriter(self._dp, Topic(self._dp, self._name(dst_ns, topic), typ), qos=writer_qos(16))
            noisy = self.noise is not None and way == "to_companion"

            def on_data(reader, writer=writer, msg=msg, topic=topic, noisy=noisy) -> None:
                for s in reader.take(N=64):
                    if isinstance(s, InvalidSample):
                        continue            # an instance's life-cycle event (a writer gone), no data
                    try:
                        if noisy:
                            with self._lock:          # one generator, listeners on several threads
                                self.noise.apply(msg, s)
                        if self._delay is not None:
                            self._delay.put(writer, s)
                        else:
                            writer.write(s)
                        self.counts[topic] = self.counts.get(topic, 0) + 1
                    except Exception as exc:         # a relay never dies on one bad sample
                        self.errors[type(exc).__name__] = self.errors.get(type(exc).__name__, 0) + 1

            reader = DataReader(self._dp, Topic(self._dp, self._name(src_ns, topic), typ), qos=reader_qos(16),
                                listener=Listener(on_data_available=on_data))
            self._keep += [reader, writer]
        return self

    def summary(self) -> dict:
        return {"relayed": dict(self.counts), "errors": dict(self.errors),
                "measurement_noise": self.noise.summary() if self.noise is not None else None}

    def close(self) -> None:
        if self._delay is not None:
            self._delay.close()
        self._keep.clear()
        self._dp = None


def register(subparsers) -> None:
    p = subparsers.add_parser("dds-relay", help="PX4's uXRCE-DDS topics to another namespace, with the scenario's "
                                                "measurement noise on what the companion reads",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=main)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--namespace", default="relay", help="the companion's side: its link's dds://?namespace= "
                                                        "(default relay)")
    p.add_argument("--domain", type=int, default=0, help="the DDS domain (PX4's UXRCE_DDS_DOM_ID; default 0)")
    p.add_argument("--px4-namespace", default="", help="PX4's UXRCE_DDS_NS (default none)")
    p.add_argument("--measurement-noise", metavar="SCENARIO", default=None,
                   help="put this scenario's measurement noise on vehicle_odometry and sensor_combined")
    p.add_argument("--noise-seed", type=int, default=None, help="the noise's seed (default: the scenario's)")
    p.add_argument("--delay-ms", type=float, default=0.0, metavar="MS",
                   help="hold every sample this long, each way (the round trip gains twice it; default 0)")


def main(args) -> int:
    from companion.config import ConfigError

    noise = None
    if args.measurement_noise:
        from .scenario import load_scenario

        try:
            sc = load_scenario(args.measurement_noise)
        except ConfigError as exc:
            print(f"sim-bridge dds-relay: {exc}", file=sys.stderr)
            return 2
        if args.noise_seed is not None:
            sc = sc.with_seed(args.noise_seed)
        noise = DdsMeasurementNoise(sc.noise, sc.rng("sensors"))      # as faultlink's, of the same seed
    try:
        relay = DdsRelay(args.namespace, args.domain, args.px4_namespace, noise, delay_s=args.delay_ms * 1e-3).start()
    except (ValueError, ImportError) as exc:
        print(f"sim-bridge dds-relay: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(json.dumps({"event": "ready", "namespace": relay.namespace, "px4_namespace": relay.px4_namespace,
                      "domain": relay.domain, "delay_ms_each_way": args.delay_ms,
                      "measurement_noise": noise.summary()["fields"] if noise is not None else None}), flush=True)
    stop.wait()
    print(json.dumps({"event": "summary", **relay.summary()}, default=lambda x: None if isinstance(x, float)
                     and not math.isfinite(x) else x), flush=True)
    relay.close()
    return 0

"""sim_bridge.dds_relay: the scenario's measurement noise on PX4's DDS samples (what the
companion's DDS link reads), and the relay between PX4's topic names and another namespace,
with its delay. CycloneDDS on this machine only (no PX4, no agent): the relay's own test
domain, so a PX4 session on domain 0 next to it is not heard."""

from __future__ import annotations

import math
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from companion import frames
from sim_bridge.dds_relay import DDS_NOISY_FIELDS, DdsMeasurementNoise, DdsRelay
from sim_bridge.scenario import load_scenario

TEST_DOMAIN = 57


def _odometry():
    return SimpleNamespace(position=[1.0, -2.0, -3.0], velocity=[0.5, 0.0, -0.1],
                           q=list(frames.euler_to_quat(0.1, -0.05, 1.2)), angular_velocity=[0.2, -0.1, 0.05],
                           timestamp=123)


def _imu():
    return SimpleNamespace(gyro_rad=[0.2, -0.1, 0.05], accelerometer_m_s2=[0.1, 0.2, -9.81], timestamp=7)


def test_the_noise_is_the_scenarios_variance_on_the_fields_the_companion_reads():
    sc = load_scenario("case_c")
    noise = DdsMeasurementNoise(sc.noise, np.random.default_rng(1))
    n = 20_000
    diffs = {"position": [], "angular_velocity": [], "gyro_rad": [], "velocity": [], "euler": []}
    for _ in range(n):
        o, i = _odometry(), _imu()
        noise.apply("VehicleOdometry", o)
        noise.apply("SensorCombined", i)
        diffs["position"].append(np.subtract(o.position, _odometry().position))
        diffs["velocity"].append(np.subtract(o.velocity, _odometry().velocity))
        diffs["angular_velocity"].append(np.subtract(o.angular_velocity, _odometry().angular_velocity))
        diffs["gyro_rad"].append(np.subtract(i.gyro_rad, _imu().gyro_rad))
        diffs["euler"].append(np.subtract(frames.quat_to_euler(o.q), frames.quat_to_euler(_odometry().q)))
        assert o.timestamp == 123 and i.timestamp == 7 and i.accelerometer_m_s2 == [0.1, 0.2, -9.81]
    want = {"position": sc.noise["position_variance_m2"], "velocity": sc.noise["velocity_variance_m2_s2"],
            "angular_velocity": sc.noise["gyro_variance_rad2_s2"], "gyro_rad": sc.noise["gyro_variance_rad2_s2"],
            "euler": sc.noise["attitude_variance_rad2"]}
    # the sample variance of n normal draws: relative sd sqrt(2/n) = 1 %; 5 % is 5 sd
    for k, var in want.items():
        got = np.var(np.asarray(diffs[k]), axis=0)
        for j in range(3):
            if var[j] == 0.0:
                assert got[j] < 1e-20, (k, j, got)
            else:
                assert got[j] == pytest.approx(var[j], rel=0.05), (k, j, got, var)
    s = noise.summary()
    assert s["noised"] == {"VehicleOdometry": n, "SensorCombined": n}
    assert set(s["fields"]) <= set(DDS_NOISY_FIELDS)


def test_the_same_seed_gives_the_same_noise_and_a_quiet_scenario_none():
    sc = load_scenario("case_c")
    a, b = (DdsMeasurementNoise(sc.noise, np.random.default_rng(5)) for _ in range(2))
    for _ in range(10):
        oa, ob = _odometry(), _odometry()
        a.apply("VehicleOdometry", oa)
        b.apply("VehicleOdometry", ob)
        assert oa.position == ob.position and oa.angular_velocity == ob.angular_velocity
    quiet = DdsMeasurementNoise(load_scenario("nominal").noise, np.random.default_rng(5))
    o = _odometry()
    quiet.apply("VehicleOdometry", o)
    assert not quiet.active and o.position == _odometry().position


def test_a_namespace_equal_to_px4s_or_a_bad_delay_is_refused():
    with pytest.raises(ValueError, match="must differ from PX4's"):
        DdsRelay("", TEST_DOMAIN)
    with pytest.raises(ValueError, match="0..1 s"):
        DdsRelay("relay", TEST_DOMAIN, delay_s=2.0)


def _pubsub(px4, domain, topic, direction, ns):
    from cyclonedds.core import Listener
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    from companion.dds.link import reader_qos, writer_qos

    dp = DomainParticipant(domain)
    _, msg = px4.topic_type(topic, direction)
    typ = px4.dds_type(msg)
    src, dst = ("", ns) if direction == "publish" else (ns, "")
    got, ev = [], threading.Event()

    def on_data(r):
        for s in r.take(N=16):
            got.append((time.monotonic(), s))
        ev.set()

    reader = DataReader(dp, Topic(dp, "rt" + (f"/{dst}" if dst else "") + topic, typ), qos=reader_qos(16),
                        listener=Listener(on_data_available=on_data))
    writer = DataWriter(dp, Topic(dp, "rt" + (f"/{src}" if src else "") + topic, typ), qos=writer_qos(16))
    return dp, reader, writer, got, ev, msg


@pytest.mark.parametrize("delay_s", [0.0, 0.05])
def test_the_relay_carries_both_ways_noise_to_the_companion_only_and_holds_each_way(delay_s):
    pytest.importorskip("cyclonedds")
    from companion.dds.px4_msgs import Px4MessageSet

    px4 = Px4MessageSet()
    sc = load_scenario("case_c")
    ns = f"relaytest{int(delay_s * 1000)}"
    relay = DdsRelay(ns, TEST_DOMAIN, noise=DdsMeasurementNoise(sc.noise, np.random.default_rng(3)),
                     delay_s=delay_s).start()
    try:
        out = _pubsub(px4, TEST_DOMAIN, "/fmu/out/vehicle_odometry", "publish", ns)
        cmd = _pubsub(px4, TEST_DOMAIN, "/fmu/in/vehicle_command", "subscribe", ns)
        for dp, reader, writer, got, ev, msg in (out, cmd):
            sent = []
            deadline = time.monotonic() + 10.0
            # until the relay's reader and writer have matched ours (discovery), one sample a 50 ms
            while not got and time.monotonic() < deadline:
                s = px4.make(msg, timestamp=len(sent) + 1)
                if msg == "VehicleOdometry":
                    s.position = [1.0, 2.0, -3.0]
                    s.angular_velocity = [0.1, 0.2, 0.3]
                else:
                    s.command = 400
                sent.append((time.monotonic(), s.timestamp))
                writer.write(s)
                ev.wait(0.05)
                ev.clear()
            assert got, f"nothing relayed on {msg}"
            t_got, s = got[0]
            t_sent = dict((ts, t) for t, ts in sent)[int(s.timestamp)]
            assert t_got - t_sent >= delay_s, (t_got - t_sent, delay_s)
            if msg == "VehicleOdometry":       # case_c: noise on z and on the rates
                assert s.position[:2] == pytest.approx([1.0, 2.0]) and s.position[2] != -3.0
                assert all(a != b for a, b in zip(s.angular_velocity, [0.1, 0.2, 0.3]))
            else:
                assert int(s.command) == 400
        assert relay.summary()["relayed"].keys() >= {"/fmu/out/vehicle_odometry", "/fmu/in/vehicle_command"}
        assert not relay.summary()["errors"]
    finally:
        relay.close()
    assert math.isfinite(relay.summary()["measurement_noise"]["noised"]["VehicleOdometry"])

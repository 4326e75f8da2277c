"""The uXRCE-DDS link's pieces that need no PX4: PX4's messages as DDS types, the link URL,
the torque normalisation PX4's allocator expects, the nav_state → mode map, the clock that
PX4's bridge steps. The link against real PX4: tests/test_px4_companion.py -k dds."""

from __future__ import annotations

import random
import shutil

import pytest

pytest.importorskip("cyclonedds", reason="the [dds] extra (cyclonedds) is not installed")

from companion.control.px4_loops import Px4Allocator  # noqa: E402
from companion.dds.link import ActuatorScaling, DdsLink, parse_dds_url  # noqa: E402
from companion.dds.px4_msgs import BUNDLED_DIR, Px4MessageError, Px4MessageSet  # noqa: E402
from companion.mixer import Mixer  # noqa: E402
from companion.px4_modes import mode_from_custom, nav_state_custom_mode  # noqa: E402
from companion.vehicle import load_vehicle  # noqa: E402


def test_every_bundled_message_builds_and_serialises_to_its_cdr_size():
    s = Px4MessageSet()
    names = sorted(p.stem for p in s.msg_dir.glob("*.msg"))
    assert len(names) == 213
    for name in names:
        msg = s.zero(name)
        # 4 bytes of encapsulation header, then the fields as PX4's own serialiser lays them out
        assert len(msg.serialize()) - 4 == s.cdr_size(name), name
    assert s.cdr_size("VehicleStatus") == 82 and s.cdr_size("PositionSetpointTriplet") == 268


def test_the_topic_map_and_the_errors_name_what_is_wrong(tmp_path):
    s = Px4MessageSet()
    assert s.topic_type("/fmu/out/vehicle_odometry", "publish") == ("rt/fmu/out/vehicle_odometry", "VehicleOdometry")
    assert s.topic_type("/fmu/in/vehicle_torque_setpoint", "subscribe")[1] == "VehicleTorqueSetpoint"
    with pytest.raises(Px4MessageError, match="does not publish /fmu/out/vehicle_land_detected"):
        s.topic_type("/fmu/out/vehicle_land_detected", "publish")
    with pytest.raises(Px4MessageError, match="has no field.*no_such"):
        s.make("VehicleCommand", no_such=1)
    assert s.make("VehicleCommand", command=400, param1=1.0).command == 400
    with pytest.raises(Px4MessageError, match="no such folder"):
        Px4MessageSet(tmp_path / "nope")
    bad = tmp_path / "px4"
    shutil.copytree(BUNDLED_DIR, bad)
    (bad / "msg" / "VehicleCommand.msg").write_text("uint64 timestamp\nfloat32 param1 extra\n")
    with pytest.raises(Px4MessageError, match=r"VehicleCommand.msg:2: not a field"):
        Px4MessageSet(bad).dds_type("VehicleCommand")


def test_dds_urls():
    ep = parse_dds_url("dds://3?mavlink=udpin://0.0.0.0:14540&namespace=px4_1")
    assert (ep.domain, ep.mavlink, ep.namespace, ep.px4_msgs) == (3, "udpin://0.0.0.0:14540", "px4_1", None)
    assert parse_dds_url("dds://").domain == 0
    for bad, why in (("dds://x", "not an integer"), ("dds://300", "out of range"), ("dds://?foo=1", "unknown option"),
                     ("dds://0/path", "unexpected path")):
        with pytest.raises(ValueError, match=why):
            parse_dds_url(bad)


def test_px4s_allocator_turns_the_scaled_torque_into_the_companions_motor_commands():
    """thrust_torque hands PX4's allocator ActuatorScaling.px4_torque(τ): PX4 must then give the
    motors what companion.mixer gives for τ (the companion's model of its own output), wherever
    neither saturates. A wrong scale or sign on any axis fails this."""
    vehicle = load_vehicle("f450")
    scaling = ActuatorScaling(vehicle)
    mixer = Mixer(vehicle)
    px4 = Px4Allocator(mixer)
    rng = random.Random(26)
    checked = 0
    for _ in range(400):
        thrust = rng.uniform(0.25, 0.6)
        tq = [rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)]
        ours = mixer.motor_commands(thrust, tq)
        if min(ours) <= 0.0 or max(ours) >= 1.0:
            continue
        u, pos_sat, neg_sat = px4.allocate(thrust, scaling.px4_torque(tq))
        assert not any(pos_sat) and not any(neg_sat)
        assert u == pytest.approx(ours, rel=1e-9, abs=1e-12)
        checked += 1
    assert checked > 300


def test_nav_state_is_shown_as_px4s_own_heartbeat_shows_it():
    assert mode_from_custom(nav_state_custom_mode(14)) == "OFFBOARD"
    assert mode_from_custom(nav_state_custom_mode(4)) == "AUTO_LOITER"
    assert mode_from_custom(nav_state_custom_mode(18)) == "AUTO_LAND"
    assert mode_from_custom(nav_state_custom_mode(2)) == "POSCTL"
    assert mode_from_custom(nav_state_custom_mode(29)) is None      # not one we know: never "offboard"


def test_a_step_of_px4s_dds_clock_is_taken_out(monkeypatch):
    """PX4's bridge stamps in the agent's time, then (time sync lost) in its own boot time: the
    link's vehicle clock must go on, not jump back 1.8e9 s (the flight took that for a reboot)."""
    import companion.dds.link as L

    link = DdsLink(parse_dds_url("dds://"), 1, 191, Px4MessageSet())
    now = [100.0]
    monkeypatch.setattr(L.time, "perf_counter", lambda: now[0])
    t0 = 1_798_095_000_000_000
    a = link._vehicle_us(t0)
    now[0] += 0.01
    b = link._vehicle_us(t0 + 10_000)
    assert b - a == pytest.approx(10_000)
    now[0] += 0.01
    c = link._vehicle_us(59_300_000)                  # the boot clock: a step back of 1.8e9 s
    assert c - b == pytest.approx(10_000, abs=1.0) and link.clock_jumps == 1
    now[0] += 0.01
    d = link._vehicle_us(59_310_000)
    assert d - c == pytest.approx(10_000) and link.clock_jumps == 1


def _odometry(link, t_us):
    """What _on_odometry does to the link's clock for a sample stamped ``t_us``."""
    import time as _time

    link._clock_hist.append((_time.perf_counter(), link._vehicle_us(t_us)))


def test_a_slewing_dds_clock_is_seen_against_the_local_one(monkeypatch):
    """PX4's stamps slewing after its time sync reset (13.3 ms of stamp per 10 ms: 75 Hz read
    for 100) are 0.33 off the local clock; on time they are 0, and a window's worth is needed."""
    import companion.dds.link as L

    link = DdsLink(parse_dds_url("dds://"), 1, 191, Px4MessageSet())
    now = [100.0]
    monkeypatch.setattr(L.time, "perf_counter", lambda: now[0])
    t = 1_798_095_000_000_000
    for k in range(50):
        _odometry(link, t)
        now[0] += 0.01
        t += 10_000
    assert link.clock_rate_error() is None          # half a window
    for k in range(100):
        _odometry(link, t)
        now[0] += 0.01
        t += 10_000
    assert link.clock_rate_error() == pytest.approx(0.0, abs=1e-6)
    for k in range(150):
        _odometry(link, t)
        now[0] += 0.01
        t += 13_333
    assert link.clock_rate_error() == pytest.approx(0.333, abs=0.01) and link.clock_jumps == 0


def test_the_pre_stream_waits_for_the_links_clock_and_says_so():
    """GroundPhases._link_clock_unsettled: on while off by more than CLOCK_RATE_TOLERANCE, at
    most CLOCK_SETTLE_MAX_S; a link without a clock_rate_error (MAVLink) never waits."""
    from companion.app.flight_defs import CLOCK_RATE_TOLERANCE, CLOCK_SETTLE_MAX_S
    from companion.app.flight_ground import GroundPhases

    class Link:
        err = 0.33

        def clock_rate_error(self):
            return self.err

    class F:
        _link_clock_unsettled = GroundPhases._link_clock_unsettled

        def __init__(self, link):
            self.link, self._clock_wait_said, self.events = link, False, []

        def event(self, kind, msg):
            self.events.append((kind, msg))

    f = F(Link())
    assert f._link_clock_unsettled(0.0) and f._link_clock_unsettled(1.0)
    assert len(f.events) == 1 and "33% off the local clock" in f.events[0][1]
    f.link.err = CLOCK_RATE_TOLERANCE / 2
    assert not f._link_clock_unsettled(2.0) and "settled after 2.0 s" in f.events[-1][1]
    f.link.err = 0.33
    assert f._link_clock_unsettled(3.0)
    assert not f._link_clock_unsettled(CLOCK_SETTLE_MAX_S) and f.events[-1][0] == "warning"
    g = F(object())
    assert not g._link_clock_unsettled(0.0) and g.events == []


def _torque_flight(gains: str, delay_cycles: int):
    """benchmarks/dds_torque_rate.py's flight: actuators at 100 Hz with ``delay_cycles`` of
    round trip, nominal, 20 s with take-off; (true MSE table, peak tilt deg)."""
    import dataclasses

    import numpy as np

    from companion.control.registry import make_controller
    from companion.takeoff import TakeoffSettings
    from sim_bridge.runner import delay_line, mse_table, run_closed_loop
    from sim_bridge.scenario import load_scenario

    vehicle = load_vehicle("f450")
    sc = dataclasses.replace(load_scenario("nominal").with_duration(20.0), control_rate_hz=100.0)
    log = run_closed_loop(sc, make_controller("ndi_ftsmc", vehicle, gains, "actuators"), vehicle,
                          setpoint_transform=delay_line(delay_cycles), takeoff=TakeoffSettings())
    m = mse_table(log)
    phi, theta = log["euler"][:, 0], log["euler"][:, 1]
    return m.get("true", m), float(np.nanmax(np.degrees(np.arccos(np.clip(np.cos(phi) * np.cos(theta), -1, 1)))))


def test_the_torque_loop_over_a_100_hz_link_needs_the_dds_gains():
    """docs/companion.md's table (uXRCE-DDS): the deterministic in-process flights, 10 % on the
    MSEs (float results across machines differ in the last digits; a changed law moves them far
    more), the peak tilt against the safety limit 45 deg."""
    m, tilt = _torque_flight("dds_torque", 2)
    assert m["x"] == pytest.approx(2.27e-3, rel=0.10) and m["phi"] == pytest.approx(4.42e-3, rel=0.10), m
    assert tilt < 36.5, tilt                          # measured 35.2
    m, tilt = _torque_flight("default", 1)
    assert tilt > 45.0, tilt                          # measured 49.2: the 250 Hz gains trip


def test_px4s_disarm_on_landing_is_read_as_px4s_commander_writes_it():
    """PX4 v1.15's commander writes arm_disarm_reason_t (auto_disarm_land = 6), not
    vehicle_status.msg's stale constant (7, which would read its auto_disarm_preflight): a DDS
    flight that PX4 disarmed on touchdown was taken for a takeover (CI, 2026-12-24: "PX4's
    disarm reason: safety_button")."""
    s = Px4MessageSet()
    link = DdsLink(parse_dds_url("dds://"), 1, 191, s)
    link._status_consts = s.constants("VehicleStatus")
    link._last_status = s.make("VehicleStatus", arming_state=1, latest_disarming_reason=6)
    assert link.disarmed_on_landing and link.disarm_reason == "auto_disarm_land"
    link._last_status = s.make("VehicleStatus", arming_state=1, latest_disarming_reason=4)
    assert not link.disarmed_on_landing and link.disarm_reason == "command_external"
    link._last_status = s.make("VehicleStatus", arming_state=2, latest_disarming_reason=6)
    assert not link.disarmed_on_landing                # armed again

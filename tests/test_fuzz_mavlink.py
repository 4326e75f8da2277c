"""Property-based fuzzing (hypothesis) of every MAVLink ingress: the link's parser (shared by
the companion and the bridge, UDP and serial), the companion's telemetry intake and the
bridge's message handler. Random bytes, truncated / over-long / bit-flipped frames, MAVLink 1
frames, unknown ids, other targets, and valid frames whose fields are NaN, infinite or out of
range: nothing raises, nothing stalls, every frame is either delivered or counted as
dropped with its reason, and no setpoint that should be refused is acted on.

Deterministic (``derandomize``), so CI is reproducible; ``FUZZ_EXAMPLES=N`` runs N examples
per property instead of the default (a longer, opt-in fuzz; docs/reliability.md)."""

from __future__ import annotations

import asyncio
import math
import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M

from companion.link import MavlinkLink, parse_connection

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "150"))
FUZZ = settings(max_examples=EXAMPLES, derandomize=True, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                   st.sampled_from([math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 0.0]))


def _sender(sysid=1, compid=1, v1=False) -> M.MAVLink:
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if v1:
        mav.WIRE_PROTOCOL_VERSION = "1.0"
    return mav


def _frame(msg, sysid=1, compid=1, v1=False) -> bytes:
    return msg.pack(_sender(sysid, compid, v1))


def _link(loop_holder: list) -> MavlinkLink:
    """A link object for feeding bytes straight into its parser (no socket needed)."""
    return MavlinkLink(parse_connection("udpin://127.0.0.1:9"), 191, 1, None, None, 4096, True)


def _with_link(fn):
    async def body():
        return fn(_link([]))
    return asyncio.run(body())


# ---------------------------------------------------------------------------------- parser
@FUZZ
@given(st.binary(max_size=600), st.booleans())
def test_random_bytes_never_raise_and_deliver_nothing_unaccounted(data, datagram):
    def check(link):
        got = []
        link.on_message = got.append
        n = link._feed(data, datagram=datagram)
        s = link.stats
        assert n == len(got) == s.rx_packets
        for m in got:                     # whatever random bytes decode to is a real, valid message
            assert m.get_type() != "BAD_DATA"
    _with_link(check)


def _good_frames():
    return [
        _frame(M.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)),
        _frame(M.MAVLink_attitude_message(1000, 0.1, -0.2, 0.3, 0.01, 0.02, 0.03)),
        _frame(M.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3)),
        _frame(M.MAVLink_command_long_message(191, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),
    ]


@FUZZ
@given(st.integers(0, 3), st.sampled_from(["truncate", "flip", "extend", "v1", "other_target", "unknown_id"]),
       st.integers(0, 10_000))
def test_damaged_frames_are_dropped_and_counted(which, damage, k):
    frame = bytearray(_good_frames()[which])
    if damage == "truncate":
        frame = frame[: max(1, k % len(frame))]
    elif damage == "flip":
        i = 10 + k % (len(frame) - 10)          # inside payload or CRC: the CRC must catch it
        frame[i] ^= 1 << (k % 8)
    elif damage == "extend":
        frame = frame + bytes([k % 256]) * (1 + k % 40)
    elif damage == "v1":
        frame = bytearray(_frame(M.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3), v1=True))
    elif damage == "other_target":
        frame = bytearray(_frame(M.MAVLink_command_long_message(77, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)))
    elif damage == "unknown_id":
        frame[7:10] = (50000 + k % 1000).to_bytes(3, "little")     # a message id nobody defines

    def check(link):
        got = []
        link.on_message = got.append
        link._feed(bytes(frame), datagram=True)
        s = link.stats
        if damage == "truncate":
            assert got == [] and s.rx_parse_errors >= 1
        elif damage == "flip":
            assert got == [] and s.rx_bad_crc == 1          # a CRC catches every single-bit error
        elif damage == "unknown_id":
            assert got == [] and s.rx_unknown_msgid + s.rx_bad_crc == 1
        elif damage == "other_target":
            assert got == [] and s.rx_dropped_other_target == 1
        elif damage == "extend":
            assert len(got) == 1                            # the frame; the trailing bytes are not a frame
        elif damage == "v1":
            assert [m.get_type() for m in got] == ["HEARTBEAT"]   # PX4 accepts MAVLink 1 frames too
        # the link goes on working: a good frame after the damage is delivered
        got.clear()
        link._feed(_good_frames()[1], datagram=True)
        assert [m.get_type() for m in got] == ["ATTITUDE"]
    _with_link(check)


@FUZZ
@given(st.lists(st.binary(min_size=1, max_size=64), max_size=20))
def test_a_serial_stream_resynchronises_after_garbage(chunks):
    """Serial: bytes arrive in arbitrary pieces with garbage between frames; every good frame
    after the garbage is still found (the parser resynchronises on the next start byte)."""
    good = b"".join(_good_frames()[1] for _ in range(3))

    def check(link):
        got = []
        link.on_message = got.append
        for c in chunks:
            link._feed(c.replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x00"))   # garbage without start bytes
        link._feed(good)
        assert [m.get_type() for m in got if m.get_type() == "ATTITUDE"] == ["ATTITUDE"] * 3
    _with_link(check)


# ------------------------------------------------------------------ companion telemetry intake
@FUZZ
@given(floats, floats, floats, floats, floats, floats, st.integers(0, 2**32 - 1))
def test_companion_telemetry_refuses_non_finite_samples(a, b, c, d, e, f, t_ms):
    from companion.app.telemetry import Telemetry

    tel = Telemetry(target_system=1)
    for msg in (M.MAVLink_attitude_message(t_ms, a, b, c, d, e, f),
                M.MAVLink_local_position_ned_message(t_ms, a, b, c, d, e, f),
                M.MAVLink_highres_imu_message(t_ms * 1000, a, b, c, d, e, f, 0, 0, 0, 0, 0, 0, 0, 0)):
        mav = _sender()
        msg.pack(mav)
        msg._header.srcSystem = 1
        before = {k: getattr(tel, k).value for k in ("attitude", "position", "imu")}
        tel.handle(msg, 1.0)
        vals = (a, b, c, d, e, f)
        finite = all(math.isfinite(float(v)) for v in vals)
        for k in ("attitude", "position", "imu"):
            v = getattr(tel, k).value
            if v is not None:
                assert all(math.isfinite(x) for x in v), (k, v)      # never a non-finite sample kept
        if not finite:
            assert {k: getattr(tel, k).value for k in before} == before or any(
                k.startswith("nonfinite") for k in tel.rejected)


# ---------------------------------------------------------------------- the bridge's handler
@pytest.fixture(scope="module")
def bridge_px4():
    from companion.vehicle import load_vehicle
    from sim_bridge.bridge.autopilot import EmulatedPx4
    from sim_bridge.params import ParamStore, px4_definitions
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulation import SimulatedVehicle

    def make():
        sc = load_scenario("hover")
        v = load_vehicle(sc.vehicle)
        ap = EmulatedPx4(SimulatedVehicle(sc, v), ParamStore(px4_definitions(v)))
        ap.add_link("onboard")
        return ap
    return make


@FUZZ
@given(st.lists(floats, min_size=4, max_size=4), floats, floats, floats, floats,
       st.integers(0, 255), st.integers(0, 255), st.integers(0, 255))
def test_bridge_refuses_non_finite_or_unusable_attitude_setpoints(bridge_px4, q, p, qr, r, thrust, mask, tsys, tcomp):
    ap = bridge_px4()
    msg = M.MAVLink_set_attitude_target_message(1000, tsys, tcomp, mask, q, p, qr, r, thrust)
    msg.pack(_sender(255, 190))
    before = ap.ob_setpoint
    ap.handle(0, msg)
    from companion.app.setpoints import setpoint_is_finite

    if tsys not in (0, 1):
        assert ap.ob_setpoint is before                    # not meant for it: not taken
    if ap.ob_setpoint is not before:
        assert setpoint_is_finite(ap.ob_setpoint)          # whatever it took is flyable
    else:
        assert ap.counters.setpoints_accepted == 0
    ap.tick()                                               # and the vehicle goes on


@FUZZ
@given(st.integers(0, 65535), st.lists(floats, min_size=7, max_size=7), st.integers(0, 255))
def test_bridge_commands_with_any_parameters_get_an_answer_or_are_ignored(bridge_px4, cmd, params, tsys):
    ap = bridge_px4()
    sent = []
    ap.emit = lambda link, m: sent.append(m)
    msg = M.MAVLink_command_long_message(tsys, 1, cmd, 0, *params)
    msg.pack(_sender(255, 190))
    ap.handle(0, msg)
    acks = [m for m in sent if m.get_type() == "COMMAND_ACK"]
    if tsys in (0, 1):
        assert len(acks) == 1 and acks[0].command == cmd      # every command addressed to it is answered
    else:
        assert not acks
    if not all(math.isfinite(x) for x in params) and cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
        assert not ap.armed or math.isfinite(params[0])
    ap.tick()

"""The control loop's SET_ATTITUDE_TARGET packer (companion.link.pack_set_attitude_target and
MavlinkLink.send_set_attitude_target) makes pymavlink's frames to the byte: unsigned and
signed, every sequence number, a payload with trailing zeros, every setpoint kind."""

from __future__ import annotations

import asyncio
import random
import socket

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from companion.app.setpoints import encode_setpoint, send_setpoint
from companion.link import MavlinkLink, pack_set_attitude_target
from companion.messages import ActuatorTarget, AttitudeTarget, RatesTarget

KEY = bytes(range(32))


def _mav(signed: bool, seq: int = 0, timestamp: int = 123_456_789, link_id: int = 0) -> mavlink2.MAVLink:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    mav.seq = seq
    if signed:
        mav.signing.secret_key = KEY
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = timestamp
    return mav


def _args(rng: random.Random):
    q = tuple(rng.uniform(-1.0, 1.0) for _ in range(4))
    return (rng.randrange(0, 2 ** 32), rng.randrange(0, 256), rng.randrange(0, 256), rng.choice((7, 3, 128, 1, 255)),
            q, rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(0, 1))


@pytest.mark.parametrize("signed", [False, True])
def test_packed_frames_are_pymavlinks_to_the_byte(signed):
    rng = random.Random(7)
    ref, fast = _mav(signed, link_id=3), _mav(signed, link_id=3)
    for i in range(600):                   # every sequence number, twice
        a = _args(rng)
        want = ref.set_attitude_target_encode(*a).pack(ref)
        got = pack_set_attitude_target(fast, *a)
        assert got == want, i
        ref.seq = fast.seq = (ref.seq + 1) % 256
        assert fast.signing.timestamp == ref.signing.timestamp
    # what a receiver makes of it: the same message, the signature checked
    rx = mavlink2.MAVLink(None)
    if signed:
        rx.signing.secret_key = KEY
    m = rx.parse_char(got)
    assert m.get_type() == "SET_ATTITUDE_TARGET" and m.thrust == pytest.approx(a[-1], rel=1e-6)


@pytest.mark.parametrize("signed", [False, True])
def test_trailing_zero_payload_bytes_are_dropped_as_pymavlink_does(signed):
    # type_mask, target ids and thrust all zero: MAVLink 2 strips the payload's zero tail
    for args in ((0, 0, 0, 0, (0.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, 0.0),
                 (5, 0, 0, 0, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, 0.0),
                 (5, 1, 0, 0, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, 0.5)):
        ref, fast = _mav(signed), _mav(signed)
        assert pack_set_attitude_target(fast, *args) == ref.set_attitude_target_encode(*args).pack(ref)


def test_setpoints_sent_through_the_link_are_the_encoders_frames():
    """send_setpoint on a MavlinkLink (unsigned, then signed) against encode_setpoint + pack on
    a pymavlink object in the same state: same bytes, consecutive sequence numbers."""
    sps = [AttitudeTarget((0.9, 0.1, -0.2, 0.3), 0.45), AttitudeTarget((1.0, 0.0, 0.0, 0.0), 1.3, 0.2),
           RatesTarget((0.1, -0.2, 0.3), -0.1), ActuatorTarget((0.1, -2.0, 0.0), 0.4)]

    async def run(key):
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(2.0)
        link = await MavlinkLink.open(f"udpout://127.0.0.1:{rx.getsockname()[1]}", source_system=1,
                                      source_component=191, signing_key=key)
        try:
            frames = []
            for i, sp in enumerate(sps * 3):
                ref = _mav(key is not None, seq=link.mav.seq, timestamp=0)
                if key is not None:
                    # the link moves the signing clock to "now" first; the reference starts there
                    link.mav.signing.timestamp = ref.signing.timestamp = link._signing_now() + 10_000_000
                want = encode_setpoint(ref, sp, 1000 + i, 1, 1).pack(ref)
                send_setpoint(link, sp, 1000 + i, 1, 1)
                got = rx.recv(300)
                assert got == want, (i, sp)
                frames.append(got)
            assert [f[4] for f in frames] == list(range(len(frames)))
            assert link.stats.tx_packets == len(frames) and link.mav.total_packets_sent == len(frames)
        finally:
            await link.close()
            rx.close()

    asyncio.run(run(None))
    asyncio.run(run(KEY))


def test_a_value_float32_cannot_hold_fails_as_pymavlink_does():
    mav = _mav(False)
    args = (0, 1, 1, 7, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 1e300, 0.5)
    with pytest.raises(OverflowError):
        mav.set_attitude_target_encode(*args).pack(mav)
    with pytest.raises(OverflowError):
        pack_set_attitude_target(mav, *args)


@pytest.mark.parametrize("signed", [False, True])
def test_pack_setpoint_is_encode_setpoint_packed(signed):
    from companion.app.setpoints import idle_setpoint, pack_setpoint

    sps = [AttitudeTarget((0.9, 0.1, -0.2, 0.3), 0.45), AttitudeTarget((1.0, 0.0, 0.0, 0.0), -1.0, 0.2),
           RatesTarget((0.1, -0.2, 0.3), 2.0), RatesTarget((0.0, 0.0, 0.0), 0.0), ActuatorTarget((0.1, -2.0, 0.0), 0.4),
           idle_setpoint("attitude", 0.3), idle_setpoint("rates")]
    ref, fast = _mav(signed), _mav(signed)
    for i, sp in enumerate(sps):
        assert pack_setpoint(fast, sp, 2 ** 32 + i, 1, 1) == encode_setpoint(ref, sp, 2 ** 32 + i, 1, 1).pack(ref)

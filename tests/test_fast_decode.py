"""The hot path's decode (companion.link.parse_frames) against pymavlink's parser: the same byte
streams through a link that decodes HOT_MESSAGES itself and through one that leaves every byte
to pymavlink give the same messages (every attribute, to the bit: NaN, inf, -0.0), the same
link counters, the same parser and signing state. And as the flight's link delivers them
(MavlinkLink.set_telemetry_handler: ATTITUDE, HIGHRES_IMU, LOCAL_POSITION_NED as TelemetryFrame
into Telemetry.handle_frame, no message object): the same Telemetry state, to the bit, as
pymavlink's messages through Telemetry.handle, and each TelemetryFrame's message() is
pymavlink's message.

The streams mix valid frames of the hot messages (random values, MAVLink 2's truncated
payloads, longer payloads of a newer dialect) with other messages, bad CRCs, a wrong
CRC_EXTRA, unknown incompatibility flags, MAVLink 1 frames, unknown ids, garbage, cut frames,
frames from other systems and, on a signed link, good, forged, replayed and unsigned frames;
as UDP datagrams and as a serial stream cut at random places.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import random
import struct

import pytest
from pymavlink.dialects.v20 import common as M

import companion.link as link_mod
from companion.app.telemetry import FRAME_MESSAGES, Sample, Telemetry
from companion.link import HOT_MESSAGES, MavlinkLink, TelemetryFrame, parse_frames

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
_SPECIAL = (math.nan, math.inf, -math.inf, -0.0, 0.0, 3.4028234663852886e38, 1.401298464324817e-45, 1e-3)


def _pymavlink_only(mav, data, raw=()):
    return mav.parse_buffer(data) or []


@contextlib.contextmanager
def _reference():
    """The link's receive path with pymavlink's parser for every byte (as before the fast path)."""
    fast = link_mod.parse_frames
    link_mod.parse_frames = _pymavlink_only
    try:
        yield
    finally:
        link_mod.parse_frames = fast


@contextlib.contextmanager
def _count_fast(box: list):
    """Count the frames the fast path decoded (so the comparison is not of pymavlink with itself)."""
    inner = link_mod._decode_hot

    def counted(*a):
        m = inner(*a)
        if m is not None:
            box.append((m.get_type(), m.signed if type(m) is TelemetryFrame else m.get_signed()))
        return m
    link_mod._decode_hot = counted
    try:
        yield
    finally:
        link_mod._decode_hot = inner


def _bits(v):
    if isinstance(v, float):
        return struct.pack("<d", v)
    if isinstance(v, (bytearray, bytes)):
        return bytes(v)
    if isinstance(v, (list, tuple)):
        return (type(v).__name__, tuple(_bits(x) for x in v))
    if isinstance(v, dict):
        return ("dict", tuple((k, _bits(x)) for k, x in v.items()))
    if isinstance(v, M.MAVLink_message):
        return _message(v)
    return v


def _telemetry(t: Telemetry) -> dict:
    """A Telemetry's whole state, every float to the bit."""
    return {k: {kk: _bits(vv) for kk, vv in vars(v).items()} if isinstance(v, Sample) else _bits(v)
            for k, v in vars(t).items()}


def _message(m) -> dict:
    d = {k: _bits(v) for k, v in vars(m).items() if k != "_header"}
    d["_class"] = type(m).__name__
    if "_header" in vars(m):
        d["_header"] = dict(vars(m._header))
    return d


def _state(link: MavlinkLink) -> dict:
    mav, s = link.mav, link.mav.signing
    return {"stats": link.stats.as_dict(), "peer": link.peer, "buffer": bytes(mav.buf[mav.buf_index:]),
            "expected_length": mav.expected_length, "packets": mav.total_packets_received,
            "bytes": mav.total_bytes_received, "errors": mav.total_receive_errors,
            "sign": (s.timestamp, dict(s.stream_timestamps), s.sig_count, s.goodsig_count, s.badsig_count,
                     s.unsigned_count, s.reject_count)}


def _float(rng: random.Random) -> float:
    r = rng.random()
    if r < 0.25:
        return rng.choice(_SPECIAL)
    if r < 0.35:
        return 0.0
    return rng.gauss(0.0, 10.0 ** rng.randint(-3, 4))


_INT_RANGE = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
              "uint32_t": (0, 2 ** 32 - 1), "int32_t": (-2 ** 31, 2 ** 31 - 1), "uint64_t": (0, 2 ** 64 - 1),
              "int64_t": (-2 ** 63, 2 ** 63 - 1)}


def _hot_message(rng: random.Random, name: str):
    """One of HOT_MESSAGES with random fields (arrays too); often trailing fields zero, so that
    MAVLink 2 strips the payload's end, sometimes all of them."""
    cls = M.mavlink_map[getattr(M, "MAVLINK_MSG_ID_" + name)]
    zero_from = len(cls.fieldnames) - rng.randint(1, len(cls.fieldnames)) if rng.random() < 0.4 else None

    def one(ftype, zero):
        if ftype == "float":
            return 0.0 if zero else _float(rng)
        lo, hi = _INT_RANGE[ftype]
        return 0 if zero else rng.choice((0, lo, hi, rng.randint(lo, hi)))
    array_len = dict(zip(cls.ordered_fieldnames, cls.array_lengths))      # (in wire order)
    vals = []
    for k, (name_, ftype) in enumerate(zip(cls.fieldnames, cls.fieldtypes)):
        zero = zero_from is not None and k >= zero_from
        n = array_len[name_]
        vals.append([one(ftype, zero) for _ in range(n)] if n else one(ftype, zero))
    return cls(*vals)


def _other_message(rng: random.Random, tx: M.MAVLink):
    k = rng.randrange(8)
    if k == 0:
        return tx.heartbeat_encode(2, 12, rng.choice((0, 129)), 6 << 16, 4)
    if k == 1:
        return tx.sys_status_encode(1, 1, 1, 500, rng.choice((0, 12000, 65535)), -1, 80, 0, 0, 0, 0, 0, 0)
    if k == 2:
        return tx.statustext_encode(6, b"hello " + bytes([65 + rng.randrange(26)]) * rng.randrange(20))
    if k == 3:
        return tx.command_ack_encode(rng.randrange(600), rng.randrange(5), 0, 0, rng.choice((0, 1, 7)), 0)
    if k == 4:
        return tx.timesync_encode(rng.getrandbits(63), rng.getrandbits(63))
    if k == 5:
        return tx.servo_output_raw_encode(rng.getrandbits(32), 0, *[rng.randrange(2000) for _ in range(8)])
    if k == 6:
        return tx.param_value_encode(b"MC_ROLL_P", _float(rng), 9, 900, rng.randrange(900))
    return tx.set_attitude_target_encode(1, rng.choice((1, 7)), 1, 7, [1.0, 0.0, 0.0, 0.0], 0.1, 0.2, 0.3, 0.5)


# a fixed signing time (10 µs since 2015-01-01: 2026-12-24 00:00 UTC) for the random streams
SIGNING_T0 = (1798070400 - 1420070400) * 100_000


def _recrc(frame: bytearray, crc_extra: int) -> bytearray:
    """A MAVLink 2 frame's CRC recomputed (over header and payload, then ``crc_extra``)."""
    plen = frame[1]
    crc = M.x25crc(bytes(frame[1:10 + plen]) + bytes((crc_extra,))).crc
    frame[10 + plen:12 + plen] = crc.to_bytes(2, "little")
    return frame


def _frames(rng: random.Random, count: int, signed_link: bool) -> list[bytes]:
    """``count`` frames (or runs of bytes) from two systems, mostly valid hot frames."""
    txs = {}
    for src in (1, 2):
        for key in (KEY, OTHER_KEY, None):
            tx = M.MAVLink(None, srcSystem=src, srcComponent=rng.choice((1, 191)))
            tx.seq = rng.randrange(256)
            if key is not None:
                tx.signing.secret_key = key
                tx.signing.sign_outgoing = True
                tx.signing.link_id = rng.randrange(3)
                tx.signing.timestamp = SIGNING_T0 + rng.randrange(1000)
            txs[src, key] = tx
    good_key = KEY if signed_link else None
    out: list[bytes] = []
    for _ in range(count):
        src = 1 if rng.random() < 0.85 else 2
        key = good_key if rng.random() < 0.8 else rng.choice((KEY, OTHER_KEY, None))
        tx = txs[src, key]
        r = rng.random()
        if r < 0.6:
            msg = _hot_message(rng, rng.choice(HOT_MESSAGES))
        else:
            msg = _other_message(rng, tx)
        frame = bytearray(msg.pack(tx))
        tx.seq = (tx.seq + 1) % 256
        crc_extra = msg.crc_extra
        c = rng.random()
        if c < 0.04:
            frame[rng.randrange(len(frame))] ^= 1 << rng.randrange(8)      # anywhere: also the header
        elif c < 0.07 and frame[2] == 0:
            _recrc(frame, crc_extra ^ 0x5A)                                 # the wrong CRC_EXTRA
        elif c < 0.09 and frame[2] == 0:
            frame[2] = rng.choice((2, 4, 0x80))                             # an unknown incompat flag
            _recrc(frame, crc_extra)
        elif c < 0.11 and frame[2] == 0:
            extra = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))   # a newer dialect's fields
            plen = frame[1]
            frame = frame[:10 + plen] + extra + b"\0\0"
            frame[1] = plen + len(extra)
            _recrc(frame, crc_extra)
        elif c < 0.13 and msg.id < 256:
            frame = bytearray(msg.pack(M.MAVLink(None, srcSystem=src, srcComponent=1), force_mavlink1=True))
        elif c < 0.15:
            frame = bytearray(bytes(rng.randrange(256) for _ in range(rng.randint(1, 40))))   # garbage
        elif c < 0.16 and frame[2] == 0:
            frame[7:10] = (60000 + rng.randrange(100)).to_bytes(3, "little")     # an id not in the dialect
            _recrc(frame, 0)
        elif c < 0.18 and out and out[-1][:1] == b"\xfd" and out[-1][2] & 1:
            frame = bytearray(out[-1])                                       # the same signed frame again
        out.append(bytes(frame))
    return out


async def _pair(signing_key):
    fast = await MavlinkLink.open("udpin://127.0.0.1:0", source_system=1, source_component=191,
                                  signing_key=signing_key)
    ref = await MavlinkLink.open("udpin://127.0.0.1:0", source_system=1, source_component=191,
                                 signing_key=signing_key)
    # the same signing clock for both (the fresh-stream rule compares with it), and the frames'
    # (a wall-clock one made the signed frames' bytes, so where a corrupted frame's resync found
    # a start byte, differ from run to run: 200 decodes once where 201-260 were usual)
    ref.mav.signing.timestamp = fast.mav.signing.timestamp = SIGNING_T0
    return fast, ref


def _run(signing_key, chunks, datagram: bool, telemetry_target: int | None = None) -> list[str]:
    """Feed ``chunks`` to both links; compare after each; return the fast path's decodes. With
    ``telemetry_target`` (Telemetry's target_system), each link feeds a Telemetry as the flight
    does: the fast one FRAME_MESSAGES as TelemetryFrame (handle_frame), the reference one
    pymavlink's messages (handle); the Telemetry states are compared too."""
    async def main():
        fast, ref = await _pair(signing_key)
        got_fast, got_ref, decoded = [], [], []
        fast.on_message, ref.on_message = got_fast.append, got_ref.append
        tf = tr = None
        now, n_frames = [0.0], [0]
        if telemetry_target is not None:
            tf, tr = Telemetry(telemetry_target), Telemetry(telemetry_target)

            def on_frame(f):
                assert type(f) is TelemetryFrame
                n_frames[0] += 1
                tf.handle_frame(f, now[0])
                got_fast.append(f.message())      # the message it is: compared with pymavlink's
            fast.set_telemetry_handler(on_frame, FRAME_MESSAGES)
            fast.on_message = lambda m: (tf.handle(m, now[0]), got_fast.append(m))
            ref.on_message = lambda m: (tr.handle(m, now[0]), got_ref.append(m))
        addr = ("127.0.0.1", 9) if datagram else None
        try:
            for k, chunk in enumerate(chunks):
                now[0] = 0.001 * k
                with _count_fast(decoded):
                    fast._feed(chunk, datagram=datagram, addr=addr)
                with _reference():
                    ref._feed(chunk, datagram=datagram, addr=addr)
                assert [_message(m) for m in got_fast] == [_message(m) for m in got_ref], f"chunk {k}: {chunk.hex()}"
                assert _state(fast) == _state(ref), f"chunk {k}: {chunk.hex()}"
                if tf is not None:
                    assert _telemetry(tf) == _telemetry(tr), f"chunk {k}: {chunk.hex()}"
                got_fast.clear()
                got_ref.clear()
        finally:
            await fast.close()
            await ref.close()
        if tf is not None:
            # not a comparison of empty states: many frames, samples taken from each stream and
            # refused (the random vehicle times are mostly older than the last: stale)
            assert n_frames[0] > 100, n_frames
            assert tf.attitude.count and tf.imu.count and tf.position.count
            assert {k.split("_")[0] for k in tf.rejected} >= {"nonfinite", "stale"}, tf.rejected
        return decoded
    return asyncio.run(main())


def _datagrams(rng, frames):
    out, i = [], 0
    while i < len(frames):
        k = rng.randint(1, 5)
        d = b"".join(frames[i:i + k])
        if rng.random() < 0.05:
            d = d[:rng.randrange(1, len(d))]        # a datagram cut short: its last frame is truncated
        out.append(d)
        i += k
    return out


def _serial_reads(rng, frames):
    stream = b"".join(frames)
    out, i = [], 0
    while i < len(stream):
        k = rng.choice((1, 2, 3, 11, 12, 13, rng.randint(1, 300)))
        out.append(stream[i:i + k])
        i += k
    return out


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
@pytest.mark.parametrize("datagram", [True, False], ids=["udp", "serial"])
def test_the_fast_path_is_pymavlinks_parser_on_random_streams(seed, signed, datagram):
    rng = random.Random(1000 * seed + 10 * signed + datagram)
    frames = _frames(rng, 600, signed)
    chunks = _datagrams(rng, frames) if datagram else _serial_reads(rng, frames)
    decoded = _run(KEY if signed else None, chunks, datagram)
    # the comparison is of the fast path with pymavlink: most valid hot frames took it
    assert len(decoded) > 200, len(decoded)
    assert {t for t, _ in decoded} == set(HOT_MESSAGES)
    assert all(sig for _, sig in decoded) if signed else not any(sig for _, sig in decoded)


@pytest.mark.parametrize("seed", range(2))
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
@pytest.mark.parametrize("datagram", [True, False], ids=["udp", "serial"])
def test_telemetry_from_frames_is_telemetry_from_pymavlinks_messages(seed, signed, datagram):
    rng = random.Random(2000 + 1000 * seed + 10 * signed + datagram)
    frames = _frames(rng, 600, signed)
    chunks = _datagrams(rng, frames) if datagram else _serial_reads(rng, frames)
    # Telemetry(1) refuses system 2's samples; Telemetry(0) takes the first autopilot heard
    decoded = _run(KEY if signed else None, chunks, datagram, telemetry_target=seed % 2)
    assert sum(1 for t, _ in decoded if t in FRAME_MESSAGES) > 100, len(decoded)


def test_a_telemetry_handler_taken_away_mid_read_gets_messages_again():
    """A handler that turns the frames off (the mission set-up's tap does) gets the rest of the
    same read as messages, in order."""
    async def main():
        link = await MavlinkLink.open("udpin://127.0.0.1:0", source_system=1, source_component=191)
        tx = M.MAVLink(None, srcSystem=1, srcComponent=1)
        data = b"".join(tx.attitude_encode(k, 0.1 * k, 0, 0, 0, 0, 0).pack(tx) for k in range(1, 4))
        got = []

        def on_frame(f):
            got.append(("frame", f.values[0]))
            link.set_telemetry_handler(None)
        link.on_message = lambda m: got.append(("message", m.time_boot_ms))
        link.set_telemetry_handler(on_frame, ["ATTITUDE"])
        try:
            assert link._feed(data, datagram=True, addr=("127.0.0.1", 9)) == 3
        finally:
            await link.close()
        assert got == [("frame", 1), ("message", 2), ("message", 3)]
        assert link.stats.rx_packets == 3
    asyncio.run(main())


def test_a_truncated_payload_is_zero_extended_and_a_longer_one_cut():
    tx = M.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = tx.highres_imu_encode(5, 1.0, 2.0, 3.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(tx)
    assert frame[1] == 20                  # time_usec and three floats: the rest stripped
    rx = M.MAVLink(None)
    rx.robust_parsing = True
    (m,) = parse_frames(rx, frame)
    assert (m.time_usec, m.xacc, m.yacc, m.zacc, m.xgyro, m.fields_updated, m.id) == (5, 1.0, 2.0, 3.0, 0.0, 0, 0)
    longer = bytearray(frame[:-2] + b"\x07\x07" + b"\0\0")
    longer[1] += 2
    (m2,) = parse_frames(rx, bytes(_recrc(longer, m.crc_extra)))
    assert (m2.time_usec, m2.zacc, m2.id) == (5, 3.0, 0) and m2.get_type() == "HIGHRES_IMU"


def test_a_frame_cut_across_reads_is_decoded_once_and_nothing_is_lost():
    tx = M.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [tx.attitude_encode(k, 0.1 * k, 0, 0, 0, 0, 0).pack(tx) for k in range(1, 6)]
    stream = b"".join(frames)
    for cut in range(1, len(stream)):
        rx = M.MAVLink(None)
        rx.robust_parsing = True
        got = parse_frames(rx, stream[:cut]) + parse_frames(rx, stream[cut:])
        assert [m.time_boot_ms for m in got] == [1, 2, 3, 4, 5], cut
        assert rx.buf_len() == 0 and rx.total_bytes_received == len(stream)


def test_the_fast_decoder_refuses_messages_with_strings():
    """pymavlink strips a string's trailing NULs: not done here, so such a message is refused at import."""
    with pytest.raises(ValueError, match="no strings"):
        link_mod._HotMessage("STATUSTEXT")

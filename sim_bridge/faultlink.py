"""``sim-bridge faultlink``: a link that misbehaves on purpose, between a companion and a vehicle.

It relays raw bytes (not MAVLink messages: corruption must reach the parser) between two
endpoints, UDP or serial (pty pairs), and on the way drops, delays, jitters, duplicates,
reorders and corrupts them, cuts the link for outages, and on serial enforces the line's
byte budget (a 921600-baud UART carries 92 160 B/s at 8N1; PX4 itself limits a TELEM port's
MAVLink stream to about half the baud rate) with a bounded transmit buffer that overflows as
a UART FIFO does. Everything random is seeded, so a faulty flight can be flown again.

    sim-bridge faultlink --vehicle udpin://127.0.0.1:14540 --companion udpout://127.0.0.1:14640 \\
        --loss 0.05 --delay-ms 20 --jitter-ms 5 --seed 1
    sim-bridge faultlink --vehicle pty:// --companion pty:// --baud 921600 --corrupt 1e-4

The bridge sends to ``--vehicle`` (udpin: the relay learns its address from what it sends),
the companion listens where ``--companion`` points (udpout). With ``pty://`` on both sides
the relay opens two pseudo-terminal pairs and prints their slave names (the bridge opens
one as ``serial:///dev/pts/N``, the companion the other). The faults apply both ways, or
one way with ``--direction down`` (vehicle → companion) / ``up``.

:class:`FaultModel` is the synchronous core (bytes in at time t → deliveries); the asyncio
shell only moves bytes. Its counters say what it did to each direction.
"""

from __future__ import annotations

import asyncio
import heapq
import json
import math
import os
import signal
import sys
from dataclasses import asdict, dataclass, field

import numpy as np

UART_BITS_PER_BYTE = 10          # 8N1: start + 8 data + stop


@dataclass(frozen=True)
class FaultSpec:
    loss: float = 0.0                   # probability a chunk (datagram / serial read) is dropped
    delay_s: float = 0.0                # fixed one-way delay
    jitter_s: float = 0.0               # extra delay, uniform in [0, jitter]
    duplicate: float = 0.0              # probability a chunk is delivered twice
    reorder: float = 0.0                # probability a chunk is held back so the next overtakes it
    reorder_hold_s: float = 0.005
    corrupt_per_byte: float = 0.0       # probability each byte gets one bit flipped
    outages: tuple[tuple[float, float], ...] = ()   # (start, end) link time [s]: nothing passes
    baud: int | None = None             # serial line rate; None = no byte budget (UDP)
    tx_buffer_bytes: int = 4096         # what the sender's UART buffer holds before it drops

    def check(self) -> "FaultSpec":
        for name in ("loss", "duplicate", "reorder", "corrupt_per_byte"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"--{name.replace('_', '-')} must be a probability in [0, 1], got {v}")
        for name in ("delay_s", "jitter_s", "reorder_hold_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 60.0):
                raise ValueError(f"{name} must be in [0, 60] s, got {v}")
        for a, b in self.outages:
            if not (math.isfinite(a) and math.isfinite(b) and 0.0 <= a < b):
                raise ValueError(f"an outage must be START:END seconds with 0 <= START < END, got {a}:{b}")
        if self.baud is not None and not 300 <= self.baud <= 20_000_000:
            raise ValueError(f"--baud must be in 300..20000000, got {self.baud}")
        if not 64 <= self.tx_buffer_bytes <= 1 << 24:
            raise ValueError(f"--tx-buffer must be in 64..16777216 bytes, got {self.tx_buffer_bytes}")
        return self


@dataclass
class FaultCounters:
    chunks_in: int = 0
    bytes_in: int = 0
    dropped_loss: int = 0
    dropped_outage: int = 0
    dropped_overflow_bytes: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted_bytes: int = 0
    delivered: int = 0
    bytes_out: int = 0


@dataclass
class FaultModel:
    """One direction of the link: ``send(t, data)`` → the (time, bytes) deliveries it causes,
    in time order through ``due(t)``. Pure: no clock, no I/O."""
    spec: FaultSpec
    rng: np.random.Generator
    counters: FaultCounters = field(default_factory=FaultCounters)

    def __post_init__(self):
        self.spec.check()
        self._queue: list[tuple[float, int, bytes]] = []
        self._seq = 0
        self._line_free_at = 0.0     # when the serial line has sent what it holds
        self._held: tuple[float, bytes] | None = None
        #: link time of the latest chunk in (the spec may be swapped while relaying: a test
        #: switches a fault on at a moment of the flight)
        self.now_s = 0.0

    def _in_outage(self, t: float) -> bool:
        return any(a <= t < b for a, b in self.spec.outages)

    def _push(self, t: float, data: bytes) -> None:
        self._seq += 1
        heapq.heappush(self._queue, (t, self._seq, data))

    def _corrupt(self, data: bytes) -> bytes:
        p = self.spec.corrupt_per_byte
        if p <= 0.0 or not data:
            return data
        hits = np.flatnonzero(self.rng.random(len(data)) < p)
        if hits.size == 0:
            return data
        b = bytearray(data)
        for i in hits:
            b[i] ^= 1 << int(self.rng.integers(0, 8))
        self.counters.corrupted_bytes += int(hits.size)
        return bytes(b)

    def _line(self, t: float, data: bytes) -> float | None:
        """Serial: when the last byte of ``data`` is out; None if the buffer overflows."""
        if self.spec.baud is None:
            return t
        byte_s = UART_BITS_PER_BYTE / self.spec.baud
        backlog = max(0.0, self._line_free_at - t) / byte_s
        room = self.spec.tx_buffer_bytes - backlog
        if room < len(data):
            self.counters.dropped_overflow_bytes += len(data)
            return None
        start = max(t, self._line_free_at)
        self._line_free_at = start + len(data) * byte_s
        return self._line_free_at

    def send(self, t: float, data: bytes) -> None:
        s, c = self.spec, self.counters
        self.now_s = t
        c.chunks_in += 1
        c.bytes_in += len(data)
        if self._in_outage(t):
            c.dropped_outage += 1
            return
        if s.loss and self.rng.random() < s.loss:
            c.dropped_loss += 1
            return
        out_t = self._line(t, data)
        if out_t is None:
            return
        data = self._corrupt(data)
        deliver = out_t + s.delay_s + (self.rng.random() * s.jitter_s if s.jitter_s else 0.0)
        if s.reorder and self.rng.random() < s.reorder:
            c.reordered += 1
            deliver += s.reorder_hold_s
        self._push(deliver, data)
        if s.duplicate and self.rng.random() < s.duplicate:
            c.duplicated += 1
            self._push(deliver + 1e-6, data)

    def next_due(self) -> float | None:
        return self._queue[0][0] if self._queue else None

    def due(self, t: float) -> list[bytes]:
        out = []
        while self._queue and self._queue[0][0] <= t:
            _, _, data = heapq.heappop(self._queue)
            out.append(data)
            self.counters.delivered += 1
            self.counters.bytes_out += len(data)
        return out


# ----------------------------------------------------------------------- measurement noise
#: MAVLink 2 framing: STX, then len, incompat flags, compat flags, seq, sysid, compid, msgid (3 B)
_STX2, _HEADER2, _CRC, _SIGNATURE = 0xFD, 10, 2, 13
#: message → ((scenario noise channel, (field, field, field)), ...): the fields the companion's
#: measurement is built from (companion.app.telemetry: HIGHRES_IMU's gyro is its p, q, r and its
#: accelerometer, ATTITUDE its Euler angles, LOCAL_POSITION_NED its position and velocity); ATTITUDE's
#: own rates get the gyro's noise too, so no copy of p, q, r reaches the companion clean
NOISY_FIELDS = {
    "HIGHRES_IMU": (("gyro_variance_rad2_s2", ("xgyro", "ygyro", "zgyro")),
                    ("accel_variance_m2_s4", ("xacc", "yacc", "zacc"))),
    "ATTITUDE": (("attitude_variance_rad2", ("roll", "pitch", "yaw")),
                 ("gyro_variance_rad2_s2", ("rollspeed", "pitchspeed", "yawspeed"))),
    "LOCAL_POSITION_NED": (("position_variance_m2", ("x", "y", "z")),
                           ("velocity_variance_m2_s2", ("vx", "vy", "vz"))),
}


class AddedNoise:
    """The noise a relay added, per field: count, sum and sum of squares, for the summary's check
    of the variance it put on (faultlink's and dds_relay's)."""

    def __init__(self):
        self._sum: dict[str, list[float]] = {}

    def add(self, key: str, e: float) -> None:
        acc = self._sum.setdefault(key, [0, 0.0, 0.0])
        acc[0] += 1
        acc[1] += e
        acc[2] += e * e

    def variances(self) -> dict[str, float]:
        return {k: (s2 / c - (s1 / c) ** 2) for k, (c, s1, s2) in self._sum.items() if c}


class MeasurementNoise:
    """The scenario's measurement noise on what the companion reads from PX4 (the paper's
    placement: on the controller's measurements, not in PX4's sensors), one message at a time:
    :meth:`apply` takes the bytes of a datagram or serial read and returns them with every
    complete, CRC-valid, unsigned MAVLink 2 HIGHRES_IMU / ATTITUDE / LOCAL_POSITION_NED frame
    re-packed (same system, component and sequence number, new CRC) with independent zero-mean
    Gaussian noise of the scenario's per-sample variance on each field of :data:`NOISY_FIELDS`
    (one draw per field per message). Every other byte passes unchanged. Pure: no clock, no I/O;
    ``noise`` is a scenario's ``noise`` section (sim_bridge.sensors.NOISE_SCHEMA)."""

    def __init__(self, noise: dict, rng: np.random.Generator):
        from pymavlink.dialects.v20 import common as mavlink2

        from .sensors import NOISE_SCHEMA

        cfg = NOISE_SCHEMA.validate(noise or {}, None, "noise.")
        self._m = mavlink2
        self._rng = rng
        self._plan = {}
        for name, groups in NOISY_FIELDS.items():
            fields = [(f, math.sqrt(v)) for ch, names in groups for f, v in zip(names, cfg[ch]) if v > 0.0]
            if fields:
                self._plan[getattr(mavlink2, "MAVLINK_MSG_ID_" + name)] = fields
        self._decoder = mavlink2.MAVLink(None)
        self._packer = mavlink2.MAVLink(None)
        #: messages re-packed with noise, per name; candidate frames of those messages left alone
        #: (a bad CRC, a 0xFD that was no frame's start, signed)
        self.noised: dict[str, int] = {}
        self.passed_unchanged = 0
        self._added = AddedNoise()

    @property
    def active(self) -> bool:
        return bool(self._plan)

    def apply(self, data: bytes) -> bytes:
        if not self._plan or _STX2 not in data:
            return data
        out = bytearray()
        i, n = 0, len(data)
        while i < n:
            j = data.find(_STX2, i)
            if j < 0 or j + _HEADER2 > n:
                out += data[i:]
                break
            out += data[i:j]
            plen, incompat = data[j + 1], data[j + 2]
            total = _HEADER2 + plen + _CRC + (_SIGNATURE if incompat & 1 else 0)
            msgid = data[j + 7] | data[j + 8] << 8 | data[j + 9] << 16
            if msgid not in self._plan or j + total > n:
                out.append(data[j])     # not ours (or not a frame): go on from the next byte
                i = j + 1
                continue
            frame = bytes(data[j:j + total])
            new = self._noisy(msgid, frame) if not incompat & 1 else None
            if new is None:
                # not a valid frame after all (a 0xFD inside another frame, a bad CRC) or a signed one
                # (a new signature needs the key): unchanged, and the search goes on from the next
                # byte, so a real frame inside it is still found
                self.passed_unchanged += 1
                out.append(data[j])
                i = j + 1
                continue
            out += new
            i = j + total
        return bytes(out)

    def _noisy(self, msgid: int, frame: bytes) -> bytes | None:
        try:
            msg = self._decoder.decode(bytearray(frame))
        except Exception:       # pymavlink raises MAVError / struct.error on a bad CRC or length
            return None
        fields = self._plan[msgid]
        z = self._rng.standard_normal(len(fields))
        for (f, sd), k in zip(fields, z):
            e = sd * float(k)
            setattr(msg, f, getattr(msg, f) + e)
            self._added.add(f"{msg.get_type()}.{f}", e)
        p = self._packer
        p.seq, p.srcSystem, p.srcComponent = frame[4], frame[5], frame[6]
        name = msg.get_type()
        self.noised[name] = self.noised.get(name, 0) + 1
        return bytes(msg.pack(p))

    def summary(self) -> dict:
        return {"noised": dict(self.noised), "passed_unchanged": self.passed_unchanged,
                "added_variance": self._added.variances(),
                "fields": {self._m.mavlink_map[k].msgname: [f for f, _ in v] for k, v in self._plan.items()}}


# ----------------------------------------------------------------------------- I/O shell
class _Side:
    """One end: a UDP socket (in: learn the peer; out: fixed peer) or a pty master."""

    def __init__(self, url: str):
        from companion.link import parse_connection

        self.url = url
        self.kind: str
        self.peer = None
        self.pty_name: str | None = None
        self.fd: int | None = None
        self.transport = None
        if url.startswith("pty://"):
            self.kind = "pty"
            return
        ep = parse_connection(url)
        if ep.kind not in ("udpin", "udpout"):
            raise ValueError(f"{url}: faultlink relays udpin://, udpout:// or pty:// links")
        self.kind = ep.kind
        self.endpoint = ep

    async def open(self, on_bytes) -> None:
        loop = asyncio.get_running_loop()
        if self.kind == "pty":
            import tty

            master, slave = os.openpty()
            tty.setraw(slave)
            os.set_blocking(master, False)
            self.fd, self._slave = master, slave
            self.pty_name = os.ttyname(slave)
            loop.add_reader(master, self._read_pty, on_bytes)
            return
        side = self

        class Proto(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                if side.kind == "udpin":
                    side.peer = addr
                on_bytes(data)

            def error_received(self, exc):
                pass

        if self.kind == "udpin":
            self.transport, _ = await loop.create_datagram_endpoint(
                Proto, local_addr=(self.endpoint.host or "0.0.0.0", self.endpoint.port))
        else:
            self.peer = (self.endpoint.host, self.endpoint.port)
            self.transport, _ = await loop.create_datagram_endpoint(Proto, local_addr=("127.0.0.1", 0))

    def _read_pty(self, on_bytes) -> None:
        try:
            data = os.read(self.fd, 65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return
        if data:
            on_bytes(data)

    def write(self, data: bytes) -> None:
        if self.kind == "pty":
            try:
                os.write(self.fd, data)
            except OSError:
                pass
        elif self.peer is not None and self.transport is not None:
            self.transport.sendto(data, self.peer)

    def close(self) -> None:
        if self.kind == "pty" and self.fd is not None:
            asyncio.get_running_loop().remove_reader(self.fd)
            os.close(self.fd)
            os.close(self._slave)
        elif self.transport is not None:
            self.transport.close()


async def relay(vehicle_url: str, companion_url: str, down: FaultModel, up: FaultModel,
                duration_s: float | None = None, out=sys.stdout, stop: asyncio.Event | None = None,
                on_ready=None, noise: MeasurementNoise | None = None) -> dict:
    """Relay until SIGINT/SIGTERM, ``stop`` or ``duration_s``; the counters of both
    directions. ``on_ready(ready_dict)`` is called once both ends are open. ``noise``: the
    measurement noise put on what the vehicle sends, before the down direction's faults."""
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    veh, comp = _Side(vehicle_url), _Side(companion_url)
    wake = asyncio.Event()

    def from_vehicle(data: bytes) -> None:
        down.send(loop.time() - t0, noise.apply(data) if noise is not None else data)
        wake.set()

    def from_companion(data: bytes) -> None:
        up.send(loop.time() - t0, data)
        wake.set()

    await veh.open(from_vehicle)
    await comp.open(from_companion)
    stop = stop or asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):
            pass
    ready = {"format": "sim-bridge faultlink event v1", "event": "ready", "vehicle": vehicle_url,
             "companion": companion_url, "vehicle_pty": veh.pty_name, "companion_pty": comp.pty_name,
             "down": asdict(down.spec), "up": asdict(up.spec),
             "measurement_noise": noise.summary()["fields"] if noise is not None else None}
    print(json.dumps(ready), file=out, flush=True)
    if on_ready is not None:
        on_ready(ready)
    try:
        stop_wait = asyncio.ensure_future(stop.wait())
        while not stop.is_set():
            now = loop.time() - t0
            if duration_s is not None and now >= duration_s:
                break
            for data in down.due(now):
                comp.write(data)
            for data in up.due(now):
                veh.write(data)
            nxt = [x for x in (down.next_due(), up.next_due()) if x is not None]
            timeout = max(0.0, min(nxt) - now) if nxt else 0.5
            wake.clear()
            woke = asyncio.ensure_future(wake.wait())
            await asyncio.wait({woke, stop_wait}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
            woke.cancel()
        stop_wait.cancel()
    finally:
        veh.close()
        comp.close()
    summary = {"format": "sim-bridge faultlink event v1", "event": "summary",
               "down": asdict(down.counters), "up": asdict(up.counters),
               "measurement_noise": noise.summary() if noise is not None else None}
    print(json.dumps(summary), file=out, flush=True)
    return summary


def _outages(text: list[str]) -> tuple[tuple[float, float], ...]:
    out = []
    for item in text:
        try:
            a, b = (float(x) for x in item.split(":"))
        except ValueError:
            raise ValueError(f"--outage must be START:END in seconds, got {item!r}") from None
        out.append((a, b))
    return tuple(out)


def register(subparsers) -> None:
    p = subparsers.add_parser("faultlink", help="relay a MAVLink link with loss, delay, corruption, outages ...",
                              description=__doc__, formatter_class=__import__("argparse").RawDescriptionHelpFormatter)
    p.add_argument("--vehicle", required=True, help="where the vehicle (bridge/PX4) sends: udpin://HOST:PORT or pty://")
    p.add_argument("--companion", required=True, help="where the companion listens: udpout://HOST:PORT or pty://")
    p.add_argument("--loss", type=float, default=0.0)
    p.add_argument("--delay-ms", type=float, default=0.0)
    p.add_argument("--jitter-ms", type=float, default=0.0)
    p.add_argument("--duplicate", type=float, default=0.0)
    p.add_argument("--reorder", type=float, default=0.0)
    p.add_argument("--corrupt", type=float, default=0.0, help="probability per byte of one flipped bit")
    p.add_argument("--outage", action="append", default=[], metavar="START:END", help="link seconds, repeatable")
    p.add_argument("--baud", type=int, default=None, help="serial byte budget (8N1); e.g. 921600")
    p.add_argument("--tx-buffer", type=int, default=4096, help="bytes a side's UART buffer holds (with --baud)")
    p.add_argument("--direction", choices=("both", "down", "up"), default="both",
                   help="which way the faults apply (down = vehicle to companion)")
    p.add_argument("--noise-seed", type=int, default=None, metavar="N",
                   help="--measurement-noise: the scenario with this seed (default: the scenario file's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--measurement-noise", default=None, metavar="SCENARIO",
                   help="add the scenario's measurement noise (its noise section, its seed's 'sensors' stream) to "
                        "the HIGHRES_IMU, ATTITUDE and LOCAL_POSITION_NED the vehicle sends (the paper's placement: "
                        "on the controller's input; sim-bridge px4-session --noise-at controller)")
    p.add_argument("--duration", type=float, default=None, metavar="S")
    p.set_defaults(func=handler)


def handler(args) -> int:
    from companion.config import ConfigError

    try:
        spec = FaultSpec(loss=args.loss, delay_s=args.delay_ms * 1e-3, jitter_s=args.jitter_ms * 1e-3,
                         duplicate=args.duplicate, reorder=args.reorder, corrupt_per_byte=args.corrupt,
                         outages=_outages(args.outage), baud=args.baud, tx_buffer_bytes=args.tx_buffer).check()
        _Side(args.vehicle), _Side(args.companion)
    except ValueError as exc:
        raise ConfigError("command line", None, str(exc)) from None
    clean = FaultSpec(baud=args.baud, tx_buffer_bytes=args.tx_buffer)
    down_rng, up_rng = (np.random.Generator(np.random.PCG64(s)) for s in np.random.SeedSequence(args.seed).spawn(2))
    down = FaultModel(spec if args.direction in ("both", "down") else clean, down_rng)
    up = FaultModel(spec if args.direction in ("both", "up") else clean, up_rng)
    noise = None
    if args.measurement_noise:
        from .scenario import load_scenario

        sc = load_scenario(args.measurement_noise)          # ConfigError names the file
        if args.noise_seed is not None:
            sc = sc.with_seed(args.noise_seed)              # the session's seed (px4-session --seed)
        noise = MeasurementNoise(sc.noise, sc.rng("sensors"))
    asyncio.run(relay(args.vehicle, args.companion, down, up, args.duration, noise=noise))
    return 0

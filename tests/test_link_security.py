"""Signing end to end and link hijack (issue 14, items 4 and 5), flown: the real companion and
the real bridge (lockstep, 127.0.0.1 free ports, stopped by PID), and an attacker on the
autopilot's UDP port.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys

import numpy as np
from pymavlink.dialects.v20 import common as M

from companion.link import MavlinkLink
from sim_bridge.faultlink import FaultModel, FaultSpec, relay
from test_companion_support import ROOT, events, free_udp_port, write_config

TIMEOUT_S = 120
SYS, COMP = 1, 1                     # the bridge's ids (PX4's)
LOCKSTEP_AGE = ("--input-max-age", "1.0")


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, TIMEOUT_S))


def test_a_forged_frame_with_a_future_timestamp_does_not_lock_out_the_key_holder():
    """pymavlink records a stream's timestamp before it checks the signature: one forged frame
    under the companion's ids with a far-future timestamp made every genuine frame after it a
    "replay". The link checks the signature first, as MAVLink's C library (PX4) does; and
    unsigned, wrongly signed and replayed frames are counted apart."""
    async def main():
        key, other = bytes(range(32)), bytes(range(1, 33))
        rx = await MavlinkLink.open("udpin://127.0.0.1:0", source_system=1, source_component=1, signing_key=key)
        url = f"udpout://127.0.0.1:{rx.local_address[1]}"
        good = await MavlinkLink.open(url, source_system=2, source_component=1, signing_key=key)
        forger = await MavlinkLink.open(url, source_system=2, source_component=1, signing_key=other)
        plain = await MavlinkLink.open(url, source_system=3, source_component=1)
        try:
            forger.mav.signing.timestamp += 10 ** 12          # about four months ahead
            forger.send(forger.mav.ping_encode(1, 1, 0, 0))
            assert await rx.recv(0.5) is None
            good.send(good.mav.ping_encode(2, 2, 0, 0))
            m = await rx.recv(2.0)
            assert m is not None and m.get_type() == "PING" and m.seq == 2
            frame = good.mav.ping_encode(3, 3, 0, 0).pack(good.mav)
            good._udp.sendto(frame, good.peer)
            good._udp.sendto(frame, good.peer)                # the same frame again: a replay
            plain.send(plain.mav.ping_encode(4, 4, 0, 0))     # unsigned: dropped
            plain.send(plain.mav.heartbeat_encode(6, 8, 0, 0, 4))   # unsigned HEARTBEAT: accepted
            got = []
            while len(got) < 2:
                m = await rx.recv(2.0)
                assert m is not None, got
                got.append((m.get_type(), m.get_srcSystem()))
            assert got == [("PING", 2), ("HEARTBEAT", 3)]
            assert await rx.recv(0.3) is None
            s = rx.stats
            assert (s.rx_signature_rejected, s.rx_bad_signature, s.rx_replayed, s.rx_unsigned_rejected) == (3, 1, 1, 1)
            # the unsigned HEARTBEAT did not move the link: replies still go to the key holder
            assert rx.peer == good.local_address or rx.peer[1] == good.local_address[1]
        finally:
            for lk in (rx, good, forger, plain):
                await lk.close()
    run(main())


def _leave_idle_priority() -> None:
    """bin/test runs the part without real-PX4 flights at SCHED_IDLE; a wall-clock flight's
    bridge and companion starved there beside the PX4 flights (the guard's runaway flight, ci52:
    nothing received for 484 ms, a stale-input trip before the guard's), so they take the normal
    policy where this process may (root, or RLIMIT_NICE); else they stay as they were."""
    try:
        if os.sched_getscheduler(0) == os.SCHED_IDLE:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass


async def _start(cmd: list[str]):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return await asyncio.create_subprocess_exec(*cmd, cwd=str(ROOT), env=env, stdout=asyncio.subprocess.PIPE,
                                                stderr=asyncio.subprocess.PIPE, preexec_fn=_leave_idle_priority)


async def _stop(proc) -> tuple[str, str]:
    if proc.returncode is None:
        os.kill(proc.pid, signal.SIGINT)
    try:
        out, err = await asyncio.wait_for(proc.communicate(), 30)
    except asyncio.TimeoutError:
        os.kill(proc.pid, signal.SIGKILL)
        out, err = await proc.communicate()
    return out.decode(errors="replace"), err.decode(errors="replace")


async def _wait_line(stream, needle: str, sink: list[str]) -> None:
    while True:
        line = await stream.readline()
        assert line, f"{needle!r} never printed: {''.join(sink)[-2000:]}"
        sink.append(line.decode(errors="replace"))
        if needle in sink[-1]:
            return


def _summary(out: str) -> dict:
    for line in reversed(out.splitlines()):
        try:
            d = json.loads(line)
        except ValueError:
            continue
        if d.get("event") == "summary":
            return d
    raise AssertionError(out[-1000:])


def _bridge_cmd(links, *extra):
    cmd = [sys.executable, "-m", "sim_bridge.cli", "run", "--scenario", "nominal", "--lockstep",
           "--status-interval", "3600", *extra]
    for u in links:
        cmd += ["--link", u]
    return cmd


def _companion_cmd(port, log_dir, *extra):
    return [sys.executable, "-m", "companion.cli", "fly", "--link", f"udpin://127.0.0.1:{port}", "--log",
            str(log_dir), "--no-plots", "--quiet", "--scenario", "nominal", "--duration", "3",
            "--controller", "cascaded_pid", *LOCKSTEP_AGE, *extra]


def test_signed_flight_drops_unsigned_forged_and_replayed_frames_and_refuses_setup_signing_armed(tmp_path):
    """Key on both sides (0600 files), both sign. In flight an attacker on the autopilot's port
    sends unsigned setpoints under the companion's ids, commands signed with another key,
    replays of the companion's own signed setpoints and an unsigned HEARTBEAT; another on the
    companion's port an unsigned ATTITUDE and HEARTBEAT; a ground station holding the key sends
    SETUP_SIGNING while armed. Every bad frame is dropped and counted by reason, the HEARTBEATs
    are accepted and move no link, the key stays, and the flight completes (exit 0)."""
    key = bytes(range(200, 232))
    keyfile = tmp_path / "signing.key"
    keyfile.write_text(key.hex() + "\n")
    keyfile.chmod(0o600)
    cfg = write_config(tmp_path / "c.yaml", f"link: {{signing_key_file: '{keyfile}'}}\nflight: {{end_wait_s: 0.5}}")
    log_dir = tmp_path / "companion"

    async def main():
        p_relay, p_comp, p_gcs = free_udp_port(), free_udp_port(), free_udp_port()
        rng = np.random.default_rng(0)
        down, up = FaultModel(FaultSpec(), rng), FaultModel(FaultSpec(), rng)
        captured: list[bytes] = []
        have = asyncio.Event()
        orig_send = up.send

        def capture(t, data):       # the companion's signed setpoints, as a sniffer sees them
            if len(data) > 10 and data[0] == 0xFD and data[2] & 1 and int.from_bytes(data[7:10], "little") == 82:
                captured.append(bytes(data))
                if len(captured) >= 10:
                    have.set()
            orig_send(t, data)

        up.send = capture
        stop = asyncio.Event()
        relay_task = asyncio.create_task(relay(f"udpin://127.0.0.1:{p_relay}", f"udpout://127.0.0.1:{p_comp}",
                                               down, up, out=open(os.devnull, "w"), stop=stop))
        gcs = await MavlinkLink.open(f"udpin://127.0.0.1:{p_gcs}", source_system=255, source_component=190,
                                     signing_key=key)
        comp = await _start(_companion_cmd(p_comp, log_dir, "--config", str(cfg)))
        bridge = await _start(_bridge_cmd([f"udpout://127.0.0.1:{p_relay}"], "--signing-key-file", str(keyfile),
                                          "--gcs-link", f"udpout://127.0.0.1:{p_gcs}"))
        lines: list[str] = []
        links = []
        try:
            ready = json.loads(await bridge.stdout.readline())
            b_port = ready["links"][0]["local"][1]
            await _wait_line(comp.stderr, "companion: flight: flying", lines)
            await have.wait()
            b_url, c_url = f"udpout://127.0.0.1:{b_port}", f"udpout://127.0.0.1:{p_comp}"
            spoof = await MavlinkLink.open(b_url, source_system=1, source_component=191)          # no key
            forger = await MavlinkLink.open(b_url, source_system=255, source_component=190, signing_key=bytes(32)[:31] + b"x")
            to_comp = await MavlinkLink.open(c_url, source_system=1, source_component=1)          # no key
            links += [spoof, forger, to_comp]
            for _ in range(5):
                spoof.send(spoof.mav.set_attitude_target_encode(0, SYS, COMP, 128, [1, 0, 0, 0], 3.0, 0, 0, 1.0))
            forger.send(forger.mav.command_long_encode(SYS, COMP, 400, 0, 0, 21196, 0, 0, 0, 0, 0))   # disarm, forced
            forger.send(forger.mav.command_long_encode(SYS, COMP, 176, 0, 1, 3, 0, 0, 0, 0, 0))       # POSCTL
            for frame in captured[:3]:
                spoof._udp.sendto(frame, spoof.peer)
            spoof.send(spoof.mav.heartbeat_encode(6, 8, 0, 0, 4))
            to_comp.send(to_comp.mav.attitude_encode(1, 1.0, 1.0, 1.0, 0, 0, 0))
            to_comp.send(to_comp.mav.heartbeat_encode(2, 12, 129, 3 << 16, 4))   # "POSCTL": would be a takeover
            gcs.send(gcs.mav.setup_signing_encode(SYS, COMP, [7] * 32, 0))
            refused = await gcs.recv_match("STATUSTEXT", 30, condition=lambda m: "SETUP_SIGNING" in str(m.text))
            rc = await asyncio.wait_for(comp.wait(), TIMEOUT_S)
            _, c_err = await comp.communicate()
            b_out, _ = await _stop(bridge)
        finally:
            if comp.returncode is None:
                comp.kill()
                await comp.wait()
            await _stop(bridge)
            stop.set()
            await relay_task
            for lk in links + [gcs]:
                await lk.close()
        return rc, "".join(lines) + c_err.decode(errors="replace"), _summary(b_out), refused

    rc, err, bsum, refused = run(main())
    assert rc == 0, err[-3000:]
    assert refused is not None and "vehicle armed" in str(refused.text)
    assert keyfile.read_text().strip() == key.hex()             # the key did not change
    st = bsum["links"][0]
    assert (st["rx_unsigned_rejected"], st["rx_bad_signature"], st["rx_replayed"]) == (5, 2, 3), st
    assert st["rx_signature_rejected"] == 10                    # the unsigned HEARTBEAT was accepted
    c = bsum["counters"]
    assert c["setpoints_rejected"] == 0 and not bsum["armed"]
    s = json.loads((log_dir / "summary.json").read_text())
    assert s["end_reason"] == "landed and disarmed"
    ls = s["link_stats"]
    assert ls["rx_unsigned_rejected"] == 1 and ls["rx_signature_rejected"] == 1, ls
    assert s["rejected_messages"].get("unsigned_HEARTBEAT") == 1       # the forged "POSCTL"
    assert not any(e["kind"] == "takeover" for e in events(log_dir))


def test_without_signing_a_second_sender_takes_the_link_and_commands_and_the_companion_stops(tmp_path):
    """No key: as PX4 (which answers the newest sender on its UDP port and takes its commands),
    one HEARTBEAT from a second sender moves the bridge's link to it, and its unsigned
    DO_SET_MODE is accepted. The link comes back with the companion's next setpoint (the newest
    sender again); the mode change is what the companion sees: it stops commanding at once,
    says so, and does not take the vehicle back (exit 3). With a key the same frames are
    dropped (the signed flight above). A sender that takes the link for good ends the flight
    through the input-age limit, whose message says the whole link went quiet (the 2 s outage
    of the fault matrix, tests/test_fault_matrix.py)."""
    log_dir = tmp_path / "companion"
    cfg = write_config(tmp_path / "c.yaml", "flight: {end_wait_s: 0.5}")

    async def main():
        p_comp = free_udp_port()
        comp = await _start(_companion_cmd(p_comp, log_dir, "--duration", "30", "--config", str(cfg)))
        # real time: in lockstep the bridge sends only in answer to the companion's setpoint,
        # which has just moved the link back, so a thief never sees a frame
        bridge = await _start([a for a in _bridge_cmd([f"udpout://127.0.0.1:{p_comp}"]) if a != "--lockstep"])
        lines: list[str] = []
        thief = None
        try:
            ready = json.loads(await bridge.stdout.readline())
            b_port = ready["links"][0]["local"][1]
            await _wait_line(comp.stderr, "companion: flight: flying", lines)
            thief = await MavlinkLink.open(f"udpout://127.0.0.1:{b_port}", source_system=250, source_component=190)
            stolen = None
            for _ in range(500):        # until the vehicle talks to it (the next tick after one)
                thief.send(thief.mav.heartbeat_encode(6, 8, 0, 0, 4))
                stolen = await thief.recv_match("ATTITUDE", 0.02)
                if stolen is not None:
                    break
            thief.send(thief.mav.command_long_encode(SYS, COMP, 176, 0, 1, 3, 0, 0, 0, 0, 0))   # POSCTL
            ack = await thief.recv_match("COMMAND_ACK", 30, condition=lambda m: m.command == 176)
            await _wait_line(comp.stderr, "companion: takeover:", lines)
            rc = await asyncio.wait_for(comp.wait(), TIMEOUT_S)
            b_out, _ = await _stop(bridge)
        finally:
            if comp.returncode is None:
                comp.kill()
                await comp.wait()
            await _stop(bridge)
            if thief is not None:
                await thief.close()
        return rc, "".join(lines), stolen, ack, _summary(b_out)

    rc, err, stolen, ack, bsum = run(main())
    assert stolen is not None and ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    assert rc == 3, err[-3000:]
    ev = [e for e in events(log_dir) if e["kind"] == "takeover"]
    assert len(ev) == 1 and "POSCTL" in ev[0]["message"]
    assert bsum["mode"] == "POSCTL" and bsum["armed"]

"""Link and process faults (issue 14, item 6): the companion killed mid-flight. The bridge runs
in real time here (in lockstep the companion is the vehicle's clock: a dead companion would
stop time, which no vehicle does); 127.0.0.1 free ports, processes stopped by PID.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys

import numpy as np
import pytest

from companion.link import MavlinkLink
from test_companion_support import events, free_udp_port, read_tlog, write_config
from test_link_security import _companion_cmd, _start, _stop, _summary, _wait_line

# real time with a 0.25 s input limit: bin/test runs it with the real-PX4 modules, not in the
# low-priority part (there, at SCHED_IDLE beside the PX4 flights, the pulled-device flight
# tripped on a 252 ms attitude gap 1.0 s into the take-off, before the device was pulled: the companion
# measured a 614 ms TIMESYNC round trip; CI of 55256f3)
pytestmark = pytest.mark.realtime

TIMEOUT_S = 120
OFFBOARD, POSCTL = 6, 3


def _main_mode(hb) -> int:
    return (hb.custom_mode >> 16) & 0xFF


def test_companion_killed_in_flight_px4_fails_over_logs_survive_and_a_restart_does_not_grab_it(tmp_path):
    """SIGKILL of the companion 2 s (vehicle time) into OFFBOARD: the bridge leaves OFFBOARD for
    COM_OBL_RC_ACT (Position) COM_OF_LOSS_T after the last setpoint it got; what the companion
    logged is on disk and readable up to at most 0.6 s before its last setpoint (the signal CSV,
    events, the .tlog); a companion started again while the vehicle is in the air refuses
    (exit 4) before sending a single setpoint or mode command, and the vehicle stays in PX4's
    hands."""
    cfg = write_config(tmp_path / "c.yaml", "flight: {end_wait_s: 0.5}\nsafety: {input_max_age_s: 0.25}")
    log_a, log_b = tmp_path / "a", tmp_path / "b"
    truth = tmp_path / "truth.npz"

    async def main():
        p_comp, p_gcs = free_udp_port(), free_udp_port()
        gcs = await MavlinkLink.open(f"udpin://127.0.0.1:{p_gcs}", source_system=255, source_component=190)
        comp = await _start(_companion_cmd(p_comp, log_a, "--duration", "30", "--config", str(cfg)))
        bridge = await _start([a for a in [sys.executable, "-m", "sim_bridge.cli", "run", "--scenario", "nominal",
                                           "--status-interval", "3600", "--link", f"udpout://127.0.0.1:{p_comp}",
                                           "--gcs-link", f"udpout://127.0.0.1:{p_gcs}", "--log", str(truth)]])
        comp_b = None
        try:
            await bridge.stdout.readline()
            # 2 s of vehicle time after the heartbeat first shows OFFBOARD armed
            t0 = None
            while True:
                m = await gcs.recv(30)
                assert m is not None, "the bridge went silent"
                if t0 is None and m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 \
                        and m.base_mode & 128 and _main_mode(m) == OFFBOARD:
                    t0 = -1
                elif t0 is not None and m.get_type() == "ATTITUDE":
                    if t0 < 0:
                        t0 = m.time_boot_ms
                    elif m.time_boot_ms - t0 >= 2000:
                        break
            os.kill(comp.pid, signal.SIGKILL)
            await comp.wait()
            hb = await gcs.recv_match("HEARTBEAT", 30, condition=lambda h: h.get_srcComponent() == 1
                                      and _main_mode(h) != OFFBOARD)
            assert hb is not None and _main_mode(hb) == POSCTL and hb.base_mode & 128
            comp_b = await _start(_companion_cmd(p_comp, log_b, "--config", str(cfg)))
            rc_b = await asyncio.wait_for(comp_b.wait(), 60)
            _, err_b = await comp_b.communicate()
            hb2 = await gcs.recv_match("HEARTBEAT", 30, condition=lambda h: h.get_srcComponent() == 1)
            b_out, _ = await _stop(bridge)
        finally:
            for p in (comp, comp_b):
                if p is not None and p.returncode is None:
                    p.kill()
                    await p.wait()
            await _stop(bridge)
            await gcs.close()
        return rc_b, err_b.decode(errors="replace"), hb2, _summary(b_out)

    rc_b, err_b, hb2, bsum = asyncio.run(asyncio.wait_for(main(), TIMEOUT_S))
    from companion.app.signals import read_signals
    from sim_bridge.runner import FlightLog

    # the bridge: the last setpoint it flew (the held setpoint stops changing) → POSCTL
    tr = FlightLog.load(truth)
    t, main = tr["t"], tr.signals["mode_main"]
    i_fs = int(np.flatnonzero((main[:-1] == OFFBOARD) & (main[1:] == POSCTL))[0]) + 1
    sp = np.concatenate([tr["sp_rates"], tr["sp_thrust"][:, None]], axis=1)[:i_fs]
    i_last = int(np.flatnonzero(np.any(sp[1:] != sp[:-1], axis=1))[-1]) + 1
    t_last_sp, t_fs = float(t[i_last]), float(t[i_fs])
    period = float(t[1] - t[0])
    assert 1.0 - period <= t_fs - t_last_sp <= 1.0 + 2 * period, (t_last_sp, t_fs)    # COM_OF_LOSS_T 1 s
    # the dead companion's logs, readable up to (nearly) its end
    ev = events(log_a)
    assert any(e["kind"] == "flight" for e in ev) and not any(e["kind"] == "end" for e in ev)
    sig = read_signals(log_a, columns=["t_s"])
    assert np.nanmax(sig["t_s"]) >= t_last_sp - 0.6, (np.nanmax(sig["t_s"]), t_last_sp)
    att = [m.time_boot_ms * 1e-3 for d, m in read_tlog(log_a / "flight.tlog") if d == "rx" and m.get_type() == "ATTITUDE"]
    assert max(att) >= t_last_sp - 0.6, (max(att), t_last_sp)
    # the restarted companion: refused, sent nothing that commands, and PX4 still has the vehicle
    assert rc_b == 4, err_b[-2000:]
    assert "already armed" in err_b
    sent = {m.get_type() for d, m in read_tlog(log_b / "flight.tlog") if d == "tx"}
    assert "SET_ATTITUDE_TARGET" not in sent and "SET_ACTUATOR_CONTROL_TARGET" not in sent
    cmds = [m.command for d, m in read_tlog(log_b / "flight.tlog") if d == "tx" and m.get_type() == "COMMAND_LONG"]
    assert all(c == 512 for c in cmds), cmds            # at most REQUEST_MESSAGE (a heartbeat)
    assert hb2 is not None and _main_mode(hb2) == POSCTL and hb2.base_mode & 128
    assert bsum["mode"] == "POSCTL" and bsum["armed"]
    json.loads((log_b / "summary.json").read_text())


class _PlugRelay:
    """The bridge's pty on one side; on the other a pty pair whose slave is reached through a
    fixed symlink (as udev's /dev/serial/by-id/...), which the companion opens. ``unplug``
    closes that pair and removes the link (the companion's reads fail, as when a USB adapter is
    pulled); ``plug`` makes a new pair behind the same name."""

    def __init__(self, bridge_pty: str, link_path):
        import tty

        self.link_path = link_path
        self.bfd = os.open(bridge_pty, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.bfd)
        self.m = self.s = None
        self.parser = __import__("pymavlink.dialects.v20.common", fromlist=["MAVLink"]).MAVLink(None)
        self.parser.robust_parsing = True
        self.t_ms = 0
        self.t_event = asyncio.Event()
        self.t_wanted = None
        loop = asyncio.get_running_loop()
        loop.add_reader(self.bfd, self._from_bridge)

    def plug(self) -> None:
        import tty

        self.m, self.s = os.openpty()
        tty.setraw(self.s)
        os.set_blocking(self.m, False)
        if os.path.lexists(self.link_path):
            os.unlink(self.link_path)
        os.symlink(os.ttyname(self.s), self.link_path)
        asyncio.get_running_loop().add_reader(self.m, self._from_companion)

    def unplug(self) -> None:
        asyncio.get_running_loop().remove_reader(self.m)
        os.unlink(self.link_path)
        os.close(self.m)
        os.close(self.s)
        self.m = self.s = None

    def _from_bridge(self) -> None:
        try:
            data = os.read(self.bfd, 65536)
        except OSError:
            return
        for m in self.parser.parse_buffer(data) or []:
            if m.get_type() == "ATTITUDE":
                self.t_ms = m.time_boot_ms
                if self.t_wanted is not None and self.t_ms >= self.t_wanted:
                    self.t_event.set()
        if self.m is not None:
            try:
                os.write(self.m, data)
            except OSError:
                pass

    def _from_companion(self) -> None:
        try:
            data = os.read(self.m, 65536)
        except OSError:
            return
        try:
            os.write(self.bfd, data)
        except OSError:
            pass

    def close(self) -> None:
        asyncio.get_running_loop().remove_reader(self.bfd)
        if self.m is not None:
            self.unplug()
        os.close(self.bfd)


def test_serial_device_pulled_in_flight_and_back_the_companion_reopens_it_and_asks_for_its_streams(tmp_path):
    """Serial at 921600 through a device name that disappears 1.5 s (vehicle time) into the
    flight and comes back once the companion has tripped on the stale input: the companion
    (the same process) reopens the device, asks for its streams again (SET_MESSAGE_INTERVAL,
    answered), gets telemetry again, and its hold request, dropped while the device was gone,
    gets through on a retry. Real-time bridge (a vehicle flies on while the cable is out)."""

    cfg = write_config(tmp_path / "c.yaml", "flight: {end_wait_s: 1.0}\nstreams: {LOCAL_POSITION_NED: 250}")
    log_dir = tmp_path / "companion"
    dev = tmp_path / "ttyPX4"

    async def main():
        bridge = await _start([sys.executable, "-m", "sim_bridge.cli", "run", "--scenario", "hover",
                               "--status-interval", "3600", "--link", "pty://"])
        relay = comp = None
        lines: list[str] = []
        try:
            ready = json.loads(await bridge.stdout.readline())
            relay = _PlugRelay(ready["links"][0]["pty"], str(dev))
            relay.plug()
            cmd = _companion_cmd(0, log_dir, "--duration", "30", "--config", str(cfg), "--scenario", "hover",
                                 "--input-max-age", "0.25")
            cmd[cmd.index("--link") + 1] = f"serial://{dev}:921600"
            comp = await _start(cmd)
            await _wait_line(comp.stderr, "companion: flight: flying", lines)
            relay.t_wanted = relay.t_ms + 1500
            await relay.t_event.wait()
            relay.unplug()
            await _wait_line(comp.stderr, "companion: safety:", lines)
            relay.plug()
            rc = await asyncio.wait_for(comp.wait(), TIMEOUT_S)
            b_out, _ = await _stop(bridge)
        finally:
            if comp is not None and comp.returncode is None:
                comp.kill()
                await comp.wait()
            if relay is not None:
                relay.close()
            await _stop(bridge)
        return rc, "".join(lines), _summary(b_out)

    rc, err, bsum = asyncio.run(asyncio.wait_for(main(), TIMEOUT_S))
    assert rc == 3, err[-3000:]
    ev = events(log_dir)
    link_ev = [e["message"] for e in ev if e["kind"] == "link"]
    assert any(m.startswith("link lost") for m in link_ev) and any(m.startswith("link back") for m in link_ev)
    again = [e for e in ev if e["kind"] == "link" and e["message"].startswith("streams requested again")]
    assert len(again) == 1 and set(again[0]["results"].values()) == {"ACCEPTED"}, again
    trip = next(e["message"] for e in ev if e["kind"] == "safety")
    assert trip.startswith("stale input") and "nothing at all received" in trip
    assert any(e["kind"] == "safety" and "ACCEPTED" in e["message"] for e in ev)
    # in the companion's traffic: the streams asked again after the device came back, and
    # telemetry arriving again
    tl = read_tlog(log_dir / "flight.tlog")
    n_sub = [i for i, (d, m) in enumerate(tl) if d == "tx" and m.get_type() == "COMMAND_LONG" and m.command == 511]
    assert len(n_sub) >= 2 * 3
    assert any(d == "rx" and m.get_type() == "ATTITUDE" for d, m in tl[n_sub[-1]:])
    assert bsum["mode"] == "AUTO_LOITER" and bsum["armed"]


def test_bridge_restarted_in_flight_the_companion_stops_commanding_and_leaves_the_new_vehicle_alone(tmp_path):
    """The autopilot process dies at vehicle time 5 s, 3 s into the hover, and another starts on the
    same ports (its clock from 0, disarmed on the ground): the companion trips on the silence,
    says the link was lost and then that the autopilot restarted, never sends the new vehicle a
    setpoint or an arm command, and ends (exit 3) once it sees it disarmed."""
    # end_wait_s: how long the companion, tripped, waits to see the vehicle disarmed; the new
    # bridge must be up within it (a Python start of ~2-3 s, 5 s and more on a loaded CI machine:
    # the companion once ended before it, 2026-12-24), and it ends as soon as it sees it
    cfg = write_config(tmp_path / "c.yaml", "flight: {end_wait_s: 20.0}")
    log_dir = tmp_path / "companion"

    def bridge_cmd(p_comp, p_gcs):
        return [sys.executable, "-m", "sim_bridge.cli", "run", "--scenario", "hover", "--status-interval", "3600",
                "--link", f"udpout://127.0.0.1:{p_comp}", "--gcs-link", f"udpout://127.0.0.1:{p_gcs}"]

    async def main():
        p_comp, p_gcs = free_udp_port(), free_udp_port()
        gcs = await MavlinkLink.open(f"udpin://127.0.0.1:{p_gcs}", source_system=255, source_component=190)
        comp = await _start(_companion_cmd(p_comp, log_dir, "--duration", "30", "--config", str(cfg),
                                           "--scenario", "hover", "--input-max-age", "0.25"))
        first = await _start(bridge_cmd(p_comp, p_gcs))
        second = None
        lines: list[str] = []
        try:
            await first.stdout.readline()
            await _wait_line(comp.stderr, "companion: flight: flying", lines)
            # (the flight starts at ~1.7 s; at 5 s the new clock, from 0, is well behind)
            assert await gcs.recv_match("ATTITUDE", 30, condition=lambda a: a.time_boot_ms >= 5000) is not None
            os.kill(first.pid, signal.SIGKILL)
            await first.wait()
            await _wait_line(comp.stderr, "companion: safety:", lines)
            second = await _start(bridge_cmd(p_comp, p_gcs))
            await second.stdout.readline()
            rc = await asyncio.wait_for(comp.wait(), TIMEOUT_S)
            b_out, _ = await _stop(second)
        finally:
            if comp.returncode is None:
                comp.kill()
                await comp.wait()
            for b in (first, second):
                if b is not None:
                    await _stop(b)
            await gcs.close()
        return rc, "".join(lines), _summary(b_out)

    rc, err, bsum = asyncio.run(asyncio.wait_for(main(), TIMEOUT_S))
    assert rc == 3, err[-3000:]
    ev = events(log_dir)
    trip = next(e["message"] for e in ev if e["kind"] == "safety")
    assert trip.startswith("stale input") and "nothing at all received" in trip
    assert any(e["kind"] == "autopilot" and "restarted" in e["message"] for e in ev), [e["message"] for e in ev]
    # the new vehicle: not one setpoint, never armed, on the ground
    c = bsum["counters"]
    assert c["setpoints_accepted"] == 0 and not bsum["armed"], bsum
    s = json.loads((log_dir / "summary.json").read_text())
    assert s["end_reason"].startswith("safety: stale input")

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

from companion.link import MavlinkLink
from test_companion_support import events, free_udp_port, read_tlog, write_config
from test_link_security import _companion_cmd, _start, _stop, _summary, _wait_line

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
    from companion.app.signals import read_signal_csv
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
    sig = read_signal_csv(log_a / "signals.csv")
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

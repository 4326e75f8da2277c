"""`companion fly` under systemd's notify protocol: READY once the link is open, WATCHDOG fed
by the control loop while it runs, and WATCHDOG stops when the loop hangs (a fault injected
with $COMPANION_FAULT_HANG_S while the rest of the process, its heartbeats included, runs on)."""

from __future__ import annotations

import os
import socket
import subprocess
import time

from test_companion_support import ROOT, Processes, companion_cmd, free_udp_port, start_bridge


def test_ready_then_watchdog_from_the_loop_and_silence_when_the_loop_hangs(tmp_path):
    path = tmp_path / "notify"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    port = free_udp_port()
    env = dict(os.environ, NOTIFY_SOCKET=str(path), WATCHDOG_USEC="300000", COMPANION_FAULT_HANG_S="12.0")
    env.pop("WATCHDOG_PID", None)
    comp = subprocess.Popen(companion_cmd(f"udpin://127.0.0.1:{port}", tmp_path / "log", "--scenario", "hover",
                                          "--duration", "20", "--output", "rates", "--input-max-age", "1.0"),
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    bridge, _ = start_bridge([f"udpout://127.0.0.1:{port}"], None, scenario="hover")
    got: list[tuple[float, str]] = []
    with Processes(comp, bridge):
        sock.settimeout(30.0)
        got.append((time.monotonic(), sock.recv(4096).decode()))       # the first notification
        # then read until 2 s pass without a WATCHDOG (the loop hung), or 60 s in all
        sock.settimeout(0.2)
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            try:
                got.append((time.monotonic(), sock.recv(4096).decode()))
            except socket.timeout:
                pass
            last_wd = max((t for t, m in got if "WATCHDOG=1" in m), default=None)
            if last_wd is not None and time.monotonic() - last_wd > 2.0:
                break
        alive_while_silent = comp.poll() is None
    sock.close()
    msgs = [m for _, m in got]
    assert msgs[0].startswith("READY=1"), msgs[:3]
    watchdogs = [t for t, m in got if "WATCHDOG=1" in m]
    assert len(watchdogs) >= 5, msgs[:20]
    # fed at ~half the period while the loop runs (no gap beyond the period)
    gaps = [b - a for a, b in zip(watchdogs, watchdogs[1:])]
    assert max(gaps) < 1.0, gaps
    assert alive_while_silent                          # the process lives on: only the loop stopped
    assert any("STATUS=phase FLY" in m for m in msgs)  # it got to fly before the fault
    events = (tmp_path / "log" / "events.jsonl").read_text()
    assert '"kind": "fault"' in events

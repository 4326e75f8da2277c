"""`companion fly` under systemd's notify protocol: READY once the link is open, WATCHDOG fed
by the control loop while it runs, and WATCHDOG stops when the loop hangs (a fault injected
with ``--test-mode --test-fault hang@T``, companion/app/fault_injection.py, while the rest of
the process, its heartbeats included, runs on).

Each WATCHDOG=1 is timed by the kernel as it reaches the socket (SO_TIMESTAMPNS), i.e. at the
companion's send, not when this process gets round to reading it. The bounds:

* no gap between two WATCHDOGs reaches the period (systemd kills the service when a period
  passes without one: that is the bound, from systemd, not from a measurement);
* the companion feeds at half the period and at most twice a period (companion/app/sdnotify.py):
  every gap at least P/2 (less 1 ms: two clocks' readings), the median within 0.55 P;
* after the loop hangs no WATCHDOG at all: the last one was sent before the fault was logged,
  and 4 s of silence follow while the process lives on (2 periods, and past the guard's trip
  on the stalled loop at 3 s, whose phase change fed the watchdog once until it was fixed).

The period is 1 s (the unit's WatchdogSec is 10 s; shorter here so that the silence comes
soon). Measured 2026-12-23 on the shared 2-core machine, 5 runs at P = 1 s, load 8.4-12.7
(`python -m pytest tests/test_companion_watchdog.py`): median gap 0.5009-0.5042 s, the
largest 0.517-0.723 s (up to 0.22 s on top of P/2; in every run the largest gap lay in the
start-up phases after CONNECT and before PRESTREAM, which feed only at their phase changes;
in flight at most 0.538 s), the smallest 0.5000-0.5002 s; the
last WATCHDOG 0.00002-0.43 s before the fault's event. At P = 0.3 s (the test before) 2 of 5
runs, load 7.4-10.6, had a gap beyond the period (0.421 s and 0.356 s, the same stalls): a
systemd with that period would have killed a healthy companion on this machine, so the test
allowed gaps up to 1 s and did not check what systemd checks.
"""

from __future__ import annotations

import json
import os
import socket
import statistics
import struct
import subprocess
import time

from test_companion_support import ROOT, Processes, companion_cmd, free_udp_port, start_bridge

#: $WATCHDOG_USEC of the test, seconds (see the module docstring)
WATCHDOG_S = 1.0
#: vehicle seconds after the take-off at which the control loop hangs (--test-fault): in FLY.
#: The bridge runs in real time, so that this is ~12 s of wall clock after READY, some 20
#: watchdogs (in lockstep the flight ran at the machine's speed: with issue 21's kernels 12 s
#: of vehicle time passed in 1.5-2.9 s wall, 4-6 watchdogs, and the test needed 5)
HANG_AT_S = 10.3
#: Linux's SO_TIMESTAMPNS (also its control message's type); Python's socket module lacks the name
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
#: only a net for a broken companion: the lockstep flight reached the fault 10.6-30.6 s after
#: READY at load 8-13 (the flight's speed is the machine's), and READY itself took over 30 s
#: once (a fresh worktree compiling its bytecode at load 10)
DEADLINE_S = 180.0
#: silence awaited after the hang: 2 periods, and past the guard's trip on the stalled loop
#: (3 x --input-max-age = 3 s, companion/app/guard.py), whose hold request changes the phase:
#: that fed the watchdog once, 3.16 s after the hang, until set_phase fed it only in start-up
SILENCE_S = max(2 * WATCHDOG_S, 3.0 + 1.0)


def _recv(sock: socket.socket) -> tuple[float, str]:
    """One datagram and the kernel's time of its arrival (CLOCK_REALTIME, as ``time.time()``)."""
    data, anc, _, _ = sock.recvmsg(4096, socket.CMSG_SPACE(16))
    for level, typ, cdata in anc:
        if level == socket.SOL_SOCKET and typ == SO_TIMESTAMPNS:
            sec, nsec = struct.unpack("qq", cdata[:16])
            return sec + nsec * 1e-9, data.decode()
    raise AssertionError("no SO_TIMESTAMPNS on the datagram")


def _fault_time(events_path) -> float | None:
    """The fault event's time (``time.time()`` when the hung loop logged it), once on disk."""
    try:
        text = events_path.read_text()
    except FileNotFoundError:
        return None
    for line in text.splitlines():
        if '"kind": "fault"' in line:
            return json.loads(line)["t_utc"]
    return None


def test_ready_then_watchdog_from_the_loop_and_silence_when_the_loop_hangs(tmp_path):
    path = tmp_path / "notify"
    events_path = tmp_path / "log" / "events.jsonl"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    sock.bind(str(path))
    port = free_udp_port()
    env = dict(os.environ, NOTIFY_SOCKET=str(path), WATCHDOG_USEC=str(round(WATCHDOG_S * 1e6)))
    env.pop("WATCHDOG_PID", None)
    comp = subprocess.Popen(companion_cmd(f"udpin://127.0.0.1:{port}", tmp_path / "log", "--scenario", "hover",
                                          "--duration", "20", "--output", "rates", "--input-max-age", "1.0",
                                          "--test-mode", "--test-fault", f"hang@{HANG_AT_S:g}"),
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    bridge, _ = start_bridge([f"udpout://127.0.0.1:{port}"], None, scenario="hover", lockstep=False)
    got: list[tuple[float, str]] = []
    silent = False
    t_fault = None
    with Processes(comp, bridge):
        sock.settimeout(DEADLINE_S)
        got.append(_recv(sock))       # the first notification (READY once the link is open)
        # then read until SILENCE_S passes without a WATCHDOG after the loop hung; stop early if
        # one comes later than that (the loop is not what feeds it) or the companion ends
        sock.settimeout(WATCHDOG_S / 4)
        deadline = time.monotonic() + DEADLINE_S
        while time.monotonic() < deadline and comp.poll() is None:
            try:
                got.append(_recv(sock))
            except socket.timeout:
                pass
            last_wd = max((t for t, m in got if "WATCHDOG=1" in m), default=None)
            t_fault = t_fault or _fault_time(events_path)
            if t_fault is not None and last_wd is not None:
                if last_wd > t_fault + SILENCE_S:
                    break
                silent = time.time() - max(last_wd, t_fault) > SILENCE_S
                if silent:
                    break
        alive_while_silent = comp.poll() is None
    sock.close()
    msgs = [m for _, m in got]
    assert msgs[0].startswith("READY=1"), msgs[:3]
    assert any("STATUS=phase FLY" in m for m in msgs)  # it got to fly before the fault
    assert t_fault is not None, f"the loop never hung: {comp.stderr.read()[-2000:]}"
    watchdogs = [t for t, m in got if "WATCHDOG=1" in m]
    assert len(watchdogs) >= 5, msgs[:20]
    before = [t for t in watchdogs if t <= t_fault + 1e-3]
    after = [round(t - t_fault, 3) for t in watchdogs if t > t_fault + 1e-3]
    # no WATCHDOG once the loop hung (1 ms: the kernel's and time.time()'s readings of one clock)
    assert not after, f"WATCHDOG=1 {after} s after the control loop hung: not fed by the loop"
    assert silent and alive_while_silent     # SILENCE_S of silence; the process lives on: only the loop stopped
    gaps = [b - a for a, b in zip(before, before[1:])]
    stats = (f"median {statistics.median(gaps):.4f} s, min {min(gaps):.4f} s, max {max(gaps):.4f} s "
             f"over {len(gaps)} gaps, the last {t_fault - before[-1]:.4f} s before the hang, period {WATCHDOG_S} s")
    # systemd would have killed it (also between the last one and the hang, while the loop ran)
    assert max(gaps + [t_fault - before[-1]]) < WATCHDOG_S, stats
    assert min(gaps) >= WATCHDOG_S / 2 - 1e-3, stats                        # at most twice a period
    assert statistics.median(gaps) <= 0.55 * WATCHDOG_S, stats              # fed at about half the period

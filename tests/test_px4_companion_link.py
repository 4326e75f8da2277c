"""`companion fly` against the real PX4 v1.15 SITL (SIH, set to the F450), the link's own tests:
over a serial line, and the companion killed in flight. The serial flight on a PX4 on which
nothing has flown (``px4_sih_fresh``): PX4 SIH's EKF2 degrades over a module's flights (its
height drifted 0.6-1.2 m on later flights and the vehicle flew into the ground or never settled,
2026-12-17; docs/companion.md, "PX4 SIH"); the killed-companion flight after it on the same PX4
(it checks PX4's failsafe, not tracking).
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from companion.app.flight_figures import flight_figures
from test_companion_support import ROOT, companion_cmd, events
from test_px4_companion import (TRACK_MAX_M, TRACK_RMS_M, YAW_LOOP_GAINS, YAW_RES_BOUND_DEG,  # noqa: F401
                                _run, kill_in_flight,
                                yaw_error_beyond_estimator_move)

pytestmark = pytest.mark.px4


class PtyRelay:
    """Two pty pairs and a thread copying bytes between their master ends, as ``socat`` would:
    PX4 opens one slave end (``px4_end``), the companion the other (``companion_end``). Stopped
    by :meth:`close` (the thread watches a pipe, no polling sleep)."""

    def __init__(self):
        import os
        import threading
        import tty

        self._os = os
        self._pairs = []
        for _ in range(2):
            m, s = os.openpty()
            tty.setraw(s)
            self._pairs.append((m, s, os.ttyname(s)))
        self.px4_end, self.companion_end = self._pairs[0][2], self._pairs[1][2]
        self.bytes = [0, 0]
        self._stop_r, self._stop_w = os.pipe()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        import select

        os = self._os
        (m1, _, _), (m2, _, _) = self._pairs
        peer = {m1: (m2, 0), m2: (m1, 1)}
        while True:
            ready, _, _ = select.select([m1, m2, self._stop_r], [], [])
            if self._stop_r in ready:
                return
            for fd in ready:
                try:
                    data = os.read(fd, 65536)
                except OSError:       # the other side not open yet / closed
                    continue
                dst, i = peer[fd]
                self.bytes[i] += len(data)
                try:
                    os.write(dst, data)
                except OSError:
                    pass

    def close(self):
        self._os.write(self._stop_w, b"x")
        self._thread.join(5)
        for m, s, _ in self._pairs:
            for fd in (m, s):
                try:
                    self._os.close(fd)
                except OSError:
                    pass


def test_the_companion_flies_px4_over_a_serial_line_at_921600(px4_sih_pool, px4_sih_fresh, tmp_path):
    """PX4's own MAVLink instance on a serial device (a pty pair relayed to the companion's),
    921600 baud, Onboard mode: PX4 shares its serial TX budget (baud/20 = 46080 B/s) among its
    streams, so the control streams come slower than asked; the stream rule flies them (the
    controller's floor) and says so."""
    relay = PtyRelay()
    try:
        px4_sih_fresh.cmd("mavlink", "start", "-d", relay.px4_end, "-b", "921600", "-m", "onboard", "-Z")
        r, log_dir = _run(tmp_path, "serial", "--output", "rates", "--duration", "8",
                          link=f"serial://{relay.companion_end}:921600")
    finally:
        from sim_bridge.px4_sitl import Px4SitlError

        try:
            px4_sih_fresh.cmd("mavlink", "stop", "-d", relay.px4_end)
        except Px4SitlError:
            # "unable to stop instance 5": PX4 did not end its serial instance within its own
            # wait (2026-12-23, load 8-11, after a flight that had landed and disarmed; the test
            # failed on it): that PX4 is not reused, the next test gets a new one
            px4_sih_pool.close()
        finally:
            relay.close()
    assert r.returncode == 0, r.stderr[-3000:]
    assert relay.bytes[0] > 100_000 and relay.bytes[1] > 10_000, relay.bytes
    ev = events(log_dir)
    rates = next(e for e in ev if e["kind"] == "streams" and "rates" in e)["rates"]
    assert all(v >= 100 for k, v in rates.items() if k != "LOCAL_POSITION_NED"), rates
    figs = flight_figures(log_dir)
    # measured 2026-12-23, 5 flights: RMS 0.14-0.24 m, max 0.22-0.32 m; the UDP flights' bounds
    assert figs["pos_rms_m"] < TRACK_RMS_M and figs["pos_max_m"] < TRACK_MAX_M, figs
    assert figs["bank_peak_2s_deg"] < 16.0, figs           # as the UDP flights (5.4-10.8 deg measured)
    # yaw as in the UDP flights (test_px4_companion.py): the error EKF2's heading moves do not
    # explain, with the same fixed bounds (a serial flight on 2026-12-17 saw EKF2 move its
    # heading by 21.8 deg in flight: the raw RMS was 2.15, the peak 6.0 deg)
    y = yaw_error_beyond_estimator_move(log_dir, YAW_LOOP_GAINS["rates"])
    assert y["res_rms"] < YAW_RES_BOUND_DEG["rates"][0] and y["res_max"] < YAW_RES_BOUND_DEG["rates"][1], (y, figs)
    print("serial", json.dumps(rates), json.dumps({k: round(v, 3) for k, v in figs.items()}),
          json.dumps({k: round(v, 3) for k, v in y.items()}), file=sys.stderr)


def test_companion_killed_in_flight_px4_takes_its_offboard_loss_action_and_a_restart_keeps_off(px4_sih, tmp_path):
    """Real PX4 v1.15.3 (issue 14, item 6), over MAVLink: test_px4_companion.kill_in_flight (the
    same over DDS is test_px4_companion.py's, on that module's PX4 after its DDS flight)."""
    kill_in_flight("udpin://0.0.0.0:14540", ("--output", "rates"), tmp_path)

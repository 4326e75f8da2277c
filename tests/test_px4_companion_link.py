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
from test_px4_companion import (TRACK_MAX_M, TRACK_RMS_M, YAW_LOOP_RATE_1_S, YAW_RES_BOUND_DEG,  # noqa: F401
                                _phases, _px4_landed_after_each_test, _run, _tlog_commands, _tlog_sent,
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
    y = yaw_error_beyond_estimator_move(log_dir, YAW_LOOP_RATE_1_S["rates"])
    assert y["res_rms"] < YAW_RES_BOUND_DEG["rates"][0] and y["res_max"] < YAW_RES_BOUND_DEG["rates"][1], (y, figs)
    print("serial", json.dumps(rates), json.dumps({k: round(v, 3) for k, v in figs.items()}),
          json.dumps({k: round(v, 3) for k, v in y.items()}), file=sys.stderr)


@pytest.fixture(params=["mavlink", "dds"])
def companion_link(request, tmp_path_factory):
    """The companion's link to PX4 and its output: MAVLink (rates), or PX4's uXRCE-DDS bridge
    (thrust_torque; the agent started for the test, PX4 joined to it)."""
    if request.param == "mavlink":
        yield "udpin://0.0.0.0:14540", ("--output", "rates")
        return
    from sim_bridge.xrce_agent import XrceAgent, skip_reason, wait_for_px4

    why = skip_reason()
    if why is not None:
        pytest.skip(why)
    request.getfixturevalue("px4_sih")       # PX4 first: its bridge joins the agent by itself
    with XrceAgent(log_path=tmp_path_factory.mktemp("agent") / "agent.log"):
        wait_for_px4(60.0)
        yield "dds_sitl", ("--output", "thrust_torque")


def test_companion_killed_in_flight_px4_takes_its_offboard_loss_action_and_a_restart_keeps_off(
        px4_sih, companion_link, tmp_path):
    """Real PX4 v1.15.3 (issue 14, item 6; over DDS issue 26, item 2): the companion is SIGKILLed
    1 s into FLY (after the 1 m take-off). PX4 leaves OFFBOARD for COM_OBL_RC_ACT (0: Position)
    after COM_OF_LOSS_T (1 s) without a setpoint, in its own time (its GCS link's ATTITUDE clock,
    the mode asked for at each ATTITUDE; docs/mavlink spec: observed 1.0-1.5 s), whether the
    setpoints came over MAVLink or over DDS (PX4's commander watches offboard_control_mode, which
    either carries); a companion started again while PX4 flies refuses (exit 4) before sending a
    setpoint or a mode command. Then PX4 lands it (NAV_LAND)."""
    import asyncio
    import os
    import signal

    from companion.link import MavlinkLink
    from sim_bridge.px4_sitl import GCS_UDP_PORT

    link, output = companion_link
    log_a = tmp_path / "killed"

    async def main():
        gcs = await MavlinkLink.open(f"udpin://127.0.0.1:{GCS_UDP_PORT}", source_system=255, source_component=190)
        comp = await asyncio.create_subprocess_exec(*companion_cmd(link, log_a, "--duration", "30", *output),
                                                    cwd=str(ROOT), stdin=subprocess.DEVNULL,
                                                    stdout=subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE)
        t_att = 0
        try:
            while True:          # the companion's phase FLY begins after the take-off climb
                line = await asyncio.wait_for(comp.stderr.readline(), 90)
                assert line, "the companion ended before flying"
                if b"TAKEOFF -> FLY" in line or b"flight: flying" in line:
                    break
            t_fly = None
            while True:
                m = await gcs.recv(10)
                assert m is not None, "PX4 went silent"
                if m.get_type() == "ATTITUDE":
                    t_att = m.time_boot_ms
                    t_fly = t_fly or t_att
                    if t_att - t_fly >= 4000:      # 3 s climb + 1 s (the events line comes first)
                        break
            os.kill(comp.pid, signal.SIGKILL)
            await comp.wait()
            t_kill = t_att
            mode = None
            while True:
                m = await gcs.recv(10)
                assert m is not None, "PX4 went silent"
                if m.get_type() == "ATTITUDE":
                    t_att = m.time_boot_ms
                    # PX4 keeps its heartbeat at 1 Hz (it refuses a faster one), but answers a
                    # REQUEST_MESSAGE: the mode at the resolution of this link's ATTITUDE
                    gcs.send(gcs.mav.command_long_encode(1, 1, 512, 0, 0, 0, 0, 0, 0, 0, 0))
                elif m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and (m.custom_mode >> 16) & 0xFF != 6:
                    mode = ((m.custom_mode >> 16) & 0xFF, bool(m.base_mode & 128))
                    break
            t_fs = t_att
            again = await asyncio.create_subprocess_exec(*companion_cmd(link, tmp_path / "again", *output),
                                                         cwd=str(ROOT), stdin=subprocess.DEVNULL,
                                                         stdout=subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE)
            _, err = await asyncio.wait_for(again.communicate(), 60)
            # PX4 lands it, so the module's PX4 is on the ground and disarmed again
            gcs.send(gcs.mav.command_long_encode(1, 1, 21, 0, 0, 0, 0, float("nan"), float("nan"), float("nan"),
                                                 float("nan")))
            while True:
                m = await gcs.recv_match("HEARTBEAT", 60, condition=lambda h: h.get_srcComponent() == 1)
                assert m is not None
                if not m.base_mode & 128:
                    break
        finally:
            if comp.returncode is None:
                comp.kill()
            await gcs.close()
        return t_kill, t_fs, mode, again.returncode, err.decode(errors="replace")

    t_kill, t_fs, mode, rc, err = asyncio.run(asyncio.wait_for(main(), 240))
    print(f"PX4 offboard loss: last ATTITUDE before the kill t = {t_kill} ms, first heartbeat out of OFFBOARD "
          f"at t = {t_fs} ms (+{(t_fs - t_kill) * 1e-3:.3f} s), mode {mode}")
    assert mode == (3, True), mode                       # POSCTL, still armed
    # COM_OF_LOSS_T 1 s, then PX4's commander cycle and the mode's next report: 1.0-1.5 s seen,
    # 1.86 s once at load 2.5 (2026-12-17); 1.02-1.12 s in 4 runs at load 0.5-2 (2026-12-23). The
    # lower bound is the physics (the 1 s time-out less a sample), the upper the load's 1.86 s.
    assert 0.9 <= (t_fs - t_kill) * 1e-3 <= 2.0, (t_kill, t_fs)
    assert rc == 4 and "already armed" in err, err[-2000:]
    if link.startswith("udpin"):
        sent = [m for m in _tlog_sent(tmp_path / "again")]
        assert "SET_ATTITUDE_TARGET" not in sent and all(c == 512 for c in _tlog_commands(tmp_path / "again"))
    else:
        # the DDS writes are not in the side link's tlog: the phases say nothing was commanded
        from companion.app.flight_defs import COMMANDING

        assert not COMMANDING & set(_phases(tmp_path / "again")), _phases(tmp_path / "again")
    assert "disarmed" in px4_sih.cmd("commander", "status").lower()



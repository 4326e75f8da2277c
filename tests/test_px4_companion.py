"""`companion fly` against the real PX4 v1.15 SITL with its own simulator (SIH, set to the F450).

PX4 SIH (the ``px4_sih`` / ``px4_sih_fresh`` fixtures of conftest.Px4SihPool; its EKF takes
~34 s to align) runs in real time. The companion flies its default configuration (the paper's
circle, ndi_ftsmc) for 10 s in each PX4 mode it can use, lands and PX4 disarms (it disarms
itself after landing, COM_DISARM_LAND, and the companion disarms first); each of these flights
on a PX4 on which nothing has flown yet.
What each assertion guards is in docs/companion.md ("PX4 SIH").
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from companion.app.flight_figures import flight_figures
from test_companion_support import ROOT, companion_cmd, events

pytestmark = pytest.mark.px4

FLY_S = 10.0


@pytest.fixture(autouse=True)
def _px4_landed_after_each_test(px4_sih_pool):
    """A failed flight test leaves PX4 armed in its HOLD; the next would be refused ("already
    armed") and fail for that, not for itself. So after each test PX4 is landed and disarmed
    (NAV_LAND from its GCS port, sent again every 5 s, then its disarm awaited on the
    heartbeat); if it is still armed 90 s later the PX4 is stopped, and the next test gets a
    new one (Px4SihPool). The 90 s are a deadline of the loop itself, not an asyncio.wait_for
    around it: on Python 3.11 wait_for's cancellation is lost when the inner await completes at
    the same instant, which PX4's heartbeat stream made happen, and the teardown waited for
    ever (2026-12-23: twice, after a flight ended by a stale stream at load 12-17)."""
    yield
    px4_sih = px4_sih_pool.px4          # the one the test used (it may have started a new one)
    if px4_sih is None or "disarmed" in px4_sih.cmd("commander", "status").lower():
        return
    import asyncio

    from companion.link import MavlinkLink
    from sim_bridge.px4_sitl import GCS_UDP_PORT

    async def land() -> bool:
        gcs = await MavlinkLink.open(f"udpin://127.0.0.1:{GCS_UDP_PORT}", source_system=255, source_component=190)
        try:
            loop = asyncio.get_running_loop()
            deadline = loop.time() + 90.0
            next_cmd = 0.0
            nan = float("nan")
            while (now := loop.time()) < deadline:
                if now >= next_cmd:
                    gcs.send(gcs.mav.command_long_encode(1, 1, 21, 0, 0, 0, 0, nan, nan, nan, nan))
                    next_cmd = now + 5.0
                m = await gcs.recv_match("HEARTBEAT", min(5.0, deadline - now),
                                         condition=lambda h: h.get_srcComponent() == 1)
                if m is not None and not m.base_mode & 128:
                    return True
            return False
        finally:
            await gcs.close()

    if not asyncio.run(land()):
        px4_sih_pool.close()            # still armed: the next test starts a new PX4


def _run(tmp_path, name: str, *extra: str, timeout_s: float = 120.0, link: str = "udpin://0.0.0.0:14540"):
    log_dir = tmp_path / name
    cmd = companion_cmd(link, log_dir, *extra)
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s,
                       stdin=subprocess.DEVNULL)
    return r, log_dir


def _phases(log_dir) -> list[str]:
    return [e["new_phase"] for e in events(log_dir) if e["kind"] == "phase"]


def test_actuators_are_refused_by_px4_1_15_before_anything_flies(px4_sih, tmp_path):
    r, log_dir = _run(tmp_path, "actuators", "--output", "actuators", timeout_s=60)
    assert r.returncode == 4, r.stderr[-2000:]
    assert "PX4 1.15.3" in r.stderr and "SET_ACTUATOR_CONTROL_TARGET was removed in PX4 v1.14" in r.stderr
    assert "--output attitude or --output rates" in r.stderr
    phases = _phases(log_dir)
    assert "ARMING" not in phases and "OFFBOARD_REQ" not in phases and "PRESTREAM" not in phases
    # nothing was ever asked of the vehicle: no arm or mode command, no setpoint in the tlog
    from pymavlink import mavutil

    tlog = mavutil.mavlink_connection(str(log_dir / "flight.tlog"))
    sent = []
    while (m := tlog.recv_match()) is not None:
        if m.get_srcComponent() == 191:
            sent.append(m.get_type())
    assert "SET_ACTUATOR_CONTROL_TARGET" not in sent and "SET_ATTITUDE_TARGET" not in sent
    assert "disarmed" in px4_sih.cmd("commander", "status").lower()


# Each flight with a tracking figure on a PX4 on which nothing has flown (px4_sih_fresh): its
# EKF2 degrades over a module's flights (SIH, 2026-12-17 CI: on the third flight its height was
# 1 m off within 10 s, the DISTANCE_SENSOR read 0 cm while the EKF had the vehicle 1 m up, and
# the vehicle flew into the ground; on a second flight, under load, the vehicle stood 1.2 m
# below the EKF's origin, the take-off hold never settled and tracking was 1.05 m RMS;
# docs/companion.md, "PX4 SIH").
@pytest.mark.parametrize("output", ["rates", "attitude"])
def test_the_default_configuration_flies_px4_sih_takes_off_tracks_and_lands(px4_sih_fresh, tmp_path, output):
    r, log_dir = _run(tmp_path, output, "--output", output, "--duration", str(FLY_S))
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((log_dir / "summary.json").read_text())
    assert summary["end_reason"] == "landed and disarmed"
    assert summary["firmware"].startswith("PX4 1.15")
    phases = _phases(log_dir)
    # flight.takeoff auto: on PX4 a 1 m vertical take-off first, then the trajectory
    for p in ("PRESTREAM", "OFFBOARD_REQ", "ARMING", "TAKEOFF", "FLY", "LAND", "LANDED", "DONE"):
        assert p in phases, phases
    ev = events(log_dir)
    # the stream rule accepted what PX4 gives (it sends a stream only when its source updates)
    rates = next(e for e in ev if e["kind"] == "streams" and "rates" in e)["rates"]
    assert rates["LOCAL_POSITION_NED"] >= 50 and rates["ATTITUDE"] >= 125, rates
    anchor = summary["anchor"]
    assert anchor is not None and len(anchor["takeoff_ned_m"]) == 3

    figs = flight_figures(log_dir)
    assert figs["fly_s"] >= FLY_S - 0.1, figs
    # Anchored: the reference starts where the EKF has the vehicle (the EKF origin is not the
    # take-off point: without the anchor the circle started 6.5 m away and was refused). What is
    # left at t = 0 is the EKF's wander on the ground between the ground-height filter and now.
    assert figs["pos_err_t0_m"] < 0.3, figs
    # ... and at the vehicle's heading: no yaw step at take-off (SIH starts at a heading of a few
    # to 30 degrees).
    assert figs["yaw_err_t0_deg"] < 0.5, figs
    # PX4's land detector, not the controller's heuristic (which took the EKF's 0.1-0.3 m/s of
    # velocity noise on the ground for a lift-off and banked the vehicle on the ground):
    # while PX4 says "on the ground" the controller commands no tilt.
    assert figs["ground_cycles"] >= 1, figs
    assert figs["ground_tilt_cmd_max_deg"] < 0.5, figs
    # The first 2 s: the circle runs away at 1.26 m/s from t = 0 (the paper's start), so the
    # vehicle banks to catch up, limited by the take-off tilt rules; measured 7-22 deg.
    assert figs["bank_peak_2s_deg"] < 30.0, figs
    # No yaw ringing: it rang up to ±6-9 deg on PX4 SIH in 2026-12 (issue 9; sim_bridge.px4_sitl
    # now sets the F450's propeller torque, SIH_Q_MAX). A heading reset of PX4's EKF (a 6-16 deg
    # step of the measured yaw in one sample, about 1 m up) is followed by the reference, as PX4's
    # own position control does, not yawed back. EKF2 also moves its heading by 1-10 deg within
    # 1.5 s, unseen by the gyro, several seconds into every flight (yaw_est_step_max_deg): the yaw
    # error follows such a move before the loop closes, so the peak is bounded against it (a fixed
    # 8 deg bound failed about 1 run in 4 on it). Measured 2026-12-17, 9 flights: RMS 0.5-1.2 deg,
    # peak 1.7-4.3 deg, the estimator's move 6.2-9.7 deg. With SIH_Q_MAX at PX4's 0.1 N·m it rang
    # in rates (RMS 2.9 deg, peak-to-peak 11.5 deg; docs/companion.md), not in attitude (RMS
    # 0.8-1.0 deg, two flights on 2026-12-17).
    assert figs["yaw_err_rms_deg"] < 2.0, figs
    assert figs["yaw_err_max_deg"] < max(4.0, figs["yaw_est_step_max_deg"]) + 2.0, figs
    # Tracking on PX4's own estimate (no truth here), from 5 s on.
    assert figs["pos_rms_m"] < 0.6 and figs["pos_max_m"] < 1.2, figs
    print(output, json.dumps({k: round(v, 3) for k, v in figs.items()}), file=sys.stderr)


def _tlog_sent(log_dir):
    from test_companion_support import read_tlog

    return [m.get_type() for d, m in read_tlog(log_dir / "flight.tlog") if d == "tx"]


def _tlog_commands(log_dir):
    from test_companion_support import read_tlog

    return [m.command for d, m in read_tlog(log_dir / "flight.tlog") if d == "tx" and m.get_type() == "COMMAND_LONG"]


def test_params_push_and_diff_of_each_shipped_file_against_px4_sitl(px4_sih, tmp_path):
    """Real PX4 v1.15 SITL (its defaults: the flights above change no parameter; last in this
    module, as it changes them; it shares the module's PX4 instead of starting its own): the diff of each shipped file shows the
    rows the file changes and, as not on the vehicle, only the Pixhawk's serial/DDS
    parameters; the push (skipping those) writes, verifies and reports; then no row differs."""
    from sim_bridge.px4_sitl import OFFBOARD_UDP_PORT
    from test_params_cli import FIRMWARE_PARAMS, HARDWARE_ONLY, params_cli, read_qgc_params

    url = f"udpin://0.0.0.0:{OFFBOARD_UDP_PORT}"
    px4 = px4_sih
    if px4:
        for f in FIRMWARE_PARAMS:
            rows = read_qgc_params(f)
            r = params_cli("diff", str(f), "--link", url, "--retries", "3", "--timeout", "0.5")
            assert r.returncode == 1, r.stdout + r.stderr
            missing = {line.split(":")[1].split()[0] for line in r.stdout.splitlines()
                       if line.startswith("not on the vehicle")}
            assert missing <= HARDWARE_ONLY, r.stdout
            assert "the file says" not in r.stdout, r.stdout          # no type differs from PX4's
            r = params_cli("push", str(f), "--link", url, "--skip-missing", "--retries", "3", "--timeout", "0.5")
            assert r.returncode == 0 and "0 failed" in r.stdout, r.stdout + r.stderr
            r = params_cli("diff", str(f), "--link", url, "--retries", "3", "--timeout", "0.5")
            assert "0 differ" in r.stdout, r.stdout
            assert float(px4.param_get("COM_OF_LOSS_T")) == pytest.approx(
                next(x.value for x in rows if x.name == "COM_OF_LOSS_T"))

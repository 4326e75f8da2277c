"""The real PX4 v1.15.3 SITL flies the simulated F450 through `sim-bridge hil --lockstep`.

One session for the module (sim_bridge.px4_session.Px4HilSession: the bridge on TCP 4560 +
PX4 extsim with firmware_params/px4_sitl_f450.params, EKF aligned), then in order: PX4's EKF
on the bridge's sensors; PX4's own takeoff / hold / land / auto-disarm; the companion's short
flight on PX4's offboard port, scored against the bridge's truth brought into PX4's frame.
PX4 uses fixed ports (UDP 14540, TCP 4560): one PX4 per network namespace.
"""

from __future__ import annotations

import io
import sys

import numpy as np
import pytest

from sim_bridge.px4_session import (DEFAULT_PARAMS, DEFAULT_TRAJECTORY, Px4HilSession, fly_companion,
                                    fly_px4_modes, report_companion_flight)
from sim_bridge.runner import FlightLog

pytestmark = pytest.mark.px4

TAKEOFF_ALT_M = 2.0


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    s = Px4HilSession(tmp_path_factory.mktemp("px4_hil"), scenario="nominal", params_file=DEFAULT_PARAMS,
                      speed=1.0)      # the companion (wall clock) flies in this session too
    s.start()
    try:
        yield s
    finally:
        s.stop()


def test_px4_ekf_aligns_on_the_bridge_sensors(session):
    out = session.px4.cmd("ekf2", "status")
    assert "attitude: 1, local position: 1, global position: 1" in out
    # what PX4 made of the bridge's sensors: no sensor declared failed
    log = session.px4.log_text()
    assert "STALE" not in log and "timestamp error" not in log, session.px4.log_tail()
    assert session.px4.param_get("CA_ROTOR0_KM") == "0.0730"          # the F450 parameters are in


def test_px4_takes_off_holds_and_lands_in_its_own_modes(session):
    session.px4.param_set("MIS_TAKEOFF_ALT", TAKEOFF_ALT_M)
    r = fly_px4_modes(TAKEOFF_ALT_M, hold_s=3.0, timeout_s=120.0)
    session.px4_flight = r
    ev, lpos = r["events"], r["lpos"]
    assert {"armed", "hover", "land_cmd", "disarmed"} <= set(ev), ev
    z = lpos[:, 3]
    assert z.min() < -(TAKEOFF_ALT_M - 0.3)                       # PX4 saw itself climb
    assert abs(z[-1]) < 0.3                                       # ... and come back down


def test_companion_flies_px4_and_the_session_prints_the_mse_table(session):
    comp_dir = session.out_dir / "companion"
    cmd = [sys.executable, "-m", "companion.cli", "fly", "--link", "udpin://0.0.0.0:14540", "--output", "rates",
           "--trajectory", str(DEFAULT_TRAJECTORY), "--duration", "8", "--config", "configs/companion_px4_hil.yaml",
           "--log", str(comp_dir), "--no-plots", "--quiet", "--input-max-age", "1.0"]
    code = fly_companion(session, cmd)
    session.stop()                                                # the truth log is written now
    assert code == 0, (session.out_dir / "companion.out").read_text()[-2000:]
    out = io.StringIO()
    metrics = report_companion_flight(session, comp_dir, plots=False, out=out)
    text = out.getvalue()
    assert metrics is not None and "MSE (eq. 43)" in text and "true" in text, text
    align = metrics["frame_alignment"]
    # PX4's local origin is where its EKF started: the nominal circle's start, 6 m north
    assert np.allclose(align["offset_ned_m"], [6.0, 0.0, 0.0], atol=0.3), align
    mse = metrics["mse"]["true"]
    assert all(np.isfinite(mse[k]) and mse[k] < 1.0 for k in ("x", "y", "z")), mse

    # the truth of both flights: PX4's own left the ground and landed; the companion's too
    truth = FlightLog.load(session.truth_path)
    t, z = truth["t"], truth["pos"][:, 2]
    ground = np.asarray(truth["on_ground"], dtype=float).reshape(-1) > 0.5
    ev = session.px4_flight["events"]
    own = (t >= ev["armed"]) & (t <= ev["disarmed"])
    assert z[own].min() < -(TAKEOFF_ALT_M - 0.3) and ground[t <= ev["disarmed"]][-1]
    comp = t > ev["disarmed"] + 0.5
    assert (~ground[comp]).any() and ground[-1]
    # never beyond the companion's own tilt limit (45°, configs/companion.yaml; it would have
    # handed over and exited 3): measured peaks 20° (this branch) and 32° (merged with main's
    # companion take-off), both in the companion's take-off
    assert np.degrees(np.abs(truth["euler"][:, :2]).max()) < 45.0

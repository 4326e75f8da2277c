"""The real PX4 v1.15.3 SITL flies the simulated F450 through `sim-bridge hil --lockstep`.

One session for the module (sim_bridge.px4_session.Px4HilSession: the bridge on TCP 4560 +
PX4 extsim with firmware_params/px4_sitl_f450.params, EKF aligned), then in order: PX4's EKF
on the bridge's sensors; PX4's own takeoff / hold / land / auto-disarm; PX4's own position
control flying a short stretch of the circle (the baseline, --flight px4-position); the
companion's short flight on PX4's offboard port; both flights scored against the bridge's truth
brought into PX4's frame (the truth log is written when the session stops).
PX4 uses fixed ports (UDP 14540, TCP 4560): one PX4 per network namespace.
"""

from __future__ import annotations

import io
import json
import sys

import numpy as np
import pytest

from companion.app.signals import read_signal_csv
from companion.trajectories import load_trajectory_file
from sim_bridge.px4_position_flight import PositionFlightPlan
from sim_bridge.px4_session import (DEFAULT_PARAMS, DEFAULT_TRAJECTORY, Px4HilSession, fly_companion,
                                    fly_px4_modes, fly_px4_position, report_flight)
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


def test_px4_position_control_flies_the_anchored_circle_and_lands(session):
    traj, _, _ = load_trajectory_file(DEFAULT_TRAJECTORY)
    plan = PositionFlightPlan(traj, duration_s=6.0, takeoff_height_m=1.0, takeoff_time_s=3.0)
    pos_dir = session.out_dir / "px4_position"
    code = fly_px4_position(session, plan, pos_dir, quiet=True)
    summary = json.loads((pos_dir / "summary.json").read_text())
    assert code == 0, summary
    session.px4_position_dir = pos_dir
    ev = summary["events_t_s"]
    assert ev["armed"] < ev["fly"] < ev["land_cmd"] < ev["disarmed"], ev
    # the take-off phase (companion.takeoff): the 3 s climb, then a hold until PX4's estimate is
    # settled at the first point for 1 s (PX4's own take-off logic lags the climb), then the circle
    assert 4.0 - 0.05 <= ev["fly"] - ev["armed"] <= 3.0 + 15.0 + 0.05, ev
    # anchored at the take-off point: where PX4's estimate had the vehicle when it was armed
    # (after PX4's own take-off and landing, not its local origin), 1 m above the ground
    cols = read_signal_csv(pos_dir / "signals.csv")
    fly = cols["phase"] == "FLY"
    k_arm = int(np.argmax(cols["phase"] == "TAKEOFF"))
    meas0 = np.array([cols[f"meas_{a}"][k_arm] for a in "xyz"])
    ref0 = np.array([cols[f"ref_{a}"][fly][0] for a in "xyz"])
    assert np.allclose(ref0 - meas0, [0.0, 0.0, -1.0], atol=0.05), (ref0, meas0)
    assert np.allclose(summary["anchor"]["takeoff_ned_m"], meas0, atol=0.05)
    # the reference as sent is the circle's, moved there
    t = cols["t_traj_s"][fly]
    r = np.array([traj.sample(tt).pos_ned_m for tt in t[::100]])
    assert np.allclose(np.stack([cols[f"ref_{a}"][fly][::100] for a in "xyz"], axis=1) - r,
                       np.array(summary["anchor"]["offset_ned_m"]), atol=1e-9)
    assert t[0] < 0.05 and 5.9 < t[-1] <= 6.0         # vehicle seconds (one row per ATTITUDE received)


def test_companion_flies_px4_and_the_session_prints_the_mse_table(session):
    comp_dir = session.out_dir / "companion"
    cmd = [sys.executable, "-m", "companion.cli", "fly", "--link", "udpin://0.0.0.0:14540", "--output", "rates",
           "--trajectory", str(DEFAULT_TRAJECTORY), "--duration", "8", "--config", "configs/companion_px4_hil.yaml",
           "--log", str(comp_dir), "--no-plots", "--quiet", "--input-max-age", "1.0"]
    code = fly_companion(session, cmd)
    session.stop()                                                # the truth log is written now
    assert code == 0, (session.out_dir / "companion.out").read_text()[-2000:]
    out = io.StringIO()
    metrics = report_flight(session, comp_dir, plots=False, out=out)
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


def test_px4_position_flight_is_scored_like_the_companion(session):
    """After the session stopped (the truth log): PX4's position-control flight gets the same
    frame alignment and MSE table as the companion's."""
    pos_dir = getattr(session, "px4_position_dir", None)
    if pos_dir is None:
        pytest.skip("the PX4 position flight did not fly")
    out = io.StringIO()
    metrics = report_flight(session, pos_dir, plots=False, out=out)
    assert metrics is not None and "px4_position" in out.getvalue(), out.getvalue()
    assert np.allclose(metrics["frame_alignment"]["offset_ned_m"], [6.0, 0.0, 0.0], atol=0.3), metrics
    mse = metrics["mse"]
    assert 6.0 * 200 < mse["samples"] <= 6.0 * 250 + 1                 # the FLY cycles, ~6 s at ~250 Hz
    assert all(np.isfinite(mse[m][a]) for m in ("true", "estimated") for a in ("x", "y", "z", "phi", "theta"))
    # PX4's take-off logic leaves the ground late and the circle starts at 1.26 m/s: a lag, not
    # a divergence (measured 6 s: true MSE x, y, z 0.03, 0.002, 0.03 m^2)
    assert all(mse["true"][a] < 0.5 for a in ("x", "y", "z")), mse["true"]
    # PX4's own AUTO_LAND put it down and it disarmed
    truth = FlightLog.load(session.truth_path)
    ev = json.loads((pos_dir / "summary.json").read_text())["events_t_s"]
    t = truth["t"]
    ground = np.asarray(truth["on_ground"], dtype=float).reshape(-1) > 0.5
    assert (~ground[(t > ev["armed"]) & (t < ev["land_cmd"])]).any()
    assert ground[(t > ev["land_cmd"]) & (t <= ev["disarmed"])][-1]

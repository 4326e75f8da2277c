"""The HIL benchmark through real PX4, shortened (issue 22, item 3): `sim-bridge px4-matrix` on
Case C (8 m/s wind, Dryden gusts, the paper's noise at the companion's input, the 15 % heavier
and weaker vehicle), one seed, the companion in `rates`, in `thrust_torque` over PX4's
uXRCE-DDS bridge (issue 26), and stock PX4's position control on the same physics, 10 s of the
paper's circle after the take-off. Each cell is a whole px4-session
(its own PX4 SITL, bridge and relay), one at a time.

    ip netns exec NS bin/test tests/test_px4_matrix.py -s

Bounds from the measured spread (see MEASURED below); the full matrix (4 scenarios x 5 seeds x
3 flights, ~2.5 h) is docs/evaluation.md's, not the suite's.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from companion.app.signals import read_signals
from sim_bridge import px4_matrix as pm
from sim_bridge.runner import FlightLog

pytestmark = pytest.mark.px4

SEED = 2024
DURATION_S = 10.0
# Measured, 6 runs of this module (2026-12-24 05:10-05:35 UTC, load average 1-8, the companion
# and the noise relay under SCHED_FIFO; the last 3 with the lift-off fix of s4-liftoff): the
# companion's true MSE over the 10 s x 9.6e-3-1.8e-2, y 2.8-4.7e-3, z 0.9-4.6e-4 m^2; stock
# PX4's x 0.110-0.165, y 0.0217-0.0432, z 3.5-8.8e-5. Ratios x 0.060-0.107 (mean 0.078, sd
# 0.019), y 0.071-0.160 (mean 0.12, sd 0.033); bounds about mean + 4.5 sd: 0.16 and 0.27 (the
# issue's own target is 1/3). z is the other way round, 2.1-12.9x: the paper's height noise
# (sigma 0.14 m) is on the companion's input only (--noise-at controller), PX4's own controller
# reads its own estimate (docs/evaluation.md); the companion's z is bounded on its own (1.5x the
# largest seen).
# A fresh-clone CI run (the rest of the suite beside it, 2026-12-24 06:00) gave x 0.19: the
# companion's error grows with the machine's load (its wall-clock loop), stock PX4's does not;
# the bound is the issue's own target, 1/3 (7 runs: x 0.060-0.19, y 0.071-0.160).
# The companion's z moves with the load the same way: 2026-12-24, two runs of this module at once
# (each in its own network namespace) 4.6e-4 and 6.8e-4, and 7.9e-4 in a fresh-clone CI run,
# over the 0.9-4.6e-4 of the 6 runs above, with the same take-off (lift-off 1.03-1.21 s, peak
# tilt 6.7-15.7 deg in the 5-seed Case C cells before and after that day's lift-off change):
# bound 1.5x the largest, 1.2e-3 (without the position filter the paper's height noise alone is
# ~2e-2).
# A fresh-clone CI run of 2026-12-24 22:40 read 1.5e-3: most of it the frame alignment's, taken
# then from the companion's noisy input (its offset 3 cm off in z); aligned on PX4's ULog since
# (px4_session.score_flight), 2.5-2.9e-4 in the three runs after (two at once).
RATIO_MAX = {"x": 1 / 3, "y": 1 / 3}
COMPANION_Z_MSE_MAX = 1.2e-3
# thrust_torque over DDS, the same cell: 4 runs of this module (2026-12-24 11:25-11:45 UTC, load
# average 1-2, a second PX4 session beside it in another network namespace in 3 of them): true
# MSE x 2.09-2.43e-2, y 1.57-3.26e-3, z 1.60-8.27e-4 m^2; ratio to stock PX4 x 0.143-0.288 (mean
# 0.204, sd 0.064), y 0.032-0.099 (mean 0.063, sd 0.035). Over these 10 s, which start with the
# circle's entry step, the torque loop's x is about twice the rates cell's (1.0-1.3e-2): its
# gains (configs/gains/dds_torque.yaml, hand-picked) are slower; over 40 s the two are level
# (docs/evaluation.md, the HIL benchmark). Bounds: x, y about mean + 4.5 sd; z 1.5x the largest.
TORQUE_RATIO_MAX = {"x": 0.5, "y": 0.22}
TORQUE_Z_MSE_MAX = 1.25e-3
# the bridge on the wall clock, steps over a step (4 ms) late: 0.76 % and 1.24 % under SCHED_FIFO
# (the last 2 runs), 1.4-5.8 % before (default scheduling); a bridge that does not keep real
# time (lockstep on a companion's round trip ran at 0.1x) has most of its steps late
LATE_STEPS_MAX = 0.03


@pytest.fixture(scope="module")
def matrix(tmp_path_factory):
    out = tmp_path_factory.mktemp("px4_matrix")
    # the torque cell over DDS (~50 s more) only with PX4_EXTRA=1: the suite's 15 minutes
    flights = ["rates", *(["thrust_torque"] if os.environ.get("PX4_EXTRA") == "1" else []), "px4-position"]
    doc = pm.run_matrix(out, ["case_c"], [SEED], flights, DURATION_S, [],
                        timeout_s=400.0,
                        command="tests/test_px4_matrix.py")
    print(json.dumps(doc["table"], indent=1))
    doc["dir"] = {c["flight"]: out / pm.Cell(c["scenario"], c["seed"], c["flight"]).name for c in doc["cells"]}
    return doc


def test_every_cell_flies_scored_and_without_a_safety_trip(matrix):
    for c in matrix["cells"]:
        assert c["error"] is None, c
        assert c["mse_true"], c
        assert c["safety_trips"] == {}, c
    row = matrix["table"]["case_c"]["rates"]
    assert row["trips"] == 0 and row["failed"] == []


def test_the_companion_tracks_closer_than_stock_px4_in_wind_horizontally(matrix):
    row = matrix["table"]["case_c"]["rates"]
    for a, bound in RATIO_MAX.items():
        assert row["ratio_to_px4"][a] < bound, (a, row["ratio_to_px4"][a], bound)
    assert row["mse_true"]["z"]["mean"] < COMPANION_Z_MSE_MAX, row["mse_true"]["z"]


@pytest.mark.px4_extra
def test_the_torque_loop_over_dds_flies_case_c_through_px4s_allocator(matrix):
    """Issue 26: the NDI-FTSMC's torques through PX4's own allocator over its uXRCE-DDS bridge
    (px4-session --output thrust_torque: the agent, the bridge on the wall clock, the DDS relay
    with the paper's noise), on the same physics, wind, noise and seed as the rates cell."""
    row = matrix["table"]["case_c"]["thrust_torque"]
    assert row["trips"] == 0 and row["failed"] == []
    for a, bound in TORQUE_RATIO_MAX.items():
        assert row["ratio_to_px4"][a] < bound, (a, row["ratio_to_px4"][a], bound)
    assert row["mse_true"]["z"]["mean"] < TORQUE_Z_MSE_MAX, row["mse_true"]["z"]
    d = matrix["dir"]["thrust_torque"]
    s = json.loads((d / "companion" / "summary.json").read_text())
    assert s["link"].startswith("dds://0?namespace=relay") and s["output"] == "thrust_torque", s["link"]
    assert s["end_reason"] == "landed and disarmed", s["end_reason"]
    bridge = json.loads((d / "bridge_summary.json").read_text())
    # on the wall clock (PX4's allocator outputs only when a setpoint comes: no lockstep), and
    # kept up with it (LATE_STEPS_MAX)
    assert bridge["mode"] == "hil" and bridge["lockstep"] is False, bridge
    assert bridge["late_steps"] <= LATE_STEPS_MAX * bridge["steps"], bridge


# The paper's noise where the paper puts it (issue 22, item 1; was tests/test_px4_noise.py, a
# session of its own: folded in here to keep the suite's time). Measured, that module (nominal
# with Case C's noise, 5 runs, 2026-12-24): PX4's heading RMS against the truth while airborne
# 0.72-0.86 deg, position RMS x 0.018-0.019, y 0.010-0.012, z 0.003-0.004 m; the companion's p,
# q, r minus the truth 0.0194-0.0214 (rad/s)^2. This module's Case C cells (6 runs): heading
# 0.47-2.08 deg (the companion's flights; 2.08 with a second PX4 session on the 2 cores),
# 1.09-1.17 (stock PX4's), position <= 0.016, 0.011, 0.004 m, rates minus truth 0.0197-0.0207.
# Broken on purpose (noise_at="px4-imu", the noise in PX4's IMU as before issue 22): heading 8.6
# deg RMS, position 1.09, 1.66, 0.028 m, the companion's rates minus the truth 0.007-0.011: all
# three checks fail. Margins: heading 1.45x the largest seen, position 2x (x, y) and 3x (z).
# 2026-12-24: the ULog's frame alignment had taken PX4's position from its boot, before its EKF
# called it valid (truth minus PX4 z -1.5 to -1.9 m in the first second, -0.98 to -1.04 m after),
# and 3 of 13 Case C cells (rates and stock PX4's) read z RMS 0.084-0.093 m, failing in a
# fresh-clone CI run; on PX4's valid estimate only (Px4Ulog.position_ned_m(valid_only=True)) the
# 13 read z 0.0030-0.0082, x 0.012-0.019, y 0.009-0.014 m, so stock PX4's cell is held to them too.
HEADING_RMS_MAX_DEG = 3.0
POSITION_RMS_MAX_M = {"x": 0.04, "y": 0.04, "z": 0.012}
# the scenario's 0.02 plus what PX4's HIGHRES_IMU carries (the Pixhawk 6X gyro, 3e-7) and the
# sampling of the truth at the companion's measurement times (~2500 samples: sd 2.8 %)
RATE_VAR_RTOL = 0.12


def test_px4s_own_estimate_stays_on_the_truth_in_every_cell(matrix):
    for c in matrix["cells"]:
        assert c["px4_heading_rms_deg"] is not None and c["px4_heading_rms_deg"] < HEADING_RMS_MAX_DEG, c
        assert all(c["px4_position_rms_m"][a] < POSITION_RMS_MAX_M[a] for a in "xyz"), c
        print(f"\n{c['flight']}: PX4's position RMS {c['px4_position_rms_m']} m, heading {c['px4_heading_rms_deg']:.2f} deg")


#: per flight: the relay's messages (at least this many noised), the fields whose added
#: variance must be Case C's 0.02, one that must carry none (Case C's position noise is z only),
#: and the companion's loop rate (MAVLink 250 Hz, DDS 100 Hz)
RELAYS = {
    "rates": ({"HIGHRES_IMU": 2000, "LOCAL_POSITION_NED": 800},
              ("HIGHRES_IMU.xgyro", "HIGHRES_IMU.ygyro", "HIGHRES_IMU.zgyro", "LOCAL_POSITION_NED.z"),
              "LOCAL_POSITION_NED.x", 200),
    # the DDS relay (sim_bridge.dds_relay): sensor_combined and vehicle_odometry at PX4's 100 Hz
    "thrust_torque": ({"SensorCombined": 1000, "VehicleOdometry": 1000},
                      ("SensorCombined.gyro_rad[0]", "SensorCombined.gyro_rad[1]", "SensorCombined.gyro_rad[2]",
                       "VehicleOdometry.position[2]", "VehicleOdometry.angular_velocity[0]"),
                      "VehicleOdometry.position[0]", 80),
}


@pytest.mark.parametrize("flight", ["rates", pytest.param("thrust_torque", marks=pytest.mark.px4_extra)])
def test_the_relay_puts_the_papers_noise_on_the_companions_input(matrix, flight):
    counts, noisy, clean, rate_hz = RELAYS[flight]
    d = matrix["dir"][flight]
    r = json.loads((d / "measurement_noise.json").read_text())
    assert all(r["noised"][k] > n for k, n in counts.items()), r
    # measured 0.0192-0.0208 (HIGHRES_IMU ~5800 draws a 10 s run: sd 1.9 %; z ~2400: 2.9 %)
    for f in noisy:
        assert r["added_variance"][f] == pytest.approx(0.02, rel=0.1), r
    assert r["added_variance"].get(clean, 0.0) == 0.0                     # Case C's: z only
    # it reaches what the companion flew on: its logged p, q, r minus the bridge's truth at the
    # same vehicle time (PX4's clock is the simulation's: lockstep, or over DDS PX4's own
    # stamps, UXRCE_DDS_SYNCT 0), while flying
    cols = read_signals(d / "companion")
    truth = FlightLog.load(d / "bridge_truth.npz")
    fly = cols["phase"] == "FLY"
    t = np.asarray(cols["t_s"], dtype=float)[fly]
    assert len(t) > DURATION_S * rate_hz
    err = np.stack([np.asarray(cols[f"meas_{a}"], dtype=float)[fly] - np.interp(t, truth["t"], truth["rates"][:, j])
                    for j, a in enumerate("pqr")], axis=1)
    var = err.var(axis=0)
    print(f"\ncompanion's measured rates minus truth: variance {np.round(var, 5).tolist()} (rad/s)^2")
    assert np.allclose(var, 0.02, rtol=RATE_VAR_RTOL), var
    assert np.all(np.abs(err.mean(axis=0)) < 0.02), err.mean(axis=0)

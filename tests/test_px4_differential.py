"""The bridge held to PX4: one client script (sim_bridge.bridge.px4_probe, pymavlink) runs
against real PX4 v1.15.3 SIH with the F450 settings and against ``sim-bridge run``, and the
answers must agree: command acks, modes and their timing, the offboard-loss failsafe, arming
refusals, stream rates, parameter replies, and a ground station's flight in PX4's own modes
(takeoff, hold, DO_REPOSITION, Return, land, auto-disarm) with its timings and the land
descent profile.

Timings are on each vehicle's clock (the bridge runs at 2× real time). Tolerances come from
PX4's own spread over repeated runs on this machine and from the 1 Hz HEARTBEAT (a mode
change is seen up to 1 s late on both; PX4 refuses a faster HEARTBEAT). Differences that are
intended are listed in EXCEPTIONS, each with its reason (docs/bridge.md, "Where it differs").
"""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path

import pytest

from companion.vehicle import load_vehicle
from sim_bridge import loop_response as lr
from sim_bridge.bridge.px4_probe import record_bridge, record_px4

# one module: PX4 (EKF ~40 s, the script ~2.5 min) then the bridge (~1 min) in the first test
pytestmark = [pytest.mark.px4, pytest.mark.timeout(600)]

BRIDGE_SPEED = 2.0

#: the differences that remain on purpose (also in docs/bridge.md)
EXCEPTIONS = {
    "statustext": "PX4 v1.15 sent no STATUSTEXT on the onboard link in this script (it reports through "
                  "the events protocol); the bridge says why it refused something in a STATUSTEXT",
    "heartbeat_interval": "PX4 answers SET_MESSAGE_INTERVAL for HEARTBEAT with FAILED and stays at 1 Hz; "
                          "the bridge accepts it (its lockstep tests watch modes per control period)",
    "attitude_4ms": "SET_MESSAGE_INTERVAL 4 ms: PX4 SIH gives 195-241 Hz (its loop), the bridge 250 Hz",
}

# PX4's own spread, measured on this shared 2-core machine (load average 2.5-4 from the other
# jobs) over 10 runs, 2026-12-16 (docs/bridge.md): lift-off 3.65-5.0 s after arming, Hold
# 5.98-7.0 s (heartbeat-quantised), peak climb 0.82-1.0 m/s (first flight), 15 m reposition
# 7.7-15.2 s peaking at 3.9-4.2 m/s, Return from 15 m 48.0-57.5 s to disarm at 29.8-30.1 m,
# Return over home 8.0-12.0 s, descent 12-25 m 1.23-1.55 m/s. PX4 SIH runs in real time and
# flies slower when the machine is busy (its ATTITUDE clock shows no gaps then: it is the
# estimator and controllers that lag), so the tolerances are that spread.
# The bridge: 4.17, 5.94-6.0, 0.98-1.06, 7.6-7.8, 4.0, 45.2 (49.3 before the phase fix), 30.0-30.6, 7.0-8.0.
TOL_MODE_S = 1.5         # a mode change seen at the 1 Hz heartbeat + PX4's spread
TOL_LIFTOFF_S = 1.0
TOL_REPOSITION_S = 8.0
#: Return from 15 m: PX4's spread (9.5 s) + the bridge's shortfall below PX4's quickest (3 s)
TOL_RTL_S = 13.0
#: the bridge lands and disarms sooner than PX4 (over home 7-8 s vs 8-12 s): PX4's land
#: detector also waits for its thrust to wind down after touchdown; the bridge holds the
#: plant's ground contact LNDMC_TRIG_TIME only (docs/bridge.md)
LAND_SHORTFALL_MAX_S = 7.0
TOL_SPEED_M_S = 0.35


OUT = Path(__file__).resolve().parents[1] / "out"
#: PX4 SIH runs in real time; on an overloaded machine it falls behind (its ATTITUDE clock
#: shows gaps) and then flies slower than PX4 does (a 15 m reposition took 15 s instead of
#: 8-9 s, Return 56 s instead of 48-50 s, at load average 4 on 2 cores). Timings are only
#: compared when PX4 kept up.
MAX_PX4_GAP_MS = 60
MAX_PX4_GAPS_OVER_50MS = 10


def _save(name: str, rec: dict) -> dict:
    OUT.mkdir(exist_ok=True)
    (OUT / f"px4_differential_{name}.json").write_text(json.dumps(rec, indent=1))
    return rec


@pytest.fixture(scope="module", autouse=True)
def _bridge_recording():
    """The bridge's run of the script (53 s wall, 13 s of CPU at BRIDGE_SPEED), flown while
    PX4 starts and its EKF aligns (autouse: set up before px4_sih), not after PX4's run."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool:
        yield pool.submit(record_bridge, BRIDGE_SPEED)


@pytest.fixture(scope="module")
def px4(px4_sih):
    return _save("px4", record_px4(px4_sih))


@pytest.fixture(scope="module")
def bridge(_bridge_recording):
    return _save("bridge", _bridge_recording.result())


def _require_px4_real_time(px4):
    g = px4["attitude_gaps"]
    if g["max_ms"] > MAX_PX4_GAP_MS or g["over_50ms"] > MAX_PX4_GAPS_OVER_50MS:
        pytest.skip(f"PX4 SIH fell behind real time in this run (ATTITUDE gaps up to {g['max_ms']} ms, "
                    f"{g['over_50ms']} over 50 ms: the machine is overloaded), so its timings are not PX4's own")


def test_start_up_answers_match(px4, bridge):
    p, b = px4["probe"], bridge["probe"]
    assert b["boot_mode"] == p["boot_mode"] == "AUTO_LOITER"
    acks_p, acks_b = dict(p["acks"]), dict(b["acks"])
    # exception: HEARTBEAT interval (see EXCEPTIONS)
    assert acks_p.pop("set_message_interval_heartbeat_100ms") == "FAILED"
    assert acks_b.pop("set_message_interval_heartbeat_100ms") == "ACCEPTED"
    assert acks_b == acks_p
    assert b["mode_after_land_on_ground"] == p["mode_after_land_on_ground"]
    assert b["mode_after_rtl_on_ground"] == p["mode_after_rtl_on_ground"]
    assert p["heartbeat_hz_at_100ms"] == pytest.approx(1.0, abs=0.3)


def test_stream_rates_match(px4, bridge):
    p, b = px4["probe"], bridge["probe"]
    for name, hz in p["rates_hz"].items():
        assert b["rates_hz"][name] == pytest.approx(hz, rel=0.1, abs=0.6), name
    assert 180.0 <= p["attitude_hz_at_4ms"] <= 250.0               # 195-241 Hz measured
    assert 200.0 <= b["attitude_hz_at_4ms"] <= 251.0
    assert b["attitude_hz_default_again"] == pytest.approx(p["attitude_hz_default_again"], rel=0.05)


def test_parameter_replies_match(px4, bridge):
    p, b = px4["probe"], bridge["probe"]
    assert b["param_read_known"] == p["param_read_known"] == {"value": 2.5, "type": 9}
    assert b["param_read_unknown_answers"] == p["param_read_unknown_answers"] == 0
    # PARAM_SET with the wrong type: dropped, no PARAM_VALUE, value unchanged
    assert b["param_set_wrong_type"]["answers"] == p["param_set_wrong_type"]["answers"] == 0
    assert b["param_after_wrong_type"] == p["param_after_wrong_type"] == 2.5
    assert p["param_set_wrong_type"]["texts"] == []                     # exception: statustext
    assert any("REAL32" in t for t in b["param_set_wrong_type"]["texts"])


def test_offboard_and_its_loss_failsafe_match(px4, bridge):
    p, b = px4["probe"], bridge["probe"]
    assert p["acks"]["arm_offboard_no_stream"] == b["acks"]["arm_offboard_no_stream"] == "TEMPORARILY_REJECTED"
    assert p["arm_refusal_texts"] == []                                  # exception: statustext
    assert b["arm_refusal_texts"] == ["Arming denied: no offboard signal"]
    lp, lb = p["offboard_loss"], b["offboard_loss"]
    assert (lb["mode"], lb["armed"]) == (lp["mode"], lp["armed"]) == ("POSCTL", True)
    # the stream stops 0.5 s after a heartbeat: seen at 0.5 / 1.5 / 2.5 s; COM_OF_LOSS_T = 1 s
    assert lb["after_s"] == pytest.approx(lp["after_s"], abs=0.15)


def test_flight_acks_and_modes_match(px4, bridge):
    p, b = px4["flight"], bridge["flight"]
    assert b["acks"] == p["acks"]
    assert all(v == "ACCEPTED" for v in p["acks"].values())
    for leg in ("takeoff", "reposition", "rtl", "takeoff2", "rtl_at_home"):
        assert b[leg]["modes"] == p[leg]["modes"], leg


def test_takeoff_timing_matches(px4, bridge):
    _require_px4_real_time(px4)
    # lift-off on the first flight only: by the second PX4's altitude estimate drifts
    p, b = px4["flight"]["takeoff"], bridge["flight"]["takeoff"]
    assert b["to_liftoff_s"] == pytest.approx(p["to_liftoff_s"], abs=TOL_LIFTOFF_S)
    assert b["max_climb_m_s"] == pytest.approx(p["max_climb_m_s"], abs=TOL_SPEED_M_S)
    for leg in ("takeoff", "takeoff2"):
        p, b = px4["flight"][leg], bridge["flight"][leg]
        assert b["to_hold_s"] == pytest.approx(p["to_hold_s"], abs=TOL_MODE_S), leg
    # the first flight only: PX4's altitude estimate has drifted by the second (2.4-3.0 m)
    p, b = px4["flight"]["takeoff"], bridge["flight"]["takeoff"]
    assert b["alt_3s_later_m"] == pytest.approx(p["alt_3s_later_m"], abs=0.5)


def test_reposition_timing_matches(px4, bridge):
    _require_px4_real_time(px4)
    p, b = px4["flight"]["reposition"], bridge["flight"]["reposition"]
    assert b["to_0p5m_s"] == pytest.approx(p["to_0p5m_s"], abs=TOL_REPOSITION_S)
    assert b["max_ground_speed_m_s"] == pytest.approx(p["max_ground_speed_m_s"], abs=0.6)
    assert abs(b["alt_change_m"]) < 0.5 and abs(p["alt_change_m"]) < 0.5     # altitude NaN = keep
    assert abs(b["yaw_change_deg"]) < 30 and abs(p["yaw_change_deg"]) < 30   # yaw NaN = keep (PX4: 10-19°)


def test_return_and_land_profile_match(px4, bridge):
    p, b = px4["flight"], bridge["flight"]
    assert b["rtl"]["max_alt_m"] == pytest.approx(p["rtl"]["max_alt_m"], abs=1.5)    # RTL_RETURN_ALT
    _require_px4_real_time(px4)
    assert b["rtl"]["to_disarm_s"] == pytest.approx(p["rtl"]["to_disarm_s"], abs=TOL_RTL_S)
    # over home: no climb (the climb, not the height: PX4's estimate has drifted by the second flight)
    assert b["rtl_at_home"]["climb_m"] < 0.5 and p["rtl_at_home"]["climb_m"] < 0.5
    shortfall = p["rtl_at_home"]["to_disarm_s"] - b["rtl_at_home"]["to_disarm_s"]
    assert -1.0 <= shortfall <= LAND_SHORTFALL_MAX_S
    # the land descent: MPC_Z_VEL_MAX_DN high up, slowing between MPC_LAND_ALT1 and ALT2. Below
    # 5 m PX4's altitude estimate drifts by decimetres near touchdown (its "speed" there reads
    # 0.2-0.7 m/s from run to run), so that band is not compared.
    assert b["descent_m_s"]["12-25m"] == pytest.approx(p["descent_m_s"]["12-25m"], abs=TOL_SPEED_M_S)

    def mean_5_to_9(rec):
        v = [rec["descent_profile_m_s"][f"{k}-{k + 1}m"] for k in range(5, 9)]
        return sum(v) / len(v)
    assert mean_5_to_9(b) == pytest.approx(mean_5_to_9(p), abs=0.45)      # PX4: 0.71-0.92
    assert mean_5_to_9(b) < b["descent_m_s"]["12-25m"] - 0.3 and mean_5_to_9(p) < p["descent_m_s"]["12-25m"] - 0.3


# --------------------------------------------------------------------------- missions (issue 15)
# The same PX4 session (module-scoped px4_sih): the mission protocol script on both, then a
# ground station's mission (MAVSDK's mission plugin, PX4's GCS port 14550) downloaded and flown
# by the companion on PX4's offboard port. PX4 is on the ground and disarmed after the script above.

def test_mission_protocol_answers_as_px4(px4_sih):
    from sim_bridge.bridge import px4_mission_probe as mp

    p = _save("mission_px4", mp.record_px4(px4_sih))
    b = _save("mission_bridge", mp.record_bridge(BRIDGE_SPEED))
    # the requests (MISSION_REQUEST first, then MISSION_REQUEST_INT) and every ACK, count, item,
    # MISSION_CURRENT and mode answer the same; MISSION_CURRENT's rate (1 Hz, median interval on the vehicle clock) within 0.1 Hz
    assert b.pop("mission_current_rate_hz") == pytest.approx(p.pop("mission_current_rate_hz"), abs=0.1)
    b.pop("mission_current_intervals_ms"), p.pop("mission_current_intervals_ms")
    assert b == p
    assert p["upload"]["ack"] == "ACCEPTED" and p["download_matches_upload"]
    assert p["upload_unsupported_command"]["ack"] == "UNSUPPORTED"
    assert p["upload_unsupported_frame"]["ack"] == "UNSUPPORTED_FRAME"


def test_mavsdk_mission_on_px4_is_flown_by_the_companion(px4_sih, tmp_path):
    """MAVSDK uploads the mission to real PX4 (GCS port), the companion downloads and flies it.
    Until the reference waited at a waypoint for PX4's acceptance test (companion.mission.
    MissionProgress) the 0.5 m item was missed in 2 of 3 runs (tracking 0.35-0.7 m on PX4's EKF)."""
    pytest.importorskip("mavsdk")
    import subprocess
    import sys

    from mission_support import upload_with_mavsdk
    from test_bridge_mission import check_mission_flight, companion_mission_cmd
    from test_companion_support import ROOT, events

    up = upload_with_mavsdk("udpin://0.0.0.0:14550")
    assert len(up["downloaded"]) == len(up["sent"])
    log_dir = tmp_path / "companion"
    r = subprocess.run(companion_mission_cmd("udpin://0.0.0.0:14540", log_dir, "--mission", "vehicle"), cwd=ROOT,
                       capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    n = next(e for e in events(log_dir) if e["kind"] == "mission")["items"]
    summary, metrics = check_mission_flight(r.returncode, r.stdout, r.stderr, log_dir, n)
    assert summary["firmware"].startswith("PX4 1.15")
    print("mission on PX4 SIH:", r.stdout[-1500:], file=sys.stderr)

# ------------------------------------------------------------------ the inner loops
# (was tests/test_px4_loops.py, which started a PX4 SIH of its own; it shares this module's.)
# The bridge's emulated PX4 inner loops against real PX4 v1.15 (SIH, F450 plant).
# 
# One PX4 SIH for the module flies sim_bridge.loop_response.STEP_SEQUENCE (attitude steps of
# ±15° roll/pitch and 30° yaw, body-rate doublets of ±1.5 rad/s roll/pitch and ±1 rad/s yaw, in
# OFFBOARD through SET_ATTITUDE_TARGET); ``sim-bridge run --lockstep`` flies the same on the
# same plant (configs/vehicle/f450_sih.yaml). Tolerances from measurement (docs/bridge.md
# "inner loops vs PX4"), mean rise time per axis, bridge / PX4:
# 
# * PX4 itself varies from run to run (SIH in real time on a shared machine): roll 201-216 ms,
#   pitch 203-211, yaw 630-656 (three runs), p 60, q 63-64, r 79-80 (two runs);
# * the emulation now: roll 219, pitch 215, yaw 646, p 56, q 60, r 75 (deterministic);
# * the emulation before PX4's allocator and gyro filters: roll 189, pitch 188, yaw 494, p 87,
#   q 88, r 173.
# 
# So yaw steps within 12 % and rate steps within 25 % separate the two (before: yaw −22..−25 %,
# rates +37..+120 %; now: within 9 %); roll/pitch attitude steps get 15 %, a sanity bound only
# (before was −6..−12 %, inside PX4's own spread); 20 % since PX4 was seen at 189 ms.

# roll/pitch 20 %: PX4's own spread now reaches the emulation's 219/215 ms by 16 % (a quiet CI
# run of 2026-12-17: PX4 roll 189, pitch 191 ms; earlier runs 201-216)
RISE_TOL = {"roll": 0.2, "pitch": 0.2, "yaw": 0.12, "p": 0.25, "q": 0.25, "r": 0.25}   # of PX4's


@pytest.fixture(scope="module")
def recordings(px4_sih, px4, bridge):
    vehicle = load_vehicle("f450")
    for name, value in lr.sih_params_for(vehicle).items():
        px4_sih.param_set(name, value)
    hover = vehicle.hover_thrust_normalised
    # after the script's tests (px4, bridge: theirs done first): this leaves PX4 flying in its
    # OFFBOARD-loss failsafe, so it is the module's last use of PX4
    return asyncio.run(lr.record_px4(hover)), asyncio.run(lr.record_bridge(hover))


def test_rise_times_per_axis_match_px4(recordings):
    px4, bridge = recordings
    rp, rb = lr.mean_rise_by_axis(lr.step_metrics(px4)), lr.mean_rise_by_axis(lr.step_metrics(bridge))
    report = {k: (round(rp[k] * 1000), round(rb[k] * 1000)) for k in rp}
    for axis, tol in RISE_TOL.items():
        assert abs(rb[axis] / rp[axis] - 1.0) < tol, f"{axis}: rise ms PX4/bridge {report}"


def test_responses_agree_step_by_step(recordings):
    px4, bridge = recordings
    diff = dict(lr.response_difference(px4, bridge))
    for m in lr.step_metrics(bridge):
        # a sanity bound, measured: 0.008-0.02 of the step on attitude, 0.04-0.125 on rates (PX4's
        # gyro noise); the emulation before was 0.015-0.035 and 0.045-0.2
        limit = 0.04 if m.name.split()[0] in ("roll", "pitch", "yaw") else 0.2
        assert diff[m.name] < limit, f"{m.name}: RMS difference {diff[m.name]:.3f} of the step"
    for a, b in zip(lr.step_metrics(px4), lr.step_metrics(bridge)):
        assert math.isfinite(a.rise_s) and math.isfinite(b.rise_s), (a, b)
        # steady error: both track (deg on attitude, rad/s on rates)
        assert abs(b.steady_error) < (0.5 if "deg" in b.name else 0.15), b

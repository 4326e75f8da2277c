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

import pytest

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
    "attitude_4ms": "SET_MESSAGE_INTERVAL 4 ms: PX4 SIH gives 210-245 Hz (its loop), the bridge 250 Hz",
}

# PX4's own spread, measured on this (shared, loaded) machine over 3-5 runs (docs/bridge.md):
# lift-off 4.16-5.0 s after arming, Hold 5.98-6.99 s (heartbeat-quantised), peak climb
# 0.82-1.09 m/s, 15 m reposition 7.74-8.97 s peaking at 3.9-4.1 m/s, Return from 15 m
# 48.0-50.3 s to disarm at 29.8-30.0 m, Return over home 8.0-11.0 s. The bridge: 4.17-4.18,
# 5.98-6.0, 1.06, 7.62, 4.0, 49.3, 30.6, 7.0.
TOL_MODE_S = 1.5         # a mode change seen at the 1 Hz heartbeat + PX4's spread
TOL_LIFTOFF_S = 1.0
TOL_REPOSITION_S = 2.0
TOL_RTL_S = 5.0
#: over home the bridge lands 1-4 s sooner than PX4 (PX4's landing thrust ramp and land
#: detector on thrust are not modelled, only their ~1 s; docs/bridge.md)
TOL_RTL_HOME_S = 4.5
TOL_SPEED_M_S = 0.35


@pytest.fixture(scope="module")
def px4(px4_sih):
    return record_px4(px4_sih)


@pytest.fixture(scope="module")
def bridge():
    return record_bridge(BRIDGE_SPEED)


def test_start_up_answers_match(px4, bridge):
    p, b = px4["probe"], bridge["probe"]
    assert b["boot_mode"] == p["boot_mode"] == "AUTO_LOITER"
    acks_p, acks_b = dict(p["acks"]), dict(b["acks"])
    # exception: HEARTBEAT interval (see EXCEPTIONS)
    assert acks_p.pop("set_message_interval_heartbeat_100ms") == "FAILED"
    assert acks_b.pop("set_message_interval_heartbeat_100ms") == "ACCEPTED"
    assert acks_b == acks_p
    assert p["heartbeat_hz_at_100ms"] == pytest.approx(1.0, abs=0.3)


def test_stream_rates_match(px4, bridge):
    p, b = px4["probe"], bridge["probe"]
    for name, hz in p["rates_hz"].items():
        assert b["rates_hz"][name] == pytest.approx(hz, rel=0.1, abs=0.6), name
    assert 200.0 <= p["attitude_hz_at_4ms"] <= 250.0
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
    for leg in ("takeoff", "takeoff2"):
        p, b = px4["flight"][leg], bridge["flight"][leg]
        assert b["to_liftoff_s"] == pytest.approx(p["to_liftoff_s"], abs=TOL_LIFTOFF_S), leg
        assert b["to_hold_s"] == pytest.approx(p["to_hold_s"], abs=TOL_MODE_S), leg
        assert b["max_climb_m_s"] == pytest.approx(p["max_climb_m_s"], abs=TOL_SPEED_M_S), leg
    # the first flight only: PX4's altitude estimate has drifted by the second (2.4-3.0 m)
    p, b = px4["flight"]["takeoff"], bridge["flight"]["takeoff"]
    assert b["alt_3s_later_m"] == pytest.approx(p["alt_3s_later_m"], abs=0.5)


def test_reposition_timing_matches(px4, bridge):
    p, b = px4["flight"]["reposition"], bridge["flight"]["reposition"]
    assert b["to_0p5m_s"] == pytest.approx(p["to_0p5m_s"], abs=TOL_REPOSITION_S)
    assert b["max_ground_speed_m_s"] == pytest.approx(p["max_ground_speed_m_s"], abs=0.6)
    assert abs(b["alt_change_m"]) < 0.5 and abs(p["alt_change_m"]) < 0.5     # altitude NaN = keep
    assert abs(b["yaw_change_deg"]) < 30 and abs(p["yaw_change_deg"]) < 30   # yaw NaN = keep (PX4: 10-19°)


def test_return_and_land_profile_match(px4, bridge):
    p, b = px4["flight"], bridge["flight"]
    assert b["rtl"]["max_alt_m"] == pytest.approx(p["rtl"]["max_alt_m"], abs=1.5)    # RTL_RETURN_ALT
    assert b["rtl"]["to_disarm_s"] == pytest.approx(p["rtl"]["to_disarm_s"], abs=TOL_RTL_S)
    assert b["rtl_at_home"]["max_alt_m"] == pytest.approx(p["rtl_at_home"]["max_alt_m"], abs=0.5)
    assert b["rtl_at_home"]["to_disarm_s"] == pytest.approx(p["rtl_at_home"]["to_disarm_s"], abs=TOL_RTL_HOME_S)
    # the land descent: MPC_Z_VEL_MAX_DN high up, slowing between MPC_LAND_ALT1 and ALT2. Below
    # 5 m PX4's altitude estimate drifts by decimetres near touchdown (its "speed" there reads
    # 0.2-0.7 m/s from run to run), so that band is not compared.
    assert b["descent_m_s"]["12-25m"] == pytest.approx(p["descent_m_s"]["12-25m"], abs=0.2)

    def mean_5_to_9(rec):
        v = [rec["descent_profile_m_s"][f"{k}-{k + 1}m"] for k in range(5, 9)]
        return sum(v) / len(v)
    assert mean_5_to_9(b) == pytest.approx(mean_5_to_9(p), abs=0.3)
    assert mean_5_to_9(b) < b["descent_m_s"]["12-25m"] - 0.3 and mean_5_to_9(p) < p["descent_m_s"]["12-25m"] - 0.3

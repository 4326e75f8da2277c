"""The bridge held to PX4: one client script (sim_bridge.bridge.px4_probe, pymavlink) runs
against real PX4 v1.15.3 and against ``sim-bridge run``, and the answers must agree: command
acks, modes and their timing, the offboard-loss failsafe, arming refusals, stream rates,
parameter replies, and a ground station's flight in PX4's own modes (takeoff, hold,
DO_REPOSITION, Return, land, auto-disarm) with its timings and the land descent profile.

PX4 flies the bridge's own F450 here (``sim-bridge hil --lockstep``, PX4 SITL extsim, both with
firmware_params/px4_sitl_f450.params): the same plant, sensors and parameters on both sides,
so what differs is the autopilot, which is what the test is about. In lockstep PX4's clock is
the simulator's, so PX4's timings are its own whatever the machine's load. PX4 SIH ran in real
time and under load its controllers fell behind its plant (v1.15's SIH lockstep loop does not
wait for them): a 15 m reposition took 25.7 s in CI against 7.7-15.2 s on a quiet machine, and
its land descent did not slow between MPC_LAND_ALT1 and ALT2. The companion's own flights on PX4
SIH (an independent plant) are tests/test_px4_companion*.py.

Timings are on each vehicle's clock (both run at 2× real time for the script; the inner-loop
steps and the companion's mission flight at 1×: their clients answer on the wall clock).
Differences that are intended are listed in EXCEPTIONS, each with its reason (docs/bridge.md,
"Where it differs").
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
from sim_bridge.px4_session import DEFAULT_PARAMS, Px4HilSession

pytestmark = [pytest.mark.px4, pytest.mark.timeout(600)]

BRIDGE_SPEED = 2.0
SCENARIO = "hover"
VEHICLE = "f450"

#: the differences that remain on purpose (also in docs/bridge.md)
EXCEPTIONS = {
    "statustext": "PX4 v1.15 sent no STATUSTEXT on the onboard link in this script (it reports through "
                  "the events protocol); the bridge says why it refused something in a STATUSTEXT",
    "heartbeat_interval": "PX4 answers SET_MESSAGE_INTERVAL for HEARTBEAT with FAILED and stays at 1 Hz; "
                          "the bridge accepts it (its lockstep tests watch modes per control period)",
    "attitude_4ms": "SET_MESSAGE_INTERVAL 4 ms: PX4 gives 224-227 Hz (its mavlink thread), the bridge 250 Hz "
                    "(once per 4 ms control period)",
    "takeoff": "on the same plant the emulated takeoff lifts off 1.4 s before PX4 (4.65 against 6.0 s after "
               "arming) and reaches Hold 2 s sooner: PX4's TakeoffHandling/land detector hold the thrust "
               "back longer than the emulation's ramp; not modelled yet",
}

TOL_MODE_S = 1.5         # a mode change seen at the 1 Hz heartbeat (up to 1 s late on both) + margin
#: exception "takeoff": how much sooner than PX4 the bridge lifts off / reaches Hold (measured 1.4 / 2.0 s)
LIFTOFF_LEAD_S = (0.5, 2.0)
HOLD_LEAD_S = (0.5, 3.0)
TOL_REPOSITION_S = 1.5
TOL_RTL_S = 6.0
#: the bridge lands and disarms sooner than PX4: PX4's land detector also waits for its thrust
#: to wind down after touchdown; the bridge holds the plant's ground contact LNDMC_TRIG_TIME only
LAND_SHORTFALL_MAX_S = 7.0
TOL_SPEED_M_S = 0.35


OUT = Path(__file__).resolve().parents[1] / "out"


def _save(name: str, rec: dict) -> dict:
    OUT.mkdir(exist_ok=True)
    (OUT / f"px4_differential_{name}.json").write_text(json.dumps(rec, indent=1))
    return rec


class _HilSessions:
    """The module's PX4 (``Px4HilSession``: the bridge's F450 + PX4 extsim), at the speed a
    test needs; one at a time (PX4's fixed ports), started again when the speed changes."""

    def __init__(self, base: Path):
        self.base = base
        self.session: Px4HilSession | None = None
        self.speed: float | None = None
        self.vehicle: str | None = None

    def at(self, speed: float, vehicle: str = VEHICLE) -> Px4HilSession:
        if self.session is None or (self.speed, self.vehicle) != (speed, vehicle):
            self.close()
            s = Px4HilSession(self.base / f"{vehicle}_speed_{speed:g}", scenario=SCENARIO, vehicle=vehicle,
                              params_file=DEFAULT_PARAMS, speed=speed)
            s.start()
            self.session, self.speed, self.vehicle = s, speed, vehicle
        return self.session

    def close(self) -> None:
        if self.session is not None:
            self.session.stop()
            self.session = None


@pytest.fixture(scope="module")
def hil(tmp_path_factory):
    h = _HilSessions(tmp_path_factory.mktemp("px4_differential"))
    try:
        yield h
    finally:
        h.close()


@pytest.fixture(scope="module", autouse=True)
def _bridge_recording():
    """The bridge's run of the script (~75 s wall at BRIDGE_SPEED), flown while PX4 starts and
    flies its own (autouse: set up before hil)."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool:
        yield pool.submit(record_bridge, BRIDGE_SPEED, SCENARIO, params_file=DEFAULT_PARAMS)


@pytest.fixture(scope="module")
def px4(hil):
    return _save("px4", record_px4(hil.at(BRIDGE_SPEED).px4))


@pytest.fixture(scope="module")
def bridge(_bridge_recording):
    return _save("bridge", _bridge_recording.result())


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
    # exception attitude_4ms
    assert 200.0 <= p["attitude_hz_at_4ms"] <= 250.0               # 226.5 measured
    assert 245.0 <= b["attitude_hz_at_4ms"] <= 251.0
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
    # COM_OBL_RC_ACT 5 (Hold) in firmware_params/px4_sitl_f450.params, which both load
    assert (lb["mode"], lb["armed"]) == (lp["mode"], lp["armed"]) == ("AUTO_LOITER", True)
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
        # exception "takeoff": the bridge lifts off and reaches Hold sooner, by a measured lead
        assert LIFTOFF_LEAD_S[0] <= p["to_liftoff_s"] - b["to_liftoff_s"] <= LIFTOFF_LEAD_S[1], leg
        assert HOLD_LEAD_S[0] <= p["to_hold_s"] - b["to_hold_s"] <= HOLD_LEAD_S[1], leg
        assert b["max_climb_m_s"] == pytest.approx(p["max_climb_m_s"], abs=TOL_SPEED_M_S), leg
    p, b = px4["flight"]["takeoff"], bridge["flight"]["takeoff"]
    assert b["alt_3s_later_m"] == pytest.approx(p["alt_3s_later_m"], abs=0.5)


def test_reposition_timing_matches(px4, bridge):
    p, b = px4["flight"]["reposition"], bridge["flight"]["reposition"]
    assert b["to_0p5m_s"] == pytest.approx(p["to_0p5m_s"], abs=TOL_REPOSITION_S)
    assert b["max_ground_speed_m_s"] == pytest.approx(p["max_ground_speed_m_s"], abs=0.5)
    assert abs(b["alt_change_m"]) < 0.5 and abs(p["alt_change_m"]) < 0.5     # altitude NaN = keep
    assert abs(b["yaw_change_deg"]) < 30 and abs(p["yaw_change_deg"]) < 30   # yaw NaN = keep (PX4: 10-19°)


def test_return_and_land_profile_match(px4, bridge):
    p, b = px4["flight"], bridge["flight"]
    assert b["rtl"]["max_alt_m"] == pytest.approx(p["rtl"]["max_alt_m"], abs=1.5)    # RTL_RETURN_ALT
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
# The module's PX4 (at 2× for the protocol script, then at 1× for the companion, which flies on
# the wall clock): the mission protocol script on both, then a ground station's mission
# (MAVSDK's mission plugin, PX4's GCS port 14550) downloaded and flown by the companion on PX4's
# offboard port. PX4 is on the ground and disarmed after the script above.

def test_mission_protocol_answers_as_px4(hil):
    from sim_bridge.bridge import px4_mission_probe as mp

    p = _save("mission_px4", mp.record_px4(hil.at(BRIDGE_SPEED).px4))
    b = _save("mission_bridge", mp.record_bridge(BRIDGE_SPEED, SCENARIO))
    # the requests (MISSION_REQUEST first, then MISSION_REQUEST_INT) and every ACK, count, item,
    # MISSION_CURRENT and mode answer the same; MISSION_CURRENT's rate (1 Hz, median interval on the vehicle clock) within 0.1 Hz
    assert b.pop("mission_current_rate_hz") == pytest.approx(p.pop("mission_current_rate_hz"), abs=0.1)
    b.pop("mission_current_intervals_ms"), p.pop("mission_current_intervals_ms")
    assert b == p
    assert p["upload"]["ack"] == "ACCEPTED" and p["download_matches_upload"]
    assert p["upload_unsupported_command"]["ack"] == "UNSUPPORTED"
    assert p["upload_unsupported_frame"]["ack"] == "UNSUPPORTED_FRAME"


def test_mavsdk_mission_on_px4_is_flown_by_the_companion(hil, tmp_path):
    """MAVSDK uploads the mission to real PX4 (GCS port), the companion downloads and flies it.
    Until the reference waited at a waypoint for PX4's acceptance test (companion.mission.
    MissionProgress) the 0.5 m item was missed in 2 of 3 runs (tracking 0.35-0.7 m on PX4's EKF)."""
    pytest.importorskip("mavsdk")
    import subprocess
    import sys

    from mission_support import upload_with_mavsdk
    from test_bridge_mission import check_mission_flight, companion_mission_cmd
    from test_companion_support import ROOT, events

    from sim_bridge.px4_session import DEFAULT_COMPANION_CONFIG

    hil.at(1.0)
    up = upload_with_mavsdk("udpin://0.0.0.0:14550")
    assert len(up["downloaded"]) == len(up["sent"])
    log_dir = tmp_path / "companion"
    r = subprocess.run(companion_mission_cmd("udpin://0.0.0.0:14540", log_dir, "--mission", "vehicle",
                                             "--config", str(DEFAULT_COMPANION_CONFIG)), cwd=ROOT,
                       capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    n = next(e for e in events(log_dir) if e["kind"] == "mission")["items"]
    summary, metrics = check_mission_flight(r.returncode, r.stdout, r.stderr, log_dir, n)
    assert summary["firmware"].startswith("PX4 1.15")
    print("mission on PX4 (HIL):", r.stdout[-1500:], file=sys.stderr)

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
def recordings(hil, px4, bridge):
    hover = load_vehicle(VEHICLE).hover_thrust_normalised
    # after the script's tests (px4, bridge: theirs done first): this leaves PX4 flying in its
    # OFFBOARD-loss failsafe, so it is the module's last use of PX4
    # the F450 without rotor inertia and quadratic drag (configs/vehicle/f450_sih.yaml), as the
    # loops were fitted: on the full F450 the bridge's yaw-rate steps "rise" in 12 ms against
    # PX4's 67 ms on the same plant (not understood yet; the bridge reports the raw gyro rate in
    # ATTITUDE where PX4 reports its filtered one, and the rotors' reaction torque kicks the raw one)
    hil.at(1.0, lr.BRIDGE_VEHICLE)
    return (asyncio.run(lr.record_px4(hover)),
            asyncio.run(lr.record_bridge(hover, ("--load-params", str(DEFAULT_PARAMS)), vehicle=lr.BRIDGE_VEHICLE)))


def test_rise_times_per_axis_match_px4(recordings):
    px4, bridge = recordings
    rp, rb = lr.mean_rise_by_axis(lr.step_metrics(px4)), lr.mean_rise_by_axis(lr.step_metrics(bridge))
    report = {k: (round(rp[k] * 1000), round(rb[k] * 1000)) for k in rp}
    _save("loops_rise_ms", report)          # {axis: (PX4, bridge)}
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

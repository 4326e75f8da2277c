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
    "attitude_4ms": "SET_MESSAGE_INTERVAL 4 ms: PX4 gives 224-249 Hz (its mavlink thread), the bridge 250 Hz "
                    "(once per 4 ms control period)",
    "takeoff": "on the same plant the emulated takeoff lifts off 1.4 s before PX4 (4.65 against 6.05-6.1 s "
               "after arming) and reaches Hold 2 s sooner: PX4's TakeoffHandling/land detector hold the "
               "thrust back longer than the emulation's ramp; not modelled yet",
}

# The flight's bounds (test_takeoff_timing_matches .. test_return_and_land_profile_match) come
# from RUNS runs of this module on 2026-12-23 (`ip netns exec NS python -m pytest
# tests/test_px4_differential.py`, load average 7-16 on the 2 shared cores), PX4's side also from
# the runs with a broken bridge below (they do not change PX4's flight): PX4 flies the bridge's
# plant in lockstep, so its timings are its own whatever the load and repeat to a few position
# samples; the bridge (2x real time, no lockstep for this script) repeats as closely but for the
# client's latency on its clock. Each band is the measured min..max of (bridge - PX4) -- PX4's
# spread and the bridge's together, around the known bridge-PX4 difference (docs/bridge.md) --
# widened by the margin its comment gives: LOCAL_POSITION_NED comes at 30 Hz on both (0.033 s
# on each), speeds and Return times are rounded to 0.1 by the probe, modes are seen in the 1 Hz
# HEARTBEAT. The old emulations fail them (each put back in a worktree, 2026-12-23):
# XY_BRAKE_FRACTION 0.2 (before 2556c52) flew the reposition 0.65 s slower than PX4 at 3.9 m/s
# and the Return 2.6 s quicker; the land detector's 0.3 s (before 69647f6, not LNDMC_TRIG_TIME)
# disarmed 4.6 s / 2.0 s before PX4 on Return / over home. The bounds before (+-1.5 s, +-6 s,
# -1..7 s) passed both but for the first's peak speed.
RUNS = 5

#: exception "takeoff": how much sooner than PX4 the bridge lifts off (0.3 m above the ground)
#: and reaches Hold, s, both takeoffs: measured 1.39-1.46 and 1.98-2.25 (PX4 6.05-6.10 /
#: 8.95-8.99 s after arming, the bridge 4.64-4.66 / 6.74-6.99; six runs for these: the five and
#: the XY_BRAKE_FRACTION one below, whose break does not touch the takeoff). Margin 0.15 s: two
#: position samples, and the bridge's NAV_TAKEOFF came up to 0.17 s after the arming ack on its
#: clock under load (0.01-0.05 s otherwise; it runs at 2x the wall clock). Hold is seen in the
#: 1 Hz HEARTBEAT, whose phase to the arming moves with the client's latency: the bridge's Hold
#: read 6.74 s (at the switch, 1.72 m) to 6.99 s (1.85 m), hence the wider band
LIFTOFF_LEAD_S = (1.25, 1.6)
HOLD_LEAD_S = (1.85, 2.4)
#: bridge - PX4, peak climb rate in the takeoffs (m/s; measured +0.03..+0.04: PX4 0.76-0.77, the
#: bridge 0.80) and the height 3 s after Hold (m; +0.09..+0.10: PX4 2.39-2.40, the bridge 2.49);
#: margins 0.05 m/s (PX4's EKF velocity, the probe rounds to 0.01) and 0.1 m (PX4's altitude estimate)
CLIMB_DIFF_M_S = (-0.02, 0.09)
ALT_3S_DIFF_M = (0.0, 0.2)
#: bridge - PX4, the 15 m reposition: to 0.5 m and < 0.3 m/s (s; measured -0.43..-0.37: PX4
#: 7.02-7.12, the bridge 6.65-6.67; margin 0.15 s as the takeoff's), its peak ground speed (m/s;
#: -0.3 in every run: PX4 5.0, the bridge 4.7, rounded to 0.1 by the probe, hence 0.15). The
#: braking before 2556c52 (XY_BRAKE_FRACTION 0.2) took 7.8 s at 3.9 m/s
REPOSITION_DIFF_S = (-0.58, -0.22)
REPOSITION_SPEED_DIFF_M_S = (-0.45, -0.15)
#: how much sooner than PX4 the bridge is disarmed after a Return from 15 m away / over home (s).
#: The disarm instant is where the motor outputs fall to their disarmed values (SERVO_OUTPUT_RAW
#: at 50 Hz: 1000-1002 -> 900 on PX4, 1000 -> 900 on the bridge), inside the bracket of PX4's
#: 1 Hz HEARTBEAT: read from the heartbeat alone, a disarm moving across one of PX4's heartbeats
#: moved the lead by a whole second (2.7 against 3.6 in two fresh-clone runs of 2026-12-24).
#: Measured 2026-12-24, 4 runs: PX4 46.97-47.09 / 7.16 s, the bridge 43.63 / 6.58 s (the
#: heartbeat read 47.9-48.0 / 8.0 and 44.3 / 7.0); leads 3.34-3.46 and 0.58; margins 0.2 s (PX4's
#: own spread is 0.12 s) and 0.15 s. PX4's land detector also waits for its thrust to wind down
#: after touchdown; the bridge holds the plant's ground contact LNDMC_TRIG_TIME (1 s) only: its
#: 0.3 s before 69647f6 disarmed 0.7 s sooner, and that break fails both bands.
RTL_LEAD_S = (3.14, 3.66)
HOME_LEAD_S = (0.43, 0.73)
#: bridge - PX4, the land descent's median speed over 5-9 m above the ground (m/s; measured
#: +0.032..+0.035: PX4 1.018-1.022, the bridge 1.050-1.057; margin 0.05)
DESCENT_5_9_DIFF_M_S = (-0.02, 0.09)


def _within(value: float, band: tuple[float, float], what: str) -> None:
    assert band[0] <= value <= band[1], f"{what}: {value:.3f} outside {band}"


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
    # exception attitude_4ms: messages counted per vehicle second over 2 s. At most one per 4 ms
    # on either (+1 Hz for the window's ends). Measured 2026-12-23 over RUNS runs: PX4 240.5-249,
    # the bridge 249.5-250 (224.5-227 on 2026-12-17). A count shows only what the client got:
    # under load (13 on 2 cores) the client lost a burst of ATTITUDE (a 76 ms gap on the vehicle
    # clock, 241 Hz, though the bridge sends every period: late, it ticks back to back and skips
    # time only beyond 0.25 s), so a run whose client saw a gap over 50 ms in its 100 Hz ATTITUDE
    # does not bound the rate from below.
    assert p["attitude_hz_at_4ms"] <= 251.0 and b["attitude_hz_at_4ms"] <= 251.0
    if px4["attitude_gaps"]["over_50ms"] == 0:
        assert p["attitude_hz_at_4ms"] >= 220.0
    if bridge["attitude_gaps"]["over_50ms"] == 0:
        assert b["attitude_hz_at_4ms"] >= 245.0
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
    # issue 24: OFFBOARD asked for again while in it (armed, streaming) is acknowledged, and the
    # failsafe's vehicle, armed on the ground, lands and disarms on NAV_LAND
    assert p["acks"]["offboard_again_in_offboard"] == b["acks"]["offboard_again_in_offboard"] == "ACCEPTED"
    fp, fb = p["land_after_failsafe"], b["land_after_failsafe"]
    assert fp["disarmed_after_s"] is not None and fb["disarmed_after_s"] is not None, (fp, fb)
    # PX4 then returns to the user's last armable mode (OFFBOARD), not the failsafe's or Land
    # (UserModeIntention::onDisarm); measured 2026-12-24: Land, then "OFFBOARD disarmed" on both,
    # disarmed 6.3 and 6.4 s after NAV_LAND on PX4, 6.5 s on the bridge (two runs)
    assert fb["modes"] == fp["modes"] == ["AUTO_LAND", "OFFBOARD disarmed"], (fp, fb)
    assert fb["disarmed_after_s"] == pytest.approx(fp["disarmed_after_s"], abs=0.5), (fp, fb)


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
        _within(p["to_liftoff_s"] - b["to_liftoff_s"], LIFTOFF_LEAD_S, f"{leg}: lift-off lead")
        _within(p["to_hold_s"] - b["to_hold_s"], HOLD_LEAD_S, f"{leg}: Hold lead")
        _within(b["max_climb_m_s"] - p["max_climb_m_s"], CLIMB_DIFF_M_S, f"{leg}: peak climb, bridge - PX4")
    p, b = px4["flight"]["takeoff"], bridge["flight"]["takeoff"]
    _within(b["alt_3s_later_m"] - p["alt_3s_later_m"], ALT_3S_DIFF_M, "height 3 s after Hold, bridge - PX4")


def test_reposition_timing_matches(px4, bridge):
    p, b = px4["flight"]["reposition"], bridge["flight"]["reposition"]
    _within(b["to_0p5m_s"] - p["to_0p5m_s"], REPOSITION_DIFF_S, "reposition time, bridge - PX4")
    _within(b["max_ground_speed_m_s"] - p["max_ground_speed_m_s"], REPOSITION_SPEED_DIFF_M_S,
            "reposition peak ground speed, bridge - PX4")
    # PX4 reaches MPC_XY_CRUISE (5 m/s, its default; not in px4_sitl_f450.params) and does not exceed it
    assert p["max_ground_speed_m_s"] == pytest.approx(5.0, abs=0.15)
    # altitude NaN = keep, yaw NaN = keep (measured: 0.0 m on both; yaw 0-1 deg here, 10-19 deg on SIH)
    assert abs(b["alt_change_m"]) < 0.2 and abs(p["alt_change_m"]) < 0.2
    assert abs(b["yaw_change_deg"]) < 5 and abs(p["yaw_change_deg"]) < 5


def test_return_and_land_profile_match(px4, bridge):
    p, b = px4["flight"], bridge["flight"]
    # RTL_RETURN_ALT (30 m, PX4's default): both climb to it (30.0 measured on both)
    assert b["rtl"]["max_alt_m"] == pytest.approx(30.0, abs=0.3) and p["rtl"]["max_alt_m"] == pytest.approx(30.0, abs=0.3)
    for leg in ("rtl", "rtl_at_home"):       # the disarm seen where the motor outputs fell to disarmed
        for rec in (p, b):
            assert rec[leg]["disarm_seen_by"] == "outputs" and rec[leg]["disarm_outputs"][1] == [900] * 4, rec[leg]
    _within(p["rtl"]["to_disarm_s"] - b["rtl"]["to_disarm_s"], RTL_LEAD_S, "Return to disarmed, PX4 - bridge")
    # over home: no climb (the climb, not the height: PX4's estimate has drifted by the second flight)
    assert b["rtl_at_home"]["climb_m"] < 0.3 and p["rtl_at_home"]["climb_m"] < 0.3
    _within(p["rtl_at_home"]["to_disarm_s"] - b["rtl_at_home"]["to_disarm_s"], HOME_LEAD_S,
            "Return over home to disarmed, PX4 - bridge")
    # the land descent: MPC_Z_VEL_MAX_DN (1.5 m/s) high up on both, slowing between MPC_LAND_ALT1
    # and ALT2. Below 5 m PX4's altitude estimate drifts by decimetres near touchdown (its "speed"
    # there reads 0.2-0.7 m/s from run to run), so that band is not compared.
    assert b["descent_m_s"]["12-25m"] == pytest.approx(1.5, abs=0.05)
    assert p["descent_m_s"]["12-25m"] == pytest.approx(1.5, abs=0.05)

    def mean_5_to_9(rec):
        v = [rec["descent_profile_m_s"][f"{k}-{k + 1}m"] for k in range(5, 9)]
        return sum(v) / len(v)
    _within(mean_5_to_9(b) - mean_5_to_9(p), DESCENT_5_9_DIFF_M_S, "land descent over 5-9 m, bridge - PX4")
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
# The bridge's emulated PX4 inner loops against real PX4 v1.15: the module's PX4 (HIL, lockstep,
# at 1x: the step client answers every ATTITUDE on the wall clock) flies
# sim_bridge.loop_response.STEP_SEQUENCE on the bridge's f450_sih plant (attitude steps of +-15 deg
# roll/pitch and 30 deg yaw, body-rate doublets of +-1.5 rad/s roll/pitch and +-1 rad/s yaw, in
# OFFBOARD through SET_ATTITUDE_TARGET); ``sim-bridge run --lockstep`` flies the same on the same
# plant with the emulated loops.
#
# Measured over RUNS runs of this module on 2026-12-23 (load 7-16 on 2 cores), mean rise time per
# axis in ms, PX4 / bridge: roll 193-205 / 219, pitch 189-204 / 215, yaw 622-634 / 646, p 55-56 /
# 56, q 56-57 / 60, r 75-77 / 75. The bridge repeats to the ms (lockstep); PX4 moves by up to
# three ATTITUDE samples from run to run (its client answers each ATTITUDE on the wall clock).
# The bands are the measured min..max of (bridge - PX4) widened by RISE_MARGIN_MS, one ATTITUDE
# sample of PX4's (4.0-4.5 ms: 224-250 Hz when asked for 250) on each side. The emulation
# before PX4's allocator (companion.mixer's normalisation: 0.71x PX4's roll/pitch torque, 0.5x its
# yaw torque; put back in a worktree, 2026-12-23) falls outside on every axis: bridge roll 188,
# pitch 185, yaw 500, p 76, q 79, r 163 ms against PX4's 205, 204, 634, 55, 57, 73 (the 20 % band
# before passed its roll and pitch); its yaw-rate steps differ by up to 0.185 RMS of the step.
RISE_MARGIN_MS = 4.5
#: bridge - PX4 mean rise time per axis (ms): measured roll +14..+26, pitch +11..+26, yaw
#: +12..+24, p 0..+1, q +3..+4, r -2..0
RISE_DIFF_MS = {axis: (lo - RISE_MARGIN_MS, hi + RISE_MARGIN_MS) for axis, (lo, hi) in
                {"roll": (14, 26), "pitch": (11, 26), "yaw": (12, 24), "p": (0, 1), "q": (3, 4), "r": (-2, 0)}.items()}
#: RMS difference of each step's response (fraction of the step), a sanity bound: PX4's
#: wall-clock timing of the steps scatters it from run to run (measured over the runs: attitude
#: steps 0.006-0.039, rate steps 0.030-0.118); the maximum + 25 %. The rise bands carry the comparison.
RMS_DIFF_MAX_ATTITUDE = 0.05
RMS_DIFF_MAX_RATE = 0.15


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
    diff = dict(lr.response_difference(px4, bridge))
    _save("loops_steps", {a.name: {"rise_ms": (round(a.rise_s * 1000, 1), round(b.rise_s * 1000, 1)),
                                   "steady_error": (round(a.steady_error, 3), round(b.steady_error, 3)),
                                   "rms_diff": round(diff[a.name], 4)}
                          for a, b in zip(lr.step_metrics(px4), lr.step_metrics(bridge))})
    for axis, band in RISE_DIFF_MS.items():
        _within((rb[axis] - rp[axis]) * 1000, band, f"{axis}: mean rise, bridge - PX4 (ms; PX4, bridge: {report})")


def test_responses_agree_step_by_step(recordings):
    px4, bridge = recordings
    diff = dict(lr.response_difference(px4, bridge))
    for m in lr.step_metrics(bridge):
        limit = RMS_DIFF_MAX_ATTITUDE if m.name.split()[0] in ("roll", "pitch", "yaw") else RMS_DIFF_MAX_RATE
        assert diff[m.name] < limit, f"{m.name}: RMS difference {diff[m.name]:.3f} of the step"
    for a, b in zip(lr.step_metrics(px4), lr.step_metrics(bridge)):
        assert math.isfinite(a.rise_s) and math.isfinite(b.rise_s), (a, b)
        # steady error over the step's last 0.2 s (deg on attitude, rad/s on rates): the same on
        # both, measured within 0.005-0.009 deg and 0.001-0.002 rad/s of each other (largest on
        # either: 0.12 deg, 0.08 rad/s, the 0.4 s rate steps not quite settled); bound ~3-5x that
        assert abs(b.steady_error - a.steady_error) < (0.03 if "deg" in b.name else 0.01), (a, b)

"""`companion fly` against the real PX4 v1.15 SITL with its own simulator (SIH, set to the F450).

PX4 SIH (the ``px4_sih`` / ``px4_sih_fresh`` fixtures of conftest.Px4SihPool; its EKF takes
~38 s to align) runs in real time. The companion flies its default configuration (the paper's
circle, ndi_ftsmc) for 10 s in each PX4 mode it can use, lands and PX4 disarms (it disarms
itself after landing, COM_DISARM_LAND, and the companion disarms first); each of these flights
on a PX4 on which nothing has flown yet.
What each assertion guards is in docs/companion.md ("PX4 SIH").
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest

from companion.app.flight_figures import flight_figures
from test_companion_support import ROOT, companion_cmd, companion_rt_prefix, events

pytestmark = pytest.mark.px4

FLY_S = 10.0


#: The companion's scheduling as deployed (systemd/companion.service, SCHED_FIFO 20) where this
#: process may set it, as in test_px4_hil and test_px4_rig: beside the rest of the suite on two
#: workers at the idle priority its answer to PX4 SIH's sample missed the sample's 4-ms tick in
#: 1 % of the cycles at the default policy (round-trip p99 4 ms, 2026-12-24), never before.
RT = companion_rt_prefix()


def _run(tmp_path, name: str, *extra: str, timeout_s: float = 120.0, link: str = "udpin://0.0.0.0:14540"):
    log_dir = tmp_path / name
    cmd = RT + companion_cmd(link, log_dir, *extra)
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s,
                       stdin=subprocess.DEVNULL)
    return r, log_dir


# The yaw figures (yaw_error_beyond_estimator_move). 2026-12-23, 16 flights (8 runs of this
# module and test_px4_companion_link.py, each in its own network namespace; loads 0.4-12), EKF2
# moving its heading by 2.4-11.7 deg: attitude (5 flights) RMS 0.07-0.13 deg, peak 0.27-0.72.
# Rates were then judged against a first-order loop (k = 5/s fitted): RMS 0.20-0.69, bound 1.0.
# 2026-12-24 two fresh-clone runs failed it (RMS 1.06, 1.10) in flights where EKF2 moved its
# heading 19-23 deg within 2 s: the companion's yaw loop lagged the move as a loop of ~5/s
# would, then overshot by ~3 deg when it stopped (its integral), which a first-order model has
# not. So rates is judged against the companion's own yaw law, k_p 2.45 1/s and k_i 2.5 1/s²
# (configs/gains/default.yaml attitude_px4_modes, PX4's rate loop taken as fast), not a fit:
# over the 16 rates flights kept from 2026-12-24 (UDP and serial; fresh-clone runs, alone, two
# at a time, beside the rest of the suite or busy loops; EKF2 moving its heading 2.8-23.3 deg in
# 2 s) RMS 0.07-0.16 deg, peak 0.23-0.71 (the first-order model on the same flights: 0.20-1.10);
# attitude (10 flights, PX4's own MC_YAW_P 2.8, no I) RMS 0.06-0.12, peak 0.19-0.83. Broken on
# purpose (a worktree: the yaw loop slowed to k_p 0.5, k_i 0.25, K_f 4), two rates flights: RMS
# 0.96 and 2.83, peak 2.01 and 5.62 against the shipped law's model; the first-order model and
# its bound 1.0 had passed the first of them (0.89). Bounds: rates RMS 0.3, peak 1.2 (~2x and
# 1.7x the largest measured, a third of the broken loop's smallest RMS); attitude as before.
#: The yaw loop's gains (k_p [1/s], k_i [1/s²]) the residual is taken against: rates, the
#: companion's (the shipped default's attitude_px4_modes yaw; a retune must re-measure these
#: bounds); attitude, PX4's MC_YAW_P (its default 2.8; the least-squares fit to each attitude
#: flight gave 2.75-3.0), no integral.
YAW_LOOP_GAINS = {"rates": (2.45, 2.5), "attitude": (2.8, 0.0)}


def test_the_yaw_model_is_the_shipped_yaw_law():
    """YAW_LOOP_GAINS["rates"] is the shipped default's yaw loop (a retune must re-measure the
    yaw bounds: the residual is taken against the loop these gains make)."""
    from companion.control.gains import load_gains

    a = load_gains("default").attitude_px4_modes
    assert (a.k_p[2], a.k_i[2]) == YAW_LOOP_GAINS["rates"]
#: Tracking bounds on PX4's estimate from 5 s on [m] (RMS, max): test_the_default_configuration...
TRACK_RMS_M, TRACK_MAX_M = 0.4, 0.65
#: Bounds on the yaw error beyond EKF2's heading moves [deg]: (RMS, peak) per output mode.
YAW_RES_BOUND_DEG = {"rates": (0.3, 1.2), "attitude": (0.3, 1.5)}
# The loop's round trip as PX4 logs it (sim_bridge.px4_ulog.setpoint_round_trip: from the PX4
# sample the companion answered to PX4's receipt of the answer). PX4 SIH's clock moves in steps
# of its 4 ms simulation tick, so these are (nearly) whole ticks. Measured 2026-12-24, 5 flights
# each (three of them two PX4s at a time, each in its own network namespace): MAVLink rates 0 ms
# in all (median, p99; max 0-4 ms); uXRCE-DDS thrust_torque median 4-8 ms, p99 8-12 ms, max 8-16
# ms, min 4 ms (never within the tick). With a third PX4 beside them on the 2 cores, DDS median 8,
# p99 67 ms. Whether a MAVLink answer shows as 0 or 4 ms is PX4's phase, not the companion's: a
# fresh-clone run of 2026-12-24 read 4.0 ms in 1070 of 1070 samples (max 4.0) while the
# companion answered each ATTITUDE in 0.35 ms median, 0.77 ms p99 on its own clock (PX4's MAVLink
# thread then sends a tick's ATTITUDE at the next tick); 0 ms in all on two PX4s the same day, p99
# 4 ms on one beside idle-priority load. So: MAVLink within one tick (p99 <= 4 ms: a later answer
# is the companion's or the link's), and the companion's own answer (ATTITUDE in -> setpoint out,
# summary loop.latency_us_p99; 0.71-0.99 ms in those flights, 0.77 in the CI one) within half a
# tick; DDS median 4-12 ms (one to three ticks: a median beyond that is a loop behind the
# vehicle, below one tick a sample time not the answered one's).
ROUND_TRIP_MAVLINK_P99_MS = 4.0
#: COM_OF_LOSS_T for the DDS flights: the torque path's (firmware_params' DDS files, and the
#: most companion.autopilot_fit lets thrust_torque fly with), set on each DDS class PX4 and put
#: back to px4_sitl_f450.params' after the class
DDS_OF_LOSS_T = 0.2
SITL_OF_LOSS_T = 1.0
#: out of OFFBOARD after the DDS kill [s]: the time-out less a sample, up to the time-out plus
#: the 0.86 s of load seen over MAVLink; PX4's tilt from the kill to PX4's taking over [deg]:
#: measured 2026-12-24 (to 2 s after it) at 0.2 s 8 deg (PX4's ULog) and 40.6 (its ATTITUDE), at 0.1 s 25.7
#: beside a second PX4's flight; at px4_sitl_f450.params' 1 s 126-167 (inverted, 5 kills). The
#: bound is "not on its back", the failure the test exists for; the spread at 0.2 s is wide
#: because the frozen motor commands' imbalance is whatever the last cycle's torque was.
DDS_LOSS_S = (DDS_OF_LOSS_T - 0.01, DDS_OF_LOSS_T + 0.86)
DDS_KILL_TILT_MAX_DEG = 60.0
ANSWER_P99_US = 2000.0
ROUND_TRIP_DDS_MEDIAN_MS = (4.0, 12.0)


def _round_trip(px4, output: str, log_dir) -> dict:
    from companion.app.signals import read_signals, signal_log_path
    from sim_bridge.px4_ulog import setpoint_round_trip

    sig = read_signals(signal_log_path(log_dir), phases=None) if output == "rates" else None
    # the newest ULog: PX4 opens one per arming after its first disarm (the first runs from boot)
    rt = setpoint_round_trip(px4.ulogs()[-1:], output, sig)
    print(output, "round trip", json.dumps(rt), file=sys.stderr)
    assert rt["samples"] >= 100, rt
    return rt


def yaw_error_beyond_estimator_move(log_dir, loop_gains: tuple[float, float], from_s: float = 2.0) -> dict[str, float]:
    """The yaw error that EKF2's own heading moves do not explain, in degrees, from ``from_s``
    after the take-off to the end of FLY (the signal log; the rows flight_figures judges).

    The companion flies PX4's heading estimate (meas_psi). EKF2 moves that estimate while the
    vehicle does not turn: u(t), the heading change the gyro does not see (ψ̇ = (q sφ + r cφ)/
    cθ integrated against the measured heading; the one-sample resets above HEADING_RESET_DEG,
    which the companion follows by shifting its reference, left out as in flight_figures). A
    yaw loop with the gains ``loop_gains`` = (k_p [1/s], k_i [1/s²]) on a fast rate loop
    answers such a move with the error e_u' = u' − k_p e_u − k_i ∫e_u. What is left, e − e_u,
    is the loop's own error (ringing, a slow or wrong loop, a reset not followed), whatever
    EKF2 did in that run; its RMS and peak are returned with the raw error's (``rms``/``max``)
    and EKF2's largest move within 2 s (``move_2s_deg``) for the print."""
    import math

    from companion.app.flight_defs import HEADING_RESET_DEG
    import numpy as np

    from companion.app.signals import read_signals

    k_p, k_i = loop_gains
    names = ("t_s", "ref_yaw", "meas_phi", "meas_theta", "meas_psi", "meas_q", "meas_r")
    c = read_signals(log_dir, phases=("TAKEOFF", "FLY"), columns=[*names, "t_traj_s", "ref_x"])
    ok = np.isfinite(c["t_traj_s"]) & np.isfinite(c["ref_x"])
    rows = np.stack([c[k][ok] for k in names], axis=1).tolist()
    t_start = rows[0][0]
    e_u = i_u = u = 0.0
    err, res, ts, us = [], [], [], []
    for a, b in zip(rows, rows[1:]):
        t, ref, phi, th, psi, q, r = b
        dt = t - a[0]
        d_meas = math.remainder(psi - a[4], 2.0 * math.pi)
        du = 0.0
        if 0.0 < dt <= 0.1 and abs(math.cos(th)) >= 0.2:
            du = d_meas - (q * math.sin(phi) + r * math.cos(phi)) / math.cos(th) * dt
            if abs(du) > math.radians(HEADING_RESET_DEG):
                du = 0.0
        dt = max(dt, 0.0)
        i_u += e_u * dt
        e_u = (e_u + du - k_i * i_u * dt) / (1.0 + k_p * dt)         # semi-implicit Euler
        u += du
        ts.append(t)
        us.append(math.degrees(u))
        if t - t_start >= from_s:
            e = math.remainder(psi - ref, 2.0 * math.pi)
            err.append(math.degrees(e))
            res.append(math.degrees(e - e_u))
    t_arr, u_arr = np.array(ts), np.array(us)
    back_2s = np.searchsorted(t_arr, t_arr - 2.0)

    def rms(v):
        return math.sqrt(sum(x * x for x in v) / len(v))

    return {"rms": rms(err), "max": max(map(abs, err)), "res_rms": rms(res), "res_max": max(map(abs, res)),
            "move_2s_deg": float(np.max(np.abs(u_arr - u_arr[back_2s])))}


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


# --- over PX4's uXRCE-DDS bridge (companion/dds, docs/companion.md "uXRCE-DDS") -----------------
# Here, before the MAVLink flights: the first DDS flight reuses the PX4 the refusals above
# started (nothing has flown on it), which saves a PX4 start. rates and attitude over DDS are
# PX4's own inner loops behind the same link (flown by hand, docs); the suite flies what only
# DDS carries.
@pytest.fixture(scope="class")
def xrce_agents(tmp_path_factory):
    """eProsima's Micro XRCE-DDS Agent on PX4 SITL's UDP 8888 (sim_bridge.xrce_agent), one per
    PX4 the DDS tests (TestOverDds) fly, started inside that PX4's network; PX4's bridge connects
    to it by itself, retrying. Kept for the class: PX4's bridge took 9 s to join an agent started
    again (7 s the first time). Stopped after the class, so the MAVLink flights after these fly a
    PX4 whose bridge has no agent to publish to, as before."""
    from sim_bridge.xrce_agent import XrceAgent, skip_reason

    why = skip_reason()
    if why is not None:
        pytest.skip(why)
    agents: dict[int, XrceAgent] = {}
    px4s = []

    def for_px4(px4):
        """The agent of ``px4`` (the caller is inside its network: the px4_sih fixtures), and
        the torque path's offboard-loss time on it (DDS_OF_LOSS_T)."""
        if px4.pid not in agents:
            log = tmp_path_factory.mktemp("agent") / "agent.log"
            agents[px4.pid] = XrceAgent(log_path=log).start()      # default scheduling (px4_session)
            px4.param_set("COM_OF_LOSS_T", DDS_OF_LOSS_T)
            px4s.append(px4)
        return agents[px4.pid]

    try:
        yield for_px4
    finally:
        for a in agents.values():
            a.stop()
        for px4 in px4s:              # the MAVLink flights after these fly PX4's file value
            if px4.alive():
                px4.param_set("COM_OF_LOSS_T", SITL_OF_LOSS_T)


def _on_dds(px4, xrce_agents):
    from sim_bridge.xrce_agent import wait_for_px4

    xrce_agents(px4)
    wait_for_px4(60.0)
    return px4


@pytest.fixture
def px4_on_dds(px4_sih, xrce_agents):
    """px4_sih, once its bridge publishes through its agent (it joins within a few seconds)."""
    return _on_dds(px4_sih, xrce_agents)


@pytest.fixture
def px4_on_dds_fresh(px4_sih_fresh, xrce_agents):
    """px4_sih_fresh, once its bridge publishes through its agent."""
    return _on_dds(px4_sih_fresh, xrce_agents)


def _fly_dds(tmp_path, name: str, *extra: str, timeout_s: float = 180.0):
    log_dir = tmp_path / name
    r = subprocess.run(RT + companion_cmd("dds_sitl", log_dir, *extra), cwd=ROOT, capture_output=True, text=True,
                       timeout=timeout_s, stdin=subprocess.DEVNULL)
    return r, log_dir


#: PX4's measured descent after the companion's touchdown [m/s]: at most -0.20 to 0.19 in 6 landings on SIH
#: (2026-12-25), 1.92 when the touchdown came 0.6 m up and the idle setpoints dropped the F450
#: (ci49; a drop of 3 cm is already 0.77 m/s)
AFTER_TOUCHDOWN_DOWN_MAX_M_S = 0.8


def _no_drop_after_touchdown(log_dir) -> None:
    """The vehicle was on the ground when the companion said so: no fall after it."""
    from companion.app.signals import read_signals

    s = read_signals(log_dir, columns=["t_s", "phase", "meas_vz"])
    after = np.array([p in ("LANDED", "DONE") for p in s["phase"]], dtype=bool)
    if not after.any():
        # PX4's auto-disarm (its land detector) declared the touchdown first: the flight ended
        # there, with no cycle of the companion's after it (ci53)
        landed = [e["message"] for e in events(log_dir) if e["kind"] == "landed"]
        assert landed and "PX4's auto-disarm" in landed[0], (landed, "no LANDED phase in the signal log")
        return
    v = float(np.nanmax(s["meas_vz"][after]))
    assert v < AFTER_TOUCHDOWN_DOWN_MAX_M_S, f"the vehicle fell after the touchdown: v_down {v:.2f} m/s"


def _dds_flight_checks(r, log_dir, output: str) -> dict:
    out = r.stdout[-3000:] + r.stderr[-3000:]
    assert r.returncode == 0, out
    s = json.loads((log_dir / "summary.json").read_text())
    assert s["end_reason"] == "landed and disarmed", out
    assert s["link"].startswith("dds://") and s["output"] == output, (s["link"], s["output"])
    # PX4 v1.15's bridge: vehicle_odometry at EKF2's 100 Hz, sensor_combined capped to it
    # (99.8-101 Hz in the flights of 2026-12-24)
    for name, hz in s["stream_rates_hz"].items():
        assert 90.0 <= hz <= 110.0, (name, hz)
    ev = events(log_dir)
    checked = [e["message"] for e in ev if "topics' formats confirmed" in e.get("message", "")]
    assert checked and checked[0].startswith("PX4 over uXRCE-DDS: 11 of 11 topics' formats confirmed"), checked
    gains = [e.get("gains") for e in ev if e.get("kind") == "output"]
    assert gains == ["dds_torque"], gains            # fly's choice for the torque path over DDS
    assert not s["safety_trips"], s["safety_trips"]
    assert "OFFBOARD" in [b for _, b in s["mode_changes"]], s["mode_changes"]
    phases = _phases(log_dir)
    for p in ("TAKEOFF", "FLY", "LAND", "LANDED", "DONE"):
        assert p in phases, phases
    _no_drop_after_touchdown(log_dir)
    return s



class TestOverDds:
    """The DDS tests, sharing one agent per PX4 (xrce_agents)."""

    def test_dds_a_message_set_that_is_not_px4s_is_refused_naming_the_topic(self, px4_on_dds, tmp_path):
        """One field added to VehicleCommand in the companion's copy of PX4's messages: PX4's own
        hash of /fmu/in/vehicle_command (MessageFormatResponse) differs, and the link refuses before
        anything is sent (exit 4), naming the topic and the folder."""
        from companion.dds.px4_msgs import BUNDLED_DIR

        msgs = tmp_path / "px4_msgs"
        shutil.copytree(BUNDLED_DIR, msgs)
        f = msgs / "msg" / "VehicleCommand.msg"
        f.write_text(f.read_text() + "\nuint8 one_more_field\n")
        r, log_dir = _fly_dds(tmp_path, "refused", "--link", f"dds://0?px4_msgs={msgs}&mavlink=udpin://0.0.0.0:14540", "--output", "rates",
                          "--duration", "5", timeout_s=90)
        assert r.returncode == 4, r.stdout[-2000:] + r.stderr[-2000:]
        assert "/fmu/in/vehicle_command: message hash ours" in r.stdout + r.stderr
        assert "/fmu/out/vehicle_odometry" not in (r.stdout + r.stderr).split("differ from the companion's")[-1]


    def test_dds_thrust_torque_takes_off_flies_lands_and_is_disarmed(self, px4_on_dds_fresh, tmp_path):
        """The paper's torque-level loop on real PX4: the NDI-FTSMC's torques through PX4's own
        allocator (vehicle_thrust_setpoint + vehicle_torque_setpoint), take-off to PX4's disarm."""
        r, log_dir = _fly_dds(tmp_path, "thrust_torque", "--output", "thrust_torque", "--duration", "5")
        _dds_flight_checks(r, log_dir, "thrust_torque")
        rt = _round_trip(px4_on_dds_fresh, "thrust_torque", log_dir)
        lo, hi = ROUND_TRIP_DDS_MEDIAN_MS
        assert lo <= rt["median_ms"] <= hi, rt


    @pytest.mark.px4_extra
    def test_dds_companion_killed_in_flight_px4_takes_its_offboard_loss_action(self, px4_on_dds, tmp_path):
        """Issue 26, item 2: the offboard failsafe over DDS (kill_in_flight: the thrust_torque
        stream stops, PX4 leaves OFFBOARD for Position after COM_OF_LOSS_T), on the PX4 of the
        DDS flight above, at the torque path's COM_OF_LOSS_T (DDS_OF_LOSS_T, 0.2 s). Until PX4's
        failsafe it holds the last motor outputs open-loop: at px4_sitl_f450.params' 1 s (PX4's
        ULog, 2026-12-24, 5 kills) the F450 was inverted, 126-167 deg, before PX4 took over
        1.02-1.08 s after the kill, every time (that the test had passed: it read the mode and
        its timing only). At 0.2 s: out of OFFBOARD 0.26-0.32 s after the kill (5 kills, 2026-12-24
        and 25), 8-41 deg at most
        (DDS_KILL_TILT_MAX_DEG), and in a third kill PX4 had disarmed the vehicle within 2 s (on
        the ground, 1 m below; the restarted companion then flew). Opt-in (PX4_EXTRA=1): a test
        of a hazard that does not always end the same way is not a suite test; docs/companion.md,
        "The torque path when the companion stops"."""
        kill_in_flight("dds_sitl", ("--output", "thrust_torque"), tmp_path, loss_s=DDS_LOSS_S,
                       tilt_max_deg=DDS_KILL_TILT_MAX_DEG)

    def test_dds_the_guard_holds_the_vehicle_while_the_event_loop_is_blocked(self, px4_on_dds, tmp_path):
        """Issue 26, item 2, the guard over DDS: the companion's event loop blocks for 4.5 s in
        flight (--test-fault block@5: 5 s after the take-off began, ~1 s into FLY); its guard
        thread writes PX4's hold (VehicleCommand DO_SET_MODE AUTO_LOITER, from its own thread)
        TORQUE_PATH_STALL_S (0.1 s) after the last cycle, before PX4's own offboard loss
        (DDS_OF_LOSS_T 0.2 s, to Position) would. Read in PX4's own log (px4_ulog.offboard_exit):
        PX4's first mode after OFFBOARD is Hold, the first mode command it got in OFFBOARD is the
        companion's AUTO_LOITER, no later than GUARD_REACTION_S after the last torque setpoint PX4
        logged (both as PX4 received them: px4_ulog.offboard_exit), and PX4 switched within
        PX4_SWITCH_S of it; PX4 itself flagged the stream lost (failsafe_flags) DDS_OF_LOSS_T
        after the last setpoint, within PX4_LOSS_FLAG_S, by then in Hold. Until 2026-12-25 this test read PX4's exit 4.9-5.1 s "after FLY
        began", taken as PX4 holding OFFBOARD through the block; the instant was the take-off's
        start ("flight: flying" comes at it), so the exit was ~0.1 s after the block began."""
        from sim_bridge.px4_ulog import offboard_exit

        r = _interrupt_in_flight("dds_sitl", ("--output", "thrust_torque"), tmp_path, "block")
        assert r["modes_after"] == [HOLD], r["modes_after"]           # the guard's hold, not PX4's failsafe
        assert r["rc"] == 3, r["err"][-3000:]
        ev = events(r["log_dir"])
        g = [e for e in ev if e["kind"] == "guard"]
        assert len(g) == 1 and "main loop stalled" in g[0]["message"], g
        assert [e["kind"] for e in ev if e["kind"] in ("test_mode", "fault")] == ["test_mode", "fault"], ev
        x = offboard_exit(px4_on_dds.ulogs()[-1:], "vehicle_torque_setpoint")
        print("PX4 out of OFFBOARD over DDS, the guard:", json.dumps(x), file=sys.stderr)
        assert x["nav_state_after"] == NAV_STATE_AUTO_LOITER, x
        comp = json.loads((r["log_dir"] / "config.json").read_text())["link"]["source_component"]
        assert x["mode_commands"], x
        first = x["mode_commands"][0]
        assert (first["source_component"], first["main_mode"], first["sub_mode"]) == (comp, 4, 3), x
        reaction = first["t_s"] - x["last_setpoint_s"]
        assert GUARD_REACTION_MIN_S <= reaction <= GUARD_REACTION_S, x
        assert 0.0 <= x["t_left_s"] - first["t_s"] <= PX4_SWITCH_S, x
        # and PX4's own detection of the stream's loss, which Hold pre-empted
        assert x["lost_s"] is not None and x["lost_s"] > x["t_left_s"], x
        assert DDS_OF_LOSS_T <= x["lost_s"] - x["last_setpoint_s"] <= DDS_OF_LOSS_T + PX4_LOSS_FLAG_S, x


    def test_dds_motors_takes_off_flies_lands_and_is_disarmed(self, px4_on_dds, tmp_path):
        """The same with companion.mixer's motor commands on actuator_motors (PX4's allocator
        bypassed), as the third flight on the PX4 of the thrust_torque and guard flights (a fresh
        PX4 would cost ~45 s). Before 2026-12-25 it was opt-in: a flight after a MAVLink rates flight
        on the same PX4 had never finished its take-off (EKF2 at its default noise on SIH's IMU,
        px4_sitl.sih_ekf2_noise_params); and as the third flight it was refused in 1 of 3 runs,
        "streams too slow (vehicle time)", 75 Hz for 100: PX4's uXRCE-DDS time sync had reset
        after the flight before ("time jump detected ... no longer converged" in px4.log) and its
        stamps slewed while it converged again. The pre-stream now waits for them
        (GroundPhases._link_clock_unsettled): 3 of 3 runs of the class passed, one having waited
        0.6 s at 20 % (the guard's flight)."""
        r, log_dir = _fly_dds(tmp_path, "motors", "--output", "motors", "--duration", "5")
        _dds_flight_checks(r, log_dir, "motors")


    def test_dds_a_ground_station_switching_px4_to_position_ends_the_companion_flight(self, px4_on_dds, tmp_path):
        """Issue 26, item 2, the takeover rule over DDS: 4 s after the take-off began a ground station on PX4's GCS
        port switches PX4 to Position (DO_SET_MODE POSCTL). The companion reads the mode in PX4's
        vehicle_status over DDS, stops commanding, never asks for OFFBOARD again, and ends with
        exit 3 naming the mode; PX4 stays in Position (2 s watched), then the ground station lands
        it. That the stream stopped is read in PX4's own log: its last offboard_control_mode
        (published in PX4 only by what receives an offboard stream, logged every 100 ms) lies
        within one logging period after PX4 left OFFBOARD, and within one before it (the
        companion streamed up to the switch). The fourth flight on the class's PX4."""
        from sim_bridge.px4_ulog import offboard_exit

        r = _interrupt_in_flight("dds_sitl", ("--output", "thrust_torque"), tmp_path, "takeover")
        assert r.get("mode_ack") == 0, r               # MAV_RESULT_ACCEPTED
        assert r["modes_after"] == [POSCTL], r
        assert r["rc"] == 3, r["err"][-3000:]
        ev = events(r["log_dir"])
        took = [e for e in ev if e["kind"] == "takeover"]
        assert len(took) == 1 and "POSCTL" in took[0]["message"], took
        assert not [e for e in ev if e["kind"] in ("guard", "safety")], ev
        phases = _phases(r["log_dir"])
        assert "TAKEN_OVER" in phases, phases
        from companion.app.flight_defs import COMMANDING

        assert not COMMANDING & set(phases[phases.index("TAKEN_OVER"):]), phases
        x = offboard_exit(px4_on_dds.ulogs()[-1:])
        print("PX4 out of OFFBOARD over DDS:", json.dumps(x), file=sys.stderr)
        assert x["nav_state_after"] == NAV_STATE_POSCTL, x
        assert x["period_s"] == pytest.approx(0.1, rel=0.05), x
        assert x["t_left_s"] - x["period_s"] <= x["last_offboard_control_mode_s"] <= x["t_left_s"] + x["period_s"], x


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
    _no_drop_after_touchdown(log_dir)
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
    # The first 2 s of the take-off: the tilt is held to the take-off limit (limits.
    # tilt_max_takeoff_deg 12, PX4's MPC_TILTMAX_LND) plus the attitude loop's overshoot of it
    # (3-4 deg, docs/companion.md): 16 deg, from that physics. Measured 2026-12-23 (the flights
    # of the yaw figures above): rates 3.9-8.8 deg (UDP, 6 flights) and 5.4-10.8 (serial, 5),
    # attitude 5.0-12.0 (5); 2026-12-24, rates over UDP, 16 flights (two at a time, each in its
    # own network namespace): 3.9-10.7 deg, the five above 9.9 those whose EKF2 showed 0.3 m/s
    # sideways on the ground (before the lift-off rules measured from that velocity, 3 of 8 such
    # take-offs tripped the observer instead: ndi_ftsmc_kernels._land_detect).
    assert figs["bank_peak_2s_deg"] < 16.0, figs
    # Yaw. PX4 SIH's EKF2 moves its heading estimate, which the companion flies, while the
    # vehicle does not turn: by 2-13 deg over a flight, at up to ~10 deg/s (2026-12-23), and in
    # one-sample resets of 4-16 deg about 1 m up (followed: the reference shifts with them, as
    # PX4's own position control does). The raw yaw error follows such a move until the loop
    # closes, so a bound on it grew with the move (it was max(4 deg, the move) + 2 deg: a broken
    # loop during a big move passed). Judged instead: what is left of the yaw error after the
    # loop's answer to EKF2's move (yaw_error_beyond_estimator_move), with fixed bounds
    # (YAW_RES_BOUND_DEG and where it comes from, above).
    y = yaw_error_beyond_estimator_move(log_dir, YAW_LOOP_GAINS[output])
    res_rms_max, res_peak_max = YAW_RES_BOUND_DEG[output]
    assert y["res_rms"] < res_rms_max and y["res_max"] < res_peak_max, (y, figs)
    # Tracking on PX4's own estimate (no truth here), from 5 s on. Measured 2026-12-23 (the same
    # flights): RMS 0.15-0.25 m, max 0.21-0.36 m in rates, 0.18-0.28 / 0.27-0.44 m in attitude;
    # bounds ~1.45x the largest (load moves it: PX4 SIH runs in real time). The outer loop
    # slowed on purpose (north/east k_p 1.0, k_i 0.3, K_f 1.2, a worktree): RMS 1.33 m, failed.
    assert figs["pos_rms_m"] < TRACK_RMS_M and figs["pos_max_m"] < TRACK_MAX_M, figs
    if output == "rates":
        rt = _round_trip(px4_sih_fresh, "rates", log_dir)
        assert rt["p99_ms"] <= ROUND_TRIP_MAVLINK_P99_MS, rt
        assert summary["loop"]["latency_us_p99"] < ANSWER_P99_US, summary["loop"]
    print(output, json.dumps({k: round(v, 3) for k, v in figs.items()}),
          json.dumps({k: round(v, 3) for k, v in y.items()}), file=sys.stderr)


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
        first = True
        for f in FIRMWARE_PARAMS:
            rows = read_qgc_params(f)
            if first:
                # the diff's own report of a file that differs (later files: the push's report
                # says the same, and a refusal would name a row of another type)
                r = params_cli("diff", str(f), "--link", url, "--retries", "3", "--timeout", "0.5")
                assert r.returncode == 1, r.stdout + r.stderr
                missing = {line.split(":")[1].split()[0] for line in r.stdout.splitlines()
                           if line.startswith("not on the vehicle")}
                assert missing <= HARDWARE_ONLY, r.stdout
                first = False
            r = params_cli("push", str(f), "--link", url, "--skip-missing", "--retries", "3", "--timeout", "0.5")
            assert r.returncode == 0 and "0 failed" in r.stdout, r.stdout + r.stderr
            assert "the file says" not in r.stdout + r.stderr, r.stdout          # no type differs from PX4's
            skipped = {line.split("skipped ")[1].split()[0] for line in r.stdout.splitlines() if " skipped " in line
                       and line.startswith("companion params: skipped")}
            assert skipped <= HARDWARE_ONLY, r.stdout
            r = params_cli("diff", str(f), "--link", url, "--retries", "3", "--timeout", "0.5")
            assert "0 differ" in r.stdout, r.stdout
            assert float(px4.param_get("COM_OF_LOSS_T")) == pytest.approx(
                next(x.value for x in rows if x.name == "COM_OF_LOSS_T"))


def _interrupt_in_flight(link: str, output: tuple[str, ...], tmp_path, how: str,
                         again: bool = False, watch_s: float = 2.0) -> dict:
    """Real PX4 v1.15.3: the companion flies (``link``, ``output``) and, 4 s of PX4's clock
    after its take-off began (its "flight: flying" line; the 1 m climb took 4.1 s in the DDS
    guard flight of 2026-12-25, so at the climb's end), is interrupted ``how``:

    * ``kill``: SIGKILL (the setpoint stream stops);
    * ``takeover``: a ground station on PX4's GCS port switches PX4 to Position (DO_SET_MODE
      POSCTL), as a pilot's ground station with a joystick would: its MANUAL_CONTROL (sticks
      centred) goes to PX4 from FLY's start on, at every tenth ATTITUDE (25 Hz), since PX4 v1.15
      refuses Position in flight without a manual control source (COMMAND_ACK
      TEMPORARILY_REJECTED, measured on PX4 SIH 2026-12-25; PX4 takes any mode while disarmed);
    * ``block``: (armed by ``--test-mode --test-fault block@5``) the companion's event loop
      blocks for 4.5 s at 5 s after the take-off began (its own clock, not this one's 4 s);
      its guard thread must act.

    Watched on PX4's GCS link: PX4's first heartbeat out of OFFBOARD (the mode asked for at each
    ATTITUDE: PX4 keeps its heartbeat at 1 Hz but answers a REQUEST_MESSAGE), then ``again``: a
    companion started at once, while PX4 flies (it must refuse), and the modes of the
    ``watch_s`` after. Then PX4
    lands it (NAV_LAND), so the module's PX4 is on the ground and disarmed again. Returns the
    instants (PX4 ms: ``t_interrupt`` is the take-off's start for ``block``), the modes, the
    companion's exit and log folder."""
    import asyncio
    import os
    import signal

    from companion.link import MavlinkLink
    from sim_bridge.px4_sitl import GCS_UDP_PORT

    log_a = tmp_path / "interrupted"
    fault = ("--test-mode", "--test-fault", "block@5") if how == "block" else ()

    async def main():
        gcs = await MavlinkLink.open(f"udpin://127.0.0.1:{GCS_UDP_PORT}", source_system=255, source_component=190)
        comp = await asyncio.create_subprocess_exec(*RT, *companion_cmd(link, log_a, "--duration", "30", *output, *fault),
                                                    cwd=str(ROOT), stdin=subprocess.DEVNULL,
                                                    stdout=subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE)
        r = {"log_dir": log_a}
        n_att = 0

        def attitude_seen() -> None:
            nonlocal n_att
            n_att += 1
            if how == "takeover" and n_att % 10 == 0:
                gcs.send(gcs.mav.manual_control_encode(1, 0, 0, 500, 0, 0))

        try:
            while True:          # the take-off begins (the climb, then FLY)
                line = await asyncio.wait_for(comp.stderr.readline(), 90)
                assert line, "the companion ended before flying"
                if b"flight: flying" in line:
                    break
            # the rest of its output, read as it comes (a full pipe would stop it)
            drain = asyncio.ensure_future(comp.stderr.read())
            # What the GCS link queued while the companion started (seconds of 250 Hz ATTITUDE)
            # goes: counted from the oldest of it, the 4 s below ended 0.5 s into the take-off
            # (a fresh-clone CI run, 2026-12-24: the start took 3.5 s under load) and the kill
            # left PX4 to catch a vehicle just off the ground, which it flipped.
            while gcs.recv_nowait() is not None:
                pass
            t_fly = t_att = None
            while True:
                m = await gcs.recv(10)
                assert m is not None, "PX4 went silent"
                if m.get_type() == "ATTITUDE":
                    t_att = m.time_boot_ms
                    attitude_seen()
                    t_fly = t_fly or t_att
                    # the companion's own fault comes at its time; else 4 s after the take-off began
                    if how == "block" or t_att - t_fly >= 4000:
                        break
            if how == "kill":
                os.kill(comp.pid, signal.SIGKILL)
                await comp.wait()
            elif how == "takeover":
                gcs.send(gcs.mav.command_long_encode(1, 1, 176, 0, 1, 3, 0, 0, 0, 0, 0))   # DO_SET_MODE POSCTL
            r["t_interrupt"] = t_att
            tilt_max = 0.0

            def tilt_deg(a) -> float:
                return math.degrees(math.acos(max(-1.0, min(1.0, math.cos(a.roll) * math.cos(a.pitch)))))
            mode = None
            while mode is None:
                m = await gcs.recv(10)
                assert m is not None, "PX4 went silent"
                if m.get_type() == "ATTITUDE":
                    t_att = m.time_boot_ms
                    attitude_seen()
                    tilt_max = max(tilt_max, tilt_deg(m))
                    # a takeover PX4 refused (or a stream PX4 did not lose) fails here, naming what PX4
                    # said, not at the test's time-out; the block begins 5 s after t_interrupt
                    assert t_att - r["t_interrupt"] < (10000 if how == "block" else 5000), \
                        f"PX4 still in OFFBOARD 5 s after the {how}: {r}"
                    gcs.send(gcs.mav.command_long_encode(1, 1, 512, 0, 0, 0, 0, 0, 0, 0, 0))   # HEARTBEAT now
                elif m.get_type() == "COMMAND_ACK" and m.command == 176:
                    r["mode_ack"] = int(m.result)
                elif m.get_type() == "STATUSTEXT":
                    r.setdefault("statustext", []).append(m.text)
                elif m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and (m.custom_mode >> 16) & 0xFF != 6:
                    mode = ((m.custom_mode >> 16) & 0xFF, (m.custom_mode >> 24) & 0xFF, bool(m.base_mode & 128))
            r["t_out_of_offboard"], r["mode"] = t_att, mode
            if again:
                proc = await asyncio.create_subprocess_exec(*RT, *companion_cmd(link, tmp_path / "again", *output),
                                                            cwd=str(ROOT), stdin=subprocess.DEVNULL,
                                                            stdout=subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE)
                _, e2 = await asyncio.wait_for(proc.communicate(), 60)
                r["again_rc"], r["again_err"] = proc.returncode, e2.decode(errors="replace")
            # the next watch_s of PX4's modes: nobody takes the vehicle back into OFFBOARD
            modes, t_end = [mode], t_att + watch_s * 1000
            while t_att < t_end:
                m = await gcs.recv(10)
                assert m is not None, "PX4 went silent"
                if m.get_type() == "ATTITUDE":
                    t_att = m.time_boot_ms
                    attitude_seen()
                    tilt_max = max(tilt_max, tilt_deg(m))
                elif m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    hm = ((m.custom_mode >> 16) & 0xFF, (m.custom_mode >> 24) & 0xFF, bool(m.base_mode & 128))
                    if hm != modes[-1]:
                        modes.append(hm)
            r["modes_after"] = modes
            r["tilt_max_deg"] = tilt_max     # PX4's estimate, from the interruption to watch_s after PX4 took over
            # PX4 lands it, so the module's PX4 is on the ground and disarmed again
            gcs.send(gcs.mav.command_long_encode(1, 1, 21, 0, 0, 0, 0, float("nan"), float("nan"), float("nan"),
                                                 float("nan")))
            while True:
                m = await gcs.recv_match("HEARTBEAT", 60, condition=lambda h: h.get_srcComponent() == 1)
                assert m is not None
                if not m.base_mode & 128:
                    break
            if how != "kill":
                r["rc"] = await asyncio.wait_for(comp.wait(), 60)
                r["err"] = (await drain).decode(errors="replace")
        finally:
            if comp.returncode is None:
                comp.kill()
            await gcs.close()
        return r

    r = asyncio.run(asyncio.wait_for(main(), 240))
    print(f"PX4, companion {how}: t = {r['t_interrupt']} ms, first heartbeat out of OFFBOARD at "
          f"t = {r['t_out_of_offboard']} ms (+{(r['t_out_of_offboard'] - r['t_interrupt']) * 1e-3:.3f} s), "
          f"modes {r['modes_after']}, tilt up to {r['tilt_max_deg']:.1f} deg")
    return r


POSCTL = (3, 0, True)          # (main, sub, armed) in PX4's custom mode
NAV_STATE_POSCTL = 2           # vehicle_status.nav_state (PX4's NAVIGATION_STATE_POSCTL)
NAV_STATE_AUTO_LOITER = 4      # (NAVIGATION_STATE_AUTO_LOITER: Hold)
#: the guard's hold over DDS, in PX4's log: its mode command's stamp less the last torque
#: setpoint PX4 logged. TORQUE_PATH_STALL_S (0.1) + the guard's PERIOD_S (0.01) + the torque
#: topic's logging period (0.02: the last setpoint may be up to one after the last logged) is
#: 0.13 s, and 0.02 s for the threads' wake-ups under load, which keeps it under PX4's own loss
#: time (DDS_OF_LOSS_T 0.2 s); measured 0.100-0.104 s (9 runs, 2026-12-25, load 0.1-1.5). The
#: lower bound: TORQUE_PATH_STALL_S less SIH's 4 ms clock step and the transit's jitter
GUARD_REACTION_S = 0.15
GUARD_REACTION_MIN_S = 0.09
#: PX4's switch to Hold less the command's stamp: 0.016-0.024 s in the same 9 runs (commander's
#: cycle and the next vehicle_status)
PX4_SWITCH_S = 0.1
#: PX4's offboard_control_signal_lost less the last torque setpoint logged, beyond COM_OF_LOSS_T:
#: the topic's logging period (0.02), commander's 10 ms cycle and SIH's 4 ms step (0.034), and
#: as much again for load; measured 0.024-0.032 (5 runs, 2026-12-25: PX4 flags the DDS stream
#: lost 0.224-0.232 s after its last logged setpoint, 0.108 s after it took the guard's Hold)
PX4_LOSS_FLAG_S = 0.06
HOLD = (4, 3, True)


def kill_in_flight(link: str, output: tuple[str, ...], tmp_path,
                   loss_s: tuple[float, float] = (0.9, 2.0), tilt_max_deg: float | None = None) -> dict:
    """Real PX4 v1.15.3 (issue 14, item 6; over DDS issue 26, item 2): the companion is SIGKILLed
    4 s after the take-off began. PX4 leaves OFFBOARD for COM_OBL_RC_ACT (0: Position) after COM_OF_LOSS_T (1 s)
    without a setpoint, in its own time (docs/mavlink spec: observed 1.0-1.5 s), whether the
    setpoints came over MAVLink or over DDS (PX4's commander watches offboard_control_mode, which
    either carries); a companion started again while PX4 flies refuses (exit 4) before sending a
    setpoint or a mode command."""
    # the restart at once, as a supervisor would: PX4's Position mode then holds a vehicle that the
    # second of held setpoints may have upset (rates kills read 159-176 deg, 2026-12-24, at
    # EKF2's default noise on SIH; 19-54 deg since, benchmarks/px4_offboard_loss.py; and PX4
    # disarmed one such vehicle on the ground within 2 s: the restart then flew); so PX4's
    # tilt is read from the kill to its taking over only
    r = _interrupt_in_flight(link, output, tmp_path, "kill", again=True, watch_s=0.0)
    assert r["modes_after"] == [POSCTL], r["modes_after"]              # Position, still armed
    # COM_OF_LOSS_T 1 s, then PX4's commander cycle and the mode's next report: 1.0-1.5 s seen,
    # 1.86 s once at load 2.5 (2026-12-17); 1.02-1.12 s in 4 runs at load 0.5-2 (2026-12-23).
    # The lower bound is the physics (the 1 s time-out less a sample), the upper the load's 1.86 s.
    lo, hi = loss_s
    assert lo <= (r["t_out_of_offboard"] - r["t_interrupt"]) * 1e-3 <= hi, r
    if tilt_max_deg is not None:
        assert r["tilt_max_deg"] < tilt_max_deg, r
    assert r["again_rc"] == 4 and "already armed" in r["again_err"], r["again_err"][-2000:]
    # ... before sending a setpoint or a mode command (only REQUEST_MESSAGE, 512: its questions)
    if link.startswith("udpin"):
        sent = [m for m in _tlog_sent(tmp_path / "again")]
        assert "SET_ATTITUDE_TARGET" not in sent and all(c == 512 for c in _tlog_commands(tmp_path / "again"))
    else:
        # the DDS writes are not in the side link's tlog: the phases say nothing was commanded
        from companion.app.flight_defs import COMMANDING

        assert not COMMANDING & set(_phases(tmp_path / "again")), _phases(tmp_path / "again")
    return r

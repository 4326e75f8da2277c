"""`companion fly` end to end: the real companion process flying the real bridge over MAVLink.

Lockstep (deterministic and fast), short flights, 127.0.0.1 free ports, processes stopped by
PID. Also: the same flight over a pty pair at 921600 baud, a pilot's mode change, the bridge
going silent, and the firmware/output-mode refusal.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal

import numpy as np
import pytest

from test_companion_support import (ROOT, Processes, bridge_summary, companion_cmd, events, free_udp_port, read_tlog,
                                    start_bridge, start_companion, wait_for_line, write_config)

#: the controller the flights fly (the product default, ndi_ftsmc: MLNN observer + NDI-FTSMC)
CONTROLLER = os.environ.get("COMPANION_TEST_CONTROLLER", "ndi_ftsmc")
#: the tests of the process's own behaviour (takeover, silence, signals, bad data, refusal) fly
#: the PX4-like cascade: they test the shell, which is the same whatever FlightController it runs
BEHAVIOUR_CONTROLLER = "cascaded_pid"
DURATION_S = 3.0
# In lockstep a bridge process starved by a busy machine is not a vehicle flying on: the
# flights allow 1 s of silence (the input-age test itself uses the real 0.1 s limit).
LOCKSTEP_AGE = ("--input-max-age", "1.0")
TIMEOUT_S = 120
# test_flight_over_udp_through_the_bridge: the 3 s flight over MAVLink against the in-process
# runner's, true-state MSE per axis. Measured 2026-12-23 (load average 7-16): 5 runs, equal to
# the bit (lockstep), and one on the numpy reference backends (COMPANION_{CONTROLLER,OBSERVER}_
# BACKEND=reference, another machine's last digits) with the same ratios to two digits:
# |over MAVLink / in-process - 1| <= 2.5e-6 on every axis of the three output modes (largest:
# y in attitude mode, theta in actuators mode); x 5e-10..4e-8, z 1.1e-7..4.0e-7. That is
# MAVLink's float32 measurement and setpoint fields (eps 6e-8) through 750 cycles. FLIGHT_REL
# = 1e-4 is 40x the largest; the bound was "within 2x + 1e-4 m^2", which let z (5e-5..6e-5 m^2,
# 1.1e-5 in actuators mode) be anything up to 4x. A thrust setpoint 0.5 % low on the link
# (companion/app/setpoints.py, tried in a worktree) fails it and passed the old bound.
FLIGHT_REL = 1e-4


def _fly(tmp_path, output: str, *extra: str, bridge_links=None, companion_link=None, scenario="nominal",
         bridge_first=False, bridge_extra=()):
    port = free_udp_port()
    truth = tmp_path / "truth.npz"
    log_dir = tmp_path / "companion"
    links = bridge_links or [f"udpout://127.0.0.1:{port}"]
    if bridge_first:      # its first samples go out before the companion listens
        bridge, ready = start_bridge(links, truth, scenario=scenario, extra=tuple(bridge_extra))
    comp = start_companion(companion_link or f"udpin://127.0.0.1:{port}", log_dir, "--scenario", scenario,
                           "--duration", str(DURATION_S), "--output", output, "--controller", CONTROLLER,
                           *LOCKSTEP_AGE, *extra)
    if not bridge_first:
        bridge, ready = start_bridge(links, truth, scenario=scenario, extra=tuple(bridge_extra))
    with Processes(comp, bridge) as pr:
        out, err = comp.communicate(timeout=TIMEOUT_S)
    return comp.returncode, out, err, bridge_summary(pr.bridge_out), log_dir, truth


def _check_completed_flight(rc, err, bsum, log_dir, truth, output):
    assert rc == 0, err[-3000:]
    summary = json.loads((log_dir / "summary.json").read_text())
    assert summary["final_phase"] == "DONE" and summary["end_reason"] == "landed and disarmed"
    assert summary["firmware"].startswith("PX4 1.15") and "sim-bridge" in summary["firmware"]
    assert "lockstep" in summary["firmware"]          # so it waits for whole instants
    # the emulated PX4's parameters (its defaults: the F450's) passed the start-up check
    fit = [e for e in events(log_dir) if e["kind"] == "autopilot_params"]
    assert len(fit) == 1 and "PX4's parameters fit f450" in fit[0]["message"], fit
    phases = [e["new_phase"] for e in events(log_dir) if e["kind"] == "phase"]
    # flight.takeoff auto: a take-off phase first (climb 1 m, settle), on the bridge as on PX4
    assert phases == ["IDENTIFY", "STREAMS", "PRESTREAM", "OFFBOARD_REQ", "ARMING", "TAKEOFF", "FLY", "LAND",
                      "LANDED", "DONE"]
    # the log marks when the trajectory's clock started: settled at its first point, 1 m up
    start = [e for e in events(log_dir) if e["kind"] == "trajectory_start"]
    assert len(start) == 1 and not start[0]["timed_out"], start
    assert 3.0 <= start[0]["trajectory_start_s"] < 10.0 and start[0]["liftoff_s"] is not None
    # it asked for the streams it needs and they came at ~the asked rate (vehicle time)
    for name in ("ATTITUDE", "HIGHRES_IMU", "LOCAL_POSITION_NED"):
        assert summary["stream_rates_hz"][name] == pytest.approx(250.0, rel=0.05)
    loop = summary["loop"]
    assert loop["commanded_cycles"] >= DURATION_S * 250
    # the bridge flew what we sent, rejected nothing
    c = bsum["counters"]
    assert c["setpoints_rejected"] == 0 and c["setpoints_flown"] >= DURATION_S * 250
    assert bsum["mode"] != "OFFBOARD" or not bsum["armed"]
    assert not bsum["armed"]
    # the bridge measured ATTITUDE -> answering setpoint (matched by the time_boot_ms the
    # companion echoes) for the attitudes it sent armed in OFFBOARD; values are wall clock,
    # not asserted
    lat = bsum["setpoint_latency"]
    assert lat["attitudes"] >= DURATION_S * 250 and lat["answered"] >= lat["attitudes"] - 2
    for k in ("median_ms", "p99_ms", "max_ms", "misses", "miss_percent", "period_ms"):
        assert lat[k] is not None and math.isfinite(lat[k]), (k, lat)
    # the MAVLink traffic: setpoints of the chosen kind with PX4's type_mask
    kinds = {}
    for d, m in read_tlog(log_dir / "flight.tlog"):
        if d == "tx" and m.get_type() in ("SET_ATTITUDE_TARGET", "SET_ACTUATOR_CONTROL_TARGET"):
            key = (m.get_type(), getattr(m, "type_mask", None))
            kinds[key] = kinds.get(key, 0) + 1
    main = max(kinds, key=kinds.get)
    expected = {"attitude": ("SET_ATTITUDE_TARGET", 7), "rates": ("SET_ATTITUDE_TARGET", 128),
                "actuators": ("SET_ACTUATOR_CONTROL_TARGET", None)}[output]
    assert main[0] == expected[0] and (expected[1] is None or main[1] in (expected[1], 3)), kinds
    # the vehicle really took off and came back down (the bridge's truth)
    from sim_bridge.runner import FlightLog

    tr = FlightLog.load(truth)
    assert -tr["pos"][:, 2].min() > 0.2
    assert tr["on_ground"][-1]


@pytest.mark.parametrize("output", ["attitude", "rates", "actuators"])
def test_flight_over_udp_through_the_bridge(tmp_path, output):
    rc, out, err, bsum, log_dir, truth = _fly(tmp_path, output)
    _check_completed_flight(rc, err, bsum, log_dir, truth, output)
    # the log turns into the paper's table with the honest metric (truth from the bridge)
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "companion.cli", "plot", str(log_dir), "--truth", str(truth),
                        "--no-plots"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    m = json.loads((log_dir / "metrics.json").read_text())
    for metric in ("true", "estimated"):
        assert all(math.isfinite(m["mse"][metric][a]) for a in ("x", "y", "z", "phi", "theta", "psi"))
    assert "interpolated" in m["truth"]
    # ... and it is the in-process runner's flight (same scenario, seed, controller, take-off), to
    # FLIGHT_REL on every axis: MAVLink's float32 fields are the only difference (docs/companion.md,
    # "Over MAVLink = in-process")
    from companion.app.fly import make_controller
    from companion.app.settings import load_settings
    from companion.vehicle import load_vehicle
    from companion.analysis.metrics import mse_table
    from sim_bridge.runner import run_closed_loop
    from sim_bridge.scenario import load_scenario

    gains = load_settings()["controller"]["gains"]          # what the companion flew
    ctrl = make_controller(CONTROLLER, load_vehicle("f450"), gains, output)
    from companion.takeoff import TakeoffSettings

    flown = run_closed_loop(load_scenario("nominal").with_duration(DURATION_S), ctrl, takeoff=TakeoffSettings())
    ref = mse_table(flown, flown.meta["trajectory_start_s"])
    print(f"{output}: true MSE over MAVLink {m['mse']['true']}, in-process {ref['true']}", file=sys.stderr)
    for a in ("x", "y", "z", "phi", "theta", "psi"):
        mine, theirs = m["mse"]["true"][a], ref["true"][a]
        assert mine == pytest.approx(theirs, rel=FLIGHT_REL), (a, mine, theirs, mine / theirs - 1.0)


def test_the_same_lockstep_flight_twice_is_the_same_to_the_bit(tmp_path):
    """Lockstep over MAVLink is deterministic whatever the machine's load and whichever
    process starts first: one bridge step per instant the companion answers (a late or
    repeated answer adds none), the cycle waits for the IMU and position of the attitude's
    instant, streams keep the vehicle clock's grid, the pre-stream ends at the same vehicle
    time. Case C (seeded gusts and sensor noise): two flights, one with the companion
    listening first, one with the bridge's first samples lost, are equal from t = 0.5 s on."""
    from sim_bridge.runner import FlightLog

    flown = []
    for k, bridge_first in enumerate((False, True)):
        d = tmp_path / str(k)
        d.mkdir()
        rc, out, err, bsum, log_dir, truth = _fly(d, "actuators", scenario="case_c", bridge_first=bridge_first)
        assert rc == 0, err[-3000:]
        tr = FlightLog.load(truth)
        i0 = int(np.argmax(tr["t"] >= 0.5))
        flown.append({c: tr[c][i0:] for c in ("t", "pos", "vel", "euler", "rates", "motor_cmd", "meas_gyro")})
    n = min(len(flown[0]["t"]), len(flown[1]["t"]))
    assert n > DURATION_S * 250
    for c in flown[0]:
        assert np.array_equal(flown[0][c][:n], flown[1][c][:n]), c


def test_touchdown_is_judged_on_the_filtered_height_not_a_noisy_sample(tmp_path):
    """Case C (the paper's z noise, σ 0.14 m): the companion declares the touchdown when the
    vehicle is really down, not on a noise sample above the ground — its LANDED phase sends
    zero thrust, which dropped the vehicle from 27 cm when one raw sample decided."""
    from sim_bridge.runner import FlightLog

    rc, out, err, bsum, log_dir, truth = _fly(tmp_path, "rates", "--no-evaluation", scenario="case_c")
    assert rc == 0, err[-3000:]
    # --no-evaluation (log.evaluate false): the log is kept, not scored (an hour's needs ~1 GB)
    assert "log not evaluated" in out and (log_dir / "signals.mcap").exists()
    assert not (log_dir / "metrics.json").exists() and not (log_dir / "flight.npz").exists()
    landed = [e for e in events(log_dir) if e["kind"] == "landed"]
    assert len(landed) == 1
    t_landed = landed[0]["t_vehicle_s"]
    tr = FlightLog.load(truth)
    i = int(np.argmin(np.abs(tr["t"] - t_landed)))
    assert -tr["pos"][i, 2] < 0.05, (t_landed, tr["pos"][i, 2])          # down, within 5 cm
    down = np.flatnonzero(tr["on_ground"][:i + 3].astype(bool) & (tr["t"][:i + 3] > t_landed - 1.0))
    assert down.size, "the truth is not on the ground when the companion says touchdown"
    assert tr["vel"][down[0] - 1, 2] < 1.0                                # no free fall


def test_a_height_estimate_drifting_low_is_landed_on_the_ground_not_where_it_reads_ground(tmp_path):
    """The measured height drifts 0.6 m low in flight (--test-fault heightdrift@2: an EKF's
    drift, as PX4 SIH's EKF2 drifted 0.85 m in one DDS flight): at the end of the descent the
    vehicle reads the take-off height while 0.6 m up. The touchdown needs the ground to hold it
    (at rest, the reference going on down 0.2 m below it), so the companion goes on down and
    declares it on the ground. Before, "contact" (height within 5 cm, at rest) cut the motors
    there and the vehicle fell 0.6 m (on PX4 SIH it lay at 59 deg for the next flight)."""
    from sim_bridge.runner import FlightLog

    rc, out, err, bsum, log_dir, truth = _fly(tmp_path, "rates", "--no-evaluation", "--test-mode",
                                              "--test-fault", "heightdrift@2")
    assert rc == 0, err[-3000:]
    ev = events(log_dir)
    assert [e["kind"] for e in ev if e["kind"] in ("test_mode", "fault")] == ["test_mode", "fault"], ev
    landed = [e for e in ev if e["kind"] == "landed"]
    assert len(landed) == 1, landed
    tr = FlightLog.load(truth)
    i = int(np.argmin(np.abs(tr["t"] - landed[0]["t_vehicle_s"])))
    assert -tr["pos"][i, 2] < 0.05, (landed[0], tr["pos"][i, 2])          # down, within 5 cm
    # and never a fall: the truth's descent no faster than LAND's own speed (0.7 m/s) and a margin
    airborne_down = tr["vel"][:, 2][~tr["on_ground"].astype(bool)]
    assert airborne_down.max() < 1.0, airborne_down.max()


def test_flight_over_serial_pty_at_921600(tmp_path):
    """The bridge serves one end of a pty pair (pty://), the companion opens the other end as a
    serial port at 921600 baud (pyserial sets the termios speed)."""
    truth = tmp_path / "truth.npz"
    log_dir = tmp_path / "companion"
    bridge, ready = start_bridge(["pty://"], truth)
    pty = ready["links"][0]["pty"]
    assert pty and pty.startswith("/dev/pts/")
    with Processes(None, bridge) as pr:
        comp = start_companion(f"serial://{pty}:921600", log_dir, "--scenario", "nominal", "--duration",
                               str(DURATION_S), "--controller", CONTROLLER,
                               *LOCKSTEP_AGE, "--config", str(write_config(tmp_path / "c.yaml",
                                                            "streams: {LOCAL_POSITION_NED: 250}")))
        pr.companion = comp
        out, err = comp.communicate(timeout=TIMEOUT_S)
    _check_completed_flight(comp.returncode, err, bridge_summary(pr.bridge_out), log_dir, truth, "rates")  # the default
    assert json.loads((log_dir / "summary.json").read_text())["link"] == f"serial://{pty}:921600"


async def _pilot_takes_over(gcs_port: int) -> None:
    """A second MAVLink client (a ground station, sysid 255) switches the vehicle to POSCTL
    one vehicle-second after the companion armed it in OFFBOARD."""
    from companion.link import MavlinkLink

    link = await MavlinkLink.open(f"udpin://127.0.0.1:{gcs_port}", source_system=255, source_component=190)
    try:
        t_armed = None
        while True:
            m = await link.recv(timeout_s=60)
            assert m is not None, "the bridge went silent"
            if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                if m.base_mode & 128 and (m.custom_mode >> 16) & 0xFF == 6 and t_armed is None:
                    t_armed = -1.0
            elif m.get_type() == "ATTITUDE" and t_armed is not None:
                if t_armed < 0:
                    t_armed = m.time_boot_ms
                elif m.time_boot_ms - t_armed > 1000:
                    break
        link.send(link.mav.command_long_encode(1, 1, 176, 0, 1, 3, 0, 0, 0, 0, 0))   # DO_SET_MODE POSCTL
        ack = await link.recv_match("COMMAND_ACK", timeout_s=10, condition=lambda a: a.command == 176)
        assert ack is not None and ack.result == 0
    finally:
        await link.close()


def test_stops_commanding_within_one_cycle_of_a_pilot_mode_change(tmp_path):
    port, gcs = free_udp_port(), free_udp_port()
    log_dir = tmp_path / "companion"
    # every frame in the .tlog (the setpoints are decimated by default): the test reads the
    # absence of a setpoint there
    cfg = write_config(tmp_path / "c.yaml", "flight: {end_wait_s: 0.5}\nlink: {tlog_control_rate_hz: 0}")
    comp = start_companion(f"udpin://127.0.0.1:{port}", log_dir, "--scenario", "nominal", "--duration", "30",
                           "--controller", BEHAVIOUR_CONTROLLER, "--config", str(cfg), *LOCKSTEP_AGE)
    bridge, _ = start_bridge([f"udpout://127.0.0.1:{port}"], None, gcs_links=(f"udpout://127.0.0.1:{gcs}",))
    with Processes(comp, bridge) as pr:
        asyncio.run(asyncio.wait_for(_pilot_takes_over(gcs), TIMEOUT_S))
        out, err = comp.communicate(timeout=TIMEOUT_S)
    assert comp.returncode == 3, err[-3000:]
    ev = [e for e in events(log_dir) if e["kind"] == "takeover"]
    assert len(ev) == 1 and "POSCTL" in ev[0]["message"]
    # In the companion's own traffic record: once it has received the heartbeat that shows
    # POSCTL, it sends no setpoint and no mode command (it does not grab control back).
    seen_posctl = False
    after = []
    for d, m in read_tlog(log_dir / "flight.tlog"):
        if d == "rx" and m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and \
                (m.custom_mode >> 16) & 0xFF == 3:
            seen_posctl = True
        elif seen_posctl and d == "tx" and m.get_type() in ("SET_ATTITUDE_TARGET", "SET_ACTUATOR_CONTROL_TARGET",
                                                            "COMMAND_LONG"):
            after.append(m.get_type())
    assert seen_posctl and after == []
    assert bridge_summary(pr.bridge_out)["mode"] == "POSCTL"


def test_holds_within_the_input_age_limit_when_the_bridge_goes_silent(tmp_path):
    port = free_udp_port()
    log_dir = tmp_path / "companion"
    cfg = write_config(tmp_path / "c.yaml", "flight: {end_wait_s: 0.5}\nsafety: {input_max_age_s: 0.1}\n"
                       "link: {tlog_control_rate_hz: 0}")      # every frame: no setpoint after the hold
    comp = start_companion(f"udpin://127.0.0.1:{port}", log_dir, "--scenario", "nominal", "--duration", "30",
                           "--controller", BEHAVIOUR_CONTROLLER, "--config", str(cfg))
    bridge, _ = start_bridge([f"udpout://127.0.0.1:{port}"], None)
    with Processes(comp, bridge) as pr:
        wait_for_line(comp.stderr, "companion: flight: flying")
        os.kill(bridge.pid, signal.SIGSTOP)            # the autopilot goes silent mid-flight
        try:
            lines = wait_for_line(comp.stderr, "companion: safety:")
        finally:
            os.kill(bridge.pid, signal.SIGCONT)
        out, err = comp.communicate(timeout=TIMEOUT_S)
    assert comp.returncode == 3, err[-3000:]
    trip = [e for e in events(log_dir) if e["kind"] == "safety"][0]
    assert trip["message"].startswith("stale input") and "HOLD" in trip["message"]
    age_ms = float(trip["message"].split(" is ")[1].split(" ms")[0])
    assert age_ms >= 100.0                             # it waited for the limit (printed to 0.1 ms)
    # never commanded on inputs older than the limit
    from companion.app.signals import read_signals

    sig = read_signals(log_dir)
    # (flying rows: on the ground the idle stream PX4 needs goes on whatever the input age)
    sent = (sig["sent"] > 0.5) & np.isfinite(sig["t_traj_s"])
    assert sent.any() and np.nanmax(sig["input_age_ms"][sent]) < 100.0
    # after the hold request: no setpoint; and PX4 (the bridge) is holding
    tl = read_tlog(log_dir / "flight.tlog")
    i_hold = next(i for i, (d, m) in enumerate(tl) if d == "tx" and m.get_type() == "COMMAND_LONG"
                  and m.command == 176 and int(m.param2) == 4 and int(m.param3) == 3)
    assert not any(d == "tx" and m.get_type() == "SET_ATTITUDE_TARGET" for d, m in tl[i_hold:])
    assert bridge_summary(pr.bridge_out)["mode"] == "AUTO_LOITER"


def test_actuator_output_is_refused_on_stock_px4(tmp_path):
    """A real PX4-like peer that identifies as stock PX4 1.15: --output actuators is refused
    with a clear message before anything is armed (exit 4)."""
    from sim_bridge.scenario import load_scenario
    from test_companion_support import MiniPx4

    port = free_udp_port()

    async def main():
        peer = await MiniPx4(f"udpout://127.0.0.1:{port}", load_scenario("nominal"), bridge_marker=None).start()
        proc = await asyncio.create_subprocess_exec(*companion_cmd(f"udpin://127.0.0.1:{port}", tmp_path / "c",
                                                                   "--output", "actuators", "--controller",
                                                                   BEHAVIOUR_CONTROLLER), cwd=ROOT,
                                                    stderr=asyncio.subprocess.PIPE)
        _, err = await asyncio.wait_for(proc.communicate(), TIMEOUT_S)
        await peer.close()
        return proc.returncode, err.decode(), peer

    rc, err, peer = asyncio.run(main())
    assert rc == 4, err
    assert "actuators' refused" in err and "PX4 1.15.2" in err and "v1.14" in err
    assert not peer.armed and peer.setpoints_rx == 0


#: PX4 SITL's own parameters where they differ from the F450's (airframe 10016, iris: its rotor
#: positions; PX4's default hover thrust), loaded into the emulated PX4
IRIS_ROWS = [("MPC_THR_HOVER", 0.5)] + [
    (f"CA_ROTOR{i}_{k}", v) for i, (px, py) in enumerate(((0.1515, 0.245), (-0.1515, -0.1875), (0.1515, -0.245),
                                                          (-0.1515, 0.1875))) for k, v in (("PX", px), ("PY", py))]


def _iris_params_file(tmp_path):
    from companion.px4params import MAV_PARAM_TYPE_REAL32, ParamRow, format_qgc_params

    path = tmp_path / "iris.params"
    path.write_text(format_qgc_params([ParamRow(n, v, MAV_PARAM_TYPE_REAL32) for n, v in IRIS_ROWS]))
    return path


def test_px4_parameters_of_another_vehicle_are_refused_before_arming(tmp_path):
    """The emulated PX4 with the iris's geometry and hover thrust (its own physics stay the
    F450's, its allocator the vehicle file's: only the parameters differ): the companion reads
    them, names the misfits and exits 4 in IDENTIFY, before any setpoint or arming."""
    rc, out, err, bsum, log_dir, _ = _fly(tmp_path, "rates", "--controller", BEHAVIOUR_CONTROLLER,
                                          bridge_extra=("--load-params", str(_iris_params_file(tmp_path))))
    assert rc == 4, err[-3000:]
    why = json.loads((log_dir / "summary.json").read_text())["end_reason"]
    for name, _ in IRIS_ROWS:
        assert name in why, (name, why)
    assert "--accept-autopilot-params" in why and "companion params push" in why
    assert [e["new_phase"] for e in events(log_dir) if e["kind"] == "phase"] == ["IDENTIFY"]
    assert bsum["counters"]["setpoints_flown"] == 0 and not bsum["armed"]


def test_accept_autopilot_params_flies_them_and_logs_each_misfit(tmp_path):
    """--accept-autopilot-params: the user who knows better flies (the emulated PX4 ignores its
    CA_* geometry, so this flight is the F450's), and the log says what was accepted."""
    rc, out, err, bsum, log_dir, truth = _fly(tmp_path, "rates", "--accept-autopilot-params",
                                              bridge_extra=("--load-params", str(_iris_params_file(tmp_path))))
    assert rc == 0, err[-3000:]
    warned = [e for e in events(log_dir) if e["kind"] == "warning" and "flown anyway" in e["message"]]
    assert len(warned) == 1 and set(warned[0]["misfits"]) == {n for n, _ in IRIS_ROWS}, warned
    assert not [e for e in events(log_dir) if e["kind"] == "autopilot_params"]
    summary = json.loads((log_dir / "summary.json").read_text())
    assert summary["final_phase"] == "DONE" and summary["end_reason"] == "landed and disarmed"


def test_sigint_in_the_air_hands_the_vehicle_to_px4_hold(tmp_path):
    """Ctrl-C / systemd stop while flying: the companion asks PX4 to hold, stops commanding,
    writes its logs and exits 3; it does not just vanish with the vehicle in OFFBOARD."""
    port = free_udp_port()
    log_dir = tmp_path / "companion"
    # every frame in the .tlog (the setpoints are decimated by default): the test reads the
    # absence of a setpoint there
    cfg = write_config(tmp_path / "c.yaml", "flight: {end_wait_s: 0.5}\nlink: {tlog_control_rate_hz: 0}")
    comp = start_companion(f"udpin://127.0.0.1:{port}", log_dir, "--scenario", "nominal", "--duration", "30",
                           "--controller", BEHAVIOUR_CONTROLLER, "--config", str(cfg), *LOCKSTEP_AGE)
    bridge, _ = start_bridge([f"udpout://127.0.0.1:{port}"], None)
    with Processes(comp, bridge) as pr:
        wait_for_line(comp.stderr, "companion: flight: flying")
        os.kill(comp.pid, signal.SIGINT)
        out, err = comp.communicate(timeout=TIMEOUT_S)
    assert comp.returncode == 3, err[-3000:]
    ev = events(log_dir)
    assert any(e["kind"] == "safety" and "stopped by SIGINT" in e["message"] for e in ev)
    assert any(e["kind"] == "safety" and "ACCEPTED" in e["message"] for e in ev)
    assert bridge_summary(pr.bridge_out)["mode"] == "AUTO_LOITER"
    assert (log_dir / "summary.json").exists() and (log_dir / "metrics.json").exists()


def test_odd_and_malformed_messages_are_counted_and_ignored_in_flight(tmp_path):
    """While flying, the link carries garbage bytes, a bad-CRC frame, a NaN ATTITUDE, an
    ATTITUDE from another system and one from the past: the flight completes and every one
    of them is counted."""
    from pymavlink.dialects.v20 import common as mavlink2

    from sim_bridge.scenario import load_scenario
    from test_companion_support import MiniPx4

    port = free_udp_port()
    log_dir = tmp_path / "c"

    async def main():
        peer = await MiniPx4(f"udpout://127.0.0.1:{port}", load_scenario("nominal")).start()
        proc = await asyncio.create_subprocess_exec(
            *companion_cmd(f"udpin://127.0.0.1:{port}", log_dir, "--scenario", "nominal", "--duration", "2",
                           "--controller", BEHAVIOUR_CONTROLLER, *LOCKSTEP_AGE), cwd=ROOT, stderr=asyncio.subprocess.PIPE)
        injected = False
        other = mavlink2.MAVLink(None, srcSystem=42, srcComponent=1)
        orig_step = peer._step

        def step_and_inject():
            nonlocal injected
            orig_step()
            if peer.armed and peer.mode_is_offboard and peer.sim.t_s > 2.5 and not injected:
                injected = True
                link = peer.link
                tb = int(round(peer.sim.t_s * 1000))
                link._udp.sendto(b"\xfd\x09garbage-not-mavlink\x00\xff" * 3, link.peer)
                bad = bytearray(link.mav.attitude_encode(tb, 0, 0, 0, 0, 0, 0).pack(link.mav))
                bad[-1] ^= 0xFF                                   # bad CRC
                link._udp.sendto(bytes(bad), link.peer)
                link.send(link.mav.attitude_encode(tb, float("nan"), 0.0, 0.0, 0.0, 0.0, 0.0))
                link._udp.sendto(other.attitude_encode(tb, 1.0, 1.0, 1.0, 0, 0, 0).pack(other), link.peer)
                link.send(link.mav.attitude_encode(max(0, tb - 500), 0.5, 0.5, 0.5, 0.0, 0.0, 0.0))

        peer._step = step_and_inject
        _, err = await asyncio.wait_for(proc.communicate(), TIMEOUT_S)
        await peer.close()
        return proc.returncode, err.decode(), injected

    rc, err, injected = asyncio.run(main())
    assert injected
    assert rc == 0, err[-3000:]
    s = json.loads((log_dir / "summary.json").read_text())
    assert s["rejected_messages"].get("nonfinite_ATTITUDE", 0) >= 1
    assert s["rejected_messages"].get("other_system", 0) >= 1
    assert s["rejected_messages"].get("stale_ATTITUDE", 0) >= 1
    assert s["link_stats"]["rx_bad_crc"] >= 1 and s["link_stats"]["rx_parse_errors"] >= 1


@pytest.mark.parametrize("output", ["thrust_torque", "motors"])
def test_the_dds_outputs_are_refused_on_a_mavlink_link_before_anything_flies(tmp_path, output):
    """thrust_torque and motors are PX4's uXRCE-DDS path: on a MAVLink link the companion says so
    and refuses (exit 4) before it streams or arms."""
    rc, out, err, bsum, log_dir, truth = _fly(tmp_path, output)
    assert rc == 4, err[-3000:]
    assert f"output mode {output!r} is PX4's uXRCE-DDS path" in err and "dds://" in err, err[-2000:]
    phases = [e["new_phase"] for e in events(log_dir) if e["kind"] == "phase"]
    assert "PRESTREAM" not in phases and "ARMING" not in phases, phases

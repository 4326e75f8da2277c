"""`companion fly --rig` over a serial line (the bridge's pty at 921600, lockstep): the observer
and the inner NDI-FTSMC loop fly the references of a scripted FS-i6 stick sequence on the
simulated stand; the pilot's mode switch takes control back within one cycle; the attitude MSE
table and the Figure 15 plot are written."""

from __future__ import annotations

import json
import math

import numpy as np

from test_companion_support import ROOT, Processes, bridge_summary, companion_cmd, start_bridge

STICKS = ROOT / "configs" / "sticks" / "rig_steps.yaml"
SWITCH_T_S = 6.0         # the script moves the mode switch to slot 4 (Stabilized) here


def test_companion_fly_rig_over_a_pty_at_921600_flies_the_sticks_and_yields_to_the_mode_switch(tmp_path):
    import subprocess

    truth = tmp_path / "truth.npz"
    bridge, ready = start_bridge(["pty://"], truth, scenario="hover",
                                 extra=("--rig", "f450_stand", "--sticks", str(STICKS)))
    pty = ready["links"][0]["pty"]
    log_dir = tmp_path / "rig"
    cfg = tmp_path / "companion.yaml"
    cfg.write_text("flight:\n  end_wait_s: 0.5\n")     # lockstep: the clock stops with our setpoints
    cmd = companion_cmd(f"serial://{pty}:921600", log_dir, "--rig", "--arming", "auto", "--input-max-age", "1",
                        "--duration", "30", "--config", str(cfg))
    cmd.remove("--no-plots")
    comp = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    with Processes(comp, bridge) as pr:
        out, err = comp.communicate(timeout=120)
    assert comp.returncode == 3, err[-3000:]          # ended by the pilot's mode switch
    summary = json.loads((log_dir / "summary.json").read_text())
    ev = summary["pilot_event"]
    assert ev and "mode switch to slot 4 (STABILIZED)" in ev["why"], summary
    # within one cycle: the companion saw the switch in the RC_CHANNELS of that instant and sent
    # no setpoint for a later instant (one control period is 4 ms)
    assert abs(ev["rc_time_s"] - SWITCH_T_S) < 0.021
    assert ev["last_setpoint_time_ms"] <= round(ev["rc_time_s"] * 1000) + 4
    # the bridge: in Stabilized from the switch on, and no offboard setpoint flown after it
    from companion.flightlog import FlightLog

    log = FlightLog.load(truth)
    t = np.asarray(log.t).ravel()
    mode = np.asarray(log.signals["mode_main"])
    after = t >= SWITCH_T_S + 0.004
    assert after.any() and np.all(mode[after] == 7), np.unique(mode[after])
    assert np.all(mode[(t > 2.0) & (t < SWITCH_T_S - 0.01)] == 6)          # Offboard while the companion flew
    bs = bridge_summary(pr.bridge_out)
    assert bs["rc"]["source"] == "receiver" and bs["rc"]["mode_switches"] >= 1
    # the references moved with the sticks (0.4 of the stick x MPC_MAN_TILT_MAX 25 deg = 10 deg)
    import csv

    rows = [r for r in csv.DictReader(open(log_dir / "signals.csv")) if r["phase"] == "FLY"]
    def at(ts, key):
        r = min(rows, key=lambda r: abs(float(r["t_s"]) - ts))
        return math.degrees(float(r[key]))
    assert abs(at(3.2, "sig_rig_ref_phi") - 10.0) < 0.5 and abs(at(3.2, "meas_phi") - 10.0) < 2.0
    assert abs(at(4.2, "sig_rig_ref_theta") - 10.0) < 0.5 and abs(at(4.2, "meas_theta") - 10.0) < 2.0
    assert at(5.0, "sig_rig_ref_psi") > 30.0                       # yaw stick 0.5 x 150 deg/s for 0.5 s
    # the pivot never moved (truth): pivot = CoM + l R e_z, with l = 0.04 m (configs/rigs/f450_stand.yaml)
    from companion.frames import rotation_matrix

    for p, e in zip(log.pos[::50], log.euler[::50]):
        rm = rotation_matrix(*e)
        pivot = [p[i] + 0.04 * rm[i][2] for i in range(3)]
        assert max(abs(pivot[0]), abs(pivot[1]), abs(pivot[2] + 1.0)) < 1e-6
    # the table and the plot
    m = json.loads((log_dir / "rig_metrics.json").read_text())
    for a in ("phi", "theta", "psi"):
        assert math.isfinite(m["mse_rad2"][a]["ref_vs_meas"]) and m["mse_rad2"][a]["est_vs_meas"] < 1e-4
    assert (log_dir / "attitude_mse.txt").exists() and (log_dir / "rig_attitude.png").stat().st_size > 10000
    assert "attitude MSE" in out

"""RC input on the bridge as a real receiver gives it (sim_bridge.bridge.rc_input): a stick file
reaches the vehicle as RC_CHANNELS, PX4's mode slots / kill switch / stick gestures act on it,
RC_CHANNELS_OVERRIDE is taken as PX4 takes it; on the rig the pivot stays put. In-process
(EmulatedPx4 without sockets), lockstep by construction."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as M

from companion.rc import FS_I6, load_stick_track, pwm_from_sticks, Sticks
from companion.vehicle import load_vehicle
from sim_bridge.bridge.autopilot import EmulatedPx4
from sim_bridge.rig import RIG_PARAMS
from sim_bridge.params import ParamStore, px4_definitions
from sim_bridge.rig import load_rig
from sim_bridge.scenario import load_scenario
from sim_bridge.simulation import SimulatedVehicle


def _px4(tmp_path, script: str | None, rig: bool = True, rc_params: bool = True):
    v = load_vehicle("f450")
    sim = SimulatedVehicle(load_scenario("hover"), v, rig=load_rig("f450_stand") if rig else None)
    ps = ParamStore(px4_definitions(v))
    if rc_params:
        assert ps.load_qgc(str(RIG_PARAMS)) == []
    track = None
    if script is not None:
        f = tmp_path / "sticks.yaml"
        f.write_text(script)
        track = load_stick_track(f)
    ap = EmulatedPx4(sim, ps, rc_track=track)
    sent = []
    ap.emit = lambda link, msg: sent.append(msg)
    ap.add_link("onboard")
    ap.links[0].set_interval("RC_CHANNELS", 20000, 0)
    return ap, sent


def _run(ap, seconds: float, each=None):
    for _ in range(int(round(seconds / 0.004))):
        ap.tick()
        if each is not None:
            each(ap)


def _texts(sent):
    return [m.text for m in sent if m.get_type() == "STATUSTEXT"]


SCRIPT = """sticks:
  - {t_s: 0.0, throttle: -1.0, mode_slot: 1}
  - {t_s: 0.2, throttle: -1.0, yaw: 1.0, mode_slot: 1}
  - {t_s: 1.4, throttle: 0.0, mode_slot: 1}
  - {t_s: 2.0, throttle: 0.0, roll: 0.6, mode_slot: 1}
  - {t_s: 3.0, throttle: 0.0, roll: 0.6, mode_slot: 6}
  - {t_s: 3.5, throttle: 0.0, roll: 0.6, mode_slot: 6, kill: true}
"""


def test_stick_file_reaches_the_vehicle_as_rc_channels_and_flies_stabilized_then_kill(tmp_path):
    ap, sent = _px4(tmp_path, SCRIPT)
    _run(ap, 0.1)
    assert ap.mode == "STABILIZED"                 # the initial slot 1, applied while disarmed
    rc = [m for m in sent if m.get_type() == "RC_CHANNELS"]
    assert rc and rc[-1].chancount == 8
    assert [rc[-1].chan1_raw, rc[-1].chan2_raw, rc[-1].chan3_raw, rc[-1].chan4_raw] == \
        pwm_from_sticks(Sticks(throttle=-1.0, mode_slot=1), FS_I6)[:4]
    _run(ap, 1.3)                                  # the arming gesture, held COM_RC_ARM_HYST = 1 s
    assert ap.armed
    roll_seen = []
    _run(ap, 1.5, lambda a: roll_seen.append(a.sim.state.euler_rad[0]))
    # Stabilized: 0.6 of the stick x MPC_MAN_TILT_MAX 25 deg = 15 deg of roll
    assert math.degrees(roll_seen[-1]) == pytest.approx(15.0, abs=1.5)
    _run(ap, 0.2)
    # slot 6 while armed: Offboard without a setpoint stream is refused (PX4's rule), mode stays
    assert ap.mode == "STABILIZED" and any("no offboard signal" in t for t in _texts(sent))
    pivot = ap.sim.plant.rig.pivot_ned_m
    _run(ap, 0.5)                                  # the kill switch at 3.5 s
    assert ap.killed and ap.armed and "Kill-switch engaged" in _texts(sent)
    assert ap.sim.motor_commands == (0.0, 0.0, 0.0, 0.0)
    _run(ap, 5.0)                                  # COM_KILL_DISARM 5 s
    assert not ap.armed and "Disarmed by kill switch" in _texts(sent)
    st = ap.sim.state
    l = ap.sim.plant.rig.pivot_below_com_m
    assert abs(st.pos_ned_m[2] + l * math.cos(st.euler_rad[0]) * math.cos(st.euler_rad[1]) - pivot[2]) < 1e-9
    assert ap.sim.plant.tilt_rad() < ap.sim.plant.rig.tilt_max_rad + math.radians(2.0)


def test_mode_switch_changes_px4_mode_only_on_change_and_offboard_needs_the_stream(tmp_path):
    ap, sent = _px4(tmp_path, """sticks:
  - {t_s: 0.0, throttle: 0.0, mode_slot: 1}
  - {t_s: 1.0, throttle: 0.0, mode_slot: 6}
  - {t_s: 2.0, throttle: 0.0, mode_slot: 4}
""")
    _run(ap, 0.5)
    assert ap.mode == "STABILIZED"
    ap._request_mode("AUTO_LOITER")                # a ground station's command: the switch did not move
    _run(ap, 0.4)
    assert ap.mode == "AUTO_LOITER"
    _run(ap, 0.2)                                  # slot 6 = COM_FLTMODE6 7 = Offboard (disarmed: accepted)
    assert ap.mode == "OFFBOARD"
    _run(ap, 1.0)                                  # slot 4 = Stabilized
    assert ap.mode == "STABILIZED" and ap.rc_counters["mode_switches"] == 3


def test_rc_channels_override_as_px4_and_rc_ignored_without_com_rc_in_mode(tmp_path):
    ap, sent = _px4(tmp_path, None)
    _run(ap, 0.1)
    assert ap.rc_pwm is None and not [m for m in sent if m.get_type() == "RC_CHANNELS"]
    ch = [1500, 1500, 1500, 1500, 2000, 1000, 65535, 65535] + [0] * 10
    msg = M.MAVLink_rc_channels_override_message(1, 1, *ch)
    ap.handle(0, msg)
    _run(ap, 0.1)
    assert ap.rc_source == "override" and ap.rc_pwm == [1500, 1500, 1500, 1500, 2000, 1000]
    assert ap.mode == "OFFBOARD"                   # slot 6, applied while disarmed
    other = M.MAVLink_rc_channels_override_message(7, 1, *ch)
    ap.handle(0, other)
    assert ap.rc_counters["overrides_ignored"] == 1
    _run(ap, 0.6)                                  # COM_RC_LOSS_T 0.5 s: the override is gone
    assert ap.rc_pwm is None and ap.rc_sticks is None
    # without the rig's RC setup (COM_RC_IN_MODE 4, nothing mapped: the bridge's defaults) RC is ignored
    ap2, _ = _px4(tmp_path, "sticks:\n  - {t_s: 0, throttle: 0, mode_slot: 6, kill: true}\n", rc_params=False)
    _run(ap2, 0.2)
    assert ap2.rc_pwm is not None and ap2.rc_sticks is None and ap2.mode == "AUTO_LOITER" and not ap2.killed


def test_bad_stick_file_on_the_command_line_exits_2(tmp_path):
    import subprocess
    import sys

    f = tmp_path / "bad.yaml"
    f.write_text("sticks:\n  - {t_s: 0, roll: 3}\n")
    r = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "run", "--rig", "f450_stand", "--sticks", str(f),
                        "--lockstep", "--duration", "0.1"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "sticks[0].roll" in r.stderr


def test_uncalibrated_rc_is_no_manual_control_but_the_kill_switch_still_blocks_arming(tmp_path):
    """RC_CHAN_CNT 0 (no QGC calibration), as measured on PX4 v1.15.3 SITL: input_rc follows the
    receiver, manual_control_setpoint is never published, the mode switch does nothing, arming
    is refused while the kill switch is on ("Preflight Fail: Kill switch engaged")."""
    ap, sent = _px4(tmp_path, "sticks:\n  - {t_s: 0, throttle: 0, mode_slot: 1, kill: true}\n"
                              "  - {t_s: 0.5, throttle: 0, mode_slot: 6, kill: true}\n")
    ap.params.set("RC_CHAN_CNT", 0)
    _run(ap, 1.0)
    assert ap.rc_pwm is not None and ap.rc_sticks is None
    assert ap.mode == "AUTO_LOITER" and ap.rc_counters["mode_switches"] == 0 and not ap.killed
    assert ap.arm_check() == "Arming denied: kill switch engaged"


def test_inverted_kill_threshold_and_a_stick_track_timed_from_arming(tmp_path):
    from companion.rc import RcMap, load_stick_track, sticks_from_pwm, switch_on

    # PX4's getRCSwitchOnOffPosition: a negative threshold inverts the switch
    assert switch_on(1.0, 0.75) and not switch_on(-1.0, 0.75)
    assert switch_on(-1.0, -0.25) and not switch_on(1.0, -0.25)
    inv = RcMap(kill_threshold=-0.25)
    assert pwm_from_sticks(Sticks(kill=True), inv)[5] == 1000 and sticks_from_pwm([1500] * 5 + [1000], inv).kill
    f = tmp_path / "armed.yaml"
    f.write_text("time_from: armed\nsticks:\n  - {t_s: 0, throttle: 0, mode_slot: 1}\n"
                 "  - {t_s: 1.0, throttle: 0, roll: 0.5, mode_slot: 1}\n")
    tr = load_stick_track(f)
    assert tr.track_time(100.0, None) == 0.0 and tr.at(tr.track_time(100.0, None)).roll == 0.0
    assert tr.at(tr.track_time(13.0, 12.0)).roll == 0.5 and tr.at(tr.track_time(12.9, 12.0)).roll == 0.0
    g = tmp_path / "bad.yaml"
    g.write_text("time_from: boot\nsticks:\n  - {t_s: 0}\n")
    with pytest.raises(Exception, match="time_from"):
        load_stick_track(g)
    # on the bridge: the roll step comes 1 s after the gesture armed the vehicle, whenever that was
    ap, sent = _px4(tmp_path, "time_from: armed\nsticks:\n  - {t_s: 0, throttle: -1.0, yaw: 1.0, mode_slot: 1}\n"
                              "  - {t_s: 1.0, throttle: 0.0, roll: 0.6, mode_slot: 1}\n")
    armed_at = []
    _run(ap, 1.6, lambda a: armed_at.append(a.t_us) if a.armed and not armed_at else None)
    assert armed_at and ap.rc_sticks.roll == 0.0 and ap.rc_sticks.yaw == 1.0     # still the first row
    seen = []
    _run(ap, 1.5, lambda a: seen.append((a.t_us, a.rc_sticks.roll)))
    first = next(t for t, r in seen if r > 0.5)
    assert 1.0e6 <= first - armed_at[0] <= 1.0e6 + 8000         # one to two control periods of detection

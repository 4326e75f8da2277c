"""The independent guard (companion/app/guard.py, issue 14 item 7): its checks on plain data,
and flown with the main loop broken on purpose (``companion fly --test-mode --test-fault``,
companion/app/fault_injection.py): the event loop blocked, and a runaway controller whose own
safety checks are skipped. Real-time bridge (in lockstep a
blocked companion would stop the vehicle's time, and nothing would need guarding); 127.0.0.1
free ports, processes stopped by PID.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from companion.app import fault_injection, fly
from companion.app.guard import Guard
from companion.app.settings import load_settings
from companion.config import ConfigError
from companion.messages import Measurement, RatesTarget, StateEstimate
from test_companion_support import ROOT, events, free_udp_port, write_config
from test_link_security import _companion_cmd, _start, _stop, _summary, _wait_line

TIMEOUT_S = 120


def _telem(att=(0.0, 0.0, 0.0, 0, 0, 0), pos=(0.0, 0.0, -1.0, 0, 0, 0)):
    return SimpleNamespace(attitude=SimpleNamespace(value=att), position=SimpleNamespace(value=pos))


def _meas(euler=(0.0, 0.0, 0.0), pos=(0.0, 0.0, -1.0)):
    return Measurement(t_s=1.0, euler_rad=euler, gyro_frd_rad_s=(0, 0, 0), pos_ned_m=pos, vel_ned_m_s=(0, 0, 0))


class _Clock:
    t = 100.0

    def __call__(self):
        return self.t


def _guard(telem, clock):
    sent, trips = [], []
    g = Guard(load_settings()["safety"], telem, sent.append, trips.append, clock=clock)
    g.engage(lambda: (0.0, 0.0, 0.0))
    return g, sent, trips


def test_the_guard_checks_liveness_tilt_geofence_estimator_and_output():
    clock = _Clock()
    tel = _telem()
    g, sent, trips = _guard(tel, clock)
    out = SimpleNamespace(estimate=None, setpoint=RatesTarget((0.1, 0.0, 0.0), 0.3))
    g.cycle(_meas(), out)
    assert g.check(clock()) is None
    clock.t += 0.29                                  # the limit is 3 x input_max_age_s 0.1 s
    assert g.check(clock()) is None
    clock.t += 0.02
    assert g.check(clock()).startswith("main loop stalled")
    g.cycle(_meas(), out)
    tel.attitude.value = (math.radians(56), 0.0, 0.0, 0, 0, 0)
    assert g.check(clock()).startswith("tilt 56.0")   # max_tilt_deg 45 + 10
    tel.attitude.value = (math.nan, 0.0, 0.0, 0, 0, 0)
    assert g.check(clock()).startswith("tilt")
    tel.attitude.value = (0.0, 0.0, 0.0, 0, 0, 0)
    tel.position.value = (0.0, 32.5, -1.0, 0, 0, 0)
    assert g.check(clock()).startswith("geofence: E = 32.50")
    tel.position.value = (0.0, 0.0, -1.0, 0, 0, 0)
    g.cycle(_meas(), SimpleNamespace(estimate=None, setpoint=RatesTarget((7.0, 0.0, 0.0), 0.3)))
    assert "body rate" in g.check(clock())
    g.cycle(_meas(), SimpleNamespace(estimate=None, setpoint=RatesTarget((0.0, 0.0, 0.0), math.nan)))
    assert g.check(clock()) == "controller output not finite"
    est = StateEstimate(t_s=1.0, pos_ned_m=(0.0, 0.0, -1.0), vel_ned_m_s=(0, 0, 0), euler_rad=(0.6, 0.0, 0.0),
                        rates_frd_rad_s=(0, 0, 0))
    g.cycle(_meas(), SimpleNamespace(estimate=est, setpoint=RatesTarget((0.0, 0.0, 0.0), 0.3)))
    assert g.check(clock()) is None                  # diverged, but not for EST_HOLD_S yet
    clock.t += 0.21
    g.cycle(_meas(), SimpleNamespace(estimate=est, setpoint=RatesTarget((0.0, 0.0, 0.0), 0.3)))
    assert g.check(clock()).startswith("estimator diverged")
    g.trip("because")
    assert sent == ["hold"] * 3 and trips == ["because"] and not g.allows_setpoint()


def _fly_parser() -> argparse.ArgumentParser:
    sub = argparse.ArgumentParser().add_subparsers()
    fly.register(sub)
    return sub.choices["fly"]


def _fly_args(*argv: str) -> argparse.Namespace:
    return _fly_parser().parse_args(list(argv))


def test_on_the_torque_path_the_guard_takes_over_after_a_tenth_of_a_second_without_a_cycle():
    """Outputs thrust_torque and motors: PX4 holds the last motor outputs open-loop while the
    setpoints stop, so the stall limit is TORQUE_PATH_STALL_S (0.1 s), not 3 x input_max_age_s."""
    from companion.app.guard import TORQUE_PATH_STALL_S

    clock = _Clock()
    g = Guard(load_settings()["safety"], _telem(), [].append, [].append, clock=clock, torque_path=True)
    g.engage(lambda: (0.0, 0.0, 0.0))
    g.cycle(_meas(), SimpleNamespace(estimate=None, setpoint=RatesTarget((0.0, 0.0, 0.0), 0.3)))
    assert TORQUE_PATH_STALL_S == 0.1
    clock.t += 0.09
    assert g.check(clock()) is None
    clock.t += 0.02
    assert g.check(clock()).startswith("main loop stalled: no control cycle for 110 ms")


def test_a_fault_is_armed_only_by_the_test_options_and_is_refused_without_test_mode(tmp_path):
    assert fault_injection.from_args(_fly_args()).kind is None
    assert fault_injection.from_args(_fly_args("--test-mode")).kind is None
    with pytest.raises(ConfigError, match="refused without --test-mode"):
        fault_injection.from_args(_fly_args("--test-fault", "runaway@2.5"))
    for bad in ("nonsense@1", "runaway", "runaway@x", "block@-1", "hang@nan"):
        with pytest.raises(ConfigError, match="give KIND@T"):
            fault_injection.from_args(_fly_args("--test-mode", "--test-fault", bad))
    f = fault_injection.from_args(_fly_args("--test-mode", "--test-fault", "runaway@2.5"))
    assert not f.due("runaway", 2.4) and f.due("runaway", 2.5) and not f.due("block", 9.0)
    assert f.announce() and not f.announce()            # its event once
    # not in the help a user reads; refused by the command itself before anything runs
    usage = _fly_parser().format_help()
    assert "--test-fault" not in usage and "--test-mode" not in usage
    r = subprocess.run([sys.executable, "-m", "companion.cli", "fly", "--test-fault", "block@1", "--log",
                        str(tmp_path / "log")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--test-fault: a fault injected for tests; refused without --test-mode" in r.stderr, \
        r.stderr[-2000:]
    assert not (tmp_path / "log").exists()


async def _flight_with_fault(tmp_path, fault: str, end_wait_s: float = 0.5, duration_s: float = 30.0):
    cfg = write_config(tmp_path / "c.yaml", f"flight: {{end_wait_s: {end_wait_s}}}")
    log_dir, truth = tmp_path / "companion", tmp_path / "truth.npz"
    p_comp = free_udp_port()
    comp = await _start(_companion_cmd(p_comp, log_dir, "--duration", f"{duration_s:g}", "--config", str(cfg),
                                       "--scenario", "hover", "--input-max-age", "0.25",
                                       "--test-mode", "--test-fault", fault))
    # PX4's offboard loss at 2 s instead of 1: the guard's 0.75 s must win by a margin no stall
    # of this shared machine (up to 0.2 s measured) can eat
    params = tmp_path / "loss.params"
    params.write_text("1\t1\tCOM_OF_LOSS_T\t2.0\t9\n")
    bridge = await _start([sys.executable, "-m", "sim_bridge.cli", "run", "--scenario", "hover",
                           "--status-interval", "3600", "--link", f"udpout://127.0.0.1:{p_comp}", "--log", str(truth),
                           "--load-params", str(params)])
    lines: list[str] = []
    try:
        await bridge.stdout.readline()
        await _wait_line(comp.stderr, "companion: flight: flying", lines)
        rc = await asyncio.wait_for(comp.wait(), TIMEOUT_S)
        _, err = await comp.communicate()
        b_out, _ = await _stop(bridge)
    finally:
        if comp.returncode is None:
            comp.kill()
            await comp.wait()
        await _stop(bridge)
    from sim_bridge.runner import FlightLog

    return rc, "".join(lines) + err.decode(errors="replace"), _summary(b_out), FlightLog.load(truth), log_dir


def _modes(tr):
    main, sub = tr.signals["mode_main"], tr.signals["mode_sub"]
    out = []
    for i in range(len(tr["t"])):
        m = (int(main[i]), int(sub[i]))
        if not out or out[-1][1] != m:
            out.append((float(tr["t"][i]), m))
    return out


OFFBOARD, LOITER, POSCTL = (6, 0), (4, 3), (3, 0)


def test_the_guard_holds_the_vehicle_while_the_event_loop_is_blocked(tmp_path):
    """Hovering at 2 m, 4.5 s after the take-off, the event loop blocks for 4.5 s (nothing of the main process runs:
    no cycle, no receive path, no heartbeat). The guard's thread asks PX4 for hold after 3 x
    input_max_age_s (0.75 s) without a cycle, well before PX4's own offboard-loss failsafe (set to
    2 s here)."""
    rc, err, bsum, tr, log_dir = asyncio.run(asyncio.wait_for(_flight_with_fault(tmp_path, "block@4.5"), TIMEOUT_S))
    assert rc == 3, err[-3000:]
    ev = events(log_dir)
    assert [e["kind"] for e in ev if e["kind"] in ("test_mode", "fault")] == ["test_mode", "fault"], ev
    assert "the event loop blocks for 4.5 s" in [e for e in ev if e["kind"] == "fault"][0]["message"]
    g = [e for e in ev if e["kind"] == "guard"]
    assert len(g) == 1 and "main loop stalled" in g[0]["message"], g
    modes = _modes(tr)
    names = [m for _, m in modes]
    assert names[-2:] == [OFFBOARD, LOITER] and POSCTL not in names, modes
    # held within the guard's limit of the last setpoint flown (the held setpoint stops changing)
    t = tr["t"]
    i_hold = int(np.searchsorted(t, modes[-1][0]))
    sp = np.concatenate([tr["sp_rates"], tr["sp_thrust"][:, None]], axis=1)[:i_hold]
    t_last = float(t[int(np.flatnonzero(np.any(sp[1:] != sp[:-1], axis=1))[-1]) + 1])
    assert modes[-1][0] - t_last < 1.5, (t_last, modes)
    assert bsum["mode"] == "AUTO_LOITER" and bsum["armed"]


def test_the_guard_takes_over_from_a_runaway_controller_whose_checks_are_broken(tmp_path):
    """Hovering at 2 m, from 4.5 s after the take-off the main loop commands a 3 rad/s roll and skips its own checks
    (45 deg tilt limit). The guard trips at its own, wider limit (55 deg), the setpoints stop at
    once, and PX4's hold levels the vehicle again (the companion watches 4 s after handing over)."""
    rc, err, bsum, tr, log_dir = asyncio.run(asyncio.wait_for(_flight_with_fault(tmp_path, "runaway@4.5", 4.0),
                                                              TIMEOUT_S))
    assert rc == 3, err[-3000:]
    ev = events(log_dir)
    fault = [e for e in ev if e["kind"] == "fault"]
    assert len(fault) == 1 and "3 rad/s roll" in fault[0]["message"], fault
    g = [e for e in ev if e["kind"] == "guard"]
    assert len(g) == 1 and g[0]["message"].startswith("the guard took over: tilt"), g
    assert not any(e["kind"] == "safety" and e["message"].startswith("tilt") for e in ev)   # its checks were off
    modes = _modes(tr)
    assert modes[-1][1] == LOITER and POSCTL not in [m for _, m in modes], modes
    e = tr["euler"]
    tilt = np.degrees(np.arccos(np.clip(np.cos(e[:, 0]) * np.cos(e[:, 1]), -1, 1)))
    i_hold = int(np.searchsorted(tr["t"], modes[-1][0]))
    assert 55.0 <= tilt[i_hold] < 90.0, tilt[i_hold]              # caught past its limit, not inverted
    assert tilt[-1] < 5.0 and bsum["mode"] == "AUTO_LOITER" and bsum["armed"]   # level again, held


def test_a_loop_slower_than_the_streams_flies_on_the_newest_data_not_behind_the_vehicle(tmp_path):
    """From 1 s after the take-off every cycle takes 6 ms longer (fault ``slow``), beyond the 4 ms
    between ATTITUDEs: the companion on a starved CPU (3-5 ms a cycle measured through real PX4
    on the shared machine, where the companion then fell 0.3-0.6 s behind PX4 and tripped its
    tilt limit in 4 of 6 Case B/C sessions). The link reads everything waiting at once and the
    cycle runs on the newest instant, skipping the older ones: the setpoints reach the vehicle
    about a cycle after the measurement they answer, on the vehicle's clock, and the flight
    ends normally."""
    from companion.app.signals import read_signals

    rc, err, bsum, tr, log_dir = asyncio.run(asyncio.wait_for(
        _flight_with_fault(tmp_path, "slow@1", duration_s=6.0), TIMEOUT_S))
    assert rc == 0, err[-3000:]
    ev = events(log_dir)
    fault = [e for e in ev if e["kind"] == "fault"]
    assert len(fault) == 1 and "6 ms longer" in fault[0]["message"], fault
    t_fault = fault[0]["t_vehicle_s"]
    c = read_signals(log_dir)
    t = np.asarray(c["t_s"], float)                          # the measurement each cycle answered
    sp = np.stack([np.asarray(c[k], float) for k in ("sp_p", "sp_q", "sp_r")], axis=1)
    t_v, sp_v = np.asarray(tr["t"], float), np.asarray(tr["sp_rates"], float)   # what the vehicle flew

    def delay_s(a: float, b: float) -> float:
        """The shift (vehicle time) that best lays the vehicle's setpoints on the companion's."""
        w = (t_v > a) & (t_v < b)
        lags = np.arange(0.0, 1.2, 0.004)
        cost = [np.mean((sp_v[w] - np.stack([np.interp(t_v[w] - L, t, sp[:, j]) for j in range(3)], axis=1)) ** 2)
                for L in lags]
        return float(lags[int(np.argmin(cost))])

    # measured (4 runs, load 6-7): 0 ms before the fault; 8-36 ms in each second of it (the
    # cycles 20-25 ms apart there: the fault's 6 ms on a starved CPU). The companion's wall
    # clock is no measure here: the real-time bridge itself fell up to 1 s behind the wall
    # clock on that machine. With the UDP link reading one datagram per loop iteration: 372-404
    # ms in each second of the fault (1 run; 620 ms behind on the wall clock in another), then
    # the tilt trip (45.4 and 53.4 deg).
    assert delay_s(t_fault - 2.0, t_fault) < 0.012
    during = [delay_s(a, a + 1.0) for a in np.arange(t_fault + 0.5, t_fault + 4.5, 1.0)]
    assert max(during) < 0.1, during
    # the fault acted: far fewer cycles than ATTITUDEs (250 Hz; measured 39-119 a second)
    after = (t > t_fault + 0.5) & (t < t_fault + 5.0)
    span = t[after][-1] - t[after][0]
    assert after.sum() < 0.8 * 250 * span, (after.sum(), span)

"""NDI-FTSMC: hover, step settling, torque-disturbance rejection, finite-time reaching of the
boundary layer, no NaN on the paper's scenarios, the three output modes, saturations,
non-finite input and every fault path, gains-file errors; the kernels' interpreted backend
against the compiled one, and row i of a batch against the one-vehicle controller. Short
flights (budget < 120 s for the file)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.config import ConfigError
from companion.control.base import FlightController
from companion.control.gains import load_gains
from companion.control.ndi_ftsmc import LIFTOFF_CLEARANCE_M, SIGNAL_NAMES, NdiFtsmc, make_ndi_ftsmc
from companion.messages import (ActuatorTarget, AttitudeTarget, Measurement, OutputMode, RatesTarget,
                                TrajectoryPoint)
from companion.mixer import Mixer
from companion.vehicle import load_vehicle
from companion.control.registry import CONTROLLERS, make_controller
from sim_bridge.dynamics import Quadrotor
from sim_bridge.runner import run_closed_loop
from sim_bridge.scenario import load_scenario

# Documented in docs/control.md ("Step response"): 1 m north step, default gains, gyro rates.
STEP_SETTLING_BOUND_S = 4.0       # within ±5 cm of the target after this long
STEP_OVERSHOOT_BOUND_M = 0.10


@pytest.fixture(scope="module")
def params():
    return load_vehicle("f450")


def _meas(t=0.0, pos=(0.0, 0.0, -2.0), vel=(0.0, 0.0, 0.0), euler=(0.0, 0.0, 0.0), gyro=(0.0, 0.0, 0.0)):
    return Measurement(t, euler, gyro, pos, vel)


# --- structure ------------------------------------------------------------------------------
def test_is_a_flight_controller_and_registered(params):
    c = NdiFtsmc(params, "default")
    assert isinstance(c, FlightController)
    assert "ndi_ftsmc" in CONTROLLERS and "ndi_ftsmc_slnn" in CONTROLLERS


def test_hover_equilibrium_needs_weight_and_no_torque(params):
    c = NdiFtsmc(params, "default", OutputMode.ACTUATORS)
    c.reset(_meas())
    out = c.update(_meas(0.004), TrajectoryPoint(0.004, (0.0, 0.0, -2.0)))
    sp = out.setpoint
    assert isinstance(sp, ActuatorTarget)
    assert sp.thrust_norm == pytest.approx(params.hover_thrust_normalised, rel=1e-9)
    assert max(abs(v) for v in sp.torque_norm) < 1e-12
    assert out.signals["phi_d"] == 0.0 and out.signals["theta_d"] == 0.0


def test_desired_attitude_signs_in_ned(params):
    """North error → nose down (θ_d < 0); east error → right wing down (φ_d > 0);
    vehicle below the reference (ref up) → more thrust. (In the air: a land detector says so.)"""
    c = NdiFtsmc(params, "default")
    c.set_landed(False)
    c.reset(_meas())
    s = c.update(_meas(0.004), TrajectoryPoint(0.004, (0.5, 0.0, -2.0))).signals
    assert s["theta_d"] < -0.01 and abs(s["phi_d"]) < 1e-9
    c.reset(_meas())
    s = c.update(_meas(0.004), TrajectoryPoint(0.004, (0.0, 0.5, -2.0))).signals
    assert s["phi_d"] > 0.01 and abs(s["theta_d"]) < 1e-9
    c.reset(_meas())
    s = c.update(_meas(0.004), TrajectoryPoint(0.004, (0.0, 0.0, -2.5))).signals
    assert s["thrust_n"] > params.weight_n * 1.01
    # with yaw 90° a north error is a roll: φ_d = asin(u_x sψ − u_y cψ) with u_x < 0 → φ_d < 0
    c.reset(_meas(euler=(0.0, 0.0, math.pi / 2)))
    ref = TrajectoryPoint(0.004, (0.5, 0.0, -2.0), yaw_rad=math.pi / 2)
    s = c.update(_meas(0.004, euler=(0.0, 0.0, math.pi / 2)), ref).signals
    assert s["phi_d"] < -0.01 and abs(s["theta_d"]) < 1e-6


def test_saturations_tilt_thrust_torque(params):
    g = load_gains("default")
    c = NdiFtsmc(params, g, OutputMode.ACTUATORS)
    c.set_landed(False)
    c.reset(_meas())
    # 100 m off in every axis, an absurd acceleration asked, tumbling: every limit is hit,
    # nothing goes beyond it
    out = c.update(_meas(0.004, euler=(0.5, -0.4, 0.3), gyro=(5.0, -5.0, 3.0)),
                   TrajectoryPoint(0.004, (100.0, -100.0, -100.0), acc_ned_m_s2=(30.0, -30.0, -30.0)))
    s = out.signals
    tilt = math.acos(math.cos(s["phi_d"]) * math.cos(s["theta_d"]))
    assert tilt <= math.radians(g.limits["tilt_max_deg"]) + 1e-9
    assert s["tilt_limited"] == 1.0
    assert g.limits["thrust_min_norm"] - 1e-12 <= out.setpoint.thrust_norm <= g.limits["thrust_max_norm"] + 1e-12
    assert all(abs(v) <= 1.0 + 1e-12 for v in out.setpoint.torque_norm)
    # and the other way: climbing fast far above the reference → the minimum thrust, no less
    c.reset(_meas())
    out = c.update(_meas(0.004, vel=(0.0, 0.0, -20.0)), TrajectoryPoint(0.004, (0.0, 0.0, 100.0)))
    assert out.setpoint.thrust_norm == pytest.approx(g.limits["thrust_min_norm"])
    assert out.signals["thrust_limited"] == 1.0


def test_on_the_ground_only_vertical_thrust_then_the_takeoff_tilt_limit(params):
    """Landed: level attitude whatever the position error (the ground holds the attitude, a
    tilt command would only saturate the torques); after lift-off the tilt limit starts at
    tilt_max_takeoff_deg and rises to tilt_max_deg at 0.2 rad/s, as PX4 does."""
    g = load_gains("default")
    c = NdiFtsmc(params, g, OutputMode.ACTUATORS)
    c.reset(_meas(pos=(0.0, 0.0, 0.0)))
    far = TrajectoryPoint(0.004, (0.0, 6.0, -0.1), vel_ned_m_s=(1.0, 0.0, -0.1))
    out = c.update(_meas(0.004, pos=(0.0, 0.0, 0.0)), far)
    assert out.signals["landed"] == 1.0
    assert out.signals["phi_d"] == 0.0 and out.signals["theta_d"] == 0.0
    assert out.signals["thrust_n"] > 0.0
    assert max(abs(v) for v in out.setpoint.torque_norm) < 1e-9   # level and at rest: no torque

    def tilt_after(t_s):
        c.set_landed(False)
        s = c.update(_meas(t_s, pos=(0.0, 0.0, -0.2)), far).signals
        return math.acos(math.cos(s["phi_d"]) * math.cos(s["theta_d"]))

    t0 = tilt_after(0.008)
    assert t0 == pytest.approx(math.radians(g.limits["tilt_max_takeoff_deg"]) + 0.2 * 0.004, abs=1e-6)
    t = 0.008
    while t < 4.0:
        t += 0.004
        last = tilt_after(t)
    assert last == pytest.approx(math.radians(g.limits["tilt_max_deg"]), abs=1e-9)


def test_non_finite_input_gives_safe_setpoint_and_flag(params):
    for mode, kind in ((OutputMode.ACTUATORS, ActuatorTarget), (OutputMode.RATES, RatesTarget),
                       (OutputMode.ATTITUDE, AttitudeTarget)):
        c = NdiFtsmc(params, "default", mode)
        c.reset(_meas())
        for bad in (_meas(0.004, pos=(math.nan, 0.0, -2.0)), _meas(0.004, euler=(0.0, math.inf, 0.0)),
                    _meas(0.004, gyro=(math.nan, 0.0, 0.0))):
            out = c.update(bad, TrajectoryPoint(0.004, (0.0, 0.0, -2.0)))
            assert isinstance(out.setpoint, kind)
            assert out.setpoint.thrust_norm == pytest.approx(params.hover_thrust_normalised)
            assert out.signals["nonfinite_input"] == 1.0 and out.signals["healthy"] == 0.0
        out = c.update(_meas(0.008), TrajectoryPoint(math.nan, (math.nan, 0.0, -2.0)))
        assert out.signals["healthy"] == 0.0
        # recovers on the next good sample
        out = c.update(_meas(0.012), TrajectoryPoint(0.012, (0.0, 0.0, -2.0)))
        assert out.signals["healthy"] == 1.0 and out.signals["nonfinite_input"] == 0.0


def test_land_detector_and_external_override(params):
    c = NdiFtsmc(params, "default")
    c.reset(_meas(pos=(0.0, 0.0, 0.0)))
    ref = TrajectoryPoint(0.0, (0.0, 0.0, -2.0))
    assert c.update(_meas(0.004, pos=(0.0, 0.0, 0.0)), ref).signals["landed"] == 1.0
    # a noisy height alone (the paper's z noise) is not a lift-off
    assert c.update(_meas(0.008, pos=(0.0, 0.0, -0.3)), ref).signals["landed"] == 1.0
    # climbing at 0.3 m/s: landed until the integrated climb passes LIFTOFF_CLEARANCE_M (a leg
    # may still touch before), then airborne, and it stays so (latched) when it stops again
    t, z, flags = 0.008, 0.0, []
    while t < 0.4:
        t += 0.004
        z -= 0.3 * 0.004
        flags.append(c.update(_meas(t, pos=(0.0, 0.0, z), vel=(0.0, 0.0, -0.3)), ref).signals["landed"])
    k = flags.index(0.0)
    assert all(f == 1.0 for f in flags[:k]) and all(f == 0.0 for f in flags[k:])
    assert 0.3 * 0.004 * (k + 1) == pytest.approx(LIFTOFF_CLEARANCE_M, abs=0.3 * 0.004)
    assert c.update(_meas(0.404, pos=(0.0, 0.0, z)), ref).signals["landed"] == 0.0
    c.set_landed(True)
    assert c.update(_meas(0.408, pos=(0.0, 0.0, z)), ref).signals["landed"] == 1.0
    # the external detector says "in air": the ground's rules hold until the climb clears
    c.set_landed(False)
    assert c.update(_meas(0.412, pos=(0.0, 0.0, z), vel=(0.0, 0.0, -0.3)), ref).signals["landed"] == 1.0
    t = 0.412
    while t < 0.412 + 0.004 * (k + 2):
        t += 0.004
        out = c.update(_meas(t, pos=(0.0, 0.0, z), vel=(0.0, 0.0, -0.3)), ref)
    assert out.signals["landed"] == 0.0
    c.set_landed(None)
    assert c.update(_meas(t + 0.004, pos=(0.0, 0.0, z)), ref).signals["landed"] == 0.0


def test_external_in_air_and_moving_sideways_is_off_the_ground(params):
    """PX4's "in air" comes long before the climb clears LIFTOFF_CLEARANCE_M; a vehicle the wind
    moves sideways meanwhile is not held by its legs: the ground's rules end at once (as the
    built-in heuristic's), so its position loop acts before a drift builds up (issue 22, item 5)."""
    ref = TrajectoryPoint(0.0, (0.0, 0.0, -1.0))
    for v_side, n_landed in ((0.05, 50), (0.15, 0)):
        for vel in ((v_side, 0.0, 0.0), (0.0, -v_side, 0.0)):
            c = NdiFtsmc(params, "default")
            c.reset(_meas(pos=(0.0, 0.0, 0.0)))
            c.set_landed(True)
            assert c.update(_meas(0.004, pos=(0.0, 0.0, 0.0)), ref).signals["landed"] == 1.0
            c.set_landed(False)
            flags = [c.update(_meas(0.004 * (k + 2), pos=(0.0, 0.0, 0.0), vel=vel), ref).signals["landed"]
                     for k in range(50)]
            assert flags.count(1.0) == n_landed, (vel, flags)
            if n_landed == 0:   # latched: stopping again does not put it back on the ground
                assert c.update(_meas(0.3, pos=(0.0, 0.0, 0.0)), ref).signals["landed"] == 0.0


def test_external_in_air_with_the_estimators_ground_velocity_is_still_held(params):
    """PX4 SIH's EKF2 shows 0.1-0.33 m/s sideways and up to 0.25 m/s up while the vehicle
    stands on the ground. That velocity, unchanged after PX4's "in air", is the estimator's
    error, not a drift or a climb: the ground's rules hold (it released the vehicle on its legs,
    the attitude reference stepped to 12 deg and the observer tripped, 3 of 8 SIH take-offs);
    a change of velocity beyond LIFTOFF_DRIFT_M_S from it ends them at once."""
    ref = TrajectoryPoint(0.0, (0.0, 0.0, -1.0))
    bias = (0.05, 0.3, -0.25)
    c = NdiFtsmc(params, "default")
    c.reset(_meas(pos=(0.0, 0.0, 0.0)))
    c.set_landed(True)
    t = 0.0
    for _ in range(250):      # 1 s on the ground: the mean settles on the bias
        t += 0.004
        assert c.update(_meas(t, pos=(0.0, 0.0, 0.0), vel=bias), ref).signals["landed"] == 1.0
    c.set_landed(False)
    flags = []
    for _ in range(50):
        t += 0.004
        flags.append(c.update(_meas(t, pos=(0.0, 0.0, 0.0), vel=bias), ref).signals["landed"])
    assert flags.count(1.0) == 50, flags
    moved = (bias[0], bias[1] + 0.15, bias[2])
    t += 0.004
    assert c.update(_meas(t, pos=(0.0, 0.0, 0.0), vel=moved), ref).signals["landed"] == 0.0


def test_position_filter_cuts_position_noise(params):
    """z measured with the paper's noise (variance 0.02 m²), velocity exact: the
    complementary filter (model.position_filter_gain_1_s) cuts the thrust jitter."""
    g = load_gains("default")
    assert g.model["position_filter_gain_1_s"] > 0.0
    raw = yaml.safe_load((Path(__file__).resolve().parent.parent / "configs/gains/default.yaml").read_text())
    raw["model"]["position_filter_gain_1_s"] = 0.0
    from companion.control.gains import gains_from_dict
    g_off = gains_from_dict(raw)
    stds = []
    for gains in (g, g_off):
        rng = np.random.default_rng(3)
        c = NdiFtsmc(params, gains)
        c.reset(_meas(pos=(0.0, 0.0, -2.0)))
        c.set_landed(False)
        thr = []
        for k in range(1, 1000):
            z = -2.0 + math.sqrt(0.02) * rng.standard_normal()
            thr.append(c.update(_meas(k * 0.004, pos=(0.0, 0.0, z)), TrajectoryPoint(k * 0.004, (0.0, 0.0, -2.0)))
                       .signals["thrust_n"])
        stds.append(float(np.std(thr[250:])))
    assert stds[0] < 0.3 * stds[1]


# --- flights --------------------------------------------------------------------------------
def _fly(name, duration, controller, params):
    sc = load_scenario(name).with_duration(duration)
    return run_closed_loop(sc, controller, params)


def test_holds_hover(params):
    log = _fly("hover", 12.0, NdiFtsmc(params, "default"), params)
    late = log.t >= 8.0
    err = log.ref_pos[late] - log.pos[late]
    assert np.abs(err).max() < 0.02
    assert np.degrees(np.abs(log.euler[late]).max()) < 0.5
    assert not log.meta.get("diverged")


#: docs/control.md, "Step response": rise to 90 % [s], overshoot [m], within ±5 cm after [s],
#: per gains file, as printed there (2 decimals of a second, 1 mm). The flight is deterministic
#: (no noise, no wind): measured 2026-12-23 in 3 runs, the same numbers (default 0.788 s,
#: 0.08862 m, 1.736 s; hand_tuned 0.948 s, 0.07470 m, 2.216 s; paper 1.292 s, 0.03029 m,
#: 1.436 s; the times are whole 4 ms control periods), so the bound is the printed precision,
#: not a spread: one control period more or less, or a gain moved a few %, fails it.
STEP_FIGURES = {"default": (0.79, 0.089, 1.74), "hand_tuned": (0.95, 0.075, 2.22), "paper": (1.29, 0.030, 1.44)}


@pytest.mark.parametrize("gains", list(STEP_FIGURES))
def test_step_settles_within_documented_time(params, gains):
    log = _fly("step", 17.0, NdiFtsmc(params, gains), params)
    t, north = log.t, log.pos[:, 0]
    after = t >= 10.0
    outside = np.where(after & (np.abs(north - 1.0) > 0.05))[0]
    settling = t[outside[-1]] - 10.0 if len(outside) else 0.0
    overshoot = north[after].max() - 1.0
    rise = t[np.argmax(after & (north >= 0.9))] - 10.0
    assert settling < STEP_SETTLING_BOUND_S      # the documented bounds (the spec) ...
    assert overshoot < STEP_OVERSHOOT_BOUND_M
    assert np.abs(log.pos[t >= 15.0, 0] - 1.0).max() < 0.05
    want = STEP_FIGURES[gains]                   # ... and the figures docs/control.md quotes
    assert abs(rise - want[0]) <= 0.005 + 1e-9, (gains, rise)
    assert abs(overshoot - want[1]) <= 0.0005 + 1e-9, (gains, overshoot)
    assert abs(settling - want[2]) <= 0.005 + 1e-9, (gains, settling)


def test_sliding_variables_reach_the_boundary_layer_in_finite_time_and_stay(params):
    g = load_gains("default")
    log = _fly("step", 16.0, NdiFtsmc(params, g), params)
    t = log.t
    after = t >= 10.0
    s = log.signals["s_x"]
    phi = g.position.boundary_layer[0]
    assert np.abs(s[after][0]) > phi            # the step throws s out of the layer …
    inside = np.abs(s) <= phi
    first = np.argmax(after & inside)           # … it comes back in finite time …
    assert t[first] - 10.0 < 3.0
    # docs/control.md: back in the layer 0.52 s after the step (deterministic: 0.520 s in 3 runs
    # of 2026-12-23, 130 control periods; the hand-tuned gains 0.616 s)
    assert abs(t[first] - 10.0 - 0.52) <= 0.005 + 1e-9, t[first] - 10.0
    assert inside[first:].all()                 # … and stays
    # the attitude surfaces: the step of θ_d throws s_theta out too; back in and staying
    s_th = np.abs(log.signals["s_theta"])
    assert s_th[after][0] > g.attitude.boundary_layer[1]
    for name, k in (("s_phi", 0), ("s_theta", 1), ("s_psi", 2)):
        assert (np.abs(log.signals[name][t >= 12.0]) <= g.attitude.boundary_layer[k]).all(), name


def test_rejects_constant_torque_disturbance(params):
    """Plant driven directly (the runner has no external-torque hook): hover at 2 m, then a
    constant 0.15 N m roll + 0.15 N m pitch + 0.05 N m yaw disturbance from t = 3 s."""
    mixer = Mixer(params)
    plant = Quadrotor(params, dt_s=0.001, pos_ned_m=(0.0, 0.0, 0.0))
    c = NdiFtsmc(params, "default", OutputMode.ACTUATORS)
    ref = TrajectoryPoint(0.0, (0.0, 0.0, -2.0))
    st = plant.state
    c.reset(Measurement(st.t_s, st.euler_rad, st.rates_frd_rad_s, st.pos_ned_m, st.vel_ned_m_s))
    worst_late = 0.0
    worst_att_late = 0.0
    for k in range(int(12.0 * 250)):
        st = plant.state
        out = c.update(Measurement(st.t_s, st.euler_rad, st.rates_frd_rad_s, st.pos_ned_m, st.vel_ned_m_s), ref)
        sp = out.setpoint
        u = mixer.motor_commands(sp.thrust_norm, sp.torque_norm)
        dist = (0.15, 0.15, 0.05) if st.t_s >= 3.0 else (0.0, 0.0, 0.0)
        for _ in range(4):
            plant.step(u, ext_torque_frd_nm=dist)
        if st.t_s >= 9.0:
            e = max(abs(ref.pos_ned_m[i] - st.pos_ned_m[i]) for i in range(3))
            worst_late = max(worst_late, e)
            worst_att_late = max(worst_att_late, max(abs(v) for v in st.euler_rad))
    assert worst_late < 0.05
    assert math.degrees(worst_att_late) < 1.0


def test_three_output_modes_fly_the_circle(params):
    """attitude and rates modes through the emulated PX4 inner loops, actuators mixed."""
    for mode in (OutputMode.ATTITUDE, OutputMode.RATES, OutputMode.ACTUATORS):
        log = _fly("nominal", 20.0, NdiFtsmc(params, "default", mode), params)
        late = log.t >= 8.0
        err = np.linalg.norm(log.ref_pos[late] - log.pos[late], axis=1)
        assert not log.meta.get("diverged"), mode
        assert math.sqrt(float(np.mean(err ** 2))) < 0.15, mode
        assert log.meta.get("fallback_cycles", 0) == 0


def test_rates_mode_flies_through_48_ms_of_link_round_trip(params):
    """The PX4-mode loops keep their margin against a companion-PX4 link delay: 24 ms each way
    (sim_bridge.runner.delay_line), MLNN observer, take-off phase, the circle. With the
    actuator-tuned vertical loop and angle loop (before attitude_px4_modes) the same flight
    oscillated at 1.1 Hz from 32 ms of round trip: tilt 56 deg, roll/pitch rate RMS 2.7 rad/s
    (benchmarks/link_delay_margin.py). The flight is that benchmark's (15 s), so the row of
    docs/reliability.md's table it gives ("rates, now", 48 ms: 0.048 m / 7.2° / 0.31 rad/s) is
    asserted to its printed digits: deterministic, 3 runs of 2026-12-23 gave 0.047578 m, 7.2322°,
    0.30634 rad/s; the older bounds (tilt < 15°, rate RMS < 0.8) stay as the physics' line
    between flying and oscillating."""
    from companion.takeoff import TakeoffSettings
    from sim_bridge.runner import delay_line

    ctrl = make_controller("ndi_ftsmc", params, None, OutputMode.RATES)
    assert ctrl.attitude_gains.k_p[0] < load_gains("default").attitude.k_p[0]   # its own section
    sc = load_scenario("nominal").with_duration(15.0)
    log = run_closed_loop(sc, ctrl, params, measurement_transform=delay_line(6), setpoint_transform=delay_line(6),
                          takeoff=TakeoffSettings())
    fly = log.t >= log.meta["trajectory_start_s"] + 2.0
    tilt = np.degrees(np.arccos(np.cos(log.euler[fly, 0]) * np.cos(log.euler[fly, 1])))
    pq_rms = float(np.sqrt(np.mean(log.rates[fly, :2] ** 2)))
    err = np.linalg.norm(log.ref_pos[fly] - log.pos[fly], axis=1)
    assert tilt.max() < 15.0 and pq_rms < 0.8, (tilt.max(), pq_rms)
    assert float(np.sqrt(np.mean(err ** 2))) < 0.1
    assert abs(float(np.sqrt(np.mean(err ** 2))) - 0.048) <= 0.0005 + 1e-9, float(np.sqrt(np.mean(err ** 2)))
    assert abs(tilt.max() - 7.2) <= 0.05 + 1e-9 and abs(pq_rms - 0.31) <= 0.005 + 1e-9, (tilt.max(), pq_rms)
    assert float(np.std(log.sp_thrust[fly])) < 0.02     # no vertical ringing


def test_delay_line_returns_what_it_was_given_n_calls_ago():
    from sim_bridge.runner import delay_line

    d = delay_line(2)
    assert [d(x) for x in range(5)] == [0, 0, 0, 1, 2]
    assert [delay_line(0)(x) for x in range(3)] == [0, 1, 2]
    with pytest.raises(ValueError, match="cycles"):
        delay_line(-1)


@pytest.mark.parametrize("name", ["nominal", "case_a", "case_b", "case_c"])
def test_no_nan_on_the_paper_scenarios_with_the_observer(params, name):
    ctrl = make_controller("ndi_ftsmc", params, None, OutputMode.ACTUATORS)
    log = _fly(name, 12.0, ctrl, params)
    assert not log.meta.get("diverged")
    assert log.meta.get("nonfinite_outputs", 0) == 0 and log.meta.get("controller_errors", 0) == 0
    for key in ("pos", "euler", "est_rates", "sp_torque", "sp_thrust", "motor_cmd"):
        assert np.isfinite(log[key]).all(), key
    for key in ("s_x", "s_y", "s_z", "s_phi", "s_theta", "s_psi", "tau_x", "thrust_n", "phi_d", "theta_d", "psi_d"):
        assert np.isfinite(log.signals[key]).all(), key


# --- gains files ----------------------------------------------------------------------------
def test_shipped_gains_load(params):
    for name in ("paper", "default"):
        g = load_gains(name)
        assert g.position.k_p[0] > 0 and g.attitude.K_f[0] > 0
        assert g.observer is not None


def test_gains_errors_name_file_key_and_range(tmp_path: Path):
    good = yaml.safe_load((Path(__file__).resolve().parent.parent / "configs/gains/default.yaml").read_text())

    def write(d):
        p = tmp_path / "g.yaml"
        p.write_text(yaml.safe_dump(d))
        return p

    with pytest.raises(ConfigError, match="file not found"):
        load_gains(tmp_path / "missing.yaml")
    bad = dict(good, position=dict(good["position"], k_p=[1.0, -1.0, 1.0]))
    with pytest.raises(ConfigError) as ei:
        load_gains(write(bad))
    assert "position.k_p[1]" in str(ei.value) and "g.yaml" in str(ei.value) and "allowed" in str(ei.value)
    bad = dict(good, attitude=dict(good["attitude"], alpha_f=1.5))
    with pytest.raises(ConfigError, match=r"attitude\.alpha_f"):
        load_gains(write(bad))
    bad = dict(good, position=dict(good["position"], k_q=[1, 1, 1]))
    with pytest.raises(ConfigError, match=r"position\.k_q.*unknown key"):
        load_gains(write(bad))
    bad = dict(good)
    del bad["attitude"]
    with pytest.raises(ConfigError, match=r"attitude.*required"):
        load_gains(write(bad))
    bad = dict(good, attitude_px4_modes=dict(good["attitude_px4_modes"], k_p=[4.0, 4.0]))
    with pytest.raises(ConfigError, match=r"attitude_px4_modes\.k_p"):
        load_gains(write(bad))
    # without the PX4-mode sections those modes fly the actuator gains
    g = load_gains(write({k: v for k, v in good.items() if not k.endswith("_px4_modes")}))
    assert g.attitude_px4_modes == g.attitude and g.position_px4_modes == g.position
    bad = dict(good, limits=dict(good.get("limits") or {}, thrust_min_norm=0.9, thrust_max_norm=0.5))
    with pytest.raises(ConfigError, match=r"limits\.thrust_min_norm"):
        load_gains(write(bad))
    bad = dict(good, observer=dict(good.get("observer") or {}, gamma=-1.0))
    with pytest.raises(ConfigError, match=r"observer\.gamma"):
        load_gains(write(bad))
    with pytest.raises(ConfigError):
        NdiFtsmc(load_vehicle("f450"), write(dict(good, position=dict(good["position"], boundary_layer=[0, 1, 1]))))


# --- the edge cases, the kernels' backends, the batch ----------------------------------------------
NAN, INF = math.nan, math.inf


def _smeas(t, pos=(0.0, 0.0, -1.0), vel=(0.0, 0.0, 0.0), eul=(0.01, -0.02, 0.3), gyro=(0.01, 0.0, -0.01), quat=None):
    return Measurement(t, eul, gyro, pos, vel, None, quat)


def _stp(pos=(0.0, 0.0, -1.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), yaw=0.3, yaw_rate=0.0):
    return TrajectoryPoint(t_s=0.0, pos_ned_m=pos, vel_ned_m_s=vel, acc_ned_m_s2=acc, yaw_rad=yaw, yaw_rate_rad_s=yaw_rate)


def _script(k: int):
    """A cycle of the edge-case script: (call, args)."""
    t = 0.004 * k
    hover = _smeas(t, pos=(0.1, -0.1, -1.0 - 0.001 * k), vel=(0.2, 0.0, -0.1))
    if k < 40:         # on the ground, then a far reference: tilt, thrust and torque limits
        return "update", (_smeas(t, pos=(0.0, 0.0, 0.0)), _stp(pos=(30.0, -40.0, -20.0), vel=(3.0, 0.0, -2.0)))
    if k < 80:         # in the air, saturating: a 60 m step, a fast yaw, a large attitude error
        return "update", (_smeas(t, pos=(0.0, 0.0, -2.0), vel=(1.0, -2.0, 0.5), eul=(0.6, -0.5, 3.1),
                                 gyro=(2.0, -3.0, 4.0)), _stp(pos=(60.0, 0.0, -5.0), yaw=-3.0, yaw_rate=2.0))
    if k == 80:
        return "set_landed", (True,)
    if k < 100:        # an external detector: on the ground, a measured descent ignored
        return "update", (_smeas(t, pos=(0.0, 0.0, -0.01), vel=(0.0, 0.0, 0.3)), _stp())
    if k == 100:
        return "set_landed", (False,)
    if k < 120:        # its "in air", within the lift-off clearance, then clear of it
        return "update", (_smeas(t, pos=(0.0, 0.0, -0.02 * (k - 100)), vel=(0.0, 0.0, -0.5)), _stp(pos=(0.0, 0.0, -2.0)))
    if k == 120:
        return "set_landed", (None,)
    bad = {
        121: _smeas(t, pos=(NAN, 0.0, -1.0)),                    # non-finite input
        123: _smeas(t, gyro=None),                               # no gyro: observer on the angles
        125: _smeas(t, gyro=(NAN, 0.0, 0.0)),
        127: _smeas(t, gyro=(0.1, 0.2)),                         # malformed vectors
        129: _smeas(t, vel=None),
        131: _smeas(t, eul=(0.0, INF, 0.0)),
        133: _smeas(t - 0.01),                                   # the clock gone back
        135: _smeas(t + 0.2),                                    # a gap: dt clamped
    }
    if k in bad:
        return "update", (bad[k], _stp())
    if k == 137:
        return "update", (hover, _stp(pos=(NAN, 0.0, 0.0)))
    if k == 139:
        return "update", (hover, _stp(yaw_rate=INF))
    if 140 <= k < 160:  # the test rig's call, saturating and not
        return "update_attitude", (hover, 0.3 * (k - 150), -0.2, 2.0, 0.5, 0.2 + 0.05 * (k - 150))
    if k == 160:
        return "update_attitude", (hover, NAN, 0.0, 0.0, 0.0, 0.5)
    if k == 161:
        return "reset", (hover,)
    if k == 170:
        return "trip", ()                                        # NaN weights: the observer trips
    return "update", (hover, _stp(pos=(0.5, -0.5, -1.5), vel=(0.3, 0.0, 0.0)))


def _numbers(out) -> tuple[np.ndarray, list]:
    """Every number of a ControlOutput (setpoint, estimate, signals) and its structure."""
    sp = out.setpoint
    vals = [float(v) for f in ("q", "rates_frd_rad_s", "torque_norm") if hasattr(sp, f) for v in getattr(sp, f)]
    vals += [sp.thrust_norm, getattr(sp, "yaw_rate_ff_rad_s", 0.0)]
    e = out.estimate
    if e is not None:
        vals += [e.t_s, *e.pos_ned_m, *e.vel_ned_m_s, *e.euler_rad, *e.rates_frd_rad_s, float(e.healthy)]
    sig = dict(out.signals)
    return np.array(vals + [sig[k] for k in sorted(sig)], dtype=float), [type(sp).__name__, e is None, *sorted(sig)]


def _run_script(ctrl, n: int = 200):
    rows = []
    for k in range(n):
        call, args = _script(k)
        if call == "set_landed":
            ctrl.set_landed(*args)
        elif call == "reset":
            ctrl.reset(*args)
        elif call == "trip":
            if ctrl.observer is not None:
                ctrl.observer.net.Wa[0][0, 0] = NAN
        else:
            out = getattr(ctrl, call)(*args)
            rows.append((k, _numbers(out), ctrl.last_fault, ctrl._n_nonfinite, dict(out.signals)))
    return rows


def _scripted(output, variant, backend=None):
    ctrl = make_ndi_ftsmc(load_vehicle("f450"), None, output, variant, backend=backend)
    ctrl.reset(_smeas(0.0, pos=(0.0, 0.0, 0.0)))
    return ctrl, _run_script(ctrl)


@pytest.mark.parametrize("output", ["actuators", "rates", "attitude"])
@pytest.mark.parametrize("variant", ["mlnn", "none"])
def test_every_fault_gives_the_safe_setpoint_named_and_counted(output, variant):
    """Saturation, the land detector and the external one, update_attitude, resets, bad input
    of every kind, an observer trip: the safe setpoint where the input is bad (level, hover,
    named in last_fault, counted); a bad gyro under an observer is only flagged (the observer
    flies on the angles)."""
    ctrl, rows = _scripted(output, variant)
    hover = load_vehicle("f450").hover_thrust_normalised
    faults = set()
    for k, (vals, keys), fault, count, sig in rows:
        faults.add(fault)
        if sig["healthy"] == 0.0:
            assert sig["nonfinite_input"] == 1.0 and sig["nonfinite_count"] == count and fault, k
            assert sig["thrust_norm"] == hover and sig["phi_d"] == 0.0 and sig["theta_d"] == 0.0, k
    want = {"non-finite input"} | ({"non-finite gyro"} if variant == "none" else set())
    assert faults >= want, faults
    assert max(r[3] for r in rows) >= 6
    limited = {n: max(r[4][n] for r in rows) for n in ("tilt_limited", "thrust_limited", "torque_limited")}
    assert limited == {"tilt_limited": 1.0, "thrust_limited": 1.0, "torque_limited": 1.0}
    if variant == "mlnn":                            # the NaN weight tripped the observer
        assert rows[-1][4]["obs_healthy"] == 0.0 and rows[-1][4]["observer_healthy"] == 0.0


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    with np.errstate(invalid="ignore"):
        d = np.where((a == b) | (np.isnan(a) & np.isnan(b)), 0.0, np.abs(a - b) / np.maximum(1.0, np.abs(a)))
    return float(np.max(d, initial=0.0))


#: the interpreted backend (the kernels' Python source) against the compiled one: the same
#: operations in the same order and the same libm, so equal in practice (measured: to the bit);
#: 1e-12 leaves room for a compiler's contraction of a multiply-add on another machine
INTERPRETED_REL = 1e-12


@pytest.mark.parametrize("output", ["actuators", "rates", "attitude"])
def test_the_interpreted_kernels_fly_the_compiled_numbers(output):
    """A short Case C closed loop from the ground with the take-off phase (1.6 s: landed, lift-
    off, the climb) on the MLNN observer, then the edge-case script: the interpreted backend's
    flight and outputs are the compiled one's."""
    from companion.takeoff import TakeoffSettings

    sc = load_scenario("case_c").with_duration(1.6)
    vehicle = sc.nominal_vehicle()
    logs = [run_closed_loop(sc, make_ndi_ftsmc(vehicle, None, output, "mlnn", backend=b), vehicle,
                            takeoff=TakeoffSettings()) for b in ("compiled", "interpreted")]
    a, b = logs
    assert sorted(a.data) == sorted(b.data) and sorted(a.signals) == sorted(b.signals)
    for k in a.data:
        assert _rel(np.asarray(a[k], dtype=float), np.asarray(b[k], dtype=float)) <= INTERPRETED_REL, k
    for k in a.signals:
        assert _rel(np.asarray(a.signals[k], dtype=float), np.asarray(b.signals[k], dtype=float)) <= INTERPRETED_REL, k
    assert set(a.signals["landed"]) == {0.0, 1.0}
    _, rows_c = _scripted(output, "none", "compiled")
    _, rows_i = _scripted(output, "none", "interpreted")
    for (k, (x, kx), fx, nx, _), (_, (y, ky), fy, ny, _) in zip(rows_c, rows_i):
        assert kx == ky and (fx, nx) == (fy, ny), k
        assert _rel(x, y) <= INTERPRETED_REL, k


def test_the_backend_is_compiled_unless_asked_and_an_argument_beats_the_environment(monkeypatch, params):
    assert make_controller("ndi_ftsmc", params, None, "rates").backend == "compiled"
    monkeypatch.setenv("COMPANION_KERNELS", "interpreted")
    assert make_controller("ndi_ftsmc", params, None, "rates").backend == "interpreted"
    assert NdiFtsmc(params, "default", backend="compiled").backend == "compiled"
    with pytest.raises(ValueError, match="kernel backend"):
        NdiFtsmc(params, "default", backend="fast")


def test_the_signals_are_a_mapping_of_the_cycles_own_values(params):
    c = NdiFtsmc(params, "default", "rates")
    c.reset(_smeas(0.0))
    outs = [c.update(_smeas(0.004 * k), _stp(pos=(0.1 * k, 0.0, -1.0))) for k in range(1, 4)]
    d = NdiFtsmc(params, "default", "rates")
    d.reset(_smeas(0.0))
    first = d.update(_smeas(0.004), _stp(pos=(0.1, 0.0, -1.0))).signals.copy()
    assert dict(outs[0].signals) == first and outs[0].signals == first     # the first cycle's, after two more
    s = outs[-1].signals
    assert len(s) == len(first) and "s_x" in s and "nope" not in s and s.get("nope", 7.0) == 7.0
    assert sorted(s) == sorted(first) and s["healthy"] == 1.0 and s["s_x"] != first["s_x"]
    s["t_traj_s"] = 1.0                                                  # writable, as a dict
    assert s["t_traj_s"] == 1.0 and s.copy()["t_traj_s"] == 1.0


@pytest.mark.parametrize("output", ["actuators", "rates", "attitude"])
@pytest.mark.parametrize("observer", [False, True])
def test_row_i_of_a_batch_is_the_one_vehicle_controller_to_the_bit(params, output, observer):
    """Five vehicles, three gain sets, each its own state: one on the ground (land detector,
    take-off tilt), one whose external detector says "in air" from the start, the others moving
    about; at the tilt, thrust and torque limits; non-finite input and gyro in two of them (the
    safe setpoint; only without an observer, as the batch steps its observer for every row where
    the one vehicle skips its own on bad input). Row i's setpoint, signals, faults and counts are the N = 1
    controller's, to the bit, on the batched observer as on the one vehicle's (PX4's model in the
    PX4 modes); in actuators mode its motor commands are the mixer's of that setpoint."""
    from companion.control.ndi_ftsmc_batch import BatchedNdiFtsmc
    from companion.estimation import build_observer
    from companion.estimation.observer_batch import BatchedNNObserver
    from companion.frames import euler_to_quat

    names = ["default", "paper", "hand_tuned", "default", "paper"]
    gains = [load_gains(g) for g in names]
    n = len(gains)

    def obs(g):
        return build_observer(dict(g.observer), params, g.source) if observer else None

    ones = [NdiFtsmc(params, g, output, obs(g)) for g in gains]
    batch = BatchedNdiFtsmc(params, gains, n, BatchedNNObserver([obs(g) for g in gains]) if observer else None,
                            output_mode=output)
    rng = np.random.default_rng(5)
    pos = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, -3.0], [0.0, 0.0, -1.0], [5.0, -2.0, -4.0], [0.0, 0.0, -2.0]]).T
    vel, eul, gyro = np.zeros((3, n)), np.zeros((3, n)), np.zeros((3, n))
    eul[2] = rng.uniform(-3.0, 3.0, n)
    for i, c in enumerate(ones):
        c.reset(Measurement(0.0, tuple(eul[:, i]), (0.0, 0.0, 0.0), tuple(pos[:, i]), (0.0, 0.0, 0.0)))
    batch.reset(pos, 0.0, euler_rad=eul.copy(), gyro_rad_s=np.zeros((3, n)))
    ones[1].set_landed(False)
    batch.set_landed([None, False, None, None, None])
    mixer = Mixer(params)
    faults = set()
    limited = np.zeros(3, dtype=bool)
    for k in range(80):
        t = k * 0.004
        if k > 0:       # vehicle 0 stays on the ground; the others move about
            pos[:, 1:] += rng.normal(0, 0.05, (3, n - 1))
            vel[:, 1:] = rng.normal(0, 1.0, (3, n - 1))
            eul[:, 1:] = rng.normal(0, 0.2, (3, n - 1))
            gyro[:, 1:] = rng.normal(0, 1.5, (3, n - 1))
        p_in, g_in = pos.copy(), gyro.copy()
        if not observer and k in (20, 21):
            p_in[1, 2] = NAN                     # non-finite input
        if not observer and k == 30:
            g_in[0, 3] = INF                     # non-finite gyro (on the measured rates)
        ref_p = np.array([3.0 * math.sin(0.5 * t), 2.0, -2.0 - 8.0 * (k > 40)])[:, None] + rng.normal(0, 1.0, (3, n))
        ref_v = np.array([1.5 * math.cos(0.5 * t), 0.0, 0.0])
        ref_a = np.array([-0.75 * math.sin(0.5 * t), 0.0, 0.0])
        yaw, yaw_rate = rng.uniform(-3.0, 3.0, n), rng.normal(0, 0.5, n)
        quat = np.array([euler_to_quat(*eul[:, i]) for i in range(n)]).T if observer else None
        got = batch.update(t, p_in, vel, eul, g_in, ref_p, ref_v[:, None], ref_a[:, None], yaw, yaw_rate, quat)
        sig = batch.signals
        limited |= [sig[name].any() for name in ("tilt_limited", "thrust_limited", "torque_limited")]
        for i, c in enumerate(ones):
            m = Measurement(t, tuple(eul[:, i]), tuple(g_in[:, i]), tuple(p_in[:, i]), tuple(vel[:, i]), None,
                            None if quat is None else tuple(quat[:, i]))
            out = c.update(m, TrajectoryPoint(t, tuple(ref_p[:, i]), tuple(ref_v), tuple(ref_a), yaw_rad=float(yaw[i]),
                                              yaw_rate_rad_s=float(yaw_rate[i])))
            sp = out.setpoint
            if output == "actuators":
                want = [*mixer.motor_commands(sp.thrust_norm, sp.torque_norm)]
            elif output == "rates":
                want = [*sp.rates_frd_rad_s, sp.thrust_norm]
            else:
                want = [*sp.q, sp.thrust_norm, sp.yaw_rate_ff_rad_s]
            assert got[:, i].tolist() == want, (k, i)
            one = {name: out.signals[name] for name in SIGNAL_NAMES}
            assert {name: float(sig[name][i]) for name in SIGNAL_NAMES} == one, (k, i)
            assert (batch.status[i] != 0) == (one["healthy"] == 0.0) and sig["nonfinite_count"][i] == c._n_nonfinite
            faults.add(c.last_fault)
    assert faults == ({""} if observer else {"", "non-finite input", "non-finite gyro"})
    assert batch.faulted.tolist() == [False, False, not observer, not observer, False]
    assert batch.landed[0] and not batch.landed[1:].any()
    assert limited.all()


@pytest.mark.parametrize("output", ["actuators", "rates", "attitude"])
def test_the_interpreted_batch_gives_the_compiled_batchs_numbers(params, output):
    from companion.control.ndi_ftsmc_batch import BatchedNdiFtsmc

    batches = [BatchedNdiFtsmc(params, ["default", "paper", "default"], 3, output_mode=output, backend=b)
               for b in ("compiled", "interpreted")]
    rng = np.random.default_rng(1)
    pos = rng.normal(0.0, 1.0, (3, 3))
    for b in batches:
        b.reset(pos, 0.0)
    for k in range(40):
        args = (0.004 * (k + 1), pos + rng.normal(0, 0.1, (3, 3)), rng.normal(0, 1, (3, 3)), rng.normal(0, 0.2, (3, 3)),
                rng.normal(0, 1, (3, 3)), np.array([[1.0], [0.0], [-2.0]]), np.zeros((3, 1)), np.zeros((3, 1)), 0.2, 0.1)
        a, c = (b.update(*args) for b in batches)
        assert _rel(a, c) <= INTERPRETED_REL, k
        assert all(_rel(batches[0].signals[s].astype(float), batches[1].signals[s].astype(float)) <= INTERPRETED_REL
                   for s in SIGNAL_NAMES), k
    assert batches[1].backend == "interpreted"

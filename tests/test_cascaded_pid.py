"""The PX4-like cascade: PX4's geometry, anti-windup, and that it really flies in the runner."""

import dataclasses
import math

import numpy as np
import pytest

from companion.config import ConfigError
from companion.control.cascaded_pid import (
    CascadedPid,
    PositionController,
    Px4Gains,
    RateController,
    body_z_to_attitude,
)
from companion.frames import euler_to_quat, quat_to_euler
from companion.messages import ActuatorTarget, AttitudeTarget, Measurement, RatesTarget, TrajectoryPoint
from companion.trajectories import validate_trajectory_config
from companion.vehicle import load_vehicle
from sim_bridge.runner import run_closed_loop
from sim_bridge.scenario import load_scenario


@pytest.fixture(scope="module")
def f450():
    return load_vehicle("f450")


def _meas(t=0.0, pos=(0.0, 0.0, -5.0), vel=(0.0, 0.0, 0.0), euler=(0.0, 0.0, 0.0), gyro=(0.0, 0.0, 0.0)):
    return Measurement(t_s=t, euler_rad=euler, gyro_frd_rad_s=gyro, pos_ned_m=pos, vel_ned_m_s=vel,
                       quat=euler_to_quat(*euler))


def airborne(scenario, trajectory: dict, pos=(0.0, 0.0, -2.0)):
    """The scenario started in the air at rest (rotors at hover) with another reference."""
    traj = validate_trajectory_config(trajectory)
    return dataclasses.replace(scenario, trajectory=traj, duration_s=traj["duration_s"],
                               initial={"pos_ned_m": pos, "yaw_rad": 0.0})


def test_px4_defaults_are_the_documented_ones():
    g = Px4Gains()
    assert (g.mpc_xy_p, g.mpc_z_p, g.mpc_xy_vel_p_acc, g.mpc_xy_vel_i_acc, g.mpc_xy_vel_d_acc) == (0.95, 1.0, 1.8, 0.4, 0.2)
    assert (g.mpc_z_vel_p_acc, g.mpc_z_vel_i_acc, g.mpc_tiltmax_air, g.mpc_thr_min, g.mpc_thr_max) == (4.0, 2.0, 45.0, 0.12, 1.0)
    assert (g.mc_roll_p, g.mc_pitch_p, g.mc_yaw_p) == (6.5, 6.5, 2.8)
    assert (g.mc_rollrate_p, g.mc_rollrate_i, g.mc_rollrate_d, g.mc_yawrate_p, g.mc_yawrate_i) == (0.15, 0.2, 0.003, 0.2, 0.1)


def test_gains_from_params_and_file(tmp_path):
    g = Px4Gains.from_params({"MPC_XY_P": 1.2, "MC_ROLLRATE_P": 0.1, "COM_OF_LOSS_T": 1.0})
    assert g.mpc_xy_p == 1.2 and g.mc_rollrate_p == 0.1
    p = tmp_path / "px4.yaml"
    p.write_text("MPC_XY_P: 1.1\nMPC_NOT_A_PARAM: 3\n")
    with pytest.raises(ConfigError, match="mpc_not_a_param"):
        Px4Gains.load(p)
    p.write_text("MPC_TILTMAX_AIR: 120\n")
    with pytest.raises(ConfigError, match="mpc_tiltmax_air.*out of range"):
        Px4Gains.load(p)


def test_body_z_to_attitude_geometry():
    q = body_z_to_attitude((0.0, 0.0, 1.0), 0.7)
    assert quat_to_euler(q) == pytest.approx((0.0, 0.0, 0.7), abs=1e-12)
    # Thrust (−body z) tilted towards north: the nose goes down (negative pitch in FRD).
    phi, theta, psi = quat_to_euler(body_z_to_attitude((-0.2, 0.0, 1.0), 0.0))
    assert theta == pytest.approx(-math.atan(0.2)) and phi == pytest.approx(0.0, abs=1e-12)
    # ... and towards east: right wing down (positive roll).
    phi, theta, _ = quat_to_euler(body_z_to_attitude((0.0, -0.2, 1.0), 0.0))
    assert phi == pytest.approx(math.atan(0.2)) and theta == pytest.approx(0.0, abs=1e-12)


def test_position_controller_hover_output_and_tilt_limit(f450):
    pc = PositionController(f450)
    sp = pc.update(_meas(), TrajectoryPoint(t_s=0.0, pos_ned_m=(0.0, 0.0, -5.0)))
    assert sp.thrust_norm == pytest.approx(f450.hover_thrust_normalised)
    assert quat_to_euler(sp.q) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    # A far-away target: tilt saturates at MPC_TILTMAX_AIR, thrust within MPC_THR_MAX.
    sp = pc.update(_meas(t=0.004), TrajectoryPoint(t_s=0.004, pos_ned_m=(100.0, 0.0, -5.0)))
    phi, theta, _ = quat_to_euler(sp.q)
    assert math.degrees(math.acos(math.cos(phi) * math.cos(theta))) == pytest.approx(45.0, abs=1e-6)
    assert 0.0 < sp.thrust_norm <= 1.0


def test_velocity_integrator_antiwindup(f450):
    """Saturated for 20 s: the horizontal integrator stays bounded by the tracking
    anti-windup (without it, 0.4 · 12 m/s · 20 s = 96 m/s²), vertical by g."""
    pc = PositionController(f450)
    far = TrajectoryPoint(t_s=0.0, pos_ned_m=(500.0, -500.0, -400.0))
    for k in range(5000):
        pc.update(_meas(t=k * 0.004), far)
    assert math.hypot(pc.vel_int[0], pc.vel_int[1]) < 10.0
    assert abs(pc.vel_int[2]) <= f450.gravity_m_s2 + 1e-12
    # Same without ARW (gain so large that the saturation check fails) would grow: check the
    # unsaturated integrator does integrate, so the bound above is the ARW's doing.
    pc2 = PositionController(f450)
    near = TrajectoryPoint(t_s=0.0, pos_ned_m=(0.5, 0.0, -5.0))
    for k in range(250):
        pc2.update(_meas(t=k * 0.004), near)
    assert pc2.vel_int[0] > 0.1


def test_rate_integrator_limited_and_frozen_when_saturated():
    rc = RateController(rate_hz=250.0)
    for _ in range(2000):
        rc.update((0.0, 0.0, 0.0), (3.0, -3.0, 3.0), 0.004)
    lim = rc.int_lim
    assert rc.rate_int == pytest.approx([lim[0], -lim[1], lim[2]])
    rc.reset()
    rc.set_saturation((True, False, False), (False, True, False))
    for _ in range(100):
        rc.update((0.0, 0.0, 0.0), (1.0, -1.0, 0.0), 0.004)
    assert rc.rate_int[0] == 0.0 and rc.rate_int[1] == 0.0
    for _ in range(10):
        rc.update((0.0, 0.0, 0.0), (-1.0, 1.0, 0.0), 0.004)   # unwinding is allowed
    assert rc.rate_int[0] < 0.0 and rc.rate_int[1] > 0.0
    rc.reset()
    for _ in range(100):
        rc.update((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), 0.004, landed=True)
    assert rc.rate_int.tolist() == [0.0, 0.0, 0.0]


def test_non_finite_measurement_gives_safe_setpoint(f450):
    for mode, kind in (("attitude", AttitudeTarget), ("rates", RatesTarget), ("actuators", ActuatorTarget)):
        c = CascadedPid(f450, mode)
        c.reset(_meas())
        out = c.update(_meas(pos=(math.nan, 0.0, -5.0)), TrajectoryPoint(t_s=0.0, pos_ned_m=(0.0, 0.0, -5.0)))
        assert isinstance(out.setpoint, kind)
        assert out.signals["healthy"] == 0.0
        assert out.setpoint.thrust_norm == pytest.approx(f450.hover_thrust_normalised)


def test_holds_hover_after_takeoff(f450):
    sc = load_scenario("hover").with_duration(10.0)
    log = run_closed_loop(sc, CascadedPid(f450, "actuators"))
    tail = log.t >= 8.0
    err = np.abs(log.ref_pos[tail] - log.pos[tail])
    assert err.max() < 0.02
    assert np.abs(log.euler[tail][:, :2]).max() < math.radians(0.5)
    assert log.meta["fallback_cycles"] == 0


def test_step_response_settles(f450):
    sc = airborne(load_scenario("step"), {"kind": "step", "position_ned_m": [0.0, 0.0, -2.0], "axis": "north",
                                          "size": 1.0, "step_time_s": 0.5, "duration_s": 7.0})
    log = run_closed_loop(sc, CascadedPid(f450, "actuators"))
    n = log.pos[:, 0]
    assert n.max() < 1.25                     # PX4's soft position loop: little overshoot
    late = log.t >= 5.5
    assert np.abs(n[late] - 1.0).max() < 0.05  # settled within 5 cm 5 s after the step
    assert np.abs(log.pos[:, 2] + 2.0).max() < 0.1


def test_tracks_the_circle_once_airborne(f450):
    nominal = load_scenario("nominal")
    traj = dict(nominal.trajectory, duration_s=12.0)
    start = nominal.make_trajectory().sample(0.0).pos_ned_m
    sc = airborne(nominal, traj, pos=(start[0], start[1], -1.0))
    sc = dataclasses.replace(sc, trajectory=dict(sc.trajectory, center_paper_m=(0.0, 0.0, 1.0)))
    log = run_closed_loop(sc, CascadedPid(f450, "actuators"))
    late = log.t >= 6.0
    e = np.linalg.norm(log.ref_pos[late] - log.pos[late], axis=1)
    # PX4's gains with acceleration feed-forward: decimetre tracking of a 1.26 m/s circle
    assert e.max() < 0.3


def test_output_modes_fly_alike(f450):
    """Attitude and rates setpoints fly through the same emulated PX4 attitude/rate loops, so
    cutting the cascade there gives the same flight. The actuators cut runs the cascade's own rate
    loop on the raw gyro and companion.mixer, where the emulated PX4 filters the gyro and
    allocates as PX4 (sim_bridge.px4_control): close, not identical."""
    sc = airborne(load_scenario("case_c"), {"kind": "step", "position_ned_m": [0.0, 0.0, -2.0], "axis": "east",
                                            "size": 1.0, "step_time_s": 0.2, "duration_s": 1.5})
    logs = {m: run_closed_loop(sc, CascadedPid(f450, m)) for m in ("attitude", "rates", "actuators")}
    assert np.array_equal(logs["attitude"].pos, logs["rates"].pos)
    assert np.array_equal(logs["attitude"].motor_cmd, logs["rates"].motor_cmd)
    assert np.abs(logs["rates"].pos - logs["actuators"].pos).max() < 0.02


def test_quat_from_rotation_matrix_round_trip_including_half_turns():
    from companion.frames import quat_from_rotation_matrix, rotation_matrix

    rng = np.random.default_rng(3)
    angles = [tuple(v) for v in rng.uniform([-3.1, -1.5, -3.1], [3.1, 1.5, 3.1], (500, 3))]
    angles += [(math.pi, 0.0, 0.0), (0.0, 0.0, math.pi), (math.pi, 0.0, math.pi / 2), (0.0, math.pi / 2 - 1e-9, 0.0)]
    for e in angles:
        q = euler_to_quat(*e)
        q2 = quat_from_rotation_matrix(rotation_matrix(*e))
        s = 1.0 if q[0] * q2[0] + q[1] * q2[1] + q[2] * q2[2] + q[3] * q2[3] >= 0 else -1.0
        assert np.allclose(q2, [s * c for c in q], atol=1e-9)
        assert q2[0] >= 0.0

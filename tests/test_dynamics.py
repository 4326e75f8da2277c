"""The plant's physics: equilibria, free fall, conservation laws, actuator response, ground."""

from __future__ import annotations

import dataclasses
import math

import pytest

from companion.frames import euler_rates, rotation_matrix
from companion.mixer import Mixer
from companion.vehicle import load_vehicle
from sim_bridge.dynamics import PlantDivergedError, Quadrotor

P = load_vehicle("f450")
G = P.gravity_m_s2


def no_drag(p):
    return dataclasses.replace(p, drag_linear_n_s_m=(0.0, 0.0, 0.0), drag_quadratic_n_s2_m2=(0.0, 0.0, 0.0),
                               rotational_damping_n_m_s=(0.0, 0.0, 0.0))


def world_angular_momentum(q: Quadrotor):
    s = q.state
    h = q.angular_momentum_frd()
    rm = rotation_matrix(*s.euler_rad)
    return tuple(sum(rm[i][j] * h[j] for j in range(3)) for i in range(3))


def test_hover_equilibrium_at_computed_rotor_speed():
    q = Quadrotor(P, pos_ned_m=(1.0, 2.0, -5.0), yaw_rad=0.3)
    u = [P.hover_thrust_normalised] * 4
    assert P.rotor_speed_from_command(u[0]) == pytest.approx(P.hover_rotor_speed_rad_s, rel=1e-12)
    for _ in range(3000):
        s = q.step(u)
    assert s.t_s == pytest.approx(3.0)
    assert not s.on_ground
    for a, b in zip(s.pos_ned_m, (1.0, 2.0, -5.0)):
        assert abs(a - b) < 1e-9
    assert max(abs(v) for v in s.vel_ned_m_s) < 1e-9
    assert max(abs(v) for v in s.rates_frd_rad_s) < 1e-12
    assert s.euler_rad[2] == pytest.approx(0.3, abs=1e-12)
    for w in s.rotor_speeds_rad_s:
        assert w == pytest.approx(P.hover_rotor_speed_rad_s, rel=1e-12)
    sf = q.specific_force_frd_m_s2
    assert sf == pytest.approx((0.0, 0.0, -G), abs=1e-9)
    # a little more thrust than hover climbs, a little less sinks
    q.step([u[0] * 1.01] * 4)
    for _ in range(200):
        s = q.step([u[0] * 1.01] * 4)
    assert s.vel_ned_m_s[2] < -1e-3


def test_free_fall_then_ground_stops_it():
    p = dataclasses.replace(no_drag(P), motor_time_constant_s=0.0)   # rotors stop at once
    q = Quadrotor(p, pos_ned_m=(0.0, 0.0, -2.0))
    z_max = -math.inf
    t_hit = math.sqrt(2 * 2.0 / G)
    for k in range(1, 1500):
        s = q.step([0.0] * 4)
        z_max = max(z_max, s.pos_ned_m[2])
        if s.t_s < t_hit - 0.002:
            assert s.pos_ned_m[2] == pytest.approx(-2.0 + 0.5 * G * s.t_s ** 2, abs=1e-9)
            assert s.vel_ned_m_s[2] == pytest.approx(G * s.t_s, abs=1e-9)
            assert not s.on_ground
            assert q.specific_force_frd_m_s2 == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    assert z_max <= 0.0                      # never below the ground
    assert s.on_ground and s.pos_ned_m[2] == 0.0 and s.vel_ned_m_s == (0.0, 0.0, 0.0)
    assert q.specific_force_frd_m_s2 == pytest.approx((0.0, 0.0, -G), abs=1e-12)


def test_landing_with_motor_lag_and_drag_settles_without_bouncing():
    q = Quadrotor(P, pos_ned_m=(0.0, 0.0, -3.0))
    touched = None
    for _ in range(4000):
        s = q.step([0.0] * 4)
        assert s.pos_ned_m[2] <= 0.0
        if touched is None and s.on_ground:
            touched = s.t_s
        if touched is not None:
            assert s.on_ground, "bounced off the ground"
    assert touched is not None
    assert max(abs(v) for v in s.vel_ned_m_s) < 1e-6
    assert s.euler_rad[0] == 0.0 and s.euler_rad[1] == 0.0


def test_starts_on_ground_at_rest_and_stays_until_thrust_exceeds_weight():
    q = Quadrotor(P, pos_ned_m=(6.0, 0.0, 0.0))
    s = q.state
    assert s.on_ground and s.rotor_speeds_rad_s == (0.0,) * 4 and s.vel_ned_m_s == (0.0, 0.0, 0.0)
    for _ in range(1000):                   # 95 % of hover thrust: stays down
        s = q.step([0.95 * P.hover_thrust_normalised] * 4)
    assert s.on_ground and s.pos_ned_m == (6.0, 0.0, 0.0)
    for _ in range(1000):                   # 130 %: lifts off and climbs
        s = q.step([1.3 * P.hover_thrust_normalised] * 4)
    assert not s.on_ground and s.pos_ned_m[2] < -0.5
    # a ground start ignores the in-flight arguments
    q.reset((0.0, 0.0, 0.0), 0.0, rates_frd_rad_s=(1.0, 0.0, 0.0), vel_ned_m_s=(0.0, 0.0, 3.0))
    assert q.state.rates_frd_rad_s == (0.0, 0.0, 0.0) and q.state.vel_ned_m_s == (0.0, 0.0, 0.0)


def test_thrust_step_gives_expected_acceleration_after_motor_lag():
    p = no_drag(P)
    q = Quadrotor(p, pos_ned_m=(0.0, 0.0, -50.0))
    u_step = 1.2 * p.hover_thrust_normalised
    w_target = p.rotor_speed_from_command(u_step)
    w_hover = p.hover_rotor_speed_rad_s
    tau = p.motor_time_constant_s
    n_tau = int(round(tau / q.dt_s))
    for _ in range(n_tau):
        s = q.step([u_step] * 4)
    # first-order lag: 1 - 1/e of the way after one time constant
    assert s.rotor_speeds_rad_s[0] == pytest.approx(w_hover + (w_target - w_hover) * (1 - math.exp(-1)), rel=1e-9)
    for _ in range(10 * n_tau):
        s = q.step([u_step] * 4)
    v0 = s.vel_ned_m_s[2]
    for _ in range(100):
        s = q.step([u_step] * 4)
    a = (s.vel_ned_m_s[2] - v0) / 0.1
    thrust = 4 * p.thrust_coeff_n_s2 * w_target ** 2
    assert thrust == pytest.approx(1.2 * p.weight_n, rel=1e-9)
    assert a == pytest.approx(-(thrust - p.weight_n) / p.mass_kg, rel=1e-4)   # up = negative down
    assert q.specific_force_frd_m_s2[2] == pytest.approx(-thrust / p.mass_kg, rel=1e-4)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_torque_commands_turn_the_right_way(axis):
    """Positive normalised roll/pitch/yaw torque through the mixer → positive p/q/r (FRD)."""
    mixer = Mixer(P)
    torque = [0.0, 0.0, 0.0]
    torque[axis] = 0.05
    u = mixer.motor_commands(P.hover_thrust_normalised, torque)
    q = Quadrotor(P, pos_ned_m=(0.0, 0.0, -20.0))
    for _ in range(150):
        s = q.step(u)
    rates = s.rates_frd_rad_s
    assert rates[axis] > 0.05
    for j in range(3):
        if j != axis:
            assert abs(rates[j]) < 0.05 * rates[axis]
    if axis == 0:   # right side down: thrust tilts east (yaw 0)
        for _ in range(300):
            s = q.step([P.hover_thrust_normalised] * 4)
        assert s.euler_rad[0] > 0 and s.vel_ned_m_s[1] > 0
    if axis == 1:   # nose up: thrust tilts south
        for _ in range(300):
            s = q.step([P.hover_thrust_normalised] * 4)
        assert s.euler_rad[1] > 0 and s.vel_ned_m_s[0] < 0


def test_plant_wrench_and_kinematics_are_the_shared_ones():
    from sim_bridge.dynamics import _derivative

    w = (500.0, 610.0, 570.0, 640.0)
    q = Quadrotor(P, pos_ned_m=(0.0, 0.0, -10.0))
    q.reset((0.0, 0.0, -10.0), rotor_speeds_rad_s=w)
    assert q.wrench == pytest.approx(Mixer(P).wrench_from_rotor_speeds(w), rel=1e-12)
    d = _derivative(q._P, 0, 0.0, 0.0, 0.0, 0.3, -0.2, 1.0, 0.4, -0.7, 0.9, *(0.0,) * 14)
    assert d[6:9] == pytest.approx(euler_rates(0.3, -0.2, 0.4, -0.7, 0.9), rel=1e-12)


def test_torque_free_rotation_conserves_angular_momentum_and_energy():
    """Rotors stopped, no damping: the body tumbles freely while it falls; gravity and
    translation do not touch the rotation."""
    p = dataclasses.replace(no_drag(P), motor_time_constant_s=0.0)
    runs = []
    for g in (G, 0.0):
        q = Quadrotor(dataclasses.replace(p, gravity_m_s2=g), pos_ned_m=(0.0, 0.0, -5000.0))
        q.reset((0.0, 0.0, -5000.0), euler_rad=(0.1, -0.2, 0.5), rates_frd_rad_s=(0.4, -0.3, 2.5),
                rotor_speeds_rad_s=(0.0,) * 4)
        ix, iy, iz = p.inertia_kg_m2
        h0 = world_angular_momentum(q)
        e0 = 0.5 * sum(i * w * w for i, w in zip((ix, iy, iz), q.state.rates_frd_rad_s))
        hist = []
        for _ in range(5000):
            s = q.step([0.0] * 4)
            hist.append(s.euler_rad + s.rates_frd_rad_s)
        h1 = world_angular_momentum(q)
        e1 = 0.5 * sum(i * w * w for i, w in zip((ix, iy, iz), s.rates_frd_rad_s))
        hn = math.sqrt(sum(v * v for v in h0))
        assert max(abs(a - b) for a, b in zip(h0, h1)) < 1e-9 * hn
        assert abs(e1 - e0) < 1e-9 * e0
        # it really tumbled (not a trivial spin about a principal axis)
        assert max(abs(r[3]) for r in hist) > 0.3 and min(r[3] for r in hist) < 0.0
        runs.append(hist)
    assert runs[0] == runs[1]


def test_gyroscopic_and_motor_reaction_torques_conserve_total_angular_momentum():
    """With aerodynamics off (b tiny, no damping) the motors only exchange angular momentum
    between rotors and body: body + rotor momentum in the world frame stays constant while
    the rotors spin up from rest and the body rotates."""
    p = dataclasses.replace(no_drag(P), thrust_coeff_n_s2=1e-15)
    q = Quadrotor(p, pos_ned_m=(0.0, 0.0, -5000.0))
    q.reset((0.0, 0.0, -5000.0), euler_rad=(0.05, 0.1, 0.0), rates_frd_rad_s=(0.8, -0.5, 0.3),
            rotor_speeds_rad_s=(0.0, 0.0, 0.0, 0.0))
    h0 = world_angular_momentum(q)
    u = (1.0, 1.0, 0.2, 0.3)       # CCW pair fast, CW pair slow: net rotor momentum along −z
    for _ in range(2000):
        s = q.step(u)
    h1 = world_angular_momentum(q)
    hr = q.angular_momentum_frd()[2] - p.inertia_kg_m2[2] * s.rates_frd_rad_s[2]
    assert hr < -0.05               # the rotors now hold a lot of angular momentum
    assert s.rates_frd_rad_s[2] > 1.0   # and the body turned the other way (yaw right)
    hn = math.sqrt(sum(v * v for v in h0))
    assert max(abs(a - b) for a, b in zip(h0, h1)) < 1e-7 * max(hn, abs(hr))
    # switching the reaction torque off breaks the balance: the test can fail
    q2 = Quadrotor(p, pos_ned_m=(0.0, 0.0, -5000.0), rotor_reaction_torque=False)
    q2.reset((0.0, 0.0, -5000.0), euler_rad=(0.05, 0.1, 0.0), rates_frd_rad_s=(0.8, -0.5, 0.3),
             rotor_speeds_rad_s=(0.0, 0.0, 0.0, 0.0))
    for _ in range(2000):
        q2.step(u)
    h2 = world_angular_momentum(q2)
    assert max(abs(a - b) for a, b in zip(h0, h2)) > 1e-3


def test_drag_uses_air_relative_velocity():
    """Hovering in a steady wind, the vehicle is pushed downwind and drifts towards the wind speed."""
    q = Quadrotor(P, pos_ned_m=(0.0, 0.0, -20.0))
    wind = (0.0, 5.0, 0.0)
    u = [P.hover_thrust_normalised] * 4
    s = q.step(u, wind)
    sf = q.specific_force_frd_m_s2
    c1, c2 = P.drag_linear_n_s_m[1], P.drag_quadratic_n_s2_m2[1]
    assert sf[1] == pytest.approx((c1 * 5.0 + c2 * 25.0) / P.mass_kg, rel=1e-3)   # it moved for 1 ms
    for _ in range(500):
        s = q.step(u, wind)
    assert 0.0 < s.vel_ned_m_s[1] < 5.0


def test_external_torque_and_force_act():
    q = Quadrotor(P, pos_ned_m=(0.0, 0.0, -20.0))
    u = [P.hover_thrust_normalised] * 4
    for _ in range(100):
        s = q.step(u, ext_torque_frd_nm=(0.0, 0.0, 0.01))
    ix, iy, iz = P.inertia_kg_m2
    c = P.rotational_damping_n_m_s[2]
    expected = 0.01 / c * (1 - math.exp(-c / iz * 0.1))
    assert s.rates_frd_rad_s[2] == pytest.approx(expected, rel=1e-6)
    q.reset((0.0, 0.0, -20.0))
    for _ in range(100):
        s = q.step(u, ext_force_ned_n=(P.mass_kg * 1.0, 0.0, 0.0))
    assert s.vel_ned_m_s[0] == pytest.approx(0.1, rel=1e-2)   # drag is small at 0.1 m/s


def test_euler_integrator_close_to_rk4_and_bad_inputs():
    qa = Quadrotor(P, pos_ned_m=(0.0, 0.0, -10.0))
    qb = Quadrotor(P, pos_ned_m=(0.0, 0.0, -10.0), integrator="euler")
    u = Mixer(P).motor_commands(0.4, (0.02, -0.01, 0.01))
    for _ in range(300):
        sa, sb = qa.step(u), qb.step(u)
    for a, b in zip(sa.euler_rad + sa.pos_ned_m, sb.euler_rad + sb.pos_ned_m):
        assert abs(a - b) < 2e-3
    with pytest.raises(ValueError, match="integrator"):
        Quadrotor(P, integrator="rk45")
    with pytest.raises(ValueError, match="dt_s"):
        Quadrotor(P, dt_s=0.0)
    with pytest.raises(ValueError, match="finite"):
        Quadrotor(P, pos_ned_m=(0.0, math.nan, -1.0))
    # a non-finite motor command is counted and the previous one held; no crash
    s = qa.step([math.nan, 0.4, math.inf, 0.4])
    assert qa.bad_commands == 2 and all(math.isfinite(v) for v in s.pos_ned_m)


def test_flip_raises_a_clear_error():
    q = Quadrotor(no_drag(P), pos_ned_m=(0.0, 0.0, -100.0))
    with pytest.raises(PlantDivergedError, match="pitch"):
        for _ in range(5000):
            q.step([P.hover_thrust_normalised] * 4, ext_torque_frd_nm=(0.0, 0.5, 0.0))


def test_same_inputs_same_bits():
    def run():
        q = Quadrotor(P, pos_ned_m=(6.0, 0.0, 0.0))
        out = []
        for k in range(2000):
            u = 0.6 + 0.05 * math.sin(0.01 * k)
            out.append(q.step((u, u * 0.99, u * 1.01, u), (1.0, -2.0, 0.1)))
        return out
    assert run() == run()


def test_accelerometer_reads_specific_force_when_tilted():
    """R·f + g e_z equals the acceleration (finite difference of the velocity), tilted and in wind."""
    q = Quadrotor(P, pos_ned_m=(0.0, 0.0, -30.0))
    q.reset((0.0, 0.0, -30.0), euler_rad=(0.3, -0.2, 1.1), vel_ned_m_s=(2.0, -1.0, 0.5),
            rates_frd_rad_s=(0.0, 0.0, 0.0))
    u = [0.35] * 4
    wind = (3.0, 2.0, -0.5)
    for _ in range(300):            # rotors settled (the lag's jerk would spoil the difference)
        s0 = q.step(u, wind)
    f0 = q.specific_force_frd_m_s2
    s1 = q.step(u, wind)
    f1 = q.specific_force_frd_m_s2
    # the velocity change over the step against the mean of the two readings' accelerations
    acc = [(b - a) / q.dt_s for a, b in zip(s0.vel_ned_m_s, s1.vel_ned_m_s)]
    pred = []
    for s, f in ((s0, f0), (s1, f1)):
        rm = rotation_matrix(*s.euler_rad)
        pred.append([sum(rm[i][j] * f[j] for j in range(3)) + (G if i == 2 else 0.0) for i in range(3)])
    mid = [(a + b) / 2 for a, b in zip(*pred)]
    assert acc == pytest.approx(mid, abs=1e-6)
    assert abs(f0[0]) > 0.1 or abs(f0[1]) > 0.1     # the drag shows in the body axes

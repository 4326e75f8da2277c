"""The emulated PX4 inner loops track attitude and rate setpoints on the simulated F450."""

import dataclasses
import math

import numpy as np
import pytest

from companion.control.cascaded_pid import AttitudeController
from companion.frames import euler_to_quat, quat_to_euler
from companion.messages import ActuatorTarget, AttitudeTarget, Measurement, RatesTarget
from companion.mixer import Mixer
from companion.vehicle import load_vehicle
from sim_bridge.px4_control import Px4InnerLoops, setpoint_is_valid
from sim_bridge.scenario import load_scenario
from sim_bridge.simulation import SimulatedVehicle


@pytest.fixture(scope="module")
def f450():
    return load_vehicle("f450")


def _in_the_air(name="nominal"):
    sc = load_scenario(name)
    return dataclasses.replace(sc, initial={"pos_ned_m": (0.0, 0.0, -20.0), "yaw_rad": 0.0})


def _meas(euler=(0.0, 0.0, 0.0), gyro=(0.0, 0.0, 0.0), t=0.0):
    return Measurement(t_s=t, euler_rad=euler, gyro_frd_rad_s=gyro, pos_ned_m=(0.0, 0.0, -5.0),
                       vel_ned_m_s=(0.0, 0.0, 0.0), quat=euler_to_quat(*euler))


def test_rate_step_response(f450):
    sim = SimulatedVehicle(_in_the_air(), f450)
    hover = f450.hover_thrust_normalised
    p_log, t_log = [], []
    for _ in range(100):   # 0.4 s of a 1 rad/s roll-rate step
        st, meas = sim.advance(RatesTarget((1.0, 0.0, 0.0), hover))
        p_log.append(st.rates_frd_rad_s)
        t_log.append(st.t_s)
    p = np.array(p_log)
    t = np.array(t_log)
    rise = t[np.argmax(p[:, 0] >= 0.9)]
    assert 0.02 < rise < 0.15          # PX4 default gains on this airframe: ~25 s⁻¹ loop, 30 ms motors
    assert p[:, 0].max() < 1.15          # ~6 % overshoot with PX4's defaults here
    assert np.abs(p[t > 0.15, 0] - 1.0).max() < 0.08
    assert np.abs(p[:, 1:]).max() < 0.1  # little cross-coupling


def test_attitude_setpoint_converges(f450):
    sim = SimulatedVehicle(_in_the_air(), f450)
    target = (math.radians(10.0), math.radians(-5.0), math.radians(20.0))
    sp = AttitudeTarget(q=euler_to_quat(*target), thrust_norm=f450.hover_thrust_normalised)
    for _ in range(500):   # 2 s
        st, _ = sim.advance(sp)
    assert st.euler_rad == pytest.approx(target, abs=math.radians(0.5))
    assert sim.inner.rejected == 0


def test_attitude_yaw_rate_feed_forward():
    ac = AttitudeController()
    q = euler_to_quat(0.0, 0.0, 0.3)
    assert ac.update(q, q, 0.5) == pytest.approx((0.0, 0.0, 0.5))
    # tilted: the world z axis seen from the body gets the feed-forward
    q = euler_to_quat(0.2, 0.0, 0.0)
    rates = ac.update(q, q, 1.0)
    assert rates == pytest.approx((0.0, math.sin(0.2), math.cos(0.2)))
    # rate limits (MC_ROLLRATE_MAX 220 deg/s)
    rates = ac.update(euler_to_quat(0.0, 0.0, 0.0), euler_to_quat(1.2, 0.0, 0.0), 0.0)
    assert rates[0] == pytest.approx(math.radians(220.0))


def test_actuator_target_is_mixed_directly(f450):
    loops = Px4InnerLoops(f450)
    sp = ActuatorTarget((0.1, -0.05, 0.02), 0.4)
    assert loops.motor_commands(sp, _meas()) == Mixer(f450).motor_commands(0.4, (0.1, -0.05, 0.02))


def test_invalid_setpoints_are_rejected_and_counted(f450):
    loops = Px4InnerLoops(f450)
    good = RatesTarget((0.0, 0.0, 0.0), 0.3)
    u_good = loops.motor_commands(good, _meas())
    for bad in (RatesTarget((math.nan, 0.0, 0.0), 0.3), AttitudeTarget((0.0, 0.0, 0.0, 0.0), 0.3),
                ActuatorTarget((0.0, math.inf, 0.0), 0.3)):
        assert not setpoint_is_valid(bad)
        u = loops.motor_commands(bad, _meas(t=0.004))
        assert all(math.isfinite(v) for v in u)
    assert loops.rejected == 3
    assert u == pytest.approx(u_good, abs=1e-3)   # the last good setpoint stayed in force
    fresh = Px4InnerLoops(f450)   # never had a good one: level at hover thrust
    u = fresh.motor_commands(RatesTarget((math.nan, 0.0, 0.0), 0.3), _meas())
    assert sum(u) / 4 == pytest.approx(f450.hover_thrust_normalised)


def test_rate_integrator_does_not_wind_up_against_saturation(f450):
    loops = Px4InnerLoops(f450)
    for k in range(500):   # a roll rate the vehicle never reaches (it is held still)
        loops.motor_commands(RatesTarget((20.0, 0.0, 0.0), 0.5), _meas(t=k * 0.004))
    # the P term alone saturates roll: the integrator is frozen in that direction
    assert loops.rate.rate_int[0] == pytest.approx(0.0, abs=0.02)

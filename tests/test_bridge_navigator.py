"""PX4's navigator profiles as the bridge computes them (sim_bridge/bridge/navigator.py): land
speed against height, the takeoff ramp, the return altitude with its cone, the smooth axis."""

from __future__ import annotations

import math

import pytest

from companion.vehicle import load_vehicle
from sim_bridge.bridge.navigator import SmoothAxis, land_speed_m_s, rtl_return_alt_m, takeoff_up_speed_limit_m_s
from sim_bridge.params import ParamStore, px4_definitions


@pytest.fixture(scope="module")
def p():
    return ParamStore(px4_definitions(load_vehicle("f450")))


def test_land_speed_interpolates_between_land_alt2_and_alt1(p):
    assert land_speed_m_s(40.0, p) == pytest.approx(1.5)      # MPC_Z_VEL_MAX_DN above MPC_LAND_ALT1
    assert land_speed_m_s(10.0, p) == pytest.approx(1.5)
    assert land_speed_m_s(7.5, p) == pytest.approx(1.1)       # halfway
    assert land_speed_m_s(5.0, p) == pytest.approx(0.7)       # MPC_LAND_SPEED below MPC_LAND_ALT2
    assert land_speed_m_s(0.3, p) == pytest.approx(0.7)


def test_takeoff_ramp_starts_below_zero_and_ends_at_tko_speed(p):
    v0 = -9.80665 / 4.0                                          # −g / MPC_Z_VEL_P_ACC
    assert takeoff_up_speed_limit_m_s(0.0, p) == pytest.approx(v0)
    assert takeoff_up_speed_limit_m_s(1.5, p) == pytest.approx(v0 + 0.5 * (1.5 - v0))
    assert takeoff_up_speed_limit_m_s(3.0, p) == pytest.approx(1.5)
    assert takeoff_up_speed_limit_m_s(30.0, p) == pytest.approx(1.5)


def test_return_altitude_home_cone_and_far(p):
    assert rtl_return_alt_m(1.0, 2.5, p) == pytest.approx(2.5)   # within NAV_ACC_RAD: 2·d, never below now
    assert rtl_return_alt_m(1.0, 0.5, p) == pytest.approx(2.0)
    assert rtl_return_alt_m(6.0, 2.5, p) == pytest.approx(6.0)   # cone 45°: d / tan 45°
    assert rtl_return_alt_m(3.0, 2.5, p) == pytest.approx(4.0)   # ... but ≥ 2·NAV_ACC_RAD
    assert rtl_return_alt_m(15.0, 2.5, p) == pytest.approx(30.0)  # beyond RTL_MIN_DIST: RTL_RETURN_ALT
    assert rtl_return_alt_m(15.0, 45.0, p) == pytest.approx(45.0)  # never descends to return


@pytest.mark.parametrize("target, v_max, a_max, j_max", [(15.0, 5.0, 3.0, 4.0), (-27.5, 3.0, 4.0, 4.0),
                                                         (0.3, 5.0, 3.0, 4.0)])
def test_smooth_axis_respects_limits_and_stops_on_target(target, v_max, a_max, j_max):
    ax = SmoothAxis(0.0)
    dt = 0.004
    v_prev = 0.0
    for _ in range(int(60 / dt)):
        pos, v = ax.step(target, v_max, a_max, j_max, dt)
        assert abs(v) <= v_max + 1e-9
        if pos == target:
            assert abs(v_prev) < 0.05                       # it stops from a crawl, not a speed
        else:
            assert abs(v - v_prev) / dt <= a_max + 1e-6
        assert (pos - target) * math.copysign(1.0, target) <= 1e-9      # never past the target
        v_prev = v
        if pos == target and v == 0.0:
            break
    assert (ax.pos, ax.vel) == (target, 0.0)

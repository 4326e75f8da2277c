import itertools

import numpy as np
import pytest

from companion.mixer import Mixer, ROTOR_SPIN
from companion.vehicle import load_vehicle


@pytest.fixture(scope="module")
def mixer():
    return Mixer(load_vehicle("f450"))


def test_allocation_is_invertible_both_ways(mixer):
    rng = np.random.default_rng(1)
    for _ in range(100):
        thrusts = rng.uniform(0, 10, 4)
        w = mixer.wrench_from_thrusts(thrusts)
        assert np.allclose(mixer.thrusts_from_wrench(w[0], w[1:]), thrusts)
        assert np.allclose(mixer.A @ thrusts, w)
    assert np.allclose(mixer.A @ mixer.A_inv, np.eye(4))


def test_px4_quad_x_geometry(mixer):
    a = mixer.params.arm_offset_m
    k = mixer.params.torque_to_thrust_m
    # Rotor 1 front-right alone: rolls left (−τx), pitches up (+τy), CCW → +τz (FRD).
    T, tx, ty, tz = mixer.wrench_from_thrusts([1, 0, 0, 0])
    assert (T, tx, ty, tz) == pytest.approx((1, -a, a, k))
    # Rotor 3 front-left CW: rolls right, pitches up, −τz.
    assert mixer.wrench_from_thrusts([0, 0, 1, 0]) == pytest.approx((1, a, a, -k))
    assert ROTOR_SPIN == (-1, -1, 1, 1)


def test_normalised_round_trip_and_scaling(mixer):
    for t, r, p, y in itertools.product([0.3, 0.5], [-0.2, 0.0, 0.3], [-0.1, 0.25], [-0.1, 0.2]):
        u = mixer.motor_commands(t, (r, p, y))
        assert all(0.0 <= ui <= 1.0 for ui in u)
        raw = mixer.A_inv @ [t * mixer.thrust_max_n, *mixer.denormalise(t, (r, p, y))[1]] / mixer.params.rotor_thrust_max_n
        if raw.min() < 0.0 or raw.max() > 1.0:
            continue  # saturated: desaturation changes the controls by design (tested below)
        t2, tq = mixer.controls_from_commands(u)
        assert t2 == pytest.approx(t) and tq == pytest.approx((r, p, y))
        # Physical wrench of those commands equals the denormalised controls.
        Tmax = mixer.params.rotor_thrust_max_n
        w = mixer.wrench_from_thrusts([ui * Tmax for ui in u])
        T, tau = mixer.denormalise(t, (r, p, y))
        assert w == pytest.approx((T, *tau))


def test_desaturation_keeps_roll_pitch_over_yaw(mixer):
    u = mixer.motor_commands(0.9, (0.4, 0.0, 0.8))
    assert all(0.0 <= ui <= 1.0 for ui in u)
    _, (r, p, y) = mixer.controls_from_commands(u)
    assert r == pytest.approx(0.4)
    assert 0.0 <= y < 0.8


def test_rotor_speeds_from_wrench_hover(mixer):
    p = mixer.params
    w = mixer.rotor_speeds_from_wrench(p.weight_n, (0, 0, 0))
    assert w == pytest.approx([p.hover_rotor_speed_rad_s] * 4)

"""The observer's health monitor, fallback estimate and explicit recovery; bad inputs."""

import math

import numpy as np
import pytest

from companion.config import ConfigError
from companion.estimation import OBSERVER_PRESETS, load_observer, observer_config
from companion.vehicle import load_vehicle

P = load_vehicle("f450")
DT = 0.004


def roll_motion(obs, n, rate=0.5, gyro_offset=(0.0, 0.0, 0.0), k0=0):
    """The body rolls at a constant rate; the gyro says so (plus an offset)."""
    est = None
    for k in range(k0 + 1, k0 + n + 1):
        phi = rate * k * DT
        gyro = (rate + gyro_offset[0], gyro_offset[1], gyro_offset[2])
        est = obs.update(DT, (phi, 0.0, 0.0), gyro, (0.0, 0.0, 0.0))
    return est


def test_healthy_on_plain_motion():
    obs = load_observer("mlnn", P, OBSERVER_PRESETS["fast"])
    obs.reset((0.0, 0.0, 0.0), (0.5, 0.0, 0.0))
    est = roll_motion(obs, 250)
    assert obs.healthy and est.healthy and obs.trips == 0 and est.reason == ""
    assert abs(est.rates_frd_rad_s[0] - 0.5) < 0.1


def test_nan_weights_trip_to_the_fallback_and_recovery_is_explicit():
    obs = load_observer("mlnn", P)
    obs.reset((0.0, 0.0, 0.0), (0.5, 0.0, 0.0))
    roll_motion(obs, 50)
    obs.net.Wa[2][0, 0] = math.nan            # something went badly wrong inside
    est = roll_motion(obs, 1, k0=50)
    assert not obs.healthy and not est.healthy and obs.trips == 1
    assert "non-finite" in obs.reason
    assert all(math.isfinite(v) for v in est.rates_frd_rad_s + est.euler_rad)
    # the fallback follows the gyro and the angles' derivative: 0.5 rad/s roll
    est = roll_motion(obs, 100, k0=51)
    assert not est.healthy, "must not flip back by itself"
    assert abs(est.rates_frd_rad_s[0] - 0.5) < 0.05
    assert abs(est.euler_rad[0] - 0.5 * 151 * DT) < 1e-9      # measured angles pass through
    assert obs.signals()["obs_healthy"] == 0.0
    obs.recover()
    assert obs.healthy and obs.trips == 1
    assert all(np.array_equal(a, b) for a, b in zip(obs.net.Wa, obs._pretrained.Wa))
    est = roll_motion(obs, 50, k0=151)
    assert est.healthy and abs(est.rates_frd_rad_s[0] - 0.5) < 0.1


def test_estimate_far_from_the_gyro_trips_only_when_sustained():
    cfg = dict(OBSERVER_PRESETS["fast"], health={"gyro_deviation_rad_s": 1.0, "gyro_deviation_samples": 20})
    obs = load_observer("mlnn", P, cfg)
    obs.reset((0.0, 0.0, 0.0), (0.5, 0.0, 0.0))
    roll_motion(obs, 50)
    # the gyro says 3 rad/s more than the angles do; the low-passed gyro needs a few
    # samples to cross 1 rad/s, then 20 consecutive samples trip
    for k in range(1, 40):
        est = roll_motion(obs, 1, gyro_offset=(3.0, 0.0, 0.0), k0=50 + k - 1)
        if not est.healthy:
            break
    assert not obs.healthy and "from the gyro" in obs.reason
    assert 20 <= k <= 30, k
    # a short glitch does not trip
    obs2 = load_observer("mlnn", P, cfg)
    obs2.reset((0.0, 0.0, 0.0), (0.5, 0.0, 0.0))
    roll_motion(obs2, 50)
    roll_motion(obs2, 10, gyro_offset=(3.0, 0.0, 0.0), k0=50)
    roll_motion(obs2, 100, k0=60)
    assert obs2.healthy


def test_weight_norm_bound_trips():
    bound = 1.5 * max(load_observer("mlnn", P).weight_norms)
    obs = load_observer("mlnn", P, {"health": {"weight_norm_max": bound}})
    obs.reset((0.0, 0.0, 0.0))
    roll_motion(obs, 5)
    assert obs.healthy
    obs.net.Wa[1] *= 10.0
    roll_motion(obs, 1)
    assert not obs.healthy and "weight norm" in obs.reason


def test_nonfinite_measurements_are_rejected_not_fatal():
    obs = load_observer("mlnn", P)
    obs.reset((0.0, 0.0, 0.0))
    good = obs.update(DT, (0.01, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    bad = obs.update(DT, (math.nan, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert obs.rejected == 1 and obs.healthy and bad == good
    obs.update(DT, (0.01, 0.0, 0.0), (math.inf, 0.0, 0.0), (math.nan, 0.0, 0.0))   # gyro ignored, torque zeroed
    obs.update(0.0, (0.01, 0.0, 0.0), None, (0.0, 0.0, 0.0))                         # dt must be > 0
    assert obs.rejected == 3 and obs.healthy


def test_no_gyro_is_fine():
    obs = load_observer("slnn", P, OBSERVER_PRESETS["fast"])
    obs.reset((0.0, 0.0, 0.0), (0.5, 0.0, 0.0))
    for k in range(1, 200):
        est = obs.update(DT, (0.5 * k * DT, 0.0, 0.0), None, (0.0, 0.0, 0.0))
    assert est.healthy and abs(est.rates_frd_rad_s[0] - 0.5) < 0.1
    assert all(math.isfinite(v) for v in obs.fallback_rates)


def test_signals_are_floats():
    obs = load_observer("mlnn", P)
    obs.reset((0.0, 0.0, 0.0))
    roll_motion(obs, 3)
    s = obs.signals()
    assert {"obs_healthy", "obs_g_hat_p_rad_s2", "obs_w_norm_0", "obs_w_norm_4", "obs_e_y_norm_rad"} <= set(s)
    assert all(isinstance(v, float) for v in s.values())


@pytest.mark.parametrize("data, key", [
    ({"gamma": -1.0}, "observer.gamma"),
    ({"bogus": 1}, "observer.bogus"),
    ({"health": {"gyro_deviation_samples": 0}}, "observer.health.gyro_deviation_samples"),
    ({"learning_rates": [1.0, "x"]}, "observer.learning_rates[1]"),
])
def test_bad_observer_config_names_the_key(data, key):
    with pytest.raises(ConfigError) as exc:
        observer_config(data, "gains.yaml")
    assert exc.value.key == key and "gains.yaml" in str(exc.value)


def test_learning_rates_per_layer_must_match_the_network():
    with pytest.raises(ConfigError, match="5 layers"):
        load_observer("mlnn", P, {"learning_rates": [1.0, 2.0]})
    load_observer("slnn", P, {"learning_rates": [1.0, 2.0]})
    load_observer("mlnn", P, {"learning_rates": [3.0]})


def test_on_the_ground_the_torque_does_not_drive_the_estimate():
    # sitting on the ground with a large roll torque: the ground takes it
    cfg = dict(OBSERVER_PRESETS["fast"], health={"gyro_deviation_rad_s": 1.0, "gyro_deviation_samples": 10})
    free = load_observer("mlnn", P, cfg)
    held = load_observer("mlnn", P, cfg)
    for obs, landed in ((free, False), (held, True)):
        obs.reset((0.0, 0.0, 0.0))
        for _ in range(100):
            est = obs.update(DT, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), landed=landed)
    assert not free.healthy                                  # believed the torque: tripped
    assert held.healthy and max(abs(v) for v in est.rates_frd_rad_s) < 1e-9
    # lift-off (the rotors' torque dies away through their lag): from the measurement on,
    # the model applies again
    est = roll_motion(held, 250, k0=0)
    assert est.healthy and abs(est.rates_frd_rad_s[0] - 0.5) < 0.1


def test_trips_bad_inputs_and_recovery_over_a_scripted_flight():
    """Rejected samples (NaN angle, dt 0), a NaN torque (zeroed, counted), a NaN gyro and no gyro
    (treated as absent), another dt, a gyro that disagrees (trips, once), the explicit recovery."""
    cfg = dict(OBSERVER_PRESETS["fast"], learning_rate_hidden=1000.0, bias_learning_rate_hidden=1000.0,
               health={"gyro_deviation_rad_s": 1.0, "gyro_deviation_samples": 5})
    obs = load_observer("mlnn", P, cfg)
    obs.reset((0.0, 0.0, 0.1), (0.5, 0.0, 0.0))
    nan = math.nan
    tripped_at = None
    for k in range(1, 400):
        phi = 0.5 * k * DT
        gyro = (0.5, 0.0, 0.0) if not 150 <= k < 170 else (4.0, 0.0, 0.0)
        args = [DT, (phi, 0.0, 0.1), gyro, (0.01, -0.02, 0.0)]
        if k == 20:
            args[1] = (nan, 0.0, 0.0)            # rejected
        if k == 21:
            args[0] = 0.0                        # rejected
        if k == 22:
            args[3] = (nan, 0.0, 0.0)            # torque zeroed, counted
        if k == 23:
            args[2] = (nan, 0.0, 0.0)            # gyro treated as absent
        if k in (24, 25):
            args[2] = None
        if k == 26:
            args[0] = 0.0021                     # another dt
        if k == 250:
            assert not obs.healthy and obs.trips == 1
            obs.recover()
        est = obs.update(*args)
        assert all(math.isfinite(v) for v in est.euler_rad + est.rates_frd_rad_s), k
        if not est.healthy and tripped_at is None:
            tripped_at = k
            assert est.reason == obs.reason and "from the gyro for 5 samples" in est.reason, est.reason
        if k == 20:
            assert obs.rejected == 1 and est.healthy
    assert 150 < tripped_at < 170, tripped_at
    assert obs.trips == 1 and obs.rejected == 3 and obs.healthy and obs.reason == ""
    assert abs(est.rates_frd_rad_s[0] - 0.5) < 0.1


@pytest.mark.parametrize("model", ["mlnn", "slnn"])
def test_a_heading_reset_shifted_into_the_observer_is_not_a_yaw_rate(model):
    """The attitude estimator's heading steps by 68 deg in one sample while the vehicle hovers
    (PX4 SIH's EKF2 did, in flight, 2026-12-24): told (shift_heading), the observer stays healthy
    with its yaw rate near zero; not told, the step reads as a yaw rate of radians per second
    (the flight's observer tripped on 6.7 rad/s)."""
    step = math.radians(68.0)
    out = {}
    for told in (True, False):
        obs = load_observer(model, P)
        obs.reset((0.0, 0.0, 0.3), (0.0, 0.0, 0.0))
        for _ in range(250):
            obs.update(DT, (0.0, 0.0, 0.3), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        if told:
            obs.shift_heading(step)
        r_max = 0.0
        for _ in range(50):
            est = obs.update(DT, (0.0, 0.0, 0.3 + step), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
            r_max = max(r_max, abs(est.rates_frd_rad_s[2]))
        out[told] = (r_max, obs.healthy, est.euler_rad[2])
    r_told, healthy_told, psi_told = out[True]
    assert healthy_told and r_told < 0.05 and psi_told == pytest.approx(0.3 + step, abs=1e-3), out
    assert out[False][0] > 1.0, out

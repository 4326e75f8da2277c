"""Steady wind and Dryden gusts: directions, MIL-F-8785C intensities and scales, statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import ConfigError
from sim_bridge.wind import WIND_SCHEMA, DrydenGust, Wind, dryden_intensities, dryden_scales_ft


def test_steady_wind_blows_from_the_given_direction():
    w = Wind(5.0, 0.0, False, None, 0.001)            # from the north: blows south
    assert w.sample(0.0, (0.0, 0.0, -2.0), 3.0) == pytest.approx((-5.0, 0.0, 0.0))
    w = Wind(5.0, math.radians(90.0), False, None, 0.001)   # from the east: blows west
    assert w.sample(1.0, (0.0, 0.0, -2.0), 3.0) == pytest.approx((0.0, -5.0, 0.0))
    w = Wind.from_config({"mean_speed_m_s": 4.0, "direction_from_deg": 225.0}, None, 0.001)
    assert w.sample(2.0, (0.0, 0.0, -2.0), 3.0) == pytest.approx((4 / math.sqrt(2), 4 / math.sqrt(2), 0.0))


def test_mil_f_8785c_low_altitude_formulas():
    su, sv, sw = dryden_intensities(20.0, 10.0)
    assert sw == pytest.approx(1.0)
    assert su == sv == pytest.approx(1.0 / (0.177 + 0.000823 * 20.0) ** 0.4)
    lu, lv, lw = dryden_scales_ft(20.0)
    assert lw == 20.0 and lu == lv == pytest.approx(20.0 / (0.177 + 0.000823 * 20.0) ** 1.2)
    # at 1000 ft the horizontal and vertical intensities and scales meet (the model's design)
    su, _, sw = dryden_intensities(1000.0, 10.0)
    assert su == pytest.approx(sw, rel=1e-3)
    assert dryden_scales_ft(1000.0)[0] == pytest.approx(1000.0, rel=2e-3)


def _series(seed, n, dt, h_m, v):
    g = DrydenGust(8.0, np.random.default_rng(seed))
    out = np.empty((n, 3))
    for k in range(n):
        out[k] = g.update(dt, h_m, v)
    return out, g


def _autocorr(x, lag):
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x) * len(x) / (len(x) - lag))


def test_dryden_variance_and_correlation_length_match_theory():
    h_m = 50.0 * 0.3048          # 50 ft: L_w = 15.24 m
    v = 15.24 / 1.5              # so T_w = L_w / V = 1.5 s exactly
    dt = 0.1
    out, g = _series(7, 300_000, dt, h_m, v)
    su, sv, sw = g.sigma_m_s
    lu, lv, lw = g.scale_m
    assert (su, sv, sw) == pytest.approx(dryden_intensities(50.0, 8.0))
    var = out.var(axis=0)
    assert var[0] == pytest.approx(su ** 2, rel=0.10)     # T_u ≈ 9.3 s: ~3000 correlation times
    assert var[1] == pytest.approx(sv ** 2, rel=0.08)
    assert var[2] == pytest.approx(sw ** 2, rel=0.05)
    assert abs(out.mean(axis=0)).max() < 0.1 * su
    # u: exponential, e^-1 at lag L_u / V
    lag_u = int(round(lu / v / dt))
    assert _autocorr(out[:, 0], lag_u) == pytest.approx(math.exp(-lag_u * dt * v / lu), abs=0.05)
    assert _autocorr(out[:, 0], lag_u) == pytest.approx(math.exp(-1.0), abs=0.06)
    # v, w: (1 - τ/2T) e^{-τ/T}: 0.184 at τ = T, zero crossing at 2T, negative beyond
    lag = int(round(1.5 / dt))
    for i in (1, 2):
        if i == 1:
            t_i = lv / v
            lag_i = int(round(t_i / dt))
            rho = (1 - lag_i * dt / (2 * t_i)) * math.exp(-lag_i * dt / t_i)
            assert _autocorr(out[:, i], lag_i) == pytest.approx(rho, abs=0.05)
        else:
            assert _autocorr(out[:, 2], lag) == pytest.approx(0.5 * math.exp(-1.0), abs=0.03)
            assert _autocorr(out[:, 2], 2 * lag) == pytest.approx(0.0, abs=0.03)
            assert _autocorr(out[:, 2], 3 * lag) < 0.0
    # the components are independent
    c = np.corrcoef(out.T)
    assert abs(c[0, 1]) < 0.05 and abs(c[0, 2]) < 0.05 and abs(c[1, 2]) < 0.05


def test_dryden_exact_discretisation_does_not_depend_on_the_update_interval():
    """Variance of w sampled every 0.01 s and every 0.5 s is the same σ² (exact, not Euler)."""
    for dt in (0.01, 0.5):
        out, g = _series(3, 40_000, dt, 10.0, 5.0)
        assert out[:, 2].var() == pytest.approx(g.sigma_m_s[2] ** 2, rel=0.1 if dt == 0.01 else 0.04)


def test_same_seed_same_gusts_and_altitude_floor():
    a, _ = _series(11, 2000, 0.01, 10.0, 6.0)
    b, _ = _series(11, 2000, 0.01, 10.0, 6.0)
    c, _ = _series(12, 2000, 0.01, 10.0, 6.0)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    g = DrydenGust(8.0, np.random.default_rng(0), min_altitude_ft=10.0)
    g.update(0.01, 0.0, 6.0)
    s_ground = g.sigma_m_s
    g.update(0.01, 10.0 * 0.3048, 6.0)
    assert g.sigma_m_s == s_ground and g.scale_m[2] == pytest.approx(10.0 * 0.3048)
    g.update(0.01, 2.0, math.nan)     # a bad airspeed falls back to the floor, no crash
    assert all(math.isfinite(v) for v in g.uvw_m_s)


def test_wind_gust_axes_rate_and_hold():
    rng = np.random.default_rng(5)
    w = Wind(6.0, math.radians(90.0), True, rng, 0.001, update_rate_hz=100.0)   # flow towards west
    seen = []
    for k in range(50):
        seen.append(w.sample(k * 0.001, (0.0, 0.0, -3.0), 6.0))
    # held between updates at 100 Hz: 10 ms blocks of equal values
    assert seen[1] == seen[9] and seen[10] != seen[9] and seen[10] == seen[19]
    u, v, wd = w.gust.uvw_m_s
    last = w.sample(0.049, (0.0, 0.0, -3.0), 6.0)
    # u along the flow (west = −east), v to its right (north), w down
    assert last[1] == pytest.approx(-6.0 - u) and last[0] == pytest.approx(v) and last[2] == pytest.approx(wd)


def test_no_gusts_without_wind_and_config_errors():
    w = Wind(0.0, 0.0, True, np.random.default_rng(1), 0.001)
    assert w.sample(0.0, (0.0, 0.0, -3.0), 0.0) == (0.0, 0.0, 0.0)
    assert w.sample(0.5, (0.0, 0.0, -3.0), 0.0) == (0.0, 0.0, 0.0)
    with pytest.raises(ConfigError, match="wind.mean_speed_m_s"):
        WIND_SCHEMA.validate({"mean_speed_m_s": -1.0}, "s.yaml", "wind.")
    with pytest.raises(ConfigError, match="wind.gusts"):
        WIND_SCHEMA.validate({"gusts": "yes"}, "s.yaml", "wind.")
    with pytest.raises(ValueError, match="rng"):
        Wind(3.0, 0.0, True, None, 0.001)


def test_the_interpreted_gusts_are_the_compiled_gusts_to_the_bit():
    """gust_update's source run by CPython (companion.jit "interpreted") gives the compiled
    kernel's gusts, across heights below the floor, a changing airspeed and a refill."""
    runs = []
    for backend in ("compiled", "interpreted"):
        w = Wind(6.0, 0.7, True, np.random.default_rng(11), 0.001, backend=backend)
        runs.append([w.sample(k * 0.001, (0.0, 0.0, -0.5 - 0.01 * k), 1.0 + 0.003 * k) for k in range(3000)]
                    + [w.gust.sigma_m_s, w.gust.scale_m])
    assert runs[0] == runs[1]

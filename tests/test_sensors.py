"""Sensors: exact when noise-free; the configured zero-mean variances otherwise; seeded."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import ConfigError
from companion.frames import euler_to_quat
from companion.messages import VehicleState
from sim_bridge.sensors import Sensors

STATE = VehicleState(t_s=1.25, pos_ned_m=(6.0, -1.0, -3.0), vel_ned_m_s=(0.5, 1.2, -0.1),
                     euler_rad=(0.05, -0.1, 0.7), rates_frd_rad_s=(0.2, -0.3, 0.05),
                     rotor_speeds_rad_s=(560.0,) * 4)
SF = (0.1, -0.2, -9.8)


def test_noise_free_is_the_truth():
    m = Sensors({}, None).measure(STATE, SF)
    assert m.t_s == 1.25 and m.euler_rad == STATE.euler_rad and m.gyro_frd_rad_s == STATE.rates_frd_rad_s
    assert m.pos_ned_m == STATE.pos_ned_m and m.vel_ned_m_s == STATE.vel_ned_m_s and m.accel_frd_m_s2 == SF
    assert m.quat == pytest.approx(euler_to_quat(*STATE.euler_rad))


def test_paper_noise_variance_on_pqr_and_z():
    cfg = {"gyro_variance_rad2_s2": [0.02, 0.02, 0.02], "position_variance_m2": [0.0, 0.0, 0.02]}
    s = Sensors(cfg, np.random.default_rng(42))
    ms = [s.measure(STATE, SF) for _ in range(20000)]
    gyro = np.array([m.gyro_frd_rad_s for m in ms]) - STATE.rates_frd_rad_s
    pos = np.array([m.pos_ned_m for m in ms]) - STATE.pos_ned_m
    assert gyro.var(axis=0) == pytest.approx([0.02] * 3, rel=0.05)
    assert abs(gyro.mean(axis=0)).max() < 4 * math.sqrt(0.02 / 20000)
    assert pos[:, 2].var() == pytest.approx(0.02, rel=0.05)
    assert np.all(pos[:, :2] == 0.0)                       # x, y untouched
    assert all(m.euler_rad == STATE.euler_rad and m.vel_ned_m_s == STATE.vel_ned_m_s for m in ms[:100])
    c = np.corrcoef(np.column_stack([gyro, pos[:, 2]]).T)
    assert np.abs(c - np.eye(4)).max() < 0.05
    # white: no correlation from one sample to the next
    assert abs(np.corrcoef(gyro[:-1, 0], gyro[1:, 0])[0, 1]) < 0.05


def test_attitude_noise_keeps_quaternion_consistent_and_seeded():
    cfg = {"attitude_variance_rad2": [1e-4, 1e-4, 1e-4], "accel_variance_m2_s4": [0.01, 0.01, 0.01]}
    a = [Sensors(cfg, np.random.default_rng(3)).measure(STATE, SF) for _ in range(1)][0]
    b = Sensors(cfg, np.random.default_rng(3)).measure(STATE, SF)
    c = Sensors(cfg, np.random.default_rng(4)).measure(STATE, SF)
    assert a == b and a != c
    assert a.euler_rad != STATE.euler_rad and a.quat == pytest.approx(euler_to_quat(*a.euler_rad))
    assert a.accel_frd_m_s2 != SF
    assert Sensors(cfg, np.random.default_rng(3)).measure(STATE, None).accel_frd_m_s2 is None


def test_bad_noise_config():
    with pytest.raises(ConfigError) as ei:
        Sensors({"gyro_variance_rad2_s2": [0.02, -0.02, 0.02]}, np.random.default_rng(0), "case.yaml")
    assert ei.value.key == "noise.gyro_variance_rad2_s2[1]" and "case.yaml" in str(ei.value)
    with pytest.raises(ConfigError, match="noise.gyro_var"):
        Sensors({"gyro_var": 0.02}, np.random.default_rng(0))
    with pytest.raises(ConfigError, match="finite"):
        Sensors({"position_variance_m2": [0, 0, float("nan")]}, np.random.default_rng(0))
    with pytest.raises(ValueError, match="rng"):
        Sensors({"position_variance_m2": [0, 0, 0.02]}, None)


def test_the_interpreted_noise_is_the_compiled_noise_to_the_bit():
    """sensors_measure's source run by CPython (companion.jit "interpreted") gives the
    compiled kernel's measurements: every channel noisy, with and without the accelerometer,
    roll and yaw near ±π (the wrap)."""
    cfg = {k: (0.01, 0.02, 0.03) for k in ("gyro_variance_rad2_s2", "attitude_variance_rad2", "position_variance_m2",
                                          "velocity_variance_m2_s2", "accel_variance_m2_s4")}
    st = VehicleState(0.5, (1.0, 2.0, -3.0), (0.1, 0.2, 0.3), (3.1, 0.1, -3.1), (0.0, 0.1, 0.2), (0.0,) * 4)
    runs = []
    for backend in ("compiled", "interpreted"):
        s = Sensors(cfg, np.random.default_rng(8), backend=backend)
        runs.append([s.measure(st, SF if k % 3 else None) for k in range(2000)])
    assert runs[0] == runs[1]
    assert any(abs(m.euler_rad[0]) < 3.0 for m in runs[0])      # some wrapped

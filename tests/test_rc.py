"""RC sticks as PX4 reads them (companion.rc): FS-i6 PWM → sticks → Stabilized reference."""

from __future__ import annotations

import math

import pytest

from companion.config import ConfigError
from companion.frames import quat_to_euler
from companion.rc import (FS_I6, RcChannel, StabilizedParams, StabilizedReference, Sticks, load_stick_track, mode_slot,
                          pwm_from_sticks, sticks_from_pwm, throttle_curve)


def test_px4_normalisation_with_dead_zone_and_reverse():
    c = RcChannel(1000, 1500, 2000, 10)
    assert c.normalise(1500) == 0.0 and c.normalise(1509) == 0.0
    assert c.normalise(1000) == -1.0 and c.normalise(2000) == 1.0 and c.normalise(2100) == 1.0
    assert c.normalise(1755) == pytest.approx(0.5)
    assert RcChannel(reversed=True).normalise(2000) == -1.0
    for x in (-1.0, -0.3, 0.0, 0.42, 1.0):
        assert c.normalise(c.pwm(x)) == pytest.approx(x, abs=0.003)


def test_three_position_switch_gives_px4_slots_and_kill_switch_threshold():
    ch = RcChannel()
    assert [mode_slot(ch.normalise(p)) for p in (1000, 1500, 2000)] == [1, 4, 6]
    s = sticks_from_pwm([1500, 1500, 1000, 1500, 2000, 2000])
    assert s.throttle == -1.0 and s.mode_slot == 6 and s.kill
    assert not sticks_from_pwm([1500] * 5 + [1700]).kill     # (0.4 + 1)/2 = 0.7 < 0.75


def test_sticks_round_trip_through_pwm():
    s = Sticks(roll=0.5, pitch=-0.25, yaw=0.1, throttle=0.2, mode_slot=3, kill=True)
    back = sticks_from_pwm(pwm_from_sticks(s, FS_I6), FS_I6)
    for k in ("roll", "pitch", "yaw", "throttle"):
        assert getattr(back, k) == pytest.approx(getattr(s, k), abs=0.003)
    assert back.mode_slot == 3 and back.kill


def test_stabilized_mapping_as_px4():
    p = StabilizedParams(thr_hover=0.31)
    ref = StabilizedReference(p)
    q, thrust, yaw_rate = ref.update(Sticks(roll=1.0, throttle=0.0), 0.0)
    phi, theta, _ = quat_to_euler(q)
    assert phi == pytest.approx(math.radians(35.0), abs=1e-9) and theta == pytest.approx(0.0, abs=1e-9)
    assert thrust == pytest.approx(0.31)                            # centre stick = hover
    q, _, _ = ref.update(Sticks(pitch=1.0, roll=1.0), 0.0)          # diagonal: the tilt norm is capped
    phi, theta, _ = quat_to_euler(q)
    assert theta < 0 and math.acos(math.cos(phi) * math.cos(theta)) == pytest.approx(math.radians(35.0), abs=1e-6)
    ref.reset(0.0)
    for _ in range(100):
        _, _, yaw_rate = ref.update(Sticks(yaw=0.5, throttle=0.0), 0.01)
    assert yaw_rate == pytest.approx(math.radians(75.0)) and ref.yaw_sp_rad == pytest.approx(math.radians(75.0))
    # throttle at the bottom (the arming gesture): the heading setpoint stays at the vehicle's
    _, _, yaw_rate = ref.update(Sticks(yaw=1.0, throttle=-1.0), 0.01, yaw_rad=0.2)
    assert yaw_rate == 0.0 and ref.yaw_sp_rad == pytest.approx(0.2)
    assert throttle_curve(0.0, p) == pytest.approx(0.08) and throttle_curve(1.0, p) == pytest.approx(1.0)


def test_stick_script_and_recorded_file(tmp_path):
    y = tmp_path / "s.yaml"
    y.write_text("sticks:\n  - {t_s: 0, throttle: 0}\n  - {t_s: 2, roll: 0.3, throttle: 0}\n  - {t_s: 4, mode_slot: 6}\n")
    tr = load_stick_track(y)
    assert tr.at(1.0).roll == 0.0 and tr.at(2.5).roll == 0.3 and tr.at(9).mode_slot == 6
    c = tmp_path / "s.csv"
    c.write_text("t_s,ch1,ch2,ch3,ch4,ch5,ch6\n0,1500,1500,1000,1500,1000,1000\n1.5,1755,1500,1500,1500,2000,2000\n")
    tr = load_stick_track(c)
    assert tr.at(2.0).roll == pytest.approx(0.5) and tr.at(2.0).kill and tr.at(0.1).throttle == -1.0


@pytest.mark.parametrize("text, where", [
    ("sticks:\n  - {t_s: 0, roll: 2}\n", "sticks[0].roll"),
    ("sticks: []\n", "sticks"),
    ("sticks:\n  - {t_s: 3}\n  - {t_s: 1}\n", "backwards"),
])
def test_bad_stick_scripts_name_the_key(tmp_path, text, where):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_stick_track(f)
    assert where in str(e.value)


def test_bad_recorded_file_names_the_row(tmp_path):
    f = tmp_path / "bad.csv"
    f.write_text("t_s,ch1,ch2,ch3,ch4\n0,1500,1500,1000,1500\n1,1500,99999,1000,1500\n")
    with pytest.raises(ConfigError) as e:
        load_stick_track(f)
    assert "row 3" in str(e.value) and "PWM" in str(e.value)

"""Px4Sitl.wait_settled's height rule and the EKF2 noise PX4 SIH is given, without a PX4: the
estimate is a scripted one on a scripted clock (what PX4's shell would print), so the rule is
judged on the convergence that was measured (px4_session.HEIGHT_SETTLED_M)."""

from __future__ import annotations

import math

import pytest

import sim_bridge.px4_sitl as px4_sitl
from sim_bridge.px4_session import HEIGHT_SETTLED_M


class _Clock:
    def __init__(self):
        self.t = 0.0

    def monotonic(self):
        return self.t

    def sleep(self, s):
        self.t += s


def _scripted(monkeypatch, z_of_t):
    clock = _Clock()
    monkeypatch.setattr(px4_sitl.time, "monotonic", clock.monotonic)
    monkeypatch.setattr(px4_sitl.time, "sleep", clock.sleep)
    px4 = object.__new__(px4_sitl.Px4Sitl)
    rng = iter(math.sin(7.3 * k) for k in range(100000))      # deterministic "noise"

    def local_position():
        clock.t += 0.05                 # a shell round trip
        return {"x": 0.0, "y": 0.0, "z": z_of_t(clock.t) + 0.002 * next(rng), "eph": 0.2}

    px4.local_position = local_position
    return px4


def test_a_height_still_converging_is_waited_for(monkeypatch):
    # the CI cell of 2026-12-25: 8.5 cm to go at a 4 s time constant (1.2 cm/s at first)
    tau = 4.0
    px4 = _scripted(monkeypatch, lambda t: 0.05 * math.exp(-t / tau))
    waited = px4.wait_settled(30.0, max_dz_m=HEIGHT_SETTLED_M)
    left = 0.05 * math.exp(-waited / tau)
    assert left < 0.008, (waited, left)       # at most ~0.6 cm of it is flown
    assert waited > 5.0, waited
    # without the height rule the horizontal one alone lets it fly at once
    px4 = _scripted(monkeypatch, lambda t: 0.05 * math.exp(-t / tau))
    assert px4.wait_settled(30.0) < 2.5


def test_a_height_at_rest_costs_one_window(monkeypatch):
    px4 = _scripted(monkeypatch, lambda t: 1.036)
    assert px4.wait_settled(30.0, max_dz_m=HEIGHT_SETTLED_M) < 2.7


def test_a_height_that_never_settles_is_an_error_naming_it(monkeypatch):
    px4 = _scripted(monkeypatch, lambda t: 0.01 * t)
    monkeypatch.setattr(px4_sitl.Px4Sitl, "log_tail", lambda self, lines=30: "")
    monkeypatch.setattr(px4_sitl.Px4Sitl, "log_path", property(lambda self: "px4.log"))
    with pytest.raises(px4_sitl.Px4SitlError, match="did not settle in 10 s"):
        px4.wait_settled(10.0, max_dz_m=HEIGHT_SETTLED_M)


def test_sih_gets_ekf2_noise_for_its_imu():
    # SIH's per-sample noise at 4 ms seen by EKF2's 10-ms step: sigma * sqrt(0.4)
    p = px4_sitl.sih_ekf2_noise_params()
    assert p == {"EKF2_ACC_NOISE": 1.0, "EKF2_GYR_NOISE": 0.06}

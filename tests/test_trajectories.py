"""Reference trajectories: the paper's circle as specified, analytic derivatives = finite differences."""

from __future__ import annotations

import math

import pytest

from companion.config import ConfigError
from companion.trajectories import Circle, Hover, Step, min_jerk, takeoff_climb, trajectory_from_config


def fd_check(traj, times, h=1e-4, tol=(1e-6, 1e-5, 1e-4)):
    for t in times:
        a, m, b = traj.sample(t - h), traj.sample(t), traj.sample(t + h)
        for name, lo, mid, hi, deriv, tl in (
            ("vel", a.pos_ned_m, m.pos_ned_m, b.pos_ned_m, m.vel_ned_m_s, tol[0]),
            ("acc", a.vel_ned_m_s, m.vel_ned_m_s, b.vel_ned_m_s, m.acc_ned_m_s2, tol[1]),
            ("jerk", a.acc_ned_m_s2, m.acc_ned_m_s2, b.acc_ned_m_s2, m.jerk_ned_m_s3, tol[2]),
        ):
            for i in range(3):
                fd = (hi[i] - lo[i]) / (2 * h)
                assert fd == pytest.approx(deriv[i], abs=tl), f"{name}[{i}] at t={t}"
        fd_yaw = (b.yaw_rad - a.yaw_rad) / (2 * h)
        assert fd_yaw == pytest.approx(m.yaw_rate_rad_s, abs=1e-6)


def test_paper_circle_geometry():
    c = trajectory_from_config({"kind": "circle"})
    assert c.duration_s == 100.0
    p0 = c.sample(0.0)
    # paper (x=0, y=6, z=0) = N 6, E 0, on the ground
    assert p0.pos_ned_m == pytest.approx((6.0, 0.0, 0.0), abs=1e-12)
    w = 2 * math.pi / 30
    # paper x = 6 sin wt (east), y = 6 cos wt (north), z up 5 m over 60 s then hold
    for t in (3.0, 17.0, 45.0, 61.0, 99.0):
        p = c.sample(t)
        assert p.pos_ned_m[1] == pytest.approx(6 * math.sin(w * t))
        assert p.pos_ned_m[0] == pytest.approx(6 * math.cos(w * t))
        assert p.pos_ned_m[2] == pytest.approx(-5.0 * min(t, 60.0) / 60.0)
        assert math.hypot(p.pos_ned_m[0], p.pos_ned_m[1]) == pytest.approx(6.0)
        assert p.yaw_rad == 0.0
    assert c.sample(30.0).pos_ned_m == pytest.approx((6.0, 0.0, -2.5), abs=1e-9)
    # speed R w along the circle; the climb rate 5/60 until 60 s, 0 after
    assert math.hypot(*c.sample(10.0).vel_ned_m_s[:2]) == pytest.approx(6 * w)
    assert c.sample(10.0).vel_ned_m_s[2] == pytest.approx(-5 / 60)
    assert c.sample(70.0).vel_ned_m_s[2] == 0.0
    # before t = 0: the start point, at rest
    early = c.sample(-1.0)
    assert early.pos_ned_m == p0.pos_ned_m and early.vel_ned_m_s == (0.0, 0.0, 0.0)


def test_circle_derivatives_match_finite_differences():
    c = Circle(radius_m=6.0, period_s=30.0, climb_height_m=5.0, climb_time_s=60.0)
    fd_check(c, [0.5, 7.3, 22.0, 41.9, 59.0, 61.0, 88.8])
    c2 = Circle(radius_m=2.0, period_s=5.0, climb_height_m=3.0, climb_time_s=10.0,
                center_paper_m=(1.0, -2.0, 0.5), yaw_rad=0.7)
    fd_check(c2, [0.3, 2.2, 9.0, 12.0])
    assert c2.sample(0.0).pos_ned_m == pytest.approx((-2.0 + 2.0, 1.0, -0.5))


def test_min_jerk_blend():
    assert min_jerk(0.0) == (0.0, 0.0, 0.0, 0.0) and min_jerk(1.0) == (1.0, 0.0, 0.0, 0.0)
    s, s1, s2, _ = min_jerk(0.5)
    assert s == pytest.approx(0.5) and s1 == pytest.approx(1.875) and s2 == pytest.approx(0.0, abs=1e-12)
    # continuous at the ends
    assert min_jerk(1e-9)[1] == pytest.approx(0.0, abs=1e-12)
    assert min_jerk(1 - 1e-9)[2] == pytest.approx(0.0, abs=1e-6)


def test_hover_with_takeoff():
    h = trajectory_from_config({"kind": "hover", "position_ned_m": [1.0, 2.0, -3.0], "takeoff_time_s": 4.0,
                                "yaw_rad": 0.5})
    assert h.sample(0.0).pos_ned_m == (1.0, 2.0, 0.0)
    assert h.sample(2.0).pos_ned_m == pytest.approx((1.0, 2.0, -1.5))
    assert h.sample(4.0).pos_ned_m == pytest.approx((1.0, 2.0, -3.0))
    assert h.sample(10.0).vel_ned_m_s == (0.0, 0.0, 0.0)
    assert h.sample(10.0).yaw_rad == 0.5
    fd_check(h, [0.3, 1.1, 2.0, 3.7, 6.0])
    hold = Hover(position_ned_m=(0.0, 0.0, -2.0))
    assert hold.sample(0.0).pos_ned_m == (0.0, 0.0, -2.0) and hold.duration_s == 30.0


def test_ideal_and_smoothed_steps():
    s = trajectory_from_config({"kind": "step", "position_ned_m": [0.0, 0.0, -2.0], "axis": "east",
                                "size": 1.5, "step_time_s": 5.0})
    assert s.sample(4.999).pos_ned_m == (0.0, 0.0, -2.0)
    assert s.sample(5.0).pos_ned_m == (0.0, 1.5, -2.0)
    for t in (4.999, 5.0, 7.0):   # ideal step: all derivatives zero (impulses left out)
        p = s.sample(t)
        assert p.vel_ned_m_s == p.acc_ned_m_s2 == p.jerk_ned_m_s3 == (0.0, 0.0, 0.0)
    sm = Step(position_ned_m=(0.0, 0.0, -2.0), axis="down", size=-1.0, step_time_s=5.0, smoothing_s=2.0,
              takeoff_time_s=3.0)
    assert sm.sample(7.0).pos_ned_m == pytest.approx((0.0, 0.0, -3.0))
    assert sm.sample(6.0).pos_ned_m == pytest.approx((0.0, 0.0, -2.5))
    fd_check(sm, [1.0, 2.5, 5.3, 6.0, 6.9])
    yaw = Step(axis="yaw", size=1.0, step_time_s=1.0, smoothing_s=1.0, yaw_rad=3.0)
    assert yaw.sample(3.0).yaw_rad == pytest.approx(4.0 - 2 * math.pi)
    assert yaw.sample(1.5).yaw_rate_rad_s == pytest.approx(1.875)


@pytest.mark.parametrize("cfg, key, text", [
    ({"kind": "spiral"}, "trajectory.kind", "not allowed"),
    ({}, "trajectory.kind", "required"),
    ({"kind": "circle", "radius": 6}, "trajectory.radius", "unknown key"),
    ({"kind": "circle", "radius_m": -6}, "trajectory.radius_m", "out of range"),
    ({"kind": "circle", "period_s": "thirty"}, "trajectory.period_s", "number"),
    ({"kind": "circle", "period_s": math.inf}, "trajectory.period_s", "finite"),
    ({"kind": "hover", "position_ned_m": [0, 0]}, "trajectory.position_ned_m", "3 elements"),
    ({"kind": "step", "axis": "up"}, "trajectory.axis", "not allowed"),
    ({"kind": "step", "takeoff_time_s": 5.0, "step_time_s": 2.0}, "trajectory.step_time_s", "take-off"),
])
def test_bad_trajectory_config(cfg, key, text):
    from companion.trajectories import validate_trajectory_config
    with pytest.raises(ConfigError) as ei:
        validate_trajectory_config(cfg, "scn.yaml", "trajectory.")
    assert ei.value.key == key and text in str(ei.value) and "scn.yaml" in str(ei.value)


def test_takeoff_climb_rises_from_the_ground_to_the_first_point_at_rest():
    from companion.messages import TrajectoryPoint

    first = TrajectoryPoint(t_s=0.0, pos_ned_m=(6.0, 0.5, -1.2), vel_ned_m_s=(0.0, 1.26, -0.08), yaw_rad=0.3)
    T = 3.0
    a, b = takeoff_climb(first, -0.2, T, 0.0, -T), takeoff_climb(first, -0.2, T, T, 0.0)
    assert a.pos_ned_m == (6.0, 0.5, -0.2) and b.pos_ned_m == pytest.approx((6.0, 0.5, -1.2))
    assert a.vel_ned_m_s == b.vel_ned_m_s == (0.0, 0.0, 0.0) and a.yaw_rad == b.yaw_rad == 0.3
    assert (a.t_s, b.t_s) == (-T, 0.0)
    zs = [takeoff_climb(first, -0.2, T, tau, tau - T).pos_ned_m[2] for tau in (0.5, 1.0, 1.5, 2.0, 2.5)]
    assert all(z1 < z0 for z0, z1 in zip(zs, zs[1:]))                  # up (down decreasing), no overshoot
    assert all(-1.2 < z < -0.2 for z in zs)


def test_trajectory_point_is_the_dataclass_built_without_its_init():
    import dataclasses

    from companion.messages import TrajectoryPoint, trajectory_point

    args = (1.5, (1.0, 2.0, -3.0), (0.1, 0.2, 0.3), (0.0, -0.0, 0.5), (1e-3, 0.0, 0.0), 0.7, -0.1)
    p, q = trajectory_point(*args), TrajectoryPoint(*args)
    assert p == q and type(p) is TrajectoryPoint and vars(p) == vars(q) and hash(p) == hash(q)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.t_s = 0.0

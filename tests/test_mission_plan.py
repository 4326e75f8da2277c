"""The mission planner (companion.mission, pure) and the refusals of bad missions before anything
flies: .plan parsing, the reference's limits and continuity, PX4-style progress, YAML waypoints,
and `companion fly --mission` exiting 2 on a bad plan without touching a link."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from companion.config import ConfigError
from companion.mission import (G_M_S2, Home, MissionError, MissionItem, MissionLimits, MissionProgress, global_to_ned,
                               load_plan_file, ned_to_global, plan_mission)
from companion.trajectories import load_trajectory_file
from test_companion_support import ROOT

HOME = Home(47.397742, 8.545594, 488.0)
PLAN = ROOT / "configs" / "missions" / "square.plan"


def _items(*specs):
    out = []
    for i, (cmd, frame, p, n, e, z) in enumerate(specs):
        lat, lon = ned_to_global(n, e, HOME)
        out.append(MissionItem(i, cmd, frame, *p, x=int(round(lat * 1e7)), y=int(round(lon * 1e7)), z=z))
    return out


NAN = math.nan
GOOD = [(22, 6, (0, 0, 0, NAN), 0, 0, 3.0), (16, 6, (1.0, 0.5, 0, NAN), 6, 0, 3.0),
        (178, 2, (1, 1.5, -1, 0), 0, 0, 0.0), (16, 6, (0, 0, 0, NAN), 6, 6, 5.0), (21, 6, (0, 0, 0, NAN), 6, 6, 0.0)]


def test_projection_round_trips_like_px4():
    lat, lon = ned_to_global(12.0, -7.0, HOME)
    n, e = global_to_ned(lat, lon, HOME)
    assert (n, e) == pytest.approx((12.0, -7.0), abs=1e-6)


def test_reference_is_smooth_and_within_the_limits():
    lim = MissionLimits()
    tr = plan_mission(_items(*GOOD), HOME, lim, "test")
    t = np.arange(0.0, tr.duration_s + 0.5, 0.004)
    pts = [tr.sample(x) for x in t]
    pos = np.array([p.pos_ned_m for p in pts])
    vel = np.array([p.vel_ned_m_s for p in pts])
    acc = np.array([p.acc_ned_m_s2 for p in pts])
    jerk = np.array([p.jerk_ned_m_s3 for p in pts])
    # starts on the ground at the start, ends above the land point, at rest
    assert pos[0] == pytest.approx([0, 0, 0]) and pos[-1] == pytest.approx([6, 6, -5], abs=0.02)
    assert np.abs(vel[-1]).max() == 0.0
    # continuous position and velocity (no jumps between 4 ms samples), acceleration too
    assert np.abs(np.diff(pos, axis=0)).max() < lim.max_speed_m_s * 0.004 + 1e-9
    assert np.abs(np.diff(vel, axis=0)).max() < lim.acc_hor_m_s2 * 0.004 * 1.01
    assert np.abs(np.diff(acc, axis=0)).max() < lim.jerk_m_s3 * 0.004 * 1.01
    # the limits: horizontal speed (1.5 m/s after DO_CHANGE_SPEED), climb, accelerations, jerk, tilt
    vh = np.hypot(vel[:, 0], vel[:, 1])
    assert vh.max() <= lim.cruise_speed_m_s + 1e-6
    assert vh[t > tr.marks[2].t_arrive + 0.01].max() <= 1.5 + 1e-6
    assert -vel[:, 2].max() <= lim.down_speed_m_s + 1e-6 and -vel[:, 2].min() <= lim.up_speed_m_s + 1e-6
    assert np.hypot(acc[:, 0], acc[:, 1]).max() <= lim.acc_hor_m_s2 + 1e-6
    assert np.abs(acc[:, 2]).max() <= lim.acc_vert_m_s2 + 1e-6
    assert np.linalg.norm(jerk, axis=1).max() <= lim.jerk_m_s3 * math.sqrt(2) + 1e-6
    tilt = np.degrees(np.arctan2(np.hypot(acc[:, 0], acc[:, 1]), G_M_S2 - acc[:, 2]))
    assert tilt.max() <= lim.max_tilt_deg and tr.max_tilt_deg == pytest.approx(tilt.max(), abs=0.5)
    # the hold of item 1 (1 s at the waypoint) and yaw towards the next point (east: +90 deg)
    m1 = tr.marks[1]
    assert m1.t_leave - m1.t_arrive == pytest.approx(1.0)
    assert tr.sample(m1.t_arrive + 0.5).pos_ned_m == pytest.approx((6, 0, -3), abs=1e-2)
    assert tr.sample(tr.marks[3].t_arrive - 0.5).yaw_rad == pytest.approx(math.pi / 2, abs=1e-6)


def test_progress_is_reported_as_px4_does():
    tr = plan_mission(_items(*GOOD), HOME, MissionLimits(), "test")
    pr = MissionProgress(tr.marks, tr.total_items)
    events = []
    for t in np.arange(0.0, tr.duration_s + 1.0, 0.02):
        events += pr.update(t, tr.sample(t).pos_ned_m)       # perfect tracking
    events += pr.update(math.inf, tr.sample(tr.duration_s).pos_ned_m, landed=True)
    assert [s for k, s, _ in events if k == "reached"] == [0, 1, 2, 3, 4]
    assert [s for k, s, _ in events if k == "current"] == [1, 2, 3, 4, 4]
    assert pr.finished and pr.missed == []
    assert pr.waited_s == 0.0           # perfect tracking: the reference never waited
    # a vehicle that never gets there: the reference waits at item 1 (acceptance 0.5 m) for
    # reach_timeout_s, then item 1 is missed, not reached, and the reference goes on
    pr = MissionProgress(tr.marks, tr.total_items, reach_timeout_s=4.0)
    ev = []
    for t in np.arange(0.0, tr.duration_s + 4.1, 0.02):
        p = tr.sample(pr.t_ref).pos_ned_m
        ev += pr.update(t, (p[0] - 1.0, p[1], p[2]))
    assert 1 not in [s for k, s, _ in ev if k == "reached"] and pr.missed[0][0] == 1
    assert pr.waited_s == pytest.approx(4.0, abs=0.03)
    with pytest.raises(ValueError, match="reach_timeout_s"):
        MissionProgress(tr.marks, tr.total_items, reach_timeout_s=-1.0)


def test_the_reference_waits_at_a_waypoint_until_the_vehicle_is_within_its_acceptance():
    """PX4's navigator: the mission goes on, and the hold (param1) starts, only once the vehicle
    is within the item's acceptance radius. A vehicle 1 m short of the reference until 2 s after
    the reference has arrived at item 1 (acceptance 0.5 m, hold 1 s): the reference stops there
    those 2 s, then holds 1 s, then goes on."""
    tr = plan_mission(_items(*GOOD), HOME, MissionLimits(), "test")
    m1 = tr.marks[1]
    pr = MissionProgress(tr.marks, tr.total_items)
    dt = 0.02
    t_close = m1.t_arrive + 2.0
    refs, reached_at = [], None
    for t in np.arange(0.0, tr.duration_s + 4.0, dt):
        p = tr.sample(pr.t_ref).pos_ned_m
        short = 1.0 if t < t_close else 0.0
        ev = pr.update(t, (p[0] - short, p[1], p[2]))
        refs.append((t, pr.t_ref))
        if ("reached", 1, None) in ev:
            reached_at = t
    assert reached_at == pytest.approx(t_close, abs=dt) and pr.missed == []
    # the reference's clock stood at the point's arrival while it waited ...
    waiting = [r for t, r in refs if m1.t_arrive + dt < t < t_close - dt]
    assert len(waiting) > 50 and all(r == pytest.approx(m1.t_arrive) for r in waiting)
    # ... its 1 s hold started when the vehicle was within 0.5 m, and it left the point then
    leave = next(t for t, r in refs if r > m1.t_leave + 1e-9)
    assert leave - reached_at == pytest.approx(m1.t_leave - m1.t_arrive, abs=2 * dt)
    assert pr.waited_s == pytest.approx(2.0, abs=2 * dt) and pr.reached == [0, 1, 2, 3, 4][:len(pr.reached)]


@pytest.mark.parametrize("spec, where, why", [
    ([(22, 6, (0, 0, 0, NAN), 0, 0, 3.0), (17, 6, (0, 0, 0, NAN), 5, 0, 3.0)], "item 1 command",
     "NAV_LOITER_UNLIM is not flown"),
    ([(22, 6, (0, 0, 0, NAN), 0, 0, 3.0), (183, 2, (1, 1500, 0, 0), 0, 0, 0)], "item 1 command", "DO_SET_SERVO"),
    ([(22, 6, (0, 0, 0, NAN), 0, 0, 45.0)], "item 0 z", "not reachable: allowed 0.5 to 20 m above home"),
    ([(22, 5, (0, 0, 0, NAN), 0, 0, 480.0)], "item 0 z", "AMSL"),                  # 8 m below home
    ([(22, 6, (0, 0, 0, NAN), 0, 0, 3.0), (16, 6, (0, 0, 0, NAN), 40, 0, 3.0)], "item 1 x/y", "geofence"),
    ([(22, 6, (0, 0, 0, NAN), 0, 0, 3.0), (16, 1, (0, 0, 0, NAN), 4, 0, 3.0)], "item 1 frame", "LOCAL_NED"),
    ([(22, 6, (0, 0, 0, NAN), 0, 0, 3.0), (21, 6, (0, 0, 0, NAN), 0, 0, 0), (16, 6, (0, 0, 0, NAN), 4, 0, 3.0)],
     "item 2 command", "after the mission's end"),
    ([(22, 6, (0, 0, 0, NAN), 0, 0, 3.0), (178, 2, (1, 20.0, -1, 0), 0, 0, 0)], "item 1 param2", "speed 20"),
])
def test_bad_missions_are_refused_naming_the_item(spec, where, why):
    with pytest.raises(MissionError) as ei:
        plan_mission(_items(*spec), HOME, MissionLimits(), "plan.plan")
    msg = str(ei.value)
    assert msg.startswith("plan.plan: " + where) and why in msg, msg


def test_empty_and_far_from_home_are_refused():
    with pytest.raises(MissionError, match="empty"):
        plan_mission([], HOME, MissionLimits(), "vehicle")
    with pytest.raises(MissionError, match="stands 12.0 m from its home"):
        plan_mission(_items(*GOOD), HOME, MissionLimits(), "vehicle", start_ne_from_home_m=(12.0, 0.0))


def test_limits_that_would_tilt_beyond_the_limit_are_refused():
    with pytest.raises(ConfigError, match="acc_hor_m_s2.*tilt"):
        MissionLimits(acc_hor_m_s2=6.0, max_tilt_deg=25.0).check()


def test_qgc_plan_loads(tmp_path):
    items, home = load_plan_file(PLAN)
    assert home == HOME and [i.command for i in items] == [22, 16, 16, 16, 20]
    tr = plan_mission(items, home, MissionLimits(), PLAN)
    assert tr.sample(tr.duration_s).pos_ned_m == pytest.approx((0, 0, -4), abs=0.05)    # RTL: back over the start


@pytest.mark.parametrize("text, why", [
    ('{"fileType": "Plan", "mission": {"items": [', "not valid JSON (line 1"),
    ('{"fileType": "Mission"}', '"fileType" must be "Plan"'),
    ('{"fileType": "Plan", "mission": {"items": []}}', "empty"),
    ('{"fileType": "Plan", "mission": {"items": [{"type": "ComplexItem", "complexItemType": "survey"}]}}',
     "item 0 type: ComplexItem (survey)"),
    ('{"fileType": "Plan", "mission": {"items": [{"type": "SimpleItem", "command": 16, "frame": 3, '
     '"params": [0, 0, 0, 0, 95.0, 8.5, 3]}]}}', "item 0 params[4] (latitude): must be in [-90, 90]"),
])
def test_corrupt_plans_are_refused(tmp_path, text, why):
    p = tmp_path / "bad.plan"
    p.write_text(text)
    with pytest.raises(MissionError) as ei:
        load_plan_file(p)
    assert why in str(ei.value) and str(p) in str(ei.value), str(ei.value)


def test_companion_fly_refuses_a_corrupt_plan_before_connecting(tmp_path):
    p = tmp_path / "bad.plan"
    p.write_text(json.dumps({"fileType": "Plan", "mission": {"items": [
        {"type": "SimpleItem", "command": 22, "frame": 3, "params": [0, 0, 0, None, 47.397742, 8.545594, 3]},
        {"type": "SimpleItem", "command": 17, "frame": 3, "params": [0, 0, 0, None, 47.3978, 8.545594, 3]}]}}))
    r = subprocess.run([sys.executable, "-m", "companion.cli", "fly", "--mission", str(p), "--link",
                        "udpin://127.0.0.1:9", "--log", str(tmp_path / "log")], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert f"{p}: item 1 command: NAV_LOITER_UNLIM is not flown by the companion" in r.stderr
    assert not (tmp_path / "log").exists()          # nothing ran


def test_yaml_waypoints_are_a_trajectory_file():
    tr, duration, what = load_trajectory_file(ROOT / "configs" / "trajectories" / "waypoints_square.yaml")
    assert duration == pytest.approx(tr.duration_s) and tr.vertical_takeoff
    assert tr.sample(0.0).pos_ned_m == (0.0, 0.0, 0.0)
    assert tr.sample(duration).pos_ned_m == pytest.approx((0.0, 0.0, -4.0))

"""Missions on the bridge: a ground station (MAVSDK's mission plugin) uploads a mission, the
companion downloads it over MAVLink, plans it and flies it in OFFBOARD with its own controller
(lockstep: the companion is the clock), reporting MISSION_CURRENT / MISSION_ITEM_REACHED; the
bridge also flies the mission itself in AUTO.MISSION. 127.0.0.1, free ports, processes stopped
by PID; every wait is for an event (a line, a message, an exit)."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys

import pytest

pytest.importorskip("mavsdk")
from mission_support import upload_with_mavsdk  # noqa: E402
from pymavlink.dialects.v20 import common as M  # noqa: E402
from test_companion_support import ROOT, Processes, bridge_summary, events, free_udp_port, read_tlog, start_bridge  # noqa: E402

from sim_bridge.bridge.harness import BridgeProcess  # noqa: E402
from sim_bridge.bridge.px4_mission_probe import small_mission  # noqa: E402

CONTROLLER = "ndi_ftsmc"

# The MAVSDK mission flown by the companion on the bridge (hover scenario, lockstep, the
# companion's default `rates` output and configs/gains/default.yaml): the figures of
# docs/companion.md's mission table. Where the bounds come from (2026-12-23, load average 8-16):
# 5 runs repeated to the bit (lockstep: the companion is the clock; hover has no noise), so the
# spread is 0; one more run on the other float path (COMPANION_CONTROLLER_BACKEND=reference and
# the numpy reference observer of that time, both since removed (issue 21): the same maths in
# another order, which stands for another machine's last digits) moved every figure by
# <= 1.1e-10 relative and the flown time not at all. MISSION_REL = 1e-3 is 10^7 times that
# (libm, BLAS or pymavlink differences elsewhere), and well below what a real change does: the
# mission's vertical speed limits ignored (companion/mission.py, the climb at the 3 m/s cruise,
# tried in a worktree) flew 15.220 s and true z 1.64e-5 (+16 %), x +0.9 %: the test failed.
# (DO_CHANGE_SPEED ignored changes nothing here: MAVSDK sends an item's speed after the item,
# item 4 after the 4 m E leg, so only the land point's zero-length leg would fly it.)
MISSION_FLY_S = 15.368                      # trajectory time flown (s): the planned legs + the waits at waypoints
MISSION_FLY_S_ABS = 0.0041                  # one control period (4 ms) either way
MISSION_RMS_M, MISSION_MAX_M = 0.016335, 0.033124
MISSION_MSE_TRUE = (8.2772e-5, 9.9739e-5, 1.4155e-5)        # x, y, z (m^2), against the bridge's truth
MISSION_MSE_EST = (8.4203e-5, 1.01012e-4, 1.26566e-5)       # against the companion's estimate
MISSION_REL = 1e-3


def companion_mission_cmd(link: str, log_dir, *extra: str) -> list[str]:
    return [sys.executable, "-m", "companion.cli", "fly", "--link", link, "--log", str(log_dir), "--quiet",
            "--controller", CONTROLLER, *extra]


def check_mission_flight(rc, out, err, log_dir, n_items: int):
    assert rc == 0, err[-3000:]
    summary = json.loads((log_dir / "summary.json").read_text())
    assert summary["end_reason"] == "landed and disarmed", summary["end_reason"]
    mis = summary["mission"]
    assert mis["items"] == n_items and mis["finished"] and mis["missed"] == []
    ev = events(log_dir)
    reached = [e["seq"] for e in ev if e["kind"] == "mission_reached"]
    assert reached == sorted(reached) and set(reached) == set(range(n_items)), reached
    # what a ground station sees from the companion: PX4's progress messages
    tx = [m for d, m in read_tlog(log_dir / "flight.tlog") if d == "tx"]
    sent_reached = {m.seq for m in tx if m.get_type() == "MISSION_ITEM_REACHED"}
    assert sent_reached == set(range(n_items))
    currents = [m.seq for m in tx if m.get_type() == "MISSION_CURRENT"]
    assert currents and currents == sorted(currents) and max(currents) == n_items - 1
    assert all(m.total == n_items for m in tx if m.get_type() == "MISSION_CURRENT")
    # the tracking table and the plots at the end
    assert (log_dir / "metrics.json").exists() and list(log_dir.glob("*.png")), list(log_dir.iterdir())
    assert "MSE" in out or "mse" in out.lower(), out[-2000:]
    return summary, json.loads((log_dir / "metrics.json").read_text())


def test_mavsdk_mission_is_downloaded_and_flown_by_the_companion(tmp_path):
    cport, gport = free_udp_port(), free_udp_port()
    truth = tmp_path / "truth.npz"
    log_dir = tmp_path / "companion"
    bridge, ready = start_bridge([f"udpout://127.0.0.1:{cport}"], truth, scenario="hover",
                                 gcs_links=(f"udpout://127.0.0.1:{gport}",))
    with Processes(None, bridge) as pr:
        up = upload_with_mavsdk(f"udpin://127.0.0.1:{gport}")
        back = up["downloaded"]
        assert len(back) == len(up["sent"])
        for s, b in zip(up["sent"], back):
            assert (b.latitude_deg, b.longitude_deg) == pytest.approx((s.latitude_deg, s.longitude_deg), abs=1e-7)
            assert b.relative_altitude_m == pytest.approx(s.relative_altitude_m, abs=1e-3)
            assert b.vehicle_action == s.vehicle_action
        comp = subprocess.Popen(companion_mission_cmd(f"udpin://127.0.0.1:{cport}", log_dir, "--mission", "vehicle",
                                                      "--input-max-age", "1.0", "--truth", str(truth)),
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        pr.companion = comp
        out, err = comp.communicate(timeout=240)
    ev = events(log_dir)
    mission_ev = next(e for e in ev if e["kind"] == "mission")
    n = mission_ev["items"]
    summary, metrics = check_mission_flight(comp.returncode, out, err, log_dir, n)
    # MAVSDK's mission: take-off, waypoint (+ NAV_DELAY for its hold), waypoint, the DO_CHANGE_SPEED
    # MAVSDK sends after the item that carries the speed, the land point as a waypoint, land
    assert "NAV_TAKEOFF" in mission_ev["message"] and "DO_CHANGE_SPEED" in mission_ev["message"]
    assert "NAV_LAND" in mission_ev["message"]
    # the figures docs/companion.md quotes ("Missions", the bridge row): the honest metric against
    # the bridge's truth (written when the bridge stopped), the estimated one, and the tracking
    # (3-D error over FLY from 5 s, companion.app.flight_figures)
    from companion.app.evaluation import evaluate_log_dir
    from companion.app.flight_figures import flight_figures

    mse = evaluate_log_dir(log_dir, truth=str(truth), plots=False)["mse"]
    figs = flight_figures(log_dir)
    print("mission on the bridge:", out[-1500:], "MSE", mse, "tracking", figs, file=sys.stderr)
    assert figs["fly_s"] == pytest.approx(MISSION_FLY_S, abs=MISSION_FLY_S_ABS), figs["fly_s"]
    assert figs["pos_rms_m"] == pytest.approx(MISSION_RMS_M, rel=MISSION_REL), figs
    assert figs["pos_max_m"] == pytest.approx(MISSION_MAX_M, rel=MISSION_REL), figs
    for metric, want in (("true", MISSION_MSE_TRUE), ("estimated", MISSION_MSE_EST)):
        for a, v in zip("xyz", want):
            assert mse[metric][a] == pytest.approx(v, rel=MISSION_REL), (metric, a, mse[metric][a], v)
    bsum = bridge_summary(pr.bridge_out)
    assert not bsum["armed"] and bsum["counters"]["setpoints_rejected"] == 0


async def _upload(link, items, sysid=1):
    """A pymavlink-style upload over companion.link (lockstep needs no time for it)."""
    mav = link.mav
    link.send(mav.mission_count_encode(sysid, 1, len(items), 0))
    while True:
        msg = await link.recv(10.0)
        assert msg is not None, "no answer to the upload"
        t = msg.get_type()
        if t in ("MISSION_REQUEST", "MISSION_REQUEST_INT"):
            it = items[msg.seq]
            p = it["params"]
            link.send(mav.mission_item_int_encode(sysid, 1, msg.seq, it["frame"], it["command"], 0, 1, *p,
                                                  it["x"], it["y"], it["z"], 0))
        elif t == "MISSION_ACK":
            return msg.type


def test_the_bridge_flies_auto_mission_itself():
    async def run():
        async with BridgeProcess(["--lockstep", "--scenario", "hover", "--status-interval", "3600"]) as br:
            link = br.client
            assert await _upload(link, small_mission()) == M.MAV_MISSION_ACCEPTED
            mav = link.mav
            link.send(mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 4, 0, 0, 0, 0))
            link.send(mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
            reached, currents, modes, t_ms, armed_seen = [], [], [], 0, False
            max_alt = 0.0
            # the clock: one control period per HEARTBEAT (no setpoints: the vehicle flies itself)
            first = True
            while t_ms < 120_000:
                link.send(mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
                while (msg := await link.recv(5.0 if first else 0.0)) is not None:
                    first = False
                    t = msg.get_type()
                    if t == "MISSION_ITEM_REACHED" and (not reached or reached[-1] != msg.seq):
                        reached.append(msg.seq)
                    elif t == "MISSION_CURRENT" and (not currents or currents[-1] != msg.seq):
                        currents.append(msg.seq)
                    elif t == "HEARTBEAT" and msg.get_srcComponent() == 1:
                        a = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
                        armed_seen |= a
                        mode = ((msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF, a)
                        if not modes or modes[-1] != mode:
                            modes.append(mode)
                    elif t == "LOCAL_POSITION_NED":
                        t_ms = max(t_ms, msg.time_boot_ms)
                        max_alt = max(max_alt, -msg.z)
                if armed_seen and modes and not modes[-1][2] and 3 in reached:
                    break
                await asyncio.sleep(0)
            return reached, currents, modes, t_ms, max_alt
    reached, currents, modes, t_ms, max_alt = asyncio.run(run())
    assert reached == [0, 1, 2, 3], (reached, modes)
    assert currents[-3:] == [1, 2, 3], currents
    assert (4, 4, True) in modes and not modes[-1][2], modes      # AUTO.MISSION armed, then disarmed on the ground
    assert 2.5 < max_alt < 3.5
    print(f"AUTO.MISSION on the bridge: done at vehicle t {t_ms / 1000:.1f} s, modes {modes}", file=sys.stderr)

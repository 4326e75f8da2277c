"""The fault matrix (issue 14, item 2; docs/reliability.md has the table): the companion flies
the bridge, in real time, through sim_bridge.faultlink with one fault switched on in flight,
and each side keeps its promise. ~11 s of wall time per fault (a 3 s flight and its landing).

What is promised, and checked:

* the companion (docs/companion.md): it flies on through what it can (loss, corruption,
  duplicates, reordering: counted, never acted on), and otherwise trips its safety — input
  older than its limit, tilt, observer — and hands the vehicle to PX4's hold, never commanding
  again; its stale-input message says the whole link went quiet;
* PX4 (the bridge follows it): without a setpoint for COM_OF_LOSS_T (1 s) it leaves OFFBOARD
  for COM_OBL_RC_ACT (0 = Position), and takes a later mode command (the companion's hold).
"""

from __future__ import annotations

import asyncio

import pytest

from sim_bridge.fault_matrix import FAULTS, INPUT_MAX_AGE_S, fly_with_fault

# real time (bridge, fault relay and companion on the wall clock): bin/test runs it with the
# real-PX4 modules, not in the low-priority part (there the corruption row tripped the
# observer's 0.5 s health limit once, cycle p99 6.4 ms, a fresh clone on a quiet machine)
pytestmark = pytest.mark.realtime

#: real time: the clean flight's true tracking RMS in FLY is 0.80 m (the NDI-FTSMC's take-off
#: on the paper's circle, docs/control.md §6; 0.67 m before the PX4-mode down axis was softened
#: for link delay, docs/reliability.md "Link delay"; 0.74-0.81 m over the matrix's rows that
#: flew to the end, 2026-12-17); a fault the companion flies through must not make it much worse
CLEAN_RMS_M = 0.80


def _fly(name, tmp_path):
    r = asyncio.run(fly_with_fault(FAULTS[name], tmp_path / name))
    assert r.get("t_fly_s") is not None, r["companion_stderr_tail"]
    return r


def _completed(r):
    tail = r["companion_stderr_tail"]
    assert r["exit_code"] == 0 and r["end_reason"] == "landed and disarmed", tail
    assert r["safety_trips"] == {} and r["offboard_lost_at_s"] == [], tail
    assert r["truth_landed_disarmed"]
    assert r["track_rms_m"] < CLEAN_RMS_M + 0.1, r["track_rms_m"]


# 20 % only (the suite's time budget): 5 % is the same promise, weaker; its row is in the table
# (python -m sim_bridge.fault_matrix --fault loss5)
@pytest.mark.parametrize("name", ["loss20"])
def test_the_companion_flies_through_loss(tmp_path, name):
    r = _fly(name, tmp_path)
    _completed(r)
    assert r["relay"]["down"]["dropped_loss"] > 0 and r["relay"]["up"]["dropped_loss"] > 0


def test_corruption_is_counted_and_flown_through(tmp_path):
    r = _fly("corrupt", tmp_path)
    _completed(r)
    ls = r["link_stats"]
    assert r["relay"]["down"]["corrupted_bytes"] > 0
    assert ls["rx_bad_crc"] + ls["rx_parse_errors"] > 0
    assert r["bridge_counters"]["setpoints_rejected"] == 0      # a corrupted setpoint never flew


@pytest.mark.parametrize("name", ["duplicate", "reorder"])
def test_duplicated_and_reordered_frames_are_not_acted_on_twice_or_backwards(tmp_path, name):
    r = _fly(name, tmp_path)
    _completed(r)
    if name == "reorder":
        # an overtaken sample is older than what the companion has: counted, not used
        assert sum(v for k, v in r["rejected_messages"].items() if k.startswith("stale")) > 0


def test_a_2s_outage_trips_the_companion_and_px4_takes_its_offboard_loss_action(tmp_path):
    r = _fly("outage2", tmp_path)
    assert r["exit_code"] == 3
    (t_trip, msg), *rest = r["safety_events"]
    assert msg.startswith("stale input") and "nothing at all received" in msg and "HOLD" in msg
    # the bridge: offboard lost COM_OF_LOSS_T after the last setpoint, which the companion sent
    # for the last sample it had (its trip is stamped with that sample's vehicle time)
    assert len(r["offboard_lost_at_s"]) == 1
    assert r["offboard_lost_at_s"][0] - t_trip == pytest.approx(1.0, abs=0.02)
    names = [m for _, m in r["bridge_modes"]]
    assert names[-3:] == ["OFFBOARD", "POSCTL", "AUTO_LOITER"]     # COM_OBL_RC_ACT 0, then our hold
    assert any("ACCEPTED" in m for _, m in rest)                    # the retried hold request got through
    assert r["bridge_final_mode"] == "AUTO_LOITER" and r["bridge_armed"]
    assert INPUT_MAX_AGE_S * 1e3 <= float(msg.split(" is ")[1].split(" ms")[0])


@pytest.mark.parametrize("name", ["delay20", "delay100"])
def test_delay_is_flown_through_or_handed_to_px4_hold(tmp_path, name):
    """20 ms each way is flown to the end: until the PX4-mode gains of docs/reliability.md
    ("Link delay") the NDI-FTSMC in rates mode oscillated to 45 deg on it (its vertical and
    angle loops with 40 ms of dead time) and tripped. 100 ms each way is beyond what rates mode
    flies (measured: a tilt trip at 45 deg): the companion must then trip and hand over, and
    PX4's hold must have the vehicle."""
    r = _fly(name, tmp_path)
    tail = r["companion_stderr_tail"]
    assert r["exit_code"] in ((0,) if name == "delay20" else (0, 3)), tail
    assert r["offboard_lost_at_s"] == [], r["bridge_modes"]      # the companion acted first
    if r["exit_code"] == 0:
        _completed(r)
    else:
        assert r["safety_events"] and "ACCEPTED" in r["safety_events"][-1][1], r["safety_events"]
        assert r["bridge_final_mode"] == "AUTO_LOITER"

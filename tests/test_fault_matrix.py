"""The fault matrix (issue 14, item 2; docs/reliability.md has the table): the companion flies
the bridge, in real time, through sim_bridge.faultlink with one fault switched on in flight,
and each side keeps its promise. ~10 s of wall time per fault (a 3 s flight and its landing),
flown two at a time (JOBS: the module's 8 rows in 44-45 s, 3 runs, against 80 s one at a time),
the processes SCHED_FIFO where this one may (sim_bridge.fault_matrix.RT_PRIORITY).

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

from sim_bridge.fault_matrix import FAULTS, INPUT_MAX_AGE_S, fly_with_faults

# real time (bridge, fault relay and companion on the wall clock): bin/test runs it with the
# real-PX4 modules, not in the low-priority part (there the corruption row tripped the
# observer's 0.5 s health limit once, cycle p99 6.4 ms, a fresh clone on a quiet machine)
pytestmark = pytest.mark.realtime

# The bounds, from 5 runs of every row (`python -m sim_bridge.fault_matrix`, seed 1, SCHED_FIFO
# as fault_matrix.RT_PRIORITY, 2026-12-23, the shared 2-core machine at load 10.6-16.2; under
# default scheduling at load 4-12 the clean link itself tripped the tilt check in 3 of 5
# flights, and the tree of 2026-12-17 in 3 of 3). True tracking RMS in FLY [m], min-max:
# clean 0.802-0.806, 5 % loss 0.815-0.816, 20 % loss 0.810-0.825 (sd 0.007), 20 ms delay
# 0.792-0.796, corruption 0.801-0.807, duplicates 0.802-0.806, reordering 0.815-0.816;
# max tilt 20.23-20.77 deg over them all (20 % loss: sd 0.17 deg). (The NDI-FTSMC's circle started from the ground,
# `flight.takeoff: none`: docs/reliability.md.)
#: a flight the companion flies through tracks as on the clean link: the largest of the rows'
#: RMS (0.825) plus 4 sd of the noisiest row (20 % loss, 0.007 m), rounded up; the old bound
#: was the clean RMS of one earlier run plus 0.1 m (0.90 m), the clean row never flown
TRACK_RMS_MAX_M = 0.86
#: ... and tilts as on it: 20.77 deg measured, plus 4 sd of 20 % loss (0.17 deg), rounded up
TILT_MAX_DEG = 21.5
#: COM_OF_LOSS_T (1 s) after the last setpoint the bridge flew, against the companion's trip
#: stamped with its last sample: up to 3 samples (4 ms) already on their way when the outage
#: began, one bridge period (4 ms) of quantisation the other way (measured 0.992-0.996 s)
OFFBOARD_LOSS_AFTER_TRIP_S = (1.0 - 3 * 0.004, 1.0 + 0.004)
#: the stale-input trip comes at the first cycle past the limit: the loop's watchdog wakes it
#: every 1.5 periods (6 ms) without data (measured 1.5-5.2 ms past the 250 ms limit)
STALE_TRIP_LATE_MS = 10.0


#: flights at a time: each its own bridge, companion and relay (SCHED_FIFO, well under a core
#: between them), two at a time on the suite's 2 cores (the module took 80 s one at a time)
JOBS = 2


def _row(fn_or_name):
    """Marks a test with the fault row it reads (the parametrized ones name it as ``name``)."""
    def mark(fn):
        fn.fault_row = fn_or_name
        return fn
    return mark


@pytest.fixture(scope="module")
def flights(request, tmp_path_factory):
    """The rows this session's selection of the module reads, flown JOBS at a time."""
    rows = []
    for item in request.session.items:
        if item.module is not request.module:
            continue
        row = getattr(item.function, "fault_row", None) or item.callspec.params["name"]
        if row not in rows:
            rows.append(row)
    base = tmp_path_factory.mktemp("fault_matrix")
    out = asyncio.run(fly_with_faults([(FAULTS[n], base / n) for n in rows], jobs=JOBS))
    return dict(zip(rows, out))


def _fly(name, flights):
    r = flights[name]
    assert r.get("t_fly_s") is not None, r["companion_stderr_tail"]
    return r


def _completed(r):
    tail = f"{r['scheduling']}\n{r['companion_stderr_tail']}"
    assert r["exit_code"] == 0 and r["end_reason"] == "landed and disarmed", tail
    assert r["safety_trips"] == {} and r["offboard_lost_at_s"] == [], tail
    assert r["truth_landed_disarmed"]
    assert r["track_rms_m"] <= TRACK_RMS_MAX_M, (r["track_rms_m"], r["scheduling"])
    assert r["tilt_max_deg"] <= TILT_MAX_DEG, (r["tilt_max_deg"], r["scheduling"])


@_row("none")
def test_the_clean_link_is_flown_to_the_end_with_nothing_dropped_or_counted(flights):
    r = _fly("none", flights)
    _completed(r)
    d, u = r["relay"]["down"], r["relay"]["up"]
    assert all(d[k] == 0 for k in ("dropped_loss", "dropped_outage", "duplicated", "reordered", "corrupted_bytes"))
    assert u["dropped_loss"] == u["dropped_outage"] == 0
    ls = r["link_stats"]
    assert ls.get("rx_bad_crc", 0) == ls.get("rx_parse_errors", 0) == 0
    assert not any(k.startswith("stale") for k in r["rejected_messages"]), r["rejected_messages"]


# 20 % only (the suite's time budget): 5 % is the same promise, weaker; its row is in the table
# (python -m sim_bridge.fault_matrix --fault loss5)
@pytest.mark.parametrize("name", ["loss20"])
def test_the_companion_flies_through_loss(flights, name):
    r = _fly(name, flights)
    _completed(r)
    assert r["relay"]["down"]["dropped_loss"] > 0 and r["relay"]["up"]["dropped_loss"] > 0


@_row("corrupt")
def test_corruption_is_counted_and_flown_through(flights):
    r = _fly("corrupt", flights)
    _completed(r)
    ls = r["link_stats"]
    assert r["relay"]["down"]["corrupted_bytes"] > 0
    assert ls["rx_bad_crc"] + ls["rx_parse_errors"] > 0
    assert r["bridge_counters"]["setpoints_rejected"] == 0      # a corrupted setpoint never flew


@pytest.mark.parametrize("name", ["duplicate", "reorder"])
def test_duplicated_and_reordered_frames_are_not_acted_on_twice_or_backwards(flights, name):
    r = _fly(name, flights)
    _completed(r)
    if name == "reorder":
        # an overtaken sample is older than what the companion has: counted, not used
        assert sum(v for k, v in r["rejected_messages"].items() if k.startswith("stale")) > 0


@_row("outage2")
def test_a_2s_outage_trips_the_companion_and_px4_takes_its_offboard_loss_action(flights):
    r = _fly("outage2", flights)
    assert r["exit_code"] == 3
    (t_trip, msg), *rest = r["safety_events"]
    assert msg.startswith("stale input") and "nothing at all received" in msg and "HOLD" in msg
    # the bridge: offboard lost COM_OF_LOSS_T after the last setpoint, which the companion sent
    # for the last sample it had (its trip is stamped with that sample's vehicle time)
    assert len(r["offboard_lost_at_s"]) == 1
    lo, hi = OFFBOARD_LOSS_AFTER_TRIP_S
    assert lo <= r["offboard_lost_at_s"][0] - t_trip <= hi, (r["offboard_lost_at_s"], t_trip)
    names = [m for _, m in r["bridge_modes"]]
    assert names[-3:] == ["OFFBOARD", "POSCTL", "AUTO_LOITER"]     # COM_OBL_RC_ACT 0, then our hold
    assert any("ACCEPTED" in m for _, m in rest)                    # the retried hold request got through
    assert r["bridge_final_mode"] == "AUTO_LOITER" and r["bridge_armed"]
    age_ms = float(msg.split(" is ")[1].split(" ms")[0])
    assert INPUT_MAX_AGE_S * 1e3 < age_ms <= INPUT_MAX_AGE_S * 1e3 + STALE_TRIP_LATE_MS, msg


@_row("delay20")
def test_20_ms_of_delay_each_way_is_flown_through(flights):
    """Until the PX4-mode gains of docs/reliability.md ("Link delay") the NDI-FTSMC in rates
    mode oscillated to 45 deg on it (its vertical and angle loops with 40 ms of dead time) and
    tripped (then: `3 safety: tilt 45.6 deg`, 55.5 deg peak)."""
    r = _fly("delay20", flights)
    _completed(r)


@_row("delay100")
def test_100_ms_of_delay_each_way_trips_the_companion_and_px4_holds(flights):
    """100 ms each way (200 ms round trip) is beyond what rates mode flies (in-process it
    oscillates from 64 ms of round trip, benchmarks/link_delay_margin.py): the companion's own
    tilt check must trip and hand over to PX4's hold before PX4's offboard failsafe. Measured
    in 5 of 5 runs (see the bounds above): tilt 45.0-45.9 deg, tripped at vehicle t 3.568-3.572 s, hold
    ACCEPTED, AUTO_LOITER armed; the vehicle's peak tilt 62.9-63.1 deg, after the trip. The test
    before accepted a landing as well (exit 0), which never happened."""
    r = _fly("delay100", flights)
    tail = f"{r['scheduling']}\n{r['companion_stderr_tail']}"
    assert r["exit_code"] == 3, tail
    assert r["safety_trips"] == {"tilt": 1}, (r["safety_trips"], tail)        # its own check, not the guard's
    (_, msg), *rest = r["safety_events"]
    assert msg.startswith("tilt ") and "beyond the limit 45 deg" in msg and "HOLD" in msg, msg
    assert rest and "ACCEPTED" in rest[-1][1], r["safety_events"]
    assert r["offboard_lost_at_s"] == [], r["bridge_modes"]      # the companion acted first
    assert r["bridge_final_mode"] == "AUTO_LOITER" and r["bridge_armed"]

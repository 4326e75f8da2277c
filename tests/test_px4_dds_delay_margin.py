"""The torque loop's link-delay margin through real PX4 (issue 26, item 4; docs/companion.md, "Its
link-delay margin through PX4"): `sim-bridge px4-session --output thrust_torque` on Case C, seed
2024, 40 s, with the DDS relay holding every sample ``--dds-delay-ms`` each way. With 10 ms each
way (20 ms of round trip beyond the DDS path's own) it flies and lands without a trip; with
20 ms each way (40 ms) its own tilt check trips and PX4 holds, as the in-process table says (the
NDI-FTSMC at 100 Hz holds its attitude error up to two cycles of round trip, not three).

    PX4_EXTRA=1 ip netns exec NS bin/test tests/test_px4_dds_delay_margin.py -s

Opt-in (PX4_EXTRA=1): two whole sessions, ~3 min, beyond the suite's 15 minutes.
"""

from __future__ import annotations

import json

import pytest

from sim_bridge import px4_matrix as pm

pytestmark = [pytest.mark.px4, pytest.mark.px4_extra]

SEED = 2024
DURATION_S = 40.0


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    out = tmp_path_factory.mktemp("dds_delay")
    res = {}
    for ms in (10, 20):
        cell = pm.Cell("case_c", SEED, "thrust_torque")
        d = out / f"delay{ms}"
        r = pm.run_cell(cell, d, DURATION_S, ["--dds-delay-ms", str(ms)], timeout_s=400.0)
        print(f"--dds-delay-ms {ms}:", json.dumps(r.as_dict()))
        res[ms] = (r, d)
    return res


def test_20_ms_more_round_trip_is_flown_to_the_landing(flown):
    r, _ = flown[10]
    assert r.error is None, r.error
    assert r.safety_trips == {} and r.end_reason == "landed and disarmed", (r.safety_trips, r.end_reason)
    assert r.mse_true, r.as_dict()


def test_40_ms_more_round_trip_trips_the_companions_tilt_check_and_px4_holds(flown):
    r, d = flown[20]
    assert r.safety_trips == {"tilt": 1}, (r.safety_trips, r.end_reason, r.error)
    assert r.end_reason.startswith("safety: tilt"), r.end_reason
    s = json.loads((d / "companion" / "summary.json").read_text())
    held = [m for _, m in s["mode_changes"]]
    assert held and held[-1] == "AUTO_LOITER", s["mode_changes"]


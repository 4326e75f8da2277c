"""The bridge's emulated PX4 inner loops against real PX4 v1.15 (SIH, F450 plant).

One PX4 SIH for the module flies sim_bridge.loop_response.STEP_SEQUENCE (attitude steps of
±15° roll/pitch and 30° yaw, body-rate doublets of ±1.5 rad/s roll/pitch and ±1 rad/s yaw, in
OFFBOARD through SET_ATTITUDE_TARGET); ``sim-bridge run --lockstep`` flies the same on the
same plant (configs/vehicle/f450_sih.yaml). Tolerances from measurement (docs/bridge.md
"inner loops vs PX4"), mean rise time per axis, bridge / PX4:

* PX4 itself varies from run to run (SIH in real time on a shared machine): roll 201-216 ms,
  pitch 203-211, yaw 630-656 (three runs), p 60, q 63-64, r 79-80 (two runs);
* the emulation now: roll 219, pitch 215, yaw 646, p 56, q 60, r 75 (deterministic);
* the emulation before PX4's allocator and gyro filters: roll 189, pitch 188, yaw 494, p 87,
  q 88, r 173.

So yaw steps within 12 % and rate steps within 25 % separate the two (before: yaw −22..−25 %,
rates +37..+120 %; now: within 9 %); roll/pitch attitude steps get 15 %, a sanity bound only
(before was −6..−12 %, inside PX4's own spread).
"""

import asyncio
import math

import pytest

from companion.vehicle import load_vehicle
from sim_bridge.loop_response import (
    mean_rise_by_axis, record_bridge, record_px4, response_difference, sih_params_for, step_metrics)

pytestmark = pytest.mark.px4

RISE_TOL = {"roll": 0.15, "pitch": 0.15, "yaw": 0.12, "p": 0.25, "q": 0.25, "r": 0.25}   # of PX4's


@pytest.fixture(scope="module")
def recordings(px4_sih):
    vehicle = load_vehicle("f450")
    for name, value in sih_params_for(vehicle).items():
        px4_sih.param_set(name, value)
    hover = vehicle.hover_thrust_normalised
    px4 = asyncio.run(record_px4(hover))
    bridge = asyncio.run(record_bridge(hover))
    return px4, bridge


def test_rise_times_per_axis_match_px4(recordings):
    px4, bridge = recordings
    rp, rb = mean_rise_by_axis(step_metrics(px4)), mean_rise_by_axis(step_metrics(bridge))
    report = {k: (round(rp[k] * 1000), round(rb[k] * 1000)) for k in rp}
    for axis, tol in RISE_TOL.items():
        assert abs(rb[axis] / rp[axis] - 1.0) < tol, f"{axis}: rise ms PX4/bridge {report}"


def test_responses_agree_step_by_step(recordings):
    px4, bridge = recordings
    diff = dict(response_difference(px4, bridge))
    for m in step_metrics(bridge):
        # a sanity bound, measured: 0.008-0.02 of the step on attitude, 0.04-0.125 on rates (PX4's
        # gyro noise); the emulation before was 0.015-0.035 and 0.045-0.2
        limit = 0.04 if m.name.split()[0] in ("roll", "pitch", "yaw") else 0.2
        assert diff[m.name] < limit, f"{m.name}: RMS difference {diff[m.name]:.3f} of the step"
    for a, b in zip(step_metrics(px4), step_metrics(bridge)):
        assert math.isfinite(a.rise_s) and math.isfinite(b.rise_s), (a, b)
        # steady error: both track (deg on attitude, rad/s on rates)
        assert abs(b.steady_error) < (0.5 if "deg" in b.name else 0.15), b

"""The bridge's emulated PX4 inner loops against real PX4 v1.15 (SIH, F450 plant).

One PX4 SIH for the module flies sim_bridge.loop_response.STEP_SEQUENCE (attitude steps of
±15° roll/pitch and 30° yaw, body-rate doublets of ±1.5 rad/s roll/pitch and ±1 rad/s yaw, in
OFFBOARD through SET_ATTITUDE_TARGET); ``sim-bridge run --lockstep`` flies the same on the
same plant (configs/vehicle/f450_sih.yaml). Tolerances are from measurement
(docs/bridge.md "inner loops vs PX4"): the emulation's mean rise time per axis is within 2 %
of PX4's for attitude steps and 4-7 % for rate steps, with PX4 itself varying by a few % from
run to run (SIH in real time, sensor noise); the emulation before the PX4 allocation and gyro
filters was 11-25 % off on attitude and 37-120 % on rates.
"""

import asyncio
import math

import pytest

from companion.vehicle import load_vehicle
from sim_bridge.loop_response import (
    mean_rise_by_axis, record_bridge, record_px4, response_difference, sih_params_for, step_metrics)

pytestmark = pytest.mark.px4

ATTITUDE_RISE_TOL = 0.08   # fraction of PX4's mean rise time per axis
RATE_RISE_TOL = 0.20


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
    for axis in ("roll", "pitch", "yaw"):
        assert abs(rb[axis] / rp[axis] - 1.0) < ATTITUDE_RISE_TOL, f"rise ms PX4/bridge {report}"
    for axis in ("p", "q", "r"):
        assert abs(rb[axis] / rp[axis] - 1.0) < RATE_RISE_TOL, f"rise ms PX4/bridge {report}"


def test_responses_agree_step_by_step(recordings):
    px4, bridge = recordings
    diff = dict(response_difference(px4, bridge))
    for m in step_metrics(bridge):
        # measured: 0.01-0.015 of the step on attitude, 0.04-0.08 on rates (PX4's gyro noise)
        limit = 0.03 if m.name.split()[0] in ("roll", "pitch", "yaw") else 0.12
        assert diff[m.name] < limit, f"{m.name}: RMS difference {diff[m.name]:.3f} of the step"
    for a, b in zip(step_metrics(px4), step_metrics(bridge)):
        assert math.isfinite(a.rise_s) and math.isfinite(b.rise_s), (a, b)
        # steady error: both track (deg on attitude, rad/s on rates)
        assert abs(b.steady_error) < (0.5 if "deg" in b.name else 0.15), b

"""What the phases of ``companion fly`` share: MAVLink ids, exit codes, the phase sets, the loop
statistics and small helpers (companion.app.flight puts the phases together).
"""

from __future__ import annotations

import array
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

# MAVLink ids used here: pymavlink's common dialect
MAV_CMD_COMPONENT_ARM_DISARM = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM

MAV_CMD_DO_SET_MODE = mavlink2.MAV_CMD_DO_SET_MODE

MAV_CMD_REQUEST_MESSAGE = mavlink2.MAV_CMD_REQUEST_MESSAGE

MAV_CMD_SET_MESSAGE_INTERVAL = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL

MAV_RESULT_ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED

MAV_RESULT_IN_PROGRESS = mavlink2.MAV_RESULT_IN_PROGRESS
MAV_RESULT_TEMPORARILY_REJECTED = mavlink2.MAV_RESULT_TEMPORARILY_REJECTED

MAV_RESULT_NAMES = {k: v.name.removeprefix("MAV_RESULT_") for k, v in mavlink2.enums["MAV_RESULT"].items()
                    if v.name != "MAV_RESULT_ENUM_END"}

MSG_IDS = {name: getattr(mavlink2, f"MAVLINK_MSG_ID_{name}") for name in
           ("HEARTBEAT", "SYS_STATUS", "ATTITUDE", "LOCAL_POSITION_NED", "HIGHRES_IMU", "BATTERY_STATUS",
            "AUTOPILOT_VERSION", "EXTENDED_SYS_STATE")}

REQUIRED_STREAMS = ("ATTITUDE", "HIGHRES_IMU", "LOCAL_POSITION_NED")

PARAM_INDEX_BY_NAME = -1                   # PARAM_REQUEST_READ param_index: look up by name

#: What a control stream is made from on PX4, and how fast that source updates, from the
#: autopilot's own parameters (v1.15 mavlink streams: ATTITUDE from vehicle_attitude, which
#: EKF2 publishes for every IMU sample; HIGHRES_IMU from sensor_combined, one per IMU sample;
#: LOCAL_POSITION_NED from vehicle_local_position, one per EKF2 prediction). PX4 sends a stream
#: only when its source has updated, so asking for more gets the source's rate.
PX4_STREAM_SOURCES = {
    "ATTITUDE": ("IMU_INTEG_RATE", lambda v: v, "IMU_INTEG_RATE {:g} Hz"),
    "HIGHRES_IMU": ("IMU_INTEG_RATE", lambda v: v, "IMU_INTEG_RATE {:g} Hz"),
    "LOCAL_POSITION_NED": ("EKF2_PREDICT_US", lambda v: 1e6 / v if v > 0 else math.inf,
                           "EKF2_PREDICT_US {:g} us"),
}

MAV_TYPE_ONBOARD_CONTROLLER = mavlink2.MAV_TYPE_ONBOARD_CONTROLLER

MAV_AUTOPILOT_INVALID = mavlink2.MAV_AUTOPILOT_INVALID

MAV_STATE_ACTIVE = mavlink2.MAV_STATE_ACTIVE

# Exit codes of `companion fly`
EXIT_OK = 0

EXIT_INTERNAL = 1

EXIT_ENDED_BY_TAKEOVER_OR_SAFETY = 3

EXIT_REFUSED = 4   # no autopilot, a refusal (mode, arming, output mode), streams missing

# What the AUTOPILOT_VERSION of the HIL bridge carries so we can tell it from stock PX4.
BRIDGE_MARKERS = (b"simbrdg", b"sim-bri", b"simbrid")

COMMANDING = {"PRESTREAM", "OFFBOARD_REQ", "ARMING", "WAIT_PILOT", "TAKEOFF", "FLY", "LAND", "LANDED"}

FLYING = {"TAKEOFF", "FLY", "LAND"}

#: the pre-stream may be this much shorter than loop.prestream_s [s] (see _ground_step)
PRESTREAM_SLACK_S = 0.05
#: the pre-stream goes on while the link's vehicle clock runs off the local one by more than
#: this (a link's clock_rate_error: PX4's uXRCE-DDS stamps slew 0.33 while its time sync
#: converges again after a reset; DDS delivery jitter over the 1-s window stays far below) ...
CLOCK_RATE_TOLERANCE = 0.1
#: ... for at most this long (vehicle time after the pre-stream's end), then the stream checks
#: judge what there is [s]
CLOCK_SETTLE_MAX_S = 15.0

#: the anchor's ground height is the mean measured height over this last stretch before the
#: take-off [s]: not the complementary-filtered height, which follows the measured velocity,
#: and PX4 SIH's EKF has shown +0.1-0.2 m/s of vertical velocity on the ground after a landing
#: while its height went the other way (the filtered ground came 13 cm below the vehicle)
ANCHOR_HEIGHT_WINDOW_S = 0.5

#: a measured heading step beyond the gyro's turn by more than this in one sample [deg] is an
#: estimator reset (MC_YAWRATE_MAX 200 deg/s turns 0.8 deg in a 4 ms sample)
HEADING_RESET_DEG = 3.0

#: gain [1/s] of the complementary filter on the height used for the ground height and the
#: touchdown (companion.estimation.position_filter; the NDI-FTSMC's own default)
HEIGHT_FILTER_GAIN_1_S = 2.0
#: LAND's reference: land_speed down to this far below the take-off height [m], then on down
#: at LAND_CREEP_M_S [m/s] until the touchdown is seen (flight_airborne._land_reference)
LAND_BELOW_M = 0.3
LAND_CREEP_M_S = 0.2
#: the touchdown needs the ground to hold the vehicle: at rest, the reference this far below [m]
GROUND_HOLD_M = 0.2

class FlightRefused(Exception):
    """The vehicle cannot or will not fly this: exit 4 with the message."""

class StreamingQuantiles:
    """Percentiles of a flight-long series in fixed memory: a histogram of ``bin_width`` bins
    (1 µs up to 0.1 s; beyond lands in the last bin, the exact maximum is kept). The lists it
    replaces grew by 3 × 250 floats a second (≈ 86 MB an hour of flight; found by the soak)."""

    def __init__(self, bin_width: float = 1.0, bins: int = 100_000):
        self.bin_width = float(bin_width)
        self.hist = array.array("I", bytes(4 * bins))
        self.n = 0
        self.max = -math.inf

    def append(self, v: float) -> None:
        if not math.isfinite(v):
            return
        k = int(v / self.bin_width)
        last = len(self.hist) - 1
        self.hist[0 if k < 0 else (k if k < last else last)] += 1
        self.n += 1
        if v > self.max:
            self.max = v

    def __len__(self) -> int:
        return self.n

    def percentile(self, q: float) -> float:
        if not self.n:
            return math.nan
        cum = np.cumsum(np.frombuffer(self.hist, dtype=np.uint32), dtype=np.int64)
        k = int(np.searchsorted(cum, max(1.0, q / 100.0 * self.n)))
        return min((k + 0.5) * self.bin_width, self.max)


class RecentIntervals:
    """The last ``keep`` loop intervals (for the live status) and the mean of all of them."""

    def __init__(self, keep: int = 250):
        self.recent: deque = deque(maxlen=keep)
        self.n = 0
        self.total = 0.0

    def append(self, v: float) -> None:
        self.recent.append(v)
        self.n += 1
        self.total += v

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, sl):
        return list(self.recent)[sl]


@dataclass
class LoopStats:
    cycles: int = 0
    commanded: int = 0
    misses: int = 0                 # cycles that started later than one period after the previous
    timeouts: int = 0               # watchdog wake-ups without new attitude
    stale_ticks: int = 0            # timer ticks in flight without a new instant (skipped)
    grace_cycles: int = 0           # cycles run without the IMU/position of their instant
    cycle_us: StreamingQuantiles = field(default_factory=StreamingQuantiles)
    latency_us: StreamingQuantiles = field(default_factory=StreamingQuantiles)
    intervals_s: RecentIntervals = field(default_factory=RecentIntervals)

    def summary(self) -> dict[str, Any]:
        iv = self.intervals_s
        return {
            "cycles": self.cycles, "commanded_cycles": self.commanded, "deadline_misses": self.misses,
            "watchdog_timeouts": self.timeouts, "grace_cycles": self.grace_cycles,
            "timer_stale_ticks": self.stale_ticks,
            "cycle_us_median": self.cycle_us.percentile(50), "cycle_us_p99": self.cycle_us.percentile(99),
            "latency_us_median": self.latency_us.percentile(50), "latency_us_p99": self.latency_us.percentile(99),
            "loop_rate_hz": float(iv.n / iv.total) if iv.n and iv.total > 0 else math.nan,
        }


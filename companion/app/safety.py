"""In-flight safety checks: pure and synchronous, one call per control cycle.

A trip returns the reason; the flight shell then sends the safe action (PX4 hold or land)
and stops commanding. The checks, in order: stale inputs (age since the freshest sample of
attitude, IMU or position arrived, in local monotonic time, so it also works in lockstep,
where vehicle time stops with the link), non-finite measurement, non-finite command, tilt
beyond the limit, the vehicle outside the geofence box, the observer on its fallback for
longer than allowed.
"""

from __future__ import annotations

import math

from ..frames import tilt_rad
from ..messages import ControlOutput, Measurement
from .setpoints import setpoint_is_finite

_isfinite = math.isfinite


class SafetyMonitor:
    def __init__(self, safety_cfg: dict):
        self.max_age_s = safety_cfg["input_max_age_s"]
        self.max_tilt_rad = math.radians(safety_cfg["max_tilt_deg"])
        self.box_min = safety_cfg["geofence"]["min_ned_m"]
        self.box_max = safety_cfg["geofence"]["max_ned_m"]
        self.unhealthy_max_s = safety_cfg["observer_unhealthy_max_s"]
        #: the geofence box is relative to this point (the take-off point, ground at 0)
        self.origin_ned_m = (0.0, 0.0, 0.0)
        self._unhealthy_since: float | None = None
        self.trips: dict[str, int] = {}

    def reset(self) -> None:
        self._unhealthy_since = None

    def set_origin(self, north_m: float, east_m: float, down_m: float) -> None:
        """Put the geofence box's origin at the take-off point (the EKF origin of a real
        vehicle is wherever it started, its ground not at z = 0)."""
        self.origin_ned_m = (float(north_m), float(east_m), float(down_m))

    def check_inputs(self, input_age_s: float, which: str) -> str | None:
        if input_age_s > self.max_age_s:
            return f"stale input: {which} is {input_age_s * 1e3:.1f} ms old (limit {self.max_age_s * 1e3:.0f} ms)"
        return None

    def check_measurement(self, meas: Measurement) -> str | None:
        e = meas.euler_rad
        if not all(map(_isfinite, (*e, *meas.gyro_frd_rad_s, *meas.pos_ned_m, *meas.vel_ned_m_s))):
            return "non-finite measurement"
        tilt = tilt_rad(e[0], e[1])         # finite here
        if tilt > self.max_tilt_rad:
            return f"tilt {math.degrees(tilt):.1f} deg beyond the limit {math.degrees(self.max_tilt_rad):.0f} deg"
        pos, origin, lo, hi = meas.pos_ned_m, self.origin_ned_m, self.box_min, self.box_max
        for i in (0, 1, 2):
            v = pos[i] - origin[i]
            if v < lo[i] or v > hi[i]:
                return (f"geofence: {'NED'[i]} = {v:.2f} m from the take-off point, outside "
                        f"[{lo[i]:g}, {hi[i]:g}] m")
        return None

    def check_output(self, out: ControlOutput, t_s: float, check_observer: bool = True,
                     observer_reason: str = "") -> str | None:
        """``check_observer`` False at touchdown: ground contact is outside the free-flight
        model the observer runs on, so its health flag there says nothing about the flight.
        ``observer_reason``: why the observer's health monitor tripped, for the message."""
        if not setpoint_is_finite(out.setpoint):
            return "non-finite command"
        healthy = observer_healthy(out) or not check_observer
        if healthy:
            self._unhealthy_since = None
        else:
            if self._unhealthy_since is None:
                self._unhealthy_since = t_s
            if t_s - self._unhealthy_since >= self.unhealthy_max_s:
                return (f"observer unhealthy for {t_s - self._unhealthy_since:.2f} s "
                        f"(limit {self.unhealthy_max_s:g} s)" + (f": {observer_reason}" if observer_reason else ""))
        return None

    def count(self, reason: str) -> None:
        key = reason.split(":")[0].split(" ")[0]
        self.trips[key] = self.trips.get(key, 0) + 1


def _healthy_signal(signals):
    """``signals.get("healthy")``, None without signals; CycleSignals answers it without making
    its dict."""
    return None if signals is None else signals.get("healthy")


def observer_healthy(out: ControlOutput) -> bool:
    if out.estimate is not None and not out.estimate.healthy:
        return False
    h = _healthy_signal(out.signals)
    if h is not None and not (h >= 0.5):   # NaN counts as unhealthy
        return False
    return True

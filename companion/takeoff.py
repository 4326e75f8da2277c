"""The take-off phase: climb straight up to the trajectory's first point, settle, then start
the trajectory's clock (as PX4 flies a mission: take off, then the mission).

Used by the in-process runner (sim_bridge.runner, ``takeoff=``) and by ``companion fly``
(phase TAKEOFF) alike, so both take off the same way. Pure numerics: no MAVLink, no I/O.

    to = Takeoff(target, ground_down_m, t0_s, TakeoffSettings())
    each cycle:  done = to.update(meas);  ref = trajectory(t − to.trajectory_start_s) if done
                                                 else to.reference(meas.t_s)

The reference: a minimum-jerk vertical climb from the ground below ``target`` to ``target``
(the trajectory's first point, lifted ``height_m`` above the ground by the caller's anchor)
over ``climb_time_s``, then a hold there at rest with the trajectory's first yaw. The
trajectory starts at the first instant, after the climb, at which the vehicle has been
settled for ``settle_hold_s``: its low-passed measured position within ``settle_radius_m`` of
the target and its low-passed measured speed below ``settle_speed_m_s``. The low pass
(``filter_time_s``) is there for the paper's z noise (σ 0.14 m: 9 mm after a 0.5 s filter
at 250 Hz). If the vehicle has not settled ``timeout_s`` after the climb, the trajectory
starts anyway and ``timed_out`` says so (a take-off phase must end).

Also measured here, from what the flight stack sees (the runner scores the true state from
its log with :func:`companion.analysis.metrics.takeoff_report`): the lift-off (climbed
``LIFTOFF_M`` by the integral of the measured vertical speed, noise-proof), the overshoot
above the target (filtered height) and the peak tilt (measured attitude).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import asdict, dataclass

from .frames import tilt_rad
from .messages import Measurement, TrajectoryPoint
from .trajectories import takeoff_climb

#: climbed this far (integral of the measured vertical speed) = lifted off
LIFTOFF_M = 0.05


@dataclass(frozen=True)
class TakeoffSettings:
    height_m: float = 1.0            # the trajectory is flown this much above the ground
    climb_time_s: float = 3.0        # minimum-jerk climb (peak 0.625 m/s for 1 m)
    settle_radius_m: float = 0.15    # low-passed position within this of the target (3-D)
    settle_speed_m_s: float = 0.2    # low-passed speed below this
    settle_hold_s: float = 1.0       # ... continuously for this long
    timeout_s: float = 15.0          # after the climb: start the trajectory anyway
    filter_time_s: float = 0.5       # low pass of the measured position and velocity

    def __post_init__(self):
        for k, v in asdict(self).items():
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"takeoff {k} must be finite and >= 0, got {v!r}")
        if self.climb_time_s <= 0.0:
            raise ValueError(f"takeoff climb_time_s must be > 0, got {self.climb_time_s!r}")

    def as_dict(self) -> dict:
        return asdict(self)


class Takeoff:
    """One take-off, from ``t0_s`` (vehicle time) on the ground at ``ground_down_m`` below
    ``target`` (NED; its velocity and acceleration are ignored: the hold is at rest)."""

    def __init__(self, target: TrajectoryPoint, ground_down_m: float, t0_s: float,
                 settings: TakeoffSettings | None = None):
        self.s = settings or TakeoffSettings()
        self._first = target
        self.target = target.pos_ned_m
        self.yaw_rad = target.yaw_rad
        self.ground_down_m = float(ground_down_m)
        self.t0_s = float(t0_s)
        self.done = False
        self.timed_out = False
        #: vehicle time at which the trajectory's clock starts (None until done)
        self.trajectory_start_s: float | None = None
        self.liftoff_s: float | None = None         # since t0
        self.overshoot_m = 0.0                      # filtered height above the target, max
        self.peak_tilt_deg = 0.0                    # measured, until the trajectory starts
        self._pf: list[float] | None = None
        self._vf: list[float] | None = None
        self._t_last: float | None = None
        self._climb_m = 0.0
        self._inside_since: float | None = None

    # ------------------------------------------------------------------------------
    def reference(self, t_s: float) -> TrajectoryPoint:
        """The take-off reference at vehicle time ``t_s`` (its t_s: time since the start of
        the take-off minus the climb time, negative during the climb)."""
        tau = t_s - self.t0_s
        return takeoff_climb(self._first, self.ground_down_m, self.s.climb_time_s, tau, tau - self.s.climb_time_s)

    def shift_heading(self, step_rad: float) -> None:
        """An estimator heading reset during the take-off: the hold's heading moves with the
        estimate, as the trajectory's anchor does (companion fly, heading_reset), so neither
        the climb nor the trajectory's start yaws the vehicle back by the reset."""
        f = self._first
        self._first = dataclasses.replace(f, yaw_rad=math.remainder(f.yaw_rad + step_rad, 2.0 * math.pi))
        self.yaw_rad = self._first.yaw_rad

    def update(self, meas: Measurement) -> bool:
        """Feed one measurement; True once the trajectory may start (from this instant on)."""
        if self.done:
            return True
        t = meas.t_s
        p, v = meas.pos_ned_m, meas.vel_ned_m_s
        finite = all(math.isfinite(x) for x in (*p, *v, t))
        if finite:
            if self._pf is None:
                self._pf, self._vf = list(p), list(v)
                dt = 0.0
            else:
                dt = max(0.0, t - self._t_last)
                a = dt / (dt + self.s.filter_time_s) if self.s.filter_time_s > 0.0 else 1.0
                for i in range(3):
                    self._pf[i] += a * (p[i] - self._pf[i])
                    self._vf[i] += a * (v[i] - self._vf[i])
            self._t_last = t
            self._climb_m -= v[2] * dt
            if self.liftoff_s is None and self._climb_m > LIFTOFF_M:
                self.liftoff_s = t - self.t0_s
            self.overshoot_m = max(self.overshoot_m, self.target[2] - self._pf[2])
        tilt = tilt_rad(meas.euler_rad[0], meas.euler_rad[1])
        if math.isfinite(tilt):
            self.peak_tilt_deg = max(self.peak_tilt_deg, math.degrees(tilt))
        tau = t - self.t0_s
        if tau < self.s.climb_time_s:
            return False
        if finite:
            pf, vf = self._pf, self._vf
            dist = math.dist(pf, self.target)
            speed = math.sqrt(vf[0] ** 2 + vf[1] ** 2 + vf[2] ** 2)
            inside = dist <= self.s.settle_radius_m and speed <= self.s.settle_speed_m_s
        else:
            inside = False
        if inside:
            if self._inside_since is None:
                self._inside_since = t
        else:
            self._inside_since = None
        settled = self._inside_since is not None and t - self._inside_since >= self.s.settle_hold_s - 1e-9
        if settled or tau >= self.s.climb_time_s + self.s.timeout_s:
            self.done = True
            self.timed_out = not settled
            self.trajectory_start_s = t
        return self.done

    def report(self) -> dict:
        """What the flight stack saw of the take-off (measured, not true)."""
        return {"trajectory_start_s": None if self.trajectory_start_s is None else self.trajectory_start_s - self.t0_s,
                "timed_out": self.timed_out, "liftoff_s": self.liftoff_s,
                "overshoot_m": self.overshoot_m, "peak_tilt_deg": self.peak_tilt_deg}

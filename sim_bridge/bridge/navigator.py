"""What PX4's navigator and auto flight tasks make of Takeoff, Land, Return and a reposition:
the references the emulated position controller tracks. Pure functions and small state
machines on the vehicle clock, no I/O; ``EmulatedPx4`` (autopilot.py) calls them per control
period.

Read from PX4 v1.15 (and checked against PX4 SIH with the F450 settings, see docs/bridge.md):

* Land speed (FlightTaskAuto ``_getLandSpeed``): MPC_LAND_SPEED below MPC_LAND_ALT2,
  MPC_Z_VEL_MAX_DN above MPC_LAND_ALT1, linear in between (``math::gradual``).
* Takeoff (mc_pos_control ``TakeoffHandling``): after arming the motors spool up for
  MPC_SPOOLUP_TIME; then the upward velocity limit ramps over MPC_TKO_RAMP_T from
  −g / MPC_Z_VEL_P_ACC (the thrust starts from zero) to MPC_TKO_SPEED. The navigator calls
  the takeoff done within NAV_MC_ALT_RAD of the target altitude and goes to Hold there.
* Return altitude (rtl.cpp ``calculate_return_alt_from_cone_half_angle``): home +
  RTL_RETURN_ALT; within RTL_MIN_DIST of home capped by the cone (distance / tan(RTL_CONE_ANG)),
  never below home + 2 NAV_ACC_RAD outside NAV_ACC_RAD, home + 2·distance inside it, and never
  below the current altitude. The vehicle then flies home at that altitude, descends to
  min(home + RTL_DESCEND_ALT, return altitude), waits RTL_LAND_DELAY and lands.
* Reposition (DO_REPOSITION): Hold at the new position; speed param1 (> 0) or MPC_XY_CRUISE.

PX4 shapes every auto move with a jerk-limited trajectory (MPC_JERK_AUTO, MPC_ACC_HOR,
MPC_ACC_UP_MAX / MPC_ACC_DOWN_MAX); :class:`SmoothAxis` is a simpler jerk- and
acceleration-limited reference that stops on the target, not PX4's generator: same limits,
close but not identical transients.
"""

from __future__ import annotations

import math

G_M_S2 = 9.80665
#: horizontal braking at this fraction of MPC_ACC_HOR: PX4's trajectory slows down for a
#: waypoint earlier than its acceleration limit alone would. Fitted to PX4 v1.15 flying this
#: F450 through ``sim-bridge hil`` (the differential test): a 15 m reposition in 7.1 s peaking
#: at MPC_XY_CRUISE (5.0 m/s); the emulation 6.7 s, 4.7 m/s (0.2, fitted to PX4 SIH's plant
#: before: 7.8 s, 3.9 m/s; docs/bridge.md)
XY_BRAKE_FRACTION = 0.35
FINAL_APPROACH_S = 0.5


def gradual(x: float, x0: float, x1: float, y0: float, y1: float) -> float:
    """PX4's math::gradual: y0 below x0, y1 above x1, linear in between."""
    if x <= x0:
        return y0
    if x >= x1:
        return y1
    return y0 + (x - x0) / (x1 - x0) * (y1 - y0)


def land_speed_m_s(height_m: float, p) -> float:
    """PX4's descent speed in Land (and RTL's last leg) at ``height_m`` above home."""
    return gradual(height_m, p["MPC_LAND_ALT2"], p["MPC_LAND_ALT1"], p["MPC_LAND_SPEED"], p["MPC_Z_VEL_MAX_DN"])


def takeoff_up_speed_limit_m_s(since_ramp_start_s: float, p) -> float:
    """PX4's TakeoffHandling ramp: the upward velocity limit ``since_ramp_start_s`` after the
    ramp began (negative: the controller is still bringing the thrust up from zero)."""
    v_init = -G_M_S2 / max(p["MPC_Z_VEL_P_ACC"], 0.01)
    v_tko = p["MPC_TKO_SPEED"]
    t_ramp = p["MPC_TKO_RAMP_T"]
    if t_ramp <= 0.0 or since_ramp_start_s >= t_ramp:
        return v_tko
    if since_ramp_start_s <= 0.0:
        return v_init
    return v_init + since_ramp_start_s / t_ramp * (v_tko - v_init)


def rtl_return_alt_m(dist_to_home_m: float, alt_m: float, p) -> float:
    """PX4 v1.15's return altitude above home for a multicopter ``dist_to_home_m`` from home
    at ``alt_m`` above it."""
    acc_rad = p["NAV_ACC_RAD"]
    ret = p["RTL_RETURN_ALT"]
    cone_deg = p["RTL_CONE_ANG"]
    if cone_deg > 0:
        if dist_to_home_m <= acc_rad:
            ret = 2.0 * dist_to_home_m
        else:
            if dist_to_home_m <= p["RTL_MIN_DIST"]:
                half = math.radians(min(max(float(cone_deg), 1.0), 89.0))
                ret = min(dist_to_home_m / math.tan(half), ret)
            ret = max(ret, 2.0 * acc_rad)
    return max(ret, alt_m)


class SmoothAxis:
    """A 1-D reference that moves to a target with limited speed, acceleration and jerk and
    stops on it (braking at ``brake_fraction`` of the acceleration limit, which leaves room
    for the jerk limit): the shape of PX4's auto trajectories, not their generator."""

    def __init__(self, pos: float, vel: float = 0.0):
        self.pos = pos
        self.vel = vel
        self.acc = 0.0

    def reset(self, pos: float, vel: float = 0.0) -> None:
        self.pos, self.vel, self.acc = pos, vel, 0.0

    def step(self, target: float, v_max: float, a_max: float, j_max: float, dt: float,
             brake_fraction: float = 0.5) -> tuple[float, float]:
        """Advance ``dt`` toward ``target``; returns (position, velocity)."""
        d = target - self.pos
        if abs(d) < 1e-3 and abs(self.vel) < 1e-2:
            self.pos, self.vel, self.acc = target, 0.0, 0.0
            return self.pos, self.vel
        sgn = 1.0 if d > 0 else -1.0
        # the braking curve √(2·a·d), ending in a linear approach (d / FINAL_APPROACH_S) whose
        # deceleration stays within a_max, so the jerk-limited axis stops on the target
        # (less the distance covered while the jerk limit builds the braking up: a_b / j at |v|)
        a_b = brake_fraction * a_max
        d_eff = max(abs(d) - abs(self.vel) * a_b / j_max, 0.0)
        v_des = sgn * min(v_max, math.sqrt(2.0 * a_b * d_eff), abs(d) / FINAL_APPROACH_S)
        acc_des = (v_des - self.vel) / dt
        acc_des = max(-a_max, min(a_max, acc_des))
        dj = j_max * dt
        self.acc = max(self.acc - dj, min(self.acc + dj, acc_des))
        # never overshoot the wanted speed because of the jerk limit's memory (and never change
        # speed faster than a_max doing so)
        new_v = self.vel + self.acc * dt
        if (self.acc > 0 and new_v > v_des) or (self.acc < 0 and new_v < v_des):
            dv_max = a_max * dt
            new_v = min(max(v_des, self.vel - dv_max), self.vel + dv_max)
            self.acc = (new_v - self.vel) / dt
        self.vel = new_v
        step = self.vel * dt
        if (sgn > 0 and self.pos + step >= target) or (sgn < 0 and self.pos + step <= target):
            # arriving (from a crawl: the braking curve runs at a fraction of a_max): stop on it
            self.pos, self.vel, self.acc = target, 0.0, 0.0
            return self.pos, self.vel
        self.pos += step
        return self.pos, self.vel

"""PX4's own position controller as a baseline: trajectory → SET_POSITION_TARGET_LOCAL_NED.

PX4 flies a SET_POSITION_TARGET_LOCAL_NED in OFFBOARD with its stock cascade (mc_pos_control:
position P → velocity PID → thrust/attitude, then its attitude and rate loops), with the
message's velocity and acceleration as feed-forward. type_mask bits (MAVLink
POSITION_TARGET_TYPEMASK, PX4 v1.15 mavlink_receiver): 1/2/4 ignore x/y/z, 8/16/32 ignore
vx/vy/vz, 64/128/256 ignore ax/ay/az, 512 force (PX4 refuses it), 1024 ignore yaw, 2048
ignore yaw rate; a field not ignored is used per axis (PX4 puts NaN in the ignored ones).
Here: position, velocity, acceleration and yaw, yaw rate ignored (:data:`MASK_PVA_YAW`).

The reference is anchored at the take-off point: PX4's local origin is where its EKF started,
not the trajectory's first point, so ``anchor`` (the local position at arming) replaces the
reference's first point. Used by ``sim_bridge/px4_position_flight.py`` (``sim-bridge px4-session
--flight px4-position``, ``benchmarks/px4_position_baseline.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from ..messages import TrajectoryPoint

Vec3 = tuple[float, float, float]

IGNORE_YAW_RATE = mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
MASK_PVA_YAW = IGNORE_YAW_RATE
#: position and yaw only (no feed-forward): to see what the feed-forward is worth
MASK_P_YAW = (IGNORE_YAW_RATE | mavlink2.POSITION_TARGET_TYPEMASK_VX_IGNORE | mavlink2.POSITION_TARGET_TYPEMASK_VY_IGNORE
              | mavlink2.POSITION_TARGET_TYPEMASK_VZ_IGNORE | mavlink2.POSITION_TARGET_TYPEMASK_AX_IGNORE
              | mavlink2.POSITION_TARGET_TYPEMASK_AY_IGNORE | mavlink2.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
MAV_FRAME_LOCAL_NED = mavlink2.MAV_FRAME_LOCAL_NED


@dataclass(frozen=True)
class PositionTarget:
    """A PX4 position setpoint in the local NED frame (m, m/s, m/s², rad)."""
    pos_ned_m: Vec3
    vel_ned_m_s: Vec3
    acc_ned_m_s2: Vec3
    yaw_rad: float


def anchored(ref: TrajectoryPoint, ref0: TrajectoryPoint, anchor_ned_m: Vec3) -> PositionTarget:
    """The reference moved so that its first point ``ref0`` lies at ``anchor_ned_m``."""
    p = tuple(ref.pos_ned_m[i] - ref0.pos_ned_m[i] + anchor_ned_m[i] for i in range(3))
    return PositionTarget(p, tuple(ref.vel_ned_m_s), tuple(ref.acc_ned_m_s2), ref.yaw_rad)  # type: ignore[arg-type]


def encode_position_target(mav, pt: PositionTarget, time_boot_ms: int, target_system: int, target_component: int,
                           type_mask: int = MASK_PVA_YAW):
    """SET_POSITION_TARGET_LOCAL_NED for ``pt``; ValueError for a non-finite number (never
    send PX4 a NaN it would read as "ignore this axis")."""
    vals = (*pt.pos_ned_m, *pt.vel_ned_m_s, *pt.acc_ned_m_s2, pt.yaw_rad)
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"position target has a non-finite value: {pt!r}")
    return mav.set_position_target_local_ned_encode(
        time_boot_ms & 0xFFFFFFFF, target_system, target_component, MAV_FRAME_LOCAL_NED, type_mask,
        *pt.pos_ned_m, *pt.vel_ned_m_s, *pt.acc_ned_m_s2, pt.yaw_rad, 0.0)

"""Controller setpoints → MAVLink messages, with PX4's type_mask semantics (spec, Offboard).

SET_ATTITUDE_TARGET type_mask bits: 1/2/4 ignore body roll/pitch/yaw rate, 32 thrust_body
set, 64 ignore thrust, 128 ignore attitude. Attitude mode: attitude used, roll/pitch rates
ignored, yaw rate used as feed-forward (ignored when zero, as MAVSDK's set_attitude).
Body-rate mode: attitude ignored, all three rates used. Actuators: SET_ACTUATOR_CONTROL_TARGET
group 0 = (roll, pitch, yaw torque −1..1, thrust 0..1, 0, 0, 0, 0).
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink2

from ..link import pack_set_attitude_target
from ..messages import ActuatorTarget, AttitudeTarget, RatesTarget, Setpoint

IGNORE_ROLL_RATE = mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
IGNORE_PITCH_RATE = mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
IGNORE_YAW_RATE = mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
THRUST_BODY_SET = 32      # ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET: newer than pymavlink's common dialect
IGNORE_THRUST = mavlink2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
IGNORE_ATTITUDE = mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE

MASK_ATTITUDE = IGNORE_ROLL_RATE | IGNORE_PITCH_RATE | IGNORE_YAW_RATE
MASK_ATTITUDE_YAW_FF = IGNORE_ROLL_RATE | IGNORE_PITCH_RATE
MASK_RATES = IGNORE_ATTITUDE
IDENTITY_Q = (1.0, 0.0, 0.0, 0.0)


def setpoint_is_finite(sp: Setpoint) -> bool:
    if isinstance(sp, AttitudeTarget):
        vals = (*sp.q, sp.thrust_norm, sp.yaw_rate_ff_rad_s)
    elif isinstance(sp, RatesTarget):
        vals = (*sp.rates_frd_rad_s, sp.thrust_norm)
    elif isinstance(sp, ActuatorTarget):
        vals = (*sp.torque_norm, sp.thrust_norm)
    else:
        return False
    for v in vals:        # (a loop: the generator's all() cost as much again, once per cycle)
        if not (isinstance(v, (int, float)) and math.isfinite(v)):
            return False
    return True


def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def encode_setpoint(mav, sp: Setpoint, time_boot_ms: int, target_system: int, target_component: int):
    """The MAVLink message for ``sp`` (thrust clipped to 0..1, torques to −1..1)."""
    if isinstance(sp, AttitudeTarget):
        mask = MASK_ATTITUDE_YAW_FF if sp.yaw_rate_ff_rad_s != 0.0 else MASK_ATTITUDE
        return mav.set_attitude_target_encode(time_boot_ms & 0xFFFFFFFF, target_system, target_component, mask,
                                              sp.q, 0.0, 0.0, sp.yaw_rate_ff_rad_s,
                                              _clip(sp.thrust_norm, 0.0, 1.0))
    if isinstance(sp, RatesTarget):
        p, q, r = sp.rates_frd_rad_s
        return mav.set_attitude_target_encode(time_boot_ms & 0xFFFFFFFF, target_system, target_component,
                                              MASK_RATES, IDENTITY_Q, p, q, r, _clip(sp.thrust_norm, 0.0, 1.0))
    if isinstance(sp, ActuatorTarget):
        tx, ty, tz = sp.torque_norm
        controls = (_clip(tx, -1.0, 1.0), _clip(ty, -1.0, 1.0), _clip(tz, -1.0, 1.0),
                    _clip(sp.thrust_norm, 0.0, 1.0), 0.0, 0.0, 0.0, 0.0)
        return mav.set_actuator_control_target_encode(time_boot_ms * 1000, 0, target_system, target_component,
                                                      controls)
    raise TypeError(f"not a setpoint: {sp!r}")


def _attitude_target_args(sp: Setpoint, time_boot_ms: int, target_system: int, target_component: int):
    """SET_ATTITUDE_TARGET's fields for ``sp`` as :func:`encode_setpoint` sets them; None if
    ``sp`` is not an attitude or rates setpoint."""
    if isinstance(sp, AttitudeTarget):
        yr = sp.yaw_rate_ff_rad_s
        return (time_boot_ms & 0xFFFFFFFF, target_system, target_component,
                MASK_ATTITUDE_YAW_FF if yr != 0.0 else MASK_ATTITUDE, sp.q, 0.0, 0.0, yr,
                _clip(sp.thrust_norm, 0.0, 1.0))
    if isinstance(sp, RatesTarget):
        p, q, r = sp.rates_frd_rad_s
        return (time_boot_ms & 0xFFFFFFFF, target_system, target_component, MASK_RATES, IDENTITY_Q, p, q, r,
                _clip(sp.thrust_norm, 0.0, 1.0))
    return None


def pack_setpoint(mav, sp: Setpoint, time_boot_ms: int, target_system: int, target_component: int) -> bytes:
    """The frame ``encode_setpoint(mav, sp, ...).pack(mav)`` gives, to the byte: for attitude and
    rates setpoints packed without pymavlink's message object (link.pack_set_attitude_target)."""
    args = _attitude_target_args(sp, time_boot_ms, target_system, target_component)
    if args is None:
        return encode_setpoint(mav, sp, time_boot_ms, target_system, target_component).pack(mav)
    return pack_set_attitude_target(mav, *args)


def send_setpoint(link, sp: Setpoint, time_boot_ms: int, target_system: int, target_component: int) -> None:
    """Send ``sp`` on ``link``: the frame of :func:`encode_setpoint`, to the byte; attitude and
    rates setpoints (the control loop's hot path) without pymavlink's message object
    (MavlinkLink.send_set_attitude_target), actuator setpoints through pymavlink."""
    args = _attitude_target_args(sp, time_boot_ms, target_system, target_component)
    if args is None:
        link.send(encode_setpoint(link.mav, sp, time_boot_ms, target_system, target_component))
    else:
        link.send_set_attitude_target(*args)


def idle_setpoint(mode: str, yaw_rad: float = 0.0) -> Setpoint:
    """Zero thrust, level (keeping yaw): what we stream on the ground before and after a flight."""
    if mode == "attitude":
        return AttitudeTarget((math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)), 0.0)
    if mode == "rates":
        return RatesTarget((0.0, 0.0, 0.0), 0.0)
    return ActuatorTarget((0.0, 0.0, 0.0), 0.0)


def setpoint_fields(sp: Setpoint) -> dict[str, float]:
    """Flat fields of a setpoint for the signal log (same columns for every mode, NaN if n/a)."""
    nan = math.nan
    out = {"sp_qw": nan, "sp_qx": nan, "sp_qy": nan, "sp_qz": nan, "sp_p": nan, "sp_q": nan, "sp_r": nan,
           "sp_tau_x": nan, "sp_tau_y": nan, "sp_tau_z": nan, "sp_thrust": nan}
    if isinstance(sp, AttitudeTarget):
        out.update(sp_qw=sp.q[0], sp_qx=sp.q[1], sp_qy=sp.q[2], sp_qz=sp.q[3], sp_r=sp.yaw_rate_ff_rad_s,
                   sp_thrust=sp.thrust_norm)
    elif isinstance(sp, RatesTarget):
        out.update(sp_p=sp.rates_frd_rad_s[0], sp_q=sp.rates_frd_rad_s[1], sp_r=sp.rates_frd_rad_s[2],
                   sp_thrust=sp.thrust_norm)
    elif isinstance(sp, ActuatorTarget):
        out.update(sp_tau_x=sp.torque_norm[0], sp_tau_y=sp.torque_norm[1], sp_tau_z=sp.torque_norm[2],
                   sp_thrust=sp.thrust_norm)
    return out

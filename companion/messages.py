"""Typed messages between the pure cores (as PX4's uORB topics): SI units, NED/FRD frames.

Plant → sensors → :class:`Measurement` → observer → :class:`StateEstimate` → controller →
one of the setpoints (:class:`AttitudeTarget`, :class:`RatesTarget`,
:class:`ActuatorTarget`) → PX4 (real or emulated) → motors.

Vectors are plain tuples of floats so the messages are cheap to build in a 1 kHz loop.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Union

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@dataclass(frozen=True)
class VehicleState:
    """The true state of the simulated vehicle (never seen by the companion)."""

    t_s: float
    pos_ned_m: Vec3
    vel_ned_m_s: Vec3
    euler_rad: Vec3          # (φ, θ, ψ), ZYX
    rates_frd_rad_s: Vec3    # (p, q, r)
    rotor_speeds_rad_s: tuple[float, float, float, float]
    on_ground: bool = False


@dataclass(frozen=True)
class Measurement:
    """What the companion gets from the autopilot: attitude, gyro, position/velocity.

    ``accel_frd_m_s2`` is the specific force (accelerometer), may be absent.
    """

    t_s: float
    euler_rad: Vec3
    gyro_frd_rad_s: Vec3
    pos_ned_m: Vec3
    vel_ned_m_s: Vec3
    accel_frd_m_s2: Vec3 | None = None
    quat: Quat | None = None


def elapsed_s(t_s: float, t0_s: float) -> float:
    """t_s − t0_s rounded to the microsecond. Vehicle timestamps are whole µs
    (HIGHRES_IMU.time_usec) or ms, so this is the exact interval; the plain float
    difference depends in its last bits on how long after boot the two instants lie, and
    that would make the same flight differ, bit for bit, with its start time."""
    d = t_s - t0_s
    return round(d * 1e6) * 1e-6 if d == d and abs(d) < 1e9 else d


def stamp_ms(t_vehicle_s: float) -> int:
    """The time_boot_ms a setpoint carries for the instant it answers: rounded, because the
    float of a whole ms (time_boot_ms · 1e-3) times 1000 truncates to the ms below for
    thousands of values (1.001 s → 1000), and a lockstep bridge takes a setpoint stamped
    before its latest instant as a repeat, without a step."""
    return int(round(t_vehicle_s * 1000.0))


@dataclass(frozen=True)
class StateEstimate:
    """The controller's belief: the observer's attitude and body-rate estimate plus position."""

    t_s: float
    pos_ned_m: Vec3
    vel_ned_m_s: Vec3
    euler_rad: Vec3
    rates_frd_rad_s: Vec3
    healthy: bool = True


@dataclass(frozen=True)
class TrajectoryPoint:
    """Reference at one instant, NED."""

    t_s: float
    pos_ned_m: Vec3
    vel_ned_m_s: Vec3 = (0.0, 0.0, 0.0)
    acc_ned_m_s2: Vec3 = (0.0, 0.0, 0.0)
    jerk_ned_m_s3: Vec3 = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    yaw_rate_rad_s: float = 0.0


def trajectory_point(t_s: float, pos_ned_m: Vec3, vel_ned_m_s: Vec3, acc_ned_m_s2: Vec3, jerk_ned_m_s3: Vec3,
                     yaw_rad: float, yaw_rate_rad_s: float) -> TrajectoryPoint:
    """``TrajectoryPoint(...)`` with every field given, the same object, without the frozen
    dataclass's __init__ (an object.__setattr__ per field: most of a sample's cost, once per
    control cycle)."""
    p = object.__new__(TrajectoryPoint)
    p.__dict__.update(t_s=t_s, pos_ned_m=pos_ned_m, vel_ned_m_s=vel_ned_m_s, acc_ned_m_s2=acc_ned_m_s2,
                      jerk_ned_m_s3=jerk_ned_m_s3, yaw_rad=yaw_rad, yaw_rate_rad_s=yaw_rate_rad_s)
    return p


class OutputMode(str, enum.Enum):
    """What the companion sends to PX4."""

    ATTITUDE = "attitude"    # quaternion + collective thrust (SET_ATTITUDE_TARGET)
    RATES = "rates"          # body rates + collective thrust (SET_ATTITUDE_TARGET)
    ACTUATORS = "actuators"  # normalised torques + thrust (SET_ACTUATOR_CONTROL_TARGET group 0)


#: the companion's outputs (controller.output) that carry the actuators mode's torques and
#: thrust over PX4's uXRCE-DDS bridge (companion.dds.link): PX4's thrust and torque setpoints,
#: or motor commands from companion.mixer
DDS_ACTUATOR_OUTPUTS = ("thrust_torque", "motors")


def controller_output_mode(output: str) -> OutputMode:
    """What the controller computes for the companion's ``output``: thrust_torque and motors
    are the actuators mode's setpoint, carried over DDS."""
    return OutputMode.ACTUATORS if output in DDS_ACTUATOR_OUTPUTS else OutputMode(output)


@dataclass(frozen=True)
class AttitudeTarget:
    """Attitude setpoint: unit quaternion (w, x, y, z) body→NED, thrust normalised 0..1."""

    q: Quat
    thrust_norm: float
    yaw_rate_ff_rad_s: float = 0.0


@dataclass(frozen=True)
class RatesTarget:
    """Body-rate setpoint (FRD, rad/s), thrust normalised 0..1."""

    rates_frd_rad_s: Vec3
    thrust_norm: float


@dataclass(frozen=True)
class ActuatorTarget:
    """Normalised torques (roll, pitch, yaw ∈ −1..1) and collective thrust 0..1, as
    SET_ACTUATOR_CONTROL_TARGET group 0; see companion.mixer for the scaling."""

    torque_norm: Vec3
    thrust_norm: float


Setpoint = Union[AttitudeTarget, RatesTarget, ActuatorTarget]


@dataclass
class ControlOutput:
    """What a controller returns each cycle: the setpoint to send, the estimate it used
    (for the paper's estimated-state metric) and named signals to log (sliding
    variables, virtual controls, health flags …; floats only)."""

    setpoint: Setpoint
    estimate: StateEstimate | None = None
    signals: dict[str, float] = field(default_factory=dict)

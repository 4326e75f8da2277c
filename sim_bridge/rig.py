"""The paper's test rig (§4.5): the F450 on a safety stand with a spherical ball joint.

The joint pins the vehicle at the stand's pivot and leaves the attitude free within the
stand's tilt cone. The pivot sits on the body's z axis, ``pivot_below_com_m`` below the
centre of mass (a negative value: above it). The body turns about the pivot:

    I_p ω̇ = −ω × (I_p ω) − ω × h − ḣ + τ_rotors − C ω + r × Rᵀ(m g e_z + F_drag)
            + τ_friction + τ_stop,                    r = (0, 0, −l) pivot → CoM (FRD)
    I_p = I + m (l² E − r rᵀ) = diag(Ixx + m l², Iyy + m l², Izz)    (parallel axes)

Thrust acts along body z through the CoM and so has no moment about the pivot; gravity at a
CoM above the pivot (l > 0) is an inverted pendulum, m g l (sin φ cos θ, sin θ, 0).
The joint's friction is viscous plus Coulomb (smoothed over ``coulomb_smoothing_rad_s``);
the tilt cone's edge is a stiff, damped stop (a rubber ring: ``stop_frequency_hz``,
``stop_damping_ratio``). The CoM's position and velocity follow from the attitude
(pivot − R r); the accelerometer reads what it would on the stand: the CoM's acceleration
minus gravity, the stand carrying the weight. There is no ground contact on the stand.

The stand is a branch of the plant's one derivative (sim_bridge.dynamics._derivative, its
rotors, motors, drag, kinematics and RK4 are the free vehicle's); this module holds its
configuration and the owner that sets it up.

Config: ``configs/rigs/NAME.yaml`` (RIG_SCHEMA below), checked like every config (file,
key, allowed range).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from companion import jit
from companion.config import ConfigError, Field, Schema, load_yaml, resolve_config_path
from companion.frames import Vec3
from companion.rc import StickTrack, load_stick_track
from companion.vehicle import VehicleParams

from . import dynamics as _d
from .dynamics import Quadrotor

RIG_SCHEMA = Schema({
    "name": Field("str", default=None),
    "description": Field("str", default=""),
    "pivot_ned_m": Field("vec", default=(0.0, 0.0, -1.0), length=3, min=-1.0e4, max=1.0e4,
                         doc="where the stand's pivot is (NED); down < 0 is above the ground"),
    "pivot_below_com_m": Field("float", default=0.05, min=-0.5, max=0.5,
                               doc="pivot's distance below the centre of mass along body z (negative: above)"),
    "tilt_max_deg": Field("float", default=30.0, min=1.0, max=80.0, doc="the stand's tilt cone half-angle"),
    "viscous_friction_n_m_s": Field("float", default=0.002, min=0.0, max=10.0, doc="joint friction per rad/s"),
    "coulomb_friction_n_m": Field("float", default=0.005, min=0.0, max=10.0, doc="joint breakaway torque"),
    "coulomb_smoothing_rad_s": Field("float", default=0.02, min=1e-4, max=10.0,
                                     doc="rate over which the Coulomb torque ramps up (tanh)"),
    "stop_frequency_hz": Field("float", default=50.0, min=1.0, max=200.0,
                               doc="natural frequency of the tilt stop against the pitch inertia"),
    "stop_damping_ratio": Field("float", default=0.7, min=0.0, max=5.0),
})


@dataclass(frozen=True)
class RigConfig:
    name: str
    description: str
    source: str
    pivot_ned_m: Vec3
    pivot_below_com_m: float
    tilt_max_rad: float
    viscous_friction_n_m_s: float
    coulomb_friction_n_m: float
    coulomb_smoothing_rad_s: float
    stop_frequency_hz: float
    stop_damping_ratio: float


def validate_rig(data, source: str | Path) -> RigConfig:
    d = RIG_SCHEMA.validate(data, source)
    if -d["pivot_ned_m"][2] < abs(d["pivot_below_com_m"]) + 0.3:
        raise ConfigError(source, "pivot_ned_m", f"the pivot must be at least {abs(d['pivot_below_com_m']) + 0.3:.2f} m "
                          f"above the ground (down <= {-(abs(d['pivot_below_com_m']) + 0.3):.2f}), got down "
                          f"{d['pivot_ned_m'][2]}")
    return RigConfig(name=d["name"] or Path(source).stem, description=d["description"], source=str(source),
                     pivot_ned_m=tuple(d["pivot_ned_m"]), pivot_below_com_m=d["pivot_below_com_m"],
                     tilt_max_rad=math.radians(d["tilt_max_deg"]),
                     viscous_friction_n_m_s=d["viscous_friction_n_m_s"], coulomb_friction_n_m=d["coulomb_friction_n_m"],
                     coulomb_smoothing_rad_s=d["coulomb_smoothing_rad_s"], stop_frequency_hz=d["stop_frequency_hz"],
                     stop_damping_ratio=d["stop_damping_ratio"])


def load_rig(name_or_path: str | Path) -> RigConfig:
    """A rig by name (configs/rigs/) or path; ConfigError naming the file and key if bad."""
    path = resolve_config_path(name_or_path, "rigs")
    return validate_rig(load_yaml(path), path)


#: PX4's parameters of the rig's airframe and RC setup (the FS-i6 on the stand); `sim-bridge
#: run --rig` loads them into the emulated PX4
RIG_PARAMS = Path(__file__).resolve().parents[1] / "firmware_params" / "px4_pixhawk6x_f450_rig_fsi6.params"


def add_rig_arguments(p) -> None:
    """``--rig`` and ``--sticks`` of the commands that fly the stand (``sim-bridge run``, ``hil``)."""
    p.add_argument("--rig", default=None, metavar="CONFIG",
                   help="put the vehicle on the test stand (configs/rigs name or path: pivot, tilt cone, "
                        "friction); `run` also loads the rig's RC setup, " + RIG_PARAMS.name)
    p.add_argument("--sticks", default=None, metavar="FILE",
                   help="the pilot's receiver: a stick script (YAML) or a recorded stick file (CSV, PWM), "
                        "FS-i6 channel order; time = vehicle time since start (see companion/rc.py)")


def load_rig_and_sticks(args) -> tuple[RigConfig | None, StickTrack | None]:
    """The rig and the pilot's stick track those arguments name; ConfigError naming the file on anything bad."""
    rig = load_rig(args.rig) if args.rig else None
    track = load_stick_track(args.sticks) if args.sticks else None
    return rig, track


class RigQuadrotor(Quadrotor):
    """The plant on the stand: :class:`Quadrotor`'s rotors, motors and drag, turning about
    the pivot; same interface (``step``, ``state``, ``specific_force_frd_m_s2`` ...)."""

    def __init__(self, params: VehicleParams, rig: RigConfig, dt_s: float = 0.001, integrator: str = "rk4",
                 yaw_rad: float = 0.0, rotor_reaction_torque: bool = True, backend: str | None = None):
        self.rig = rig
        self._com = jit.select(_d._rig_com, backend)
        super().__init__(params, dt_s, integrator, yaw_rad=yaw_rad, rotor_reaction_torque=rotor_reaction_torque,
                         ground=False, backend=backend)

    def _plant_column(self, params: VehicleParams, dt_s: float, integrator: str, rotor_reaction_torque: bool):
        c = super()._plant_column(params, dt_s, integrator, rotor_reaction_torque)
        rig = self.rig
        m, l = params.mass_kg, float(rig.pivot_below_com_m)
        c[_d.P_RIG] = 1.0
        c[_d.P_RIG_L] = l
        c[_d.P_RIG_PIVOT:_d.P_RIG_PIVOT + 3] = rig.pivot_ned_m
        # parallel axes about the pivot (the pivot on body z: Izz unchanged)
        ix = c[_d.P_I] + m * l * l
        iy = c[_d.P_I + 1] + m * l * l
        c[_d.P_I], c[_d.P_I + 1] = ix, iy
        c[_d.P_RIG_TILT_MAX] = rig.tilt_max_rad
        c[_d.P_RIG_COS_TILT_MAX] = math.cos(rig.tilt_max_rad)
        c[_d.P_RIG_VISC] = rig.viscous_friction_n_m_s
        c[_d.P_RIG_COULOMB] = rig.coulomb_friction_n_m
        c[_d.P_RIG_EPS] = rig.coulomb_smoothing_rad_s
        w = 2.0 * math.pi * rig.stop_frequency_hz
        i_tilt = min(ix, iy)
        k_stop = i_tilt * w * w
        c[_d.P_RIG_K_STOP] = k_stop
        c[_d.P_RIG_C_STOP] = 2.0 * rig.stop_damping_ratio * math.sqrt(k_stop * i_tilt)
        return c

    def reset(self, pos_ned_m=(0.0, 0.0, 0.0), yaw_rad: float = 0.0, *, euler_rad=None,
              vel_ned_m_s=None, rates_frd_rad_s=(0.0, 0.0, 0.0), rotor_speeds_rad_s=None) -> None:
        """On the stand, at rest, rotors stopped, level unless ``euler_rad`` says otherwise
        (``pos_ned_m`` and ``vel_ned_m_s`` are ignored: the pivot and the attitude decide
        where the vehicle is)."""
        euler = tuple(euler_rad) if euler_rad else (0.0, 0.0, yaw_rad)
        x, omega, _ = _d.initial_state(self.params, False, (0.0, 0.0, -1.0), yaw_rad, euler_rad=euler,
                                       rates_frd_rad_s=rates_frd_rad_s,
                                       rotor_speeds_rad_s=rotor_speeds_rad_s if rotor_speeds_rad_s is not None
                                       else (0.0, 0.0, 0.0, 0.0))
        x[0:6] = self._com(self._P, 0, float(euler[0]), float(euler[1]), float(euler[2]), *x[9:12])
        self._load(x, omega, False)

    def tilt_rad(self) -> float:
        phi, th = self._S[0, _d.X + 6:_d.X + 8].tolist()
        return math.acos(max(-1.0, min(1.0, math.cos(phi) * math.cos(th))))

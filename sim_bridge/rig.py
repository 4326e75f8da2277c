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

Config: ``configs/rigs/NAME.yaml`` (RIG_SCHEMA below), checked like every config (file,
key, allowed range).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from companion.config import ConfigError, Field, Schema, load_yaml, resolve_config_path
from companion.frames import Vec3, rotation_matrix
from companion.rc import StickTrack, load_stick_track
from companion.vehicle import VehicleParams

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
                 yaw_rad: float = 0.0, rotor_reaction_torque: bool = True):
        self.rig = rig
        self._l = float(rig.pivot_below_com_m)
        self._pivot = tuple(float(v) for v in rig.pivot_ned_m)
        super().__init__(params, dt_s, integrator, pos_ned_m=self._com_from_attitude(0.0, 0.0, yaw_rad),
                         yaw_rad=yaw_rad, rotor_reaction_torque=rotor_reaction_torque)
        m, l = self._m, self._l
        # parallel axes about the pivot (the pivot on body z: Izz unchanged)
        self._ix += m * l * l
        self._iy += m * l * l
        self._cos_tilt_max = math.cos(rig.tilt_max_rad)
        w = 2.0 * math.pi * rig.stop_frequency_hz
        i_tilt = min(self._ix, self._iy)
        self._k_stop = i_tilt * w * w
        self._c_stop = 2.0 * rig.stop_damping_ratio * math.sqrt(self._k_stop * i_tilt)
        self._accel_world: Vec3 = (0.0, 0.0, 0.0)

    def _com_from_attitude(self, phi: float, theta: float, psi: float, rates: Sequence[float] | None = None):
        """CoM = pivot − R·(0, 0, l)… the pivot is l below the CoM: CoM = pivot − l·R e_z."""
        rm = rotation_matrix(phi, theta, psi)
        l = self._l
        pn, pe, pd = self._pivot
        pos = (pn - l * rm[0][2], pe - l * rm[1][2], pd - l * rm[2][2])
        if rates is None:
            return pos
        p, q, r = rates
        # v = −l · R (ω × e_z) = −l · R (q, −p, 0)
        vel = (-l * (rm[0][0] * q - rm[0][1] * p), -l * (rm[1][0] * q - rm[1][1] * p), -l * (rm[2][0] * q - rm[2][1] * p))
        return pos, vel

    def reset(self, pos_ned_m=(0.0, 0.0, 0.0), yaw_rad: float = 0.0, **kw) -> None:
        """On the stand, level, at rest, rotors stopped (``pos_ned_m`` is ignored: the pivot
        decides where the vehicle is)."""
        kw.pop("vel_ned_m_s", None)
        euler = kw.pop("euler_rad", None) or (0.0, 0.0, yaw_rad)
        rates = kw.pop("rates_frd_rad_s", (0.0, 0.0, 0.0))
        pos, vel = self._com_from_attitude(*euler, rates)
        rotor = kw.pop("rotor_speeds_rad_s", None)
        super().reset((pos[0], pos[1], -1.0), yaw_rad, euler_rad=euler, vel_ned_m_s=vel, rates_frd_rad_s=rates,
                      rotor_speeds_rad_s=rotor if rotor is not None else (0.0, 0.0, 0.0, 0.0), **kw)
        self._x[0:6] = [*pos, *vel]
        self._on_ground = False
        self._accel_world = (0.0, 0.0, 0.0)

    def _deriv(self, x, thrust, tx, ty, tz, h, wind, fe, me):
        _, _, _, vn, ve, vd, phi, th, psi, p, q, r = x
        sf, cf = math.sin(phi), math.cos(phi)
        st, ct = math.sin(th), math.cos(th)
        l, m, g = self._l, self._m, self._g
        rm = rotation_matrix(phi, th, psi)
        # drag at the CoM (world), external force, gravity → body, moment arm r = (0, 0, −l)
        an, ae, ad = vn - wind[0], ve - wind[1], vd - wind[2]
        c1, c2 = self._c1, self._c2
        fn = -(c1[0] + c2[0] * abs(an)) * an + fe[0]
        fe_ = -(c1[1] + c2[1] * abs(ae)) * ae + fe[1]
        fd = m * g - (c1[2] + c2[2] * abs(ad)) * ad + fe[2]
        fbx = rm[0][0] * fn + rm[1][0] * fe_ + rm[2][0] * fd
        fby = rm[0][1] * fn + rm[1][1] * fe_ + rm[2][1] * fd
        # r × F with r = (0, 0, −l): (l F_y, −l F_x, 0)
        mx, my = l * fby, -l * fbx
        # joint friction
        rig = self.rig
        eps = rig.coulomb_smoothing_rad_s
        fr = [-(rig.viscous_friction_n_m_s * w + rig.coulomb_friction_n_m * math.tanh(w / eps)) for w in (p, q, r)]
        # tilt stop: body z against world down, the cone's edge a stiff damped spring
        cos_tilt = cf * ct
        sx = sy = 0.0
        if cos_tilt < self._cos_tilt_max:
            gb_x, gb_y = -st, sf * ct                  # world down in body (x, y)
            norm = math.hypot(gb_x, gb_y)
            if norm > 1e-9:
                ax, ay = -gb_y / norm, gb_x / norm     # unit axis that tilts body z back toward down
                over = math.acos(max(-1.0, min(1.0, cos_tilt))) - rig.tilt_max_rad
                rate_out = -(p * ax + q * ay)          # rate of tilting further out
                k = self._k_stop * over + self._c_stop * max(0.0, rate_out)
                sx, sy = k * ax, k * ay
        ix, iy, iz = self._ix, self._iy, self._iz
        cr = self._cr
        dp = ((iy - iz) * q * r - q * h + tx - cr[0] * p + me[0] + mx + fr[0] + sx) / ix
        dq = ((iz - ix) * r * p + p * h + ty - cr[1] * q + me[1] + my + fr[1] + sy) / iy
        dr = ((ix - iy) * p * q + tz - cr[2] * r + me[2] + fr[2]) / iz
        qs = q * sf + r * cf
        return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, p + st / ct * qs, q * cf - r * sf, qs / ct, dp, dq, dr)

    def step(self, motor_commands, wind_ned_m_s: Vec3 = (0.0, 0.0, 0.0),
             ext_force_ned_n: Vec3 = (0.0, 0.0, 0.0), ext_torque_frd_nm: Vec3 = (0.0, 0.0, 0.0)):
        v0 = tuple(self._x[3:6])
        self._on_ground = False
        super().step(motor_commands, wind_ned_m_s, ext_force_ned_n, ext_torque_frd_nm)
        x = self._x
        pos, vel = self._com_from_attitude(x[6], x[7], x[8], (x[9], x[10], x[11]))
        x[0:6] = [*pos, *vel]
        self._on_ground = False
        dt = self.dt_s
        self._accel_world = ((vel[0] - v0[0]) / dt, (vel[1] - v0[1]) / dt, (vel[2] - v0[2]) / dt)
        self._state = None
        self._sf = None
        return self.state

    @property
    def specific_force_frd_m_s2(self) -> Vec3:
        """(a_CoM − g) in FRD: the stand carries the weight."""
        if self._sf is None:
            x = self._x
            rm = rotation_matrix(x[6], x[7], x[8])
            a = self._accel_world
            f = (a[0], a[1], a[2] - self._g)
            self._sf = tuple(rm[0][i] * f[0] + rm[1][i] * f[1] + rm[2][i] * f[2] for i in range(3))
        return self._sf

    def tilt_rad(self) -> float:
        x = self._x
        return math.acos(max(-1.0, min(1.0, math.cos(x[6]) * math.cos(x[7]))))

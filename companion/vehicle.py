"""Vehicle parameters (paper Table 1 plus what a real F450 needs), loaded and validated from YAML.

The plant (sim_bridge) and the controllers' nominal model both read a :class:`VehicleParams`;
the plant may be given a perturbed copy (:meth:`VehicleParams.perturbed`) for the paper's
parameter-variation cases while the controller keeps the nominal one.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

from . import jit
from .config import ConfigError, Field, Schema, load_config, resolve_config_path

GRAVITY_M_S2 = 9.80665

VEHICLE_SCHEMA = Schema(
    {
        "name": Field("str", default="vehicle"),
        "mass_kg": Field("float", required=True, min=0.0, min_exclusive=True, max=100.0, doc="m"),
        "inertia_kg_m2": Field("vec", required=True, length=3, min=0.0, min_exclusive=True, max=10.0,
                               doc="[Ix, Iy, Iz]"),
        "rotor_inertia_kg_m2": Field("float", required=True, min=0.0, max=1.0, doc="I_r"),
        "thrust_coeff_n_s2": Field("float", required=True, min=0.0, min_exclusive=True, max=1.0,
                                   doc="b: rotor thrust T_i = b * omega_i^2"),
        "torque_to_thrust_m": Field("float", required=True, min=0.0, min_exclusive=True, max=1.0,
                                    doc="k_tau: rotor reaction torque = k_tau * T_i (the paper's d, read as a ratio)"),
        "arm_length_m": Field("float", required=True, min=0.0, min_exclusive=True, max=5.0, doc="l"),
        "rotor_speed_max_rad_s": Field("float", default=1000.0, min=1.0, max=1.0e4),
        "rotor_speed_min_rad_s": Field("float", default=0.0, min=0.0, max=1.0e4),
        "motor_time_constant_s": Field("float", default=0.03, min=0.0, max=1.0),
        "drag_linear_n_s_m": Field("vec", default=(0.05, 0.05, 0.05), length=3, min=0.0, max=100.0,
                                   doc="linear translational drag per world axis, N/(m/s)"),
        "drag_quadratic_n_s2_m2": Field("vec", default=(0.03, 0.03, 0.03), length=3, min=0.0, max=100.0,
                                        doc="quadratic translational drag per world axis, N/(m/s)^2"),
        "rotational_damping_n_m_s": Field("vec", default=(0.005, 0.005, 0.005), length=3, min=0.0, max=10.0,
                                          doc="rotational damping torque = -c * omega per body axis"),
        "gravity_m_s2": Field("float", default=GRAVITY_M_S2, min=0.0, max=30.0),
    },
    check=lambda d, src, prefix: _check_vehicle(d, src),
)


def _check_vehicle(d: dict, src) -> None:
    if d["rotor_speed_min_rad_s"] >= d["rotor_speed_max_rad_s"]:
        raise ConfigError(src, "rotor_speed_min_rad_s",
                          f"{d['rotor_speed_min_rad_s']} must be below rotor_speed_max_rad_s "
                          f"({d['rotor_speed_max_rad_s']})")
    t_max = 4.0 * d["thrust_coeff_n_s2"] * d["rotor_speed_max_rad_s"] ** 2
    weight = d["mass_kg"] * d["gravity_m_s2"]
    if t_max <= 1.05 * weight:
        raise ConfigError(src, "rotor_speed_max_rad_s",
                          f"the rotors' maximum thrust {t_max:.2f} N cannot lift the weight {weight:.2f} N "
                          "with margin (needs > 1.05 x weight)")


@jit.njit_cached(inline="always")
def rotor_speed_from_command(u: float, w_min: float, w_max: float) -> float:
    """The thrust-linear ESC's target speed for a command u: Ω_max √clip(u, 0, 1), not below
    Ω_min (the simulator's motors, sim_bridge.dynamics, compile this; NaN gives Ω_min)."""
    uc = u if u > 0.0 else 0.0
    uc = uc if uc < 1.0 else 1.0
    w = w_max * math.sqrt(uc)
    return w if w > w_min else w_min


@dataclass(frozen=True)
class VehicleParams:
    name: str
    mass_kg: float
    inertia_kg_m2: tuple[float, float, float]
    rotor_inertia_kg_m2: float
    thrust_coeff_n_s2: float
    torque_to_thrust_m: float
    arm_length_m: float
    rotor_speed_max_rad_s: float = 1000.0
    rotor_speed_min_rad_s: float = 0.0
    motor_time_constant_s: float = 0.03
    drag_linear_n_s_m: tuple[float, float, float] = (0.05, 0.05, 0.05)
    drag_quadratic_n_s2_m2: tuple[float, float, float] = (0.03, 0.03, 0.03)
    rotational_damping_n_m_s: tuple[float, float, float] = (0.005, 0.005, 0.005)
    gravity_m_s2: float = GRAVITY_M_S2

    # Derived figures ------------------------------------------------------------------
    @property
    def rotor_thrust_max_n(self) -> float:
        """Thrust of one rotor at full speed."""
        return self.thrust_coeff_n_s2 * self.rotor_speed_max_rad_s ** 2

    @property
    def thrust_max_n(self) -> float:
        """Collective thrust with all four rotors at full speed."""
        return 4.0 * self.rotor_thrust_max_n

    @property
    def weight_n(self) -> float:
        return self.mass_kg * self.gravity_m_s2

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        return math.sqrt(self.weight_n / (4.0 * self.thrust_coeff_n_s2))

    @property
    def hover_thrust_normalised(self) -> float:
        """PX4's MPC_THR_HOVER for this vehicle under the thrust-linear ESC model."""
        return self.weight_n / self.thrust_max_n

    @property
    def arm_offset_m(self) -> float:
        """Moment arm of each rotor about the roll and pitch axes of the X frame: l/√2."""
        return self.arm_length_m / math.sqrt(2.0)

    # Thrust curve (PX4's normalised thrust <-> newtons) --------------------------------
    # The ESC model is thrust-linear: a motor command u in [0, 1] asks for rotor thrust
    # u * rotor_thrust_max_n (rotor speed sqrt(u) * omega_max), which is what PX4's
    # allocator assumes once THR_MDL_FAC is tuned. So collective thrust is linear in the
    # normalised thrust setpoint: T = thrust_norm * thrust_max_n.
    def thrust_to_normalised(self, thrust_n: float) -> float:
        return thrust_n / self.thrust_max_n

    def normalised_to_thrust(self, thrust_norm: float) -> float:
        return thrust_norm * self.thrust_max_n

    def rotor_speed_from_command(self, u: float) -> float:
        return rotor_speed_from_command(float(u), self.rotor_speed_min_rad_s, self.rotor_speed_max_rad_s)

    def perturbed(self, fraction: float) -> "VehicleParams":
        """The adverse parameter variation of the paper's cases: mass, inertias and drag up,
        thrust coefficient down, each by ``fraction`` (0.05 for Case A)."""
        up, down = 1.0 + fraction, 1.0 - fraction
        return dataclasses.replace(
            self,
            mass_kg=self.mass_kg * up,
            inertia_kg_m2=tuple(i * up for i in self.inertia_kg_m2),
            drag_linear_n_s_m=tuple(c * up for c in self.drag_linear_n_s_m),
            drag_quadratic_n_s2_m2=tuple(c * up for c in self.drag_quadratic_n_s2_m2),
            thrust_coeff_n_s2=self.thrust_coeff_n_s2 * down,
        )


def load_vehicle(path: str | Path = "f450") -> VehicleParams:
    """Load and validate a vehicle file (a path, or a name in configs/vehicle/)."""
    p = resolve_config_path(path, "vehicle")
    d = load_config(p, VEHICLE_SCHEMA)
    return VehicleParams(**d)

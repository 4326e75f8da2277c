"""The simulated vehicle as one steppable object: plant + wind + sensors + emulated PX4.

:class:`SimulatedVehicle` is THE code that advances the simulation, used by

* the in-process closed-loop runner (sim_bridge.runner.run_closed_loop), and
* the MAVLink bridge in lockstep (sim_bridge.bridge),

so that a flight over MAVLink and the same flight in-process step exactly the same code.

One control period ``advance(setpoint)``:

1. the setpoint (AttitudeTarget / RatesTarget / ActuatorTarget, or None = disarmed,
   motors stopped) is held for the whole period;
2. the physics runs ``steps_per_cycle`` steps of ``physics_dt_s`` (integer ratio of the
   scenario's physics_rate_hz to its control_rate_hz, checked);
3. at every inner-loop instant (``inner_rate_hz``, default the control rate; an integer
   divisor of the physics rate and multiple of the control rate) the emulated PX4 inner
   loops (sim_bridge.px4_control.Px4InnerLoops) turn the setpoint and the measurement of
   that instant into motor commands, held until the next inner instant;
4. the wind is sampled at every physics step (where the vehicle is, with its airspeed of
   the step before) and passed to the plant;
5. at the end of the period the sensors measure the new state; ``advance`` returns
   (true state, measurement) — exactly what the controller (or the bridge's telemetry)
   gets for the next cycle.

At most one measurement is taken per instant and every random stream (wind, sensors) is
seeded from the scenario, so the same scenario and the same setpoint sequence give a
bit-identical trajectory.

``landed`` for the inner loops (PX4 stops integrating while its land detector says
landed) is the plant's ground contact: it stands in for PX4's land detector.
"""

from __future__ import annotations

import math

from companion.config import ConfigError
from companion.messages import Measurement, Setpoint, VehicleState
from companion.vehicle import VehicleParams, load_vehicle

from .dynamics import Quadrotor
from .px4_control import Px4InnerLoops

Vec3 = tuple[float, float, float]


def integer_ratio(fast_hz: float, slow_hz: float, fast_name: str, slow_name: str, source=None) -> int:
    """fast/slow as an integer ≥ 1, or ConfigError naming both rates."""
    if not (math.isfinite(fast_hz) and math.isfinite(slow_hz) and fast_hz > 0 and slow_hz > 0):
        raise ConfigError(source, slow_name, f"rates must be positive and finite ({fast_name} = {fast_hz}, {slow_name} = {slow_hz})")
    r = fast_hz / slow_hz
    n = round(r)
    if n < 1 or abs(r - n) > 1e-9 * max(1.0, r):
        raise ConfigError(source, slow_name,
                          f"{fast_name} ({fast_hz:g} Hz) must be an integer multiple of {slow_name} ({slow_hz:g} Hz)")
    return int(n)


class SimulatedVehicle:
    """Plant (with the scenario's perturbed parameters), wind, sensors and emulated PX4."""

    def __init__(self, scenario, vehicle: VehicleParams | None = None, inner_rate_hz: float | None = None,
                 use_land_detector: bool = True, rig=None):
        """``rig``: a :class:`sim_bridge.rig.RigConfig` puts the vehicle on the test stand
        (position pinned at the pivot, attitude free in the tilt cone) instead of free flight."""
        self.scenario = scenario
        self.rig = rig
        src = getattr(scenario, "source", None)
        self.nominal_params = vehicle if vehicle is not None else load_vehicle(scenario.vehicle)
        self.plant_params = scenario.plant_params(self.nominal_params)
        self.physics_rate_hz = float(scenario.physics_rate_hz)
        self.control_rate_hz = float(scenario.control_rate_hz)
        self.physics_dt_s = 1.0 / self.physics_rate_hz
        self.control_dt_s = 1.0 / self.control_rate_hz
        self.steps_per_cycle = integer_ratio(self.physics_rate_hz, self.control_rate_hz,
                                             "physics_rate_hz", "control_rate_hz", src)
        self.inner_rate_hz = float(inner_rate_hz) if inner_rate_hz is not None else self.control_rate_hz
        self.steps_per_inner = integer_ratio(self.physics_rate_hz, self.inner_rate_hz,
                                             "physics_rate_hz", "inner_rate_hz", src)
        integer_ratio(self.inner_rate_hz, self.control_rate_hz, "inner_rate_hz", "control_rate_hz", src)
        self.use_land_detector = use_land_detector

        # start: the scenario's resolved ``initial`` (default the reference's first point, on the ground)
        if rig is not None:
            from .rig import RigQuadrotor

            self.plant = RigQuadrotor(self.plant_params, rig, dt_s=self.physics_dt_s, integrator=scenario.integrator,
                                      yaw_rad=scenario.initial["yaw_rad"])
        else:
            # start "airborne" (the paper's set-up): no ground at all, at rest at the hover speed
            self.plant = Quadrotor(self.plant_params, dt_s=self.physics_dt_s, integrator=scenario.integrator,
                                   pos_ned_m=scenario.initial["pos_ned_m"], yaw_rad=scenario.initial["yaw_rad"],
                                   ground=getattr(scenario, "start", "ground") != "airborne")
        self.wind = scenario.make_wind()
        self.sensors = scenario.make_sensors()
        # PX4 is configured for the nominal airframe: its mixer and hover thrust come from
        # the vehicle file, not from the (perturbed) plant.
        self.inner = Px4InnerLoops(self.nominal_params, self.inner_rate_hz)
        #: motor commands now, and those of the last period's first inner-loop instant
        self.motor_commands: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self.cycle_motor_commands: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self.wind_ned_m_s: Vec3 = (0.0, 0.0, 0.0)
        self.cycles = 0
        self.measurement: Measurement = self._measure()

    # ------------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        return self.plant.t_s

    @property
    def state(self) -> VehicleState:
        return self.plant.state

    def _measure(self) -> Measurement:
        p = self.plant
        return self.sensors.measure(p.state, p.specific_force_frd_m_s2)

    def _commands(self, setpoint: Setpoint | None, meas: Measurement) -> tuple[float, float, float, float]:
        if setpoint is None:
            return (0.0, 0.0, 0.0, 0.0)
        landed = self.use_land_detector and self.plant.on_ground
        return self.inner.motor_commands(setpoint, meas, landed)

    def physics_step(self, motor_commands, st: VehicleState | None = None) -> VehicleState:
        """One physics step with ``motor_commands`` (u_i in [0, 1]): the wind where the
        vehicle is (with its airspeed of the step before), then the plant. ``st`` is the
        plant's current state if the caller has it at hand. The HIL side (PX4 sends motor
        commands) steps through here too."""
        plant = self.plant
        if st is None:
            st = plant.state
        w = self.wind_ned_m_s
        v = st.vel_ned_m_s
        ax, ay, az = v[0] - w[0], v[1] - w[1], v[2] - w[2]
        self.wind_ned_m_s = self.wind.sample(plant.t_s, st.pos_ned_m, math.sqrt(ax * ax + ay * ay + az * az))
        return plant.step(motor_commands, self.wind_ned_m_s)

    def _physics_step_fast(self, motor_commands) -> None:
        """:meth:`physics_step` on the plant's raw state, building no state object (the
        same wind sample and the same plant step: the same numbers)."""
        plant = self.plant
        x = plant.position_velocity()
        w = self.wind_ned_m_s
        ax, ay, az = x[3] - w[0], x[4] - w[1], x[5] - w[2]
        self.wind_ned_m_s = self.wind.sample(plant.t_s, (x[0], x[1], x[2]), math.sqrt(ax * ax + ay * ay + az * az))
        plant.advance_step(motor_commands, self.wind_ned_m_s)

    def advance(self, setpoint: Setpoint | None, n_cycles: int = 1) -> tuple[VehicleState, Measurement]:
        """Hold ``setpoint`` for ``n_cycles`` control periods; return the state and the
        measurement at the end. ``None`` = disarmed (motors stopped)."""
        plant = self.plant
        spi = self.steps_per_inner
        meas = self.measurement
        for _ in range(n_cycles):
            for i in range(self.steps_per_cycle):
                if i % spi == 0:
                    if i > 0:
                        meas = self._measure()
                    self.motor_commands = self._commands(setpoint, meas)
                    if i == 0:
                        self.cycle_motor_commands = self.motor_commands
                self._physics_step_fast(self.motor_commands)
            meas = self._measure()
            self.cycles += 1
        self.measurement = meas
        return plant.state, meas

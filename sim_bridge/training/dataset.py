"""Training data for the observer network: simulated flights → rows of (network input as
the run time forms it, true angular acceleration).

Two sources:

* ``runner``: closed-loop flights of a scenario (default the paper's reference circle) in
  the in-process runner (sim_bridge.runner) with the "cascaded_pid" baseline and/or the
  NDI-FTSMC flying on the gyro, their torque setpoints optionally excited by seeded band-limited noise so that the data covers more
  than the torques one controller happens to ask for. Target: the mean angular
  acceleration over each control step from the true body rates (model-free: it contains
  everything the plant does).
* ``synthetic``: the rotational rigid body of :mod:`.synthetic` (rich excitation, no
  translation); useful alone for tests and mixed in for coverage.

The torque input is the commanded body torque (what the controller asked the rotors for,
from the logged motor commands through the nominal mixer), passed through the same actuator
lag filter as at run time (training.torque_inputs).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from companion.estimation.training import Dataset, make_dataset
from companion.messages import ActuatorTarget, ControlOutput, Measurement, TrajectoryPoint
from companion.mixer import Mixer
from companion.vehicle import VehicleParams


class ExcitedController:
    """Wraps a FlightController in actuator mode and adds seeded, band-limited random
    normalised torque to its setpoints (system identification excitation)."""

    def __init__(self, inner, amplitude: float, seed: int, bandwidth_hz: float = 3.0, rate_hz: float = 250.0):
        self.inner = inner
        self.name = getattr(inner, "name", "controller") + "+excitation"
        self.output_mode = inner.output_mode
        self.amplitude = float(amplitude)
        self._seed = seed
        self._k = 1.0 - math.exp(-2.0 * math.pi * bandwidth_hz / rate_hz)
        self.reset_noise()

    def reset_noise(self) -> None:
        self._rng = np.random.default_rng(self._seed)
        self._n = np.zeros(3)

    def reset(self, meas: Measurement) -> None:
        self.inner.reset(meas)
        self.reset_noise()

    def update(self, meas: Measurement, ref: TrajectoryPoint) -> ControlOutput:
        out = self.inner.update(meas, ref)
        sp = out.setpoint
        # Keep the normalised noise at unit variance whatever the band-limiting filter.
        self._n += self._k * (self._rng.normal(0.0, math.sqrt(2.0 / self._k), 3) - self._n)
        if isinstance(sp, ActuatorTarget) and self.amplitude > 0:
            tq = tuple(float(np.clip(sp.torque_norm[i] + self.amplitude * self._n[i], -1.0, 1.0)) for i in range(3))
            sp = ActuatorTarget(torque_norm=tq, thrust_norm=sp.thrust_norm)
        return dataclasses.replace(out, setpoint=sp)


def commanded_wrench(motor_cmd: np.ndarray, vehicle: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """Motor commands u_i (thrust-linear ESC) → (collective thrust (n,), body torque (n, 3))
    the rotors were asked for."""
    mixer = Mixer(vehicle)
    thrusts = motor_cmd * vehicle.rotor_thrust_max_n
    w = np.array([mixer.wrench_from_thrusts(row) for row in thrusts]).reshape(-1, 4)
    return w[:, 0], w[:, 1:]


#: Controllers the trainer can fly: the registry's names, plus "ndi_ftsmc_gyro" (the
#: NDI-FTSMC on the gyro, no observer: the torques the observer will see at run time
#: without needing an observer to make them).
EXTRA_CONTROLLERS = ("ndi_ftsmc_gyro",)


def training_controller(name: str, vehicle: VehicleParams):
    from companion.messages import OutputMode

    if name == "ndi_ftsmc_gyro":
        from companion.control.ndi_ftsmc import make_ndi_ftsmc
        return make_ndi_ftsmc(vehicle, None, OutputMode.ACTUATORS, "none")
    from companion.control.registry import make_controller
    return make_controller(name, vehicle, None, OutputMode.ACTUATORS)


def controller_names() -> list[str]:
    from companion.control.registry import CONTROLLERS
    return [n for n in CONTROLLERS] + [n for n in EXTRA_CONTROLLERS if n not in CONTROLLERS]


def runner_flight_dataset(scenario_name: str, vehicle: VehicleParams | None, *, duration_s: float | None,
                          seed: int, excitation: float, torque_lag_s: float | None = None,
                          rate_noise_rad_s: float = 0.0, settle_s: float = 0.5,
                          controller: str = "cascaded_pid") -> tuple[Dataset, dict]:
    """Fly one scenario with an excited controller (actuator mode) and turn the log into rows."""
    from ..runner import run_closed_loop
    from ..scenario import load_scenario

    sc = load_scenario(scenario_name)
    if duration_s is not None:
        sc = sc.with_duration(duration_s)
    sc = dataclasses.replace(sc, seed=int(sc.seed) + int(seed))
    nominal = vehicle if vehicle is not None else sc.nominal_vehicle()
    ctrl = ExcitedController(training_controller(controller, nominal), excitation, seed=10007 * (seed + 1),
                             rate_hz=sc.control_rate_hz)
    log = run_closed_loop(sc, ctrl, nominal)
    dt = 1.0 / sc.control_rate_hz
    thrust, tau = commanded_wrench(log.motor_cmd, nominal)
    lag = nominal.motor_time_constant_s if torque_lag_s is None else torque_lag_s
    rates = log.rates
    if rate_noise_rad_s > 0:
        rates = rates + np.random.default_rng(seed + 99).normal(0.0, rate_noise_rad_s, rates.shape)
    # Drop ground contact (contact forces are not the body's own dynamics) and a settling time
    # after each lift-off.
    airborne = ~log.on_ground.astype(bool)
    settle = int(round(settle_s / dt))
    ok = airborne.copy()
    for i in np.flatnonzero(np.diff(airborne.astype(int)) == 1):
        ok[i + 1:i + 1 + settle] = False
    if log.meta.get("diverged"):
        ok[-int(round(1.0 / dt)):] = False          # not the last second before a flip
    ds = make_dataset(log.meas_euler, rates, tau, thrust, log.rates, dt, lag,
                      f"runner:{sc.name}:{controller}:seed+{seed}", valid=ok)
    info = {"scenario": sc.name, "controller": controller, "seed": int(sc.seed), "duration_s": float(sc.duration_s),
            "excitation": excitation, "rows": len(ds), "diverged": log.meta.get("diverged")}
    return ds, info


def synthetic_dataset(vehicle: VehicleParams, *, duration_s: float, seed: int,
                      torque_lag_s: float | None = None, gyro_noise_rad_s: float = 0.0,
                      excitation: float = 0.15) -> tuple[Dataset, dict]:
    from companion.estimation.synthetic import simulate

    f = simulate(vehicle, duration_s, seed, excitation=excitation)
    lag = vehicle.motor_time_constant_s if torque_lag_s is None else torque_lag_s
    rates = f.rates_true
    if gyro_noise_rad_s > 0:
        rates = rates + np.random.default_rng(seed + 99).normal(0.0, gyro_noise_rad_s, rates.shape)
    # the rotational body has no thrust: it stands at hover (its rotor reaction is linearised there)
    thrust = np.full(len(f.t_s), vehicle.weight_n)
    ds = make_dataset(f.euler_meas, rates, f.torque_cmd, thrust, f.rates_true, float(f.t_s[1] - f.t_s[0]), lag,
                      f"synthetic:seed{seed}")
    return ds, {"scenario": "synthetic", "seed": seed, "duration_s": duration_s, "rows": len(ds)}

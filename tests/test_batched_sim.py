"""The batched simulator (sim_bridge.batch) against the single-vehicle code it vectorises, per
piece and per step, then over whole flights. (The batched controller, the one-vehicle
controller's kernels per row, is checked row by row to the bit in tests/test_ndi_ftsmc.py.)

Tolerances, and why:

* the mixer (arithmetic only): bit for bit;
* the plant, the wind (Dryden gusts included) and the sensors: to the bit. They are one
  kernel each (sim_bridge.dynamics / wind / sensors), the single vehicle its N = 1 run, each
  vehicle's random numbers from its own stream in the same order (the batched controller and
  observer are the one-vehicle kernels, row by row: tests/test_ndi_ftsmc.py,
  tests/test_observer.py);
* a whole flight (10 s of the nominal scenario with the take-off from the ground, Case A
  and Case C with their perturbed plant, wind, Dryden gusts and noise, two gain sets; and
  2 s of the paper's airborne start; 2-3 s on the batched MLNN and single-layer observers): position ≤ 1e-7 m, attitude ≤ 1e-7 rad, body rates
  ≤ 1e-5 rad/s at every control instant, the MSE to 1e-6 relative. Measured (2026-12-17):
  nominal 1.8e-15 m, 8.8e-15 rad, 1.9e-13 rad/s; Case C 5.6e-14 m, 1.9e-13 rad, 1.6e-12
  rad/s; Case A with the paper gains (the least damped) 8.5e-12 m, 7.5e-11 rad, 1.8e-9
  rad/s; the MSE within 4e-12 relative. A ulp-level difference grows through the closed
  loop (the rates most: the attitude loop's gain is high), so the flight tolerances sit
  ~5000× above the largest measured error: far below anything a tuner can see (MSE
  ~1e-4 m²), with room for the growth over other seeds and gains.

Budget: ~15 s for the module on the shared 2-core machine.
"""

from __future__ import annotations

import dataclasses
import math

import numba
import numpy as np
import pytest

from companion.control.gains import Gains, load_gains
from companion.control.ndi_ftsmc import NdiFtsmc
from companion.estimation import build_observer
from companion.messages import Measurement, TrajectoryPoint
from companion.mixer import Mixer, motor_commands_batch
from companion.vehicle import load_vehicle
from sim_bridge.batch import BatchedSimulation
from sim_bridge.dynamics import BatchedQuadrotor, PlantDivergedError, Quadrotor
from sim_bridge.sensors import BatchedSensors
from sim_bridge.wind import BatchedWind
from sim_bridge.runner import mse_table, run_closed_loop
from sim_bridge.scenario import load_scenario

STEP_TOL = 1e-12          # one step / one cycle, absolute
FLIGHT_TOL_POS_M = 1e-7
FLIGHT_TOL_ANG_RAD = 1e-7
FLIGHT_TOL_RATE_RAD_S = 1e-5
FLIGHT_S = 10.0

@pytest.fixture(scope="module")
def f450():
    return load_vehicle("f450")


# --- the mixer --------------------------------------------------------------------------------
def test_batched_mixer_is_the_scalar_mixer_bit_for_bit(f450):
    rng = np.random.default_rng(1)
    n = 400
    thrust = rng.uniform(-0.2, 1.2, n)
    torque = rng.uniform(-1.5, 1.5, (3, n)) * rng.choice([0.01, 0.3, 1.0], (3, n))
    torque[:, :20] = 0.0                      # unsaturated, pure thrust
    u = motor_commands_batch(thrust, torque)
    mixer = Mixer(f450)
    ref = np.array([mixer.motor_commands(thrust[i], tuple(torque[:, i])) for i in range(n)]).T
    assert np.array_equal(u, ref)


# --- plant, wind and sensors: one kernel, N columns -------------------------------------------
def _plant_cases(f450):
    """Vehicles in the air (tilted, turning, rotors off hover), one resting on the ground, one
    lifting off, one touching down; perturbed and nominal parameters."""
    rng = np.random.default_rng(2)
    cases = []
    for i in range(6):
        params = f450.perturbed(0.05 * i)
        cases.append({"params": params, "pos": (rng.uniform(-5, 5), rng.uniform(-5, 5), -rng.uniform(1, 10)),
                      "euler": tuple(rng.uniform(-0.5, 0.5, 3)), "vel": tuple(rng.uniform(-3, 3, 3)),
                      "rates": tuple(rng.uniform(-2, 2, 3)), "omega": tuple(rng.uniform(300, 700, 4)),
                      "u": tuple(rng.uniform(0.1, 0.9, 4)), "wind": tuple(rng.uniform(-6, 6, 3))})
    cases.append({"params": f450, "pos": (1.0, 2.0, 0.0), "u": (0.1, 0.1, 0.1, 0.1), "wind": (1.0, 0.0, 0.0)})
    cases.append({"params": f450, "pos": (1.0, 2.0, 0.0), "omega": (800.0,) * 4, "u": (0.9, 0.9, 0.9, 0.9),
                  "wind": (0.0, 1.0, 0.0)})
    cases.append({"params": f450, "pos": (0.0, 0.0, -1e-4), "vel": (0.5, 0.0, 1.0), "euler": (0.1, 0.0, 3.1),
                  "rates": (0.0, 0.0, 2.0), "u": (0.0, 0.0, 0.0, 0.0), "wind": (0.0, 0.0, 0.0)})
    return cases


def _state_of(q: Quadrotor) -> np.ndarray:
    s = q.state
    return np.array([*s.pos_ned_m, *s.vel_ned_m_s, *s.euler_rad, *s.rates_frd_rad_s])


@pytest.mark.parametrize("backend", ["compiled", "interpreted"])
def test_row_i_of_a_batch_of_plants_is_the_single_plant_to_the_bit(f450, backend):
    """Quadrotor is the kernel at N = 1: each column of the batch steps as it does, in the
    air, at rest, lifting off and touching down; compiled and interpreted alike."""
    cases = _plant_cases(f450)
    scalars = []
    for c in cases:
        q = Quadrotor(c["params"], dt_s=0.001, backend=backend)
        q.reset(c["pos"], euler_rad=c.get("euler"), vel_ned_m_s=c.get("vel", (0.0, 0.0, 0.0)),
                rates_frd_rad_s=c.get("rates", (0.0, 0.0, 0.0)), rotor_speeds_rad_s=c.get("omega"))
        scalars.append(q)
    batch = BatchedQuadrotor([c["params"] for c in cases], 0.001, pos_ned_m=[c["pos"] for c in cases],
                             backend=backend)
    batch.reset([c["pos"] for c in cases], euler_rad=[c.get("euler") for c in cases],
                vel_ned_m_s=[c.get("vel") for c in cases], rates_frd_rad_s=[c.get("rates") for c in cases],
                rotor_speeds_rad_s=[c.get("omega") for c in cases])
    batch.set_commands(np.array([c["u"] for c in cases]).T)
    wind = np.array([c["wind"] for c in cases]).T
    for step in range(3):
        for i, q in enumerate(scalars):
            q.step(cases[i]["u"], cases[i]["wind"])
        batch.step(wind)
        assert np.array_equal(batch.x, np.array([_state_of(q) for q in scalars]).T), f"step {step}"
        assert np.array_equal(batch.omega, np.array([q.state.rotor_speeds_rad_s for q in scalars]).T)
        assert list(batch.on_ground) == [q.on_ground for q in scalars]
        assert np.array_equal(batch.wrench(), np.array([q.wrench for q in scalars]).T)
    assert batch.on_ground[6] and not batch.on_ground[7] and batch.on_ground[8]   # rest, lift-off, touchdown


def test_the_interpreted_plant_is_the_compiled_plant_to_the_bit(f450):
    """The same source run by CPython (companion.jit's "interpreted"): 300 steps of a
    perturbed plant from the ground, with external force and torque, RK4 and Euler."""
    for integrator in ("rk4", "euler"):
        runs = []
        for backend in ("compiled", "interpreted"):
            q = Quadrotor(f450.perturbed(0.1), 0.001, integrator=integrator, backend=backend)
            rows = []
            for k in range(300):
                u = 0.7 if k < 200 else 0.2
                st = q.step((u, 1.02 * u, 0.98 * u, u), (2.0, -1.0, 0.3), (0.1, 0.0, -0.2), (0.001, -0.002, 0.003))
                rows.append([*st.pos_ned_m, *st.vel_ned_m_s, *st.euler_rad, *st.rates_frd_rad_s,
                             *st.rotor_speeds_rad_s, *q.specific_force_frd_m_s2, *q.wrench])
            runs.append(np.array(rows))
        assert np.array_equal(runs[0], runs[1]), integrator


def test_a_flipping_vehicle_is_stopped_and_reported_the_others_fly_on(f450):
    flip = (1.0, 0.0, 1.0, 0.0)       # front rotors only: pitches up past 89°
    hover = (f450.hover_thrust_normalised,) * 4
    batch = BatchedQuadrotor([f450, f450], 0.001, pos_ned_m=[(0, 0, -50), (0, 0, -50)])
    batch.set_commands(np.array([flip, hover]).T)
    single = Quadrotor(f450, 0.001, pos_ned_m=(0, 0, -50))
    t_flip = None
    for k in range(2000):
        try:
            single.step(flip)
        except PlantDivergedError:
            t_flip = (k + 1) * 0.001
            break
        batch.step(np.zeros((3, 2)))
    assert t_flip is not None
    batch.step(np.zeros((3, 2)))
    assert list(batch.alive) == [False, True]
    assert batch.diverged_at_s[0] == pytest.approx(t_flip)
    assert math.isnan(batch.diverged_at_s[1])
    assert abs(batch.x[7, 0]) <= math.radians(89.0)       # frozen at its last valid state
    assert abs(batch.x[6:9, 1]).max() < 1e-9             # the hovering one is undisturbed


def test_row_i_of_a_batch_of_winds_is_the_single_wind_to_the_bit():
    scs = [load_scenario("case_c"), load_scenario("case_a").with_seed(7), load_scenario("nominal"),
           load_scenario("case_b").with_seed(99)]
    winds = [s.make_wind() for s in scs]
    batch = BatchedWind([s.wind for s in scs], [s.rng("wind") if s.wind["gusts"] else None for s in scs])
    rng = np.random.default_rng(3)
    x = np.zeros((12, len(scs)))
    x[2] = -rng.uniform(0.5, 8.0, len(scs))
    prev = [(0.0, 0.0, 0.0)] * len(scs)
    for k in range(3000):          # 3 s at 1 kHz: 300 gust updates, across a refill of the streams
        t = k * 0.001
        x[3:6] = rng.uniform(-3, 3, (3, len(scs)))
        got = batch.sample(t, x).copy()
        for i, w in enumerate(winds):
            ax, ay, az = (float(x[3 + j, i]) - prev[i][j] for j in range(3))   # as SimulatedVehicle
            prev[i] = w.sample(t, tuple(x[0:3, i]), math.sqrt(ax * ax + ay * ay + az * az))
        assert np.array_equal(got, np.array(prev).T), f"t = {t}"


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="numba has one thread here")
def test_a_batch_on_two_threads_flies_the_same_numbers():
    sc = load_scenario("case_c").with_start("airborne").with_duration(0.3)
    scs = [sc.with_seed(11 + i) for i in range(5)]
    one = BatchedSimulation(scs, "default", observer="mlnn").run(record=True)
    two = BatchedSimulation(scs, "default", observer="mlnn", threads=2).run(record=True)
    assert np.array_equal(one.states, two.states) and np.array_equal(one.mse_true_ned_m2, two.mse_true_ned_m2)
    with pytest.raises(ValueError, match="threads"):
        BatchedSimulation(scs, "default", threads=0)


def test_row_i_of_a_batch_of_sensors_is_the_single_sensors_to_the_bit():
    from companion.messages import VehicleState

    scs = [load_scenario("case_c"), load_scenario("nominal"), load_scenario("case_a").with_seed(5)]
    sensors = [s.make_sensors() for s in scs]
    batch = BatchedSensors([s.noise for s in scs], [s.rng("sensors") for s in scs])
    rng = np.random.default_rng(4)
    for k in range(600):            # across two refills of the block streams (256 measurements each)
        x = rng.uniform(-3, 3, (12, len(scs)))
        got = batch.measure(x)
        for i, sen in enumerate(sensors):
            st = VehicleState(k * 0.004, tuple(x[0:3, i]), tuple(x[3:6, i]), tuple(x[6:9, i]), tuple(x[9:12, i]),
                              (0.0,) * 4)
            m = sen.measure(st, (0.0, 0.0, -9.8))
            ref = np.array([*m.pos_ned_m, *m.vel_ned_m_s, *m.euler_rad, *m.gyro_frd_rad_s])
            assert np.array_equal(got[:, i], ref)




# --- whole flights ----------------------------------------------------------------------------
def _flight_states(log) -> np.ndarray:
    return np.concatenate([log["pos"], log["vel"], log["euler"], log["rates"]], axis=1)


def _scalar_controller(nominal, gains, observer: str) -> NdiFtsmc:
    """What make_ndi_ftsmc builds, for a gains name or a Gains object."""
    g = gains if isinstance(gains, Gains) else load_gains(gains)
    if observer == "none":
        return NdiFtsmc(nominal, g, "actuators", None)
    cfg = dict(g.observer or {})
    cfg["model"] = "slnn_f450" if observer == "slnn" else cfg.get("model", "mlnn_f450")
    return NdiFtsmc(nominal, g, "actuators", build_observer(cfg, nominal, g.source))


def _check_flights(scenarios, gains, observer="none"):
    sim = BatchedSimulation(scenarios, gains, observer=observer)
    res = sim.run(record=True)
    assert res.ok.all()
    for i, sc in enumerate(scenarios):
        nominal = sc.nominal_vehicle()
        ctrl = _scalar_controller(nominal, gains[i], observer)
        log = run_closed_loop(sc, ctrl, nominal)
        assert log.meta["diverged"] is None and log.meta["fallback_cycles"] == 0
        if observer != "none":
            # the same health verdicts: tripped (or not) in both, at the same control instant
            assert bool(sim.controller.observer.healthy[i]) == bool(ctrl.observer.healthy)
            h = log["est_healthy"]
            trip_scalar = int(np.argmin(h)) if (h < 0.5).any() else None
            trip_batch = res.observer_trip_cycle[i] if res.observer_trip_cycle is not None else None
            assert trip_batch == trip_scalar, (sc.name, trip_batch, trip_scalar)
        ref = _flight_states(log)
        got = res.states[:, :, i]
        assert got.shape == ref.shape
        d = np.abs(got - ref).max(axis=0)
        assert d[0:3].max() <= FLIGHT_TOL_POS_M, (sc.name, d)
        assert d[6:9].max() <= FLIGHT_TOL_ANG_RAD, (sc.name, d)
        assert d[9:12].max() <= FLIGHT_TOL_RATE_RAD_S, (sc.name, d)
        table = mse_table(log)["true"]
        np.testing.assert_allclose(res.mse_true_paper[i], [table["x"], table["y"], table["z"]], rtol=1e-6)
    return res


def test_whole_flights_from_the_ground_agree_with_the_single_vehicle_runs():
    """Nominal (take-off from the ground on the circle), Case A and Case C (perturbed plant,
    wind, gusts, noise), the default and the paper gains, 10 s each, in one batch."""
    scs = [load_scenario(n).with_duration(FLIGHT_S) for n in ("nominal", "case_c", "case_a")]
    scs[2] = scs[2].with_seed(7)
    res = _check_flights(scs, ["default", "default", "paper"])
    assert (res.mse_true_ned_m2 > 0).all()


def test_airborne_flights_agree_with_the_single_vehicle_runs():
    """The paper's set-up: in free flight at the first point, no ground."""
    scs = [load_scenario(n).with_duration(2.0).with_start("airborne") for n in ("nominal", "case_b")]
    _check_flights(scs, ["paper", "default"])


def _with_attitude_kp(gains: Gains, factor: float) -> Gains:
    att = gains.attitude
    return dataclasses.replace(gains, attitude=dataclasses.replace(att, k_p=tuple(factor * v for v in att.k_p)))


@pytest.mark.parametrize("observer", ["mlnn", "slnn"])
def test_flights_on_the_batched_observer_agree_with_the_single_vehicle_runs(observer):
    """The paper's scheme: the NDI-FTSMC on the MLNN observer (and on the single-layer one),
    each vehicle adapting its own network; three attitude gain sets sharing the observer's
    configuration; from the ground (the observer held while landed) and in Case C's noise."""
    base = load_gains("default")
    gains = [base, _with_attitude_kp(base, 0.8), _with_attitude_kp(base, 1.2)]
    names = ("nominal", "case_c", "case_a") if observer == "mlnn" else ("case_c", "case_b")
    scs = [load_scenario(n).with_duration(3.0 if observer == "mlnn" else 2.0) for n in names]
    _check_flights(scs, gains[:len(scs)], observer=observer)


def test_an_observer_trip_happens_at_the_same_instant_and_the_flight_goes_on_on_the_fallback():
    """A health threshold tight enough to trip in Case C's gyro noise: each vehicle trips
    when its single-vehicle twin does, then both fly on the fallback estimator."""
    base = load_gains("default")
    tight = dataclasses.replace(base, observer={**base.observer, "health": {"gyro_deviation_rad_s": 0.05,
                                                                           "gyro_deviation_samples": 3}})
    scs = [load_scenario("case_c").with_duration(2.0).with_seed(1)]
    res = _check_flights(scs, [tight], observer="mlnn")
    assert res.observer_trip_cycle is not None and all(c is not None for c in res.observer_trip_cycle)


def test_a_batch_of_different_trajectories_flies_each_its_own_reference():
    """The hover take-off and the circle in one batch: per-vehicle references."""
    scs = [load_scenario(n).with_duration(2.0) for n in ("hover", "nominal")]
    _check_flights(scs, ["default", "default"])


def test_the_batch_refuses_scenarios_that_cannot_share_a_clock():
    a = load_scenario("nominal")
    with pytest.raises(ValueError, match="control_rate_hz"):
        BatchedSimulation([a, a.__class__(**{**a.__dict__, "control_rate_hz": 500.0})])
    with pytest.raises(ValueError, match="start"):
        BatchedSimulation([a, a.with_start("airborne")])
    with pytest.raises(ValueError, match="gain sets"):
        BatchedSimulation([a, a], ["default"] * 3)

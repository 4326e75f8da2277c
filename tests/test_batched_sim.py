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
* a whole flight against the runner (sim_bridge.runner.run_closed_loop, the same vehicle
  alone), in every output mode (``rates``/``attitude`` through the emulated PX4's loops, at
  the control rate and faster), from the ground with and without the take-off phase, on the
  measurements and on the MLNN / single-layer observers, with a link delay, with the
  runner's fallback and the controller's safe setpoint: the true state at every control
  instant and the MSE to 1e-12 relative (FLIGHT_RTOL). The batch runs the runner's kernels
  in the runner's order, so on one machine the states are the same to the bit (measured
  2026-12-24: every difference 0.0) and the MSE differs only by its summation order (a
  running sum against np.mean: ≤ 3.3e-15 relative); the bound leaves room for another
  machine and is far below anything a tuner can see (MSE ~1e-4 m²);
* row i of a batch against the same vehicle alone in a batch of one: to the bit.

Budget: ~15 s for the module on the shared 2-core machine.
"""

from __future__ import annotations

import dataclasses
import math

import numba
import numpy as np
import pytest

from companion.config import ConfigError
from companion.control.gains import Gains, load_gains
from companion.control.ndi_ftsmc import NdiFtsmc
from companion.estimation import build_observer
from companion.messages import Measurement, TrajectoryPoint
from companion.mixer import Mixer, motor_commands_batch
from companion.takeoff import TakeoffSettings
from companion.vehicle import load_vehicle
from sim_bridge.batch import BatchedSimulation
from sim_bridge.dynamics import BatchedQuadrotor, PlantDivergedError, Quadrotor
from sim_bridge.sensors import BatchedSensors
from sim_bridge.wind import BatchedWind
from sim_bridge.runner import delay_line, mse_table, run_closed_loop
from sim_bridge.scenario import load_scenario

FLIGHT_RTOL = 1e-12       # a whole flight's state and scores against the runner's (see above)
FLIGHT_ATOL = 1e-12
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


def _scalar_controller(nominal, gains, observer: str, mode: str = "actuators") -> NdiFtsmc:
    """What make_ndi_ftsmc builds, for a gains name or a Gains object."""
    g = gains if isinstance(gains, Gains) else load_gains(gains)
    if observer == "none":
        return NdiFtsmc(nominal, g, mode, None)
    cfg = dict(g.observer or {})
    cfg["model"] = "slnn_f450" if observer == "slnn" else cfg.get("model", "mlnn_f450")
    return NdiFtsmc(nominal, g, mode, build_observer(cfg, nominal, g.source))


def _runner_kwargs(takeoff=None, inner_rate_hz=None, link_delay_cycles=0) -> dict:
    kw = {"takeoff": takeoff, "inner_rate_hz": inner_rate_hz}
    if link_delay_cycles:
        kw.update(measurement_transform=delay_line(link_delay_cycles), setpoint_transform=delay_line(link_delay_cycles))
    return kw


def _check_flights(scenarios, gains, observer="none", mode="actuators", takeoff=None, inner_rate_hz=None,
                   link_delay_cycles=0, wrap=None):
    """Fly the batch and each vehicle alone through the runner; compare the true state at every
    control instant and the scores. ``wrap(i, controller)``: what the runner flies for vehicle i
    (a test's fault injection; the batch's own is the caller's)."""
    sim = BatchedSimulation(scenarios, gains, observer=observer, output_mode=mode, takeoff=takeoff,
                            inner_rate_hz=inner_rate_hz, link_delay_cycles=link_delay_cycles)
    if wrap is not None:
        wrap(None, sim)
    res = sim.run(record=True)
    assert res.ok.all()
    logs = []
    for i, sc in enumerate(scenarios):
        nominal = sc.nominal_vehicle()
        ctrl = _scalar_controller(nominal, gains[i], observer, mode)
        flown = ctrl if wrap is None else wrap(i, ctrl)
        log = run_closed_loop(sc, flown, nominal, **_runner_kwargs(takeoff, inner_rate_hz, link_delay_cycles))
        logs.append(log)
        assert log.meta["diverged"] is None and log.meta["controller_errors"] == 0
        assert res.fallback_cycles[i] == log.meta["fallback_cycles"] == log.meta["nonfinite_outputs"]
        assert res.safe_setpoint_cycles[i] == ctrl._n_nonfinite
        if observer != "none":
            # the same health verdicts: tripped (or not) in both, at the same control instant
            assert bool(sim.controller.observer.healthy[i]) == bool(ctrl.observer.healthy)
            h = log["est_healthy"]
            trip_scalar = int(np.argmin(h)) if (h < 0.5).any() else None
            trip_batch = res.observer_trip_cycle[i] if res.observer_trip_cycle is not None else None
            assert trip_batch == trip_scalar, (sc.name, trip_batch, trip_scalar)
        ts = log.meta["trajectory_start_s"]
        assert res.trajectory_start_s[i] == ts, (sc.name, res.trajectory_start_s[i], ts)
        ref = _flight_states(log)
        got = res.states[:len(ref), :, i]     # the batch flies on until its last vehicle is done
        assert got.shape == ref.shape
        np.testing.assert_allclose(got, ref, rtol=FLIGHT_RTOL, atol=FLIGHT_ATOL, err_msg=sc.name)
        table = mse_table(log, ts)["true"]
        np.testing.assert_allclose(res.mse_true_paper[i], [table["x"], table["y"], table["z"]], rtol=FLIGHT_RTOL)
    return res, logs


def test_whole_flights_from_the_ground_agree_with_the_single_vehicle_runs():
    """Nominal (from the ground on the circle), Case A and Case C (perturbed plant, wind,
    gusts, noise), the default and the paper gains, 10 s each, in one batch."""
    scs = [load_scenario(n).with_duration(FLIGHT_S) for n in ("nominal", "case_c", "case_a")]
    scs[2] = scs[2].with_seed(7)
    res, _ = _check_flights(scs, ["default", "default", "paper"])
    assert (res.mse_true_ned_m2 > 0).all()


@pytest.mark.parametrize("mode", ["rates", "attitude"])
def test_flights_in_the_px4_modes_agree_with_the_single_vehicle_runs(mode):
    """The setpoints through the emulated PX4's loops (attitude P, rate PID, gyro filters,
    allocator): Case C, nominal and Case A, two gain sets, the take-off phase first."""
    scs = [load_scenario("case_c").with_duration(3.0).with_seed(3), load_scenario("nominal").with_duration(3.0),
           load_scenario("case_a").with_duration(3.0).with_seed(5)]
    res, logs = _check_flights(scs, ["default", "paper", "default"], mode=mode, takeoff=TakeoffSettings())
    assert all(log.meta["output_mode"] == mode for log in logs)
    assert (res.trajectory_start_s > 0).all()


@pytest.mark.parametrize("mode, observer, inner_rate_hz, link_delay_cycles", [
    ("rates", "mlnn", None, 2), ("attitude", "slnn", 500.0, 0), ("actuators", "none", 1000.0, 3)])
def test_the_observer_the_inner_rate_and_the_link_delay_fly_as_in_the_runner(mode, observer, inner_rate_hz,
                                                                              link_delay_cycles):
    """The paper's observer in the PX4 modes, inner loops faster than the control rate (a
    fresh measurement at each inner instant, as SimulatedVehicle takes it) and a HIL link's
    delay of whole cycles each way (the runner's delay_line on measurements and setpoints)."""
    scs = [load_scenario("case_c").with_duration(2.0).with_seed(1), load_scenario("case_b").with_duration(2.0)]
    takeoff = TakeoffSettings() if link_delay_cycles == 2 else None    # the take-off sees the delayed measurement
    _check_flights(scs, ["default", "paper"], observer=observer, mode=mode, takeoff=takeoff,
                   inner_rate_hz=inner_rate_hz, link_delay_cycles=link_delay_cycles)


def test_airborne_flights_agree_with_the_single_vehicle_runs():
    """The paper's set-up: in free flight at the first point, no ground."""
    scs = [load_scenario(n).with_duration(2.0).with_start("airborne") for n in ("nominal", "case_b")]
    _check_flights(scs, ["paper", "default"])
    _check_flights(scs, ["paper", "default"], mode="rates")


@pytest.mark.parametrize("mode", ["actuators", "rates", "attitude"])
def test_row_i_of_a_batch_is_its_own_batch_of_one(mode):
    """Each vehicle of a batch of three flies as the same vehicle alone in a batch of one:
    the same state at every instant, the same scores (the MLNN observer, from the ground)."""
    scs = [load_scenario("case_c").with_duration(1.5).with_seed(2), load_scenario("nominal").with_duration(1.5),
           load_scenario("case_a").with_duration(1.5).with_seed(4)]
    gains = ["default", "paper", "default"]
    kw = {"observer": "mlnn", "output_mode": mode}
    res = BatchedSimulation(scs, gains, **kw).run(record=True)
    for i, sc in enumerate(scs):
        one = BatchedSimulation([sc], [gains[i]], **kw).run(record=True)
        assert np.array_equal(res.states[:one.cycles, :, i], one.states[:, :, 0]), (mode, sc.name)
        for f in ("mse_true_ned_m2", "mse_true_att_rad2", "effort_n2m2", "saturation_fraction", "window_cycles",
                  "trajectory_start_s", "fallback_cycles"):
            assert np.array_equal(getattr(res, f)[i], getattr(one, f)[0]), (mode, sc.name, f)


class _BadSetpoints:
    """The runner's controller for a fault test: ``inner``'s output, its setpoint made
    non-finite at the control cycles in ``bad`` (the runner's fallback then flies)."""

    def __init__(self, inner, bad):
        self.inner, self.bad, self.k = inner, bad, 0
        self.output_mode, self.name = inner.output_mode, inner.name

    def reset(self, meas):
        self.inner.reset(meas)

    def set_landed(self, v):
        self.inner.set_landed(v)

    def update(self, meas, ref):
        out = self.inner.update(meas, ref)
        k, self.k = self.k, self.k + 1
        if k in self.bad:
            sp = out.setpoint
            f = "q" if hasattr(sp, "q") else ("rates_frd_rad_s" if hasattr(sp, "rates_frd_rad_s") else "torque_norm")
            out = dataclasses.replace(out, setpoint=dataclasses.replace(sp, **{f: (math.nan,) * len(getattr(sp, f))}))
        return out


@pytest.mark.parametrize("mode", ["actuators", "rates", "attitude"])
def test_a_setpoint_that_is_not_valid_gets_the_runners_fallback(mode):
    """Vehicle 1's setpoints not finite for 40 cycles (longer than the 0.1 s hold): the last
    good one held 25 cycles, then level at hover thrust through PX4's attitude loop, then its
    own again; vehicle 0 untouched. As the runner flies it, to rounding."""
    bad = set(range(300, 340))

    def wrap(i, obj):
        if i is None:                      # the batch: the same setpoints made non-finite
            rows = obj._setpoint_rows
            count = [0]

            def poisoned(out, vec, thrust, ff):
                rows(out, vec, thrust, ff)
                if count[0] in bad:
                    vec[1] = math.nan
                count[0] += 1
            obj._setpoint_rows = poisoned
            return obj
        return _BadSetpoints(obj, bad) if i == 1 else obj

    scs = [load_scenario("case_c").with_duration(2.0).with_seed(1), load_scenario("case_c").with_duration(2.0)]
    res, logs = _check_flights(scs, ["default", "default"], mode=mode, wrap=wrap)
    assert list(res.fallback_cycles) == [0, 40]
    assert logs[1].meta["fallback_cycles"] == 40


def test_the_safe_setpoint_flies_as_in_the_runner():
    """Vehicle 0's controller gets a non-finite gyro for 10 cycles: it flies its safe setpoint
    (level, hover thrust), counted, then its own again; the vehicle is not stopped, and its
    flight is the runner's (where the controller gets the same measurement)."""
    bad = set(range(200, 210))

    class NanGyro:
        def __init__(self):
            self.k = -1          # the reset's call first

        def __call__(self, m):
            self.k += 1
            return dataclasses.replace(m, gyro_frd_rad_s=(math.nan,) * 3) if self.k in bad else m

    scs = [load_scenario("case_c").with_duration(2.0).with_seed(1), load_scenario("nominal").with_duration(2.0)]
    for mode in ("actuators", "rates"):
        sim = BatchedSimulation(scs, ["default", "default"], output_mode=mode)
        update, count = sim.controller.update, [0]

        def poisoned(t, pos, vel, eul, gyro, *a, **kw):
            if count[0] in bad:
                gyro = gyro.copy()
                gyro[:, 0] = math.nan
            count[0] += 1
            return update(t, pos, vel, eul, gyro, *a, **kw)
        sim.controller.update = poisoned
        res = sim.run(record=True)
        assert res.ok.all() and list(res.safe_setpoint_cycles) == [10, 0] and list(res.fallback_cycles) == [0, 0]
        ctrl = _scalar_controller(scs[0].nominal_vehicle(), "default", "none", mode)
        log = run_closed_loop(scs[0], ctrl, scs[0].nominal_vehicle(), measurement_transform=NanGyro())
        assert ctrl._n_nonfinite == 10 and log.meta["fallback_cycles"] == 0
        np.testing.assert_allclose(res.states[:, :, 0], _flight_states(log), rtol=FLIGHT_RTOL, atol=FLIGHT_ATOL)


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
    res, _ = _check_flights(scs, [tight], observer="mlnn")
    assert res.observer_trip_cycle is not None and all(c is not None for c in res.observer_trip_cycle)


def test_a_batch_of_different_trajectories_flies_each_its_own_reference():
    """The hover take-off and the circle in one batch: per-vehicle references."""
    scs = [load_scenario(n).with_duration(2.0) for n in ("hover", "nominal")]
    _check_flights(scs, ["default", "default"])


def test_the_batch_refuses_what_it_cannot_fly():
    a = load_scenario("nominal")
    with pytest.raises(ValueError, match="control_rate_hz"):
        BatchedSimulation([a, a.__class__(**{**a.__dict__, "control_rate_hz": 500.0})])
    with pytest.raises(ValueError, match="start"):
        BatchedSimulation([a, a.with_start("airborne")])
    with pytest.raises(ValueError, match="gain sets"):
        BatchedSimulation([a, a], ["default"] * 3)
    with pytest.raises(ValueError, match="link_delay_cycles"):
        BatchedSimulation([a], link_delay_cycles=-1)
    with pytest.raises(ConfigError, match="inner_rate_hz"):
        BatchedSimulation([a], inner_rate_hz=300.0)
    with pytest.raises(ValueError, match="bogus"):
        BatchedSimulation([a], output_mode="bogus")

"""A batched simulator: N simulated F450s stepped at once, one kernel call per piece per step.

The same plant, wind, noise, controller and emulated PX4 as the single-vehicle simulation
(:class:`sim_bridge.dynamics.Quadrotor`, :class:`sim_bridge.wind.Wind`,
:class:`sim_bridge.sensors.Sensors`, :class:`sim_bridge.simulation.SimulatedVehicle`,
:func:`sim_bridge.runner.run_closed_loop` with the NDI-FTSMC), so that a tuning trial flies
all its scenarios, seeds and gain sets in one batch:

    sim = BatchedSimulation([load_scenario("nominal"), load_scenario("case_c").with_seed(7)],
                            gains=["default", "paper"])          # on the measurements
    result = sim.run()            # result.mse_true_ned_m2: (N, 3), one row per vehicle
    BatchedSimulation(scenarios, "default", observer="mlnn", output_mode="rates").run()

Every vehicle has its own plant parameters (Cases A–C perturb them), its own wind (mean,
direction, Dryden gusts) and sensor noise, each from that scenario's own seeded streams, so
vehicle i of the batch flies the flight that ``run_closed_loop(scenarios[i], ...)`` flies
(tests/test_batched_sim.py: to rounding, in practice to the bit).

Included: the rigid body with rotors, gyroscopic and motor-reaction torques, drag in the
wind, rotational damping, the motors' first-order lag solved exactly over a step, the
inelastic ground (lift-off test, friction and levelling on the ground, touchdown), the RK4
integrator, the flip/non-finite check (the vehicle is stopped and reported, where the runner's
log ends), the mean wind and the Dryden gusts (exact discretisation, per-vehicle random
streams), the sensor noise (per-vehicle streams); the NDI-FTSMC with per-vehicle gains in any
output mode (``actuators``, ``rates``, ``attitude``) with its safe setpoint, on the batched
MLNN / single-layer observer (``observer="mlnn"``/``"slnn"``, each vehicle adapting its own
network, companion.estimation.observer_batch) or on the measured attitude and gyro
(``observer="none"``, the default: ``NdiFtsmc(observer=None)``); the emulated PX4
(sim_bridge.px4_control.BatchedPx4InnerLoops: gyro filters, attitude P, rate PID, allocator,
or the mixer for an ActuatorTarget) at the inner-loop rate on the measurement of each inner
instant; the take-off phase (companion.takeoff, each vehicle its own); the runner's fallback
for a setpoint that is not valid (the last good one held ``hold_s``, then level at hover
thrust through PX4's attitude loop); a link delay of whole control cycles each way (the
runner's ``delay_line`` on the measurements and the setpoints).

Not included: external forces and torques, the Euler integrator, the test rig, a
``setpoint_transform`` other than the delay (e.g. MAVLink's float32 rounding), flight logs.

State layout: ``x`` is (12, N): rows n, e, d, v_n, v_e, v_d, φ, θ, ψ, p, q, r (SI, NED/FRD);
``omega`` (4, N) the rotor speeds [rad/s] in PX4's order.

The plant, the wind and the sensors are the single vehicle's kernels over N columns
(sim_bridge.dynamics.BatchedQuadrotor, sim_bridge.wind.BatchedWind,
sim_bridge.sensors.BatchedSensors). Measured speed: docs/performance.md, "Batched simulator".
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numba
import numpy as np

from companion import jit
from companion.control import ndi_ftsmc_kernels as K
from companion.control import px4_loops as L
from companion.control.gains import Gains, load_gains
from companion.control.ndi_ftsmc_batch import BatchedNdiFtsmc
from companion.estimation import build_observer
from companion.estimation.observer_batch import BatchedNNObserver
from companion.analysis.metrics import wrap as wrap_angle
from companion.frames import euler_to_quat
from companion.messages import Measurement, OutputMode
from companion.takeoff import Takeoff, TakeoffSettings
from companion.trajectories import Anchor, AnchoredTrajectory
from companion.vehicle import VehicleParams

from .dynamics import BatchedQuadrotor
from .px4_control import BatchedPx4InnerLoops, setpoint_numbers_valid
from .sensors import BatchedSensors
from .simulation import integer_ratio
from .wind import BatchedWind

#: sampled trajectories (BatchedSimulation._trajectory_table), per process
_TRAJECTORY_TABLES: dict = {}


@dataclass
class BatchResult:
    """What a batched flight gives back, one row per vehicle."""

    #: true-state MSE of the position against the reference over the flight, per NED axis [m²] (N, 3)
    mse_true_ned_m2: np.ndarray
    #: the true state at the end (12, N) and the rotor speeds (4, N)
    final_state: np.ndarray
    final_rotor_speeds_rad_s: np.ndarray
    #: False where the plant flipped or went non-finite (the vehicle was stopped there: its
    #: MSE covers the flight up to that instant, as the runner's log ends at a divergence)
    ok: np.ndarray
    #: when a vehicle was stopped [s] (NaN: flew the whole flight)
    stopped_at_s: np.ndarray
    cycles: int
    physics_steps: int
    #: the true state at every control instant (cycles, 12, N), if recorded
    states: np.ndarray | None = None
    times_s: np.ndarray | None = None
    #: with an observer: per vehicle the control cycle at which its health monitor tripped
    #: (None: healthy throughout); the vehicle flew on the fallback estimator from there
    observer_trip_cycle: list | None = None
    # --- what the tuner's objective needs (sim_bridge.tuning.score_batch), over each
    # vehicle's scored window: the trajectory (after its take-off phase, if flown with one),
    # the rows a single-vehicle run would log, up to the vehicle's stop --------------------
    #: true-state attitude MSE against the commanded attitude (φ_d, θ_d, the reference ψ), (N, 3) [rad²]
    mse_true_att_rad2: np.ndarray | None = None
    #: mean |τ|² of the torque the rotors produce [N² m²] (N,)
    effort_n2m2: np.ndarray | None = None
    #: fraction of the window with the controller's tilt, thrust or torque limit active (N,)
    saturation_fraction: np.ndarray | None = None
    #: the vehicle stood on the ground at some instant of the window (N,)
    touched_ground: np.ndarray | None = None
    #: control cycles in the window (N,); a flight that went the whole way has the duration's
    window_cycles: np.ndarray | None = None
    #: when the trajectory's clock started [s] (0 without a take-off phase; NaN: the
    #: take-off phase never ended), and whether the take-off phase timed out (N,)
    trajectory_start_s: np.ndarray | None = None
    takeoff_timed_out: np.ndarray | None = None
    #: per vehicle the control cycles flown on the runner's fallback (the controller's setpoint
    #: was not valid: the runner's meta["fallback_cycles"], = its "nonfinite_outputs" here) and
    #: the safe setpoints the controller flew (non-finite input or command), (N,)
    fallback_cycles: np.ndarray | None = None
    safe_setpoint_cycles: np.ndarray | None = None

    @property
    def mse_true_paper(self) -> np.ndarray:
        """The same MSE in the paper's axes (x east, y north, z up), (N, 3), as mse_table's."""
        return self.mse_true_ned_m2[:, [1, 0, 2]]


class BatchedSimulation:
    """N closed-loop flights (scenario + NDI-FTSMC gains per vehicle) in one batch, as
    ``run_closed_loop(scenario_i, NdiFtsmc(nominal, gains_i, output_mode, observer=None))``.

    The vehicles share the clock: the scenarios must agree on the physics and control rates,
    duration, start (ground or airborne) and nominal vehicle (the controllers' model); they
    may differ in everything else (seed, parameter variation, wind, gusts, noise, trajectory,
    start point).
    """

    def __init__(self, scenarios: Sequence, gains: Gains | str | Sequence[Gains | str] | None = None,
                 vehicle: VehicleParams | None = None, backend: str | None = None,
                 observer: str = "none", takeoff: TakeoffSettings | None = None,
                 output_mode: OutputMode | str = OutputMode.ACTUATORS, inner_rate_hz: float | None = None,
                 link_delay_cycles: int = 0, hold_s: float = 0.1, use_land_detector: bool = True,
                 threads: int = 1):
        """``gains``: one gain set (name, path or :class:`Gains`) for all, or one per scenario.
        ``vehicle``: the controllers' nominal vehicle (default the scenarios'). ``backend``:
        the plant's, wind's and sensors' kernels' (companion.jit). ``observer``: "none" (the
        controller flies on the measured attitude and gyro, ``NdiFtsmc(observer=None)``),
        "mlnn" (the paper's scheme, ``make_ndi_ftsmc(..., variant="mlnn")``: the gains file's
        observer section and model) or "slnn" (the single-layer network). ``takeoff``: the
        take-off phase first, as ``run_closed_loop(..., takeoff=)`` flies it (each vehicle its
        own companion.takeoff.Takeoff, the scalar code itself: its phase ends at its own
        instant, and its trajectory's clock starts there; a ground start only). ``threads``: 1
        (the default) runs every kernel on this thread; more spreads the vehicles of the plant,
        observer and controller kernels over that many of numba's threads (the same numbers:
        the vehicles are independent).

        As ``run_closed_loop``'s arguments of the same names: ``output_mode`` (the controllers'
        setpoints, flown through the emulated PX4, BatchedPx4InnerLoops, at ``inner_rate_hz``,
        default the control rate, on the measurement of that instant, ``landed`` the plant's
        ground contact if ``use_land_detector``), ``hold_s`` (the fallback's hold of the last
        good setpoint). ``link_delay_cycles``: a transport delay of that many control cycles
        each way between controller and vehicle, the runner's ``measurement_transform=
        delay_line(n), setpoint_transform=delay_line(n)`` (a HIL session's link)."""
        scenarios = list(scenarios)
        if not scenarios:
            raise ValueError("a batch needs at least one scenario")
        s0 = scenarios[0]
        for name in ("physics_rate_hz", "control_rate_hz", "duration_s", "start", "integrator"):
            vals = {getattr(s, name) for s in scenarios}
            if len(vals) != 1:
                raise ValueError(f"the batch's scenarios must share {name}, got {sorted(map(str, vals))}")
        if s0.integrator != "rk4":
            raise ValueError("the batched simulator integrates with RK4 only")
        nominal = vehicle if vehicle is not None else s0.nominal_vehicle()
        if vehicle is None and len({s.vehicle for s in scenarios}) != 1:
            raise ValueError("the batch's scenarios must name the same vehicle (the controllers' model)")
        self.scenarios = scenarios
        self.n = n = len(scenarios)
        if not 1 <= int(threads) <= numba.config.NUMBA_NUM_THREADS:
            raise ValueError(f"threads must be from 1 to numba's {numba.config.NUMBA_NUM_THREADS} "
                             f"(NUMBA_NUM_THREADS), got {threads!r}")
        self.threads = int(threads)
        self.nominal = nominal
        self.physics_dt_s = 1.0 / s0.physics_rate_hz
        self.control_dt_s = 1.0 / s0.control_rate_hz
        self.steps_per_cycle = integer_ratio(s0.physics_rate_hz, s0.control_rate_hz, "physics_rate_hz",
                                             "control_rate_hz", s0.source)
        self.airborne = s0.start == "airborne"
        self.n_cycles = round(float(s0.duration_s) * s0.control_rate_hz)
        self.plant = BatchedQuadrotor([s.plant_params(nominal) for s in scenarios], self.physics_dt_s,
                                      pos_ned_m=[s.initial["pos_ned_m"] for s in scenarios],
                                      yaw_rad=[s.initial["yaw_rad"] for s in scenarios],
                                      ground=not self.airborne, backend=backend, parallel=self.threads > 1)
        self.wind = BatchedWind([s.wind for s in scenarios],
                                [s.rng("wind") if s.wind.get("gusts") else None for s in scenarios], backend)
        self.sensors = BatchedSensors([s.noise for s in scenarios], [s.rng("sensors") for s in scenarios], backend)
        self.observer_variant = observer
        if takeoff is not None and self.airborne:
            raise ValueError("a take-off phase needs a start on the ground, not start: airborne")
        self.takeoff = takeoff
        self.output_mode = OutputMode(output_mode)
        src = s0.source
        self.inner_rate_hz = float(inner_rate_hz) if inner_rate_hz is not None else float(s0.control_rate_hz)
        self.steps_per_inner = integer_ratio(s0.physics_rate_hz, self.inner_rate_hz, "physics_rate_hz",
                                             "inner_rate_hz", src)
        integer_ratio(self.inner_rate_hz, s0.control_rate_hz, "inner_rate_hz", "control_rate_hz", src)
        if isinstance(link_delay_cycles, bool) or int(link_delay_cycles) != link_delay_cycles or link_delay_cycles < 0:
            raise ValueError(f"link_delay_cycles must be an integer >= 0, got {link_delay_cycles!r}")
        self.link_delay_cycles = int(link_delay_cycles)
        if not (math.isfinite(hold_s) and hold_s >= 0.0):
            raise ValueError(f"hold_s must be >= 0 and finite, got {hold_s!r}")
        self.hold_cycles = max(0, int(round(hold_s * s0.control_rate_hz)))
        self.use_land_detector = bool(use_land_detector)
        par = self.threads > 1
        obs = None if observer == "none" else BatchedNNObserver(self._observers(gains, nominal, observer),
                                                                parallel=par)
        self.controller = BatchedNdiFtsmc(nominal, gains, n, observer=obs, output_mode=self.output_mode,
                                          parallel=par)
        # PX4 is configured for the nominal airframe (SimulatedVehicle: its mixer and hover
        # thrust from the vehicle file, not from the perturbed plant)
        self.inner = BatchedPx4InnerLoops(nominal, n, self.inner_rate_hz, backend=backend)
        self.backend = backend
        self._quats = jit.select(_quats_from_euler, backend)
        # one reference per distinct trajectory (sampled once per control instant)
        keys: dict[str, int] = {}
        self._traj_of = np.empty(n, dtype=int)
        self._trajs = []
        self._traj_keys: list[str] = []
        for i, s in enumerate(scenarios):
            key = repr(sorted(s.trajectory.items()))
            if key not in keys:
                keys[key] = len(self._trajs)
                self._trajs.append(s.make_trajectory())
                self._traj_keys.append(key)
            self._traj_of[i] = keys[key]

    def _observers(self, gains, nominal: VehicleParams, variant: str) -> list:
        """One NNObserver per vehicle as make_ndi_ftsmc builds it (one per distinct gain set:
        the batch copies their pre-trained weights)."""
        if variant not in ("mlnn", "slnn"):
            raise ValueError(f"observer must be none, mlnn or slnn, got {variant!r}")
        if gains is None or isinstance(gains, (Gains, str)):
            gains = [gains] * self.n
        if len(gains) != self.n:
            raise ValueError(f"{len(gains)} gain sets for {self.n} vehicles")
        built: dict = {}
        out = []
        for g in gains:
            key = g if isinstance(g, str) or g is None else id(g)
            if key not in built:
                gg = g if isinstance(g, Gains) else load_gains(g)
                cfg = dict(gg.observer or {})
                if variant == "slnn":
                    cfg["model"] = "slnn_f450"
                else:
                    cfg.setdefault("model", "mlnn_f450")
                built[key] = build_observer(cfg, nominal, gg.source)
            out.append(built[key])
        return out

    def _reference(self, t_s: float):
        """The references at ``t_s``: position, velocity, acceleration as (3, 1) when the batch
        flies one trajectory, else (3, N); yaw and yaw rate as floats or (N,)."""
        pts = [tr.sample(t_s) for tr in self._trajs]
        if len(pts) == 1:
            p = pts[0]
            return (np.array(p.pos_ned_m)[:, None], np.array(p.vel_ned_m_s)[:, None],
                    np.array(p.acc_ned_m_s2)[:, None], p.yaw_rad, p.yaw_rate_rad_s)
        idx = self._traj_of
        return (np.array([p.pos_ned_m for p in pts]).T[:, idx], np.array([p.vel_ned_m_s for p in pts]).T[:, idx],
                np.array([p.acc_ned_m_s2 for p in pts]).T[:, idx], np.array([p.yaw_rad for p in pts])[idx],
                np.array([p.yaw_rate_rad_s for p in pts])[idx])

    def _trajectory_table(self, j: int, n: int) -> tuple:
        """Trajectory j sampled at k·dt for k < n (the instants a take-off flight samples it
        at, counted from its own start): pos, vel, acc (n, 3), yaw, yaw rate (n,). Kept per
        process (a tuner flies the same trajectories trial after trial)."""
        key = (self._traj_keys[j], self.control_dt_s, n)
        tab = _TRAJECTORY_TABLES.get(key)
        if tab is None:
            tr = self._trajs[j]
            pts = [tr.sample(k * self.control_dt_s) for k in range(n)]
            tab = (np.array([p.pos_ned_m for p in pts]), np.array([p.vel_ned_m_s for p in pts]),
                   np.array([p.acc_ned_m_s2 for p in pts]), np.array([p.yaw_rad for p in pts]),
                   np.array([p.yaw_rate_rad_s for p in pts]))
            if len(_TRAJECTORY_TABLES) > 16:
                _TRAJECTORY_TABLES.clear()
            _TRAJECTORY_TABLES[key] = tab
        return tab

    def _takeoffs(self) -> tuple[list, np.ndarray]:
        """Each vehicle's take-off (run_closed_loop's: the trajectory anchored at the start
        point, lifted ``height_m``, no heading change) and its trajectory's offset (3, N)."""
        s = self.takeoff
        tos, offsets = [], np.zeros((3, self.n))
        for i in range(self.n):
            base = self._trajs[self._traj_of[i]]
            first = base.sample(0.0)
            p0 = self.plant.x[0:3, i].tolist()
            anchor = Anchor(p0[0], p0[1], p0[2], first.yaw_rad, first, keep_heading=False, lift_m=s.height_m)
            tos.append(Takeoff(AnchoredTrajectory(base, anchor).sample(0.0), p0[2], 0.0, s))
            offsets[:, i] = anchor.offset_ned_m
        return tos, offsets

    def run(self, n_cycles: int | None = None, record: bool = False,
            progress: Callable[[float], None] | None = None) -> BatchResult:
        """Fly ``n_cycles`` control periods of the trajectory (default the scenarios'
        duration; with a take-off phase each vehicle flies it first, for as long as its own
        take-off lasts). ``record``: keep the true state at every control instant (memory:
        cycles × 12 × N floats). ``progress``: called with the simulated time [s] every
        simulated second (it may raise to abandon the flight: a tuner's stop request)."""
        plant, wind, sensors, ctrl = self.plant, self.wind, self.sensors, self.controller
        n = self.n
        n_traj = self.n_cycles if n_cycles is None else int(n_cycles)
        dt = self.control_dt_s
        to_s = self.takeoff
        if to_s is not None:
            tos, offsets = self._takeoffs()
            tabs = [self._trajectory_table(j, max(1, n_traj)) for j in range(len(self._trajs))]
            tab_pos, tab_vel, tab_acc = (np.stack([t[c] for t in tabs]) for c in range(3))
            tab_yaw, tab_yaw_rate = (np.stack([t[c] for t in tabs]) for c in (3, 4))
            # the take-off's own length is not known in advance: its timeout bounds it (runner)
            n_max = n_traj + int(math.ceil((to_s.climb_time_s + to_s.timeout_s + 1.0) * self.scenarios[0].control_rate_hz))
            k_start = np.full(n, -1)
        else:
            n_max = n_traj
            k_start = np.zeros(n, dtype=int)
        meas = sensors.measure(plant.x)
        ctrl.reset(meas[0:3], plant.t_s, in_air=self.airborne, euler_rad=meas[6:9], gyro_rad_s=meas[9:12])
        sq = np.zeros((3, n))
        sq_att = np.zeros((3, n))
        counted = np.zeros(n)
        counted_att = np.zeros((3, n))
        effort = np.zeros(n)
        saturated = np.zeros(n)
        touched = np.zeros(n, dtype=bool)
        states = np.empty((n_max, 12, n)) if record else None
        spc, spi = self.steps_per_cycle, self.steps_per_inner
        obs = ctrl.observer
        if self.threads > 1:
            numba.set_num_threads(self.threads)     # this thread's parallel kernels from now on
        trip_cycle = np.full(n, -1)
        flown = 0
        per_second = max(1, round(1.0 / dt))
        # the setpoints as the emulated PX4 takes them, one row per vehicle, through the delay
        # line (slot k % (d + 1) holds cycle k's): kind (px4_loops.MODE_*), vector, thrust, yaw ff
        d = self.link_delay_cycles
        sp_mode = np.empty((d + 1, n), dtype=np.int64)
        sp_vec = np.zeros((d + 1, n, 4))
        sp_thrust = np.zeros((d + 1, n))
        sp_ff = np.zeros((d + 1, n))
        # the measurements (and their instants) the controller gets, through the delay line
        meas_ring: list = [meas] + [None] * d
        t_ring = [plant.t_s] + [0.0] * d
        fb = _Fallback(n, self.hold_cycles, _MODE[self.output_mode], float(self.inner.hover_thrust[0]), self.backend)
        inner = self.inner
        quat = np.zeros((n, 4))
        quat[:, 0] = 1.0
        attitude_mode = self.output_mode is OutputMode.ATTITUDE
        landed = np.zeros(n, dtype=bool)
        for k in range(n_max):
            t_k = k * dt
            if progress is not None and k % per_second == 0:
                progress(t_k)
            if d:
                slot = max(0, k - d) % (d + 1)
                cm, ct = meas_ring[slot], t_ring[slot]
            else:
                cm, ct = meas, plant.t_s
            if to_s is None:
                rp, rv, ra, yaw, yaw_rate = self._reference(t_k)
                running = None
            else:
                for i in np.flatnonzero(k_start < 0):
                    mi = cm[:, i].tolist()
                    if tos[i].update(Measurement(ct, tuple(mi[6:9]), tuple(mi[9:12]), tuple(mi[0:3]),
                                                 tuple(mi[3:6]))):
                        k_start[i] = k
                started = k_start >= 0
                jk = k - k_start
                running = started & (jk < n_traj)
                # the runner stops a flight n_traj cycles after its trajectory started
                if not ((running | ~started) & plant.alive).any():
                    break
                jj = np.clip(jk, 0, max(0, n_traj - 1))
                tj = self._traj_of
                rp = tab_pos[tj, jj].T + offsets
                rv = tab_vel[tj, jj].T.copy()
                ra = tab_acc[tj, jj].T.copy()
                yaw = tab_yaw[tj, jj]
                yaw_rate = tab_yaw_rate[tj, jj]
                for i in np.flatnonzero(~started):
                    r = tos[i].reference(t_k)
                    rp[:, i], rv[:, i], ra[:, i] = r.pos_ned_m, r.vel_ned_m_s, r.acc_ned_m_s2
                    yaw[i], yaw_rate[i] = r.yaw_rad, r.yaw_rate_rad_s
            x = plant.x
            if record:
                states[k] = x
            flown = k + 1
            # the true-state error of this row (runner: state at t_k against ref(t_k))
            alive = plant.alive
            win = alive if running is None else alive & running
            err = rp - x[0:3]
            sq += np.where(win, err * err, 0.0)
            counted += win
            # the torque the rotors produce at t_k (Quadrotor.wrench: the allocation times Ω²)
            tq = plant.wrench()[1:4]
            effort += np.where(win, tq[0] * tq[0] + tq[1] * tq[1] + tq[2] * tq[2], 0.0)
            touched |= win & plant.on_ground
            out = ctrl.update(ct, cm[0:3], cm[3:6], cm[6:9], cm[9:12], rp, rv, ra, yaw, yaw_rate)
            sig = ctrl.signal
            yaw_n = np.broadcast_to(yaw, (n,))
            cmd = np.stack((sig("phi_d"), sig("theta_d"), yaw_n))
            ea = wrap_angle(cmd - x[6:9])
            ok_att = win & np.isfinite(ea)
            sq_att += np.where(ok_att, ea * ea, 0.0)
            counted_att += ok_att
            saturated += win & ((sig("tilt_limited") != 0.0) | (sig("thrust_limited") != 0.0)
                                | (sig("torque_limited") != 0.0))
            if obs is not None:
                trip_cycle[~obs.healthy & (trip_cycle < 0)] = k
            # this cycle's setpoint into its slot of the delay line (the runner's fallback where
            # it is not valid), then the one that arrives now flown over the period
            w = k % (d + 1)
            self._setpoint_rows(out, sp_vec[w], sp_thrust[w], sp_ff[w])
            fb.apply(sp_mode[w], sp_vec[w], sp_thrust[w], sp_ff[w], yaw_n)
            a = max(0, k - d) % (d + 1)
            mode_a, vec_a, thr_a, ff_a = sp_mode[a], sp_vec[a], sp_thrust[a], sp_ff[a]
            # PX4's attitude loop needs the measured attitude as a quaternion (only it: the
            # rates and actuators kinds leave it alone)
            need_quat = attitude_mode or bool((mode_a == L.MODE_ATTITUDE).any())
            for i in range(spc):
                if i % spi == 0:
                    if i > 0:
                        meas = sensors.measure(plant.x)
                    if need_quat:
                        self._quats(meas[6:9], quat)
                    if self.use_land_detector:
                        landed[:] = plant.on_ground
                    u = inner.motor_commands(plant.t_s, mode_a, np.ascontiguousarray(meas[9:12].T), vec_a, thr_a,
                                             quat=quat, yaw_rate_ff_rad_s=ff_a, landed=landed)
                    plant.set_commands(u.T)
                plant.step(wind.sample(plant.t_s, plant.x))
            meas = sensors.measure(plant.x)
            if d:
                meas_ring[(k + 1) % (d + 1)] = meas
                t_ring[(k + 1) % (d + 1)] = plant.t_s
        ok = plant.alive
        with np.errstate(invalid="ignore", divide="ignore"):
            mse = (sq / counted).T
            mse_att = (sq_att / counted_att).T
            eff = effort / counted
            sat = saturated / counted
        trips = None if obs is None else [int(c) if c >= 0 else None for c in trip_cycle]
        if to_s is not None:
            t_start = np.where(k_start >= 0, k_start * dt, np.nan)
            timed_out = np.array([t.timed_out for t in tos])
        else:
            t_start, timed_out = np.zeros(n), np.zeros(n, dtype=bool)
        if record:
            states = states[:flown]
        times = np.arange(flown) * dt if record else None
        return BatchResult(mse, plant.x.copy(), plant.omega.copy(), ok, plant.diverged_at_s.copy(),
                           flown, plant.steps, states, times, trips, mse_att, eff, sat, touched,
                           counted.astype(int), t_start, timed_out, fb.cycles.copy(),
                           ctrl.signals["nonfinite_count"].astype(int))

    def _setpoint_rows(self, out: np.ndarray, vec: np.ndarray, thrust: np.ndarray, ff: np.ndarray) -> None:
        """The controllers' setpoints of this cycle as the emulated PX4 takes them, from
        BatchedNdiFtsmc.update's ``out``: ``vec`` (N, 4) the torque_norm, the rates or the
        quaternion, ``thrust`` (N,), ``ff`` (N,) the attitude setpoint's yaw-rate feed-forward."""
        mode = self.output_mode
        if mode is OutputMode.ACTUATORS:
            v, t = self.controller.setpoint
            vec[:] = v.T
            thrust[:] = t
            ff[:] = 0.0
        elif mode is OutputMode.RATES:
            vec[:, 0:3] = out[0:3].T
            vec[:, 3] = 0.0
            thrust[:] = out[3]
            ff[:] = 0.0
        else:
            vec[:] = out[0:4].T
            thrust[:] = out[4]
            ff[:] = out[5]


_MODE = {OutputMode.ACTUATORS: L.MODE_ACTUATORS, OutputMode.RATES: L.MODE_RATES, OutputMode.ATTITUDE: L.MODE_ATTITUDE}


class _Fallback:
    """The runner's rule for a setpoint that is not valid (sim_bridge.px4_control.
    setpoint_is_valid), per vehicle: the last good one held for up to ``hold_cycles``, then
    (or with none yet) level at the reference's yaw and PX4's hover thrust through the
    attitude loop. ``cycles`` counts each vehicle's fallback cycles."""

    def __init__(self, n: int, hold_cycles: int, mode: int, hover_thrust: float, backend: str | None = None):
        self._check = jit.select(_check_setpoints, backend)
        self.hold = hold_cycles
        self.mode = mode
        self.hover = hover_thrust
        self.cycles = np.zeros(n, dtype=np.int64)
        self.bad_run = np.zeros(n, dtype=np.int64)
        self.has_good = np.zeros(n, dtype=bool)
        self.good_vec = np.zeros((n, 4))
        self.good_thrust = np.zeros(n)
        self.good_ff = np.zeros(n)
        self.ok = np.zeros(n, dtype=np.bool_)

    def apply(self, mode: np.ndarray, vec: np.ndarray, thrust: np.ndarray, ff: np.ndarray, yaw: np.ndarray) -> None:
        """Check this cycle's setpoints (the controllers', in ``vec``/``thrust``/``ff``) and
        replace the invalid ones in place; ``mode`` gets each row's kind."""
        ok = self.ok
        if self._check(self.mode, mode, vec, thrust, ff, ok, self.has_good, self.bad_run, self.good_vec,
                            self.good_thrust, self.good_ff) == 0:
            return
        for i in np.flatnonzero(~ok):
            self.cycles[i] += 1
            if self.has_good[i] and self.bad_run[i] <= self.hold:
                vec[i], thrust[i], ff[i] = self.good_vec[i], self.good_thrust[i], self.good_ff[i]
            else:
                mode[i] = L.MODE_ATTITUDE
                vec[i] = euler_to_quat(0.0, 0.0, float(yaw[i]))
                thrust[i] = self.hover
                ff[i] = 0.0


def _check_setpoints(kind, mode, vec, thrust, ff, ok, has_good, bad_run, good_vec, good_thrust, good_ff):
    """Each row's setpoint valid or not, as sim_bridge.px4_control.setpoint_is_valid judges the
    message (every number finite, an attitude quaternion with a direction) → ``ok``; a valid
    one kept as the row's last good one (``bad_run`` 0), an invalid one's run counted. ``mode``
    ← ``kind``. Returns the number of invalid rows."""
    n_bad = 0
    for i in range(vec.shape[0]):
        mode[i] = kind
        v = vec[i]
        good = setpoint_numbers_valid(kind, v[0], v[1], v[2], v[3], thrust[i], ff[i])
        ok[i] = good
        if good:
            has_good[i] = True
            bad_run[i] = 0
            for j in range(4):
                good_vec[i, j] = v[j]
            good_thrust[i] = thrust[i]
            good_ff[i] = ff[i]
        else:
            bad_run[i] += 1
            n_bad += 1
    return n_bad


_check_setpoints = jit.njit_cached("int64(int64, int64[::1], float64[:, ::1], float64[::1], float64[::1], boolean[::1], "
                                   "boolean[::1], int64[::1], float64[:, ::1], float64[::1], float64[::1])")(
    _check_setpoints)


def _quats_from_euler(eul, q):
    """q (N, 4) ← the attitude quaternions of the Euler angles ``eul`` (3, N), as the
    simulated sensors make the measurement's (companion.frames.euler_to_quat)."""
    for i in range(q.shape[0]):
        a0, a1, a2, a3 = euler_to_quat(eul[0, i], eul[1, i], eul[2, i])
        q[i, 0] = a0
        q[i, 1] = a1
        q[i, 2] = a2
        q[i, 3] = a3


_quats_from_euler = jit.njit_cached("void(float64[:, :], float64[:, ::1])")(_quats_from_euler)

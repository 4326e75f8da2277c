"""A trial's flights and their objective: one flight flown (by the in-process runner, or many
at once by the batched simulator) and scored, and a trial's value made of its flights' values."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from companion.analysis.metrics import AXES, mse_table
from companion.control import registry
from companion.flightlog import FlightLog
from companion.messages import OutputMode
from companion.takeoff import TakeoffSettings
from companion.vehicle import load_vehicle

from ..runner import delay_line, run_closed_loop
from ..scenario import load_scenario
from .space import BATCH_OBSERVER, Objective, TuningSpace


SATURATION_SIGNALS = ("tilt_limited", "thrust_limited", "torque_limited")


def score_flight(log: FlightLog, objective: Objective) -> dict:
    """The objective of one flight, with its parts. The window is the trajectory (from
    ``meta["trajectory_start_s"]``, after the take-off phase) to the end, as sim-bridge evaluate
    scores it. MSE from companion.analysis.metrics (true state, eq. 43); effort = mean of
    |tau|^2 of the torque the rotors produce [N^2 m^2]; saturation = fraction of the window
    with a tilt, thrust or torque limit active."""
    meta = log.meta or {}
    t_start = meta.get("trajectory_start_s")
    n = len(log)
    expected = round(float(meta.get("duration_s", 0.0)) * float(meta.get("control_rate_hz", 1.0)))
    t0 = 0.0 if t_start is None else float(t_start)
    t = log["t"] if n else np.zeros(0)
    window = t >= t0 - 1e-9
    n_window = int(window.sum())
    reasons = []
    if meta.get("diverged"):
        reasons.append("diverged " + str(meta["diverged"]).splitlines()[0])
    if t_start is None:
        reasons.append("the take-off never ended")
    if n_window < expected - 1:
        reasons.append(f"ended after {n_window} of {expected} cycles")
    if n_window and bool((log["on_ground"][window] > 0.5).any()):
        reasons.append("touched the ground during the trajectory")
    mse = {a: None for a in AXES}
    if n_window:
        mse = dict(mse_table(log, t0)["true"])
    effort = float(np.mean(np.sum(log["wrench"][window, 1:4] ** 2, axis=1))) if n_window else 0.0
    sat = np.zeros(n_window, dtype=bool)
    for s in SATURATION_SIGNALS:
        if s in log.signals and n_window:
            sat |= np.nan_to_num(log.signals[s][window]) > 0.5
    saturation = float(sat.mean()) if n_window else 1.0
    trips = []
    for k in ("fallback_cycles", "nonfinite_outputs", "controller_errors"):
        if meta.get(k):
            trips.append(f"{k} {meta[k]}")
    oh = log.signals.get("observer_healthy")
    if oh is not None and n and bool((np.nan_to_num(oh, nan=1.0) < 0.5).any()):
        trips.append("observer health monitor tripped")
    return _score(mse, effort, saturation, reasons, trips, objective)


def _score(mse: dict, effort: float, saturation: float, reasons: list, trips: list, objective: Objective) -> dict:
    """One flight's objective from its parts (score_flight's and score_batch's): a weighted
    MSE or the torque that is not finite is a crash reason too."""
    weighted = 0.0
    for a, w in objective.mse_weights.items():
        v = mse.get(a)
        if w > 0.0:
            if v is None or not math.isfinite(v):
                reasons.append(f"MSE {a} not finite")
            else:
                weighted += w * v
    if not math.isfinite(effort):
        effort = 0.0
        reasons.append("torque not finite")
    crashed = bool(reasons)
    value = (weighted + objective.effort_weight * effort + objective.saturation_weight * saturation
             + (objective.crash_penalty if crashed else 0.0) + (objective.trip_penalty if trips else 0.0))
    return {"value": float(value), "mse": mse, "weighted_mse": weighted, "effort_n2m2": effort,
            "saturation_fraction": saturation, "crashed": crashed, "crash_reasons": reasons,
            "tripped": bool(trips), "trip_reasons": trips}


def score_batch(res, i: int, objective: Objective, expected_cycles: int) -> dict:
    """The objective of vehicle ``i`` of a batched flight (sim_bridge.batch.BatchResult), as
    :func:`score_flight` scores the same flight from the runner's log (tests/test_tuning.py:
    the same numbers to rounding)."""
    reasons = []
    if not bool(res.ok[i]):
        reasons.append(f"stopped at t = {float(res.stopped_at_s[i]):.3f} s (the plant flipped or went "
                       "non-finite)")
    if not math.isfinite(float(res.trajectory_start_s[i])):
        reasons.append("the take-off never ended")
    n_window = int(res.window_cycles[i])
    if n_window < expected_cycles - 1:
        reasons.append(f"ended after {n_window} of {expected_cycles} cycles")
    if bool(res.touched_ground[i]):
        reasons.append("touched the ground during the trajectory")
    mse = {a: None for a in AXES}
    if n_window:
        vals = list(res.mse_true_paper[i]) + list(res.mse_true_att_rad2[i])
        mse = {a: float(v) for a, v in zip(AXES, vals)}
    effort = float(res.effort_n2m2[i]) if n_window else 0.0
    saturation = float(res.saturation_fraction[i]) if n_window else 1.0
    trips = []
    fallback = int(res.fallback_cycles[i])
    if fallback:   # the runner's fallback: each cycle a setpoint that was not valid
        trips += [f"fallback_cycles {fallback}", f"nonfinite_outputs {fallback}"]
    if res.observer_trip_cycle is not None and res.observer_trip_cycle[i] is not None:
        trips.append("observer health monitor tripped")
    return _score(mse, effort, saturation, reasons, trips, objective)


@dataclass(frozen=True)
class FlightJob:
    """One flight: a gains file on a scenario and seed (picklable, for a process pool)."""

    gains_path: str
    scenario: str
    seed: int
    duration_s: float | None
    controller: str
    output_mode: str
    takeoff: bool
    #: control cycles of link delay each way (sim_bridge.runner.delay_line)
    link_delay_cycles: int = 0


def fly(job: FlightJob) -> FlightLog:
    """Fly one job with the registry's controller (the objects sim-bridge evaluate flies)."""
    sc = load_scenario(job.scenario)
    if job.duration_s is not None:
        sc = sc.with_duration(job.duration_s)
    sc = sc.with_seed(job.seed)
    vehicle = load_vehicle(sc.vehicle)
    ctrl = registry.make_controller(job.controller, vehicle, job.gains_path, OutputMode(job.output_mode))
    takeoff = TakeoffSettings() if job.takeoff and not sc.airborne else None
    d = job.link_delay_cycles
    link = {"measurement_transform": delay_line(d), "setpoint_transform": delay_line(d)} if d else {}
    return run_closed_loop(sc, ctrl, vehicle, takeoff=takeoff, **link)


def fly_batch(jobs: Sequence[FlightJob], objective: Objective,
              progress: Callable[[float], None] | None = None) -> list[dict]:
    """Fly the jobs in one batch (sim_bridge.batch: the same plant, wind, noise, controller,
    observer, emulated PX4, take-off and link delay as :func:`fly`) and score each, in order.
    The jobs must share the controller, the output mode, the take-off setting and the delay."""
    from ..batch import BatchedSimulation

    if not jobs:
        return []
    j0 = jobs[0]

    def shared(j):
        return j.controller, j.output_mode, j.takeoff, j.link_delay_cycles
    if any(shared(j) != shared(j0) for j in jobs):
        raise ValueError("a batch's flights must share the controller, the output mode, the take-off setting and "
                         "the link delay")
    if j0.controller not in BATCH_OBSERVER:
        raise ValueError(f"the batch flies {', '.join(BATCH_OBSERVER)}, got {j0.controller}")
    scs = []
    for job in jobs:
        sc = load_scenario(job.scenario)
        if job.duration_s is not None:
            sc = sc.with_duration(job.duration_s)
        scs.append(sc.with_seed(job.seed))
    takeoff = TakeoffSettings() if j0.takeoff and not scs[0].airborne else None
    sim = BatchedSimulation(scs, gains=[j.gains_path for j in jobs], observer=BATCH_OBSERVER[j0.controller],
                            takeoff=takeoff, output_mode=j0.output_mode, link_delay_cycles=j0.link_delay_cycles)
    res = sim.run(progress=progress)
    return [score_batch(res, i, objective, sim.n_cycles) for i in range(len(jobs))]


def trial_flights(space: TuningSpace, gains_path: str) -> list[FlightJob]:
    """A trial's flights in their fixed order (the pruner compares trials flight by flight);
    a scenario without random streams is flown once, with its own seed."""
    jobs = []
    for name in space.scenarios:
        sc = load_scenario(name)
        seeds = space.seeds if sc.uses_seed else (sc.seed,)
        jobs += [FlightJob(gains_path, name, int(s), space.duration_s, space.controller, space.output_mode,
                           space.takeoff, space.link_delay_cycles) for s in seeds]
    return jobs


def flight_key(job: FlightJob) -> str:
    return f"{job.scenario}/{job.seed}"


def trial_value(objective: Objective, flights: Sequence[tuple[FlightJob, float]],
                base: dict[str, float] | None = None) -> float:
    """A trial's value from its flights' objectives (those flown so far, for the pruner):
    each divided by the base gains' on the same flight if ``base`` is given (a base that
    scored 0 divides nothing), then ``objective.aggregate``: the mean over the flights, the
    mean over the scenarios of each one's mean, or the worst scenario's mean."""
    vals = []
    for job, v in flights:
        b = base.get(flight_key(job)) if base else None
        vals.append((job.scenario, v / b if b is not None and b > 0.0 and math.isfinite(b) else v))
    if objective.aggregate == "flights":
        return float(np.mean([v for _, v in vals]))
    per: dict[str, list[float]] = {}
    for name, v in vals:
        per.setdefault(name, []).append(v)
    means = [float(np.mean(v)) for v in per.values()]
    return float(np.mean(means)) if objective.aggregate == "scenarios" else float(max(means))

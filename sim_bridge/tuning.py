"""``sim-bridge tune``: tune the NDI-FTSMC gains with Optuna on the in-process runner.

    sim-bridge tune --space configs/tuning/case_c.yaml [--trials N] [--workers N]
                    [--storage URL] [--study NAME] [--timeout S] [--out DIR]
                    [--compare-seeds N] [--no-compare]

The space file (``configs/tuning/*.yaml``, format in docs/tuning.md) names the gains to tune
and their ranges (log or linear), the base gains file the others come from, the flights of a
trial (scenarios x seeds, flown by :func:`sim_bridge.runner.run_closed_loop` with the same
controller objects as ``sim-bridge evaluate`` and ``companion fly``) and the objective: per
flight, the weighted true-state eq. 43 MSE per axis over the trajectory, the control effort,
the time at a limit, and a penalty for a crash or a safety trip; a trial's value is the mean
over its flights. After every flight the running mean is reported to the pruner (Optuna's
MedianPruner), which stops a trial that is already worse than the median of the trials before
it at the same flight.

The study lives in an Optuna storage: by default an SQLite file ``DIR/study.db``
(``--storage sqlite:///PATH``), or a PostgreSQL URL (``postgresql://user@host:port/db``) that
many processes and machines share, or a journal file (``journal:PATH``). Run the same command
again (same storage and study name) and the study continues: ``--trials N`` is the number of
finished (complete or pruned) trials the study should reach, counting those already in it.
``--workers N`` starts N processes, each running ``study.optimize`` against the storage.

At the end it writes, in DIR: ``gains.yaml`` (the best trial's gains, a header saying how
they were made; it loads with companion.control.gains), ``report.md`` (best trials, parameter
importances, the comparison), ``convergence.png``, ``importances.png``, ``trials.csv``,
``comparison.json`` and the winner's tracking plots (``winner/``). The comparison flies the
winner and the space file's ``compare.gains`` (default: today's default and the paper preset)
on ``compare.scenarios`` x ``compare.seeds`` and scores them with the same objective.

The flight stack never imports this (``companion`` carries no simulator), hence
``sim-bridge tune`` rather than the issue's ``companion tune``.
"""

from __future__ import annotations

import argparse
import copy
import csv
import datetime as _dt
import logging
import math
import multiprocessing
import os
import signal
import socket
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from companion import jsonio
from companion.analysis.metrics import AXES, mse_table
from companion.config import ConfigError, Field, Schema, load_yaml, resolve_config_path
from companion.control import registry
from companion.control.gains import (
    ATTITUDE_SCHEMA,
    LIMITS_SCHEMA,
    MODEL_SCHEMA,
    POSITION_SCHEMA,
    load_gains,
)
from companion.flightlog import FlightLog
from companion.messages import OutputMode
from companion.progress import Progress
from companion.takeoff import TakeoffSettings
from companion.vehicle import load_vehicle

from .runner import run_closed_loop
from .scenario import load_scenario

# ---------------------------------------------------------------------------------------
# the space file
# ---------------------------------------------------------------------------------------

#: sections of a gains file whose numbers can be tuned, with their schema and axis names
TUNABLE_SECTIONS: dict[str, tuple[Schema, tuple[str, ...] | None]] = {
    "position": (POSITION_SCHEMA, ("north", "east", "down")),
    "position_px4_modes": (POSITION_SCHEMA, ("north", "east", "down")),
    "attitude": (ATTITUDE_SCHEMA, ("roll", "pitch", "yaw")),
    "attitude_px4_modes": (ATTITUDE_SCHEMA, ("roll", "pitch", "yaw")),
    "limits": (LIMITS_SCHEMA, None),
    "model": (MODEL_SCHEMA, None),
}

#: controllers that take a gains file (the cascaded PID flies PX4's defaults)
TUNABLE_CONTROLLERS = ("ndi_ftsmc", "ndi_ftsmc_slnn")
#: the batched simulator's observer for each of them (sim_bridge.batch.BatchedSimulation)
BATCH_OBSERVER = {"ndi_ftsmc": "mlnn", "ndi_ftsmc_slnn": "slnn"}
#: how a trial's flights are flown (flights.simulator)
SIMULATORS = ("runner", "batch")
#: how a trial's value is made of its flights' objectives (objective.aggregate)
AGGREGATES = ("flights", "scenarios", "worst_scenario")

_PARAM_SCHEMA = Schema({
    "gain": Field("str", required=True, doc="SECTION.KEY of the gains file, e.g. position.k_p"),
    "axes": Field("list", default=None, doc="axes sharing one value (vector gains): north/east/down or roll/pitch/yaw"),
    "low": Field("float", required=True),
    "high": Field("float", required=True),
    "scale": Field("str", default="log", choices=("log", "linear")),
})

_FLIGHTS_SCHEMA = Schema({
    "scenarios": Field("list", required=True, doc="scenario names or paths (configs/scenarios/)"),
    "seeds": Field("list", required=True, doc="seeds flown per scenario (a scenario without random streams once)"),
    "duration_s": Field("float", default=None, min=1.0, max=1000.0, doc="override each scenario's duration"),
    "controller": Field("str", default="ndi_ftsmc", choices=TUNABLE_CONTROLLERS),
    "output_mode": Field("str", default="actuators", choices=tuple(m.value for m in OutputMode)),
    "takeoff": Field("bool", default=True, doc="ground start with the take-off phase (as sim-bridge evaluate)"),
    "simulator": Field("str", default="runner", choices=SIMULATORS,
                       doc="runner: each flight by sim_bridge.runner (any controller and output mode); batch: "
                           "study.batch_trials trials' flights at once in sim_bridge.batch (actuators mode)"),
})

#: default weights: the position axes (the paper's x, y, z), 1 per m^2; the attitude axes 0
_WEIGHTS_SCHEMA = Schema({a: Field("float", default=1.0 if a in ("x", "y", "z") else 0.0, min=0.0, max=1.0e6)
                          for a in AXES})

_OBJECTIVE_SCHEMA = Schema({
    "mse_weights": Field(_WEIGHTS_SCHEMA, doc="per axis, per m^2 (x, y, z) or rad^2 (phi, theta, psi)"),
    "effort_weight": Field("float", default=0.0, min=0.0, max=1.0e6,
                           doc="per (N m)^2 of the mean squared rotor torque over the trajectory"),
    "saturation_weight": Field("float", default=0.0, min=0.0, max=1.0e6,
                               doc="per unit fraction of the trajectory with a tilt, thrust or torque limit active"),
    "crash_penalty": Field("float", default=10.0, min=0.0, max=1.0e9,
                           doc="added when the flight diverged, ended early, never started the trajectory or "
                               "touched the ground during it"),
    "trip_penalty": Field("float", default=1.0, min=0.0, max=1.0e9,
                          doc="added when a safety path engaged: the observer's health monitor, the runner's "
                              "fallback, a non-finite output or a controller error"),
    "relative_to_base": Field("bool", default=False,
                              doc="each flight's objective divided by the base gains' on the same flight (flown "
                                  "once per study): 1.0 = as good as the base"),
    "aggregate": Field("str", default="flights", choices=AGGREGATES,
                       doc="a trial's value: the mean over its flights, the mean over its scenarios of each "
                           "one's mean over the seeds, or the worst scenario's mean"),
}, check=lambda d, src, prefix: _check_objective(d, src, prefix))

_STUDY_SCHEMA = Schema({
    "trials": Field("int", default=40, min=1, max=100000, doc="finished trials the study should reach"),
    "timeout_s": Field("float", default=None, min=1.0, max=1.0e6, doc="wall-clock budget of one invocation"),
    "sampler_seed": Field("int", default=0, min=0, max=2 ** 31 - 1),
    "startup_trials": Field("int", default=10, min=1, max=10000, doc="random trials before TPE models the space"),
    "prune_startup_trials": Field("int", default=5, min=0, max=10000,
                                  doc="no pruning before this many trials have finished"),
    "prune_warmup_flights": Field("int", default=0, min=0, max=10000,
                                  doc="no pruning of a trial before this many of its flights"),
    "enqueue_base": Field("bool", default=True, doc="the first trial flies the base gains (clipped to the ranges)"),
    "batch_trials": Field("int", default=8, min=1, max=4096,
                          doc="flights.simulator batch: trials a worker flies in one batch (TPE samples them "
                              "together, constant liar)"),
})

_COMPARE_SCHEMA = Schema({
    "gains": Field("list", default=["default", "paper"], doc="gains files flown against the winner"),
    "scenarios": Field("list", default=["nominal", "case_a", "case_b", "case_c"]),
    "seeds": Field("int", default=10, min=1, max=1000, doc="the scenario's seed and the N-1 after it"),
    "plot_scenario": Field("str", default=None, doc="the winner's tracking plots of this scenario (its own seed)"),
})

SPACE_SCHEMA = Schema({
    "name": Field("str", required=True, doc="default study name"),
    "description": Field("str", default=""),
    "base": Field("str", default="default", doc="gains file (name in configs/gains/ or path) the untuned values come from"),
    "parameters": Field("list", required=True),
    "flights": Field(_FLIGHTS_SCHEMA, required=True),
    "objective": Field(_OBJECTIVE_SCHEMA),
    "study": Field(_STUDY_SCHEMA),
    "compare": Field(_COMPARE_SCHEMA),
})


def _check_objective(d: dict, src: Any, prefix: str) -> None:
    if not any(v > 0.0 for v in d["mse_weights"].values()):
        raise ConfigError(src, prefix + "mse_weights", "at least one axis needs a weight > 0")


@dataclass(frozen=True)
class ParamSpec:
    """One tuned number: ``section.key`` of the gains file at ``indices`` (one shared value)."""

    name: str                       # the Optuna parameter name, e.g. "position.k_p[north,east]"
    section: str
    key: str
    indices: tuple[int, ...] | None  # None: a scalar
    low: float
    high: float
    log: bool


@dataclass(frozen=True)
class Objective:
    mse_weights: dict[str, float]
    effort_weight: float
    saturation_weight: float
    crash_penalty: float
    trip_penalty: float
    relative_to_base: bool = False
    aggregate: str = "flights"


@dataclass(frozen=True)
class TuningSpace:
    source: str
    name: str
    description: str
    base_path: Path
    base: dict                       # the base gains file as read (validated)
    params: tuple[ParamSpec, ...]
    scenarios: tuple[str, ...]
    seeds: tuple[int, ...]
    duration_s: float | None
    controller: str
    output_mode: str
    takeoff: bool
    objective: Objective
    study: dict
    compare: dict = field(default_factory=dict)
    simulator: str = "runner"


def _param_spec(raw: Any, src: str, key: str) -> ParamSpec:
    d = _PARAM_SCHEMA.validate(raw, src, key + ".")
    parts = d["gain"].split(".")
    if len(parts) != 2 or parts[0] not in TUNABLE_SECTIONS:
        raise ConfigError(src, key + ".gain", f"{d['gain']!r} is not SECTION.KEY with SECTION one of "
                                              + ", ".join(TUNABLE_SECTIONS))
    section, gkey = parts
    schema, axis_names = TUNABLE_SECTIONS[section]
    fld = schema.fields.get(gkey)
    if fld is None or fld.kind not in ("float", "vec"):
        numeric = sorted(k for k, f in schema.fields.items() if f.kind in ("float", "vec"))
        raise ConfigError(src, key + ".gain", f"{d['gain']!r} is not a tunable gain; the numbers of {section}: "
                                              + ", ".join(numeric))
    indices: tuple[int, ...] | None = None
    if fld.kind == "vec":
        if not d["axes"]:
            raise ConfigError(src, key + ".axes", f"{d['gain']} is a vector: name the axes that share the value, "
                                                  f"some of {', '.join(axis_names)}")
        idx = []
        for i, a in enumerate(d["axes"]):
            if a not in axis_names or a in d["axes"][:i]:
                raise ConfigError(src, f"{key}.axes[{i}]", f"{a!r} is not allowed (or repeated); the axes of "
                                                           f"{section}: {', '.join(axis_names)}")
            idx.append(axis_names.index(a))
        indices = tuple(idx)
    elif d["axes"]:
        raise ConfigError(src, key + ".axes", f"{d['gain']} is a scalar: give no axes")
    low, high = d["low"], d["high"]
    for bound, v in (("low", low), ("high", high)):
        inside = Field("float", min=fld.min, max=fld.max, min_exclusive=fld.min_exclusive)
        try:
            Schema({"v": inside}).validate({"v": v}, src)
        except ConfigError:
            raise ConfigError(src, f"{key}.{bound}", f"{v!r} is outside what {d['gain']} allows, "
                                                     f"{fld.range_text()}") from None
    if not low < high:
        raise ConfigError(src, key + ".high", f"{high!r} must be above low ({low!r})")
    if d["scale"] == "log" and low <= 0.0:
        raise ConfigError(src, key + ".low", f"{low!r}: a log scale needs low > 0")
    name = d["gain"] + ("" if indices is None else "[" + ",".join(d["axes"]) + "]")
    return ParamSpec(name, section, gkey, indices, low, high, d["scale"] == "log")


def load_space(path: str | Path) -> TuningSpace:
    """Read and check a space file; ConfigError names the file, the key and what is allowed."""
    p = resolve_config_path(path, "tuning")
    src = str(p)
    d = SPACE_SCHEMA.validate(load_yaml(p), src)
    if not d["parameters"]:
        raise ConfigError(src, "parameters", "name at least one gain to tune")
    params = tuple(_param_spec(raw, src, f"parameters[{i}]") for i, raw in enumerate(d["parameters"]))
    names = [q.name for q in params]
    for i, n in enumerate(names):
        if n in names[:i]:
            raise ConfigError(src, f"parameters[{i}]", f"{n} is tuned twice")
    for i, q in enumerate(params):   # two entries writing the same number would fight
        for j, o in enumerate(params[:i]):
            if (q.section, q.key) == (o.section, o.key) and (
                    q.indices is None or o.indices is None or set(q.indices) & set(o.indices)):
                raise ConfigError(src, f"parameters[{i}]", f"{q.name} overlaps parameters[{j}] ({o.name})")
    fl = d["flights"]
    if not fl["scenarios"]:
        raise ConfigError(src, "flights.scenarios", "name at least one scenario")
    for i, s in enumerate(fl["scenarios"]):
        if not isinstance(s, str):
            raise ConfigError(src, f"flights.scenarios[{i}]", f"must be a scenario name or path, got {s!r}")
        load_scenario(s)    # its own ConfigError names the scenario file
    if not fl["seeds"]:
        raise ConfigError(src, "flights.seeds", "give at least one seed")
    if fl["simulator"] == "batch":
        # what the batched simulator flies (sim_bridge/batch.py): the actuator mode, RK4, one
        # clock (every scenario's rates, duration and start alike)
        if fl["output_mode"] != "actuators":
            raise ConfigError(src, "flights.output_mode", f"{fl['output_mode']!r}: simulator batch flies "
                                                          "actuators only (PX4's attitude/rate loops are not batched)")
        scs = [load_scenario(x) for x in fl["scenarios"]]
        for name in ("physics_rate_hz", "control_rate_hz", "start", "integrator") + (
                () if fl["duration_s"] is not None else ("duration_s",)):
            vals = {str(getattr(x, name)) for x in scs}
            if len(vals) != 1:
                raise ConfigError(src, "flights.simulator", f"batch: the scenarios must share {name}, got "
                                                            + ", ".join(sorted(vals)))
        if scs[0].integrator != "rk4":
            raise ConfigError(src, "flights.simulator", "batch: the batched simulator integrates with rk4 only")
    for i, s in enumerate(fl["seeds"]):
        if isinstance(s, bool) or not isinstance(s, int) or not 0 <= s <= 2 ** 63 - 1:
            raise ConfigError(src, f"flights.seeds[{i}]", f"must be an integer in [0, 2^63-1], got {s!r}")
    cmp_ = d["compare"]
    for i, g in enumerate(cmp_["gains"]):
        if not isinstance(g, str):
            raise ConfigError(src, f"compare.gains[{i}]", f"must be a gains name or path, got {g!r}")
        resolve_config_path(g, "gains")
    for i, s in enumerate(cmp_["scenarios"]):
        if not isinstance(s, str):
            raise ConfigError(src, f"compare.scenarios[{i}]", f"must be a scenario name or path, got {s!r}")
        load_scenario(s)
    base_path = resolve_config_path(d["base"], "gains")
    base = load_yaml(base_path)
    load_gains(base_path)   # the base file itself must be valid
    obj = d["objective"]
    return TuningSpace(
        source=src, name=d["name"], description=d["description"], base_path=base_path, base=base, params=params,
        scenarios=tuple(fl["scenarios"]), seeds=tuple(int(s) for s in fl["seeds"]), duration_s=fl["duration_s"],
        controller=fl["controller"], output_mode=fl["output_mode"], takeoff=fl["takeoff"],
        objective=Objective(dict(obj["mse_weights"]), obj["effort_weight"], obj["saturation_weight"],
                            obj["crash_penalty"], obj["trip_penalty"], obj["relative_to_base"], obj["aggregate"]),
        study=d["study"], compare=cmp_, simulator=fl["simulator"])


# ---------------------------------------------------------------------------------------
# gains of a trial (pure)
# ---------------------------------------------------------------------------------------

def round_sig(x: float, digits: int = 4) -> float:
    """``x`` to ``digits`` significant digits (a trial's gains are what the file says)."""
    if x == 0.0 or not math.isfinite(x):
        return x
    return float(f"{x:.{digits - 1}e}")


def apply_values(base: dict, params: Sequence[ParamSpec], values: dict[str, float]) -> dict:
    """The base gains mapping with the tuned values written in (a new mapping)."""
    out = copy.deepcopy(base)
    for q in params:
        v = float(values[q.name])
        sec = out.setdefault(q.section, {})
        if q.indices is None:
            sec[q.key] = v
        else:
            vec = list(sec.get(q.key) or _schema_default(q))
            for i in q.indices:
                vec[i] = v
            sec[q.key] = vec
    return out


def _schema_default(q: ParamSpec) -> tuple:
    return TUNABLE_SECTIONS[q.section][0].fields[q.key].default


def base_values(base: dict, params: Sequence[ParamSpec]) -> dict[str, float]:
    """The base file's value of each tuned number (the mean over shared axes), clipped into its
    range: the first trial when ``study.enqueue_base``."""
    out = {}
    for q in params:
        sec = base.get(q.section) or {}
        if q.section in ("position_px4_modes", "attitude_px4_modes") and not sec:
            sec = base.get(q.section.split("_")[0]) or {}
        raw = sec.get(q.key, _schema_default(q))
        v = float(raw) if q.indices is None else float(np.mean([float(raw[i]) for i in q.indices]))
        out[q.name] = round_sig(min(max(v, q.low), q.high))
    return out


# ---------------------------------------------------------------------------------------
# one flight and its score (pure)
# ---------------------------------------------------------------------------------------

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
    the same numbers to rounding). One difference: where the runner flies a fallback setpoint
    after a non-finite command (a trip), the batch stops the vehicle (a crash: ended early)."""
    reasons = []
    if not bool(res.ok[i]):
        reasons.append(f"stopped at t = {float(res.stopped_at_s[i]):.3f} s (the plant flipped or went "
                       "non-finite, or a command was not finite)")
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


def fly(job: FlightJob) -> FlightLog:
    """Fly one job with the registry's controller (the objects sim-bridge evaluate flies)."""
    sc = load_scenario(job.scenario)
    if job.duration_s is not None:
        sc = sc.with_duration(job.duration_s)
    sc = sc.with_seed(job.seed)
    vehicle = load_vehicle(sc.vehicle)
    ctrl = registry.make_controller(job.controller, vehicle, job.gains_path, OutputMode(job.output_mode))
    takeoff = TakeoffSettings() if job.takeoff and not sc.airborne else None
    return run_closed_loop(sc, ctrl, vehicle, takeoff=takeoff)


def fly_batch(jobs: Sequence[FlightJob], objective: Objective,
              progress: Callable[[float], None] | None = None) -> list[dict]:
    """Fly the jobs in one batch (sim_bridge.batch: the same plant, wind, noise, controller,
    observer and take-off as :func:`fly`, in the actuator mode) and score each, in order.
    The jobs must share the controller, the output mode (actuators) and the take-off setting."""
    from .batch import BatchedSimulation

    if not jobs:
        return []
    j0 = jobs[0]
    if any((j.controller, j.output_mode, j.takeoff) != (j0.controller, j0.output_mode, j0.takeoff) for j in jobs):
        raise ValueError("a batch's flights must share the controller, the output mode and the take-off setting")
    if j0.output_mode != "actuators" or j0.controller not in BATCH_OBSERVER:
        raise ValueError(f"the batch flies {', '.join(BATCH_OBSERVER)} in actuators mode, got {j0.controller} "
                         f"in {j0.output_mode}")
    scs = []
    for job in jobs:
        sc = load_scenario(job.scenario)
        if job.duration_s is not None:
            sc = sc.with_duration(job.duration_s)
        scs.append(sc.with_seed(job.seed))
    takeoff = TakeoffSettings() if j0.takeoff and not scs[0].airborne else None
    sim = BatchedSimulation(scs, gains=[j.gains_path for j in jobs], observer=BATCH_OBSERVER[j0.controller],
                            takeoff=takeoff)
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
                           space.takeoff) for s in seeds]
    return jobs


def write_gains(path: Path, gains: dict, header: str) -> Path:
    """A gains YAML with a comment header; checked by the project's loader before it is kept."""
    path.parent.mkdir(parents=True, exist_ok=True)
    text = "".join(f"# {line}".rstrip() + "\n" for line in header.splitlines())
    text += yaml.safe_dump(gains, sort_keys=False, default_flow_style=None, width=100)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    load_gains(tmp)
    os.replace(tmp, path)
    return path


# ---------------------------------------------------------------------------------------
# the study
# ---------------------------------------------------------------------------------------

#: heartbeat of a running trial in an SQL storage [s]; after 3 missed ones it counts as dead
HEARTBEAT_S = 20


def trial_values(params: Sequence[ParamSpec], suggested: dict[str, float]) -> dict[str, float]:
    """The values a trial flies: the suggested ones to 4 significant digits (what its gains
    file says, and what gains.yaml will say)."""
    return {q.name: round_sig(float(suggested[q.name])) for q in params}


def make_storage(url: str):
    """An Optuna storage from a URL: ``sqlite:///PATH`` (embedded; a 60 s lock timeout so that
    several local workers can share it), ``postgresql://...`` (shared by many processes and
    machines), or ``journal:PATH`` (Optuna's journal file). SQL storages keep a heartbeat: a
    trial whose process died is marked failed and re-flown when the study continues."""
    import optuna
    from optuna.storages import RDBStorage

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if url.startswith("journal:"):
        from optuna.storages.journal import JournalFileBackend, JournalStorage

        return JournalStorage(JournalFileBackend(url[len("journal:"):]))
    if url.startswith("sqlite:"):
        engine_kwargs: dict[str, Any] = {"connect_args": {"timeout": 60.0}}
    elif url.startswith("postgresql"):
        engine_kwargs = {"pool_pre_ping": True}
    else:
        raise ConfigError("--storage", None, f"{url!r}: give sqlite:///PATH, postgresql://... or journal:PATH")
    with warnings.catch_warnings():   # the heartbeat is "experimental" in Optuna since 2.8
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        warnings.simplefilter("ignore", FutureWarning)
        retry = getattr(optuna.storages, "RetryHeartbeatStaleTrialCallback", None)
        if retry is not None:   # Optuna >= 4.9
            cb = {"heartbeat_stale_trial_callback": retry(max_retry=1)}
        else:
            cb = {"failed_trial_callback": optuna.storages.RetryFailedTrialCallback(max_retry=1)}
        return RDBStorage(url, engine_kwargs=engine_kwargs, heartbeat_interval=HEARTBEAT_S,
                          grace_period=3 * HEARTBEAT_S, **cb)


def _sampler(space: TuningSpace, worker: int):
    import optuna

    st = space.study
    return optuna.samplers.TPESampler(seed=st["sampler_seed"] + 1000 * worker, n_startup_trials=st["startup_trials"],
                                      multivariate=True, constant_liar=True)


def _pruner(space: TuningSpace):
    import optuna

    st = space.study
    return optuna.pruners.MedianPruner(n_startup_trials=st["prune_startup_trials"],
                                       n_warmup_steps=st["prune_warmup_flights"])


def open_study(space: TuningSpace, storage_url: str, study_name: str, worker: int = 0):
    """Create the study or load it (same name, same storage: it continues)."""
    import optuna

    storage = make_storage(storage_url)
    study = optuna.create_study(study_name=study_name, storage=storage, direction="minimize",
                                sampler=_sampler(space, worker), pruner=_pruner(space), load_if_exists=True)
    return study


def _finished(study) -> int:
    from optuna.trial import TrialState

    return len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED)))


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


def base_flight_values(space: TuningSpace, study) -> dict[str, float] | None:
    """``objective.relative_to_base``: the base gains file's objective on each of a trial's
    flights, flown once per study and kept in it (the study's user attribute
    ``base_flight_values``), so that workers and a continued study divide by the same
    numbers. None without relative_to_base."""
    if not space.objective.relative_to_base:
        return None
    jobs = trial_flights(space, str(space.base_path))
    kept = study.user_attrs.get("base_flight_values")
    if isinstance(kept, dict) and set(kept) == {flight_key(j) for j in jobs}:
        return {k: float(v) for k, v in kept.items()}
    if space.simulator == "batch":
        scores = fly_batch(jobs, space.objective)
    else:
        scores = [score_flight(fly(j), space.objective) for j in jobs]
    vals = {flight_key(j): sc["value"] for j, sc in zip(jobs, scores)}
    study.set_user_attr("base_flight_values", vals)
    return vals


def make_objective(space: TuningSpace, work_dir: Path, base: dict[str, float] | None = None) -> Callable:
    """The trial function: sample the space, write the trial's gains file, fly its flights in
    order, report the running mean to the pruner after each."""
    import optuna

    def objective(trial: optuna.Trial) -> float:
        values = trial_values(space.params, {q.name: trial.suggest_float(q.name, q.low, q.high, log=q.log)
                                             for q in space.params})
        gains = apply_values(space.base, space.params, values)
        trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
        path = work_dir / f"trial_{trial.number}.yaml"
        write_gains(path, gains, f"trial {trial.number} of study {trial.study.study_name}")
        scores: list[tuple[FlightJob, float]] = []
        try:
            for k, job in enumerate(trial_flights(space, str(path))):
                STOP.check()
                s = score_flight(fly(job), space.objective)
                scores.append((job, s["value"]))
                trial.set_user_attr(f"flight_{k}", {"scenario": job.scenario, "seed": job.seed, "value": s["value"],
                                                    "mse_xyz": [s["mse"][a] for a in ("x", "y", "z")],
                                                    "crashed": s["crashed"], "tripped": s["tripped"]})
                running = trial_value(space.objective, scores, base)
                trial.report(running, k)
                if trial.should_prune():
                    raise optuna.TrialPruned(f"after flight {k + 1}: {running:.4g}")
        finally:
            path.unlink(missing_ok=True)
        return trial_value(space.objective, scores, base)

    return objective


def run_worker(space_path: str, storage_url: str, study_name: str, trials: int, timeout_s: float | None,
               worker: int, on_trial: Callable | None = None) -> None:
    """One worker: ``study.optimize`` until the study has ``trials`` finished trials (or the
    time-out). Top level, so that a spawned process can run it."""
    import optuna
    from optuna.study import MaxTrialsCallback
    from optuna.trial import TrialState

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    _quiet_interrupt_tracebacks()
    space = load_space(space_path)
    study = open_study(space, storage_url, study_name, worker)
    if _finished(study) >= trials:
        return
    callbacks = [MaxTrialsCallback(trials, states=(TrialState.COMPLETE, TrialState.PRUNED)), STOP.optuna_callback]
    if on_trial is not None:
        callbacks.append(on_trial)
    STOP.check()
    base = base_flight_values(space, study)
    STOP.check()
    if space.simulator == "batch":
        with tempfile.TemporaryDirectory(prefix="sim-bridge-tune-") as tmp:
            run_batch_worker(space, study, trials, timeout_s, Path(tmp), on_trial, base)
        STOP.check()
        return
    with tempfile.TemporaryDirectory(prefix="sim-bridge-tune-") as tmp:
        study.optimize(make_objective(space, Path(tmp), base), timeout=timeout_s, callbacks=callbacks,
                       catch=(ConfigError,), gc_after_trial=False)
    STOP.check()    # asked to stop during the last trial: the study stopped after it


def run_batch_worker(space: TuningSpace, study, trials: int, timeout_s: float | None, work_dir: Path,
                     on_trial: Callable | None = None, base: dict[str, float] | None = None) -> None:
    """flights.simulator batch: ask ``study.batch_trials`` trials at once (TPE's constant liar
    spreads them), fly all their flights in one batch, tell each its mean; until the study has
    ``trials`` finished trials, the time-out, or a stop request (checked every simulated
    second: the batch's trials are then marked failed). No pruning: a trial's flights fly
    together, there is no "after flight k" to stop at."""
    import optuna
    from optuna.trial import TrialState

    k_max = space.study["batch_trials"]
    t_end = None if timeout_s is None else time.monotonic() + timeout_s
    while not STOP.requested and (t_end is None or time.monotonic() < t_end):
        # as study.optimize does before each trial: a killed worker's trials are failed (and
        # enqueued again by the storage's retry callback) once their heartbeat is stale
        with warnings.catch_warnings():   # "experimental" since Optuna 2.9
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            optuna.storages.fail_stale_trials(study)
        running = len(study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)))
        k = min(k_max, trials - _finished(study) - running)
        if k <= 0:
            break
        asked: list = []
        flights: list[tuple[Any, FlightJob]] = []
        paths: list[Path] = []
        heartbeat = _Heartbeat(study)
        try:
            for _ in range(k):
                with warnings.catch_warnings():   # the heartbeat is ours (_Heartbeat), not optimize's
                    warnings.filterwarnings("ignore", "Heartbeat of storage")
                    trial = study.ask()
                heartbeat.add(trial)
                asked.append(trial)
                values = trial_values(space.params, {q.name: trial.suggest_float(q.name, q.low, q.high, log=q.log)
                                                     for q in space.params})
                trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
                trial.set_user_attr("simulator", "batch")
                path = work_dir / f"trial_{trial.number}.yaml"
                try:
                    write_gains(path, apply_values(space.base, space.params, values),
                                f"trial {trial.number} of study {study.study_name}")
                except ConfigError as exc:      # as study.optimize(catch=ConfigError): this trial fails
                    trial.set_user_attr("error", str(exc))
                    study.tell(trial, state=TrialState.FAIL)
                    asked.pop()
                    continue
                paths.append(path)
                flights += [(trial, job) for job in trial_flights(space, str(path))]
            scores = fly_batch([job for _, job in flights], space.objective, progress=lambda _t: STOP.check())
        except BaseException:
            for trial in asked:         # stopped (or failed) in the batch: flown again later
                study.tell(trial, state=TrialState.FAIL)
            raise
        finally:
            heartbeat.stop()
            for path in paths:
                path.unlink(missing_ok=True)
        for trial in asked:
            mine = [(job, sc) for (tr, job), sc in zip(flights, scores) if tr is trial]
            for fk, (job, sc) in enumerate(mine):
                trial.set_user_attr(f"flight_{fk}", {"scenario": job.scenario, "seed": job.seed, "value": sc["value"],
                                                     "mse_xyz": [sc["mse"][a] for a in ("x", "y", "z")],
                                                     "crashed": sc["crashed"], "tripped": sc["tripped"]})
            study.tell(trial, trial_value(space.objective, [(job, sc["value"]) for job, sc in mine], base))
            if on_trial is not None:
                on_trial(study, trial)


class _Heartbeat:
    """The storage's heartbeat for trials flown outside ``study.optimize`` (ask and tell: the
    batch), as Optuna's own heartbeat thread records it for a trial in optimize, so that
    another worker fails and re-flies them if this process dies (kill -9, a lost machine).
    Optuna has no public handle on a trial's id or the study's storage: ``_trial_id`` and
    ``_storage`` are what its own heartbeat thread uses."""

    def __init__(self, study) -> None:
        from optuna.storages._heartbeat import BaseHeartbeat

        storage = getattr(study, "_storage", None)
        self._storage = storage if isinstance(storage, BaseHeartbeat) and storage.get_heartbeat_interval() else None
        self._ids: list[int] = []
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    def add(self, trial) -> None:
        if self._storage is None:
            return
        self._ids.append(trial._trial_id)
        self._storage.record_heartbeat(trial._trial_id)
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="tune-heartbeat", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        interval = float(self._storage.get_heartbeat_interval())
        while not self._done.wait(interval):
            for i in list(self._ids):
                try:
                    self._storage.record_heartbeat(i)
                except Exception:   # a storage hiccup: the next beat tries again
                    pass

    def stop(self) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)


class TuningInterrupted(KeyboardInterrupt):
    """The study was asked to stop (SIGINT, SIGTERM)."""


class StopRequest:
    """SIGINT and SIGTERM ask the study to stop at the next safe point: before a trial's next
    flight (that trial is marked failed and flown again when the study continues) or after
    the trial that is running (study.stop()). A KeyboardInterrupt raised by the signal handler
    itself can land inside an SQL storage write and leave its transaction open; Optuna's
    heartbeat thread then waits on that lock while the main thread joins it, and the process
    hangs for the SQLite lock time-out (seen in CI: no exit 60 s after SIGTERM). A second
    signal stops at once, as a second Ctrl-C does elsewhere."""

    def __init__(self) -> None:
        self.signum: int | None = None

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def handler(self, signum, frame) -> None:
        if self.signum is not None:
            raise TuningInterrupted(f"signal {signum} (second)")
        self.signum = signum

    def install(self) -> dict:
        """Handle SIGINT and SIGTERM here; returns the previous handlers for restore()."""
        self.signum = None
        return {s: signal.signal(s, self.handler) for s in (signal.SIGINT, signal.SIGTERM)}

    @staticmethod
    def restore(previous: dict) -> None:
        for s, h in previous.items():
            signal.signal(s, h)

    def check(self) -> None:
        if self.signum is not None:
            raise TuningInterrupted(f"signal {self.signum}")

    def optuna_callback(self, study, trial) -> None:
        if self.signum is not None:
            study.stop()


#: the process's stop request (signal handlers are per process)
STOP = StopRequest()


class _NoInterruptTraceback(logging.Filter):
    """Optuna logs a failed trial with its traceback; for a trial stopped on request the one
    line ("... because of the following error: TuningInterrupted('signal 15')") says it all."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and isinstance(record.exc_info[1], TuningInterrupted):
            record.exc_info = None
            record.exc_text = None
        return True


def _quiet_interrupt_tracebacks() -> None:
    # on Optuna's handlers: a logger's own filters do not see its children's records
    for handler in logging.getLogger("optuna").handlers:
        if not any(isinstance(f, _NoInterruptTraceback) for f in handler.filters):
            handler.addFilter(_NoInterruptTraceback())


def _worker_entry(*args) -> None:
    # a worker stops on SIGTERM (what the parent sends) and SIGINT (Ctrl-C reaches the whole
    # process group), even where SIGINT was ignored when it started (a background job)
    STOP.install()
    try:
        run_worker(*args)
    except KeyboardInterrupt:   # Optuna has marked the running trial failed; the study goes on later
        pass


def optimise(space: TuningSpace, space_path: str, storage_url: str, study_name: str, trials: int, workers: int,
             timeout_s: float | None, progress: bool = True) -> None:
    """Run the study to ``trials`` finished trials with ``workers`` processes, showing a
    progress line of the study's finished trials (all workers', all machines'; on a terminal
    only, companion/progress.py: optuna's own bar, show_progress_bar, counts one worker's)."""
    study = open_study(space, storage_url, study_name)
    if space.study["enqueue_base"] and not study.trials:
        study.enqueue_trial(base_values(space.base, space.params), user_attrs={"enqueued": "base gains"})
    # once here, not in each worker: they find the base's flights in the study
    base_flight_values(space, study)
    start = _finished(study)
    bar = Progress(trials, f"tune {study_name}", unit="trials", initial=min(start, trials), enabled=progress)

    def show_best(st=None):
        try:
            best = study.best_value
            bar.note = f"best {best:.4g}"
        except ValueError:
            pass

    try:
        if workers == 1:
            def on_trial(st, tr):
                show_best()
                bar.set(min(_finished(st), trials))

            run_worker(space_path, storage_url, study_name, trials, timeout_s, 0, on_trial)
        else:
            ctx = multiprocessing.get_context("spawn")
            procs = [ctx.Process(target=_worker_entry, name=f"tune-worker-{w}",
                                 args=(space_path, storage_url, study_name, trials, timeout_s, w))
                     for w in range(workers)]
            for p in procs:
                p.start()
            try:
                while any(p.is_alive() for p in procs) and not STOP.requested:
                    for p in procs:
                        p.join(timeout=2.0 / workers)
                    show_best()
                    bar.set(min(_finished(study), trials))
                STOP.check()
            except KeyboardInterrupt:
                for p in procs:
                    if p.is_alive() and p.pid:
                        os.kill(p.pid, signal.SIGTERM)
                for p in procs:     # each ends after the flight it is flying
                    p.join(timeout=120.0)
                for p in procs:
                    if p.is_alive() and p.pid:
                        os.kill(p.pid, signal.SIGKILL)
                raise
            bad = [p for p in procs if p.exitcode not in (0, None)]
            if bad:
                raise RuntimeError(f"tuning worker {bad[0].name} exited with code {bad[0].exitcode}")
        show_best()
        bar.set(min(_finished(study), trials))
    finally:
        bar.close()


# ---------------------------------------------------------------------------------------
# the comparison and the report
# ---------------------------------------------------------------------------------------

def _score_batch_jobs(args: tuple) -> list[dict]:
    label, jobs, objective = args
    return [{"label": label, "scenario": j.scenario, "seed": j.seed, "score": s, "log": None}
            for j, s in zip(jobs, fly_batch(jobs, objective))]


def _score_job(args: tuple) -> dict:
    label, job, objective, keep = args
    log = fly(job)
    s = score_flight(log, objective)
    return {"label": label, "scenario": job.scenario, "seed": job.seed, "score": s, "log": log if keep else None}


def compare_gains(space: TuningSpace, gains: dict[str, str], scenarios: Sequence[str], n_seeds: int, jobs: int,
                  plot_scenario: str | None = None, progress: bool = False) -> tuple[dict, FlightLog | None]:
    """Fly every gains file (label -> path) on the scenarios x seeds (the scenario's seed and
    the n_seeds - 1 after it; once where the seed changes nothing) and score each flight with
    the space's objective. Returns per scenario and label: the mean objective, its parts, the
    worst seed, and every flight; and the winner's log on ``plot_scenario`` (its own seed)."""
    work = []
    for name in scenarios:
        sc = load_scenario(name)
        seeds = [sc.seed + k for k in range(n_seeds)] if sc.uses_seed else [sc.seed]
        for label, path in gains.items():
            for s in seeds:
                keep = label == "winner" and name == plot_scenario and s == sc.seed
                work.append((label, FlightJob(str(path), name, s, space.duration_s, space.controller,
                                              space.output_mode, space.takeoff), space.objective, keep))
    bar = Progress(len(work), "compare", unit="flights", enabled=progress)
    results = []
    try:
        if space.simulator == "batch":
            # one batch per gains file (a batch's gain sets share one observer section), those
            # batches over `jobs` processes; the winner's plotted flight by the runner (its log)
            batches = [(label, [w[1] for w in work if w[0] == label], space.objective) for label in gains]
            if jobs > 1 and len(batches) > 1:
                with ProcessPoolExecutor(max_workers=min(jobs, len(batches)),
                                         mp_context=multiprocessing.get_context("spawn")) as pool:
                    for rs in pool.map(_score_batch_jobs, batches):
                        results += rs
                        bar.update(len(rs))
            else:
                for b in batches:
                    rs = _score_batch_jobs(b)
                    results += rs
                    bar.update(len(rs))
            keep = [w for w in work if w[3]]
            if keep:
                results.append({**_score_job(keep[0]), "plot_only": True})
        elif jobs > 1:
            with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
                for r in pool.map(_score_job, work):
                    results.append(r)
                    bar.update()
        else:
            for w in work:
                results.append(_score_job(w))
                bar.update()
    finally:
        bar.close()
    out: dict = {}
    winner_log = None
    for r in results:
        if r["log"] is not None:
            winner_log = r["log"]
        if r.get("plot_only"):
            continue
        cell = out.setdefault(r["scenario"], {}).setdefault(r["label"], {"flights": []})
        cell["flights"].append({"seed": r["seed"], **{k: r["score"][k] for k in
                                ("value", "mse", "effort_n2m2", "saturation_fraction", "crashed", "tripped",
                                 "crash_reasons", "trip_reasons")}})
    for per_label in out.values():
        for cell in per_label.values():
            fl = cell["flights"]
            vals = [f["value"] for f in fl]
            cell["seeds"] = len(fl)
            cell["objective_mean"] = float(np.mean(vals))
            cell["objective_std"] = float(np.std(vals))
            worst = int(np.argmax(vals))
            cell["objective_worst"] = {"value": vals[worst], "seed": fl[worst]["seed"]}
            cell["mse_mean"] = {a: _mean_or_none([f["mse"][a] for f in fl]) for a in AXES}
            cell["effort_mean_n2m2"] = float(np.mean([f["effort_n2m2"] for f in fl]))
            cell["saturation_mean"] = float(np.mean([f["saturation_fraction"] for f in fl]))
            cell["crashes"] = sum(f["crashed"] for f in fl)
            cell["trips"] = sum(f["tripped"] for f in fl)
    return out, winner_log


def _mean_or_none(vals):
    v = [x for x in vals if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if len(v) == len(vals) and v else None


def trials_table(study) -> list[dict]:
    """Every trial as a row: number, state, value, flights flown, the parameters."""
    rows = []
    for t in study.get_trials(deepcopy=False):
        rows.append({"number": t.number, "state": t.state.name, "value": t.value,
                     "flights": sum(1 for k in t.user_attrs if k.startswith("flight_")),
                     "duration_s": t.duration.total_seconds() if t.duration else None, **t.params})
    return rows


def plot_convergence(study, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    done = [t for t in trials if t.state == TrialState.COMPLETE]
    pruned = [t for t in trials if t.state == TrialState.PRUNED and t.intermediate_values]
    if done:
        ax.plot([t.number for t in done], [t.value for t in done], "o", ms=4, color="C0", label="complete")
        order = sorted(done, key=lambda t: t.number)
        best, xs, ys = math.inf, [], []
        for t in order:
            best = min(best, t.value)
            xs.append(t.number)
            ys.append(best)
        ax.step(xs, ys, where="post", color="C3", lw=1.5, label="best so far")
    if pruned:
        ax.plot([t.number for t in pruned], [t.intermediate_values[max(t.intermediate_values)] for t in pruned], "x",
                ms=4, color="0.5", label="pruned (running mean when stopped)")
    ax.set_yscale("log")
    ax.set_xlabel("trial")
    ax.set_ylabel("objective (mean over the trial's flights)")
    ax.set_title(f"study {study.study_name}: convergence")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def param_importances(study) -> tuple[dict[str, float] | None, str]:
    """Optuna's PED-ANOVA importances of the complete trials; None and why if there are too few."""
    import optuna
    from optuna.trial import TrialState

    n = len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))
    if n < 3:
        return None, f"{n} complete trial(s): too few for importances"
    try:   # PED-ANOVA: Optuna's own (fANOVA would need scikit-learn)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            imp = optuna.importance.get_param_importances(
                study, evaluator=optuna.importance.PedAnovaImportanceEvaluator())
        return dict(imp), f"PED-ANOVA (Optuna) over {n} complete trials"
    except (ValueError, RuntimeError, ImportError) as exc:
        return None, f"importances not available: {exc}"


def plot_importances(imp: dict[str, float], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(imp)[::-1]
    fig, ax = plt.subplots(figsize=(8, 0.35 * len(names) + 1.2))
    ax.barh(names, [imp[n] for n in names], color="C0")
    ax.set_xlabel("importance (PED-ANOVA, normalised)")
    ax.grid(True, axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def gains_header(space: TuningSpace, study, command: str, best, finished: int) -> str:
    import optuna

    flights = ", ".join(space.scenarios) + f" x seeds {list(space.seeds)}"
    lines = [
        (f"NDI-FTSMC gains made by sim-bridge tune (Optuna {optuna.__version__}, TPE"
         + (", batched simulator" if space.simulator == "batch" else " + median pruning") + ") on "
         f"{_dt.datetime.now(_dt.UTC).strftime('%Y-%m-%d %H:%M UTC')}:"),
        f"  {command}",
        (f"space {_rel(space.source)}; study {study.study_name!r}; best trial #{best.number} of {finished} "
         f"finished; objective {best.value:.6g}"),
        f"({_AGGREGATE_TEXT[space.objective.aggregate]}"
        + (f", relative to {_rel(space.base_path)}" if space.objective.relative_to_base else "")
        + f"; {flights}; {space.controller}, {space.output_mode} mode"
        + (", take-off phase" if space.takeoff else "") + ").",
        f"The other values are those of {_rel(space.base_path)} (its comments are not kept). Tuned:",
    ]
    for q in space.params:
        lines.append(f"  {q.name} in [{q.low:g}, {q.high:g}] ({'log' if q.log else 'linear'}) = "
                     f"{round_sig(best.params[q.name]):.4g}")
    return "\n".join(lines)


_AGGREGATE_TEXT = {"flights": "the mean of the flights' objectives",
                   "scenarios": "the mean over the scenarios of each one's mean flight objective",
                   "worst_scenario": "the worst scenario's mean flight objective"}


def _fmt(v) -> str:
    if v is None:
        return "—"
    return f"{v:.3e}"


def format_comparison(cmp: dict, labels: Sequence[str]) -> str:
    """Markdown: per scenario, per gains file: mean objective ± sd (worst seed), mean
    true-state MSE x, y, z, crashes and trips."""
    lines = [("| scenario | gains | seeds | objective mean ± sd | worst (seed) | MSE x [m²] | MSE y | MSE z "
              "| saturation | crashes | trips |"), "|---" * 11 + "|"]
    for scen, per in cmp.items():
        for lab in labels:
            c = per.get(lab)
            if c is None:
                continue
            m = c["mse_mean"]
            lines.append(f"| {scen} | {lab} | {c['seeds']} | {c['objective_mean']:.4e} ± {c['objective_std']:.1e} "
                         f"| {c['objective_worst']['value']:.3e} ({c['objective_worst']['seed']}) | {_fmt(m['x'])} "
                         f"| {_fmt(m['y'])} | {_fmt(m['z'])} | {c['saturation_mean']:.3f} | {c['crashes']} "
                         f"| {c['trips']} |")
    return "\n".join(lines)


def write_report(out: Path, space: TuningSpace, study, command: str, wall_s: float, storage_url: str,
                 comparison: dict | None, compare_labels: Sequence[str], compare_seeds: int,
                 winner_plots: list[Path], imp: dict | None, imp_note: str) -> Path:
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    counts = {s.name: sum(1 for t in trials if t.state == s) for s in
              (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL, TrialState.RUNNING, TrialState.WAITING)}
    best = study.best_trial
    done = sorted((t for t in trials if t.state == TrialState.COMPLETE), key=lambda t: t.value)
    flights = [f"{j.scenario} seed {j.seed}" for j in trial_flights(space, "-")]
    lines = [
        f"# Tuning report: study `{study.study_name}`",
        "",
        f"Command: `{command}`  ",
        f"Space: `{space.source}` ({space.description})  ",
        f"Storage: `{_redact(storage_url)}`  ",
        f"Wall time of this invocation: {wall_s:.0f} s (the study's trials so far: "
        + ", ".join(f"{v} {k.lower()}" for k, v in counts.items() if v) + ")  ",
        f"A trial flies {len(flights)} flight(s) ({', '.join(flights)}) with {space.controller} in "
        f"{space.output_mode} mode" + (" after the take-off phase" if space.takeoff else "")
        + f" ({'in one batch, ' + str(space.study['batch_trials']) + ' trials at a time' if space.simulator == 'batch' else 'one by one'}); "
        + f"its value is {_AGGREGATE_TEXT[space.objective.aggregate]}"
        + (", each divided by the base gains' on the same flight" if space.objective.relative_to_base else "") + ".",
        "",
        "Objective of one flight (over the trajectory, true state): "
        + " + ".join(f"{w:g}·MSE_{a}" for a, w in space.objective.mse_weights.items() if w > 0)
        + f" + {space.objective.effort_weight:g}·mean|τ|² [N²m²] + {space.objective.saturation_weight:g}·(fraction "
          f"of time at a limit) + {space.objective.crash_penalty:g} if it crashed + {space.objective.trip_penalty:g} "
          "if a safety path tripped.",
        "",
        f"## Best trial: #{best.number}, objective {best.value:.6g}",
        "",
        "| parameter | range | scale | base | best |",
        "|---|---|---|---|---|",
    ]
    base = base_values(space.base, space.params)
    for q in space.params:
        lines.append(f"| {q.name} | [{q.low:g}, {q.high:g}] | {'log' if q.log else 'linear'} | {base[q.name]:.4g} "
                     f"| {best.params[q.name]:.4g} |")
    lines += ["", "## Best trials", "", "| trial | objective | " + " | ".join(q.name for q in space.params) + " |",
              "|---" * (len(space.params) + 2) + "|"]
    for t in done[:10]:
        note = " (base)" if t.user_attrs.get("enqueued") else ""
        lines.append(f"| {t.number}{note} | {t.value:.5g} | "
                     + " | ".join(f"{t.params.get(q.name, float('nan')):.4g}" for q in space.params) + " |")
    lines += ["", "## Convergence", "", "![convergence](convergence.png)", "", "## Parameter importances", "",
              imp_note + ".", ""]
    if imp:
        lines += ["| parameter | importance |", "|---|---|"] + [f"| {k} | {v:.3f} |" for k, v in imp.items()]
        lines += ["", "![importances](importances.png)", ""]
    if comparison is not None:
        lines += ["## Comparison", "",
                  (f"Winner (`gains.yaml`) against {', '.join(f'`{lab}`' for lab in compare_labels[1:])} on "
                   f"{', '.join(comparison)}, {compare_seeds} seed(s) each (the scenario's seed and the ones after it; "
                   "a scenario without random streams once), scored with the objective above:"), "",
                  format_comparison(comparison, compare_labels), ""]
        lines += _verdict(comparison, compare_labels)
    if winner_plots:
        lines += ["", "## The winner's flight", ""] + [f"![{p.stem}]({p.relative_to(out)})" for p in winner_plots]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _verdict(cmp: dict, labels: Sequence[str]) -> list[str]:
    out = []
    for scen, per in cmp.items():
        w = per.get("winner")
        if w is None:
            continue
        parts = []
        for lab in labels[1:]:
            o = per.get(lab)
            if o is None:
                continue
            rel = (w["objective_mean"] - o["objective_mean"]) / o["objective_mean"] if o["objective_mean"] else 0.0
            parts.append(f"{'beats' if w['objective_mean'] < o['objective_mean'] else 'does not beat'} {lab} "
                         f"({rel:+.1%})")
        out.append(f"- {scen}: the winner " + ", ".join(parts))
    return out


def _rel(path: str | Path) -> str:
    """A path relative to the working directory where it is under it (headers, reports)."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(p)


def _redact(url: str) -> str:
    """A storage URL without its password."""
    if "://" in url and "@" in url:
        scheme, rest = url.split("://", 1)
        cred, host = rest.rsplit("@", 1)
        user = cred.split(":", 1)[0]
        return f"{scheme}://{user}@{host}"
    return url


# ---------------------------------------------------------------------------------------
# the command
# ---------------------------------------------------------------------------------------

def register(subparsers) -> None:
    p = subparsers.add_parser("tune", help="tune the NDI-FTSMC gains with Optuna (in-process flights)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--space", required=True, help="tuning space file (configs/tuning/NAME.yaml or a name in it)")
    p.add_argument("--trials", type=int, default=None,
                   help="finished trials the study should reach, those already in it included (default: the file's)")
    p.add_argument("--workers", type=int, default=1, help="worker processes sharing the study (default 1)")
    p.add_argument("--storage", default=None,
                   help="Optuna storage URL: sqlite:///PATH (default DIR/study.db), postgresql://USER@HOST:PORT/DB, "
                        "journal:PATH")
    p.add_argument("--study", default=None, help="study name (default: the space file's name)")
    p.add_argument("--timeout", type=float, default=None,
                   help="wall-clock budget of the optimisation [s] (default: the file's study.timeout_s)")
    p.add_argument("--out", default=None, help="output directory (default out/tune/STUDY)")
    p.add_argument("--compare-seeds", type=int, default=None, help="seeds of the comparison (default: the file's)")
    p.add_argument("--no-compare", action="store_true", help="skip the comparison flights")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    space = load_space(args.space)
    trials = args.trials if args.trials is not None else space.study["trials"]
    if trials < 1:
        raise ConfigError("--trials", None, f"must be >= 1, got {trials}")
    if args.workers < 1 or args.workers > 64:
        raise ConfigError("--workers", None, f"must be in 1..64, got {args.workers}")
    timeout = args.timeout if args.timeout is not None else space.study["timeout_s"]
    if timeout is not None and not (math.isfinite(timeout) and timeout > 0):
        raise ConfigError("--timeout", None, f"must be a positive number of seconds, got {timeout}")
    if args.compare_seeds is not None and not 1 <= args.compare_seeds <= 1000:
        raise ConfigError("--compare-seeds", None, f"must be in 1..1000, got {args.compare_seeds}")
    study_name = args.study or space.name
    out = Path(args.out or Path("out") / "tune" / study_name)
    out.mkdir(parents=True, exist_ok=True)
    storage_url = args.storage or f"sqlite:///{(out / 'study.db').resolve()}"
    command = (f"sim-bridge tune --space {args.space} --trials {trials} --workers {args.workers} --study {study_name}"
               + (f" --storage {_redact(args.storage)}" if args.storage else "") + (f" --timeout {timeout:g}" if timeout else "")
               + f" --out {args.out or out}")
    t0 = time.perf_counter()
    print(f"sim-bridge tune: study {study_name!r} in {_redact(storage_url)}; {len(space.params)} parameters; "
          f"{len(trial_flights(space, '-'))} flight(s) per trial; to {trials} finished trials with "
          f"{args.workers} worker(s)" + (f", at most {timeout:g} s" if timeout else ""), flush=True)
    interrupted = False
    previous = STOP.install()   # kill PID stops as Ctrl-C does, at the next safe point
    try:
        optimise(space, str(space.source), storage_url, study_name, trials, args.workers, timeout,
                 progress=not args.no_progress)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        STOP.restore(previous)
    study = open_study(space, storage_url, study_name)
    finished = _finished(study)
    t_opt = time.perf_counter() - t0
    if interrupted:
        print(f"sim-bridge tune: interrupted after {t_opt:.0f} s with {finished} finished trial(s); the same "
              "command continues the study", file=sys.stderr)
        return 130
    try:
        best = study.best_trial
    except ValueError:
        print("sim-bridge tune: no complete trial yet; nothing written", file=sys.stderr)
        return 1
    print(f"optimisation: {finished} finished trials, best #{best.number} = {best.value:.6g} ({t_opt:.0f} s)",
          flush=True)
    gains = apply_values(space.base, space.params, trial_values(space.params, best.params))
    gains["name"] = study_name
    gains["description"] = f"sim-bridge tune, study {study_name}, trial {best.number} ({space.source})"
    gains_path = write_gains(out / "gains.yaml", gains, gains_header(space, study, command, best, finished))
    rows = trials_table(study)
    with (out / "trials.csv").open("w", newline="") as fh:
        keys = list(dict.fromkeys(k for r in rows for k in r))
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    plot_convergence(study, out / "convergence.png")
    imp, imp_note = param_importances(study)
    if imp:
        plot_importances(imp, out / "importances.png")
    comparison = None
    labels = ["winner"] + list(space.compare["gains"])
    winner_plots: list[Path] = []
    n_seeds = args.compare_seeds or space.compare["seeds"]
    if not args.no_compare:
        t1 = time.perf_counter()
        files = {"winner": gains_path, **{g: resolve_config_path(g, "gains") for g in space.compare["gains"]}}
        plot_scen = space.compare["plot_scenario"] or space.scenarios[0]
        n_flights = sum((n_seeds if load_scenario(n).uses_seed else 1) for n in space.compare["scenarios"]) * len(files)
        print(f"comparison: {len(files)} gains files x {', '.join(space.compare['scenarios'])} x {n_seeds} seed(s): "
              f"{n_flights} flights", flush=True)
        comparison, winner_log = compare_gains(space, files, space.compare["scenarios"], n_seeds, args.workers,
                                               plot_scen, progress=not args.no_progress)
        if winner_log is not None:
            from companion.analysis.plots import plot_flight

            winner_plots = plot_flight(winner_log, out / "winner", f"winner_{plot_scen}")
        (out / "comparison.json").write_text(jsonio.dumps({"labels": labels, "files": {k: str(v) for k, v in files.items()},
                                                           "seeds": n_seeds, "scenarios": comparison}, indent=2) + "\n")
        print(f"\ncomparison ({time.perf_counter() - t1:.0f} s):\n" + format_comparison(comparison, labels))
        print("\n".join(_verdict(comparison, labels)))
    wall = time.perf_counter() - t0
    report = write_report(out, space, study, command, wall, storage_url, comparison, labels, n_seeds, winner_plots,
                          imp, imp_note)
    print(f"\nwrote {gains_path}, {report} ({wall:.0f} s in all)")
    return 0

"""In-process closed-loop runner: scenario + any FlightController → FlightLog.

    log = run_closed_loop(load_scenario("case_c"), controller)

Fixed step and deterministic: the controller runs at the scenario's control_rate_hz, the
physics at physics_rate_hz (an integer multiple, checked), through
:class:`sim_bridge.simulation.SimulatedVehicle` — the same object the MAVLink bridge steps in
lockstep. At every control instant t_k = k / control_rate_hz:

    measurement(t_k) → controller.update(meas, ref(t_k)) → setpoint, held over [t_k, t_k+1)
    (attitude / rates setpoints through the emulated PX4 inner loops, actuator setpoints
    mixed directly) → state(t_k+1), measurement(t_k+1)

One log row per control cycle k records, at t_k: the true state, the measurement, the
reference, the controller's estimate (NaN if it has none), the setpoint applied over the
cycle, the motor commands at t_k, the wrench the rotors actually produce (T, τ) and the
controller's signals.

A controller that returns non-finite numbers (or raises) does not stop the run: the cycle
is counted (``meta["nonfinite_outputs"]``, ``meta["controller_errors"]``), flagged in the
``fallback`` column, and the last good setpoint is held for up to ``hold_s``; after that
(or with no good setpoint yet) the vehicle is levelled at hover thrust through the emulated
PX4 attitude loop. If the plant itself diverges (flip past 89° pitch) the log ends there and
``meta["diverged"]`` says when and why.

:class:`FlightLog` (companion.flightlog) holds numpy arrays (``log["pos"]`` or ``log.pos``), saves to / loads from
``.npz`` (the companion's flight logs use the same format, so companion.analysis.metrics makes the
same tables from a real flight). ``mse_table(log)`` (= companion.analysis.metrics.mse_table) scores it.
"""

from __future__ import annotations

import math
import traceback
from typing import Callable

import numpy as np

from companion.frames import euler_to_quat
from companion.messages import AttitudeTarget, ControlOutput, Measurement, Setpoint
from companion.takeoff import Takeoff, TakeoffSettings
from companion.trajectories import Anchor, AnchoredTrajectory
from companion.vehicle import VehicleParams
from companion.flightlog import (  # noqa: F401  (COLUMNS, SP_* re-exported for the bridge's truth logs)
    COLUMNS,
    SP_ACTUATORS,
    SP_ATTITUDE,
    SP_NONE,
    SP_RATES,
    FlightLog,
    columns_from_rows,
    setpoint_fields,
)

from .dynamics import PlantDivergedError
from .px4_control import setpoint_is_valid
from .simulation import SimulatedVehicle

NAN = float("nan")
_NAN3 = (NAN, NAN, NAN)


class _Recorder:
    """Row-wise recording into Python lists (cheap in the loop), numpy at the end."""

    def __init__(self):
        self.rows: list[tuple] = []
        self.signals: list[dict[str, float]] = []

    def add(self, row: tuple, signals: dict[str, float]) -> None:
        self.rows.append(row)
        self.signals.append(signals)

    def finish(self, meta: dict) -> FlightLog:
        total = sum(COLUMNS.values())
        n = len(self.rows)
        data = columns_from_rows(np.array(self.rows, dtype=float).reshape(n, total) if n else np.zeros((0, total)))
        keys: list[str] = []
        seen = set()
        for s in self.signals:
            for k in s:
                if k not in seen:
                    seen.add(k)
                    keys.append(k)
        signals = None
        if self.signals and all(list(s) == keys for s in self.signals):
            # the usual case: every row has the same signals in the same order; one matrix
            try:
                m = np.array([list(s.values()) for s in self.signals], dtype=float)
                signals = {k: m[:, j].copy() for j, k in enumerate(keys)}
            except (TypeError, ValueError):
                signals = None
        if signals is None:
            signals = {k: np.array([_as_float(s.get(k, NAN)) for s in self.signals], dtype=float) for k in keys}
        return FlightLog(data, signals, meta)


def _as_float(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return NAN


def delay_line(cycles: int) -> Callable:
    """A transport delay of ``cycles`` control cycles, for ``measurement_transform`` or
    ``setpoint_transform``: each call returns what it was given ``cycles`` calls ago (the
    first value until then), as a link that takes that long each way. 0 = no delay."""
    if cycles < 0:
        raise ValueError(f"delay_line: cycles must be >= 0, got {cycles}")
    from collections import deque

    q: deque = deque(maxlen=cycles + 1)

    def delayed(x):
        q.append(x)
        return q[0]
    return delayed


def run_closed_loop(scenario, controller, vehicle: VehicleParams | None = None, *,
                    inner_rate_hz: float | None = None, hold_s: float = 0.1,
                    use_land_detector: bool = True,
                    measurement_transform: Callable[[Measurement], Measurement] | None = None,
                    setpoint_transform: Callable[[Setpoint], Setpoint] | None = None,
                    progress: Callable[[float], None] | None = None,
                    takeoff: TakeoffSettings | None = None) -> FlightLog:
    """Fly ``controller`` through ``scenario`` (its duration, seed, disturbances).

    ``vehicle``: the nominal vehicle (the controller's model and PX4's airframe); default the
    scenario's. The plant gets ``scenario.plant_params(vehicle)`` (perturbed in Cases A–C).
    ``inner_rate_hz``: rate of the emulated PX4 inner loops (default the control rate).
    ``measurement_transform`` / ``setpoint_transform``: model a link between controller and
    vehicle (e.g. MAVLink's float32 rounding) to compare with a lockstep bridge run.
    ``progress``: called with the fraction done every simulated second.
    ``takeoff``: a take-off phase first (companion.takeoff, as ``companion fly`` flies it): a
    vertical climb from the start on the ground to the trajectory's first point lifted
    ``takeoff.height_m``, a hold until settled, then the trajectory (flown that much higher)
    for the scenario's duration; ``meta["trajectory_start_s"]`` says when its clock started
    and the signal ``t_traj_s`` is the trajectory's time (NaN before). Not with an airborne
    start (the paper's set-up starts at the first point already).

    A scenario with ``start: airborne`` (the paper's set-up) starts in free flight at the
    hover equilibrium with no ground; the controller is told at once that it is in the air
    (``set_landed(False)``, an external land detector's verdict), as PX4's land detector would.
    """
    traj = scenario.make_trajectory()
    sim = SimulatedVehicle(scenario, vehicle, inner_rate_hz=inner_rate_hz, use_land_detector=use_land_detector)
    airborne = getattr(scenario, "start", "ground") == "airborne"
    if takeoff is not None and airborne:
        raise ValueError("a take-off phase needs a start on the ground, not start: airborne")
    dt = sim.control_dt_s
    n_cycles = int(round(float(scenario.duration_s) * sim.control_rate_hz))
    to: Takeoff | None = None
    k_start = 0
    if takeoff is not None:
        first = traj.sample(0.0)
        p0 = sim.state.pos_ned_m
        anchor = Anchor(p0[0], p0[1], p0[2], first.yaw_rad, first, keep_heading=False, lift_m=takeoff.height_m)
        traj = AnchoredTrajectory(traj, anchor)
        to = Takeoff(traj.sample(0.0), p0[2], 0.0, takeoff)
        k_start = -1
        # the take-off's own length is not known in advance: its timeout bounds it
        n_max = n_cycles + int(math.ceil((takeoff.climb_time_s + takeoff.timeout_s + 1.0) * sim.control_rate_hz))
    else:
        n_max = n_cycles
    hold_cycles = max(0, int(round(hold_s * sim.control_rate_hz)))
    per_second = max(1, int(round(sim.control_rate_hz)))

    meas = sim.measurement
    if measurement_transform is not None:
        meas = measurement_transform(meas)
    controller.reset(meas)
    if airborne and hasattr(controller, "set_landed"):
        controller.set_landed(False)
    rec = _Recorder()
    plant = sim.plant
    last_good: Setpoint | None = None
    bad_run = 0
    nonfinite = 0
    errors = 0
    first_error: str | None = None
    diverged: str | None = None
    fallback_cycles = 0
    inner = sim.inner

    for k in range(n_max):
        t_k = k * dt
        if to is None:
            ref = traj.sample(t_k)
        else:
            if k_start < 0 and to.update(meas):
                k_start = k
            if k_start < 0:
                ref = to.reference(t_k)
            elif k - k_start >= n_cycles:
                break
            else:
                ref = traj.sample((k - k_start) * dt)
        state = sim.state
        try:
            out: ControlOutput = controller.update(meas, ref)
            sp = out.setpoint
            ok = setpoint_is_valid(sp)
            if not ok:
                nonfinite += 1
        except Exception:  # a flying process never dies: count, keep the first traceback
            errors += 1
            if first_error is None:
                first_error = f"t = {t_k:.3f} s: " + traceback.format_exc(limit=6)
            out = ControlOutput(setpoint=None, estimate=None, signals={})  # type: ignore[arg-type]
            sp = None
            ok = False
        if ok:
            last_good = sp
            bad_run = 0
            fallback = False
        else:
            bad_run += 1
            fallback = True
            fallback_cycles += 1
            if last_good is not None and bad_run <= hold_cycles:
                sp = last_good
            else:
                sp = AttitudeTarget(q=euler_to_quat(0.0, 0.0, ref.yaw_rad), thrust_norm=inner.hover_thrust)
        if setpoint_transform is not None:
            sp = setpoint_transform(sp)

        est = out.estimate
        if est is not None:
            est_row = (*est.pos_ned_m, *est.vel_ned_m_s, *est.euler_rad, *est.rates_frd_rad_s, 1.0 if est.healthy else 0.0)
        else:
            est_row = (*_NAN3, *_NAN3, *_NAN3, *_NAN3, NAN)

        # advance first so the motor commands of t_k are known; the row is t_k's
        wind_k = sim.wind_ned_m_s
        wrench_k = plant.wrench   # (T, τ) from the rotor speeds at t_k
        try:
            _, meas_next = sim.advance(sp)
        except PlantDivergedError as exc:
            diverged = f"t = {t_k:.3f} s: {exc}"
            meas_next = None
        u = sim.cycle_motor_commands   # from t_k, the cycle's first inner-loop instant
        rec.add((
            t_k, *state.pos_ned_m, *state.vel_ned_m_s, *state.euler_rad, *state.rates_frd_rad_s,
            *state.rotor_speeds_rad_s, 1.0 if state.on_ground else 0.0,
            *meas.pos_ned_m, *meas.vel_ned_m_s, *meas.euler_rad, *meas.gyro_frd_rad_s,
            *ref.pos_ned_m, *ref.vel_ned_m_s, *ref.acc_ned_m_s2, ref.yaw_rad,
            *est_row,
            *setpoint_fields(sp),
            *inner.rates_sp, *inner.torque_norm,
            *u, *wrench_k, *wind_k,
            1.0 if fallback else 0.0,
        ), dict(out.signals) if out.signals else {})   # a copy: a controller may reuse its dict
        if to is not None:
            rec.signals[-1]["t_traj_s"] = (k - k_start) * dt if k_start >= 0 else NAN
        if diverged is not None:
            break
        meas = meas_next
        if measurement_transform is not None:
            meas = measurement_transform(meas)
        if progress is not None and (k + 1) % per_second == 0:
            progress(min(1.0, (k + 1 - max(k_start, 0)) / n_cycles))

    meta = {
        "scenario": getattr(scenario, "name", "?"),
        "scenario_source": str(getattr(scenario, "source", "")),
        "seed": getattr(scenario, "seed", None),
        "controller": getattr(controller, "name", type(controller).__name__),
        "output_mode": str(getattr(getattr(controller, "output_mode", None), "value", "")),
        "vehicle": sim.nominal_params.name,
        "parameter_variation": float(getattr(scenario, "parameter_variation", 0.0)),
        "duration_s": float(scenario.duration_s),
        "start": "airborne" if airborne else "ground",
        "trajectory_start_s": (k_start * dt if to is not None and k_start >= 0 else (None if to is not None else 0.0)),
        "takeoff": None if to is None else {"settings": takeoff.as_dict(), "target_ned_m": list(to.target),
                                            "measured": to.report()},
        "control_rate_hz": sim.control_rate_hz,
        "physics_rate_hz": sim.physics_rate_hz,
        "inner_rate_hz": sim.inner_rate_hz,
        "integrator": getattr(scenario, "integrator", ""),
        "cycles": len(rec.rows),
        "nonfinite_outputs": nonfinite,
        "controller_errors": errors,
        "first_controller_error": first_error,
        "fallback_cycles": fallback_cycles,
        "px4_rejected_setpoints": inner.rejected,
        "plant_bad_commands": getattr(sim.plant, "bad_commands", 0),
        "diverged": diverged,
        "source": "sim_bridge.runner",
    }
    return rec.finish(meta)


def mse_table(log: FlightLog, t0_s: float = 0.0, t1_s: float | None = None) -> dict:
    """The paper's eq. 43 per axis, "true" and "estimated", plus the rate RMSE: see
    :func:`companion.analysis.metrics.mse_table` (here too, as the shared interface names it)."""
    from companion.analysis.metrics import mse_table as _mse_table

    return _mse_table(log, t0_s, t1_s)

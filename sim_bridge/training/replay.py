"""Replay a simulated flight through observers and score their rate estimates.

The observer does not act on the vehicle, so running it over a recorded flight (the
measured angles, the gyro, the commanded torques) is exactly what it would have seen
on board. The flight is an excited run of the training data's kind (cascaded PID, or the
NDI-FTSMC on the gyro), with another seed than the shipped models were trained on
(seed offset 50)::

    .venv/bin/python -m sim_bridge.training.replay --scenario case_c --duration 60 \\
        --model mlnn_f450 --model slnn_f450

With ``--in-loop`` it flies the NDI-FTSMC with the observer in its loop instead
(see :func:`in_loop`).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np

from companion.estimation.model_io import load_observer
from companion.vehicle import VehicleParams, load_vehicle

from .dataset import ExcitedController, commanded_wrench, training_controller


def fly(scenario_name: str, vehicle: VehicleParams, duration_s: float | None, seed_offset: int, excitation: float,
        controller: str = "cascaded_pid"):
    from ..runner import run_closed_loop
    from ..scenario import load_scenario

    sc = load_scenario(scenario_name)
    if duration_s is not None:
        sc = sc.with_duration(duration_s)
    sc = dataclasses.replace(sc, seed=int(sc.seed) + seed_offset)
    ctrl = ExcitedController(training_controller(controller, vehicle), excitation, seed=7919 * (seed_offset + 3),
                             rate_hz=sc.control_rate_hz)
    return run_closed_loop(sc, ctrl, vehicle), 1.0 / sc.control_rate_hz


def replay(observer, euler_meas: np.ndarray, gyro: np.ndarray | None, torque_cmd: np.ndarray,
           thrust_cmd: np.ndarray, dt_s: float, start: int = 0) -> np.ndarray:
    """Rate estimates (n, 3) for rows ``start:``; torque_cmd[k] acts over [t_k, t_k+1]."""
    n = len(euler_meas)
    out = np.full((n, 3), np.nan)
    observer.reset(tuple(euler_meas[start]), tuple(gyro[start]) if gyro is not None else (0.0, 0.0, 0.0))
    for k in range(start + 1, n):
        e = observer.update(dt_s, tuple(euler_meas[k]), tuple(gyro[k]) if gyro is not None else None,
                            tuple(torque_cmd[k - 1]), thrust_n=float(thrust_cmd[k - 1]))
        out[k] = e.rates_frd_rad_s
    return out


def score(log, vehicle: VehicleParams, dt_s: float, model: str, config: dict | None = None,
          skip_s: float = 1.0) -> dict:
    airborne = np.flatnonzero(~log.on_ground.astype(bool))
    start = int(airborne[0]) if airborne.size else 0
    obs = load_observer(model, vehicle, config)
    thrust, tau = commanded_wrench(log.motor_cmd, vehicle)
    est = replay(obs, log.meas_euler, log.meas_gyro, tau, thrust, dt_s, start)
    k0 = start + int(round(skip_s / dt_s))
    err = est[k0:] - log.rates[k0:]
    rmse = np.sqrt(np.mean(err ** 2, axis=0))
    gyro_rmse = np.sqrt(np.mean((log.meas_gyro[k0:] - log.rates[k0:]) ** 2, axis=0))
    return {"model": model, "rmse_rad_s": rmse.tolist(), "healthy": obs.healthy, "reason": obs.reason,
            "trips": obs.trips, "gyro_rmse_rad_s": gyro_rmse.tolist(),
            "weight_norm_max": max(obs.weight_norms)}


def in_loop(scenario_name: str, vehicle: VehicleParams, duration_s: float | None, model: str,
            config: dict | None = None) -> dict:
    """Fly the NDI-FTSMC (companion.control.ndi_ftsmc, actuator mode, its default gains) with
    this observer in its loop, wired as the controller wires it, and score the rate
    estimate until the first trip."""
    from ..runner import run_closed_loop
    from ..scenario import load_scenario

    from companion.control.ndi_ftsmc import make_ndi_ftsmc

    sc = load_scenario(scenario_name)
    if duration_s is not None:
        sc = sc.with_duration(duration_s)
    ctrl = make_ndi_ftsmc(vehicle, None, "actuators", "mlnn")
    obs = load_observer(model, vehicle, config)
    ctrl.observer = obs
    log = run_closed_loop(sc, ctrl, vehicle)
    air = np.flatnonzero(~log.on_ground.astype(bool))
    k0 = (int(air[0]) if air.size else 0) + int(round(1.0 * sc.control_rate_hz))
    h = log.signals.get("obs_healthy", np.ones(len(log)))
    bad = np.flatnonzero(h < 0.5)
    k1 = int(bad[0]) if bad.size else len(log)
    err = log.est_rates[k0:k1] - log.rates[k0:k1]
    rmse = np.sqrt(np.mean(err ** 2, axis=0)) if k1 > k0 else np.full(3, np.nan)
    pos = np.sqrt(np.mean((log.pos[k0:] - log.ref_pos[k0:]) ** 2, axis=0))
    return {"model": model, "rmse_rad_s": rmse.tolist(), "trip_t_s": float(log.t[k1]) if bad.size else None,
            "reason": obs.reason, "pos_rmse_m": pos.tolist(), "diverged": log.meta.get("diverged")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_bridge.training.replay", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", action="append", default=None)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--model", action="append", default=None)
    ap.add_argument("--controller", default="cascaded_pid",
                    help="who flies the replayed flight: cascaded_pid (default) or ndi_ftsmc_gyro")
    ap.add_argument("--seed-offset", type=int, default=50)
    ap.add_argument("--excitation", type=float, default=0.04)
    ap.add_argument("--gamma", type=float, default=None)
    ap.add_argument("--beta", type=float, default=None)
    ap.add_argument("--no-adapt", action="store_true")
    ap.add_argument("--vehicle", default="f450")
    ap.add_argument("--in-loop", action="store_true",
                    help="fly the NDI-FTSMC with the observer in its loop instead of replaying")
    args = ap.parse_args(argv)
    vehicle = load_vehicle(args.vehicle)
    cfg: dict = {}
    if args.gamma is not None:
        cfg["gamma"] = args.gamma
    if args.beta is not None:
        cfg["beta"] = args.beta
    if args.no_adapt:
        cfg["adapt"] = False
    for name in args.scenario or ["nominal", "case_c"]:
        if args.in_loop:
            for model in args.model or ["mlnn_f450", "slnn_f450"]:
                r = in_loop(name, vehicle, args.duration, model, cfg)
                rm = ", ".join(f"{v:.4f}" for v in r["rmse_rad_s"])
                trip = "none" if r["trip_t_s"] is None else f"t = {r['trip_t_s']:.2f} s ({r['reason']})"
                pe = ", ".join(f"{v:.3f}" for v in r["pos_rmse_m"])
                print(f"{name:10s} {model:14s} in loop: rate RMSE p,q,r [{rm}] rad/s "
                      f"until trip; trip {trip}; position RMSE N,E,D [{pe}] m")
            continue
        log, dt = fly(name, vehicle, args.duration, args.seed_offset, args.excitation, args.controller)
        for model in args.model or ["mlnn_f450", "slnn_f450"]:
            r = score(log, vehicle, dt, model, cfg)
            rm = ", ".join(f"{v:.4f}" for v in r["rmse_rad_s"])
            g = ", ".join(f"{v:.4f}" for v in r["gyro_rmse_rad_s"])
            print(f"{name:10s} {model:14s} rate RMSE p,q,r [{rm}] rad/s  (raw gyro [{g}])  "
                  f"healthy={r['healthy']} trips={r['trips']} max|W|={r['weight_norm_max']:.3g} {r['reason']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""A companion flight log → the project's FlightLog → the paper's MSE table, metrics.json, plots.

The companion knows only what it measured and estimated. For the honest metric (error of
the TRUE state) over the bridge, the bridge's truth log (``sim-bridge run --log``) is joined
in: both are stamped with the same vehicle clock (time_boot_ms of the telemetry is the
simulated time), so the true state is interpolated at each control cycle's measurement time.
Without a truth log the ``true`` metric is NaN and metrics.json says why.

Only the trajectory part of the flight is scored (phase FLY, t = 0 at the take-off instant,
the same window the in-process runner scores); the landing is plotted but not scored.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import IO, Any

import numpy as np

from .. import jsonio
from .signals import read_signal_csv

METRICS_FORMAT = "companion flight metrics v1"

SP_NONE, SP_ATTITUDE, SP_RATES, SP_ACTUATORS = -1, 0, 1, 2


def _stack(cols: dict, names: list[str], n: int) -> np.ndarray:
    return np.stack([cols.get(k, np.full(n, np.nan)) for k in names], axis=1)


def flightlog_from_csv(csv_path: str | Path, truth_path: str | Path | None = None,
                       phases: tuple[str, ...] = ("FLY",), meta: dict | None = None):
    """Build a companion.flightlog.FlightLog from the companion's signals.csv (+ truth)."""
    from ..flightlog import FlightLog

    # only the scored rows are read (an hour's whole file and a copy of it peaked at 1.84 GB)
    c = read_signal_csv(csv_path, phases=tuple(phases), sent_only=True)
    n = len(c["t_s"]) if "t_s" in c else 0
    t_vehicle = c["t_s"] if n else np.zeros(0)
    sig_cols = {k: v for k, v in c.items() if k.startswith("sig_")}
    data: dict[str, np.ndarray] = {"t": c["t_traj_s"] if n else np.zeros(0)}
    data["meas_pos"] = _stack(c, ["meas_x", "meas_y", "meas_z"], n)
    data["meas_vel"] = _stack(c, ["meas_vx", "meas_vy", "meas_vz"], n)
    data["meas_euler"] = _stack(c, ["meas_phi", "meas_theta", "meas_psi"], n)
    data["meas_gyro"] = _stack(c, ["meas_p", "meas_q", "meas_r"], n)
    data["ref_pos"] = _stack(c, ["ref_x", "ref_y", "ref_z"], n)
    data["ref_vel"] = _stack(c, ["ref_vx", "ref_vy", "ref_vz"], n)
    data["ref_acc"] = np.full((n, 3), np.nan)
    data["ref_yaw"] = c.get("ref_yaw", np.full(n, np.nan))
    data["est_pos"] = _stack(c, ["est_x", "est_y", "est_z"], n)
    data["est_vel"] = _stack(c, ["est_vx", "est_vy", "est_vz"], n)
    data["est_euler"] = _stack(c, ["est_phi", "est_theta", "est_psi"], n)
    data["est_rates"] = _stack(c, ["est_p", "est_q", "est_r"], n)
    data["est_healthy"] = c.get("est_healthy", np.full(n, np.nan))
    q = _stack(c, ["sp_qw", "sp_qx", "sp_qy", "sp_qz"], n)
    rates = _stack(c, ["sp_p", "sp_q", "sp_r"], n)
    torque = _stack(c, ["sp_tau_x", "sp_tau_y", "sp_tau_z"], n)
    kind = np.full(n, SP_NONE, dtype=np.int8)
    kind[np.isfinite(torque).all(axis=1)] = SP_ACTUATORS
    kind[np.isfinite(rates).all(axis=1) & ~np.isfinite(q).all(axis=1)] = SP_RATES
    kind[np.isfinite(q).all(axis=1)] = SP_ATTITUDE
    data["sp_kind"] = kind
    data["sp_q"] = q
    data["sp_thrust"] = c.get("sp_thrust", np.full(n, np.nan))
    data["sp_yaw_rate_ff"] = np.where(kind == SP_ATTITUDE, c.get("sp_r", np.full(n, np.nan)), np.nan)
    data["sp_rates"] = np.where((kind == SP_RATES)[:, None], rates, np.nan)
    data["sp_torque"] = torque
    truth_note = "no truth log given: the honest metric needs the bridge's truth (sim-bridge run --log)"
    nan3 = np.full((n, 3), np.nan)
    data["pos"], data["vel"], data["euler"], data["rates"] = nan3, nan3.copy(), nan3.copy(), nan3.copy()
    data["wrench"] = np.full((n, 4), np.nan)
    del c       # the columns stacked above are copies; the signals are the same arrays
    if truth_path:
        truth = _load_truth(truth_path)
        if truth is not None:
            data.update(_interpolate_truth(truth, t_vehicle))
            truth_note = f"truth from {truth_path}, interpolated at the measurement times"
        else:
            truth_note = f"truth log {truth_path} not readable"
    signals = {k[4:]: v for k, v in sig_cols.items()}
    m = dict(meta or {})
    m.update({"source": str(csv_path), "truth": truth_note, "phases_scored": list(phases), "cycles": n})
    return FlightLog(data, signals, m)


def _load_truth(path: str | Path):
    """The bridge's truth log: a FlightLog .npz with t (vehicle time) and the true state."""
    from ..flightlog import FlightLog

    p = Path(path)
    if not p.exists():
        return None
    try:
        return FlightLog.load(p)
    except Exception:   # noqa: BLE001 - reported as "not readable"
        return None


def _interpolate_truth(truth, t_query: np.ndarray) -> dict[str, np.ndarray]:
    t = np.asarray(truth["t"], dtype=float)
    out = {}
    for name in ("pos", "vel", "euler", "rates", "wrench"):
        if name not in truth:
            if name != "wrench":
                out[name] = np.full((len(t_query), 3), np.nan)
            continue
        v = np.asarray(truth[name], dtype=float)
        if name == "euler":
            v = np.unwrap(v, axis=0)
        cols = [np.interp(t_query, t, v[:, j], left=np.nan, right=np.nan) for j in range(v.shape[1])]
        arr = np.stack(cols, axis=1)
        if name == "euler":
            arr = (arr + np.pi) % (2 * np.pi) - np.pi
        out[name] = arr
    return out


def evaluate_log_dir(log_dir: str | Path, truth: str | None = None, plots: bool = True) -> dict[str, Any]:
    """signals.csv (+ truth) → metrics.json, flight.npz and the plots, in ``log_dir``."""
    from ..analysis.metrics import mse_table

    log_dir = Path(log_dir)
    summary = {}
    if (log_dir / "summary.json").exists():
        summary = json.loads((log_dir / "summary.json").read_text())
    cfg = {}
    if (log_dir / "config.json").exists():
        cfg = json.loads((log_dir / "config.json").read_text())
    if truth is None:
        truth = (cfg.get("log") or {}).get("truth")
    meta = {"controller": summary.get("controller"), "output_mode": summary.get("output"),
            "link": summary.get("link"), "firmware": summary.get("firmware"),
            "scenario": (cfg.get("flight") or {}).get("scenario")}
    log = flightlog_from_csv(log_dir / "signals.csv", truth, meta=meta)
    log.save(log_dir / "flight.npz")
    table = mse_table(log) if len(log) else {}
    metrics = {
        "format": METRICS_FORMAT,
        "kind": "companion flight over MAVLink",
        "scenario": meta["scenario"], "controller": meta["controller"], "output_mode": meta["output_mode"],
        "link": meta["link"], "firmware": meta["firmware"],
        "truth": log.meta["truth"],
        "metrics_note": ("true = error of the true simulated state (honest); estimated = error of the "
                         "state the controller believed (the paper's); x, y, z in the paper's z-up frame"),
        "mse": table,
        "flight": {k: summary.get(k) for k in ("exit_code", "end_reason", "loop", "stream_rates_hz")},
    }
    (log_dir / "metrics.json").write_text(jsonio.dumps(metrics, indent=2) + "\n")
    if plots and len(log):
        metrics["plots"] = make_plots(log, log_dir)
    return metrics


def make_plots(log, out_dir: Path) -> list[str]:
    """The paper-style figures, drawn by companion.analysis.plots (the same as sim-bridge evaluate)."""
    from ..analysis import plots

    made = plots.plot_flight(log, out_dir)
    return [str(p) for p in made]


def print_table(metrics: dict, out: IO[str]) -> None:
    table = metrics.get("mse") or {}
    if not table:
        print("MSE: no cycles on the trajectory to score", file=out)
        return
    axes = ("x", "y", "z", "phi", "theta", "psi")
    head = (f"MSE (eq. 43) over the trajectory, {metrics.get('controller')} / {metrics.get('output_mode')}, "
            f"{table.get('samples', 0)} cycles")
    print(head, file=out)
    print(f"{'metric':<12}" + "".join(f"{a:>11}" for a in axes), file=out)
    for m in ("true", "estimated"):
        row = table.get(m) or {}
        vals = "".join(f"{row.get(a, math.nan):>11.3e}" for a in axes)
        print(f"{m:<12}{vals}", file=out)
    rr = (table.get("rate_rmse") or {}).get("observer")
    if rr:
        print("observer rate RMSE [rad/s]: " + ", ".join(f"{k} {v:.4f}" for k, v in rr.items()), file=out)
    print(f"truth: {metrics.get('truth')}", file=out)

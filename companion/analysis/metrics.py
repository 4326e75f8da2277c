"""The paper's score (eq. 43) and the observer's rate error, from a FlightLog.

eq. 43:  e_MSE,i = 1/(t_f − t_i) ∫_{t_i}^{t_f} e_i(t)² dt,  i ∈ {x, y, z, φ, θ, ψ}

evaluated on the logged control cycles (uniform steps of 1/control_rate_hz), i.e. the mean of
e_i² over the rows in the window [t_i, t_f) — the rectangle rule at the control rate. The
window defaults to the whole flight (t_i = 0, t_f = the end); ``t0_s`` skips a start-up
transient (say so when you do: the paper does not state its window).

What the errors are:

* x, y, z — reference position minus position, in the paper's z-up frame
  (companion.frames.ned_to_paper: x = east, y = north, z = up).
* φ, θ, ψ — the attitude the controller COMMANDED minus the attitude, wrapped to (−π, π].
  The commanded attitude is the setpoint's quaternion when the controller sends an
  AttitudeTarget, otherwise the controller's own desired angles from its signals
  ``phi_d``, ``theta_d``, ``psi_d`` (rad; every controller of this project logs them);
  for ψ without either, the reference yaw. The paper's reference roll/pitch are the
  outer loop's desired angles too (its eq. 42). ZYX Euler angles in NED/FRD; converting to
  the paper's z-up axes flips the sign of θ and ψ errors only, so the squares are the same.

Two metrics, always labelled:

* ``true`` (honest): the errors of the TRUE simulated state.
* ``estimated`` (the paper's, which scores its estimated state): the errors of what the
  controller believed — its StateEstimate (observer) where it reports one, else the
  measurement it was given (a controller without an estimator flies on the measurement).
  ``estimate_source`` says which.

Rate RMSE: √mean((p̂ − p)²) per axis of the controller's rate estimate against the true
rates (``observer``), and of the raw gyro (``gyro``), for comparison.
"""

from __future__ import annotations

import math

import numpy as np

from ..flightlog import SP_ATTITUDE, FlightLog

AXES = ("x", "y", "z", "phi", "theta", "psi")
POSITION_AXES = AXES[:3]
ATTITUDE_AXES = AXES[3:]
RATE_AXES = ("p", "q", "r")
METRICS = ("true", "estimated")


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles to (−π, π]."""
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def ned_to_paper_array(v: np.ndarray) -> np.ndarray:
    """(N, 3) NED → the paper's z-up frame (x east, y north, z up); as frames.ned_to_paper."""
    return np.stack([v[:, 1], v[:, 0], -v[:, 2]], axis=1)


def quat_to_euler_array(q: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions (w, x, y, z) → (N, 3) ZYX Euler; as frames.quat_to_euler."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    phi = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    theta = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    psi = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([phi, theta, psi], axis=1)


def commanded_attitude(log: FlightLog) -> np.ndarray:
    """(N, 3) commanded (φ, θ, ψ): setpoint quaternion, else signals phi_d/theta_d/psi_d,
    else (ψ only) the reference yaw; NaN where none of these exists."""
    n = len(log)
    cmd = np.full((n, 3), np.nan)
    sig = log.signals
    for j, name in enumerate(("phi_d", "theta_d", "psi_d")):
        if name in sig:
            cmd[:, j] = sig[name]
    att = log["sp_kind"] == SP_ATTITUDE
    if att.any():
        cmd[att] = quat_to_euler_array(log["sp_q"][att])
    no_psi = ~np.isfinite(cmd[:, 2])
    cmd[no_psi, 2] = log["ref_yaw"][no_psi]
    return cmd


def believed_state(log: FlightLog) -> tuple[np.ndarray, np.ndarray, str]:
    """(position NED, Euler) the controller believed, and where it came from: its estimate
    in the rows where it reported one, the measurement elsewhere."""
    pos, eul = log["meas_pos"], log["meas_euler"]
    if "est_euler" not in log or not len(log):
        return pos, eul, "measurement"
    ok_e = np.isfinite(log["est_euler"]).all(axis=1)
    ok_p = np.isfinite(log["est_pos"]).all(axis=1)
    if not ok_e.any():
        return pos, eul, "measurement"
    eul = np.where(ok_e[:, None], log["est_euler"], eul)
    pos = np.where(ok_p[:, None], log["est_pos"], pos)
    if ok_e.all() and ok_p.all():
        return pos, eul, "estimate"
    return pos, eul, f"estimate in {100.0 * ok_e.mean():.1f} % of the cycles, measurement elsewhere"


def tracking_errors(log: FlightLog, metric: str = "true") -> dict[str, np.ndarray]:
    """Per-axis error time series (see the module doc) for ``metric`` "true" or "estimated"."""
    if metric not in METRICS:
        raise ValueError(f"metric {metric!r} unknown; one of {', '.join(METRICS)}")
    if metric == "true":
        pos, eul = log["pos"], log["euler"]
    else:
        pos, eul, _ = believed_state(log)
    ep = ned_to_paper_array(log["ref_pos"]) - ned_to_paper_array(pos)
    ea = wrap(commanded_attitude(log) - eul)
    return {"x": ep[:, 0], "y": ep[:, 1], "z": ep[:, 2], "phi": ea[:, 0], "theta": ea[:, 1], "psi": ea[:, 2]}


def _mse(e: np.ndarray) -> float:
    e = e[np.isfinite(e)]
    return float(np.mean(e * e)) if e.size else math.nan


def _rmse(a: np.ndarray, b: np.ndarray) -> dict[str, float] | None:
    ok = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
    if not ok.any():
        return None
    d = a[ok] - b[ok]
    r = np.sqrt(np.mean(d * d, axis=0))
    return {k: float(v) for k, v in zip(RATE_AXES, r)}


def mse_table(log: FlightLog, t0_s: float = 0.0, t1_s: float | None = None) -> dict:
    """eq. 43 per axis for both metrics over [t0_s, t1_s), plus the rate RMSE.

    Returns ``{"true": {axis: mse}, "estimated": {axis: mse}, "estimate_source": str,
    "rate_rmse": {"observer": {p, q, r} | None, "gyro": {p, q, r}},
    "observer_healthy_fraction": float | None, "window_s": [t0, t1], "samples": n}``.
    """
    w = log.window(t0_s, t1_s) if (t0_s > 0.0 or t1_s is not None) else log
    out: dict = {}
    for metric in METRICS:
        errs = tracking_errors(w, metric)
        out[metric] = {a: _mse(errs[a]) for a in AXES}
    out["estimate_source"] = believed_state(w)[2] if len(w) else "none"
    out["rate_rmse"] = {
        "observer": _rmse(w["est_rates"], w["rates"]) if "est_rates" in w else None,
        "gyro": _rmse(w["meas_gyro"], w["rates"]),
    }
    h = w["est_healthy"] if "est_healthy" in w else np.array([])
    h = h[np.isfinite(h)]
    out["observer_healthy_fraction"] = float(h.mean()) if h.size else None
    t = w["t"]
    out["window_s"] = [float(t[0]) if t.size else t0_s, float(t[-1] + (t[1] - t[0])) if t.size > 1 else t1_s]
    out["samples"] = int(t.size)
    return out


def takeoff_report(log: FlightLog) -> dict | None:
    """The take-off phase of a flight flown with one (companion.takeoff; ``meta["takeoff"]``
    and ``meta["trajectory_start_s"]``), scored on the TRUE state: time to lift-off (first
    cycle off the ground), time to the trajectory's start (climb + settling), overshoot above
    the take-off target (m, ≥ 0) and the peak tilt (deg) over the take-off phase, and the
    peak tilt over the first 5 s of the trajectory. None for a flight without a take-off."""
    meta = log.meta or {}
    to = meta.get("takeoff")
    t_start = meta.get("trajectory_start_s")
    if not to or not len(log):
        return None
    t = log["t"]
    t0 = float(t[0])
    end = float(t[-1]) + 1e-9 if t_start is None else float(t_start)
    phase = t < end
    off = np.flatnonzero(log["on_ground"] < 0.5)
    liftoff = float(t[off[0]] - t0) if off.size else None
    target_down = float(to["target_ned_m"][2])
    eul = log["euler"]
    tilt = np.degrees(np.arccos(np.clip(np.cos(eul[:, 0]) * np.cos(eul[:, 1]), -1.0, 1.0)))
    after = (t >= end) & (t < end + 5.0)
    height_over = target_down - log["pos"][phase, 2]
    return {
        "liftoff_s": liftoff,
        "trajectory_start_s": None if t_start is None else float(t_start) - t0,
        "timed_out": bool((to.get("measured") or {}).get("timed_out")),
        "overshoot_m": float(max(0.0, height_over.max())) if height_over.size else 0.0,
        "peak_tilt_deg": float(tilt[phase].max()) if phase.any() else 0.0,
        "peak_tilt_first_5s_deg": float(tilt[after].max()) if after.any() else None,
    }

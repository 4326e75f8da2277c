"""PX4's own flight log (ULog) of a session through real PX4, beside the bridge's truth.

PX4 SITL logs from boot (its logger's SITL default) into ``rootfs/log/<date>/<time>.ulg``; a
``sim-bridge px4-session`` keeps it in its output folder as ``px4/log/<date>/<time>.ulg``
(sim_bridge.px4_sitl.Px4Sitl ``keep_logs``), named as PX4 names it, so Flight Review and
PlotJuggler open it as any PX4 log. Here it is read with pyulog (PX4's own reader) and set
beside the truth: in lockstep PX4's clock is the HIL_SENSOR's ``time_usec``, which is the
bridge's simulated time, so a ULog timestamp and the truth's ``t`` are one time base (checked
by :func:`clock_offset_s` on the gyro, which is the bridge's own sensor as PX4 logged it).

What is read: PX4's estimate (``vehicle_local_position`` x, y, z, ``vehicle_attitude`` q,
``vehicle_angular_velocity``), its motor outputs (``actuator_motors``) and its IMU
(``sensor_combined`` gyro). Estimator outputs are placed at their ``timestamp_sample`` (the
instant the estimate is of), the rest at ``timestamp``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.frames import quat_to_euler

#: topic -> the fields read (all in the PX4 v1.15 message definitions)
TOPICS: dict[str, tuple[str, ...]] = {
    "vehicle_local_position": ("x", "y", "z", "vx", "vy", "vz", "xy_valid", "z_valid"),
    "vehicle_attitude": ("q[0]", "q[1]", "q[2]", "q[3]"),
    "vehicle_angular_velocity": ("xyz[0]", "xyz[1]", "xyz[2]"),
    "actuator_motors": ("control[0]", "control[1]", "control[2]", "control[3]"),
    "sensor_combined": ("gyro_rad[0]", "gyro_rad[1]", "gyro_rad[2]"),
}


class UlogError(RuntimeError):
    pass


@dataclass
class Px4Ulog:
    """The topics of :data:`TOPICS` as arrays: ``topics[name]["t_s"]`` (PX4's clock, s) and each
    field; a topic PX4 did not log is absent."""

    path: Path
    topics: dict[str, dict[str, np.ndarray]]

    def has(self, name: str) -> bool:
        return name in self.topics and len(self.topics[name]["t_s"]) > 0

    def t(self, name: str) -> np.ndarray:
        if not self.has(name):
            raise UlogError(f"{self.path}: PX4 logged no {name}")
        return self.topics[name]["t_s"]

    def stack(self, name: str, fields: tuple[str, ...] | None = None) -> np.ndarray:
        self.t(name)
        return np.stack([self.topics[name][f] for f in (fields or TOPICS[name])], axis=1)

    def logging_period_s(self, name: str) -> float:
        """The median spacing of the topic's samples: its logging period."""
        return float(np.median(np.diff(self.t(name))))

    def position_ned_m(self, valid_only: bool = False) -> np.ndarray:
        """PX4's local position; ``valid_only``: NaN where PX4 did not call it valid (xy_valid,
        z_valid: before its EKF has aligned, the estimate still runs in from where it started)."""
        p = self.stack("vehicle_local_position", ("x", "y", "z"))
        if valid_only:
            lp = self.topics["vehicle_local_position"]
            if "xy_valid" in lp and "z_valid" in lp:
                p = p.copy()
                p[(lp["xy_valid"] < 0.5) | (lp["z_valid"] < 0.5)] = np.nan
        return p

    def euler_rad(self) -> np.ndarray:
        """Roll, pitch, yaw of PX4's attitude estimate (ZYX, FRD body in NED)."""
        return np.array([quat_to_euler(q) for q in self.stack("vehicle_attitude")])

    def rates_rad_s(self) -> np.ndarray:
        return self.stack("vehicle_angular_velocity")


def _ulog_topics(paths, names: list[str]) -> dict[str, dict[str, np.ndarray]]:
    """``names`` from the ULogs ``paths`` (instance 0), raw: PX4's fields as logged, time order."""
    try:
        from pyulog import ULog
    except ImportError as exc:      # an extra, not the flight stack's
        raise UlogError(f"reading PX4's ULog needs pyulog ({exc})") from None
    parts: dict[str, list[dict[str, np.ndarray]]] = {}
    for path in paths:
        try:
            ulog = ULog(str(path), names)
        except Exception as exc:    # pyulog raises bare exceptions on truncated or foreign files
            raise UlogError(f"{path}: not a readable ULog ({type(exc).__name__}: {exc})") from None
        for d in ulog.data_list:
            if d.multi_id == 0:
                parts.setdefault(d.name, []).append(d.data)
    out = {}
    for name, chunks in parts.items():
        keys = set.intersection(*(set(c) for c in chunks))
        merged = {k: np.concatenate([np.asarray(c[k]) for c in chunks]) for k in keys}
        order = np.argsort(merged["timestamp"], kind="stable")
        out[name] = {k: v[order] for k, v in merged.items()}
    return out


def read_px4_ulog(paths: str | Path | list[Path]) -> Px4Ulog:
    """The ULog at ``paths``, or several of one PX4 run as one (PX4 closes its log at a disarm
    and opens a new one at the next arming: :func:`session_ulogs`), their samples in time
    order. UlogError naming the file where pyulog cannot read it."""
    files = [Path(p) for p in paths] if isinstance(paths, list) else [Path(paths)]
    if not files:
        raise UlogError("no ULog to read")
    topics: dict[str, dict[str, np.ndarray]] = {}
    for name, raw in _ulog_topics(files, list(TOPICS)).items():
        stamp = raw["timestamp_sample"] if "timestamp_sample" in raw else raw["timestamp"]
        cols = {"t_s": np.asarray(stamp, dtype=float) * 1e-6}
        cols.update({f: np.asarray(raw[f], dtype=float) for f in TOPICS[name] if f in raw})
        order = np.argsort(cols["t_s"], kind="stable")
        topics[name] = {k: v[order] for k, v in cols.items()}
    return Px4Ulog(files[0] if len(files) == 1 else files[0].parent, topics)


def session_ulogs(session_dir: str | Path) -> list[Path]:
    """The ULogs a px4-session kept (``px4/log/<date>/<time>.ulg``: the first from PX4's boot to
    its first disarm, then one per arming), oldest first."""
    return sorted(Path(session_dir).glob("px4/log/*/*.ulg"))


def clock_offset_s(ulog: Px4Ulog, truth, max_lag_s: float = 0.1, step_s: float = 0.001) -> float:
    """The shift of PX4's clock against the truth's that best lays PX4's logged gyro on the
    truth's body rates (least squares over lags of ±``max_lag_s``): ~0 in lockstep."""
    t_g = ulog.t("sensor_combined")
    gyro = ulog.stack("sensor_combined")
    tt = np.asarray(truth["t"], dtype=float)
    rates = np.asarray(truth["rates"], dtype=float)
    inside = (t_g > tt[0] + max_lag_s) & (t_g < tt[-1] - max_lag_s)
    if inside.sum() < 100:
        raise UlogError(f"{ulog.path}: too few gyro samples inside the truth's time to align the clocks")
    lags = np.arange(-max_lag_s, max_lag_s + step_s / 2, step_s)
    cost = [np.mean([(gyro[inside, j] - np.interp(t_g[inside] + lag, tt, rates[:, j])) ** 2 for j in range(3)])
            for lag in lags]
    return float(lags[int(np.argmin(cost))])


def estimate_errors(ulog: Px4Ulog, truth_px4_frame, t0_s: float | None = None, t1_s: float | None = None) -> dict:
    """PX4's estimate against the truth (its positions already in PX4's local frame), over the
    samples in [t0_s, t1_s] (default: the whole log) at which the truth is airborne: RMS and max
    of the position error per axis (m), of the heading error (deg, wrapped), of roll and pitch
    (deg), and of the body rates (rad/s)."""
    tt = np.asarray(truth_px4_frame["t"], dtype=float)
    air = (np.asarray(truth_px4_frame["on_ground"], dtype=float).reshape(-1) < 0.5).astype(float)
    if not air.any():
        raise UlogError("the vehicle never left the ground: no estimate error in flight")
    t0_s = float(tt[0]) if t0_s is None else t0_s
    t1_s = float(tt[-1]) if t1_s is None else t1_s

    def window(name):
        t = ulog.t(name)
        w = (t >= max(t0_s, tt[0])) & (t <= min(t1_s, tt[-1])) & (np.interp(t, tt, air) > 0.5)
        if not w.any():
            raise UlogError(f"{ulog.path}: no {name} sample while airborne in [{t0_s:g}, {t1_s:g}] s")
        return w

    def truth_at(t, col):
        v = np.asarray(truth_px4_frame[col], dtype=float)
        if col == "euler":
            v = v.copy()
            v[:, 2] = np.unwrap(v[:, 2])
        return np.stack([np.interp(t, tt, v[:, j]) for j in range(v.shape[1])], axis=1)

    out: dict = {"t_window_s": [t0_s, t1_s]}
    w = window("vehicle_local_position")
    err = ulog.position_ned_m()[w] - truth_at(ulog.t("vehicle_local_position")[w], "pos")
    out["position_m"] = {"samples": int(w.sum()),
                         "rms": dict(zip("xyz", np.sqrt(np.mean(err ** 2, axis=0)).tolist())),
                         "max": dict(zip("xyz", np.abs(err).max(axis=0).tolist()))}
    w = window("vehicle_attitude")
    e = ulog.euler_rad()[w] - truth_at(ulog.t("vehicle_attitude")[w], "euler")
    e = np.degrees((e + np.pi) % (2 * np.pi) - np.pi)
    out["attitude_deg"] = {"samples": int(w.sum()),
                           "rms": dict(zip(("roll", "pitch", "heading"), np.sqrt(np.mean(e ** 2, axis=0)).tolist())),
                           "max": dict(zip(("roll", "pitch", "heading"), np.abs(e).max(axis=0).tolist()))}
    w = window("vehicle_angular_velocity")
    e = ulog.rates_rad_s()[w] - truth_at(ulog.t("vehicle_angular_velocity")[w], "rates")
    out["rates_rad_s"] = {"samples": int(w.sum()), "rms": dict(zip("pqr", np.sqrt(np.mean(e ** 2, axis=0)).tolist()))}
    return out


#: vehicle_status.nav_state of OFFBOARD (PX4's NAVIGATION_STATE_OFFBOARD)
NAV_STATE_OFFBOARD = 14


def _offboard(status: dict[str, np.ndarray] | None, t_us: np.ndarray) -> np.ndarray:
    """Which of the instants ``t_us`` PX4 was in OFFBOARD at (its vehicle_status)."""
    if status is None or not len(status["timestamp"]):
        return np.zeros(len(t_us), dtype=bool)
    i = np.searchsorted(status["timestamp"], t_us, side="right") - 1
    nav = np.asarray(status["nav_state"])
    return (i >= 0) & (nav[np.clip(i, 0, None)] == NAV_STATE_OFFBOARD)


def _round_trip_stats(rt_ms: np.ndarray, how: str) -> dict:
    if not len(rt_ms):
        raise UlogError(f"no setpoint of the companion's found in PX4's log ({how})")
    q = np.percentile(rt_ms, [50, 90, 99])

    def us(v) -> float:     # PX4's clock is in µs: what is below is the float's noise
        return round(float(v), 3)

    return {"how": how, "samples": int(len(rt_ms)), "median_ms": us(q[0]), "p90_ms": us(q[1]),
            "p99_ms": us(q[2]), "max_ms": us(rt_ms.max()), "min_ms": us(rt_ms.min())}


def setpoint_round_trip(ulog_paths, output: str, signals: dict[str, np.ndarray] | None = None) -> dict:
    """The loop's round trip as PX4 saw it: from the PX4 sample the companion answered to PX4's
    receipt of the answer [ms] (median, p90, p99, max over the samples PX4 logged in OFFBOARD).

    * ``thrust_torque`` (over uXRCE-DDS): the companion stamps its torque setpoint's
      ``timestamp_sample`` with the vehicle_odometry sample it answers (companion.dds.link);
      PX4's allocator, run by that setpoint, copies it into ``actuator_motors`` beside its own
      time (``timestamp``): their difference.
    * ``rates`` (over MAVLink): ``vehicle_rates_setpoint.timestamp`` is the instant PX4's
      MAVLink receiver took the SET_ATTITUDE_TARGET; which ATTITUDE it answered is in the
      companion's log (``signals``: ``t_s``, the answered sample's vehicle time, and ``sp_p``,
      ``sp_q``, ``sp_r``), matched on the rates as float32 (MAVLink's); ATTITUDE's time_boot_ms
      is PX4's vehicle_attitude timestamp cut to the ms, so this reads up to 1 ms long.

    Other outputs: ValueError (their setpoints carry no sample time PX4 logs with a receipt)."""
    paths = list(ulog_paths) if isinstance(ulog_paths, (list, tuple)) else [ulog_paths]
    if output == "thrust_torque":
        topics = _ulog_topics(paths, ["actuator_motors", "vehicle_status"])
        m = topics.get("actuator_motors")
        if m is None:
            raise UlogError(f"{paths[0]}: PX4 logged no actuator_motors")
        ts = m["timestamp"].astype(np.int64)
        sample = m["timestamp_sample"].astype(np.int64)
        keep = _offboard(topics.get("vehicle_status"), ts) & (sample > 0)
        return _round_trip_stats((ts[keep] - sample[keep]) * 1e-3,
                                 "actuator_motors timestamp - timestamp_sample, in OFFBOARD")
    if output == "rates":
        if signals is None:
            raise ValueError("the rates round trip needs the companion's log (signals)")
        topics = _ulog_topics(paths, ["vehicle_rates_setpoint", "vehicle_status"])
        r = topics.get("vehicle_rates_setpoint")
        if r is None:
            raise UlogError(f"{paths[0]}: PX4 logged no vehicle_rates_setpoint")
        sent: dict[tuple, list[float]] = {}      # the rates sent -> the answered samples' times [s]
        for t, p, q, rr in zip(signals["t_s"], signals["sp_p"], signals["sp_q"], signals["sp_r"]):
            if np.isfinite(p):
                sent.setdefault((np.float32(p), np.float32(q), np.float32(rr)), []).append(float(t))
        ts = r["timestamp"].astype(np.int64)
        off = _offboard(topics.get("vehicle_status"), ts)
        rt = []
        for k in np.flatnonzero(off):
            times = sent.get((np.float32(r["roll"][k]), np.float32(r["pitch"][k]), np.float32(r["yaw"][k])))
            if not times:
                continue
            # the latest sample answered with these rates before PX4 took them (a hover's rates
            # repeat); its time_boot_ms may lie up to 1 ms after PX4's receipt in µs
            i = int(np.searchsorted(times, ts[k] * 1e-6 + 1e-3, side="right")) - 1
            if i >= 0:
                rt.append(ts[k] * 1e-3 - times[i] * 1e3)
        return _round_trip_stats(np.asarray(rt), "vehicle_rates_setpoint timestamp - the answered ATTITUDE's "
                                                 "time_boot_ms, matched on the rates, in OFFBOARD")
    raise ValueError(f"no round trip from PX4's log for output {output!r} (thrust_torque or rates)")


#: vehicle_command.command of a mode change (MAVLink's MAV_CMD_DO_SET_MODE)
VEHICLE_CMD_DO_SET_MODE = 176


def offboard_exit(ulog_paths, setpoint_topic: str | None = None) -> dict:
    """Where PX4 first left OFFBOARD (its ``vehicle_status`` nav_state) and what it logged of the
    companion's offboard stream around it: ``offboard_control_mode`` is published in PX4 only by
    what receives an offboard setpoint stream (its MAVLink receiver, its uXRCE-DDS bridge), so its
    last sample is where the companion's stream ended, to within the topic's logging period
    (``period_s``: PX4's logger keeps one sample per 100 ms of it). Also the mode commands
    (``vehicle_command`` DO_SET_MODE, every one logged) PX4 got while in OFFBOARD up to its
    exit, when PX4 itself first flagged the stream lost (``failsafe_flags``
    offboard_control_signal_lost, COM_OF_LOSS_T after the stream's last sample: ``lost_s``, None
    where it never did), and, given ``setpoint_topic`` (e.g. ``vehicle_torque_setpoint``, which PX4's logger
    keeps at 50 Hz), that topic's last sample before the exit (PX4's own controllers publish it
    again once they fly). Times in PX4's clock [s]; over uXRCE-DDS PX4's bridge stamps what it
    receives min(the sender's stamp less its time offset, its own time of receipt) (its ucdr
    deserialisers), which on SIH was the receipt in every sample read (multiples of SIH's 4 ms
    step). UlogError where PX4 never flew OFFBOARD or never left it."""
    paths = list(ulog_paths) if isinstance(ulog_paths, (list, tuple)) else [ulog_paths]
    names = ["vehicle_status", "offboard_control_mode", "vehicle_command", "failsafe_flags"] \
        + ([setpoint_topic] if setpoint_topic else [])
    topics = _ulog_topics(paths, names)
    setpoint = topics.get(setpoint_topic) if setpoint_topic else None
    if setpoint_topic and setpoint is None:
        raise UlogError(f"{paths[0]}: PX4 logged no {setpoint_topic}")
    return offboard_exit_of(topics.get("vehicle_status"), topics.get("offboard_control_mode"), str(paths[0]),
                            commands=topics.get("vehicle_command"), setpoint=setpoint,
                            failsafe=topics.get("failsafe_flags"))


def offboard_exit_of(status: dict[str, np.ndarray] | None, ocm: dict[str, np.ndarray] | None, where: str,
                     commands: dict[str, np.ndarray] | None = None,
                     setpoint: dict[str, np.ndarray] | None = None,
                     failsafe: dict[str, np.ndarray] | None = None) -> dict:
    """:func:`offboard_exit` on the topics as read (``timestamp`` [µs], ``nav_state``; the
    commands' ``command``, ``param2`` main mode, ``param3`` sub mode, ``source_system``,
    ``source_component``; failsafe_flags' ``offboard_control_signal_lost``)."""
    if status is None or ocm is None or not len(ocm["timestamp"]) or not len(status["timestamp"]):
        raise UlogError(f"{where}: PX4 logged no offboard stream (vehicle_status, offboard_control_mode)")
    nav = np.asarray(status["nav_state"]).astype(int)
    t = np.asarray(status["timestamp"], dtype=np.int64)
    on = np.flatnonzero(nav == NAV_STATE_OFFBOARD)
    if not len(on):
        raise UlogError(f"{where}: PX4 was never in OFFBOARD")
    off = np.flatnonzero((nav != NAV_STATE_OFFBOARD) & (np.arange(len(nav)) > on[0]))
    if not len(off):
        raise UlogError(f"{where}: PX4 never left OFFBOARD")
    k = int(off[0])
    t_on, t_off = int(t[on[0]]), int(t[k])
    stamps = np.asarray(ocm["timestamp"], dtype=np.int64)
    out = {"t_entered_s": t_on * 1e-6, "t_left_s": t_off * 1e-6, "nav_state_after": int(nav[k]),
           "last_offboard_control_mode_s": float(stamps.max()) * 1e-6,
           "period_s": float(np.median(np.diff(stamps))) * 1e-6 if len(stamps) > 1 else float("nan"),
           "mode_commands": [], "lost_s": None}
    if failsafe is not None and len(failsafe["timestamp"]):
        tf = np.asarray(failsafe["timestamp"], dtype=np.int64)
        lost = np.flatnonzero((np.asarray(failsafe["offboard_control_signal_lost"]) != 0) & (tf > t_on))
        if len(lost):
            out["lost_s"] = float(tf[lost[0]]) * 1e-6
    if commands is not None and len(commands["timestamp"]):
        tc = np.asarray(commands["timestamp"], dtype=np.int64)
        for i in np.flatnonzero((np.asarray(commands["command"]) == VEHICLE_CMD_DO_SET_MODE)
                                & (tc > t_on) & (tc <= t_off)):
            out["mode_commands"].append({
                "t_s": float(tc[i]) * 1e-6, "main_mode": int(commands["param2"][i]),
                "sub_mode": int(commands["param3"][i]), "source_system": int(commands["source_system"][i]),
                "source_component": int(commands["source_component"][i])})
    if setpoint is not None:
        ts = np.asarray(setpoint["timestamp"], dtype=np.int64)
        before = ts[(ts > t_on) & (ts < t_off)]
        if not len(before):
            raise UlogError(f"{where}: PX4 logged none of the setpoint topic while in OFFBOARD")
        out["last_setpoint_s"] = float(before.max()) * 1e-6
        out["setpoint_period_s"] = float(np.median(np.diff(before))) * 1e-6 if len(before) > 1 else float("nan")
    return out


def plot_px4_against_truth(ulog: Px4Ulog, truth_px4_frame, path: str | Path, companion_cols: dict | None = None,
                           title: str = "") -> Path:
    """One figure on PX4's clock: position (truth, PX4's estimate, the companion's reference if
    given), roll/pitch/yaw and body rates (truth, PX4's estimate), PX4's motor outputs."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tt = np.asarray(truth_px4_frame["t"], dtype=float)
    fig, ax = plt.subplots(4, 3, figsize=(15, 11), sharex=True)
    tp = ulog.t("vehicle_local_position")
    for j, a in enumerate("xyz"):
        ax[0, j].plot(tt, truth_px4_frame["pos"][:, j], "k", lw=1.2, label="truth")
        ax[0, j].plot(tp, ulog.position_ned_m()[:, j], "C1", lw=0.9, label="PX4 estimate")
        if companion_cols is not None and f"ref_{a}" in companion_cols:
            ax[0, j].plot(companion_cols["t_s"], companion_cols[f"ref_{a}"], "C2--", lw=0.8, label="companion reference")
        ax[0, j].set_ylabel(f"{a} [m] (PX4 local NED)")
    ta = ulog.t("vehicle_attitude")
    eul = ulog.euler_rad()
    for j, a in enumerate(("roll", "pitch", "yaw")):
        ax[1, j].plot(tt, np.degrees(truth_px4_frame["euler"][:, j]), "k", lw=1.2)
        ax[1, j].plot(ta, np.degrees(eul[:, j]), "C1", lw=0.9)
        ax[1, j].set_ylabel(f"{a} [deg]")
    tr = ulog.t("vehicle_angular_velocity")
    rates = ulog.rates_rad_s()
    for j, a in enumerate("pqr"):
        ax[2, j].plot(tt, truth_px4_frame["rates"][:, j], "k", lw=1.2)
        ax[2, j].plot(tr, rates[:, j], "C1", lw=0.7)
        ax[2, j].set_ylabel(f"{a} [rad/s]")
    if ulog.has("actuator_motors"):
        tm, mot = ulog.t("actuator_motors"), ulog.stack("actuator_motors")
        for j in range(4):
            ax[3, 0].plot(tm, mot[:, j], lw=0.8, label=f"motor {j + 1}")
        ax[3, 0].set_ylabel("PX4 actuator_motors [0-1]")
        ax[3, 0].legend(fontsize=7)
    for j in (1, 2):
        ax[3, j].axis("off")
    for a in ax[-1] if ulog.has("actuator_motors") else ax[-2]:
        a.set_xlabel("t [s] (PX4's clock = the simulation's)")
    ax[0, 0].legend(fontsize=7)
    fig.suptitle(title or f"PX4's estimate ({ulog.path.name}) against the bridge's truth")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path

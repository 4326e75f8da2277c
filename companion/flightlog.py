"""The flight log: one format for every flight, simulated or flown.

:class:`FlightLog` holds numpy arrays, one row per control cycle (``log["pos"]`` or
``log.pos``), plus ``signals`` (name → array) and ``meta``; it saves to / loads from ``.npz``.
The in-process runner, the bridge's truth log and the companion's flight logs all write it,
so :mod:`companion.analysis.metrics` scores any of them the same way and
:mod:`companion.analysis.plots` draws them. It lives on the flight-stack side of the layer
line (docs/index.md): the simulator imports it, never the other way round.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import jsonio
from .messages import ActuatorTarget, AttitudeTarget, RatesTarget, Setpoint

NAN = float("nan")
_NAN3 = (NAN, NAN, NAN)
_NAN4 = (NAN, NAN, NAN, NAN)

#: setpoint kind codes in FlightLog["sp_kind"]
SP_NONE, SP_ATTITUDE, SP_RATES, SP_ACTUATORS = -1, 0, 1, 2

LOG_FORMAT_VERSION = 1

#: column name → number of components (1 = a plain vector of length N)
COLUMNS: dict[str, int] = {
    "t": 1,
    # true state
    "pos": 3, "vel": 3, "euler": 3, "rates": 3, "rotor_speeds": 4, "on_ground": 1,
    # measurement
    "meas_pos": 3, "meas_vel": 3, "meas_euler": 3, "meas_gyro": 3,
    # reference
    "ref_pos": 3, "ref_vel": 3, "ref_acc": 3, "ref_yaw": 1,
    # controller's estimate
    "est_pos": 3, "est_vel": 3, "est_euler": 3, "est_rates": 3, "est_healthy": 1,
    # setpoint applied over the cycle
    "sp_kind": 1, "sp_q": 4, "sp_thrust": 1, "sp_yaw_rate_ff": 1, "sp_rates": 3, "sp_torque": 3,
    # what the emulated PX4 did with it (rates setpoint and normalised torque of its loops)
    "px4_rates_sp": 3, "px4_torque": 3,
    # actuators
    "motor_cmd": 4, "wrench": 4, "wind": 3,
    "fallback": 1,
}


class FlightLog:
    """One flight: a dict of numpy arrays (one row per control cycle) plus ``meta``.

    Columns (see COLUMNS): ``t``; true ``pos vel euler rates rotor_speeds on_ground``;
    ``meas_*``; ``ref_pos ref_vel ref_acc ref_yaw``; ``est_*`` (NaN without an estimator);
    ``sp_kind`` (0 attitude, 1 rates, 2 actuators), ``sp_q sp_thrust sp_yaw_rate_ff sp_rates
    sp_torque`` (NaN where the kind has no such field); ``px4_rates_sp px4_torque``;
    ``motor_cmd`` (u_i at t_k), ``wrench`` (T [N], τ [N m] produced by the rotors at t_k),
    ``wind`` (NED m/s); ``fallback``; and ``signals`` (name → array, NaN where absent).
    All in NED/FRD, SI.
    """

    def __init__(self, data: dict[str, np.ndarray], signals: dict[str, np.ndarray] | None = None,
                 meta: dict | None = None):
        self.data = data
        self.signals = signals or {}
        self.meta = meta or {}

    def __getitem__(self, key: str) -> np.ndarray:
        return self.data[key]

    def __getattr__(self, key: str) -> np.ndarray:
        data = self.__dict__.get("data")
        if data is not None and key in data:
            return data[key]
        raise AttributeError(key)

    def __len__(self) -> int:
        return int(self.data["t"].shape[0])

    def __contains__(self, key: str) -> bool:
        return key in self.data

    @property
    def has_estimate(self) -> bool:
        e = self.data.get("est_rates")
        return e is not None and bool(np.isfinite(e).any())

    # ---------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {f"col/{k}": v for k, v in self.data.items()}
        arrays.update({f"sig/{k}": v for k, v in self.signals.items()})
        arrays["meta_json"] = np.array(jsonio.dumps({"format_version": LOG_FORMAT_VERSION, **self.meta}))
        with open(path, "wb") as f:
            np.savez_compressed(f, **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "FlightLog":
        with np.load(Path(path), allow_pickle=False) as z:
            data = {k[4:]: z[k] for k in z.files if k.startswith("col/")}
            signals = {k[4:]: z[k] for k in z.files if k.startswith("sig/")}
            meta = json.loads(str(z["meta_json"])) if "meta_json" in z.files else {}
        if "t" not in data:
            raise ValueError(f"{path}: not a flight log (no 't' column)")
        return cls(data, signals, meta)

    def window(self, t0_s: float = 0.0, t1_s: float | None = None) -> "FlightLog":
        """The rows with t0 ≤ t < t1 (a view for metrics and plots)."""
        t = self.data["t"]
        m = t >= t0_s
        if t1_s is not None:
            m &= t < t1_s
        return FlightLog({k: v[m] for k, v in self.data.items()}, {k: v[m] for k, v in self.signals.items()},
                         dict(self.meta))



def columns_from_rows(arr: np.ndarray) -> dict[str, np.ndarray]:
    """An (n, sum(COLUMNS widths)) array of logged rows → FlightLog's named columns."""
    data: dict[str, np.ndarray] = {}
    j = 0
    for name, w in COLUMNS.items():
        col = arr[:, j:j + w]
        data[name] = col[:, 0].copy() if w == 1 else col.copy()
        j += w
    data["on_ground"] = data["on_ground"].astype(bool)
    data["fallback"] = data["fallback"].astype(bool)
    data["sp_kind"] = data["sp_kind"].astype(np.int8)
    return data  # est_healthy stays float: NaN where there was no estimate


def setpoint_fields(sp: Setpoint | None) -> tuple:
    """(kind, q4, thrust, yaw_rate_ff, rates3, torque3) with NaN where not applicable."""
    if isinstance(sp, AttitudeTarget):
        return (SP_ATTITUDE, *sp.q, sp.thrust_norm, sp.yaw_rate_ff_rad_s, *_NAN3, *_NAN3)
    if isinstance(sp, RatesTarget):
        return (SP_RATES, *_NAN4, sp.thrust_norm, NAN, *sp.rates_frd_rad_s, *_NAN3)
    if isinstance(sp, ActuatorTarget):
        return (SP_ACTUATORS, *_NAN4, sp.thrust_norm, NAN, *_NAN3, *sp.torque_norm)
    return (SP_NONE, *_NAN4, NAN, NAN, *_NAN3, *_NAN3)

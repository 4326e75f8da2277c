"""The NDI + fast terminal sliding-mode controller (Akhtar et al. 2024, §3.3–3.4, corrected) of
one vehicle: :class:`NdiFtsmc`, what flies, and :func:`make_ndi_ftsmc`, the registry's factory.

The controller's arithmetic is :mod:`companion.control.ndi_ftsmc_kernels` (its docstring has
the control law; docs/control.md the derivation); this class owns one vehicle's buffer (state,
constants, this cycle's outputs) and turns messages into the kernels' arguments and their
outputs into messages. A cycle is two calls into the kernels around the observer's own step:
the observer (``companion.estimation``) is a separate object, told the wrench applied over the
last step and asked for its attitude and rate estimate. The log signals are a
:class:`CycleSignals` mapping over the cycle's values that becomes a dict only when something
reads it (the log formats its rows after the setpoint is sent). Cost: benchmarks/
controller_step.py.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, MutableMapping
from pathlib import Path
from typing import Any

import numpy as np

from .. import jit
from ..estimation import build_observer
from ..messages import (
    ActuatorTarget,
    AttitudeTarget,
    ControlOutput,
    Measurement,
    OutputMode,
    RatesTarget,
    StateEstimate,
    TrajectoryPoint,
)
from ..mixer import Mixer
from ..vehicle import VehicleParams
from . import ndi_ftsmc_kernels as K
from .gains import Gains, load_gains
from .ndi_ftsmc_kernels import LIFTOFF_CLEARANCE_M, RATE_LIMIT_GAIN_1_S, SIGNAL_NAMES, TAKEOFF_TILT_SLEW_RAD_S

__all__ = ["LIFTOFF_CLEARANCE_M", "RATE_LIMIT_GAIN_1_S", "SIGNAL_NAMES", "TAKEOFF_TILT_SLEW_RAD_S", "CycleSignals",
           "NdiFtsmc", "make_ndi_ftsmc"]

_N_SIG = len(SIGNAL_NAMES)
_O_SP, _O_YAW_FF, _O_EST_POS, _O_EST_VEL = K.O_SP, K.O_YAW_FF, K.O_EST_POS, K.O_EST_VEL
_O_THRUST_NORM = K.O_THRUST_NORM


def _finite3(v: Any) -> bool:
    try:
        return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])
    except (TypeError, IndexError):
        return False


def _xyz(v: Any) -> tuple[float, float, float]:
    """v[0], v[1], v[2], or NaNs (then "not finite") for a malformed vector (None, too short)."""
    try:
        return v[0], v[1], v[2]
    except (TypeError, IndexError):
        return math.nan, math.nan, math.nan


def _frozen(cls, **fields):
    """A frozen dataclass's instance without its __init__'s object.__setattr__ per field (a
    third of the cost of building the cycle's messages); ``fields`` must name every field."""
    o = object.__new__(cls)
    o.__dict__.update(fields)
    return o


_SIGNAL_INDEX = {name: i for i, name in enumerate(SIGNAL_NAMES)}


class CycleSignals(MutableMapping):
    """One cycle's log signals: the controller's values (a list, in SIGNAL_NAMES's order) and
    the observer's (a dict, or a callable that makes it), made into a dict the first time
    anything reads them. Values are this cycle's: the list and the observer's dict are taken
    when the cycle runs, so a row the log formats later is the cycle's own. One controller value
    (``get("healthy")``, the output check's every cycle) is read without making the dict: the
    observer's signals are all named ``obs_*``, so they never hide a controller key
    (tests/test_companion_units.py checks it)."""

    __slots__ = ("_d", "_extra", "_values")

    def __init__(self, values: list[float], extra: Any = None):
        self._values = values
        self._extra = extra
        self._d: dict[str, float] | None = None

    def _dict(self) -> dict[str, float]:
        d = self._d
        if d is None:
            d = self._d = dict(zip(SIGNAL_NAMES, self._values))
            extra = self._extra
            if extra is not None:
                d.update(extra() if callable(extra) else extra)
        return d

    def __getitem__(self, key: str) -> float:
        if self._d is None:
            i = _SIGNAL_INDEX.get(key)
            if i is not None and i < len(self._values):
                return self._values[i]
        return self._dict()[key]

    def get(self, key: str, default: Any = None) -> Any:
        if self._d is None:
            i = _SIGNAL_INDEX.get(key)
            if i is not None and i < len(self._values):
                return self._values[i]
        return self._dict().get(key, default)

    def __setitem__(self, key: str, value: float) -> None:
        self._dict()[key] = value

    def __delitem__(self, key: str) -> None:
        del self._dict()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._dict())

    def __len__(self) -> int:
        return len(self._dict())

    def __contains__(self, key: object) -> bool:
        return key in self._dict()

    def __eq__(self, other: object) -> bool:
        return self._dict() == (dict(other) if isinstance(other, CycleSignals) else other)

    def __repr__(self) -> str:
        return f"CycleSignals({self._dict()!r})"

    def copy(self) -> dict[str, float]:
        return dict(self._dict())


class NdiFtsmc:
    """The paper's controller (NDI + fast terminal SMC, outer position + inner attitude loop),
    with an optional rate observer (``companion.estimation``), in one of three output modes.

    ``backend``: the kernels' (``companion.jit``: "compiled", the default, or "interpreted",
    the same source run by CPython for debugging; None: $COMPANION_KERNELS, else compiled)."""

    def __init__(
        self,
        params: VehicleParams,
        gains: Gains | str | Path | None = None,
        output_mode: OutputMode | str = OutputMode.ACTUATORS,
        observer: Any = None,
        name: str = "ndi_ftsmc",
        backend: str | None = None,
    ):
        if not isinstance(gains, Gains):
            gains = load_gains(gains)
        self.params = params
        self.gains = gains
        self.output_mode = OutputMode(output_mode)
        self.observer = observer
        self.name = name
        self.backend = jit.resolve_backend(backend)
        self._pre = jit.select(K._pre, self.backend)
        self._post = jit.select(K._post, self.backend)
        self._post_attitude = jit.select(K._post_attitude, self.backend)
        self._safe = jit.select(K._safe, self.backend)
        self._reset = jit.select(K._reset, self.backend)
        self._set_landed = jit.select(K._set_landed, self.backend)
        self.mixer = Mixer(params)
        self.position_gains, self.attitude_gains = K.loop_gains(gains, self.output_mode)
        buf = self._buf = np.zeros(K.N_BUF)
        K.fill_parameters(buf, params, gains, self.output_mode, self.mixer)
        self._st = buf[0:K.N_STATE]
        self._out = buf[K.O_OUT:K.O_OUT + K.N_OUT]
        # PX4's attitude model in attitude mode takes the measured quaternion where there is one
        self._quat_in = K.px4_model_used(gains, self.output_mode) and self.output_mode is OutputMode.ATTITUDE
        self._landed_override: bool | None = None
        self._reset(buf, 0.0, False, 0.0, math.nan)
        self._set_landed(buf, -1.0)
        self.last_fault = ""

    # ------------------------------------------------------------------------------------
    @property
    def landed_override(self) -> bool | None:
        """set_landed()'s verdict: an external land detector's, None = the built-in heuristic."""
        return self._landed_override

    @property
    def _n_nonfinite(self) -> int:
        """Safe setpoints since the reset."""
        return int(self._st[K.S_N_SAFE])

    def set_landed(self, landed: bool | None) -> None:
        """An external land detector's verdict (e.g. PX4's EXTENDED_SYS_STATE landed_state):
        True/False overrides the built-in heuristic, None returns to it. `companion fly` does
        not call it (it flies on the heuristic, as the in-process runner does); the ground's
        rules still hold after "in air" until the climb clears LIFTOFF_CLEARANCE_M.
        "In air" before the first update after a reset (a flight that starts in the air, as
        the paper's simulation does) starts with the full tilt limit, not the take-off's."""
        self._landed_override = landed
        self._set_landed(self._buf, -1.0 if landed is None else (1.0 if landed else 0.0))

    def reset(self, meas: Measurement) -> None:
        """Forget all internal state (integrators, filters, land detector, observer) and start
        from ``meas``."""
        yaw = meas.euler_rad[2] if _finite3(meas.euler_rad) else 0.0
        pz = meas.pos_ned_m[2] if _finite3(meas.pos_ned_m) else math.nan
        self._reset(self._buf, meas.t_s, True, yaw, pz)
        self.last_fault = ""
        if self.observer is not None:
            eul = meas.euler_rad if _finite3(meas.euler_rad) else (0.0, 0.0, 0.0)
            gyro = meas.gyro_frd_rad_s if _finite3(meas.gyro_frd_rad_s) else (0.0, 0.0, 0.0)
            self.observer.reset(tuple(eul), tuple(gyro))

    # ------------------------------------------------------------------------------------
    def update(self, meas: Measurement, ref: TrajectoryPoint) -> ControlOutput:
        """One control cycle at ``meas.t_s``; the safe setpoint (flagged in the signals) on
        non-finite or malformed input."""
        try:
            return self._update(meas, ref)
        except (ValueError, ZeroDivisionError, OverflowError, TypeError, IndexError) as exc:
            # Never die in flight: anything unexpected becomes the safe setpoint, flagged.
            return self._safe_output(meas, f"{type(exc).__name__}: {exc}")

    def update_attitude(self, meas: Measurement, phi_d: float, theta_d: float, psi_d: float,
                        yaw_rate_d: float, thrust_norm: float) -> ControlOutput:
        """Attitude only (the test rig, paper §4.5): the observer and the inner NDI-FTSMC loop on
        a commanded attitude (rad) and yaw rate (rad/s), with the collective thrust given
        (normalised 0..1); no position loop. The land detector is the caller's (``set_landed``;
        on a stand there is no ground contact: ``set_landed(False)``)."""
        try:
            inputs = (*_xyz(meas.pos_ned_m), *_xyz(meas.vel_ned_m_s), *_xyz(meas.euler_rad))
            return self._cycle(meas, False, inputs,
                               (phi_d, theta_d, psi_d, yaw_rate_d, thrust_norm, 0.0, 0.0, 0.0, 0.0), 0.0, 0.0)
        except (ValueError, ZeroDivisionError, OverflowError, TypeError, IndexError) as exc:
            return self._safe_output(meas, f"{type(exc).__name__}: {exc}")

    def _update(self, meas: Measurement, ref: TrajectoryPoint) -> ControlOutput:
        pos, vel, eul_m = meas.pos_ned_m, meas.vel_ned_m_s, meas.euler_rad
        rp, rv, ra = ref.pos_ned_m, ref.vel_ned_m_s, ref.acc_ned_m_s2
        try:
            inputs = (pos[0], pos[1], pos[2], vel[0], vel[1], vel[2], eul_m[0], eul_m[1], eul_m[2])
            refs = (rp[0], rp[1], rp[2], rv[0], rv[1], rv[2], ra[0], ra[1], ra[2])
        except (TypeError, IndexError):
            inputs = (*_xyz(pos), *_xyz(vel), *_xyz(eul_m))
            refs = (*_xyz(rp), *_xyz(rv), *_xyz(ra))
        return self._cycle(meas, True, inputs, refs, ref.yaw_rad, ref.yaw_rate_rad_s)

    def _cycle(self, meas, full: bool, inputs, refs, yaw, yaw_rate) -> ControlOutput:
        buf = self._buf
        gyro = meas.gyro_frd_rad_s
        try:
            g0, g1, g2 = gyro[0], gyro[1], gyro[2]
        except (TypeError, IndexError):
            g0 = g1 = g2 = math.nan
        status, dt, landed, gyro_ok, t0, t1, t2, thr = self._pre(
            buf, full, meas.t_s, *inputs, g0, g1, g2, *refs, yaw, yaw_rate)
        if status:
            return self._safe_output(meas, K.FAULTS[int(status)])
        obs = self.observer
        if obs is not None:
            # the wrench applied over the last step, as the mixer (or PX4) realised it
            est = obs.update(dt, meas.euler_rad, gyro if gyro_ok else None, (t0, t1, t2), landed != 0.0, thr)
            eh = getattr(est, "euler_rad", None) or getattr(est, "euler_hat", None)
            wh = getattr(est, "rates_frd_rad_s", None) or getattr(est, "rates_hat", None)
            obs_healthy = 1.0 if getattr(obs, "healthy", True) else 0.0
            try:
                phi, th, psi = eh[0], eh[1], eh[2]
                p, q, r = wh[0], wh[1], wh[2]
            except (TypeError, IndexError):
                return self._safe_output(meas, K.FAULTS[K.OBSERVER_NOT_FINITE])
        else:
            phi = th = psi = p = q = r = 0.0     # the kernel takes the measurement
            obs_healthy = 1.0
        post = self._post if full else self._post_attitude
        if self._quat_in and meas.quat is not None:
            qm = meas.quat
            status = post(buf, obs is not None, obs_healthy, phi, th, psi, p, q, r, True, qm[0], qm[1], qm[2], qm[3])
        else:
            status = post(buf, obs is not None, obs_healthy, phi, th, psi, p, q, r, False, 0.0, 0.0, 0.0, 0.0)
        if status:
            return self._safe_output(meas, K.FAULTS[int(status)])
        o = self._out.tolist()
        extra = None
        if obs is not None:
            # the fused observer's signals as a deferred dict (its numbers copied now), else its dict
            osig = getattr(obs, "signals_deferred", None)
            if osig is None:
                osig = getattr(obs, "signals", None)
            if osig is not None:
                extra = osig()
        if full:
            pos_e = (o[_O_EST_POS], o[_O_EST_POS + 1], o[_O_EST_POS + 2])
            vel_e = (o[_O_EST_VEL], o[_O_EST_VEL + 1], o[_O_EST_VEL + 2])
        else:
            pos_e, vel_e = meas.pos_ned_m, meas.vel_ned_m_s
        if obs is None:
            phi, th, psi = inputs[6], inputs[7], inputs[8]
            p, q, r = g0, g1, g2
        est_msg = _frozen(StateEstimate, t_s=meas.t_s, pos_ned_m=pos_e, vel_ned_m_s=vel_e, euler_rad=(phi, th, psi),
                          rates_frd_rad_s=(p, q, r), healthy=bool(obs_healthy))
        return ControlOutput(self._setpoint(o), est_msg, CycleSignals(o[:_N_SIG], extra))

    def _setpoint(self, o: list[float]) -> Any:
        """The mode's setpoint message from the output slots ``o``."""
        thrust_norm = o[_O_THRUST_NORM]
        mode = self.output_mode
        if mode is OutputMode.RATES:
            return _frozen(RatesTarget, rates_frd_rad_s=(o[_O_SP], o[_O_SP + 1], o[_O_SP + 2]), thrust_norm=thrust_norm)
        if mode is OutputMode.ACTUATORS:
            return _frozen(ActuatorTarget, torque_norm=(o[_O_SP], o[_O_SP + 1], o[_O_SP + 2]), thrust_norm=thrust_norm)
        return _frozen(AttitudeTarget, q=(o[_O_SP], o[_O_SP + 1], o[_O_SP + 2], o[_O_SP + 3]), thrust_norm=thrust_norm,
                       yaw_rate_ff_rad_s=o[_O_YAW_FF])

    def _safe_output(self, meas: Measurement, reason: str) -> ControlOutput:
        """The safe setpoint (level, hover thrust, no torque; kernels._safe) with no estimate,
        the fault kept in ``last_fault``."""
        self.last_fault = reason
        self._safe(self._buf, 1.0 if bool(getattr(self.observer, "healthy", True)) else 0.0)
        o = self._out.tolist()
        return ControlOutput(self._setpoint(o), None,
                             CycleSignals(o[:_N_SIG], {"nonfinite_count": float(self._st[K.S_N_SAFE])}))


def make_ndi_ftsmc(vehicle: VehicleParams, gains_path: str | Path | Gains | None = None,
                   output_mode: OutputMode | str = OutputMode.ACTUATORS, variant: str = "mlnn",
                   backend: str | None = None) -> NdiFtsmc:
    """The registry's factory: NDI-FTSMC with the gains file's observer section.

    ``variant`` "mlnn" (the paper's scheme, registered as ``ndi_ftsmc``) uses the model the
    gains file names (default ``mlnn_f450``); "slnn" (``ndi_ftsmc_slnn``, the paper's
    single-hidden-layer ANNESO comparison) the same observer code and gains with the
    shipped single-layer model. "none" flies on the gyro (no observer). ``backend``: the
    kernels' (see NdiFtsmc)."""
    gains = gains_path if isinstance(gains_path, Gains) else load_gains(gains_path)
    if variant == "none":
        return NdiFtsmc(vehicle, gains, output_mode, None, name="ndi_ftsmc_gyro", backend=backend)
    cfg = dict(gains.observer or {})
    if variant == "slnn":
        cfg["model"] = "slnn_f450"
        name = "ndi_ftsmc_slnn"
    elif variant == "mlnn":
        cfg.setdefault("model", "mlnn_f450")
        name = "ndi_ftsmc"
    else:
        raise ValueError(f"observer variant {variant!r} unknown; one of mlnn, slnn, none")
    observer = build_observer(cfg, vehicle, gains.source)
    return NdiFtsmc(vehicle, gains, output_mode, observer, name=name, backend=backend)

"""N NDI-FTSMC controllers stepped together: :class:`BatchedNdiFtsmc`, the tuner's batch.

Row i of an (N, N_BUF) array is vehicle i's buffer, and a cycle is the kernels of
:mod:`companion.control.ndi_ftsmc_kernels` run for every row (``_pre_batch``, the batched
observer, ``_post_batch``): the same code as the one vehicle's :class:`NdiFtsmc`, so row i gives
that controller's numbers to the bit (tests/test_ndi_ftsmc.py). Every vehicle has its own gains
(a tuner flies N gain sets in one batch), its own integrators, filters, land detector and
take-off tilt; all output modes (``actuators``, ``rates``, ``attitude``) and the safe setpoint.

What the batch shares: the clock (one ``t_s`` per cycle), the output mode and the nominal
vehicle (the controllers' model). The observer is batched too
(:class:`companion.estimation.observer_batch.BatchedNNObserver`, the MLNN or the single-layer
network, each vehicle adapting its own copy), or none: then the controller flies on the
measured attitude and gyro, as ``NdiFtsmc(observer=None)``. A batched observer is stepped for
every vehicle with the batch's step, also where a vehicle's input was not finite (the one
vehicle's controller then skips its observer); such a vehicle flies the safe setpoint and is
reported in ``faulted`` (the batched simulator flies it, as the runner does).

Pure numerics: no MAVLink, no asyncio (the import contract of pyproject.toml).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .. import jit
from ..messages import OutputMode
from ..mixer import Mixer
from ..vehicle import VehicleParams
from . import ndi_ftsmc_kernels as K
from .gains import Gains, load_gains

#: the signals that are flags: bool arrays in ``signals``
_FLAGS = ("tilt_limited", "thrust_limited", "torque_limited", "landed", "observer_healthy", "nonfinite_input",
          "healthy")
_SP = slice(K.O_OUT + K.O_SP, K.O_OUT + K.O_SP + 4)


def _finite_col(a: np.ndarray) -> np.ndarray:
    return np.isfinite(a).all(axis=0)


def _rows(a, rows: int, n: int) -> np.ndarray:
    # an input as float64 (rows, N) or (rows, 1) (shared by the vehicles), or (N,)/(1,) for rows=0;
    # checked here: the kernel reads without bounds checks
    a = np.asarray(a, dtype=np.float64)
    if rows and a.shape == (rows,):
        a = a.reshape(rows, 1)
    if rows == 0:
        a = a.reshape(-1)
        ok = a.shape[0] in (1, n)
    else:
        ok = a.ndim == 2 and a.shape[0] == rows and a.shape[1] in (1, n)
    if not ok:
        raise ValueError(f"an input of shape {a.shape} where ({rows or ''}{', ' if rows else ''}N = {n}) "
                         "or a shared one was expected")
    return a


class BatchedNdiFtsmc:
    """N NDI-FTSMC controllers in one output mode, on a batched observer or on the measurements.

    ``gains``: one :class:`Gains` (or name/path) for every vehicle, or a sequence of N.
    ``params``: the controllers' nominal vehicle (their model, not the perturbed plant).
    :meth:`update` takes the measurements as arrays (3, N), one row per axis as the plant's
    state, and returns what the emulated PX4 acts on (see there).
    """

    def __init__(self, params: VehicleParams, gains: Gains | str | Sequence[Gains | str] | None, n: int,
                 observer: Any = None, output_mode: OutputMode | str = OutputMode.ACTUATORS,
                 backend: str | None = None, parallel: bool = False):
        """``observer``: the batched MLNN/single-layer rate observer the controller flies on
        (as ``NdiFtsmc(..., observer=...)``), or None: the measured attitude and gyro.
        ``backend``: the kernels' (``companion.jit``); ``parallel``: the compiled kernels
        spread over numba's threads (companion.jit.parallel: the same numbers)."""
        if n < 1:
            raise ValueError(f"a batch needs at least one vehicle, got n = {n}")
        if gains is None or isinstance(gains, (Gains, str)):
            gl = [gains if isinstance(gains, Gains) else load_gains(gains)] * n
        else:
            loaded: dict[str, Gains] = {}   # a name given N times is read once
            gl = []
            for g in gains:
                if not isinstance(g, Gains):
                    key = str(g)
                    if key not in loaded:
                        loaded[key] = load_gains(g)
                    g = loaded[key]
                gl.append(g)
            if len(gl) != n:
                raise ValueError(f"{len(gl)} gain sets for {n} vehicles")
        if observer is not None and observer.n != n:
            raise ValueError(f"an observer batch of {observer.n} for {n} vehicles")
        self.n = n
        self.params = params
        self.gains = gl
        self.observer = observer
        self.output_mode = OutputMode(output_mode)
        self.backend = jit.resolve_backend(backend)
        self._pre_batch = jit.select(K._pre_batch, self.backend)
        self._post_batch = jit.select(K._post_batch, self.backend)
        self._inputs_batch = jit.select(K._inputs_batch, self.backend)
        if parallel and self.backend == "compiled":
            self._pre_batch, self._post_batch = jit.parallel(K._pre_batch), jit.parallel(K._post_batch)
        self.mixer = Mixer(params)
        bufs = self._bufs = np.zeros((n, K.N_BUF))
        first: dict[int, int] = {}      # a gain set's constants are made once and copied
        for i, g in enumerate(gl):
            j = first.setdefault(id(g), i)
            if j == i:
                K.fill_parameters(bufs[i], params, g, self.output_mode, self.mixer)
            else:
                bufs[i, K.O_PAR:K.O_OUT] = bufs[j, K.O_PAR:K.O_OUT]
        self._inp = np.zeros((n, K.N_IN))
        self._pre = np.zeros((n, K.N_PRE))
        self._est = np.zeros((n, 6))
        self._obs_healthy = np.ones(n)
        self._quat = np.zeros((n, 4))
        self._u = np.zeros((n, 4))
        #: each vehicle's outcome of the last cycle: 0 its own command, else the fault (kernels.FAULTS)
        self.status = np.zeros(n, dtype=np.int64)
        self.reset(np.zeros((3, n)), 0.0)

    # ------------------------------------------------------------------------------
    def reset(self, pos_ned_m: np.ndarray, t_s: float, in_air: bool = False, euler_rad: np.ndarray | None = None,
              gyro_rad_s: np.ndarray | None = None) -> None:
        """As ``NdiFtsmc.reset(meas)`` for every vehicle at ``t_s`` (the measured positions,
        angles and gyro (3, N); the last two start the observer); ``in_air``: then
        ``set_landed(False)`` for every vehicle (the paper's airborne start), else the built-in
        land detector."""
        n = self.n
        pos = np.broadcast_to(np.asarray(pos_ned_m, dtype=float), (3, n))
        eul = np.zeros((3, n)) if euler_rad is None else np.broadcast_to(np.asarray(euler_rad, dtype=float), (3, n))
        pos_ok, eul_ok = _finite_col(pos), _finite_col(eul)
        reset = jit.select(K._reset, self.backend)
        for i in range(n):
            reset(self._bufs[i], float(t_s), True, float(eul[2, i]) if eul_ok[i] else 0.0,
                  float(pos[2, i]) if pos_ok[i] else math.nan)
        self.set_landed(False if in_air else None)
        if self.observer is not None:
            zeros = np.zeros((3, n))
            self.observer.reset(zeros if euler_rad is None else euler_rad, zeros if gyro_rad_s is None else gyro_rad_s)
        #: vehicles whose input or command was not finite since the reset (they fly the safe setpoint)
        self.faulted = np.zeros(n, dtype=bool)
        self.landed = np.zeros(n, dtype=bool)
        self.status[:] = 0

    def set_landed(self, landed: bool | None | Sequence[bool | None]) -> None:
        """An external land detector's verdict for every vehicle (or one per vehicle), as
        ``NdiFtsmc.set_landed``: True/False, or None for the built-in heuristic."""
        values = [landed] * self.n if landed is None or isinstance(landed, (bool, np.bool_)) else list(landed)
        if len(values) != self.n:
            raise ValueError(f"{len(values)} land verdicts for {self.n} vehicles")
        set_landed = jit.select(K._set_landed, self.backend)
        for i, v in enumerate(values):
            set_landed(self._bufs[i], -1.0 if v is None else (1.0 if v else 0.0))

    # ------------------------------------------------------------------------------
    def update(self, t_s: float, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray, euler_rad: np.ndarray,
               gyro_frd_rad_s: np.ndarray, ref_pos_ned_m, ref_vel_ned_m_s, ref_acc_ned_m_s2,
               ref_yaw_rad, ref_yaw_rate_rad_s, quat: np.ndarray | None = None) -> np.ndarray:
        """One control cycle at vehicle time ``t_s`` for the whole batch: measurements (3, N);
        references broadcastable to (3, N) (a shared one as (3, 1)) / (N,); ``quat`` (4, N)
        the measured attitude quaternions (w, x, y, z), if there are (PX4's attitude model in
        attitude mode; else made from the angles).

        Returns what the emulated PX4 acts on, one column per vehicle: in ``actuators`` mode
        the motor commands u ∈ [0, 1] (4, N) the ActuatorTarget mixes to (what Px4InnerLoops
        makes of it); in ``rates`` mode (4, N) the body rates [rad/s FRD] and the normalised
        thrust; in ``attitude`` mode (6, N) the quaternion (w, x, y, z), the normalised thrust
        and the yaw-rate feed-forward [rad/s]. ``setpoint``, ``signals``, ``status`` and
        ``faulted`` tell the rest."""
        inp = self._inp
        n = self.n
        self._inputs_batch(inp, float(t_s), _rows(pos_ned_m, 3, n), _rows(vel_ned_m_s, 3, n),
                           _rows(euler_rad, 3, n), _rows(gyro_frd_rad_s, 3, n), _rows(ref_pos_ned_m, 3, n),
                           _rows(ref_vel_ned_m_s, 3, n), _rows(ref_acc_ned_m_s2, 3, n), _rows(ref_yaw_rad, 0, n),
                           _rows(ref_yaw_rate_rad_s, 0, n))
        bufs, pre = self._bufs, self._pre
        self._pre_batch(bufs, True, inp, pre)
        obs = self.observer
        if obs is not None:
            ok = np.flatnonzero(pre[:, 0] == K.OK)
            if ok.size:
                # the wrench applied over the last step, as the mixer (or PX4) realised it
                ang, rates = obs.update(float(pre[ok[0], 1]), euler_rad, gyro_frd_rad_s,
                                        np.ascontiguousarray(pre[:, 4:7].T), pre[:, 2] != 0.0,
                                        np.ascontiguousarray(pre[:, 7]))
                self._est[:, 0:3] = ang.T
                self._est[:, 3:6] = rates.T
            self._obs_healthy[:] = obs.healthy
        has_quat = quat is not None
        if has_quat:
            self._quat[:] = np.asarray(quat, dtype=float).T
        self._post_batch(bufs, True, obs is not None, self._obs_healthy, self._est, has_quat, self._quat, pre,
                         self.status, self._u)
        self.faulted |= self.status != K.OK
        self.landed = bufs[:, K.S_LANDED] != 0.0
        mode = self.output_mode
        if mode is OutputMode.ACTUATORS:
            return self._u.T.copy()
        o = bufs[:, K.O_OUT:K.O_OUT + K.N_OUT]
        if mode is OutputMode.RATES:
            return np.vstack((o[:, K.O_SP:K.O_SP + 3].T, o[:, K.O_THRUST_NORM]))
        return np.vstack((o[:, K.O_SP:K.O_SP + 4].T, o[:, K.O_THRUST_NORM], o[:, K.O_YAW_FF]))

    @property
    def setpoint(self) -> tuple[np.ndarray, np.ndarray]:
        """This cycle's setpoints: the mode's vector (4, N) (torque_norm and 0, the rates and 0,
        or the quaternion) and the normalised thrust (N,)."""
        return self._bufs[:, _SP].T.copy(), self._bufs[:, K.O_OUT + K.O_THRUST_NORM].copy()

    def signal(self, name: str) -> np.ndarray:
        """One of this cycle's log signals (SIGNAL_NAMES), (N,): a view of the buffers, valid
        until the next update (the flags as 0.0/1.0); cheaper than ``signals`` for a few."""
        return self._bufs[:, K.O_OUT + K.SIGNAL_NAMES.index(name)]

    @property
    def signals(self) -> dict[str, np.ndarray]:
        """This cycle's log signals, SIGNAL_NAMES (N,) each (the flags as bools), and each
        vehicle's count of safe setpoints since the reset (``nonfinite_count``)."""
        o = self._bufs[:, K.O_OUT:K.O_OUT + K.O_SP].T.copy()
        d: dict[str, np.ndarray] = dict(zip(K.SIGNAL_NAMES, o))
        for name in _FLAGS:
            d[name] = d[name] != 0.0
        d["nonfinite_count"] = self._bufs[:, K.S_N_SAFE].copy()
        return d

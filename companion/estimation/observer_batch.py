"""The NN Luenberger rate observer for N vehicles at once: :class:`BatchedNNObserver`, the
owner of N rows of the observer kernels' buffers (companion.estimation.kernels) stepped by
``observer_step_batch``, the per-vehicle kernel of :class:`NNObserver` in a loop over the rows.
Row i gives vehicle i's :class:`NNObserver` numbers to the bit.

Each vehicle has its own network (copied from its :class:`NNObserver`'s pre-trained weights),
configuration and state, and adapts its network online from its own output error. The
vehicles share the network's shape and one sample interval per step.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .. import jit
from . import kernels as K
from .observer import NNObserver, discretisation


class BatchedNNObserver:
    """N :class:`NNObserver` stepped together; arrays (3, N) for angles, rates, torques.

    ``backend``: "compiled" or "interpreted" (companion.jit.resolve_backend)."""

    def __init__(self, observers: Sequence[NNObserver], backend: str | None = None):
        obs = list(observers)
        if not obs:
            raise ValueError("a batch needs at least one observer")
        sizes = obs[0].net.sizes
        for i, o in enumerate(obs):
            if o.net.sizes != sizes:
                raise ValueError(f"observer {i}'s network is {o.net.sizes}, observer 0's {sizes}: "
                                 "a batch shares one network shape")
        self.n = len(obs)
        self.backend = jit.resolve_backend(backend)
        self._step = jit.select(K.observer_step_batch, self.backend)
        self._reset_kernel = jit.select(K.observer_reset, self.backend)
        self._meta = obs[0]._meta
        # each row a copy of its observer's (configuration, normalisation, pre-trained weights)
        self._buf = np.ascontiguousarray(np.stack([o._row for o in obs]))
        o_ = self._meta[int(self._meta[0]) + 2:].tolist()
        self._cols = [slice(a, b) for a, b in zip(o_[:-1], o_[1:])]
        self._st = o_[K.R_ST]
        self._buf[:, self._st + K.S_TRIPS] = 0.0       # the batch counts its own
        self._buf[:, self._st + K.S_REJECTED] = 0.0
        self._gamma_beta = [(o.gamma, o.beta) for o in obs]
        self._lr = self._buf[:, self._cols[K.R_LR]]
        self._thr = np.empty(self.n)
        self._dt = -1.0
        self.reset(np.zeros((3, self.n)), np.zeros((3, self.n)))

    def reset(self, euler_rad: np.ndarray, rates_rad_s: np.ndarray) -> None:
        """``NNObserver.reset`` for every vehicle: angles, rates (3, N); pre-trained networks."""
        e = np.asarray(euler_rad, dtype=np.float64).reshape(3, self.n).tolist()
        r = np.asarray(rates_rad_s, dtype=np.float64).reshape(3, self.n).tolist()
        for i in range(self.n):
            self._reset_kernel(self._buf[i], self._meta, e[0][i], e[1][i], e[2][i], r[0][i], r[1][i], r[2][i])

    def update(self, dt_s: float, euler_meas_rad: np.ndarray, gyro_rad_s: np.ndarray, torque_nm: np.ndarray,
               landed: np.ndarray, thrust_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``NNObserver.update`` for every vehicle: measured angles, gyro (non-finite: none), the
        torque applied over the last step (3, N), landed, thrust (N,) → (angles, rates)
        estimates (3, N): the observer's where it is healthy, the fallback estimator's where it
        has tripped."""
        dt_s = float(dt_s)
        if dt_s != self._dt:
            self._prepare(dt_s)
        n = self.n
        est = np.empty((6, n))
        self._step(self._buf, self._meta, np.ascontiguousarray(landed, dtype=np.bool_).reshape(n), dt_s,
                   _f64(euler_meas_rad, n), _f64(gyro_rad_s, n), _f64(torque_nm, n),
                   np.array(np.broadcast_to(thrust_n, (n,)), dtype=np.float64),
                   np.empty(n, dtype=np.int64), est)
        return est[0:3], est[3:6]

    def _prepare(self, dt_s: float) -> None:
        # NNObserver._prepare for every row (the discretisation per distinct γ, β)
        if not (dt_s > 0.0 and np.isfinite(dt_s)):
            return
        disc = self._cols[K.R_DISC]
        for i, (g, b) in enumerate(self._gamma_beta):
            self._buf[i, disc] = discretisation(g, b, dt_s)
        self._buf[:, self._cols[K.R_RATES]] = dt_s * self._lr
        self._dt = dt_s

    # State, read-only views ------------------------------------------------------------------
    def _slot(self, s: int) -> np.ndarray:
        return self._buf[:, self._st + s]

    @property
    def healthy(self) -> np.ndarray:
        """(N,) bool: False once a vehicle's observer has tripped (it flies on the fallback then)."""
        return self._slot(K.S_HEALTHY) != 0.0

    @property
    def trips(self) -> np.ndarray:
        return self._slot(K.S_TRIPS).astype(int)

    @property
    def rejected(self) -> np.ndarray:
        return self._slot(K.S_REJECTED).astype(int)

    @property
    def W(self) -> list[np.ndarray]:
        """Each layer's [W | b] of every vehicle, (N, fan_out, fan_in + 1), views."""
        lay = self._meta[1:int(self._meta[0]) + 2].tolist()
        out, o = [], self._cols[K.R_W].start
        for fi, fo in zip(lay[:-1], lay[1:]):
            out.append(self._buf[:, o:o + fo * (fi + 1)].reshape(self.n, fo, fi + 1))
            o += fo * (fi + 1)
        return out

    def reasons(self) -> list[str]:
        """Each vehicle's trip message ("" where healthy)."""
        st = self._buf[:, self._cols[K.R_ST]]
        par = self._buf[:, self._cols[K.R_PAR]]
        return ["" if st[i, K.S_HEALTHY] else K.trip_reason(int(st[i, K.S_TRIP]), int(st[i, K.S_TRIP_LAYER]),
                                                              float(st[i, K.S_INFO]), st[i, K.S_DEVCOUNT],
                                                              par[i, K.P_WNMAX], par[i, K.P_TILTMAX])
                for i in range(self.n)]


def _f64(a, n: int) -> np.ndarray:
    # a writable C-contiguous float64 copy (3, N): what the kernel's signature takes
    return np.array(np.broadcast_to(a, (3, n)), dtype=np.float64, order="C")

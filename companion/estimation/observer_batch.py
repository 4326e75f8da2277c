"""The NN Luenberger rate observer of :mod:`companion.estimation.observer` for N vehicles at
once (numpy): :class:`BatchedNNObserver`.

Each vehicle has its own network (copied from its :class:`NNObserver`'s pre-trained weights)
and adapts it online from its own output error, as the scalar observer does; the batch does
each vehicle's floating-point operations in the scalar code's order, except the network's
matrix-vector products and the weight norms (batched matmul / einsum instead of BLAS dot:
the sums may be formed in another order, a few ulp) and numpy's exp/sin/cos against libm's.

Shared by the batch (checked): the network's shape and normalisation, γ, β, the actuator
lag, the adaptation law and the health thresholds, i.e. one observer configuration (the
gains file's ``observer:`` section); the weights may differ per vehicle.

Not covered: ``recover()`` (never called in the simulated flights), non-finite inputs (the
scalar observer rejects them; the batched controller stops such a vehicle), and the log
signals (``signals()``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .observer import NNObserver, discretise, output_sensitivity

_PI = math.pi
_TWO_PI = 2.0 * math.pi


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + _PI) % _TWO_PI - _PI


class BatchedNNObserver:
    """N :class:`NNObserver` stepped together; arrays (3, N) for angles, rates, torques."""

    def __init__(self, observers: Sequence[NNObserver]):
        obs = list(observers)
        if not obs:
            raise ValueError("a batch needs at least one observer")
        o0 = obs[0]
        for o in obs[1:]:
            same = (o.net.sizes == o0.net.sizes and o.gamma == o0.gamma and o.beta == o0.beta
                    and o.torque_lag_s == o0.torque_lag_s and o.adapt_enabled == o0.adapt_enabled
                    and o.adapt_normalise == o0.adapt_normalise and o.upsilon == o0.upsilon
                    and o.g_max == o0.g_max and o.weight_norm_max == o0.weight_norm_max
                    and o.gyro_dev_max == o0.gyro_dev_max and o.gyro_dev_samples == o0.gyro_dev_samples
                    and o.tilt_max == o0.tilt_max and o.fb_cutoff_hz == o0.fb_cutoff_hz
                    and o.fb_gyro_weight == o0.fb_gyro_weight and o.hover_thrust_n == o0.hover_thrust_n
                    and all(np.array_equal(a, b) for a, b in zip(o._lr_w, o0._lr_w))
                    and all(np.array_equal(a, b) for a, b in zip(o._lr_b, o0._lr_b))
                    and np.array_equal(o.net.in_mean, o0.net.in_mean) and np.array_equal(o.net.in_scale, o0.net.in_scale)
                    and np.array_equal(o.net.out_mean, o0.net.out_mean)
                    and np.array_equal(o.net.out_scale, o0.net.out_scale))
            if not same:
                raise ValueError("the batch's observers must share one configuration and network shape")
        self.n = len(obs)
        self.gamma, self.beta = o0.gamma, o0.beta
        self.upsilon = o0.upsilon
        self.adapt_enabled, self.adapt_normalise = o0.adapt_enabled, o0.adapt_normalise
        self.g_max = o0.g_max
        self.torque_lag_s = o0.torque_lag_s
        self.hover_thrust_n = o0.hover_thrust_n
        self.weight_norm_max, self.tilt_max = o0.weight_norm_max, o0.tilt_max
        self.gyro_dev_max, self.gyro_dev_samples = o0.gyro_dev_max, o0.gyro_dev_samples
        self.fb_cutoff_hz, self.fb_gyro_weight = o0.fb_cutoff_hz, o0.fb_gyro_weight
        net = o0.net
        self._in_mean = net.in_mean[:, None]
        self._in_inv_scale = net._in_inv_scale[:, None]
        self._out_mean = net.out_mean[:, None]
        self._out_scale = net.out_scale[:, None]
        self._lr_w, self._lr_b = o0._lr_w, o0._lr_b
        # the pre-trained [W | b] of every vehicle, (N, fan_out, fan_in + 1) per layer
        self._pretrained = [np.stack([o._pretrained.Wa[i] for o in obs]) for i in range(net.n_layers)]
        self._disc_cache: dict[int, tuple[float, ...]] = {}
        self.reset(np.zeros((3, self.n)), np.zeros((3, self.n)))

    def reset(self, euler_rad: np.ndarray, rates_rad_s: np.ndarray) -> None:
        """``NNObserver.reset`` for every vehicle: angles, rates (3, N); pre-trained networks."""
        n = self.n
        self.W = [w.copy() for w in self._pretrained]
        self._tmp = [np.empty_like(w) for w in self.W]
        self._ang = np.array(euler_rad, dtype=float).copy()
        self._ang[2] = _wrap(self._ang[2])
        self._w = np.array(rates_rad_s, dtype=float).copy()
        self._y_prev = self._ang.copy()
        self._tau_f = np.zeros((3, n))
        self._thr_f = np.full(n, self.hover_thrust_n)
        self._g = np.zeros((3, n))
        self._fb_prev_ang: np.ndarray | None = None
        self._fb_rates = self._w.copy()
        self._gyro_lp: np.ndarray | None = None
        self._dev_count = np.zeros(n, dtype=int)
        #: False once a vehicle's observer has tripped (it flies on the fallback estimate then)
        self.healthy = np.ones(n, dtype=bool)
        self.trips = np.zeros(n, dtype=int)

    # ------------------------------------------------------------------------------
    def _disc(self, dt_s: float) -> tuple[float, ...]:
        key = max(1, round(dt_s * 1e6))   # as NNObserver._discretise: dt to the microsecond
        d = self._disc_cache.get(key)
        if d is None:
            phi, psi, q = discretise(self.gamma, self.beta, key * 1e-6)
            d = tuple(float(v) for v in (*phi.ravel(), *psi.ravel(), *q.ravel()))
            self._disc_cache[key] = d
        return d

    def _update_fallback(self, dt: float, y: np.ndarray, gyro: np.ndarray) -> None:
        prev = self._fb_prev_ang
        if prev is None:
            d_rates = self._fb_rates.copy()
        else:
            dphi, dth, dpsi = (y[0] - prev[0]) / dt, (y[1] - prev[1]) / dt, _wrap(y[2] - prev[2]) / dt
            sf, cf = np.sin(y[0]), np.cos(y[0])
            st, ct = np.sin(y[1]), np.cos(y[1])
            d_rates = np.stack((dphi - st * dpsi, cf * dth + sf * ct * dpsi, -sf * dth + cf * ct * dpsi))
        self._fb_prev_ang = y.copy()
        k = 1.0 - math.exp(-2.0 * math.pi * self.fb_cutoff_hz * dt)
        wg = self.fb_gyro_weight
        if self._gyro_lp is None:
            self._gyro_lp = gyro.copy()
        else:
            self._gyro_lp = self._gyro_lp + k * (gyro - self._gyro_lp)
        raw = wg * gyro + (1.0 - wg) * d_rates
        self._fb_rates = self._fb_rates + k * (raw - self._fb_rates)

    def _forward(self, x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """The networks' outputs (3, N) and each layer's augmented input (N, fan_in + 1)."""
        n = self.n
        a = np.empty((n, x.shape[0] + 1))
        a[:, :-1] = ((x - self._in_mean) * self._in_inv_scale).T
        a[:, -1] = 1.0
        acts = [a]
        last = len(self.W) - 1
        for i, wa in enumerate(self.W):
            z = np.matmul(wa, a[:, :, None])[:, :, 0]
            if i < last:
                a = np.empty((n, z.shape[1] + 1))
                a[:, :-1] = 1.0 / (np.exp(-z) + 1.0)
                a[:, -1] = 1.0
                acts.append(a)
            else:
                y = z
        return (y.T * self._out_scale) + self._out_mean, acts

    def _adapt(self, delta: np.ndarray, acts: list[np.ndarray], dt: float, decay: np.ndarray,
               step_on: np.ndarray) -> None:
        """``Mlp.adapt`` per vehicle, in place; ``step_on`` False: no change at all (landed or
        tripped, where the scalar observer returns before adapting): there the decay is 1 and
        the step 0, which leaves the weights exactly as they are."""
        decay = np.where(step_on, decay, 1.0)[:, None, None]
        d = np.where(step_on, delta * self._out_scale, 0.0).T           # (N, n_out)
        for i in range(len(self.W) - 1, -1, -1):
            wa = self.W[i]
            if i > 0:
                # δ_{i-1} = (W_iᵀ δ_i) ⊙ σ'(z_{i-1}), with the weights before this step's change
                h = acts[i][:, :-1]
                dprev = np.matmul(wa[:, :, :-1].transpose(0, 2, 1), d[:, :, None])[:, :, 0] * ((1.0 - h) * h)
            rates = np.empty(acts[i].shape[1])
            rates[:-1] = dt * self._lr_w[i]
            rates[-1] = dt * self._lr_b[i]
            hs = acts[i] * rates
            if self.adapt_normalise:
                ai = acts[i]
                hs = hs * (1.0 / (1.0 + np.einsum("ni,ni->n", ai, ai)))[:, None]
            wa *= decay
            tmp = self._tmp[i]
            np.multiply(d[:, :, None], hs[:, None, :], out=tmp)
            wa += tmp
            if i > 0:
                d = dprev

    # ------------------------------------------------------------------------------
    def update(self, dt_s: float, euler_meas_rad: np.ndarray, gyro_rad_s: np.ndarray, torque_nm: np.ndarray,
               landed: np.ndarray, thrust_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``NNObserver.update`` for every vehicle: measured angles, gyro, the torque applied
        over the last step (3, N), landed, thrust (N,) → (angles, rates) estimates (3, N):
        the observer's where it is healthy, the fallback estimator's where it has tripped."""
        dt = dt_s
        y = euler_meas_rad
        t = torque_nm
        lag = self.torque_lag_s
        if lag > 0.0:
            kf = 1.0 - math.exp(-dt / lag)
            kh = 1.0 - math.exp(-0.5 * dt / lag)
            m = self._tau_f + kh * (t - self._tau_f)
            self._tau_f = self._tau_f + kf * (t - self._tau_f)
            mt = self._thr_f + kh * (thrust_n - self._thr_f)
            self._thr_f = self._thr_f + kf * (thrust_n - self._thr_f)
        else:
            m, mt = t.copy(), thrust_n.copy()
            self._tau_f, self._thr_f = t.copy(), thrust_n.copy()
        self._update_fallback(dt, y, gyro_rad_s)
        active = self.healthy & ~landed

        a, w, yp = self._ang, self._w, self._y_prev
        x = np.empty((13, self.n))
        x[0:2] = yp[0:2]
        x[2:5] = w
        x[5:8] = m
        x[8:11] = t - m
        x[11] = mt
        x[12] = thrust_n - mt
        g, acts = self._forward(x)
        gm = self.g_max
        g = np.minimum(gm, np.maximum(-gm, g))

        f00, f01, f10, f11, p00, p01, p10, p11, q00, q01, q10, q11 = self._disc(dt)
        sf, cf = np.sin(a[0]), np.cos(a[0])
        ct, tt = np.cos(a[1]), np.tan(a[1])
        qs = w[1] * sf + w[2] * cf
        kr = np.stack((w[0] + tt * qs, w[1] * cf - w[2] * sf, qs / ct))
        gam, bet = self.gamma, self.beta
        d_start = yp - a
        d_start[2] = _wrap(d_start[2])
        ys = a + d_start
        d_new = y - yp
        d_new[2] = _wrap(d_new[2])
        ye = ys + d_new
        dy = ye - ys
        u0 = gam * ys + (kr - w)
        u1 = bet * ys + g
        du0 = gam * dy
        du1 = bet * dy
        a_new = f00 * a + f01 * w + p00 * u0 + p01 * u1 + q00 * du0 + q01 * du1
        w_new = f10 * a + f11 * w + p10 * u0 + p11 * u1 + q10 * du0 + q11 * du1
        a_new[2] = _wrap(a_new[2])
        e = y - a_new
        e[2] = _wrap(e[2])
        e_norm = np.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
        if self.adapt_enabled:
            inv_b = -output_sensitivity(gam, bet)
            decay = np.exp(-dt * self.upsilon * e_norm)
            self._adapt(e * inv_b, acts, dt, decay, active)

        # landed: held at the measurement, rates from the fallback, Ĝ zero (NNObserver.update)
        held_ang = y.copy()
        held_ang[2] = _wrap(y[2])
        self._ang = np.where(active, a_new, np.where(landed & self.healthy, held_ang, a))
        self._w = np.where(active, w_new, np.where(landed & self.healthy, self._fb_rates, w))
        self._y_prev = np.where(self.healthy, y, yp)
        self._g = np.where(active, g, np.where(landed & self.healthy, 0.0, self._g))
        self._dev_count = np.where(landed & self.healthy, 0, self._dev_count)
        self._check_health(active, gyro_rad_s)
        ang = np.where(self.healthy, self._ang, self._fb_prev_ang)
        rates = np.where(self.healthy, self._w, self._fb_rates)
        return ang, rates

    def _check_health(self, active: np.ndarray, gyro: np.ndarray) -> None:
        """``NNObserver._check_health`` where the observer ran this step (not landed, healthy)."""
        a, w, g = self._ang, self._w, self._g
        finite = np.isfinite(a).all(axis=0) & np.isfinite(w).all(axis=0) & np.isfinite(g).all(axis=0)
        trip = ~finite
        for wa in self.W:
            norm = np.sqrt(np.einsum("noi,noi->n", wa, wa))
            trip |= ~np.isfinite(norm) | (norm > self.weight_norm_max)
        trip |= np.abs(a[1]) > self.tilt_max
        gl = self._gyro_lp
        d = w - gl
        dev = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        over = dev > self.gyro_dev_max
        check = active & ~trip
        self._dev_count = np.where(check, np.where(over, self._dev_count + 1, 0), self._dev_count)
        trip |= check & over & (self._dev_count >= self.gyro_dev_samples)
        newly = active & trip
        self.trips += newly
        self.healthy &= ~newly

"""The observer's network core: a small fully connected net with sigmoid hidden layers and a
linear output, a forward pass and the online (modified back-propagation) weight update.

One class serves both observers: the paper's MLNN (hidden 10-12-12-20) and the
single-hidden-layer baseline (e.g. hidden 20) differ only in ``hidden``.

Numerics (chosen by measurement, docs/observer.md): numpy float64 with every buffer
preallocated and every operation in place. Each layer keeps its weights and bias as one
augmented matrix ``Wa = [W | b]`` and its input as ``[h; 1]``, so the forward product and
the weight update are one call each instead of two.

Normalisation: the net works on ``x_n = (x − in_mean) / in_scale`` and its raw output is
mapped to physical units by ``G = out_mean + out_scale ⊙ y_net``.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np


class Mlp:
    """Fully connected net: ``n_in`` → sigmoid hidden layers → linear ``n_out``."""

    def __init__(self, n_in: int, hidden: Sequence[int], n_out: int,
                 weights: Sequence[np.ndarray] | None = None, biases: Sequence[np.ndarray] | None = None,
                 in_mean: Sequence[float] | None = None, in_scale: Sequence[float] | None = None,
                 out_mean: Sequence[float] | None = None, out_scale: Sequence[float] | None = None,
                 rng: np.random.Generator | None = None):
        if n_in < 1 or n_out < 1 or not hidden or any(int(h) < 1 for h in hidden):
            raise ValueError(f"bad layer sizes: n_in={n_in}, hidden={list(hidden)}, n_out={n_out}")
        self.n_in = int(n_in)
        self.hidden = tuple(int(h) for h in hidden)
        self.n_out = int(n_out)
        self.sizes = (self.n_in,) + self.hidden + (self.n_out,)
        n_layers = len(self.sizes) - 1
        if weights is None:
            rng = rng if rng is not None else np.random.default_rng(0)
            weights, biases = [], []
            for i in range(n_layers):
                fan_in, fan_out = self.sizes[i], self.sizes[i + 1]
                lim = math.sqrt(6.0 / (fan_in + fan_out))      # Glorot uniform
                weights.append(rng.uniform(-lim, lim, (fan_out, fan_in)))
                biases.append(np.zeros(fan_out))
        if biases is None or len(weights) != n_layers or len(biases) != n_layers:
            raise ValueError(f"need {n_layers} weight matrices and bias vectors")
        # Augmented layer matrices [W | b], C-contiguous float64.
        self.Wa: list[np.ndarray] = []
        for i, (w, b) in enumerate(zip(weights, biases)):
            w = np.asarray(w, dtype=np.float64)
            b = np.asarray(b, dtype=np.float64).reshape(-1)
            shape = (self.sizes[i + 1], self.sizes[i])
            if w.shape != shape or b.shape != (shape[0],):
                raise ValueError(f"layer {i}: weight shape {w.shape} / bias {b.shape}, expected {shape} / ({shape[0]},)")
            self.Wa.append(np.ascontiguousarray(np.hstack([w, b[:, None]])))
        self.in_mean = _vec(in_mean, self.n_in, 0.0)
        self.in_scale = _vec(in_scale, self.n_in, 1.0)
        self.out_mean = _vec(out_mean, self.n_out, 0.0)
        self.out_scale = _vec(out_scale, self.n_out, 1.0)
        if np.any(self.in_scale <= 0) or np.any(self.out_scale <= 0):
            raise ValueError("normalisation scales must be positive")
        self._in_inv_scale = 1.0 / self.in_scale
        # Activations [h; 1] per layer input (index 0 = normalised net input).
        self._a = [np.ones(n + 1) for n in self.sizes[:-1]]
        self._z = [np.empty(n) for n in self.sizes[1:]]
        self._y = np.empty(self.n_out)
        self._g = np.empty(self.n_out)
        self._delta = [np.empty(n) for n in self.sizes[1:]]
        self._tmp = [np.empty_like(w) for w in self.Wa]
        self._hs = [np.empty(n + 1) for n in self.sizes[:-1]]
        self._sig_d = [np.empty(n) for n in self.hidden]

    # Parameters -----------------------------------------------------------------------------
    @property
    def n_layers(self) -> int:
        return len(self.Wa)

    def weights(self) -> list[np.ndarray]:
        return [w[:, :-1].copy() for w in self.Wa]

    def biases(self) -> list[np.ndarray]:
        return [w[:, -1].copy() for w in self.Wa]

    def layer_norms(self) -> list[float]:
        """Frobenius norm of each layer's [W | b]."""
        return [float(np.sqrt(np.vdot(w, w))) for w in self.Wa]

    def all_finite(self) -> bool:
        return all(bool(np.isfinite(w).all()) for w in self.Wa)

    def copy(self) -> "Mlp":
        return Mlp(self.n_in, self.hidden, self.n_out, self.weights(), self.biases(),
                   self.in_mean, self.in_scale, self.out_mean, self.out_scale)

    # Forward / update ------------------------------------------------------------------------
    def forward(self, x: Sequence[float] | np.ndarray) -> np.ndarray:
        """Physical output for physical input ``x``. Returns an internal buffer (copy to keep)."""
        a0 = self._a[0]
        n = self.n_in
        a0[:n] = x
        a0[:n] -= self.in_mean
        a0[:n] *= self._in_inv_scale
        last = self.n_layers - 1
        for i, wa in enumerate(self.Wa):
            if i < last:
                z = self._z[i]
                np.dot(wa, self._a[i], out=z)
                h = self._a[i + 1][:-1]
                # sigmoid(z) = 1 / (1 + exp(−z)), written in place
                np.negative(z, out=h)
                np.exp(h, out=h)
                h += 1.0
                np.reciprocal(h, out=h)
            else:
                np.dot(wa, self._a[i], out=self._y)
        g = self._g
        np.multiply(self._y, self.out_scale, out=g)
        g += self.out_mean
        return g

    def adapt(self, delta_out: np.ndarray, rates: Sequence[np.ndarray], decay: float,
              normalise: bool = False) -> None:
        """One step of the modified back-propagation with e-modification, for the input last
        given to :meth:`forward`.

        ``delta_out``: the output-layer signal in physical units (the negative gradient of
        the cost with respect to the output G), already multiplied by nothing else.
        ``rates[i]``: per-layer step vector (length fan_in + 1): ``dt·ϑᵢ`` for the weights and
        ``dt·μᵢ`` for the bias (last element). ``decay``: the e-modification factor
        ``exp(−dt·Υ·‖e_y‖)`` applied to every layer before the gradient step.

        ``normalise``: the normalised-gradient law of adaptive control, per layer: layer i's
        step is divided by 1 + ‖aᵢ‖², aᵢ = [h; 1] its (augmented) input. The plain step changes
        the layer's output by ϑ‖aᵢ‖²·δ, so how much gain a layer gets depends on how active
        its inputs are; normalised it is ϑ·‖aᵢ‖²/(1 + ‖aᵢ‖²) < ϑ, bounded for any input.

        Back-propagation uses the weights before this step's change (plain gradient step).
        """
        d = self._delta[-1]
        np.multiply(delta_out, self.out_scale, out=d)      # dχ/dy_net = dχ/dG ⊙ out_scale
        for i in range(self.n_layers - 1, -1, -1):
            wa = self.Wa[i]
            if i > 0:
                # δ_{i-1} = (W_iᵀ δ_i) ⊙ σ'(z_{i-1}), σ' = h (1 − h); computed before W_i changes
                dprev = self._delta[i - 1]
                np.dot(wa[:, :-1].T, d, out=dprev)
                h = self._a[i][:-1]
                sd = self._sig_d[i - 1]
                np.subtract(1.0, h, out=sd)
                sd *= h
                dprev *= sd
            if decay != 1.0:
                wa *= decay
            hs = self._hs[i]
            np.multiply(self._a[i], rates[i], out=hs)
            if normalise:
                ai = self._a[i]
                hs *= 1.0 / (1.0 + float(np.dot(ai, ai)))
            tmp = self._tmp[i]
            np.outer(d, hs, out=tmp)
            wa += tmp
            if i > 0:
                d = self._delta[i - 1]


def _vec(v: Sequence[float] | None, n: int, default: float) -> np.ndarray:
    if v is None:
        return np.full(n, default)
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (n,):
        raise ValueError(f"normalisation vector has {a.size} elements, expected {n}")
    return a.copy()

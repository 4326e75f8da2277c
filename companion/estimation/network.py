"""The observer's network: a small fully connected net with sigmoid hidden layers and a linear
output, its forward pass and the online (modified back-propagation) weight update.

One class serves both observers: the paper's MLNN (hidden 10-12-12-20) and the
single-hidden-layer baseline (e.g. hidden 20) differ only in ``hidden``.

The math is the observer's own (companion.estimation.kernels: ``network_forward``,
``network_adapt``, the very code inside the observer's step). The net keeps its augmented layer
matrices ``Wa = [W | b]`` as views into one flat weight array and its layer inputs ``[h; 1]``
as views into one flat activation array, the kernels' layout; an observer binds them to its own
buffers (:meth:`Mlp.bind`), so ``obs.net`` sees exactly what the observer's step sees.

Normalisation: the net works on ``x_n = (x − in_mean) / in_scale`` and its raw output is
mapped to physical units by ``G = out_mean + out_scale ⊙ y_net``.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from . import kernels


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
        # Augmented layer matrices [W | b], row-major, as views into one flat array.
        n_w = sum(self.sizes[i + 1] * (self.sizes[i] + 1) for i in range(n_layers))
        self._w = np.empty(n_w)
        self.Wa: list[np.ndarray] = []
        o = 0
        for i, (w, b) in enumerate(zip(weights, biases)):
            w = np.asarray(w, dtype=np.float64)
            b = np.asarray(b, dtype=np.float64).reshape(-1)
            shape = (self.sizes[i + 1], self.sizes[i])
            if w.shape != shape or b.shape != (shape[0],):
                raise ValueError(f"layer {i}: weight shape {w.shape} / bias {b.shape}, expected {shape} / ({shape[0]},)")
            view = self._w[o:o + w.size + b.size].reshape(shape[0], shape[1] + 1)
            view[:, :-1] = w
            view[:, -1] = b
            self.Wa.append(view)
            o += view.size
        self.in_mean = _vec(in_mean, self.n_in, 0.0)
        self.in_scale = _vec(in_scale, self.n_in, 1.0)
        self.out_mean = _vec(out_mean, self.n_out, 0.0)
        self.out_scale = _vec(out_scale, self.n_out, 1.0)
        if np.any(self.in_scale <= 0) or np.any(self.out_scale <= 0):
            raise ValueError("normalisation scales must be positive")
        self._in_inv_scale = 1.0 / self.in_scale
        #: [in_mean | 1/in_scale | out_mean | out_scale], the kernels' normalisation vector
        self.normalisation = np.concatenate([self.in_mean, self._in_inv_scale, self.out_mean, self.out_scale])
        self._lay = np.array(self.sizes, dtype=np.int64)
        # Activations [h; 1] per layer input (index 0 = normalised net input), views into one array.
        self._acts = np.ones(sum(n + 1 for n in self.sizes[:-1]))
        self._a = self._views(self._acts)
        self._g = np.empty(self.n_out)
        dmax = max(max(self.sizes[1:]), max(self.sizes[:-1]) + 1)
        self._d = np.zeros(3 * dmax)   # the kernels' δ and step scratch
        self._rates = np.empty(self._acts.size)

    def _views(self, acts: np.ndarray) -> list[np.ndarray]:
        out, o = [], 0
        for n in self.sizes[:-1]:
            out.append(acts[o:o + n + 1])
            o += n + 1
        return out

    def bind(self, weights: np.ndarray, activations: np.ndarray | None = None) -> None:
        """Keep the weights (and the activations) in these flat arrays from now on (the layout
        of companion.estimation.kernels), their current values copied there: ``Wa`` and the
        layer inputs become views into them."""
        if weights.shape != self._w.shape:
            raise ValueError(f"{weights.shape[0]} weights for a net of {self._w.size}")
        weights[:] = self._w
        self._w = weights
        o = 0
        for i, w in enumerate(self.Wa):
            self.Wa[i] = weights[o:o + w.size].reshape(w.shape)
            o += w.size
        if activations is not None:
            if activations.shape != self._acts.shape:
                raise ValueError(f"{activations.shape[0]} activations for a net of {self._acts.size}")
            activations[:] = self._acts
            self._acts = activations
            self._a = self._views(activations)

    # Parameters -----------------------------------------------------------------------------
    @property
    def n_layers(self) -> int:
        return len(self.Wa)

    @property
    def flat_weights(self) -> np.ndarray:
        """Every layer's [W | b], row-major, one after the other (the array itself)."""
        return self._w

    def weights(self) -> list[np.ndarray]:
        return [w[:, :-1].copy() for w in self.Wa]

    def biases(self) -> list[np.ndarray]:
        return [w[:, -1].copy() for w in self.Wa]

    def copy(self) -> "Mlp":
        return Mlp(self.n_in, self.hidden, self.n_out, self.weights(), self.biases(),
                   self.in_mean, self.in_scale, self.out_mean, self.out_scale)

    # Forward / update ------------------------------------------------------------------------
    def forward(self, x: Sequence[float] | np.ndarray) -> np.ndarray:
        """Physical output for physical input ``x``. Returns an internal buffer (copy to keep)."""
        kernels.network_forward(self._w, self._acts, self._lay, self.normalisation,
                                np.ascontiguousarray(x, dtype=np.float64), self._g)
        return self._g

    def adapt(self, delta_out: np.ndarray, rates: Sequence[np.ndarray], decay: float,
              normalise: bool = False) -> None:
        """One step of the modified back-propagation with e-modification, for the input last
        given to :meth:`forward` (the observer's update, companion.estimation.kernels).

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
        self._rates[:] = np.concatenate([np.asarray(r, dtype=np.float64) for r in rates])
        kernels.network_adapt(self._w, self._acts, self._rates, self._d, self._lay, self.normalisation,
                              np.ascontiguousarray(delta_out, dtype=np.float64), float(decay), bool(normalise))


def _vec(v: Sequence[float] | None, n: int, default: float) -> np.ndarray:
    if v is None:
        return np.full(n, default)
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (n,):
        raise ValueError(f"normalisation vector has {a.size} elements, expected {n}")
    return a.copy()

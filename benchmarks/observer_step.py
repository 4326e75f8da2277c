"""Run-time cost of one observer step (forward + back-propagation + weight update + the
observer's own arithmetic and health checks), MLNN and single-layer, fused (the compiled
kernel, companion.estimation.fused: what flies) and reference (numpy, NNObserver), and of the
network core alone on three interpreted backends (numpy with preallocated buffers — the
reference's —, plain Python lists, torch without autograd), so the choice is by measurement.

    .venv/bin/python benchmarks/observer_step.py [--steps N] [--no-backends]

Prints median and p99 in µs. The machine is shared: figures are noisy; compare medians.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from companion.estimation import load_observer  # noqa: E402
from companion.estimation.synthetic import simulate  # noqa: E402
from companion.vehicle import load_vehicle  # noqa: E402


def stats(samples_ns: list[int]) -> tuple[float, float]:
    a = np.array(samples_ns) / 1000.0
    return float(np.median(a)), float(np.percentile(a, 99))


def bench_observer(model: str, params, flight, steps: int, backend: str = "fused") -> tuple[float, float]:
    # the full healthy path every step: a trip would switch to the (much cheaper) fallback
    obs = load_observer(model, params, {"health": {"gyro_deviation_rad_s": 1e3, "weight_norm_max": 1e9}},
                        backend=backend)
    obs.reset(tuple(flight.euler_meas[0]))
    n = len(flight.t_s)
    em = [tuple(r) for r in flight.euler_meas]
    gm = [tuple(r) for r in flight.gyro_meas]
    tc = [tuple(r) for r in flight.torque_cmd]
    clock = time.perf_counter_ns
    out = []
    for i in range(steps):
        k = 1 + i % (n - 1)
        t0 = clock()
        obs.update(0.004, em[k], gm[k], tc[k - 1], thrust_n=13.7)
        out.append(clock() - t0)
    if not obs.healthy:
        raise SystemExit(f"observer tripped during the benchmark: {obs.reason}")
    return stats(out[steps // 10:])


# --- alternative backends of the network core (forward + backprop + update) ------------------
class PyMlp:
    """The same net and update as companion.estimation.network.Mlp, in plain Python lists."""

    def __init__(self, net):
        self.W = [[list(map(float, row)) for row in wa] for wa in net.Wa]

    def step(self, x, delta, rate, decay):
        acts = [list(x) + [1.0]]
        last = len(self.W) - 1
        for i, w in enumerate(self.W):
            a = acts[-1]
            z = [sum(wj * aj for wj, aj in zip(row, a)) for row in w]
            if i < last:
                acts.append([1.0 / (1.0 + math.exp(-v)) for v in z] + [1.0])
            else:
                y = z
        d = list(delta)
        for i in range(last, -1, -1):
            w = self.W[i]
            a = acts[i]
            if i > 0:
                h = a[:-1]
                dprev = [sum(w[r][c] * d[r] for r in range(len(w))) * h[c] * (1.0 - h[c]) for c in range(len(h))]
            for r, row in enumerate(w):
                dr = rate * d[r]
                for c in range(len(row)):
                    row[c] = row[c] * decay + dr * a[c]
            if i > 0:
                d = dprev
        return y


class TorchMlp:
    def __init__(self, net):
        import torch

        torch.set_num_threads(1)
        self.torch = torch
        self.W = [torch.tensor(wa, dtype=torch.float64) for wa in net.Wa]

    def step(self, x, delta, rate, decay):
        torch = self.torch
        with torch.no_grad():
            acts = [torch.cat([torch.as_tensor(x, dtype=torch.float64), torch.ones(1, dtype=torch.float64)])]
            last = len(self.W) - 1
            for i, w in enumerate(self.W):
                z = w @ acts[-1]
                if i < last:
                    acts.append(torch.cat([torch.sigmoid(z), torch.ones(1, dtype=torch.float64)]))
                else:
                    y = z
            d = torch.as_tensor(delta, dtype=torch.float64)
            for i in range(last, -1, -1):
                w = self.W[i]
                if i > 0:
                    h = acts[i][:-1]
                    dprev = (w[:, :-1].T @ d) * h * (1 - h)
                w.mul_(decay).add_(torch.outer(d, acts[i]), alpha=rate)
                if i > 0:
                    d = dprev
            return y


def bench_core(impl, steps: int, n_in: int) -> tuple[float, float]:
    rng = np.random.default_rng(0)
    xs = [tuple(rng.normal(0, 1, n_in)) for _ in range(64)]
    delta = (1e-4, -2e-4, 5e-5)
    clock = time.perf_counter_ns
    out = []
    for i in range(steps):
        t0 = clock()
        impl(xs[i % 64], delta)
        out.append(clock() - t0)
    return stats(out[steps // 10:])


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--no-backends", action="store_true")
    args = ap.parse_args()
    params = load_vehicle("f450")
    flight = simulate(params, 4.0, seed=3, gyro_noise_rad_s=0.14)
    print(f"observer step (paper gains, adaptation on), {args.steps} steps; load average {os.getloadavg()[0]:.2f} "
          f"on {os.cpu_count()} CPUs:")
    for backend in ("fused", "reference"):
        for model in ("mlnn", "slnn"):
            med, p99 = bench_observer(model, params, flight, args.steps, backend)
            print(f"  {model} {backend:9s}: median {med:6.1f} us   p99 {p99:6.1f} us")
    if args.no_backends:
        return 0
    n = max(2000, args.steps // 4)
    print(f"network core only (forward + backprop + update), {n} steps:")
    for model in ("mlnn", "slnn"):
        obs = load_observer(model, params)
        net = obs.net
        rates = [np.full(k + 1, 1e-3) for k in net.sizes[:-1]]
        d = np.empty(3)

        def np_step(x, delta, net=net, rates=rates, d=d):
            net.forward(x)
            d[:] = delta
            net.adapt(d, rates, 0.999999)

        py = PyMlp(net)
        backends = [("numpy", np_step), ("python", lambda x, delta, py=py: py.step(x, delta, 1e-3, 0.999999))]
        try:
            tm = TorchMlp(net)
            backends.append(("torch", lambda x, delta, tm=tm: tm.step(x, delta, 1e-3, 0.999999)))
        except ImportError:
            pass
        for name, impl in backends:
            med, p99 = bench_core(impl, n, net.n_in)
            print(f"  {model} {name:7s}: median {med:7.1f} us   p99 {p99:7.1f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())

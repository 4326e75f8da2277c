"""Run-time cost of the observer step (the network's forward pass, back-propagation and weight
update, the exact per-axis step, the fallback and the health checks: companion.estimation.kernels),
MLNN and single-layer:

* one vehicle, ``NNObserver.update`` (what the companion runs each cycle), compiled;
* N vehicles, ``BatchedNNObserver.update`` (the tuner's batched simulator): µs per call and
  vehicle-steps per second;
* the same kernels interpreted (companion.jit's "interpreted" backend, for debugging), a few
  hundred steps.

    .venv/bin/python benchmarks/observer_step.py [--steps N] [--batch 1024] [--interpreted-steps 200]

Prints median and p99 in µs and the load average. The machine is shared: figures are noisy;
compare medians taken in one sitting.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from companion.estimation import load_observer  # noqa: E402
from companion.estimation.observer_batch import BatchedNNObserver  # noqa: E402
from companion.estimation.synthetic import simulate  # noqa: E402
from companion.vehicle import load_vehicle  # noqa: E402

# the full healthy path every step: a trip would switch to the (much cheaper) fallback
HEALTH = {"health": {"gyro_deviation_rad_s": 1e3, "weight_norm_max": 1e9}}


def stats(samples_ns: list[int]) -> tuple[float, float]:
    a = np.array(samples_ns) / 1000.0
    return float(np.median(a)), float(np.percentile(a, 99))


def bench_observer(model: str, params, flight, steps: int, backend: str | None = None) -> tuple[float, float]:
    obs = load_observer(model, params, HEALTH, **({} if backend is None else {"backend": backend}))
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


def bench_batch(model: str, params, flight, n_vehicles: int, steps: int) -> tuple[float, float, float]:
    """Median and p99 wall time of one step of the batch [µs], and its median thread CPU time
    (on a shared machine the wall time of a long call includes the other jobs' turns)."""
    obs = load_observer(model, params, HEALTH)
    batch = BatchedNNObserver([obs] * n_vehicles)
    n = len(flight.t_s)
    shift = np.arange(n_vehicles) % (n - 1)            # every vehicle at another point of the flight
    batch.reset(flight.euler_meas[shift].T, flight.gyro_meas[shift].T)
    landed = np.zeros(n_vehicles, dtype=bool)
    thrust = np.full(n_vehicles, 13.7)
    clock, cpu = time.perf_counter_ns, time.thread_time_ns
    out, out_cpu = [], []
    for i in range(steps):
        k = 1 + (i + shift) % (n - 1)
        eul, gyro, tau = flight.euler_meas[k].T, flight.gyro_meas[k].T, flight.torque_cmd[k - 1].T
        t0, c0 = clock(), cpu()
        batch.update(0.004, eul, gyro, tau, landed, thrust)
        out_cpu.append(cpu() - c0)
        out.append(clock() - t0)
    if not batch.healthy.all():
        raise SystemExit("a batched observer tripped during the benchmark")
    skip = max(1, steps // 10)
    return (*stats(out[skip:]), stats(out_cpu[skip:])[0])


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--batch", type=int, default=1024, help="N of the batched observer")
    ap.add_argument("--batch-steps", type=int, default=200)
    ap.add_argument("--interpreted-steps", type=int, default=200)
    args = ap.parse_args()
    params = load_vehicle("f450")
    flight = simulate(params, 4.0, seed=3, gyro_noise_rad_s=0.14)
    print(f"observer step (paper gains, adaptation on); load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    for model in ("mlnn", "slnn"):
        med, p99 = bench_observer(model, params, flight, args.steps)
        print(f"  {model} one vehicle, compiled, {args.steps} steps: median {med:6.2f} us   p99 {p99:6.1f} us")
    for model in ("mlnn", "slnn"):
        med, p99, med_cpu = bench_batch(model, params, flight, args.batch, args.batch_steps)
        print(f"  {model} batch of {args.batch}, {args.batch_steps} steps: median {med:8.1f} us per step "
              f"(p99 {p99:8.1f}), {args.batch / med:5.2f} M vehicle-steps/s; CPU {med_cpu:8.1f} us, "
              f"{args.batch / med_cpu:5.2f} M vehicle-steps per CPU second")
    if args.interpreted_steps > 0:
        for model in ("mlnn", "slnn"):
            med, p99 = bench_observer(model, params, flight, args.interpreted_steps, backend="interpreted")
            print(f"  {model} one vehicle, interpreted, {args.interpreted_steps} steps: median {med:8.1f} us   "
                  f"p99 {p99:8.1f} us")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

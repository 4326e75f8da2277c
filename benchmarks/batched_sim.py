"""Batched simulator speed: vehicle-steps per second with the controller in the loop, ours
against rotorpy's batched simulator at the same N, in the same run.

    .venv/bin/python benchmarks/batched_sim.py [--n 1 64 256 1024] [--repeat 3]
        [--ours none mlnn none/rates mlnn/attitude] [--no-rotorpy]

Ours (sim_bridge.batch.BatchedSimulation): N vehicles of Case C (15 % heavier plant, 8 m/s
wind with Dryden gusts, gyro and z noise), one seed each, started in the air (the paper's
set-up, so that every step integrates; on the ground the plant skips RK4), 1 kHz RK4
physics, the NDI-FTSMC at 250 Hz with the mixer's desaturation, flying on the measured
attitude and gyro (``none``) or on the batched MLNN observer (``mlnn``, the paper's
scheme, each vehicle adapting its own network); ``/rates`` or ``/attitude`` after the
observer: the controller in that output mode, its setpoints flown through the emulated PX4
(sim_bridge.px4_control.BatchedPx4InnerLoops: gyro filters, attitude P, rate PID, allocator)
at the control rate, as a real PX4 takes them. A vehicle-step is one physics step of one
vehicle, controller (and observer, and PX4's loops) included at its rate. The plant, wind and sensors are
the compiled kernels (sim_bridge.dynamics, wind, sensors; numba); the controller is its
compiled kernels run for every vehicle (companion/control/ndi_ftsmc_kernels.py), the
observer the batched one. "plant alone": BatchedQuadrotor.step on its own (hover commands,
8 m/s wind), the same N.

rotorpy (PyPI ``rotorpy``, ``pip install .[bench]``): ``rotorpy.simulate.simulate_batch``
with ``BatchedMultirotor`` (its RK4, ``integrator="rk4"``, motor speeds commanded),
``BatchedSE3Control`` at every step, ``BatchedHoverTraj``, ``BatchedImu``, no wind, the
hummingbird parameters, ``t_step`` 0.01 s (its examples' step). A vehicle-step is one
``t_step`` of one vehicle, as its own "FPS" counts them.

Both single-threaded by default (numpy is; torch is told ``set_num_threads(1)``): the machine
is shared, and one thread each is the like-for-like figure. ``--threads k`` runs ours with its
kernels' vehicles spread over k of numba's threads (``BatchedSimulation(threads=k)``, the same
numbers), ``--torch-threads`` rotorpy's. Each figure is the best of
``--repeat`` runs (the least disturbed on a shared machine); the wall and CPU rates are
printed with the load average before and after.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sim_bridge.batch import BatchedSimulation
from sim_bridge.dynamics import BatchedQuadrotor

from bench_util import best, cpu_model
from sim_bridge.scenario import load_scenario


def machine() -> str:
    return f"{cpu_model()}, {os.cpu_count()} cores"


def load() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def ours(n: int, seconds: float, repeat: int, config: str = "none", threads: int = 1) -> tuple[float, float, int]:
    """(vehicle-steps/s wall, per CPU second, steps) of our batched closed loop; ``config``
    OBSERVER[/OUTPUT_MODE]."""
    observer, _, mode = config.partition("/")
    sc = load_scenario("case_c").with_start("airborne").with_duration(seconds)
    scenarios = [sc.with_seed(2024 + i) for i in range(n)]
    sims = []

    def run():
        # built outside the timing: the constructor (per-vehicle random streams) is not a step
        sim = sims.pop()
        res = sim.run()
        if not res.ok.all():
            raise SystemExit(f"N = {n}: {int((~res.ok).sum())} vehicles stopped (diverged): benchmark invalid")
        return res

    steps = round(seconds * sc.physics_rate_hz)
    walls, cpus = [], []
    for _ in range(repeat):
        sims.append(BatchedSimulation(scenarios, "default", observer=observer, output_mode=mode or "actuators",
                                      threads=threads))
        w, c = best(run, 1)
        walls.append(w)
        cpus.append(c)
    return n * steps / min(walls), n * steps / min(cpus), steps


def plant_alone(n: int, seconds: float, repeat: int) -> tuple[float, float, int]:
    """(vehicle-steps/s wall, per CPU second, steps) of BatchedQuadrotor.step alone."""
    sc = load_scenario("case_c").with_start("airborne")
    nominal = sc.nominal_vehicle()
    params = [sc.with_seed(2024 + i).plant_params(nominal) for i in range(n)]
    steps = round(seconds * sc.physics_rate_hz)
    wind = np.zeros((3, n))
    wind[0] = 8.0

    def run():
        for _ in range(steps):
            plant.step(wind)

    walls, cpus = [], []
    for _ in range(repeat):
        plant = BatchedQuadrotor(params, 1.0 / sc.physics_rate_hz, pos_ned_m=[(0.0, 0.0, -2.0)] * n, ground=False)
        plant.set_commands(np.array([[p.hover_thrust_normalised] * 4 for p in params]).T)
        plant.step(wind)          # compiled (or loaded from numba's cache) outside the timing
        w, c = best(run, 1)
        walls.append(w)
        cpus.append(c)
    return n * steps / min(walls), n * steps / min(cpus), steps


def rotorpy_rate(n: int, seconds: float, repeat: int, t_step: float = 0.01) -> tuple[float, float, int] | None:
    """(vehicle-steps/s wall, per CPU second, steps) of rotorpy's simulate_batch, or None."""
    try:
        import torch
        from rotorpy.controllers.quadrotor_control import BatchedSE3Control
        from rotorpy.sensors.imu import BatchedImu
        from rotorpy.simulate import simulate_batch
        from rotorpy.trajectories.hover_traj import BatchedHoverTraj
        from rotorpy.vehicles.hummingbird_params import quad_params
        from rotorpy.vehicles.multirotor import (
            BatchedMultirotor,
            BatchedMultirotorParams,
        )
        from rotorpy.wind.default_winds import BatchedNoWind
        from rotorpy.world import World
    except ImportError as exc:
        print(f"  rotorpy not installed: pip install .[bench]  ({exc})")
        return None
    device = torch.device("cpu")
    rng = np.random.default_rng(0)
    round(seconds / t_step)

    def build():
        params = BatchedMultirotorParams([quad_params] * n, n, device)
        x0 = rng.uniform(-1.0, 1.0, (n, 3))
        init = {
            "x": torch.tensor(x0, device=device).double(),
            "v": torch.zeros(n, 3, device=device).double(),
            "q": torch.tensor([0.0, 0.0, 0.0, 1.0], device=device).repeat(n, 1).double(),
            "w": torch.zeros(n, 3, device=device).double(),
            "wind": torch.zeros(n, 3, device=device).double(),
            "rotor_speeds": torch.tensor([1788.53] * 4, device=device).repeat(n, 1).double(),
        }
        vehicles = BatchedMultirotor(params, n, init, device, control_abstraction="cmd_motor_speeds",
                                     integrator="rk4")
        ctrl = BatchedSE3Control(params, n, device)
        traj = BatchedHoverTraj(n, x0=x0 + 0.5)
        imu = BatchedImu(n, device=device)
        world = World.empty([-20.0, 20.0, -20.0, 20.0, -20.0, 20.0])
        return world, init, vehicles, ctrl, traj, imu

    walls, cpus = [], []
    for _ in range(repeat):
        world, init, vehicles, ctrl, traj, imu = build()
        t0, c0 = time.perf_counter(), time.process_time()
        out = simulate_batch(world, init, vehicles, ctrl, traj, BatchedNoWind(n), imu, np.full(n, seconds),
                             t_step, 0.25, terminate=False)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        done_steps = int(np.asarray(out[7]).max())
    return n * done_steps / min(walls), n * done_steps / min(cpus), done_steps


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[1, 64, 256, 1024])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=None,
                    help="simulated seconds per run (default 2 s below N = 256, else 1 s)")
    ap.add_argument("--ours", nargs="+", default=["none", "mlnn", "none/rates", "mlnn/rates"],
                    choices=[o + m for o in ("none", "mlnn", "slnn") for m in ("", "/actuators", "/rates", "/attitude")],
                    help="our configurations: OBSERVER[/OUTPUT_MODE], the observer none (the controller on the "
                         "measured attitude and gyro), mlnn or slnn; the output mode actuators (the default), "
                         "rates or attitude (through the emulated PX4's loops)")
    ap.add_argument("--no-rotorpy", action="store_true")
    ap.add_argument("--threads", type=int, default=1, help="ours: numba threads for the batch's kernels")
    ap.add_argument("--torch-threads", type=int, default=1)
    a = ap.parse_args()
    configs = a.ours
    if a.threads > 1:
        # before numba first loads its OpenMP pool: threads that spin while they wait steal the
        # core a descheduled worker needs on a shared machine (a run fell to 1/4 of one thread's)
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    try:
        import torch

        torch.set_num_threads(a.torch_threads)
    except ImportError:
        pass
    print(f"machine: {machine()}; load average before: {load()}; ours on {a.threads} thread(s)")
    print("ours: Case C airborne, 1 kHz RK4, NDI-FTSMC 250 Hz (on the measurements: none, on the MLNN observer:"
          " mlnn; /rates, /attitude: through the emulated PX4 loops), wind + Dryden gusts + noise, one seed per vehicle")
    print("rotorpy 3.0: simulate_batch, BatchedMultirotor RK4, BatchedSE3Control every 0.01 s step, hover, no wind")
    print("vehicle-steps/s, best of", a.repeat, "runs: wall [per CPU second]; ratio = ours / rotorpy (wall)")
    head = f"{'plant alone':>26}" + "".join(f"{'ours ' + c:>26}" for c in configs) + f"{'rotorpy':>26}" + "".join(
        f"{'ratio ' + c:>20}" for c in configs)
    print(f"{'N':>6}{head}")
    for n in a.n:
        secs = a.seconds if a.seconds is not None else (2.0 if n < 256 else 1.0)
        alone = plant_alone(n, secs, a.repeat)
        cols = [ours(n, secs, a.repeat, c, a.threads)[:2] for c in configs]
        rp = None if a.no_rotorpy else rotorpy_rate(n, secs, a.repeat)
        line = f"{alone[0]:>14.3g} [{alone[1]:>9.3g}]" + "".join(f"{w:>14.3g} [{c:>9.3g}]" for w, c in cols)
        line += f"{rp[0]:>14.3g} [{rp[1]:>9.3g}]" if rp else f"{'-':>26}"
        line += "".join((f"{w / rp[0]:>19.1f}x" if rp else f"{'-':>20}") for w, _ in cols)
        print(f"{n:>6}{line}", flush=True)
    print(f"load average after: {load()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Simulation speed: simulated seconds per wall-clock second, one vehicle, in-process.

    .venv/bin/python benchmarks/sim_speed.py [--scenario case_c] [--duration 20] [--repeat 3] [--profile]

The scenario's disturbances (default Case C: 1 kHz RK4, 250 Hz control, wind, gusts, noise,
perturbed plant), but started in the air (the reference raised 2 m, the vehicle at its first
point) so that every physics step integrates: on the ground the plant skips RK4 and would
flatter the figure. Three figures, each the best of ``--repeat`` runs (the machine is
shared; best-of is the least disturbed):

* plant only: Quadrotor.step at the scenario's physics rate (1 kHz RK4), hover commands;
* plant + wind + sensors + emulated PX4 inner loops (SimulatedVehicle.advance with a fixed
  attitude setpoint at the control rate);
* the full closed loop: run_closed_loop with the cascaded PID at the control rate (250 Hz),
  including the log recording.

Target (issue 2): ≥ 20× real time for the full loop. ``--profile`` prints the cProfile top
functions of one closed-loop run.
"""

from __future__ import annotations

import argparse
import dataclasses
import cProfile
import pstats
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.control.cascaded_pid import CascadedPid  # noqa: E402
from companion.frames import euler_to_quat  # noqa: E402
from companion.messages import AttitudeTarget  # noqa: E402
from sim_bridge.dynamics import Quadrotor  # noqa: E402
from sim_bridge.runner import run_closed_loop  # noqa: E402
from sim_bridge.scenario import load_scenario  # noqa: E402
from sim_bridge.simulation import SimulatedVehicle  # noqa: E402

from bench_util import best  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="case_c")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds per run")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--profile", action="store_true")
    a = ap.parse_args()
    sc = load_scenario(a.scenario).with_duration(a.duration)
    traj = dict(sc.trajectory)
    if traj.get("kind") == "circle":
        c = traj["center_paper_m"]
        traj["center_paper_m"] = (c[0], c[1], c[2] + 2.0)
    elif "position_ned_m" in traj:
        traj["takeoff_time_s"] = 0.0
    sc = dataclasses.replace(sc, trajectory=traj)
    start = sc.make_trajectory().sample(0.0)
    if start.pos_ned_m[2] > -0.5:
        raise SystemExit(f"{sc.name}: the reference does not start in the air; pick another scenario")
    sc = dataclasses.replace(sc, initial={"pos_ned_m": start.pos_ned_m, "yaw_rad": start.yaw_rad})
    nominal = sc.nominal_vehicle()
    params = sc.plant_params(nominal)
    n_phys = int(round(a.duration * sc.physics_rate_hz))
    n_ctrl = int(round(a.duration * sc.control_rate_hz))
    hover_norm = params.weight_n / params.thrust_max_n   # the (perturbed) plant's hover command
    hover_u = (hover_norm,) * 4

    def plant_only():
        p = Quadrotor(params, dt_s=1.0 / sc.physics_rate_hz, integrator=sc.integrator, pos_ned_m=(0, 0, -50))
        for _ in range(n_phys):
            p.step(hover_u)

    def sim_vehicle():
        v = SimulatedVehicle(sc, nominal)
        sp = AttitudeTarget(q=euler_to_quat(0.0, 0.0, 0.0), thrust_norm=hover_norm)
        for _ in range(n_ctrl):
            v.advance(sp)

    def closed_loop():
        log = run_closed_loop(sc, CascadedPid(nominal, "actuators"), nominal)
        assert not log["on_ground"].any() and log.meta["diverged"] is None

    print(f"scenario {sc.name}: physics {sc.physics_rate_hz:g} Hz ({sc.integrator}), control {sc.control_rate_hz:g} Hz, "
          f"{a.duration:g} s simulated per run, best of {a.repeat}")
    for label, fn in (("plant only (Quadrotor.step)", plant_only),
                      ("plant + wind + sensors + PX4 inner loops", sim_vehicle),
                      ("closed loop with cascaded_pid (run_closed_loop)", closed_loop)):
        wall, cpu = best(fn, a.repeat)
        print(f"  {label:<50} {a.duration / wall:6.1f}x real time (wall)  {a.duration / cpu:6.1f}x per CPU second")
    if a.profile:
        prof = cProfile.Profile()
        prof.enable()
        closed_loop()
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(15)
    return 0


if __name__ == "__main__":
    sys.exit(main())

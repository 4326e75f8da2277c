"""Run-time cost of one NDI-FTSMC step (median and p99, µs), without and with the observer.

    .venv/bin/python benchmarks/controller_step.py [--gains default] [--n 20000]

The inputs are recorded from a closed-loop flight of the circle (Case C, so noise and wind
make every branch of the controller run) and replayed, so the timing is of realistic
states, not of a constant input. "controller" is NdiFtsmc.update() with the gyro as the
rate source (observer=None); "controller + observer" includes the MLNN observer step
(companion.estimation, H3's model); the observer alone is benchmarks/observer_step.py.
Targets (issue 3): controller ≤ 50 µs median.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.control.ndi_ftsmc import NdiFtsmc  # noqa: E402
from companion.control.gains import load_gains  # noqa: E402
from companion.messages import OutputMode  # noqa: E402
from sim_bridge.scenario import load_scenario  # noqa: E402
from sim_bridge.simulation import SimulatedVehicle  # noqa: E402


def record_inputs(n: int, gains):
    sc = load_scenario("case_c")
    params = sc.nominal_vehicle()
    traj = sc.make_trajectory()
    sim = SimulatedVehicle(sc, params)
    ctrl = NdiFtsmc(params, gains, OutputMode.ACTUATORS)
    meas = sim.measurement
    ctrl.reset(meas)
    rows = []
    for _ in range(n):
        ref = traj.sample(meas.t_s)
        rows.append((meas, ref))
        out = ctrl.update(meas, ref)
        _, meas = sim.advance(out.setpoint)
    return params, rows


def time_steps(ctrl, rows, repeats: int) -> list[float]:
    times = []
    clock = time.perf_counter_ns
    for _ in range(repeats):
        ctrl.reset(rows[0][0])
        for meas, ref in rows:
            t0 = clock()
            ctrl.update(meas, ref)
            times.append((clock() - t0) / 1000.0)
    return times


def report(label: str, times: list[float]) -> None:
    times = sorted(times)
    med = statistics.median(times)
    p99 = times[min(len(times) - 1, int(0.99 * len(times)))]
    print(f"{label:34s} median {med:7.1f} µs   p99 {p99:7.1f} µs   (n = {len(times)})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="NDI-FTSMC step cost")
    ap.add_argument("--gains", default="default")
    ap.add_argument("--n", type=int, default=5000, help="recorded control cycles (250 Hz)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--observer", default="mlnn", help="observer model for the second figure ('' to skip)")
    a = ap.parse_args(argv)
    gains = load_gains(a.gains)
    params, rows = record_inputs(a.n, gains)
    for mode in (OutputMode.ACTUATORS, OutputMode.RATES, OutputMode.ATTITUDE):
        report(f"controller ({mode.value})", time_steps(NdiFtsmc(params, gains, mode), rows, a.repeats))
    if a.observer:
        try:
            from companion.estimation import load_observer
            obs = load_observer(a.observer, params, gains.observer)
        except Exception as exc:  # no shipped model yet, …: say so, do not fake a figure
            print(f"controller + observer: not measured ({type(exc).__name__}: {exc})")
        else:
            ctrl = NdiFtsmc(params, gains, OutputMode.ACTUATORS, obs)
            report(f"controller + observer ({a.observer})", time_steps(ctrl, rows, a.repeats))
    return 0


if __name__ == "__main__":
    sys.exit(main())

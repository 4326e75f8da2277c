"""How much link delay the companion's loops take in the PX4 output modes (in-process, exact).

Flies the NDI-FTSMC (MLNN observer) in ``rates`` and ``attitude`` mode through the in-process
runner with the emulated PX4 inner loops and a transport delay each way between companion
and vehicle (sim_bridge.runner.delay_line on the measurements and on the setpoints), with the
take-off phase, and prints per round trip: true tracking RMS from 2 s after the trajectory's
start [m], the largest tilt in that stretch [deg], the RMS of the true roll/pitch rates
[rad/s] (an attitude oscillation shows here first) and the standard deviation of the
commanded thrust (a vertical-loop oscillation). Deterministic: the same command gives the
same figures on any machine::

    .venv/bin/python benchmarks/link_delay_margin.py [--gains default] [--gains OTHER.yaml] \\
        [--scenario nominal] [--rtt-ms 0 32 48 64 100] [--output rates attitude]

Measured figures are in docs/reliability.md ("Link delay").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion.control.ndi_ftsmc import make_ndi_ftsmc
from companion.takeoff import TakeoffSettings
from companion.vehicle import load_vehicle
from sim_bridge.runner import delay_line, run_closed_loop
from sim_bridge.scenario import load_scenario


def fly_with_delay(scenario: str, output: str, gains: str | None, rtt_ms: float, duration_s: float = 15.0,
                   seed: int | None = None):
    """One flight with ``rtt_ms`` of round trip (half each way, in whole control cycles)."""
    v = load_vehicle("f450")
    sc = load_scenario(scenario).with_duration(duration_s)
    if seed is not None:
        sc = sc.with_seed(seed)
    ctrl = make_ndi_ftsmc(v, gains, output, "mlnn")
    n = round(rtt_ms / 2.0 * 1e-3 * float(sc.control_rate_hz))
    return run_closed_loop(sc, ctrl, v, measurement_transform=delay_line(n), setpoint_transform=delay_line(n),
                           takeoff=TakeoffSettings())


def delay_figures(log) -> dict:
    t = log["t"]
    ts = log.meta.get("trajectory_start_s") or 0.0
    sel = t >= ts + 2.0
    err = np.linalg.norm(log["pos"][sel] - log["ref_pos"][sel], axis=1)
    eu = log["euler"][sel]
    tilt = np.degrees(np.arccos(np.clip(np.cos(eu[:, 0]) * np.cos(eu[:, 1]), -1.0, 1.0)))
    pq = log["rates"][sel][:, :2]
    return {"rms_m": float(np.sqrt(np.mean(err ** 2))), "tilt_max_deg": float(tilt.max()),
            "pq_rms_rad_s": float(np.sqrt(np.mean(pq ** 2))),
            "thrust_sd": float(np.std(log["sp_thrust"][sel])),
            "trajectory_start_s": float(ts)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gains", action="append", default=None, help="gains file or name (repeatable; default: default)")
    ap.add_argument("--scenario", default="nominal")
    ap.add_argument("--output", nargs="+", default=["rates", "attitude"], choices=["rates", "attitude"])
    ap.add_argument("--rtt-ms", nargs="+", type=float, default=[0, 32, 48, 64, 100])
    ap.add_argument("--duration", type=float, default=15.0)
    a = ap.parse_args(argv)
    print(f"scenario {a.scenario}, {a.duration:g} s after the take-off; true state; delay split evenly both ways")
    print("| gains | output | round trip [ms] | tracking RMS [m] | max tilt [deg] | roll/pitch rate RMS [rad/s] | thrust sd |")
    print("|---|---|---|---|---|---|---|")
    for g in a.gains or ["default"]:
        for out in a.output:
            for rtt in a.rtt_ms:
                f = delay_figures(fly_with_delay(a.scenario, out, g, rtt, a.duration))
                print(f"| {g} | {out} | {rtt:g} | {f['rms_m']:.3f} | {f['tilt_max_deg']:.1f} | "
                      f"{f['pq_rms_rad_s']:.3f} | {f['thrust_sd']:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

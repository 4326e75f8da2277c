"""How closely the batched simulator agrees with the single-vehicle runs over whole flights.

    .venv/bin/python benchmarks/batched_agreement.py [--duration 100] [--backend compiled interpreted]

Flies nominal, Case C and Case A (seed 7, the paper gains) from the ground, and nominal
(paper gains) and Case B airborne, in one batch each, and each again through
``run_closed_loop`` with ``NdiFtsmc(observer=None)`` (``--observer none``) or
``make_ndi_ftsmc(..., variant)`` (``mlnn``, ``slnn``: the default gains throughout, one
observer configuration per batch); prints the largest difference over
the flight at any control instant (position, velocity, attitude, body rates) and of the
true-state MSE. tests/test_batched_sim.py checks the same for 10 s and 4 s (its budget);
this is the full flights' figure of docs/performance.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.control.ndi_ftsmc import NdiFtsmc, make_ndi_ftsmc
from sim_bridge.batch import BatchedSimulation
from sim_bridge.runner import mse_table, run_closed_loop
from sim_bridge.scenario import load_scenario


def compare(scenarios, gains, backend: str, observer: str) -> None:
    res = BatchedSimulation(scenarios, gains, backend=backend, observer=observer).run(record=True)
    for i, sc in enumerate(scenarios):
        nominal = sc.nominal_vehicle()
        ctrl = (NdiFtsmc(nominal, gains[i], "actuators", None) if observer == "none"
                else make_ndi_ftsmc(nominal, gains[i], "actuators", observer))
        log = run_closed_loop(sc, ctrl, nominal)
        ref = np.concatenate([log["pos"], log["vel"], log["euler"], log["rates"]], axis=1)
        n = min(len(ref), res.states.shape[0])
        d = np.abs(ref[:n] - res.states[:n, :, i]).max(axis=0)
        t = mse_table(log)["true"]
        mse = np.array([t["x"], t["y"], t["z"]])
        rel = np.max(np.abs(res.mse_true_paper[i] - mse) / mse)
        trip = res.observer_trip_cycle[i] if res.observer_trip_cycle else None
        h = log["est_healthy"]
        trip_scalar = int(np.argmin(h)) if (h < 0.5).any() else None
        print(f"  {sc.name:8s} {sc.start:8s} seed {sc.seed:<5d} gains {gains[i]:8s} {backend}/{observer}: "
              f"pos {d[0:3].max():.1e} m, vel {d[3:6].max():.1e} m/s, att {d[6:9].max():.1e} rad, "
              f"rates {d[9:12].max():.1e} rad/s; MSE {rel:.1e} relative (x y z {mse[0]:.3g} {mse[1]:.3g} "
              f"{mse[2]:.3g} m²); batch ok {bool(res.ok[i])}, runner diverged {log.meta['diverged']}"
              + (f"; observer trip cycle batch {trip}, single {trip_scalar}" if observer != "none" else ""))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=100.0)
    ap.add_argument("--backend", nargs="+", default=["compiled"], choices=("compiled", "interpreted"),
                    help="the plant's, wind's and sensors' kernels (companion.jit)")
    ap.add_argument("--observer", nargs="+", default=["none", "mlnn"], choices=("none", "mlnn", "slnn"))
    a = ap.parse_args()
    backends = a.backend
    ground = [load_scenario(n).with_duration(a.duration) for n in ("nominal", "case_c", "case_a")]
    ground[2] = ground[2].with_seed(7)
    airborne = [load_scenario(n).with_duration(a.duration).with_start("airborne") for n in ("nominal", "case_b")]
    print(f"largest difference batch - single vehicle over {a.duration:g} s flights:")
    for b in backends:
        for obs in a.observer:
            # the paper gains carry Table 2's observer gain: one observer configuration per batch
            compare(ground, ["default", "default", "paper" if obs == "none" else "default"], b, obs)
            compare(airborne, ["paper", "default"] if obs == "none" else ["default", "default"], b, obs)
    return 0


if __name__ == "__main__":
    sys.exit(main())

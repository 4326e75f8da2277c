"""Coordinate-descent tuning of the NDI-FTSMC gains on the in-process runner.

    .venv/bin/python benchmarks/tune_gains.py --start configs/gains/default.yaml \
        --scenarios nominal case_c --duration 100 --rounds 2 --out /tmp/tuned.yaml

Cost: the sum over the scenarios of the honest (true-state) position MSE, x + y + z, over
the whole flight (the paper's eq. 43 with the true state), plus a penalty if the run
diverged or fell back. Each parameter (grouped: the horizontal axes share a value) is
multiplied by the factors in --factors in turn and the best kept; rounds repeat with the
improved gains. Deterministic (seeded scenarios): the same command gives the same gains.
Prints every evaluation; writes the best gains as YAML (comments are not kept). It made
the hand-tuned gains (configs/gains/hand_tuned.yaml, the default until 2026-12-17); the
default is now made by `sim-bridge tune --space configs/tuning/default.yaml` (docs/tuning.md).
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import time
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.config import load_yaml  # noqa: E402
from companion.control.gains import gains_from_dict  # noqa: E402
from companion.control.ndi_ftsmc import NdiFtsmc  # noqa: E402
from sim_bridge.runner import run_closed_loop  # noqa: E402
from sim_bridge.scenario import load_scenario  # noqa: E402

# (section, key, indices that share one value)
PARAMS = [
    ("position", "k_p", (0, 1)), ("position", "k_p", (2,)),
    ("position", "k_i", (0, 1)), ("position", "k_i", (2,)),
    ("position", "K_f", (0, 1)), ("position", "K_f", (2,)),
    ("position", "boundary_layer", (0, 1)), ("position", "boundary_layer", (2,)),
    ("attitude", "k_p", (0, 1)), ("attitude", "k_p", (2,)),
    ("attitude", "k_i", (0, 1)),
    ("attitude", "K_f", (0, 1)), ("attitude", "boundary_layer", (0, 1)),
    ("attitude", "eta_f", (0, 1)),
]


def flight_cost(gains_dict: dict, scenarios, observer_name: str | None, mode: str,
                robust: bool = False) -> tuple[float, list[float]]:
    """Sum of the flights' position MSE. ``robust`` adds, per scenario, a flight on the
    observer's fallback estimator (the health monitor tripped from the start), so that the
    gains keep a margin for the estimate the vehicle flies on after a trip."""
    g = gains_from_dict(copy.deepcopy(gains_dict), "<tuning>")
    total = 0.0
    per = []
    flights = [(sc, False) for sc in scenarios]
    if robust:
        flights += [(sc, True) for sc in scenarios]
    for sc, fallback in flights:
        params = sc.nominal_vehicle()
        obs = None
        if observer_name or fallback:
            from companion.estimation import load_observer
            obs = load_observer(observer_name or "mlnn", params, g.observer)
        ctrl = NdiFtsmc(params, g, mode, obs)
        if fallback:
            reset = ctrl.reset

            def reset_tripped(meas, _reset=reset, _obs=obs):
                _reset(meas)
                _obs._trip("tuning: fly on the fallback estimator")
            ctrl.reset = reset_tripped
        log = run_closed_loop(sc, ctrl, params)
        pos = np.asarray(log["pos"])
        ref = np.asarray(log["ref_pos"])
        err = ref - pos
        mse = float(np.mean(np.sum(err * err, axis=1)))
        if log.meta.get("diverged") or not math.isfinite(mse) or len(pos) < int(sc.duration_s * sc.control_rate_hz) - 1:
            mse = 1e3
        mse += 10.0 * float(log.meta.get("fallback_cycles", 0)) / max(1, len(pos))
        per.append(mse)
        total += mse
    return total, per


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--start", default="configs/gains/default.yaml")
    ap.add_argument("--scenarios", nargs="+", default=["nominal", "case_c"])
    ap.add_argument("--duration", type=float, default=100.0)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--factors", type=float, nargs="+", default=[0.7, 1.4])
    ap.add_argument("--observer", default=None, help="observer model for the flights (default: gyro)")
    ap.add_argument("--mode", default="actuators")
    ap.add_argument("--robust", action="store_true", help="also fly each scenario on the observer's fallback estimator")
    ap.add_argument("--out", default="/tmp/tuned_gains.yaml")
    a = ap.parse_args(argv)
    gd = load_yaml(a.start)
    scen = [load_scenario(s).with_duration(a.duration) for s in a.scenarios]
    t0 = time.time()
    best, per = flight_cost(gd, scen, a.observer, a.mode, a.robust)
    print(f"start cost {best:.5f} {['%.5f' % v for v in per]}", flush=True)
    for rnd in range(a.rounds):
        for sec, key, idx in PARAMS:
            for f in a.factors:
                cand = copy.deepcopy(gd)
                v = list(cand[sec][key])
                for i in idx:
                    v[i] = v[i] * f
                cand[sec][key] = v
                try:
                    c, per = flight_cost(cand, scen, a.observer, a.mode, a.robust)
                except Exception as exc:  # out-of-range candidate (ConfigError) and the like
                    print(f"  {sec}.{key}{list(idx)} x{f}: rejected ({exc})")
                    continue
                tag = ""
                if c < best:
                    best, gd, tag = c, cand, "  <- better"
                print(f"  r{rnd} {sec}.{key}{list(idx)} x{f}: {c:.5f} {['%.5f' % v for v in per]}{tag}", flush=True)
    Path(a.out).write_text(yaml.safe_dump(gd, sort_keys=False))
    print(f"best cost {best:.5f}; gains written to {a.out}; {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""PX4's inner loops vs the bridge's emulation: the same offboard step sequence on both.

    ip netns exec NS python benchmarks/px4_loops.py                 # PX4 SIH (F450) and the bridge
    python benchmarks/px4_loops.py --px4-json out/px4_steps.json    # a saved PX4 recording vs the bridge

PX4: v1.15 SIH through sim_bridge.px4_sitl (F450 mass, inertia, arm, thrust; SIH_Q_MAX, SIH_KDW,
SIH_KDV set to the F450 file's yaw torque, rotational damping and linear drag so that both plants
agree), MAVLink on UDP 14540. Bridge: ``sim-bridge run --lockstep --scenario hover --vehicle
f450_sih`` (the F450 without rotor inertia and quadratic drag, as SIH models it). Prints
one markdown table: rise time, overshoot, settling time (5 % band) and steady error per step,
PX4 / bridge, and the RMS difference of the two responses (fraction of the step).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion.vehicle import load_vehicle  # noqa: E402
from sim_bridge.loop_response import (  # noqa: E402
    Recording, format_table, record_bridge, record_px4, response_difference, sih_params_for, step_metrics)
from sim_bridge.px4_sitl import Px4Sitl  # noqa: E402


def save(rec: Recording, path: str) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(asdict(rec)))


def load(path: str) -> Recording:
    d = json.loads(Path(path).read_text())
    return Recording(**{k: [tuple(x) if isinstance(x, list) else x for x in v] if isinstance(v, list) else v
                        for k, v in d.items()})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--px4-json", help="use this saved PX4 recording instead of starting PX4 SIH")
    ap.add_argument("--save-px4", default="out/px4_steps.json", help="where to save PX4's recording")
    ap.add_argument("--save-bridge", default="out/bridge_steps.json")
    ap.add_argument("--bridge-repo", help="run the bridge of another checkout (e.g. main, for a before/after)")
    args = ap.parse_args(argv)
    if args.bridge_repo:
        import sim_bridge.bridge.harness as harness
        harness.REPO = Path(args.bridge_repo).resolve()
    vehicle = load_vehicle("f450")
    hover = vehicle.hover_thrust_normalised
    if args.px4_json:
        px4_rec = load(args.px4_json)
    else:
        px4 = Px4Sitl("sih", f450=True, params=sih_params_for(vehicle))
        px4.start()
        try:
            px4.wait_ekf(90)
            px4_rec = asyncio.run(record_px4(hover))
        finally:
            px4.stop()
        save(px4_rec, args.save_px4)
    br_rec = asyncio.run(record_bridge(hover))
    save(br_rec, args.save_bridge)
    mp, mb = step_metrics(px4_rec), step_metrics(br_rec)
    print(format_table("PX4", mp, "bridge", mb, response_difference(px4_rec, br_rec)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

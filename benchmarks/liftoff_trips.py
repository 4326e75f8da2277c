"""Do short flights over MAVLink end in a safety trip? Starts the bridge and the companion as
the tests do (127.0.0.1, free port) and prints each flight's exit code, first safety line,
maximum tilt after lift-off and the companion's cycle p99::

    .venv/bin/python benchmarks/liftoff_trips.py actuators                      # the four scenarios, lockstep
    .venv/bin/python benchmarks/liftoff_trips.py actuators --realtime 4 --scenario case_c

In lockstep a flight is the same to the bit every time, whatever the machine's load (one
bridge step per answered instant), so each scenario is flown once. In real time
(``--realtime N``) timing varies from flight to flight, so N flights of each scenario.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from test_companion_support import free_udp_port, start_bridge, start_companion, stop  # noqa: E402

from companion.flightlog import FlightLog  # noqa: E402


def fly(d: Path, output: str, scenario: str, duration: float, realtime: bool, extra: list[str]):
    port = free_udp_port()
    args = ["--scenario", scenario, "--duration", str(duration), "--output", output, "--controller", "ndi_ftsmc"]
    if not realtime:
        args += ["--input-max-age", "1.0"]      # a lockstep bridge starved by the machine is not a vehicle
    comp = start_companion(f"udpin://127.0.0.1:{port}", d / "companion", *args, *extra)
    if realtime:
        bridge = subprocess.Popen([sys.executable, "-m", "sim_bridge.cli", "run", "--scenario", scenario,
                                   "--status-interval", "3600", "--link", f"udpout://127.0.0.1:{port}",
                                   "--log", str(d / "truth.npz")],
                                  cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    else:
        bridge, _ = start_bridge([f"udpout://127.0.0.1:{port}"], d / "truth.npz", scenario=scenario)
    _, err = comp.communicate(timeout=300)
    stop(bridge)
    safety = [ln for ln in err.splitlines() if "safety:" in ln]
    tilt = float("nan")
    if (d / "truth.npz").exists():
        tr = FlightLog.load(d / "truth.npz")
        air = ~tr["on_ground"].astype(bool)
        if air.any():
            e = tr["euler"][air]
            tilt = float(np.degrees(np.arccos(np.cos(e[:, 0]) * np.cos(e[:, 1]))).max())
    p99 = None
    if (d / "companion" / "summary.json").exists():
        p99 = json.loads((d / "companion" / "summary.json").read_text())["loop"]["cycle_us_p99"]
    return comp.returncode, safety, tilt, p99


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("output", choices=("attitude", "rates", "actuators"))
    ap.add_argument("--scenario", action="append", help="default: nominal, case_a, case_b, case_c")
    ap.add_argument("--realtime", type=int, default=0, metavar="N", help="N real-time flights per scenario")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--gains", default=None)
    args = ap.parse_args()
    scenarios = args.scenario or ["nominal", "case_a", "case_b", "case_c"]
    extra = ["--gains", args.gains] if args.gains else []
    n = max(1, args.realtime)
    trips = flights = 0
    work = Path(tempfile.mkdtemp(prefix="liftoff_"))
    try:
        for sc in scenarios:
            for i in range(n):
                d = work / f"{sc}_{i}"
                d.mkdir()
                rc, safety, tilt, p99 = fly(d, args.output, sc, args.duration, args.realtime > 0, extra)
                flights += 1
                trips += bool(safety)
                p99s = f"{p99:.0f} µs" if p99 is not None else "—"
                print(f"{sc} #{i}: exit {rc}, max tilt in the air {tilt:.1f}°, cycle p99 {p99s} "
                      f"{safety[0] if safety else ''}", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    clock = f"real time, {n} per scenario" if args.realtime else "lockstep"
    print(f"{trips} of {flights} {args.output} flights ({clock}, {args.duration:g} s) ended in a safety trip")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""How often a short lockstep flight over MAVLink ends in a safety trip (README, known
limitations: the actuators-mode lift-off). Starts the bridge and the companion as the tests do
(127.0.0.1, free port), N times, and prints each flight's exit code and first safety line::

    .venv/bin/python benchmarks/liftoff_trips.py 10 actuators [--gains FILE]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from test_companion_support import free_udp_port, start_bridge, start_companion, stop  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("flights", type=int)
    ap.add_argument("output", choices=("attitude", "rates", "actuators"))
    ap.add_argument("--gains", default=None)
    ap.add_argument("--duration", type=float, default=3.0)
    args = ap.parse_args()
    trips = 0
    work = Path(tempfile.mkdtemp(prefix="liftoff_"))
    try:
        for i in range(args.flights):
            d = work / str(i)
            d.mkdir()
            port = free_udp_port()
            extra = ["--gains", args.gains] if args.gains else []
            comp = start_companion(f"udpin://127.0.0.1:{port}", d / "companion", "--scenario", "nominal",
                                   "--duration", str(args.duration), "--output", args.output,
                                   "--controller", "ndi_ftsmc", "--input-max-age", "1.0", *extra)
            bridge, _ = start_bridge([f"udpout://127.0.0.1:{port}"], d / "truth.npz")
            _, err = comp.communicate(timeout=120)
            stop(bridge)
            safety = [ln for ln in err.splitlines() if "safety:" in ln]
            trips += bool(safety)
            print(f"flight {i}: exit {comp.returncode} {safety[0] if safety else ''}", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"{trips} of {args.flights} {args.output} flights ended in a safety trip")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The flight timings of real PX4 and of the bridge side by side, from the differential test's
client script (sim_bridge/bridge/px4_probe.py). Needs the PX4 SITL launcher ($PX4_SITL or
../shared/px4-sitl/px4-sitl). ``--px4 hil`` (the default, as the test): PX4 SITL flies the
bridge's F450 in lockstep at ``--speed``, both load firmware_params/px4_sitl_f450.params
(~2.5 min); ``--px4 sih``: PX4 SIH's own plant in real time against the bridge (~5 min).

    python benchmarks/px4_vs_bridge.py [--px4 hil|sih] [--speed 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_bridge.bridge.px4_probe import record_bridge, record_px4, record_px4_hil  # noqa: E402
from sim_bridge.px4_session import DEFAULT_PARAMS  # noqa: E402

ROWS = [
    ("takeoff: arming -> lift-off 0.3 m [s]", ("flight", "takeoff", "to_liftoff_s")),
    ("takeoff: arming -> Hold (heartbeat) [s]", ("flight", "takeoff", "to_hold_s")),
    ("takeoff: peak climb [m/s]", ("flight", "takeoff", "max_climb_m_s")),
    ("2nd takeoff: arming -> lift-off [s]", ("flight", "takeoff2", "to_liftoff_s")),
    ("2nd takeoff: arming -> Hold [s]", ("flight", "takeoff2", "to_hold_s")),
    ("reposition 15 m: to 0.5 m, < 0.3 m/s [s]", ("flight", "reposition", "to_0p5m_s")),
    ("reposition 15 m: peak ground speed [m/s]", ("flight", "reposition", "max_ground_speed_m_s")),
    ("Return from 15 m: to disarmed [s]", ("flight", "rtl", "to_disarm_s")),
    ("Return from 15 m: highest [m]", ("flight", "rtl", "max_alt_m")),
    ("Return over home: to disarmed [s]", ("flight", "rtl_at_home", "to_disarm_s")),
    ("descent 12-25 m [m/s]", ("flight", "descent_m_s", "12-25m")),
    ("descent 6-9 m [m/s]", ("flight", "descent_m_s", "6-9m")),
    ("descent 1-4 m [m/s]", ("flight", "descent_m_s", "1-4m")),
    ("offboard loss seen after [s]", ("probe", "offboard_loss", "after_s")),
    ("ATTITUDE at 4 ms interval [Hz]", ("probe", "attitude_hz_at_4ms")),
]


def _get(rec, path):
    for k in path:
        rec = rec.get(k) if isinstance(rec, dict) else None
    return rec


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--speed", type=float, default=2.0, help="bridge speed (vehicle s per wall s)")
    ap.add_argument("--px4", choices=("hil", "sih"), default="hil",
                    help="hil: PX4 flying the bridge's F450 in lockstep (default); sih: PX4 SIH in real time")
    ap.add_argument("--json", help="write both records here")
    a = ap.parse_args(argv)
    if a.px4 == "hil":
        px4, bridge = record_px4_hil(a.speed), record_bridge(a.speed, params_file=DEFAULT_PARAMS)
    else:
        px4, bridge = record_px4(), record_bridge(a.speed)
    if a.json:
        Path(a.json).write_text(json.dumps({"px4": px4, "bridge": bridge}, indent=1))
    print(f"{'':44s} {'PX4 ' + a.px4.upper():>9s} {'bridge':>9s}")
    for label, path in ROWS:
        print(f"{label:44s} {_get(px4, path)!s:>9s} {_get(bridge, path)!s:>9s}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

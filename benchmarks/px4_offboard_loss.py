"""A companion killed in flight over MAVLink (``rates``) on PX4 SIH: what PX4's held setpoint does
until its offboard-loss failsafe, from PX4's own ULog.

    PX4_SITL=../shared/px4-sitl/px4-sitl python benchmarks/px4_offboard_loss.py [--of-loss-t 1.0] [--runs 2]

Each run boots a PX4 SIH (the F450) in a network namespace of its own (root, unshare, nsenter,
ip), sets COM_OF_LOSS_T, flies ``companion fly --output rates`` and SIGKILLs it 4 s after the take-off began
(tests/test_px4_companion.py's kill_in_flight, with its checks: PX4 in Position, armed, a
restarted companion refusing). Prints one JSON line per run: the body-rate setpoint PX4 held
(``vehicle_rates_setpoint`` at the last ``offboard_control_mode``), the tilt there, the largest
tilt until PX4 left OFFBOARD and in the 2 s after, and when it left. Runs go two at a time.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from companion.frames import quat_to_rotation_matrix  # noqa: E402
from sim_bridge.px4_sitl import Px4Sitl, can_own_network  # noqa: E402
from sim_bridge.px4_ulog import NAV_STATE_OFFBOARD, _ulog_topics  # noqa: E402


def held_setpoint(ulogs: list[Path]) -> dict:
    t = _ulog_topics(ulogs, ["vehicle_attitude", "vehicle_status", "offboard_control_mode", "vehicle_rates_setpoint"])
    va = t["vehicle_attitude"]
    q = np.stack([va[f"q[{i}]"] for i in range(4)], 1)
    ta = va["timestamp"] * 1e-6
    # the body z axis against the vertical: the rotation's (3, 3) element
    tilt = np.degrees(np.arccos(np.clip([quat_to_rotation_matrix(x)[2, 2] for x in q], -1, 1)))
    vs = t["vehicle_status"]
    nav, ts = vs["nav_state"], vs["timestamp"] * 1e-6
    k = np.flatnonzero((nav[:-1] == NAV_STATE_OFFBOARD) & (nav[1:] != NAV_STATE_OFFBOARD))
    t_leave = ts[k[0] + 1]
    ocm = t["offboard_control_mode"]["timestamp"] * 1e-6
    t_last = ocm[ocm < t_leave][-1]
    rs = t["vehicle_rates_setpoint"]
    j = np.searchsorted(rs["timestamp"] * 1e-6, t_last) - 1
    to_leave = (ta >= t_last) & (ta <= t_leave)
    after = (ta >= t_last) & (ta <= t_leave + 2.0)
    return {"held_rates_rad_s": [round(float(rs[a][j]), 3) for a in ("roll", "pitch", "yaw")],
            "held_thrust": round(float(rs["thrust_body[2]"][j]), 3),
            "tilt_at_last_setpoint_deg": round(float(tilt[np.searchsorted(ta, t_last)]), 1),
            "tilt_max_to_takeover_deg": round(float(tilt[to_leave].max()), 1),
            "tilt_max_2s_after_deg": round(float(tilt[after].max()), 1),
            "out_of_offboard_after_s": round(float(t_leave - t_last), 3)}


def one_kill(of_loss_t: float, out: Path) -> dict:
    import test_px4_companion as T

    px4 = Px4Sitl("sih", f450=True, keep_logs=out / "px4", keep_ulogs=True, own_network=True).start()
    res: dict = {"COM_OF_LOSS_T": of_loss_t}
    try:
        px4.wait_ekf(120)
        px4.wait_settled(30)
        px4.param_set("COM_OF_LOSS_T", of_loss_t)
        with px4.network():
            try:
                T.kill_in_flight("udpin://0.0.0.0:14540", ("--output", "rates"), out,
                                 loss_s=(of_loss_t - 0.01, of_loss_t + 0.86))
                res["checks"] = "passed"
            except AssertionError as exc:
                res["checks"] = f"failed: {str(exc)[:300]}"
    finally:
        px4.stop()
    return {**res, **held_setpoint(sorted((out / "px4").rglob("*.ulg")))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--of-loss-t", type=float, default=1.0, help="COM_OF_LOSS_T [s]")
    ap.add_argument("--runs", type=int, default=2)
    args = ap.parse_args(argv)
    if not can_own_network():
        print("px4_offboard_loss: needs PX4s in network namespaces of their own (root, unshare, nsenter, ip)",
              file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="of-loss.") as tmp, ThreadPoolExecutor(2) as ex:
        jobs = [ex.submit(one_kill, args.of_loss_t, Path(tmp) / f"run_{i}") for i in range(args.runs)]
        for j in jobs:
            print(json.dumps(j.result()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""PX4 SIH standing on the ground: EKF2's estimate against SIH's truth, at EKF2's default IMU
noise and at the noise of SIH's own IMU (sim_bridge.px4_sitl.sih_ekf2_noise_params).

    PX4_SITL=../shared/px4-sitl/px4-sitl python benchmarks/px4_sih_ekf2_noise.py [--hold-s 190] [--boots 1]

Boots the PX4s side by side (each in a network namespace of its own: needs root, unshare,
nsenter, ip), lets each stand ``--hold-s`` after its EKF aligned, and prints one JSON line per
PX4 from its ULog, from 10 s after the local position became valid: the tilt alignment's wall
time, the range and standard deviation of x, y, z, of vz and of the horizontal velocity, and the
heading's RMS and largest error against vehicle_attitude_groundtruth (the vehicle does not move:
all of it is the estimator's).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion.frames import quat_to_euler  # noqa: E402
from sim_bridge.px4_sitl import Px4Sitl, can_own_network, sih_ekf2_noise_params  # noqa: E402
from sim_bridge.px4_ulog import _ulog_topics  # noqa: E402

#: EKF2's own defaults (PX4 v1.15), which Px4Sitl otherwise replaces for SIH
EKF2_DEFAULT_NOISE = {"EKF2_ACC_NOISE": 0.35, "EKF2_GYR_NOISE": 0.015}


def _yaw_deg(topic: dict) -> np.ndarray:
    q = np.stack([topic[f"q[{i}]"] for i in range(4)], axis=1)
    return np.degrees([quat_to_euler(x)[2] for x in q])


def figures(ulog_path: Path) -> dict:
    d = _ulog_topics([ulog_path], ["vehicle_local_position", "vehicle_attitude", "vehicle_attitude_groundtruth"])
    lp = d["vehicle_local_position"]
    t = lp["timestamp"] * 1e-6
    t_ok = t[lp["xy_valid"].astype(bool)][0]
    sel = t > t_ok + 10.0
    out = {"span_s": round(float(t[sel][-1] - t[sel][0]))}
    for k in ("x", "y", "z"):
        out[f"{k}_range_m"] = round(float(np.ptp(lp[k][sel])), 3)
        out[f"{k}_std_m"] = round(float(lp[k][sel].std()), 3)
    for k in ("vx", "vy", "vz"):
        out[f"{k}_std_m_s"] = round(float(lp[k][sel].std()), 3)
    att, gt = d["vehicle_attitude"], d["vehicle_attitude_groundtruth"]
    ta = att["timestamp"] * 1e-6
    est = _yaw_deg(att)
    truth = np.interp(ta, gt["timestamp"] * 1e-6, _yaw_deg(gt))
    err = ((est - truth + 180.0) % 360.0 - 180.0)[ta > t_ok + 10.0]
    out["heading_rms_deg"] = round(float(np.sqrt(np.mean(err ** 2))), 2)
    out["heading_max_deg"] = round(float(np.abs(err).max()), 2)
    return out


def stand(params: dict, hold_s: float, keep: Path) -> dict:
    px4 = Px4Sitl("sih", f450=True, params=params, own_network=True, keep_logs=keep)
    px4.start()
    try:
        t0 = time.monotonic()
        px4.wait_ekf(120)
        align_s = time.monotonic() - t0
        time.sleep(hold_s)
    finally:
        px4.stop()
    return {"params": params, "align_wall_s": round(align_s, 1), **figures(sorted(keep.glob("log/*/*.ulg"))[-1])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hold-s", type=float, default=190.0, help="how long each PX4 stands after its EKF aligned")
    ap.add_argument("--boots", type=int, default=1, help="PX4s per setting (all side by side)")
    args = ap.parse_args(argv)
    if not can_own_network():
        print("px4_sih_ekf2_noise: needs PX4s in network namespaces of their own (root, unshare, nsenter, ip)",
              file=sys.stderr)
        return 2
    settings = [EKF2_DEFAULT_NOISE, sih_ekf2_noise_params()] * args.boots
    with tempfile.TemporaryDirectory(prefix="ekf2-noise.") as tmp, ThreadPoolExecutor(len(settings)) as ex:
        jobs = [ex.submit(stand, p, args.hold_s, Path(tmp) / f"px4_{i}") for i, p in enumerate(settings)]
        for j in jobs:
            print(json.dumps(j.result()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

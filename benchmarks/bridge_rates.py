"""Bridge rates: real-time step rate held (with jitter), and lockstep throughput.

    .venv/bin/python benchmarks/bridge_rates.py [--realtime-s 20] [--lockstep-s 20]

1. Real time: `sim-bridge run` (1 kHz physics, 250 Hz control periods) with ATTITUDE and
   HIGHRES_IMU raised to 250 Hz by SET_MESSAGE_INTERVAL (plus the rest of PX4's Onboard
   profile) for --realtime-s wall seconds. Prints the achieved real-time factor, the
   physics steps per wall second, the lateness of the 250 Hz ticks against their deadlines
   (p50/p99/max), and what the client received: ATTITUDE / HIGHRES_IMU per vehicle second
   and their wall-clock inter-arrival jitter.
2. Lockstep: a trivial client answers every HIGHRES_IMU (250 Hz) with a SET_ATTITUDE_TARGET,
   as a companion does; each setpoint advances one control period = 4 physics steps. Prints
   setpoints (control periods) per second and physics steps per second, both processes on
   this machine, loopback UDP.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pymavlink.dialects.v20 import common as M  # noqa: E402

from sim_bridge.bridge.harness import BridgeProcess  # noqa: E402


async def _set_rates(link, ids, interval_us=4000):
    for mid in ids:
        link.send(link.mav.command_long_encode(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, interval_us, 0, 0, 0, 0, 0))
        ack = await link.recv_match("COMMAND_ACK", 10, condition=lambda a: a.command == M.MAV_CMD_SET_MESSAGE_INTERVAL)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED


async def realtime(seconds: float) -> None:
    async with BridgeProcess(["--scenario", "hover"]) as br:
        link = br.client
        await _set_rates(link, (M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_HIGHRES_IMU))
        att_t, imu_t, att_wall, imu_wall = [], [], [], []
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            m = await link.recv(1.0)
            if m is None:
                continue
            typ = m.get_type()
            if typ == "ATTITUDE":
                att_t.append(m.time_boot_ms)
                att_wall.append(time.monotonic())
            elif typ == "HIGHRES_IMU":
                imu_t.append(m.time_usec)
                imu_wall.append(time.monotonic())
    s = br.summary
    veh_s = (imu_t[-1] - imu_t[0]) * 1e-6
    lat = s["tick_lateness_ms"]
    print("== real time, 1 kHz physics, 250 Hz ATTITUDE + HIGHRES_IMU (+ Onboard profile) ==")
    print(f"wall {s['wall_time_s']:.1f} s, simulated {s['sim_time_s']:.1f} s, real-time factor "
          f"{s['achieved_speed']:.4f}, physics steps/s {s['physics_steps'] / s['wall_time_s']:.0f}")
    print(f"250 Hz tick lateness vs deadline: p50 {lat['p50']:.3f} ms, p99 {lat['p99']:.3f} ms, "
          f"max {lat['max']:.3f} ms, resyncs {s['resyncs']}")
    print(f"client got ATTITUDE {len(att_t) / veh_s:.1f} /s, HIGHRES_IMU {len(imu_t) / veh_s:.1f} /s (vehicle clock)")
    for name, w in (("ATTITUDE", att_wall), ("HIGHRES_IMU", imu_wall)):
        d = np.diff(w) * 1e3
        print(f"  {name} wall inter-arrival: mean {d.mean():.3f} ms, std {d.std():.3f} ms, "
              f"p99 {np.percentile(d, 99):.3f} ms, max {d.max():.3f} ms")
    print(f"bridge tx {s['links'][0]['tx_packets']} packets, {s['links'][0]['tx_bytes'] / s['wall_time_s'] / 1e3:.1f} kB/s")


async def lockstep(seconds: float) -> None:
    async with BridgeProcess(["--lockstep", "--start-in-offboard", "--scenario", "hover"]) as br:
        link = br.client
        await _set_rates(link, (M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_HIGHRES_IMU))
        mav = link.mav
        q = (1.0, 0.0, 0.0, 0.0)
        n = 0
        t0 = time.monotonic()
        t_end = t0 + seconds
        link.send(mav.set_attitude_target_encode(0, 1, 1, 7, q, 0, 0, 0, 0.3))
        while time.monotonic() < t_end:
            m = await link.recv(5.0)
            assert m is not None, "lockstep stalled"
            if m.get_type() == "HIGHRES_IMU":
                link.send(mav.set_attitude_target_encode(0, 1, 1, 7, q, 0, 0, 0, 0.3))
                n += 1
        wall = time.monotonic() - t0
    s = br.summary
    print("== lockstep, trivial client (one SET_ATTITUDE_TARGET per HIGHRES_IMU, ping-pong over UDP) ==")
    print(f"{n / wall:.0f} setpoints/s = control periods/s; {4 * n / wall:.0f} physics steps/s "
          f"(4 per period); simulated {s['sim_time_s']:.1f} s in {wall:.1f} s wall "
          f"= {s['sim_time_s'] / wall:.1f}x real time; rejected {s['counters']['setpoints_rejected']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realtime-s", type=float, default=20.0)
    ap.add_argument("--lockstep-s", type=float, default=20.0)
    a = ap.parse_args()
    asyncio.run(realtime(a.realtime_s))
    asyncio.run(lockstep(a.lockstep_s))


if __name__ == "__main__":
    main()

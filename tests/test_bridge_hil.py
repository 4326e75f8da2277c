"""`sim-bridge hil`: the simulator side for a real PX4 (HIL_SENSOR / HIL_GPS /
HIL_STATE_QUATERNION out, HIL_ACTUATOR_CONTROLS in, lockstep).

These tests need no PX4 (tests/test_px4_hil.py flies the real one): a PX4-like client stands in for it: it estimates the
state from the HIL messages only (HIL_STATE_QUATERNION at 50 Hz propagated with the
HIL_SENSOR gyro at 250 Hz) and flies the emulated PX4 loops (sim_bridge.px4_control), sending
motor commands in PX4's Quad-X order. If the bridge got units, frames, motor order or the
lockstep exchange wrong, the vehicle would not climb to 1.5 m and move 1 m north and west
(checked: swapping the motor order makes it fail).
"""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from companion.frames import quat_multiply, quat_normalize, quat_to_euler
from companion.link import MavlinkLink
from companion.messages import Measurement, TrajectoryPoint
from companion.vehicle import load_vehicle
from sim_bridge.bridge.harness import BridgeProcess
from sim_bridge.px4_control import Px4InnerLoops
from sim_bridge.runner import FlightLog

EARTH_R = 6371000.0
LAT0, LON0, ALT0 = 47.397742, 8.545594, 488.0


# A loaded machine (CI runs the suite in two processes side by side) slows the client at its
# start, while the clock free-runs until its first answer, or mid-flight, past STALL_S: the
# HIL_SENSORs sent meanwhile must not stay in flight (one step per late answer kept them all
# there, the motors ~0.3 s behind the state, and the vehicle crashed: CI, 2026-12-17).
@pytest.mark.parametrize("pause", [None, ("start", 0.5), ("flight", 1.0, 0.5)],
                         ids=["prompt", "slow-start", "pause-in-flight"])
def test_px4_like_client_flies_through_hil_messages(tmp_path, pause):
    truth = tmp_path / "hil.npz"

    async def main():
        args = ["--lockstep", "--link", "tcpin://127.0.0.1:0", "--duration", "6", "--log", str(truth),
                "--no-sensor-noise"]     # exact values: units and frames checked below
        async with BridgeProcess(args, client=False, subcommand="hil") as br:
            port = br.ready["local"][1]
            px4 = await MavlinkLink.open(f"tcpout://127.0.0.1:{port}", source_system=1, source_component=1)
            inner = Px4InnerLoops(load_vehicle("f450"), 250.0)
            q = (1.0, 0.0, 0.0, 0.0)
            pos, vel = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
            times, first_acc = [], None
            if pause and pause[0] == "start":
                await asyncio.sleep(pause[1])
            paused = False
            try:
                while True:
                    m = await px4.recv(10.0)
                    if m is None:
                        break                      # the bridge stopped at --duration
                    t = m.get_type()
                    if t == "HIL_STATE_QUATERNION":
                        q = tuple(m.attitude_quaternion)
                        lat, lon = m.lat * 1e-7, m.lon * 1e-7
                        pos = [math.radians(lat - LAT0) * EARTH_R,
                               math.radians(lon - LON0) * EARTH_R * math.cos(math.radians(LAT0)),
                               -(m.alt * 1e-3 - ALT0)]
                        vel = [m.vx * 0.01, m.vy * 0.01, m.vz * 0.01]
                        continue
                    if t != "HIL_SENSOR":
                        continue
                    if m.time_usec >= 6_000_000:
                        break                      # the bridge's last step (--duration 6)
                    assert m.fields_updated & 0b111111 == 0b111111
                    times.append(m.time_usec)
                    if first_acc is None:
                        first_acc = (m.xacc, m.yacc, m.zacc)
                    dt = 0.004
                    gyro = (m.xgyro, m.ygyro, m.zgyro)
                    if len(times) > 1:    # propagate between the 50 Hz truth samples
                        q = quat_normalize(quat_multiply(q, (1.0, 0.5 * gyro[0] * dt, 0.5 * gyro[1] * dt,
                                                             0.5 * gyro[2] * dt)))
                        pos = [p + v * dt for p, v in zip(pos, vel)]
                    meas = Measurement(t_s=m.time_usec * 1e-6, euler_rad=quat_to_euler(q), gyro_frd_rad_s=gyro,
                                       pos_ned_m=tuple(pos), vel_ned_m_s=tuple(vel), quat=q)
                    ts = m.time_usec * 1e-6
                    if pause and pause[0] == "flight" and ts >= pause[1] and not paused:
                        paused = True
                        await asyncio.sleep(pause[2])
                    armed = ts >= 0.2               # disarmed first: motors must stay off
                    # climb to 1.5 m, then 1 m north and 1 m west: needs working attitude control
                    side = 0.0 if ts < 2.5 else 1.0
                    ref = TrajectoryPoint(t_s=ts, pos_ned_m=(side, -side, -min(1.5, 0.75 * max(0.0, ts - 0.2))))
                    if armed:
                        sp = inner.position.update(meas, ref)
                        u = inner.motor_commands(sp, meas, landed=pos[2] > -0.05 and ts < 0.5)
                    else:
                        u = (0.7, 0.7, 0.7, 0.7)  # ignored while not armed
                    mode = (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0) | M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                    px4.send(px4.mav.hil_actuator_controls_encode(m.time_usec, list(u) + [0.0] * 12, mode, 1))
            finally:
                await px4.close()
            await br.wait_exit(30.0)
        return br.summary, times, first_acc

    summary, times, first_acc = asyncio.run(asyncio.wait_for(main(), 120.0))
    assert summary["steps"] == 1500 and summary["bad_actuator_msgs"] == 0
    assert times[0] == 4000 and all(b - a == 4000 for a, b in zip(times, times[1:]))
    assert first_acc[2] == pytest.approx(-9.80665, abs=0.05) and abs(first_acc[0]) < 0.05   # at rest: -g in FRD
    log = FlightLog.load(truth)
    t, z = log["t"], log["pos"][:, 2]
    assert np.all(z[t < 0.2] == 0.0)                                    # disarmed: on the ground
    assert z[-1] == pytest.approx(-1.5, abs=0.15)                       # climbed and holds 1.5 m
    n, e = log["pos"][-1, 0], log["pos"][-1, 1]
    assert n == pytest.approx(1.0, abs=0.2) and e == pytest.approx(-1.0, abs=0.2)   # moved as told
    assert np.max(np.abs(log["euler"][:, :2])) < math.radians(30)       # never near a flip
    if pause:   # the free-run happened, and the answers to its HIL_SENSORs did not step
        assert summary["lockstep_stale_not_stepped"] > 0
    if pause and pause[0] == "flight":
        assert summary["stall_steps"] > 0 and summary["stall_t_s"][0] == pytest.approx(pause[1], abs=0.05)


def test_hil_accelerometer_keeps_the_touchdown_in_its_delta_velocity(tmp_path):
    """A drop from 1 m with the motors off: the HIL accelerometer (the step's mean specific
    force) integrates to the true velocity change through the inelastic touchdown, so an
    estimator integrating it (PX4's EKF) stops when the vehicle stops; no sample beyond the
    touchdown cap; samples never repeat exactly (PX4 fails sensors that do)."""
    from sim_bridge.bridge.hil import TOUCHDOWN_ACCEL_MAX_M_S2, HilSimulator
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulation import SimulatedVehicle

    sc_path = tmp_path / "drop.yaml"
    sc_path.write_text("name: drop\nseed: 3\ntrajectory: {kind: hover, position_ned_m: [0, 0, -1], duration_s: 5}\n"
                       "initial: {pos_ned_m: [0, 0, -1]}\n")
    sc = load_scenario(sc_path)
    hil = HilSimulator(SimulatedVehicle(sc, load_vehicle(sc.vehicle)), 4000, sensor_noise=True, seed=sc.seed)
    g = 9.80665
    vz_imu, touched, accel_z = 0.0, None, []
    for k in range(500):                                   # 2 s: falls ~0.45 s, then rests
        hil.step()
        sensor = [m for m in hil.messages() if m.get_type() == "HIL_SENSOR"][0]
        accel_z.append(sensor.zacc)
        vz_imu += (sensor.zacc + g) * 0.004                # level: body z = down
        if touched is None and hil.sim.plant.state.on_ground:
            touched = k
    assert touched is not None and 100 < touched < 130      # t = sqrt(2 h / g) = 0.45 s
    assert abs(vz_imu) < 0.05                               # the IMU saw the stop (0.05 m/s² noise)
    assert hil.sim.plant.state.vel_ned_m_s[2] == 0.0
    assert max(abs(a) for a in accel_z) <= TOUCHDOWN_ACCEL_MAX_M_S2 + 0.5
    assert len(set(accel_z[-100:])) == 100                  # at rest, no two samples equal

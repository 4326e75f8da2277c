"""Lockstep over MAVLink = the in-process runner, for the same controller and seed.

The bridge (`sim-bridge run --lockstep --start-in-offboard`, Case C: 15 % parameter variation,
8 m/s wind with Dryden gusts, sensor noise) is flown by a client that runs the controller on
what MAVLink carries (ATTITUDE, ATTITUDE_QUATERNION, HIGHRES_IMU, LOCAL_POSITION_NED at 250 Hz)
and sends its setpoint back. The in-process runner flies the same scenario with the same
controller, with the link modelled: every measurement and setpoint field rounded to float32
(MAVLink's wire type) and the time to whole microseconds (HIGHRES_IMU.time_usec). Both step
sim_bridge.simulation.SimulatedVehicle with the same seeded streams, so the trajectories are
identical to the last bit; the test asserts exact equality of the true state.
"""

from __future__ import annotations

import asyncio
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from companion.messages import ActuatorTarget, AttitudeTarget, Measurement, OutputMode, RatesTarget
from companion.vehicle import load_vehicle
from sim_bridge.bridge.harness import BridgeProcess
from companion.control.registry import make_controller
from sim_bridge.runner import FlightLog, run_closed_loop
from sim_bridge.scenario import load_scenario

DURATION_S = 3.0
# A takeoff to 2 m in Case C's disturbances (seeded wind gusts, gyro and z noise, 5 % plant
# variation): the flight moves in all axes within the few seconds a test can afford.
SCENARIO_YAML = """
name: lockstep_check
description: takeoff in gusty wind with sensor noise
seed: 7
duration_s: 10.0
parameter_variation: 0.05
wind: {mean_speed_m_s: 5.0, direction_from_deg: 45.0, gusts: true}
noise:
  gyro_variance_rad2_s2: [0.02, 0.02, 0.02]
  position_variance_m2: [0.0, 0.0, 0.02]
trajectory: {kind: hover, position_ned_m: [0.0, 0.0, -2.0], takeoff_time_s: 2.0, yaw_rad: 0.0, duration_s: 10.0}
initial: {}
"""
STREAMS = (M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, M.MAVLINK_MSG_ID_HIGHRES_IMU,
           M.MAVLINK_MSG_ID_LOCAL_POSITION_NED)


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def f32v(v):
    return tuple(f32(x) for x in v)


def wire_measurement(m: Measurement) -> Measurement:
    """What a client rebuilds from the four MAVLink messages (the runner's link model)."""
    return Measurement(t_s=int(round(m.t_s * 1e6)) * 1e-6, euler_rad=f32v(m.euler_rad),
                       gyro_frd_rad_s=f32v(m.gyro_frd_rad_s), pos_ned_m=f32v(m.pos_ned_m),
                       vel_ned_m_s=f32v(m.vel_ned_m_s), accel_frd_m_s2=f32v(m.accel_frd_m_s2),
                       quat=f32v(m.quat))


def wire_setpoint(sp):
    if isinstance(sp, AttitudeTarget):
        return AttitudeTarget(q=f32v(sp.q), thrust_norm=f32(sp.thrust_norm), yaw_rate_ff_rad_s=f32(sp.yaw_rate_ff_rad_s))
    if isinstance(sp, RatesTarget):
        return RatesTarget(rates_frd_rad_s=f32v(sp.rates_frd_rad_s), thrust_norm=f32(sp.thrust_norm))
    return ActuatorTarget(torque_norm=f32v(sp.torque_norm), thrust_norm=f32(sp.thrust_norm))


def encode(mav, sp):
    if isinstance(sp, AttitudeTarget):   # roll/pitch rates ignored, yaw rate = feed-forward
        return mav.set_attitude_target_encode(0, 1, 1, 1 | 2, sp.q, 0, 0, sp.yaw_rate_ff_rad_s, sp.thrust_norm)
    if isinstance(sp, RatesTarget):
        r = sp.rates_frd_rad_s
        return mav.set_attitude_target_encode(0, 1, 1, 128, (1, 0, 0, 0), r[0], r[1], r[2], sp.thrust_norm)
    t = sp.torque_norm
    return mav.set_actuator_control_target_encode(0, 0, 1, 1, [t[0], t[1], t[2], sp.thrust_norm, 0, 0, 0, 0])


async def fly_over_mavlink(mode: OutputMode, log_path, scenario_path) -> None:
    scenario = load_scenario(scenario_path)
    vehicle = load_vehicle(scenario.vehicle)
    controller = make_controller("cascaded_pid", vehicle, None, mode)
    traj = scenario.make_trajectory()
    dt = 1.0 / scenario.control_rate_hz
    n = int(round(DURATION_S * scenario.control_rate_hz))
    args = ["--lockstep", "--start-in-offboard", "--scenario", str(scenario_path), "--duration", str(DURATION_S),
            "--log", str(log_path)]
    async with BridgeProcess(args) as br:
        link = br.client
        for mid in STREAMS:
            link.send(link.mav.command_long_encode(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, 4000, 0, 0, 0, 0, 0))
        latest: dict[str, object] = {}
        acks = 0
        for k in range(n):
            t_us = k * 4000
            while not all(getattr(latest.get(name), "t", -1) == t_us for name in
                          ("ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "LOCAL_POSITION_NED")):
                m = await link.recv(10.0)
                assert m is not None, f"telemetry for t = {t_us} us never came"
                typ = m.get_type()
                if typ == "COMMAND_ACK":
                    assert m.result == M.MAV_RESULT_ACCEPTED
                    acks += 1
                elif typ in ("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"):
                    m.t = m.time_boot_ms * 1000
                    latest[typ] = m
                elif typ == "HIGHRES_IMU":
                    m.t = m.time_usec
                    latest[typ] = m
            a, q, imu, lp = (latest[x] for x in ("ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "LOCAL_POSITION_NED"))
            meas = Measurement(t_s=imu.time_usec * 1e-6, euler_rad=(a.roll, a.pitch, a.yaw),
                               gyro_frd_rad_s=(imu.xgyro, imu.ygyro, imu.zgyro), pos_ned_m=(lp.x, lp.y, lp.z),
                               vel_ned_m_s=(lp.vx, lp.vy, lp.vz), accel_frd_m_s2=(imu.xacc, imu.yacc, imu.zacc),
                               quat=(q.q1, q.q2, q.q3, q.q4))
            if k == 0:
                controller.reset(meas)
            out = controller.update(meas, traj.sample(k * dt))
            link.send(encode(link.mav, out.setpoint))
        assert acks == len(STREAMS)
        assert await br.wait_exit(30.0) == 0
    s = br.summary
    assert s["counters"]["setpoints_accepted"] == n and s["counters"]["setpoints_rejected"] == 0
    assert s["mode"] == "OFFBOARD" and s["armed"] is True


@pytest.mark.parametrize("mode", [OutputMode.ATTITUDE, OutputMode.RATES, OutputMode.ACTUATORS])
def test_lockstep_over_mavlink_equals_in_process_runner(mode, tmp_path):
    path = tmp_path / "truth.npz"
    scenario_path = tmp_path / "lockstep_check.yaml"
    scenario_path.write_text(SCENARIO_YAML)
    asyncio.run(asyncio.wait_for(fly_over_mavlink(mode, path, scenario_path), 120.0))
    bridge = FlightLog.load(path)

    scenario = load_scenario(scenario_path).with_duration(DURATION_S)
    vehicle = load_vehicle(scenario.vehicle)
    ref = run_closed_loop(scenario, make_controller("cascaded_pid", vehicle, None, mode), vehicle,
                          measurement_transform=wire_measurement, setpoint_transform=wire_setpoint)
    n = len(ref)
    assert len(bridge) == n == int(DURATION_S * 250)
    # the flight did something: took off, and the gusts moved it sideways
    assert np.ptp(ref["pos"][:, 2]) > 0.5 and np.ptp(ref["pos"][:, 0]) > 0.01 and np.ptp(ref["wind"][:, 0]) > 0.1
    for key in ("t", "pos", "vel", "euler", "rates", "rotor_speeds", "on_ground", "motor_cmd", "wrench", "wind",
                "sp_thrust", "px4_rates_sp", "px4_torque"):
        a, b = bridge[key][:n], ref[key]
        assert np.array_equal(a, b, equal_nan=True), \
            f"{key}: max |bridge - runner| = {np.nanmax(np.abs(a - b))}"
    # the bridge logs the measurement it sent, the runner the one its controller got: float32 apart
    for key in ("meas_pos", "meas_vel", "meas_euler", "meas_gyro"):
        assert np.array_equal(bridge[key][:n].astype(np.float32).astype(float), ref[key]), key

"""An independent client: MAVSDK (its native C++ core through the `mavsdk` ctypes binding)
flies the bridge as a PX4 user would — discover, telemetry, arm, take off, offboard attitude
and attitude-rate control, parameters, land, auto-disarm.

The bridge runs in real time at --speed 2 (MAVSDK has wall-clock timeouts, so no lockstep);
rates are measured against the vehicle clock (ATTITUDE timestamps), never against the wall
clock, and every wait is for an event, with a generous timeout.
"""

from __future__ import annotations

import json
import math
import os
import select
import signal
import subprocess
import sys
import threading
import time

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import Autopilot, ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action.action import Action  # noqa: E402
from mavsdk.plugins.offboard.offboard import Attitude, AttitudeRate, Offboard  # noqa: E402
from mavsdk.plugins.param.param import Param  # noqa: E402
from mavsdk.plugins.telemetry.telemetry import FlightMode, Telemetry  # noqa: E402

from sim_bridge.bridge.harness import REPO  # noqa: E402
from sim_bridge.processes import free_udp_port  # noqa: E402

SPEED = 2.0
HOVER = 0.3106


class Bridge:
    def __init__(self, port):
        env = dict(os.environ, PYTHONPATH=str(REPO))
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim_bridge.cli", "run", "--link", f"udpout://127.0.0.1:{port}",
             "--speed", str(SPEED), "--scenario", "hover"],
            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        r, _, _ = select.select([self.proc.stdout], [], [], 20.0)
        assert r, "bridge not ready"
        self.ready = json.loads(self.proc.stdout.readline())

    def stop(self) -> dict | None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
        try:
            out, err = self.proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            os.kill(self.proc.pid, signal.SIGKILL)
            out, err = self.proc.communicate()
        for line in out.splitlines():
            if '"summary"' in line:
                return json.loads(line)
        return None


class Watch:
    """Latest telemetry from MAVSDK callbacks plus counts, with 'wait until' helpers."""

    def __init__(self, tel: Telemetry):
        self.cv = threading.Condition()
        self.n = {"attitude": 0, "position": 0, "battery": 0, "mode": 0, "health": 0}
        self.attitude = self.position = self.battery = self.health = self.rates = None
        self.mode = None
        self.armed = None
        self.in_air = None
        self.t_us = 0
        self.marks: dict[str, tuple[int, int]] = {}
        tel.subscribe_attitude_euler(lambda a, _: self._on("attitude", a))
        tel.subscribe_position(lambda p, _: self._on("position", p))
        tel.subscribe_battery(lambda b, _: self._on("battery", b))
        tel.subscribe_flight_mode(lambda m, _: self._on("mode", m))
        tel.subscribe_health(lambda h, _: self._on("health", h))
        tel.subscribe_attitude_angular_velocity_body(lambda r, _: self._on("rates", r))
        tel.subscribe_armed(lambda a, _: self._on("armed", a))
        tel.subscribe_in_air(lambda a, _: self._on("in_air", a))

    def _on(self, key, value):
        with self.cv:
            if key == "attitude":
                self.t_us = value.timestamp_us
            if key in self.n:
                self.n[key] += 1
            setattr(self, key, value)
            self.cv.notify_all()

    def wait(self, pred, timeout_s=30.0, what="condition"):
        deadline = time.monotonic() + timeout_s
        with self.cv:
            while not pred(self):
                left = deadline - time.monotonic()
                assert left > 0, f"timed out waiting for {what}"
                self.cv.wait(left)

    def snapshot(self):
        with self.cv:
            return self.t_us, dict(self.n)


def test_mavsdk_flies_the_bridge_as_px4():
    port = free_udp_port()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
    bridge = Bridge(port)
    summary = None
    try:
        system = sdk.first_autopilot(20.0)
        assert system is not None, "MAVSDK did not discover the bridge"
        assert system.autopilot_type() == Autopilot.PX4
        tel, action, offboard, param = Telemetry(system), Action(system), Offboard(system), Param(system)
        w = Watch(tel)

        # Rates at PX4's Onboard defaults, measured on the vehicle clock over >= 4 s
        w.wait(lambda s: s.n["attitude"] >= 5, what="attitude")
        t0, n0 = w.snapshot()
        w.wait(lambda s: s.t_us - t0 >= 4.2e6 and s.n["battery"] - n0["battery"] >= 2, timeout_s=40,
               what="4 s of telemetry")
        t1, n1 = w.snapshot()
        span = (t1 - t0) * 1e-6
        rate = {k: (n1[k] - n0[k]) / span for k in n1}
        assert rate["attitude"] == pytest.approx(100, rel=0.1)      # ATTITUDE 100 Hz
        assert rate["position"] == pytest.approx(50, rel=0.15)      # GLOBAL_POSITION_INT 50 Hz
        assert rate["battery"] >= 0.4        # BATTERY_STATUS 0.5 Hz (MAVSDK also updates it from SYS_STATUS)
        assert rate["health"] >= 0.8 and rate["mode"] >= 0.8         # SYS_STATUS 5 Hz, HEARTBEAT 1 Hz
        assert w.mode == FlightMode.HOLD
        h = w.health
        assert h.is_gyrometer_calibration_ok and h.is_accelerometer_calibration_ok
        assert h.is_local_position_ok and h.is_global_position_ok and h.is_home_position_ok and h.is_armable
        assert w.battery.remaining_percent == pytest.approx(100, abs=1)
        assert w.battery.voltage_v == pytest.approx(16.2, abs=0.2)   # 4S at 4.05 V
        assert w.position.latitude_deg == pytest.approx(47.397742, abs=1e-5)

        # Parameters
        assert param.get_param_float("COM_OF_LOSS_T") == pytest.approx(1.0)
        assert param.get_param_int("COM_OBL_RC_ACT") == 0
        param.set_param_int("COM_OBL_RC_ACT", 5)
        assert param.get_param_int("COM_OBL_RC_ACT") == 5
        param.set_param_float("MPC_LAND_SPEED", 1.0)
        assert param.get_param_float("MPC_LAND_SPEED") == pytest.approx(1.0)

        # Arm and take off (MAVSDK sets MIS_TAKEOFF_ALT)
        action.set_takeoff_altitude(3.0)
        assert param.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(3.0)
        action.arm()
        w.wait(lambda s: s.armed is True, what="armed")
        action.takeoff()
        w.wait(lambda s: s.mode == FlightMode.TAKEOFF, what="TAKEOFF mode")
        w.wait(lambda s: s.mode == FlightMode.HOLD and s.position.relative_altitude_m > 2.7, timeout_s=40,
               what="takeoff to 3 m then HOLD")
        w.wait(lambda s: s.in_air is True, what="in air")

        # Offboard attitude: 8 deg of roll at hover thrust
        offboard.set_attitude(Attitude(8.0, 0.0, 0.0, HOVER))
        offboard.start()
        w.wait(lambda s: s.mode == FlightMode.OFFBOARD, what="OFFBOARD")
        t_start = w.t_us
        w.wait(lambda s: s.t_us - t_start > 1.0e6, what="1 s in offboard attitude")
        assert w.attitude.roll_deg == pytest.approx(8.0, abs=1.5)
        assert abs(w.attitude.pitch_deg) < 1.5

        # Offboard body rates: 30 deg/s of yaw, level
        yaw0 = w.attitude.yaw_deg
        offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 30.0, HOVER))
        t_start = w.t_us
        w.wait(lambda s: s.t_us - t_start > 1.5e6, what="1.5 s in offboard rates")
        assert w.rates.yaw_rad_s == pytest.approx(math.radians(30.0), abs=0.1)
        dyaw = (w.attitude.yaw_deg - yaw0 + 180.0) % 360.0 - 180.0
        assert 25.0 < dyaw < 60.0
        offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, HOVER))
        offboard.stop()
        w.wait(lambda s: s.mode == FlightMode.HOLD, what="HOLD after offboard stop")

        # Land, auto-disarm after COM_DISARM_LAND
        action.land()
        w.wait(lambda s: s.mode == FlightMode.LAND, what="LAND")
        w.wait(lambda s: s.position.relative_altitude_m < 0.1, timeout_s=40, what="touchdown")
        w.wait(lambda s: s.in_air is False, what="landed state")
        w.wait(lambda s: s.armed is False, what="auto-disarm after landing (COM_DISARM_LAND)")
    finally:
        summary = bridge.stop()
        sdk.destroy()
    assert summary is not None and summary["tick_errors"] == 0
    assert summary["counters"]["setpoints_accepted"] > 10
    lat = summary["tick_lateness_ms"]
    print("bridge tick lateness (ms):", lat, "achieved speed:", summary["achieved_speed"])


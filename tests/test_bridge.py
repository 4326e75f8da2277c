"""The HIL bridge over MAVLink, driven with pymavlink frames through companion.link.

Every bridge is a `sim-bridge run --lockstep` child process on free 127.0.0.1 ports: simulated
time moves only when the test says so (a HEARTBEAT = one control period when no setpoint is
streaming, a setpoint = one period), so counts and times are exact, whatever the load.
A PING round trip is the barrier: the bridge handles messages in order, so its reply proves
everything sent before it has been processed.
"""

from __future__ import annotations

import asyncio
import math
import socket
import struct
import time

import pytest
from pymavlink.dialects.v20 import common as M

from companion.frames import euler_to_quat
from sim_bridge.bridge.harness import BridgeProcess
from sim_bridge.bridge.modes import custom_mode

SYS, COMP = 1, 1
LOITER, OFFBOARD, POSCTL, LAND, TAKEOFF, RTL = (custom_mode(n) for n in (
    "AUTO_LOITER", "OFFBOARD", "POSCTL", "AUTO_LAND", "AUTO_TAKEOFF", "AUTO_RTL"))
HOVER = 0.3106   # the F450's hover thrust (MPC_THR_HOVER default of the bridge)


def run(coro, timeout_s=60.0):
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


class Client:
    """A lockstep test client on a BridgeProcess."""

    def __init__(self, br: BridgeProcess):
        self.br = br
        self.link = br.client
        self.seq = 0
        self.t_ms = 0          # latest ATTITUDE time_boot_ms seen
        self.mode = None
        self.base_mode = None
        self.texts: list[str] = []
        self.log: list = []    # every message seen, in order

    def _see(self, m) -> None:
        self.log.append(m)
        t = m.get_type()
        if t == "ATTITUDE":
            self.t_ms = m.time_boot_ms
        elif t == "HEARTBEAT" and m.get_srcSystem() == SYS:
            self.mode, self.base_mode = m.custom_mode, m.base_mode
        elif t == "STATUSTEXT":
            self.texts.append(m.text)

    async def sync(self) -> list:
        """Barrier: everything sent so far has been handled; returns what arrived meanwhile."""
        self.seq += 1
        seq = self.seq
        self.link.send(self.link.mav.ping_encode(seq, seq, 0, 0))
        got = []
        while True:
            m = await self.link.recv(10.0)
            assert m is not None, "bridge stopped answering"
            if m.get_type() == "PING" and m.seq == seq:
                return got
            self._see(m)
            got.append(m)

    async def ticks(self, n: int) -> list:
        """Advance n control periods with heartbeats (no setpoint stream)."""
        got = []
        for i in range(n):
            self.link.send(self.link.mav.heartbeat_encode(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, 4))
            if i % 25 == 24:
                got += await self.sync()
        return got + await self.sync()

    async def command(self, cmd, *params) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.link.send(self.link.mav.command_long_encode(SYS, COMP, cmd, 0, *p))
        while True:
            m = await self.link.recv(10.0)
            assert m is not None, f"no COMMAND_ACK for {cmd}"
            self._see(m)
            if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                return m.result

    async def set_interval(self, msg_id: int, interval_us: float) -> int:
        return await self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)

    def attitude_sp(self, roll=0.0, pitch=0.0, yaw=0.0, thrust=HOVER):
        q = euler_to_quat(roll, pitch, yaw)
        self.link.send(self.link.mav.set_attitude_target_encode(0, SYS, COMP, 7, q, 0, 0, 0, thrust))

    async def stream(self, n: int, every: int = 1, **kw) -> list:
        """n control periods with an attitude setpoint every ``every`` periods (heartbeats between)."""
        got = []
        for i in range(n):
            if i % every == 0:
                self.attitude_sp(**kw)
            else:
                self.link.send(self.link.mav.heartbeat_encode(18, 8, 0, 0, 4))
            if i % 25 == 24:
                got += await self.sync()
        return got + await self.sync()


def count(msgs, name):
    return sum(1 for m in msgs if m.get_type() == name)


# -------------------------------------------------------------------------------------------
def test_identity_and_autopilot_version():
    async def main():
        async with BridgeProcess(["--lockstep"]) as br:
            c = Client(br)
            hb = await c.link.recv_match("HEARTBEAT", 10)
            assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4)
            assert hb.base_mode == M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert hb.custom_mode == LOITER == (4 << 16 | 3 << 24)      # landed, disarmed: AUTO/LOITER
            assert hb.system_status == M.MAV_STATE_STANDBY
            assert (hb.get_srcSystem(), hb.get_srcComponent()) == (SYS, COMP)
            assert await c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
            av = await c.link.recv_match("AUTOPILOT_VERSION", 5)
            for cap in (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2, M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT,
                        M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET, M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT):
                assert av.capabilities & cap
            assert av.flight_sw_version >> 16 == (1 << 8 | 15)          # 1.15
            assert bytes(av.flight_custom_version) == b"simbrdg1"
            assert await c.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == M.MAV_RESULT_ACCEPTED
            # TIMESYNC request answered with the vehicle clock (ns), echoing ts1
            c.link.send(c.link.mav.timesync_encode(0, 123456789))
            ts = await c.link.recv_match("TIMESYNC", 5, condition=lambda m: m.ts1 == 123456789)
            assert ts.tc1 == 0 or ts.tc1 > 0
            assert await c.command(31999) == M.MAV_RESULT_UNSUPPORTED
            # a ground station's mission download gets an empty plan, not a timeout
            c.link.send(c.link.mav.mission_request_list_encode(SYS, COMP, 0))
            mc = await c.link.recv_match("MISSION_COUNT", 5)
            assert mc.count == 0 and mc.target_system == 255
    run(main())


def test_lockstep_steps_once_per_answered_instant():
    """A setpoint stamped with an instant before the latest one (a late or repeated answer)
    is taken as the command but adds no step; stamped with the latest instant, or 0, it steps."""
    async def main():
        async with BridgeProcess(["--lockstep"]) as br:
            c = Client(br)
            await c.sync()
            assert await c.set_interval(M.MAVLINK_MSG_ID_ATTITUDE, 4000) == M.MAV_RESULT_ACCEPTED
            await c.ticks(10)                 # every instant's ATTITUDE: t_ms is the latest
            t0 = c.t_ms
            assert t0 > 0

            def sp(stamp_ms):
                q = euler_to_quat(0.0, 0.0, 0.0)
                c.link.send(c.link.mav.set_attitude_target_encode(stamp_ms, SYS, COMP, 7, q, 0, 0, 0, HOVER))

            def latest_attitude(got):
                return max(m.time_boot_ms for m in got if m.get_type() == "ATTITUDE")

            sp(t0 - 4)                        # late: no step
            sp(t0 - 8)
            got = await c.sync()
            assert not [m for m in got if m.get_type() == "ATTITUDE"]
            sp(c.t_ms)                        # answers the latest instant: one step
            got = await c.sync()
            t1 = latest_attitude(got)
            assert t1 == t0 + 4
            sp(t0)                            # the same answer again: no step
            got = await c.sync()
            assert not [m for m in got if m.get_type() == "ATTITUDE"]
            sp(0)                             # unstamped: steps
            got = await c.sync()
            assert latest_attitude(got) == t1 + 4
    run(main())


def test_default_rates_and_message_intervals():
    async def main():
        async with BridgeProcess(["--lockstep"]) as br:
            c = Client(br)
            await c.sync()
            wall0 = time.monotonic()
            got = await c.ticks(250)                       # 1 s of simulated time
            wall_s = time.monotonic() - wall0
            assert count(got, "ATTITUDE") == 100           # PX4 Onboard profile
            assert count(got, "HIGHRES_IMU") == 50
            assert count(got, "ATTITUDE_QUATERNION") == 50
            assert count(got, "LOCAL_POSITION_NED") == 30
            assert count(got, "ODOMETRY") == 30
            assert count(got, "GLOBAL_POSITION_INT") == 50
            assert count(got, "EXTENDED_SYS_STATE") == 5 and count(got, "SYS_STATUS") == 5
            # one on the vehicle clock; plus the keepalive's, at most one per wall second in which
            # simulated time gave none (server.py: a client ticking slowly; seen at nice 10 in CI)
            assert 1 <= count(got, "HEARTBEAT") <= 1 + int(wall_s), (count(got, "HEARTBEAT"), wall_s)
            # times come from one vehicle clock, 4 ms per period
            imu = [m.time_usec for m in got if m.get_type() == "HIGHRES_IMU"]
            assert all(b - a == 20000 for a, b in zip(imu, imu[1:]))
            assert await c.set_interval(M.MAVLINK_MSG_ID_ATTITUDE, 4000) == M.MAV_RESULT_ACCEPTED
            assert await c.set_interval(M.MAVLINK_MSG_ID_HIGHRES_IMU, 4000) == M.MAV_RESULT_ACCEPTED
            got = await c.ticks(250)
            assert count(got, "ATTITUDE") == 250 and count(got, "HIGHRES_IMU") == 250
            assert await c.set_interval(M.MAVLINK_MSG_ID_ATTITUDE, -1) == M.MAV_RESULT_ACCEPTED
            assert await c.set_interval(M.MAVLINK_MSG_ID_BATTERY_STATUS, 100000) == M.MAV_RESULT_ACCEPTED
            got = await c.ticks(250)
            assert count(got, "ATTITUDE") == 0 and count(got, "BATTERY_STATUS") == 10
            assert await c.set_interval(M.MAVLINK_MSG_ID_ATTITUDE, 0) == M.MAV_RESULT_ACCEPTED   # default
            got = await c.ticks(250)
            assert count(got, "ATTITUDE") == 100
            assert await c.set_interval(9999, 1000) == M.MAV_RESULT_DENIED
            # REQUEST_MESSAGE sends one now
            assert await c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION) == M.MAV_RESULT_ACCEPTED
            hp = await c.link.recv_match("HOME_POSITION", 5)
            assert hp.latitude == 473977420 and hp.altitude == 488000
    run(main())


def test_offboard_entry_rules_as_px4_v115():
    async def main():
        async with BridgeProcess(["--lockstep"]) as br:
            c = Client(br)
            await c.ticks(5)
            # disarmed on the ground, no stream: OFFBOARD accepted, heartbeat shows it
            assert await c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0) == \
                M.MAV_RESULT_ACCEPTED
            assert await c.set_interval(M.MAVLINK_MSG_ID_HEARTBEAT, 4000) == M.MAV_RESULT_ACCEPTED
            await c.ticks(2)
            assert c.mode == OFFBOARD == 393216
            # arming in OFFBOARD without a stream: TEMPORARILY_REJECTED, with the reason
            assert await c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_TEMPORARILY_REJECTED
            await c.sync()
            assert any("Arming denied" in t and "offboard" in t for t in c.texts)
            # a 50 Hz SET_ATTITUDE_TARGET stream for 1.5 s: mode switch and arming accepted
            await c.stream(375, every=5, thrust=0.0)
            assert await c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0) == \
                M.MAV_RESULT_ACCEPTED
            assert await c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
            await c.ticks(1)
            assert c.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and c.mode == OFFBOARD
            # the stream ends; an armed switch back into OFFBOARD after COM_OF_LOSS_T is refused
            assert await c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3) == \
                M.MAV_RESULT_ACCEPTED
            await c.ticks(260)
            assert await c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0) == \
                M.MAV_RESULT_TEMPORARILY_REJECTED
            # disarm on the ground: accepted; unknown mode: denied
            assert await c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_ACCEPTED
            assert await c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 42, 0) == \
                M.MAV_RESULT_DENIED
    run(main())


def test_arming_denied_low_battery_and_disarm_in_air_refused():
    async def main():
        async with BridgeProcess(["--lockstep", "--battery-pct", "10"]) as br:
            c = Client(br)
            await c.ticks(2)
            assert await c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_TEMPORARILY_REJECTED
            await c.sync()
            assert any("Arming denied: low battery" in t for t in c.texts)
            # SYS_STATUS says why (pre-arm check and battery health bits off)
            got = await c.ticks(60)
            ss = [m for m in got if m.get_type() == "SYS_STATUS"][-1]
            assert not ss.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
            assert ss.battery_remaining == 10
            # force arm (21196) skips the checks, as PX4
            assert await c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196) == M.MAV_RESULT_ACCEPTED
            assert await c.command(M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == M.MAV_RESULT_ACCEPTED
            await c.ticks(1250)                   # in the air 5 s after arming (spool-up, ramp)
            assert await c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_TEMPORARILY_REJECTED
            await c.sync()
            assert "Disarming denied: not landed" in c.texts
    run(main())


async def _climb_in_offboard(c: Client, periods: int = 500):
    """Stream, switch to OFFBOARD, arm, climb with attitude setpoints for ``periods``."""
    assert await c.set_interval(M.MAVLINK_MSG_ID_ATTITUDE, 4000) == M.MAV_RESULT_ACCEPTED
    assert await c.set_interval(M.MAVLINK_MSG_ID_HEARTBEAT, 4000) == M.MAV_RESULT_ACCEPTED
    await c.stream(50, thrust=0.0)
    assert await c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0) == M.MAV_RESULT_ACCEPTED
    assert await c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    await c.stream(periods, thrust=HOVER * 1.15)
    got = await c.stream(100, thrust=HOVER)
    lp = [m for m in got if m.get_type() == "LOCAL_POSITION_NED"][-1]
    assert lp.z < -1.0, f"did not climb: z = {lp.z}"


async def _loss_time(c: Client, expect_mode: int) -> float:
    """Stop the setpoints, keep time going with heartbeats; seconds until the mode changes."""
    t_last = c.t_ms
    assert c.mode == OFFBOARD
    for _ in range(40):
        for m in await c.ticks(25):
            if m.get_type() == "HEARTBEAT" and m.custom_mode != OFFBOARD:
                assert m.custom_mode == expect_mode
                return (c.t_ms - t_last) / 1000.0
    raise AssertionError("never left OFFBOARD")


def test_offboard_loss_failsafe_in_lockstep():
    async def main():
        async with BridgeProcess(["--lockstep"]) as br:
            c = Client(br)
            await _climb_in_offboard(c)
            dt = await _loss_time(c, POSCTL)                    # COM_OBL_RC_ACT 0: Position
            assert abs(dt - 1.0) <= 0.05, dt
            assert any("Failsafe" in t and "offboard" in t for t in c.texts)
            # Land as the action, 0.5 s timeout; re-entering OFFBOARD needs a new mode command
            for name, value, ptype in (("COM_OF_LOSS_T", 0.5, M.MAV_PARAM_TYPE_REAL32),
                                       ("COM_OBL_RC_ACT", 4, M.MAV_PARAM_TYPE_INT32)):
                wire = struct.unpack("<f", struct.pack("<i", value))[0] if ptype == M.MAV_PARAM_TYPE_INT32 else value
                c.link.send(c.link.mav.param_set_encode(SYS, COMP, name.encode(), wire, ptype))
                pv = await c.link.recv_match("PARAM_VALUE", 5, condition=lambda m, n=name: m.param_id == n)
                assert pv.param_type == ptype
            await c.stream(25)
            assert c.mode == POSCTL
            assert await c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0) == \
                M.MAV_RESULT_ACCEPTED
            await c.stream(25)
            dt = await _loss_time(c, LAND)
            assert abs(dt - 0.5) <= 0.05, dt
    run(main())


def test_params_protocol():
    async def main():
        async with BridgeProcess(["--lockstep"]) as br:
            c = Client(br)
            link = c.link
            link.send(link.mav.param_request_list_encode(SYS, COMP))
            got = {}
            count_ = None
            while count_ is None or len(got) < count_:
                m = await link.recv_match("PARAM_VALUE", 5)
                assert m is not None, f"list stopped at {len(got)} of {count_}"
                count_ = m.param_count
                got[m.param_index] = m
            names = [got[i].param_id for i in range(count_)]
            assert len(set(names)) == count_ and "COM_OF_LOSS_T" in names and "SIH_MASS" in names
            # by index
            link.send(link.mav.param_request_read_encode(SYS, COMP, b"", 3))
            m = await link.recv_match("PARAM_VALUE", 5)
            assert m.param_index == 3 and m.param_id == names[3]
            # unknown name: no answer (the next answer is for the known one sent after it)
            link.send(link.mav.param_request_read_encode(SYS, COMP, b"NO_SUCH_PARAM", -1))
            link.send(link.mav.param_request_read_encode(SYS, COMP, b"COM_OBL_RC_ACT", -1))
            m = await link.recv_match("PARAM_VALUE", 5)
            assert m.param_id == "COM_OBL_RC_ACT" and m.param_type == M.MAV_PARAM_TYPE_INT32
            assert struct.unpack("<i", struct.pack("<f", m.param_value))[0] == 0   # PX4 bytewise INT32
            # set: answered with the stored value (float32)
            link.send(link.mav.param_set_encode(SYS, COMP, b"COM_OF_LOSS_T", 2.3, M.MAV_PARAM_TYPE_REAL32))
            m = await link.recv_match("PARAM_VALUE", 5)
            assert m.param_id == "COM_OF_LOSS_T" and m.param_value == pytest.approx(2.3, abs=1e-6)
            # wrong type: dropped as PX4 v1.15 does (no PARAM_VALUE), with a STATUSTEXT
            link.send(link.mav.param_set_encode(SYS, COMP, b"COM_OF_LOSS_T", 1.0, M.MAV_PARAM_TYPE_INT32))
            got = await c.sync()
            assert count(got, "PARAM_VALUE") == 0 and any("COM_OF_LOSS_T is REAL32" in t for t in c.texts)
            # refused: out of range, read-only → unchanged value and a STATUSTEXT
            for pid, val, ptype, stored in ((b"COM_OF_LOSS_T", 100.0, M.MAV_PARAM_TYPE_REAL32, 2.3),
                                            (b"COM_OF_LOSS_T", math.nan, M.MAV_PARAM_TYPE_REAL32, 2.3),
                                            (b"SIH_MASS", 3.0, M.MAV_PARAM_TYPE_REAL32, 1.4)):
                link.send(link.mav.param_set_encode(SYS, COMP, pid, val, ptype))
                m = await link.recv_match("PARAM_VALUE", 5)
                assert m.param_id == pid.decode() and m.param_value == pytest.approx(stored, abs=1e-6)
            # unknown name on SET: no PARAM_VALUE, a STATUSTEXT
            link.send(link.mav.param_set_encode(SYS, COMP, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32))
            got = await c.sync()
            assert count(got, "PARAM_VALUE") == 0 and any("unknown param: NO_SUCH_PARAM" in t for t in c.texts)
        assert br.summary["counters"]["params_refused"] == 5
    run(main())


def test_params_persist_across_restart_and_qgc_files(tmp_path):
    pfile = tmp_path / "bridge.params"

    async def read(c, name):
        c.link.send(c.link.mav.param_request_read_encode(SYS, COMP, name.encode(), -1))
        return await c.link.recv_match("PARAM_VALUE", 5, condition=lambda m: m.param_id == name)

    async def main():
        async with BridgeProcess(["--lockstep", "--params", str(pfile)]) as br:
            c = Client(br)
            c.link.send(c.link.mav.param_set_encode(SYS, COMP, b"MPC_XY_CRUISE", 7.5, M.MAV_PARAM_TYPE_REAL32))
            assert (await read(c, "MPC_XY_CRUISE")).param_value == 7.5
        assert "MPC_XY_CRUISE\t7.5\t9" in pfile.read_text()
        async with BridgeProcess(["--lockstep", "--params", str(pfile),
                                  "--load-params", "firmware_params/px4_pixhawk6x_f450_offboard_telem2.params"]) as br:
            c = Client(br)
            assert (await read(c, "MPC_XY_CRUISE")).param_value == 7.5
            m = await read(c, "SER_TEL2_BAUD")
            assert struct.unpack("<i", struct.pack("<f", m.param_value))[0] == 921600
            m = await read(c, "MAV_1_CONFIG")
            assert struct.unpack("<i", struct.pack("<f", m.param_value))[0] == 102
        async with BridgeProcess(["--lockstep", "--load-params", "firmware_params/px4_pixhawk6x_f450_hitl.params"]) as br:
            c = Client(br)
            m = await read(c, "SYS_HITL")
            assert struct.unpack("<i", struct.pack("<f", m.param_value))[0] == 1
    run(main())


def test_bad_input_counted_ignored_and_never_flown():
    async def main():
        async with BridgeProcess(["--lockstep"]) as br:
            c = Client(br)
            await c.sync()
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            dest = c.link.peer          # the bridge's address
            enc = M.MAVLink(None, srcSystem=255, srcComponent=190)
            good = enc.command_long_encode(SYS, COMP, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc)
            bad = bytearray(good)
            bad[-2] ^= 0x5A
            sock.sendto(bytes(bad), dest)                                          # bad CRC: not armed
            sock.sendto(b"\x00garbage\x01" * 10, dest)                       # garbage
            sock.sendto(bytes([0xFD, 3, 0, 0, 7, 255, 190, 0x11, 0x22, 0x33, 1, 2, 3, 0, 0]), dest)  # unknown id
            sock.sendto(bytes([0xFD, 40, 0, 0]), dest)                             # truncated
            # for another system: must not arm it
            sock.sendto(enc.command_long_encode(42, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc), dest)
            # ... nor for another component of ours
            sock.sendto(enc.command_long_encode(SYS, 99, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc), dest)
            sock.close()
            # setpoints out of range / non-finite / unusable type_mask: rejected, no time advance
            mav = c.link.mav
            for sp in (mav.set_attitude_target_encode(0, SYS, COMP, 7, (1, 0, 0, 0), 0, 0, 0, math.nan),
                       mav.set_attitude_target_encode(0, SYS, COMP, 7, (1, 0, 0, 0), 0, 0, 0, 1.5),
                       mav.set_attitude_target_encode(0, SYS, COMP, 7, (0.1, 0, 0, 0), 0, 0, 0, 0.3),
                       mav.set_attitude_target_encode(0, SYS, COMP, 128, (1, 0, 0, 0), math.inf, 0, 0, 0.3),
                       mav.set_attitude_target_encode(0, SYS, COMP, 128, (1, 0, 0, 0), 50.0, 0, 0, 0.3),
                       mav.set_attitude_target_encode(0, SYS, COMP, 128 | 1 | 2, (1, 0, 0, 0), 0, 0, 0, 0.3),
                       mav.set_actuator_control_target_encode(0, 0, SYS, COMP, [0, 0, 2.0, 0.5, 0, 0, 0, 0]),
                       mav.set_actuator_control_target_encode(0, 1, SYS, COMP, [0, 0, 0, 0.5, 0, 0, 0, 0]),
                       mav.set_position_target_local_ned_encode(0, SYS, COMP, 1, 0xFF8, math.nan, 0, -2, 0, 0, 0,
                                                                0, 0, 0, 0, 0)):
                c.link.send(sp)
            t_before = c.t_ms
            await c.sync()
            got = await c.ticks(50)
            assert c.t_ms - t_before <= 200 + 4
            hb = [m for m in got if m.get_type() == "HEARTBEAT"] or [None]
            assert c.base_mode is None or not c.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
            # still answering commands normally
            assert await c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == \
                M.MAV_RESULT_ACCEPTED
        s = br.summary
        link = s["links"][0]
        assert link["rx_bad_crc"] == 1 and link["rx_unknown_msgid"] == 1 and link["rx_parse_errors"] >= 2
        assert link["rx_dropped_other_target"] == 1
        assert s["counters"]["commands_other_component"] == 1
        assert s["counters"]["setpoints_rejected"] == 9 and s["counters"]["setpoints_accepted"] == 0
        assert s["armed"] is False and s["tick_errors"] == 0
    run(main())


def test_takeoff_position_setpoint_rtl_land_autodisarm():
    async def main():
        async with BridgeProcess(["--lockstep"]) as br:
            c = Client(br)
            mav = c.link.mav
            for name, v in (("RTL_RETURN_ALT", 6.0), ("RTL_DESCEND_ALT", 4.0), ("MIS_TAKEOFF_ALT", 3.0)):
                c.link.send(mav.param_set_encode(SYS, COMP, name.encode(), v, M.MAV_PARAM_TYPE_REAL32))
            assert await c.set_interval(M.MAVLINK_MSG_ID_HEARTBEAT, 100000) == M.MAV_RESULT_ACCEPTED
            assert await c.set_interval(M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 100000) == M.MAV_RESULT_ACCEPTED
            assert await c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
            assert await c.command(M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == M.MAV_RESULT_ACCEPTED
            # PX4's takeoff: 1 s spool-up, the thrust ramp (lift-off ~3 s after arming), a climb
            # at up to MPC_TKO_SPEED with the ramp's acceleration cap, Hold NAV_MC_ALT_RAD short
            got = await c.ticks(250)
            assert c.mode == TAKEOFF
            assert [m.landed_state for m in got if m.get_type() == "EXTENDED_SYS_STATE"][-1] == \
                M.MAV_LANDED_STATE_ON_GROUND                         # still spooling up
            got = await c.ticks(1000)
            assert c.mode == TAKEOFF
            assert [m.landed_state for m in got if m.get_type() == "EXTENDED_SYS_STATE"][-1] == \
                M.MAV_LANDED_STATE_TAKEOFF
            await c.ticks(1500)
            assert c.mode == LOITER                                  # takeoff → hold
            lp = [m for m in c.log if m.get_type() == "LOCAL_POSITION_NED"][-1]
            assert lp.z == pytest.approx(-3.0, abs=0.2)
            # offboard position setpoint (what MAVSDK/QGC users send): fly to 8 m north
            for _ in range(10):
                c.link.send(mav.set_position_target_local_ned_encode(0, SYS, COMP, M.MAV_FRAME_LOCAL_NED, 0xFF8,
                                                                     8.0, 0.0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0))
            assert await c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0) == \
                M.MAV_RESULT_ACCEPTED
            for _ in range(80):
                for _ in range(25):
                    c.link.send(mav.set_position_target_local_ned_encode(0, SYS, COMP, M.MAV_FRAME_LOCAL_NED,
                                                                         0xFF8, 8.0, 0.0, -3.0, 0, 0, 0, 0, 0, 0,
                                                                         0, 0))
                await c.sync()
            lp = [m for m in c.log if m.get_type() == "LOCAL_POSITION_NED"][-1]
            assert lp.x == pytest.approx(8.0, abs=0.3) and lp.z == pytest.approx(-3.0, abs=0.3)
            # return: climb to 6 m, fly home, descend, land, auto-disarm (COM_DISARM_LAND 2 s)
            assert await c.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
            z_min = 0.0
            for _ in range(12):
                got = await c.ticks(500)
                z_min = min([z_min] + [m.z for m in got if m.get_type() == "LOCAL_POSITION_NED"])
                if not c.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED:
                    break
            assert z_min == pytest.approx(-6.0, abs=0.4)
            assert not c.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, "not disarmed after landing"
            assert "Disarmed by landing" in c.texts
            lp = [m for m in c.log if m.get_type() == "LOCAL_POSITION_NED"][-1]
            assert math.hypot(lp.x, lp.y) < 0.5 and lp.z > -0.05
            es = [m for m in c.log if m.get_type() == "EXTENDED_SYS_STATE"][-1]
            assert es.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    run(main(), timeout_s=90)


def test_actuator_setpoints_fly_through_the_mixer():
    async def main():
        async with BridgeProcess(["--lockstep"]) as br:
            c = Client(br)
            mav = c.link.mav

            def act(thrust, roll=0.0):
                c.link.send(mav.set_actuator_control_target_encode(0, 0, SYS, COMP, [roll, 0, 0, thrust, 0, 0, 0, 0]))
            for _ in range(20):
                act(0.0)
            await c.sync()
            assert await c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0) == \
                M.MAV_RESULT_ACCEPTED
            assert await c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
            for i in range(300):
                act(HOVER * 1.3)
                if i % 25 == 0:
                    await c.sync()
            await c.sync()
            lp = [m for m in c.log if m.get_type() == "LOCAL_POSITION_NED"][-1]
            assert lp.z < -0.5 and lp.vz < -0.5                  # climbing on collective thrust alone
            for i in range(25):
                act(HOVER, roll=0.05)                              # positive roll torque → rolls right
            await c.sync()
            att = [m for m in c.log if m.get_type() == "ATTITUDE"][-1]
            assert att.rollspeed > 0.2
            srv = [m for m in c.log if m.get_type() == "SERVO_OUTPUT_RAW"][-1]
            assert srv.servo1_raw > 1000
        assert br.summary["counters"]["setpoints_flown"] >= 300
    run(main())


def test_pty_serial_link_and_tcp_link():
    from companion.link import MavlinkLink

    async def main():
        async with BridgeProcess(["--lockstep", "--link", "pty://", "--link", "tcpin://127.0.0.1:0"],
                                 client=False) as br:
            pty = br.ready["links"][0]["pty"]
            port = br.ready["links"][1]["local"][1]
            ser = await MavlinkLink.open(f"serial://{pty}:921600", source_system=255, source_component=190)
            tcp = await MavlinkLink.open(f"tcpout://127.0.0.1:{port}", source_system=254, source_component=190)
            try:
                for link in (ser, tcp):
                    for _ in range(5):                                       # lockstep: 5 periods
                        link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4))
                    m = await link.recv_match("ATTITUDE", 10, condition=lambda a: a.time_boot_ms > 0)
                    assert m is not None
                    link.send(link.mav.command_long_encode(SYS, COMP, 400, 0, 1, 0, 0, 0, 0, 0, 0))
                    ack = await link.recv_match("COMMAND_ACK", 10, condition=lambda a: a.command == 400)
                    assert ack.result == M.MAV_RESULT_ACCEPTED and ack.target_system == link.source_system
            finally:
                await ser.close()
                await tcp.close()
    run(main())


def test_signing_rejects_unsigned_commands():
    key = bytes(range(1, 33))
    from companion.link import MavlinkLink

    async def main():
        async with BridgeProcess(["--lockstep", "--signing-key", key.hex()], signing_key=key) as br:
            c = Client(br)
            assert await c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == \
                M.MAV_RESULT_ACCEPTED
            av = await c.link.recv_match("AUTOPILOT_VERSION", 5)
            assert av._signed
            # an unsigned arm from someone else: dropped and counted, never acted on
            plain = await MavlinkLink.open(f"udpout://{c.link.peer[0]}:{c.link.peer[1]}", source_system=250,
                                           source_component=190)
            plain.send(plain.mav.command_long_encode(SYS, COMP, 400, 0, 1, 21196, 0, 0, 0, 0, 0))
            await plain.close()
            await c.ticks(3)
        assert br.summary["links"][0]["rx_signature_rejected"] >= 1
        assert br.summary["armed"] is False
    run(main())


def test_gcs_link_normal_profile_and_no_clock():
    from companion.link import MavlinkLink
    from sim_bridge.processes import free_udp_port

    async def main():
        port = free_udp_port()
        gcs = await MavlinkLink.open(f"udpin://127.0.0.1:{port}", source_system=254, source_component=190)
        try:
            async with BridgeProcess(["--lockstep", "--gcs-link", f"udpout://127.0.0.1:{port}"]) as br:
                c = Client(br)
                assert br.ready["links"][1]["profile"] == "normal"
                hb = await gcs.recv_match("HEARTBEAT", 10)
                assert hb.custom_mode == LOITER
                await c.sync()
                t0 = c.t_ms
                # a ground station's heartbeats do not move the lockstep clock
                for _ in range(20):
                    gcs.send(gcs.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 4))
                gcs.send(gcs.mav.ping_encode(1, 77, 0, 0))
                assert await gcs.recv_match("PING", 10, condition=lambda m: m.seq == 77) is not None
                await c.ticks(1)
                assert c.t_ms <= t0 + 10

                async def gcs_barrier(seq):
                    # everything the bridge sent on the GCS link before its PING reply
                    gcs.send(gcs.mav.ping_encode(seq, seq, 0, 0))
                    out = []
                    while True:
                        m = await gcs.recv(10)
                        assert m is not None
                        if m.get_type() == "PING" and m.seq == seq:
                            return out
                        out.append(m)
                await gcs_barrier(78)
                await c.ticks(500)                                    # 2 s
                got = await gcs_barrier(79)
                assert 29 <= count(got, "ATTITUDE") <= 31                # Normal profile: 15 Hz
                assert count(got, "HIGHRES_IMU") == 0 and 7 <= count(got, "VFR_HUD") <= 9   # 4 Hz
                # a GCS command is answered on the GCS link
                gcs.send(gcs.mav.command_long_encode(SYS, COMP, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                                     M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
                ack = await gcs.recv_match("COMMAND_ACK", 10)
                assert ack.result == M.MAV_RESULT_ACCEPTED and ack.target_system == 254
        finally:
            await gcs.close()
    run(main())


def test_setup_signing_provisions_key_persists_and_is_refused_when_armed(tmp_path):
    keyfile = tmp_path / "signing.key"
    key = bytes(range(100, 132))

    async def main():
        async with BridgeProcess(["--lockstep", "--signing-key-file", str(keyfile)]) as br:
            c = Client(br)
            await c.sync()
            # the first key arrives unsigned (links not signed yet), as PX4 provisions it
            c.link.send(c.link.mav.setup_signing_encode(SYS, COMP, list(key), 0))
            c.link.set_signing_key(key)
            assert await c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == \
                M.MAV_RESULT_ACCEPTED
            av = await c.link.recv_match("AUTOPILOT_VERSION", 5)
            assert av._signed and "MAVLink signing key set" in c.texts
            # armed: a new key is refused
            assert await c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
            c.link.send(c.link.mav.setup_signing_encode(SYS, COMP, [7] * 32, 0))
            await c.sync()
            assert "SETUP_SIGNING rejected: vehicle armed" in c.texts
            assert await c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_ACCEPTED
        assert keyfile.read_text().strip() == key.hex()
        assert keyfile.stat().st_mode & 0o077 == 0          # a private file, as the companion requires
        # after a restart the key is still there: unsigned commands are dropped
        async with BridgeProcess(["--lockstep", "--signing-key-file", str(keyfile)], signing_key=key) as br:
            c = Client(br)
            assert await c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == \
                M.MAV_RESULT_ACCEPTED
            c.link.set_signing_key(None)
            c.link.send(c.link.mav.command_long_encode(SYS, COMP, 400, 0, 1, 21196, 0, 0, 0, 0, 0))
            c.link.set_signing_key(key)
            await c.sync()
        assert br.summary["links"][0]["rx_signature_rejected"] == 1 and br.summary["armed"] is False
    run(main())


def test_lockstep_heartbeat_reaches_a_client_whose_heartbeats_crawl_the_clock():
    # A client that only heartbeats advances lockstep time one period (4 ms) per heartbeat,
    # so simulated-time HEARTBEATs (1 Hz of vehicle time) would be minutes of wall time
    # apart; the bridge must stay discoverable. The client here beats every 0.3 s of wall
    # time (its own pace, as a connecting companion's), so the clock never stands still.
    async def main():
        async with BridgeProcess(["--lockstep"]) as br:
            c = Client(br)
            await c.sync()
            hb = c.link.mav.heartbeat_encode(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, 4)

            async def beat():
                while True:
                    c.link.send(hb)
                    await asyncio.sleep(0.3)

            beating = asyncio.create_task(beat())
            try:
                for _ in range(2):
                    m = await c.link.recv_match("HEARTBEAT", 2.0, condition=lambda m: m.get_srcSystem() == SYS)
                    assert m is not None, "no bridge HEARTBEAT within 2 s of wall time"
            finally:
                beating.cancel()
            await c.sync()
            assert c.t_ms < 1000   # keep-alives, not the 1 Hz beats of simulated time
    run(main())


def test_lockstep_answers_to_a_past_instant_do_not_stop_the_heartbeats_clock():
    # Setpoints stamped with an instant the bridge has passed (a keep-alive repeating the last
    # answer, a loop that missed a sample) add no step; they must not hold back the heartbeat's
    # step either, or client and bridge wait for each other for ever: a companion in PRESTREAM,
    # its keep-alives stamped 296 ms against a bridge at 300 ms, sat 180 s so (2026-12-24).
    async def main():
        async with BridgeProcess(["--lockstep"]) as br:
            c = Client(br)
            assert await c.set_interval(M.MAVLINK_MSG_ID_ATTITUDE, 4000) == M.MAV_RESULT_ACCEPTED
            await c.ticks(10)
            t0 = c.t_ms
            assert t0 >= 40
            q = euler_to_quat(0.0, 0.0, 0.0)
            past = c.link.mav.set_attitude_target_encode(t0 - 8, SYS, COMP, 7, q, 0, 0, 0, 0.0)
            hb = c.link.mav.heartbeat_encode(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, 4)
            for _ in range(3):
                for _ in range(4):
                    c.link.send(past)
                c.link.send(hb)
                await c.sync()
            assert c.t_ms == t0 + 3 * 4, (t0, c.t_ms)      # a period per heartbeat, none per answer
        assert br.summary["lockstep_stale_not_stepped"] == 12, br.summary["lockstep_stale_not_stepped"]
    run(main())


def test_setpoint_latency_matches_attitudes_by_time_and_counts_misses():
    from sim_bridge.bridge.server import SetpointLatency

    lat = SetpointLatency(period_s=0.004)
    assert lat.summary()["median_ms"] is None and lat.summary()["miss_percent"] is None
    lat.sent(100, 10.0, counted=False)         # on the ground: not counted, its answer ignored
    lat.received(100, 10.001)
    for k, d in enumerate((0.001, 0.001, 0.002, 0.003, 0.009)):
        lat.sent(104 + 4 * k, 20.0 + k, counted=True)
        lat.sent(104 + 4 * k, 20.5 + k, counted=True)   # the same instant to a second link: once
        lat.received(104 + 4 * k, 20.0 + k + d)
        lat.received(104 + 4 * k, 20.0 + k + 2 * d)     # a second answer: ignored
    lat.sent(200, 30.0, counted=True)           # never answered: a miss
    lat.sent(204, 31.0, counted=True, on_time=False)    # sent late by the bridge, answered late
    lat.received(204, 31.005)
    s = lat.summary()
    assert (s["attitudes"], s["answered"], s["misses"]) == (7, 6, 3)
    assert s["on_time"] == {"attitudes": 6, "misses": 2, "miss_percent": pytest.approx(100 * 2 / 6)}
    lat = SetpointLatency(period_s=0.004)
    for k, d in enumerate((0.001, 0.001, 0.002, 0.003, 0.009)):
        lat.sent(104 + 4 * k, 20.0 + k, counted=True)
        lat.received(104 + 4 * k, 20.0 + k + d)
    lat.sent(200, 30.0, counted=True)
    s = lat.summary()
    assert (s["attitudes"], s["answered"], s["misses"]) == (6, 5, 2)
    assert s["miss_percent"] == pytest.approx(100 * 2 / 6)
    assert s["median_ms"] == pytest.approx(2.0, abs=0.011)
    assert s["max_ms"] == pytest.approx(9.0) and s["p99_ms"] == pytest.approx(9.0, abs=0.011)

"""EmulatedPx4: the synchronous core of the bridge — what a PX4 Pixhawk does with MAVLink.

It owns a :class:`sim_bridge.simulation.SimulatedVehicle` (plant, wind, sensors, PX4 inner
loops — the same object the in-process runner steps) and, per control period
(:meth:`EmulatedPx4.tick`), decides the setpoint to fly (OFFBOARD: the client's; PX4's own
modes: the PX4-like position controller of companion.control.cascaded_pid), advances the
vehicle, runs the commander (land detector, auto-disarm, offboard-loss failsafe, battery)
and emits the telemetry due. Incoming messages go to :meth:`EmulatedPx4.handle`.

Split along the lines PX4 itself draws (a reader who knows PX4 finds each rule where PX4
keeps it); EmulatedPx4 is put together from:

    commander.py          arming and its checks, modes, land detector, auto-disarm, failsafes
    navigator_modes.py    takeoff, hold, land, Return, reposition (profiles in navigator.py)
    controllers.py        what flies each period: offboard setpoints or PX4's position control
    mavlink_receiver.py   incoming messages, offboard setpoints, commands and ACKs
    mavlink_parameters.py the PARAM protocol
    mavlink_mission.py    the mission protocol (upload, download, current, reached)
    mission.py            the navigator's AUTO.MISSION
    mavlink_streams.py    the telemetry streams
    px4_defs.py           what they share (versions, home, type_mask bits, profiles)

It knows nothing of sockets or asyncio: messages go out through ``self.emit(link_index or
None, msg)``, which the server (sim_bridge.bridge.server) connects to its links. Time is
the vehicle clock only (``t_us``: control periods × period), so the same message sequence
gives the same flight whatever the wall clock does.
"""

from __future__ import annotations

from typing import Callable

from companion.messages import (
    Setpoint,
    TrajectoryPoint,
)
from companion.px4params import MAV_PARAM_TYPE_REAL32, same_value

from ..params import (
    ParamStore,
)
from .battery import Battery
from .commander import Commander
from .controllers import Controllers
from .mavlink_mission import MavlinkMission
from .mavlink_parameters import MavlinkParameters
from .mavlink_receiver import MavlinkReceiver
from .mavlink_streams import MavlinkStreams
from .mission import MissionNavigator
from .navigator import (
    SmoothAxis,
)
from .navigator_modes import NavigatorModes
from .rc_input import RcInput
from .px4_defs import (
    Counters,
    M,
    PositionTarget,
    StreamTable,
)


class EmulatedPx4(Commander, NavigatorModes, MissionNavigator, Controllers, MavlinkParameters, MavlinkMission,
                  MavlinkStreams, MavlinkReceiver, RcInput):
    """PX4 in front of a SimulatedVehicle. ``emit(link_index | None, msg)`` sends."""

    def __init__(self, sim, params: ParamStore, *, sysid: int = 1, compid: int = 1,
                 start_in_offboard: bool = False, battery_start_fraction: float = 1.0,
                 recorder=None, rc_track=None):
        """``rc_track``: a companion.rc.StickTrack, the pilot's receiver (rc_input.py)."""
        self.sim = sim
        self.params = params
        self.sysid = sysid
        self.compid = compid
        #: set by the server in lockstep; AUTOPILOT_VERSION says so (middleware_custom_version)
        self.lockstep = False
        self.emit: Callable[[int | None, object], None] = lambda link, msg: None
        #: called with (key | None, initial_timestamp) on an accepted SETUP_SIGNING
        self.on_signing_key: Callable[[bytes | None, int], None] = lambda key, ts: None
        self.links: list[StreamTable] = []
        self.period_us = int(round(1e6 * sim.control_dt_s))
        self.cycles = 0
        self.counters = Counters()
        self.recorder = recorder
        self.battery = Battery(params, battery_start_fraction)
        self.boot_unix_us = None    # set by the server (wall clock at start) for SYSTEM_TIME
        self.position = sim.inner.position   # PX4's position controller, shared with the inner loops
        params.on_change.append(self._param_changed)
        self._param_changed("MPC_THR_HOVER", params["MPC_THR_HOVER"])
        # PX4's inner-loop parameters (MC_*, IMU_*, THR_MDL_FAC) configure the emulated loops:
        # those that differ from the loops' PX4 defaults (a parameter file loaded at start),
        # and any change later (PARAM_SET, companion params push)
        inner = {n: params[n] for n in self._inner_loop_params() if n in params}
        changed = {n: v for n, v in inner.items()
                   if not same_value(v, getattr(sim.inner.gains, n.lower()), MAV_PARAM_TYPE_REAL32)}
        if changed:
            sim.inner.apply_params(changed, "bridge parameters")

        st = sim.state
        self.home_ned = tuple(st.pos_ned_m)
        self.home_yaw = st.euler_rad[2]
        self.armed = False
        self.mode = "AUTO_LOITER"
        self.mode_after_disarm = "AUTO_LOITER"     # Commander._user_mode
        self.terminated = False
        self.landed = st.on_ground
        self._ground_since_us = 0 if st.on_ground else None
        self._landed_since_us = 0
        self._armed_at_us = 0
        self._took_off = False
        # offboard
        self.ob_setpoint: Setpoint | PositionTarget | None = None
        self.ob_last_us: int | None = None
        self.ob_kind: str | None = None
        self._last_thrust = 0.0
        # PX4 mode references
        self._hold = (*st.pos_ned_m, st.euler_rad[2])   # (n, e, d, yaw) of the mode's reference
        self._mode_phase = None
        self._mode_t0_us = 0
        self._pos_ctl_active = False
        self._last_target: TrajectoryPoint | None = None
        self.flown_setpoint: Setpoint | None = None
        self._battery_warned = 0
        self._takeoff_req: float | None = None
        # the auto modes' references (PX4's trajectory shapes, navigator.py)
        self._ax_z = SmoothAxis(st.pos_ned_m[2])
        self._ax_path = SmoothAxis(0.0)
        self._tko_ramp_t0_us: int | None = None
        self._goto: tuple | None = None      # DO_REPOSITION in Hold: (from n, e, to n, e, d, yaw, speed)
        self._rc_setup(rc_track)
        self._mission_init()                 # the stored missions (mavlink_mission.py)
        self._mnav = None                    # AUTO.MISSION's progress (mission.py)
        if start_in_offboard:
            # As if the companion had already armed and switched to OFFBOARD at t = 0 (for
            # lockstep comparisons with the in-process runner): not a PX4 behaviour.
            self.armed = True
            self.mode = "OFFBOARD"
            self.mode_after_disarm = "OFFBOARD"
            self.ob_last_us = 0
            self._took_off = not self.landed

    # ----------------------------------------------------------------------------------
    @property
    def t_us(self) -> int:
        return self.cycles * self.period_us

    @property
    def time_boot_ms(self) -> int:
        return self.t_us // 1000

    @staticmethod
    def _inner_loop_params() -> list[str]:
        from companion.control.cascaded_pid import Px4Gains

        return [f.upper() for f in Px4Gains.__dataclass_fields__ if f.startswith(("mc_", "imu_")) or f == "thr_mdl_fac"]

    def _param_changed(self, name: str, value) -> None:
        if name == "MPC_THR_HOVER":
            self.position.hover_thrust = float(value)
            self.sim.inner.hover_thrust = float(value)
        elif name in self._inner_loop_params():
            self.sim.inner.apply_params({name: value}, "PARAM_SET")

    # The control period -------------------------------------------------------------------------
    def tick(self) -> None:
        """Advance one control period: fly, then commander, then the telemetry due."""
        sim = self.sim
        state = sim.state
        meas = sim.measurement
        self._rc_update()
        sp = self._flight_setpoint()
        if self.killed:
            sp = None           # the kill switch: motors off (commander's manual lockdown)
        self.flown_setpoint = sp
        wind_k = sim.wind_ned_m_s
        rec = self.recorder
        wrench_k = rec.wrench_now(sim) if rec is not None else None
        state_next, _ = sim.advance(sp)
        self.cycles += 1
        if rec is not None:
            rec.record(self, state, meas, sp, wind_k, wrench_k)
        self._commander(state_next)
        self.send_telemetry()
        self._mission_send()

    def _rotor_thrusts(self, st):
        b = self.sim.plant_params.thrust_coeff_n_s2
        return [b * w * w for w in st.rotor_speeds_rad_s]

    _handlers = {
        "HEARTBEAT": MavlinkReceiver._on_heartbeat,
        "SET_ATTITUDE_TARGET": MavlinkReceiver._on_set_attitude_target,
        "SET_ACTUATOR_CONTROL_TARGET": MavlinkReceiver._on_set_actuator_control_target,
        "SET_POSITION_TARGET_LOCAL_NED": MavlinkReceiver._on_set_position_target_local_ned,
        "COMMAND_LONG": MavlinkReceiver._on_command_long,
        "COMMAND_INT": MavlinkReceiver._on_command_int,
        "TIMESYNC": MavlinkReceiver._on_timesync,
        "PING": MavlinkReceiver._on_ping,
        "PARAM_REQUEST_LIST": MavlinkParameters._on_param_request_list,
        "PARAM_REQUEST_READ": MavlinkParameters._on_param_request_read,
        "PARAM_SET": MavlinkParameters._on_param_set,
        "MISSION_REQUEST_LIST": MavlinkMission._on_mission_request_list,
        "MISSION_REQUEST": MavlinkMission._on_mission_request,
        "MISSION_REQUEST_INT": MavlinkMission._on_mission_request_int,
        "MISSION_COUNT": MavlinkMission._on_mission_count,
        "MISSION_ITEM": MavlinkMission._on_mission_item,
        "MISSION_ITEM_INT": MavlinkMission._on_mission_item_int,
        "MISSION_ACK": MavlinkMission._on_mission_ack,
        "MISSION_CLEAR_ALL": MavlinkMission._on_mission_clear_all,
        "MISSION_SET_CURRENT": MavlinkMission._on_mission_set_current,
        "SETUP_SIGNING": MavlinkReceiver._on_setup_signing,
        "RC_CHANNELS_OVERRIDE": RcInput._on_rc_channels_override,
    }
    _commands = {
        M.MAV_CMD_COMPONENT_ARM_DISARM: Commander._cmd_arm,
        M.MAV_CMD_DO_SET_MODE: Commander._cmd_set_mode,
        M.MAV_CMD_NAV_TAKEOFF: NavigatorModes._cmd_takeoff,
        M.MAV_CMD_NAV_LAND: NavigatorModes._cmd_land,
        M.MAV_CMD_NAV_RETURN_TO_LAUNCH: NavigatorModes._cmd_rtl,
        M.MAV_CMD_NAV_LOITER_UNLIM: NavigatorModes._cmd_loiter,
        M.MAV_CMD_DO_REPOSITION: NavigatorModes._cmd_reposition,
        M.MAV_CMD_SET_MESSAGE_INTERVAL: MavlinkReceiver._cmd_set_message_interval,
        M.MAV_CMD_REQUEST_MESSAGE: MavlinkReceiver._cmd_request_message,
        M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: MavlinkReceiver._cmd_request_autopilot_capabilities,
        M.MAV_CMD_GET_HOME_POSITION: MavlinkReceiver._cmd_get_home,
        M.MAV_CMD_DO_FLIGHTTERMINATION: Commander._cmd_flight_termination,
    }

"""The emulated Pixhawk's parameter store: PX4 names, types, defaults and the MAVLink encoding.

Parameters are REAL32 or INT32 as in PX4. On the wire (PARAM_VALUE, PARAM_SET) PX4 puts an
INT32 value's four bytes into the float field unchanged ("bytewise" encoding, what MAVSDK and
QGC expect from PX4), so :func:`encode_wire` / :func:`decode_wire` do exactly that.

Persistence: ``ParamStore(path=...)`` loads the file if it exists and rewrites it (atomically)
after every change, in QGroundControl's ``.params`` format, so a restart keeps the values and
QGC can load the same file. :meth:`ParamStore.load_qgc` loads any QGC ``.params`` file.

Deliberate difference from PX4: out-of-range or non-finite values are refused (PX4 stores
whatever arrives and leaves range checks to the ground station); refusing keeps a typo such
as COM_OF_LOSS_T=1e9 from disabling a failsafe in a HIL session.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from companion.config import ConfigError
from companion.px4params import (  # noqa: F401  (encode_wire/decode_wire: the bridge's MAVLink side uses them from here)
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    TYPE_NAMES as _TYPE_NAMES,
    decode_wire,
    encode_wire,
    read_qgc_params,
)
from companion.vehicle import VehicleParams


@dataclass(frozen=True)
class ParamDef:
    name: str
    type: int                 # MAV_PARAM_TYPE_INT32 or MAV_PARAM_TYPE_REAL32
    default: float
    min: float
    max: float
    doc: str
    honoured: bool = True     # False: stored (so PX4 parameter files load) but not acted on
    read_only: bool = False   # the simulated vehicle's physical parameters


def _f(name, default, lo, hi, doc, honoured=True, read_only=False):
    return ParamDef(name, MAV_PARAM_TYPE_REAL32, float(default), lo, hi, doc, honoured, read_only)


def _i(name, default, lo, hi, doc, honoured=True):
    return ParamDef(name, MAV_PARAM_TYPE_INT32, int(default), lo, hi, doc, honoured)


def px4_definitions(vehicle: VehicleParams) -> list[ParamDef]:
    """The PX4 parameters the bridge knows (PX4 defaults unless the airframe sets them)."""
    hover = vehicle.hover_thrust_normalised
    defs = [
        # Commander / failsafes (honoured)
        _f("COM_OF_LOSS_T", 1.0, 0.0, 60.0, "offboard setpoint loss timeout [s]"),
        _i("COM_OBL_RC_ACT", 0, 0, 7, "offboard loss action: 0 Position, 1 Altitude, 2 Stabilized, "
           "3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm"),
        _f("COM_DISARM_LAND", 2.0, -1.0, 20.0, "auto-disarm this long after landing [s], <= 0 off"),
        _f("COM_DISARM_PRFLT", 10.0, -1.0, 20.0, "auto-disarm if no takeoff this long after arming [s], <= 0 off"),
        _i("COM_ARM_WO_GPS", 1, 0, 2, "allow arming without GPS (the simulated GPS is always valid)", honoured=False),
        _i("COM_LOW_BAT_ACT", 0, 0, 3, "low battery action: 0 warning, 2 land, 3 RTL at critical"),
        _i("MAV_FWDEXTSP", 1, 0, 1, "accept external setpoints (SET_ATTITUDE_TARGET etc.) over MAVLink"),
        _i("MAV_SYS_ID", 1, 1, 250, "system id (applies at restart)"),
        _i("SYS_HITL", 0, -1, 2, "0 off, 1 HITL, 2 SIH (stored; the bridge is always its own simulator)",
           honoured=False),
        _i("SYS_AUTOSTART", 4001, 0, 9999999, "airframe id (stored)", honoured=False),
        # Position control / PX4 modes (honoured by the bridge's PX4-like position controller)
        _f("MPC_THR_HOVER", hover, 0.1, 0.8, "hover thrust, normalised (the airframe's tuned value)"),
        _f("MIS_TAKEOFF_ALT", 2.5, 0.0, 80.0, "takeoff altitude above home [m]"),
        _f("MPC_TKO_SPEED", 1.5, 0.5, 5.0, "takeoff climb speed [m/s]"),
        _f("MPC_TKO_RAMP_T", 3.0, 0.0, 10.0, "takeoff ramp: time from zero thrust to MPC_TKO_SPEED [s]"),
        _f("MPC_SPOOLUP_TIME", 1.0, 0.0, 30.0, "motor spool-up time after arming before a takeoff [s]"),
        _f("MPC_Z_VEL_P_ACC", 4.0, 2.0, 15.0, "vertical velocity P gain (sets the takeoff ramp's start) [1/s]"),
        _f("MPC_LAND_SPEED", 0.7, 0.2, 3.0, "landing descent speed below MPC_LAND_ALT2 [m/s]"),
        _f("MPC_LAND_ALT1", 10.0, 0.0, 122.0, "above this height Land descends at MPC_Z_VEL_MAX_DN [m]"),
        _f("MPC_LAND_ALT2", 5.0, 0.0, 122.0, "below this height Land descends at MPC_LAND_SPEED [m]"),
        _f("MPC_XY_CRUISE", 5.0, 1.0, 20.0, "horizontal speed in auto modes (RTL, reposition) [m/s]"),
        _f("MPC_XY_VEL_MAX", 12.0, 0.0, 20.0, "maximum horizontal speed (caps a reposition's speed) [m/s]"),
        _f("MPC_ACC_HOR", 3.0, 2.0, 15.0, "horizontal acceleration in auto modes [m/s^2]"),
        _f("MPC_ACC_UP_MAX", 4.0, 2.0, 15.0, "maximum upward acceleration [m/s^2]"),
        _f("MPC_ACC_DOWN_MAX", 3.0, 2.0, 15.0, "maximum downward acceleration [m/s^2]"),
        _f("MPC_JERK_AUTO", 4.0, 1.0, 80.0, "jerk limit in auto modes [m/s^3]"),
        _f("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0, "maximum climb speed [m/s]"),
        _f("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4.0, "maximum descent speed [m/s]"),
        _f("NAV_ACC_RAD", 2.0, 0.05, 200.0, "horizontal acceptance radius (multicopter default) [m]"),
        _f("NAV_MC_ALT_RAD", 0.8, 0.05, 200.0, "altitude acceptance radius: takeoff done this close [m]"),
        # multicopter defaults (PX4's rc.mc_defaults), not the generic 60 m / 30 m
        _f("RTL_RETURN_ALT", 30.0, 0.0, 150.0, "RTL return altitude above home [m]"),
        _f("RTL_DESCEND_ALT", 10.0, 2.0, 100.0, "RTL loiter altitude before landing [m]"),
        _f("RTL_LAND_DELAY", 0.0, -1.0, 300.0, "RTL hover time before landing [s], -1 stay"),
        _f("RTL_MIN_DIST", 10.0, 0.5, 100.0, "within this distance of home the return cone applies [m]"),
        _i("RTL_CONE_ANG", 45, 0, 90, "return cone half angle [deg], 0 off"),
        _f("LNDMC_TRIG_TIME", 1.0, 0.1, 10.0, "land detector: ground contact to landed (PX4's three "
           "stages of a third each) [s]"),
        _f("LNDMC_Z_VEL_MAX", 0.5, 0.1, 2.0, "land detector: maximum vertical speed [m/s]"),
        _f("LNDMC_XY_VEL_MAX", 1.5, 0.1, 5.0, "land detector: maximum horizontal speed [m/s]"),
        # Battery (honoured by the simulated battery)
        _i("BAT1_N_CELLS", 4, 1, 14, "cells in series"),
        _f("BAT1_CAPACITY", 5000.0, -1.0, 100000.0, "capacity [mAh]"),
        _f("BAT1_V_CHARGED", 4.05, 3.5, 4.4, "cell voltage when full [V]"),
        _f("BAT1_V_EMPTY", 3.5, 2.5, 4.0, "cell voltage when empty [V]"),
        _f("BAT1_R_INTERNAL", 0.005, 0.0, 0.2, "internal resistance per cell [Ohm]"),
        _f("BAT_LOW_THR", 0.15, 0.12, 0.5, "low battery threshold (remaining fraction)"),
        _f("BAT_CRIT_THR", 0.07, 0.05, 0.25, "critical battery threshold"),
        _f("BAT_EMERGEN_THR", 0.05, 0.03, 0.1, "emergency battery threshold"),
        _f("SIM_BAT_DRAIN", 0.0, 0.0, 1e5, "0: physical drain from motor power; > 0: drain full in this many s"),
        _f("SIM_BAT_MIN_PCT", 50.0, 0.0, 100.0, "the simulated battery never drops below this [%]"),
        _i("CBRK_SUPPLY_CHK", 0, 0, 894281, "power supply check circuit breaker", honoured=False),
        # MAVLink / serial ports of a Pixhawk 6X (stored so firmware parameter files load)
        _i("MAV_0_CONFIG", 101, 0, 1000, "MAVLink instance 0 port (101 TELEM1)", honoured=False),
        _i("MAV_0_MODE", 0, 0, 13, "MAVLink instance 0 mode (0 Normal)", honoured=False),
        _f("MAV_0_RATE", 1200, 0, 1e7, "instance 0 max data rate [B/s]", honoured=False),
        _i("MAV_1_CONFIG", 0, 0, 1000, "MAVLink instance 1 port (102 TELEM2)", honoured=False),
        _i("MAV_1_MODE", 2, 0, 13, "MAVLink instance 1 mode (2 Onboard)", honoured=False),
        _i("MAV_1_RATE", 0, 0, 10_000_000, "instance 1 max data rate [B/s], 0 = half the baud rate", honoured=False),
        _i("MAV_1_FORWARD", 1, 0, 1, "forward messages on instance 1", honoured=False),
        _i("MAV_2_CONFIG", 0, 0, 1000, "MAVLink instance 2 port", honoured=False),
        _i("SER_TEL1_BAUD", 57600, 0, 3000000, "TELEM1 baud rate", honoured=False),
        _i("SER_TEL2_BAUD", 921600, 0, 3000000, "TELEM2 baud rate", honoured=False),
        _i("COM_RC_IN_MODE", 4, 0, 4, "stick input: 0 RC only, 1 MAVLink joystick only, 2/3 both, 4 none (the "
           "bridge's default: a HIL session has no RC; the rig's parameter file sets 0)"),
        _f("THR_MDL_FAC", 0.0, 0.0, 1.0, "thrust model factor, PX4's default 0: the simulated ESC is "
           "thrust-linear (as SIH's), which 0 describes; another value bends the emulated motors' "
           "thrust curve as it would PX4's"),
        _i("NAV_DLL_ACT", 0, 0, 6, "GCS link loss action", honoured=False),
        _i("NAV_RCL_ACT", 2, 0, 6, "RC loss action", honoured=False),
        _i("SER_TEL3_BAUD", 57600, 0, 3000000, "TELEM3 baud rate", honoured=False),
        # uXRCE-DDS client (PX4 v1.15 src/modules/uxrce_dds_client/module.yaml; defaults as PX4's)
        _i("UXRCE_DDS_CFG", 0, 0, 1000, "uXRCE-DDS port (0 off, 102 TELEM2, 103 TELEM3, 1000 Ethernet)",
           honoured=False),
        _i("UXRCE_DDS_AG_IP", 2130706433, -2**31, 2**31 - 1, "agent IPv4 as a signed int32 (127.0.0.1)",
           honoured=False),
        _i("UXRCE_DDS_PRT", 8888, 0, 65535, "agent UDP port", honoured=False),
        _i("UXRCE_DDS_DOM_ID", 0, -2**31, 2**31 - 1, "DDS domain ID (PX4 gives no range)", honoured=False),
        _i("UXRCE_DDS_KEY", 1, -2**31, 2**31 - 1, "session key", honoured=False),
        _i("UXRCE_DDS_PTCFG", 0, 0, 2, "participant configuration", honoured=False),
        _i("UXRCE_DDS_SYNCT", 1, 0, 1, "timestamp synchronisation", honoured=False),
        _i("UXRCE_DDS_SYNCC", 0, 0, 1, "system clock synchronisation", honoured=False),
        _i("SDLOG_MODE", 0, -1, 4, "logging mode", honoured=False),
        _i("SENS_EN_GPSSIM", 0, 0, 1, "simulated GPS", honoured=False),
        _i("SENS_EN_BAROSIM", 0, 0, 1, "simulated baro", honoured=False),
        _i("SENS_EN_MAGSIM", 0, 0, 1, "simulated mag", honoured=False),
    ]
    # RC input (PX4 v1.15 rc_update / manual_control / commander; honoured by
    # sim_bridge.bridge.rc_input): channel map (0 = unmapped), mode slots, kill switch, gestures
    defs += [
        _i("RC_MAP_ROLL", 0, 0, 18, "roll stick channel"), _i("RC_MAP_PITCH", 0, 0, 18, "pitch stick channel"),
        _i("RC_MAP_THROTTLE", 0, 0, 18, "throttle stick channel"), _i("RC_MAP_YAW", 0, 0, 18, "yaw stick channel"),
        _i("RC_MAP_FLTMODE", 0, 0, 18, "flight-mode switch channel (6 slots, COM_FLTMODE1..6)"),
        _i("RC_MAP_KILL_SW", 0, 0, 18, "kill switch channel"),
        _i("RC_MAP_ARM_SW", 0, 0, 18, "arm switch channel (stored; the stick gesture arms)", honoured=False),
        _f("RC_KILLSWITCH_TH", 0.75, -1.0, 1.0, "kill switch ON above this (of 0..1; negative: ON below -TH)"),
        _i("RC_CHAN_CNT", 0, 0, 18, "channels of the RC calibration; 0 = not calibrated: PX4 takes no manual "
           "control (no sticks, no mode switch, the kill switch only blocks arming)"),
        _f("COM_RC_LOSS_T", 0.5, 0.0, 35.0, "RC (and RC_CHANNELS_OVERRIDE) taken as lost after this [s]"),
        _i("MAN_ARM_GESTURE", 1, 0, 1, "arm: throttle low + yaw right; disarm: throttle low + yaw left"),
        _i("COM_RC_ARM_HYST", 1000, 100, 1500, "the gesture must be held this long [ms]"),
        _f("COM_KILL_DISARM", 5.0, 0.0, 30.0, "disarm after the kill switch has been on this long [s]"),
        _f("MPC_MAN_TILT_MAX", 35.0, 1.0, 90.0, "Stabilized: full stick tilt [deg]"),
        _f("MPC_TILTMAX_AIR", 45.0, 20.0, 89.0, "maximum tilt of PX4's position control in its own modes "
           "[deg] (stored, for the companion's start-up check; the emulated position control keeps "
           "PX4's default 45)", honoured=False),
        _f("MPC_MAN_Y_MAX", 150.0, 0.0, 400.0, "Stabilized: full stick yaw rate [deg/s]"),
        _f("MPC_MANTHR_MIN", 0.08, 0.0, 1.0, "Stabilized: thrust at the bottom of the throttle stick"),
        _f("MPC_THR_MAX", 1.0, 0.0, 1.0, "maximum thrust"),
    ]
    defs += [_i(f"COM_FLTMODE{k}", -1, -1, 13, f"mode of switch slot {k} (-1 unassigned, 0 Manual, 1 Altitude, "
                "2 Position, 4 Hold, 5 Return, 7 Offboard, 8 Stabilized, 10 Takeoff, 11 Land)") for k in range(1, 7)]
    for n in range(1, 9):
        defs += [_f(f"RC{n}_MIN", 1000.0, 800.0, 1500.0, f"channel {n} minimum [us]"),
                 _f(f"RC{n}_TRIM", 1500.0, 800.0, 2200.0, f"channel {n} trim [us]"),
                 _f(f"RC{n}_MAX", 2000.0, 1500.0, 2200.0, f"channel {n} maximum [us]"),
                 _f(f"RC{n}_DZ", 10.0, 0.0, 100.0, f"channel {n} dead zone [us]"),
                 _f(f"RC{n}_REV", 1.0, -1.0, 1.0, f"channel {n}: -1 reversed")]
    # Inner loops (h4): PX4 v1.15 defaults of mc_att_control, mc_rate_control, the gyro filters
    # and the control allocator. sim_bridge.px4_control.Px4InnerLoops.apply_params takes them
    # (and THR_MDL_FAC) by these names; the bridge passes them on at start (where a loaded
    # file changed them) and on every change (sim_bridge.bridge.autopilot).
    for axis, lim in (("ROLL", "RR"), ("PITCH", "PR"), ("YAW", "YR")):
        yaw = axis == "YAW"
        defs += [
            _f(f"MC_{axis}_P", 2.8 if yaw else 6.5, 0.0, 12.0, f"{axis.lower()} attitude P [1/s]", honoured=True),
            _f(f"MC_{axis}RATE_MAX", 200.0 if yaw else 220.0, 0.0, 1800.0, f"max {axis.lower()} rate [deg/s]",
               honoured=True),
            _f(f"MC_{axis}RATE_P", 0.2 if yaw else 0.15, 0.0, 20.0, f"{axis.lower()} rate P", honoured=True),
            _f(f"MC_{axis}RATE_I", 0.1 if yaw else 0.2, 0.0, 20.0, f"{axis.lower()} rate I", honoured=True),
            _f(f"MC_{axis}RATE_D", 0.0 if yaw else 0.003, 0.0, 2.0, f"{axis.lower()} rate D", honoured=True),
            _f(f"MC_{axis}RATE_FF", 0.0, 0.0, 5.0, f"{axis.lower()} rate feed-forward", honoured=True),
            _f(f"MC_{axis}RATE_K", 1.0, 0.01, 5.0, f"{axis.lower()} rate controller gain K", honoured=True),
            _f(f"MC_{lim}_INT_LIM", 0.3, 0.0, 1.0, f"{axis.lower()} rate integrator limit", honoured=True),
        ]
    defs += [
        _f("MC_YAW_WEIGHT", 0.4, 0.0, 1.0, "yaw weight of the attitude error", honoured=True),
        _i("MC_AIRMODE", 0, 0, 2, "airmode: 0 off, 1 roll/pitch, 2 roll/pitch/yaw", honoured=True),
        _f("IMU_GYRO_CUTOFF", 40.0, 0.0, 1000.0, "gyro low pass [Hz]", honoured=True),
        _f("IMU_DGYRO_CUTOFF", 30.0, 0.0, 1000.0, "gyro derivative (D term) low pass [Hz]", honoured=True),
    ]
    # The simulated vehicle (PX4 SIH's names), read-only: they describe the plant.
    defs += [
        _f("SIH_MASS", vehicle.mass_kg, 0.0, 100.0, "vehicle mass [kg]", read_only=True),
        _f("SIH_IXX", vehicle.inertia_kg_m2[0], 0.0, 10.0, "roll inertia [kg m^2]", read_only=True),
        _f("SIH_IYY", vehicle.inertia_kg_m2[1], 0.0, 10.0, "pitch inertia [kg m^2]", read_only=True),
        _f("SIH_IZZ", vehicle.inertia_kg_m2[2], 0.0, 10.0, "yaw inertia [kg m^2]", read_only=True),
        _f("SIH_T_MAX", vehicle.rotor_thrust_max_n, 0.0, 1000.0, "max thrust per rotor [N]", read_only=True),
        _f("SIH_Q_MAX", vehicle.rotor_thrust_max_n * vehicle.torque_to_thrust_m, 0.0, 100.0,
           "max reaction torque per rotor [N m]", read_only=True),
        _f("SIH_L_ROLL", vehicle.arm_offset_m, 0.0, 5.0, "roll/pitch moment arm [m]", read_only=True),
    ]
    # PX4's control allocation geometry (CA_*), stored so PX4 parameter files load and diff
    # cleanly; the bridge's geometry is the vehicle file's, and these defaults are that
    # geometry in PX4's terms (Quad X order: front right, rear left, front left, rear right;
    # CA_ROTORn_KM = the spin's reaction torque per thrust, CA_ROTORn_CT = the thrust at full
    # command [N])
    from companion.mixer import px4_rotor_geometry

    defs += [
        _i("CA_AIRFRAME", 0, 0, 20, "control allocation airframe (0 multirotor)", honoured=True),
        _i("CA_ROTOR_COUNT", 4, 0, 12, "rotors", honoured=True),
    ]
    for n, (px, py, km, ct) in enumerate(px4_rotor_geometry(vehicle)):
        defs += [
            _f(f"CA_ROTOR{n}_PX", px, -100.0, 100.0, f"rotor {n} x position (forward) [m]", honoured=True),
            _f(f"CA_ROTOR{n}_PY", py, -100.0, 100.0, f"rotor {n} y position (right) [m]", honoured=True),
            _f(f"CA_ROTOR{n}_KM", km, -1.0, 1.0, f"rotor {n} moment coefficient (+ CCW)", honoured=True),
            _f(f"CA_ROTOR{n}_CT", ct, 0.0, 100.0, f"rotor {n} thrust coefficient [N]", honoured=True),
        ]
    return defs


class ParamError(ValueError):
    """A refused parameter change (unknown name, wrong type, out of range, read-only)."""


class ParamStore:
    """Ordered PX4 parameters with their values; index order is the definition order."""

    def __init__(self, defs: Iterable[ParamDef], path: str | Path | None = None):
        self.defs: list[ParamDef] = list(defs)
        self._by_name = {d.name: i for i, d in enumerate(self.defs)}
        if len(self._by_name) != len(self.defs):
            raise ValueError("duplicate parameter names")
        for d in self.defs:
            if len(d.name) > 16:
                raise ValueError(f"parameter name {d.name!r} longer than 16 characters")
        self.values: list[float | int] = [d.default for d in self.defs]
        self.path = Path(path) if path else None
        self.on_change: list[Callable[[str, float | int], None]] = []
        if self.path is not None and self.path.exists():
            self.load_qgc(self.path, persist=False)

    # Lookup ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.defs)

    def __contains__(self, name: str) -> bool:
        return name in self._by_name

    def index(self, name: str) -> int | None:
        return self._by_name.get(name)

    def __getitem__(self, name: str) -> float | int:
        return self.values[self._by_name[name]]

    def get(self, name: str, default=None):
        i = self._by_name.get(name)
        return default if i is None else self.values[i]

    def entry(self, index: int) -> tuple[ParamDef, float | int]:
        return self.defs[index], self.values[index]

    # Changing -------------------------------------------------------------------------
    def check(self, name: str, value, ptype: int | None = None) -> float | int:
        """The value as it would be stored, or ParamError saying why it is refused."""
        i = self._by_name.get(name)
        if i is None:
            raise ParamError(f"unknown parameter {name!r}")
        d = self.defs[i]
        if ptype is not None and ptype != d.type:
            raise ParamError(f"{name} is {_TYPE_NAMES[d.type]}, got type {_TYPE_NAMES.get(ptype, ptype)}")
        if d.read_only:
            raise ParamError(f"{name} is read-only (a property of the simulated vehicle)")
        if d.type == MAV_PARAM_TYPE_INT32:
            if isinstance(value, float):
                if not math.isfinite(value) or value != int(value):
                    raise ParamError(f"{name} is INT32, got {value!r}")
            v = int(value)
        else:
            v = decode_wire(float(value), MAV_PARAM_TYPE_REAL32)  # float32 as stored by PX4
            if not math.isfinite(v):
                raise ParamError(f"{name} must be finite, got {value!r}")
        if not d.min <= v <= d.max:
            raise ParamError(f"{name}={v} out of range {d.min:g}..{d.max:g}")
        return v

    def set(self, name: str, value, ptype: int | None = None, persist: bool = True) -> float | int:
        v = self.check(name, value, ptype)
        i = self._by_name[name]
        changed = self.values[i] != v
        self.values[i] = v
        if changed:
            for cb in self.on_change:
                cb(name, v)
            if persist:
                self.save()
        return v

    # Files ----------------------------------------------------------------------------
    def save(self, path: str | Path | None = None, sysid: int = 1, compid: int = 1) -> None:
        path = Path(path) if path else self.path
        if path is None:
            return
        lines = ["# Onboard parameters for Vehicle %d (sim-bridge emulated PX4)" % sysid, "#",
                 "# Vehicle-Id Component-Id Name Value Type"]
        for d, v in zip(self.defs, self.values):
            if d.read_only:
                continue
            text = str(int(v)) if d.type == MAV_PARAM_TYPE_INT32 else repr(float(v))
            lines.append(f"{sysid}\t{compid}\t{d.name}\t{text}\t{d.type}")
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("\n".join(lines) + "\n")
        os.replace(tmp, path)

    def load_qgc(self, path: str | Path, persist: bool = True) -> list[str]:
        """Load a QGroundControl .params file. Returns the names it has that this vehicle
        does not know (skipped, as QGC skips them); malformed lines, wrong types or refused
        values raise ConfigError naming the file and line."""
        path = Path(path)
        unknown: list[str] = []
        staged: list[tuple[str, float | int]] = []
        for row in read_qgc_params(path):     # ConfigError names the file and line
            if row.name not in self._by_name:
                unknown.append(row.name)
                continue
            d = self.defs[self._by_name[row.name]]
            if d.read_only:
                continue   # our own saved files never hold them; others may: the plant decides
            try:
                staged.append((row.name, self.check(row.name, row.value, row.type)))
            except ParamError as exc:
                raise ConfigError(path, f"line {row.line}", str(exc)) from None
        for name, value in staged:
            self.set(name, value, persist=False)
        if persist:
            self.save()
        return unknown

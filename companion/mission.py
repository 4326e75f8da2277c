"""Missions: MAVLink mission items (from a vehicle, a QGroundControl ``.plan`` or a YAML
waypoint list) checked and turned into a smooth, feasible reference the companion flies.

Pure: no MAVLink, no I/O but reading a plan file. The MAVLink download is
companion.app.flight_mission; the reference's shape is computed with Ruckig (time-optimal,
jerk-limited, the same kind of profile PX4's auto modes fly).

What a mission becomes (docs/companion.md, "Missions"):

* the frame is the trajectory frame of companion.trajectories: the origin where the vehicle
  stands when the plan is made (north/east), down = 0 its ground; mission altitudes are above
  home (relative frames) or AMSL minus home's altitude, so the vehicle must stand near home;
* NAV_TAKEOFF (first item only, else a vertical climb to the first waypoint's altitude is
  added): straight up; NAV_WAYPOINT / NAV_LOITER_TIME: a straight leg to the point, stopping
  there (rest to rest: position, velocity and acceleration continuous, jerk bounded), the hold
  time (param1) on it; NAV_DELAY (MAVSDK's loiter time): a wait of param1 s; DO_CHANGE_SPEED: the cruise (param1 0/1), climb (2) or descent (3) speed
  from there on; NAV_LAND: a leg to above the point, then the companion's landing;
  NAV_RETURN_TO_LAUNCH: a leg to above the start, then the landing. A mission without LAND or
  RTL ends with the companion's landing at its last point (``companion fly`` always ends on the
  ground);
* yaw: param4 (degrees) where given, else towards the next point (PX4's MPC_YAW_MODE 0),
  turned on the spot before a leg (rate, acceleration and jerk limited);
* limits (:class:`MissionLimits`): horizontal and vertical speed, acceleration and jerk, and a
  tilt limit: the horizontal acceleration must stay within (g − vertical acceleration)·tan(tilt),
  checked when the limits are made and again on the sampled reference.

Refused (:class:`MissionError`, naming the source, the item and the field, and what is
allowed): an empty plan, commands the companion does not fly (NAV_LOITER_UNLIM, DO_JUMP,
camera, ROI, …), frames other than global (AMSL or relative altitude; MISSION for commands
without a position), non-finite numbers, altitudes below ``min_alt_m`` or above the ceiling,
points outside the horizontal box, items after LAND/RTL, autocontinue 0, speeds beyond the
limits, a malformed ``.plan``.
"""

from __future__ import annotations

import bisect
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config import ConfigError
from .messages import TrajectoryPoint

G_M_S2 = 9.80665
EARTH_RADIUS_M = 6371000.0

# MAV_CMD (MAVLink common.xml)
NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TURNS, NAV_LOITER_TIME = 16, 17, 18, 19
NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF = 20, 21, 22
NAV_DELAY, DO_JUMP, DO_CHANGE_SPEED = 93, 177, 178
COMMAND_NAMES = {16: "NAV_WAYPOINT", 17: "NAV_LOITER_UNLIM", 18: "NAV_LOITER_TURNS", 19: "NAV_LOITER_TIME",
                 20: "NAV_RETURN_TO_LAUNCH", 21: "NAV_LAND", 22: "NAV_TAKEOFF", 31: "NAV_LOITER_TO_ALT",
                 80: "NAV_ROI", 84: "NAV_VTOL_TAKEOFF", 85: "NAV_VTOL_LAND", 93: "NAV_DELAY", 112: "CONDITION_DELAY",
                 177: "DO_JUMP", 178: "DO_CHANGE_SPEED", 179: "DO_SET_HOME", 183: "DO_SET_SERVO", 189: "DO_LAND_START",
                 201: "DO_SET_ROI", 203: "DO_DIGICAM_CONTROL", 205: "DO_MOUNT_CONTROL", 206: "DO_SET_CAM_TRIGG_DIST",
                 2000: "IMAGE_START_CAPTURE", 2500: "VIDEO_START_CAPTURE", 1000: "DO_GIMBAL_MANAGER_PITCHYAW"}
SUPPORTED = (NAV_TAKEOFF, NAV_WAYPOINT, NAV_LOITER_TIME, NAV_DELAY, NAV_LAND, NAV_RETURN_TO_LAUNCH, DO_CHANGE_SPEED)

# MAV_FRAME
FRAME_GLOBAL, FRAME_LOCAL_NED, FRAME_MISSION, FRAME_GLOBAL_RELATIVE_ALT = 0, 1, 2, 3
FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT = 5, 6
FRAME_NAMES = {0: "GLOBAL", 1: "LOCAL_NED", 2: "MISSION", 3: "GLOBAL_RELATIVE_ALT", 4: "LOCAL_ENU", 5: "GLOBAL_INT",
               6: "GLOBAL_RELATIVE_ALT_INT", 7: "LOCAL_OFFSET_NED", 8: "BODY_NED", 9: "BODY_OFFSET_NED",
               10: "GLOBAL_TERRAIN_ALT", 11: "GLOBAL_TERRAIN_ALT_INT"}
GLOBAL_FRAMES = (FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT)
RELATIVE_FRAMES = (FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT)


def command_name(cmd: int) -> str:
    return COMMAND_NAMES.get(cmd, f"MAV_CMD {cmd}")


class MissionError(ConfigError):
    """A mission that will not be flown: where (source, item, field) and why."""

    def __init__(self, source, item: int | None, fld: str | None, message: str):
        key = None if item is None else (f"item {item}" + (f" {fld}" if fld else ""))
        super().__init__(source, key, message)
        self.item = item
        self.field = fld


@dataclass(frozen=True)
class MissionItem:
    """One MISSION_ITEM_INT (x, y: degrees × 1e7 in the global frames; z: m)."""

    seq: int
    command: int
    frame: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    autocontinue: int = 1
    current: int = 0

    @property
    def name(self) -> str:
        return command_name(self.command)


@dataclass(frozen=True)
class Home:
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float


def global_to_ned(lat_deg: float, lon_deg: float, ref: Home) -> tuple[float, float]:
    """PX4's map projection (lib/geo MapProjection: azimuthal equidistant about ``ref``):
    north, east in m of a point from the reference."""
    lat0, lon0 = math.radians(ref.lat_deg), math.radians(ref.lon_deg)
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sin_lat, cos_lat = math.sin(lat), math.cos(lat)
    cos_d_lon = math.cos(lon - lon0)
    arg = max(-1.0, min(1.0, math.sin(lat0) * sin_lat + math.cos(lat0) * cos_lat * cos_d_lon))
    c = math.acos(arg)
    k = 1.0 if abs(c) < 1e-12 else c / math.sin(c)
    north = k * (math.cos(lat0) * sin_lat - math.sin(lat0) * cos_lat * cos_d_lon) * EARTH_RADIUS_M
    east = k * cos_lat * math.sin(lon - lon0) * EARTH_RADIUS_M
    return north, east


def ned_to_global(north_m: float, east_m: float, ref: Home) -> tuple[float, float]:
    """The inverse of :func:`global_to_ned` (PX4's MapProjection::reproject)."""
    x, y = north_m / EARTH_RADIUS_M, east_m / EARTH_RADIUS_M
    c = math.hypot(x, y)
    lat0, lon0 = math.radians(ref.lat_deg), math.radians(ref.lon_deg)
    if c < 1e-12:
        return ref.lat_deg, ref.lon_deg
    sin_c, cos_c = math.sin(c), math.cos(c)
    lat = math.asin(cos_c * math.sin(lat0) + x * sin_c * math.cos(lat0) / c)
    lon = lon0 + math.atan2(y * sin_c, c * math.cos(lat0) * cos_c - x * math.sin(lat0) * sin_c)
    return math.degrees(lat), math.degrees(lon)


# ------------------------------------------------------------------------------------- limits
@dataclass(frozen=True)
class MissionLimits:
    """What the reference may ask of the vehicle (defaults: PX4 v1.15's multicopter auto-mode
    parameters where they are gentle enough for the F450, else gentler)."""

    cruise_speed_m_s: float = 3.0          # MPC_XY_CRUISE is 5; the default mission speed
    max_speed_m_s: float = 8.0             # a DO_CHANGE_SPEED above this is refused (MPC_XY_VEL_MAX 12)
    up_speed_m_s: float = 1.5              # MPC_Z_V_AUTO_UP 3
    down_speed_m_s: float = 1.0            # MPC_Z_V_AUTO_DN 1.5
    acc_hor_m_s2: float = 2.0              # MPC_ACC_HOR 3
    acc_vert_m_s2: float = 1.5             # MPC_ACC_UP_MAX 4 / MPC_ACC_DOWN_MAX 3
    jerk_m_s3: float = 4.0                 # MPC_JERK_AUTO 4
    max_tilt_deg: float = 25.0             # the reference's tilt (MPC_TILTMAX_AIR 45)
    yaw_rate_deg_s: float = 45.0           # MPC_YAWRAUTO_MAX 45
    yaw_acc_deg_s2: float = 90.0
    yaw_jerk_deg_s3: float = 360.0
    min_alt_m: float = 0.5                 # above home, for every item in the air
    max_alt_m: float = 20.0                # the ceiling (the geofence's)
    box_min_ne_m: tuple[float, float] = (-30.0, -30.0)   # horizontal box about the start (the geofence's)
    box_max_ne_m: tuple[float, float] = (30.0, 30.0)
    acceptance_radius_m: float = 2.0       # NAV_ACC_RAD: an item with param2 = 0
    alt_acceptance_m: float = 0.8          # NAV_MC_ALT_RAD
    max_home_offset_m: float = 5.0         # the vehicle must stand this close to home
    max_hold_s: float = 600.0
    reach_timeout_s: float = 30.0          # the reference waits this long at an item not yet reached

    def check(self, source="mission limits") -> "MissionLimits":
        for name in ("cruise_speed_m_s", "max_speed_m_s", "up_speed_m_s", "down_speed_m_s", "acc_hor_m_s2",
                     "acc_vert_m_s2", "jerk_m_s3", "yaw_rate_deg_s", "yaw_acc_deg_s2", "yaw_jerk_deg_s3"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(source, name, f"must be > 0, got {v}")
        if self.cruise_speed_m_s > self.max_speed_m_s:
            raise ConfigError(source, "cruise_speed_m_s", f"{self.cruise_speed_m_s} above max_speed_m_s "
                                                          f"{self.max_speed_m_s}")
        if not 0.0 < self.max_tilt_deg < 80.0:
            raise ConfigError(source, "max_tilt_deg", f"must be in (0, 80), got {self.max_tilt_deg}")
        if self.acc_vert_m_s2 >= G_M_S2:
            raise ConfigError(source, "acc_vert_m_s2", f"must be below g ({G_M_S2} m/s²), got {self.acc_vert_m_s2}")
        a_max = (G_M_S2 - self.acc_vert_m_s2) * math.tan(math.radians(self.max_tilt_deg))
        if self.acc_hor_m_s2 > a_max:
            raise ConfigError(source, "acc_hor_m_s2",
                              f"{self.acc_hor_m_s2} m/s² would tilt the vehicle beyond max_tilt_deg "
                              f"{self.max_tilt_deg}° (with acc_vert_m_s2 {self.acc_vert_m_s2}: at most {a_max:.2f})")
        if not (math.isfinite(self.reach_timeout_s) and self.reach_timeout_s >= 0.0):
            raise ConfigError(source, "reach_timeout_s", f"must be finite and >= 0, got {self.reach_timeout_s}")
        if not self.min_alt_m < self.max_alt_m:
            raise ConfigError(source, "min_alt_m", f"{self.min_alt_m} must be below max_alt_m {self.max_alt_m}")
        return self


# ------------------------------------------------------------------------------------- plan files
def load_plan_file(path: str | Path) -> tuple[list[MissionItem], Home | None]:
    """A QGroundControl ``.plan`` (JSON, fileType "Plan"): its mission's SimpleItems (and the
    items of ComplexItems are refused: the companion flies waypoints); the planned home.
    Every problem is a MissionError naming the file, the item and the field."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise MissionError(path, None, None, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MissionError(path, None, None, f"cannot read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise MissionError(path, None, None, f"not valid JSON (line {exc.lineno}, column {exc.colno}: "
                                             f"{exc.msg}); a QGroundControl .plan is JSON") from None
    if not isinstance(data, dict) or data.get("fileType") != "Plan":
        raise MissionError(path, None, None, 'not a QGroundControl plan: "fileType" must be "Plan"')
    mission = data.get("mission")
    if not isinstance(mission, dict) or not isinstance(mission.get("items"), list):
        raise MissionError(path, None, None, 'no "mission": {"items": [...]} section')
    home = None
    ph = mission.get("plannedHomePosition")
    if ph is not None:
        if not (isinstance(ph, list) and len(ph) == 3 and all(_num(v) for v in ph)):
            raise MissionError(path, None, None, f'"plannedHomePosition" must be [lat, lon, alt AMSL], got {ph!r}')
        home = Home(float(ph[0]), float(ph[1]), float(ph[2]))
    items = []
    for i, it in enumerate(mission["items"]):
        if not isinstance(it, dict):
            raise MissionError(path, i, None, f"must be an object, got {type(it).__name__}")
        if it.get("type") == "ComplexItem":
            raise MissionError(path, i, "type", f"ComplexItem ({it.get('complexItemType', '?')}) is not flown by the "
                                                "companion; convert the survey/pattern to waypoints")
        if it.get("type") != "SimpleItem":
            raise MissionError(path, i, "type", f'must be "SimpleItem", got {it.get("type")!r}')
        for k in ("command", "frame"):
            if not (isinstance(it.get(k), int) and not isinstance(it.get(k), bool)):
                raise MissionError(path, i, k, f"must be an integer, got {it.get(k)!r}")
        params = it.get("params")
        if not (isinstance(params, list) and len(params) == 7):
            raise MissionError(path, i, "params", f"must be a list of 7 numbers (param1..4, lat, lon, alt), got {params!r}")
        ps = []
        for k, v in enumerate(params):
            if v is None:          # QGC writes NaN as null
                ps.append(math.nan)
            elif _num(v):
                ps.append(float(v))
            else:
                raise MissionError(path, i, f"params[{k}]", f"must be a number or null, got {v!r}")
        ac = it.get("autoContinue", True)
        if not isinstance(ac, bool):
            raise MissionError(path, i, "autoContinue", f"must be true or false, got {ac!r}")
        x = y = 0
        if it["frame"] in GLOBAL_FRAMES:
            lat, lon = ps[4], ps[5]
            if not (math.isfinite(lat) and -90.0 <= lat <= 90.0):
                raise MissionError(path, i, "params[4] (latitude)", f"must be in [-90, 90] degrees, got {lat}")
            if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
                raise MissionError(path, i, "params[5] (longitude)", f"must be in [-180, 180] degrees, got {lon}")
            x, y = int(round(lat * 1e7)), int(round(lon * 1e7))
        items.append(MissionItem(seq=len(items), command=it["command"], frame=it["frame"], param1=ps[0],
                                 param2=ps[1], param3=ps[2], param4=ps[3], x=x, y=y, z=ps[6],
                                 autocontinue=int(ac)))
    if not items:
        raise MissionError(path, None, None, "the plan's mission is empty: nothing to fly")
    return items, home


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


# ------------------------------------------------------------------------------------- local items
@dataclass
class LocalItem:
    """A mission item in the trajectory frame (north, east from the start; up above home)."""

    seq: int
    kind: str                        # takeoff | waypoint | delay | land | rtl | speed
    n: float = math.nan
    e: float = math.nan
    up: float = math.nan
    hold_s: float = 0.0
    yaw_rad: float | None = None
    acceptance_m: float = 0.0
    speed_kind: int = 1
    speed_m_s: float = math.nan


def local_items(items: list[MissionItem], home: Home, limits: MissionLimits, source,
                start_ne_from_home_m: tuple[float, float] = (0.0, 0.0)) -> list[LocalItem]:
    """Check every item (command, frame, numbers, autocontinue) and place it in the trajectory
    frame: the start (where the vehicle stands, ``start_ne_from_home_m`` from home) at N = E = 0."""
    if not items:
        raise MissionError(source, None, None, "the mission is empty: nothing to fly")
    d_home = math.hypot(*start_ne_from_home_m)
    if d_home > limits.max_home_offset_m:
        raise MissionError(source, None, None,
                           f"the vehicle stands {d_home:.1f} m from its home position; mission altitudes are above "
                           f"home, so it must stand within {limits.max_home_offset_m:g} m of it "
                           f"(mission.max_home_offset_m)")
    out = []
    sn, se = start_ne_from_home_m
    for it in items:
        i = it.seq
        if it.command not in SUPPORTED:
            raise MissionError(source, i, "command",
                               f"{it.name} is not flown by the companion (supported: "
                               + ", ".join(command_name(c) for c in SUPPORTED) + ")"
                               + ("; a mission must end, use NAV_LOITER_TIME" if it.command == NAV_LOITER_UNLIM else ""))
        if not it.autocontinue:
            raise MissionError(source, i, "autocontinue",
                               "is 0: PX4 would stop there and wait; the companion flies a mission through "
                               "(set autocontinue 1)")
        for k in ("param1", "param2", "param3", "param4", "z"):
            v = getattr(it, k)
            if isinstance(v, float) and math.isinf(v):
                raise MissionError(source, i, k, f"must be finite or NaN, got {v}")
        if it.command == DO_CHANGE_SPEED:
            if it.frame not in (FRAME_MISSION, *GLOBAL_FRAMES):
                raise MissionError(source, i, "frame", f"{FRAME_NAMES.get(it.frame, it.frame)} is not allowed for "
                                                       f"DO_CHANGE_SPEED (MISSION)")
            kind = int(it.param1) if math.isfinite(it.param1) else 1
            if kind not in (0, 1, 2, 3):
                raise MissionError(source, i, "param1", f"speed type {it.param1} unknown (0 air, 1 ground, 2 climb, "
                                                        f"3 descent)")
            sp = it.param2
            if not math.isfinite(sp) or sp < 0:          # -1: no change (MAVLink)
                out.append(LocalItem(i, "speed", speed_kind=kind))
                continue
            lim = limits.max_speed_m_s if kind in (0, 1) else (limits.up_speed_m_s if kind == 2 else limits.down_speed_m_s)
            if not 0.1 <= sp <= lim:
                raise MissionError(source, i, "param2", f"speed {sp:g} m/s outside [0.1, {lim:g}] m/s (the companion's "
                                                        "mission limits)")
            out.append(LocalItem(i, "speed", speed_kind=kind, speed_m_s=sp))
            continue
        if it.command == NAV_RETURN_TO_LAUNCH:
            out.append(LocalItem(i, "rtl", n=-sn, e=-se))
            continue
        if it.command == NAV_DELAY:             # MAVSDK's loiter time: wait where the vehicle is
            if not (math.isfinite(it.param1) and 0.0 <= it.param1 <= limits.max_hold_s):
                raise MissionError(source, i, "param1", f"delay {it.param1:g} s outside [0, {limits.max_hold_s:g}] s "
                                                        "(a time of day, param1 -1, is not flown)")
            out.append(LocalItem(i, "delay", hold_s=it.param1))
            continue
        if it.frame not in GLOBAL_FRAMES:
            raise MissionError(source, i, "frame",
                               f"{FRAME_NAMES.get(it.frame, it.frame)} is not flown (allowed for {it.name}: GLOBAL, "
                               f"GLOBAL_RELATIVE_ALT and their _INT forms; terrain-relative altitude needs terrain data)")
        unset_pos = it.x == 0 and it.y == 0
        if it.command in (NAV_TAKEOFF, NAV_LAND) and unset_pos:
            n = e = math.nan          # PX4: 0/0 = where the vehicle is
        else:
            lat, lon = it.x * 1e-7, it.y * 1e-7
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                raise MissionError(source, i, "x/y", f"latitude {lat} / longitude {lon} out of range")
            hn, he = global_to_ned(lat, lon, home)
            n, e = hn - sn, he - se
        if it.command == NAV_LAND:
            up = math.nan
        else:
            if not math.isfinite(it.z):
                raise MissionError(source, i, "z", f"altitude must be a number, got {it.z}")
            up = it.z if it.frame in RELATIVE_FRAMES else it.z - home.alt_amsl_m
            if not limits.min_alt_m <= up <= limits.max_alt_m:
                frame = "above home" if it.frame in RELATIVE_FRAMES else f"AMSL (home at {home.alt_amsl_m:.1f} m AMSL)"
                raise MissionError(source, i, "z",
                                   f"altitude {it.z:g} m {frame} = {up:.1f} m above home is not reachable: allowed "
                                   f"{limits.min_alt_m:g} to {limits.max_alt_m:g} m above home (mission.min_alt_m, the "
                                   f"geofence ceiling)")
        if math.isfinite(n):
            (n0, e0), (n1, e1) = limits.box_min_ne_m, limits.box_max_ne_m
            if not (n0 <= n <= n1 and e0 <= e <= e1):
                raise MissionError(source, i, "x/y",
                                   f"the point is {n:.1f} m north, {e:.1f} m east of the start, outside the geofence "
                                   f"box N [{n0:g}, {n1:g}], E [{e0:g}, {e1:g}] m (safety.geofence)")
        yaw = math.radians(it.param4) if math.isfinite(it.param4) and it.command != NAV_LOITER_TIME else None
        if it.command in (NAV_WAYPOINT, NAV_LOITER_TIME):
            hold = it.param1 if math.isfinite(it.param1) else 0.0
            if not 0.0 <= hold <= limits.max_hold_s:
                raise MissionError(source, i, "param1", f"hold time {it.param1:g} s outside [0, {limits.max_hold_s:g}] s")
            acc = it.param2 if it.command == NAV_WAYPOINT and math.isfinite(it.param2) and it.param2 > 0 else 0.0
            out.append(LocalItem(i, "waypoint", n=n, e=e, up=up, hold_s=hold, yaw_rad=yaw, acceptance_m=acc))
        elif it.command == NAV_TAKEOFF:
            out.append(LocalItem(i, "takeoff", n=n, e=e, up=up, yaw_rad=yaw))
        else:
            out.append(LocalItem(i, "land", n=n, e=e, yaw_rad=yaw))
    return out


# ------------------------------------------------------------------------------------- profiles
class _Profile1D:
    """A rest-to-rest move of ``length`` (Ruckig, time-optimal under the limits): s(t) and its
    derivatives, evaluated from the profile's seven constant-jerk phases (their start states
    and jerks are copied out: no Ruckig object is kept)."""

    def __init__(self, length: float, v: float, a: float, j: float):
        from ruckig import InputParameter, Result, Ruckig, Trajectory

        inp = InputParameter(1)
        inp.current_position, inp.target_position = [0.0], [float(length)]
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = [v], [a], [j]
        tr = Trajectory(1)
        res = Ruckig(1).calculate(inp, tr)
        if res not in (Result.Working, Result.Finished):
            raise ValueError(f"no feasible profile for a {length} m move ({res})")
        self.duration = float(tr.duration)
        prof = tr.profiles[0][0]
        self._t0 = []
        acc = 0.0
        for dt in prof.t:
            self._t0.append(acc)
            acc += dt
        self._j, self._p, self._v, self._a = list(prof.j), list(prof.p), list(prof.v), list(prof.a)
        self.length = float(length)
        del tr, prof, inp

    def at(self, t: float) -> tuple[float, float, float, float]:
        if t <= 0.0:
            return 0.0, 0.0, 0.0, 0.0
        if t >= self.duration:
            return self.length, 0.0, 0.0, 0.0
        k = min(bisect.bisect_right(self._t0, t) - 1, len(self._j) - 1)
        tau = t - self._t0[k]
        j, a, v, p = self._j[k], self._a[k], self._v[k], self._p[k]
        return (p + tau * (v + tau * (a / 2.0 + tau * j / 6.0)), v + tau * (a + tau * j / 2.0), a + tau * j, j)


@dataclass
class Segment:
    t0: float
    duration: float
    kind: str                              # move | turn | hold
    start: tuple[float, float, float]      # NED
    end: tuple[float, float, float]
    yaw0: float
    yaw1: float
    profile: _Profile1D | None = None


@dataclass
class Mark:
    """An item's place on the reference's clock, for progress (MISSION_CURRENT / ITEM_REACHED)."""

    seq: int
    kind: str
    t_arrive: float                        # the reference arrives (end of its move)
    t_leave: float                         # ... and leaves (end of its hold)
    pos_ned_m: tuple[float, float, float] | None
    acceptance_m: float
    alt_acceptance_m: float


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class MissionTrajectory:
    """The reference of a mission (companion.trajectories' Trajectory protocol): ``sample(t)``
    (NED, trajectory frame), ``duration_s``, and ``marks`` (each item's arrival and departure)."""

    kind = "mission"
    #: the mission's own take-off is the vertical climb: no extra lift (companion.app)
    vertical_takeoff = True

    def __init__(self, items: list[LocalItem], limits: MissionLimits, total_items: int, start_yaw_rad: float = 0.0,
                 name: str = "mission", source="mission", mission_id: int = 0):
        self.limits = limits
        self.name = name
        self.total_items = total_items
        self.mission_id = mission_id
        self.segments: list[Segment] = []
        self.marks: list[Mark] = []
        self.items = items
        self._build(items, limits, start_yaw_rad, source)
        self._t0s = [s.t0 for s in self.segments]
        self.duration_s = self.segments[-1].t0 + self.segments[-1].duration if self.segments else 0.0
        self.max_tilt_deg = self._check_tilt(source)

    # ---------------------------------------------------------------- building
    def _build(self, items, lim: MissionLimits, yaw0: float, source) -> None:
        pos = (0.0, 0.0, 0.0)
        yaw = _wrap(yaw0)
        t = 0.0
        cruise, up_v, dn_v = lim.cruise_speed_m_s, lim.up_speed_m_s, lim.down_speed_m_s
        nav = [it for it in items if it.kind not in ("speed", "delay")]
        if not nav:
            raise MissionError(source, None, None, "the mission has no waypoints (only commands without a position)")
        ended = None
        first_nav = True
        for it in items:
            if ended is not None:
                raise MissionError(source, it.seq, "command", f"comes after the mission's end (item {ended}, "
                                                              "LAND or RETURN_TO_LAUNCH): it would never be flown")
            if it.kind == "speed":
                if math.isfinite(it.speed_m_s):
                    if it.speed_kind in (0, 1):
                        cruise = it.speed_m_s
                    elif it.speed_kind == 2:
                        up_v = it.speed_m_s
                    else:
                        dn_v = it.speed_m_s
                self.marks.append(Mark(it.seq, "speed", t, t, None, 0.0, 0.0))
                continue
            if it.kind == "delay":
                if it.hold_s > 0:
                    self.segments.append(Segment(t, it.hold_s, "hold", pos, pos, yaw, yaw))
                    t += it.hold_s
                self.marks.append(Mark(it.seq, "speed", t, t, None, 0.0, 0.0))     # reached when it has passed
                continue
            if it.kind == "takeoff" and not first_nav:
                raise MissionError(source, it.seq, "command", "NAV_TAKEOFF only as the first position item")
            if first_nav and it.kind != "takeoff":
                # PX4 takes off (vertically, where it stands) to the first item's altitude first
                alt = it.up if math.isfinite(it.up) else lim.min_alt_m
                if it.kind in ("land", "rtl"):
                    raise MissionError(source, it.seq, "command", f"the mission starts with {it.kind.upper()}: "
                                                                  "there is nothing to fly")
                t, pos = self._move(t, pos, (0.0, 0.0, -alt), yaw, cruise, up_v, dn_v, lim)
            first_nav = False
            if it.kind == "takeoff":
                t, pos = self._move(t, pos, (pos[0], pos[1], -it.up), yaw, cruise, up_v, dn_v, lim)
                if math.isfinite(it.n) and math.hypot(it.n - pos[0], it.e - pos[1]) > 1.0:
                    t, pos, yaw = self._leg(t, pos, (it.n, it.e, -it.up), it.yaw_rad, yaw, cruise, up_v, dn_v, lim)
                elif it.yaw_rad is not None:
                    t, yaw = self._turn(t, pos, yaw, it.yaw_rad, lim)
                self.marks.append(Mark(it.seq, "takeoff", t, t, pos, math.inf, lim.alt_acceptance_m))
            elif it.kind == "waypoint":
                t, pos, yaw = self._leg(t, pos, (it.n, it.e, -it.up), it.yaw_rad, yaw, cruise, up_v, dn_v, lim)
                t_arr = t
                if it.hold_s > 0:
                    self.segments.append(Segment(t, it.hold_s, "hold", pos, pos, yaw, yaw))
                    t += it.hold_s
                self.marks.append(Mark(it.seq, "waypoint", t_arr, t, pos, it.acceptance_m or lim.acceptance_radius_m,
                                       lim.alt_acceptance_m))
            else:            # land, rtl: to above the point at the current altitude; the landing follows
                n = it.n if math.isfinite(it.n) else pos[0]
                e = it.e if math.isfinite(it.e) else pos[1]
                t, pos, yaw = self._leg(t, pos, (n, e, pos[2]), it.yaw_rad, yaw, cruise, up_v, dn_v, lim)
                self.marks.append(Mark(it.seq, it.kind, t, math.inf, None, 0.0, 0.0))
                ended = it.seq
        if not self.segments:
            raise MissionError(source, None, None, "the mission does not move the vehicle")

    def _leg(self, t, pos, target, yaw_item, yaw, cruise, up_v, dn_v, lim):
        dn, de = target[0] - pos[0], target[1] - pos[1]
        if yaw_item is not None:
            want = yaw_item
        elif math.hypot(dn, de) > 1.0:
            want = math.atan2(de, dn)          # towards the point (MPC_YAW_MODE 0)
        else:
            want = yaw
        t, yaw = self._turn(t, pos, yaw, want, lim)
        t, pos = self._move(t, pos, target, yaw, cruise, up_v, dn_v, lim)
        return t, pos, yaw

    def _turn(self, t, pos, yaw, want, lim):
        d = _wrap(want - yaw)
        if abs(d) < 1e-3:
            return t, yaw
        prof = _Profile1D(abs(d), math.radians(lim.yaw_rate_deg_s), math.radians(lim.yaw_acc_deg_s2),
                          math.radians(lim.yaw_jerk_deg_s3))
        self.segments.append(Segment(t, prof.duration, "turn", pos, pos, yaw, yaw + d, prof))
        return t + prof.duration, _wrap(yaw + d)

    def _move(self, t, pos, target, yaw, cruise, up_v, dn_v, lim):
        d = [target[k] - pos[k] for k in range(3)]
        length = math.sqrt(sum(x * x for x in d))
        if length < 1e-3:
            return t, pos
        u = [x / length for x in d]
        h, z = math.hypot(u[0], u[1]), abs(u[2])
        vz = up_v if u[2] < 0 else dn_v
        v = min(cruise / h if h > 1e-9 else math.inf, vz / z if z > 1e-9 else math.inf)
        a = min(lim.acc_hor_m_s2 / h if h > 1e-9 else math.inf, lim.acc_vert_m_s2 / z if z > 1e-9 else math.inf)
        j = lim.jerk_m_s3 / max(h, z)
        prof = _Profile1D(length, v, a, j)
        self.segments.append(Segment(t, prof.duration, "move", tuple(pos), tuple(target), yaw, yaw, prof))
        return t + prof.duration, tuple(target)

    def _check_tilt(self, source) -> float:
        """The tilt the reference asks for (acceleration against gravity), sampled at 20 Hz."""
        worst = 0.0
        n = int(self.duration_s * 20) + 1
        for k in range(n + 1):
            p = self.sample(k / 20.0)
            an, ae, ad = p.acc_ned_m_s2
            tilt = math.degrees(math.atan2(math.hypot(an, ae), G_M_S2 - ad))
            worst = max(worst, tilt)
        if worst > self.limits.max_tilt_deg + 0.5:
            raise MissionError(source, None, None, f"the reference would tilt the vehicle {worst:.1f}°, beyond "
                                                   f"max_tilt_deg {self.limits.max_tilt_deg:g}°")
        return worst

    # ---------------------------------------------------------------- sampling
    def sample(self, t_s: float) -> TrajectoryPoint:
        segs = self.segments
        k = bisect.bisect_right(self._t0s, t_s) - 1
        if k < 0:
            s = segs[0]
            return TrajectoryPoint(t_s=t_s, pos_ned_m=s.start, yaw_rad=_wrap(s.yaw0))
        s = segs[k]
        tau = t_s - s.t0
        if tau >= s.duration:
            return TrajectoryPoint(t_s=t_s, pos_ned_m=s.end, yaw_rad=_wrap(s.yaw1))
        if s.kind == "hold":
            return TrajectoryPoint(t_s=t_s, pos_ned_m=s.start, yaw_rad=_wrap(s.yaw0))
        p, v, a, j = s.profile.at(tau)
        if s.kind == "turn":
            sgn = 1.0 if s.yaw1 >= s.yaw0 else -1.0
            return TrajectoryPoint(t_s=t_s, pos_ned_m=s.start, yaw_rad=_wrap(s.yaw0 + sgn * p), yaw_rate_rad_s=sgn * v)
        L = s.profile.length
        u = [(s.end[i] - s.start[i]) / L for i in range(3)]
        return TrajectoryPoint(t_s=t_s, pos_ned_m=tuple(s.start[i] + u[i] * p for i in range(3)),
                               vel_ned_m_s=tuple(u[i] * v for i in range(3)), acc_ned_m_s2=tuple(u[i] * a for i in range(3)),
                               jerk_ned_m_s3=tuple(u[i] * j for i in range(3)), yaw_rad=_wrap(s.yaw0))

    def summary(self) -> dict[str, Any]:
        return {"items": self.total_items, "duration_s": self.duration_s, "max_tilt_deg": self.max_tilt_deg,
                "marks": [{"seq": m.seq, "kind": m.kind, "t_arrive_s": m.t_arrive,
                           "t_leave_s": None if math.isinf(m.t_leave) else m.t_leave} for m in self.marks]}


def plan_mission(items: list[MissionItem], home: Home, limits: MissionLimits, source, *,
                 start_ne_from_home_m: tuple[float, float] = (0.0, 0.0), start_yaw_rad: float = 0.0,
                 name: str | None = None, mission_id: int = 0) -> MissionTrajectory:
    """Items → checked local items → the reference. MissionError on anything that will not fly."""
    limits.check()
    loc = local_items(items, home, limits, source, start_ne_from_home_m)
    return MissionTrajectory(loc, limits, len(items), start_yaw_rad, name or f"mission {source} ({len(items)} items)",
                             source, mission_id)


# ------------------------------------------------------------------------------------- YAML waypoints
def waypoints_from_config(cfg: dict, source, prefix: str = "") -> MissionTrajectory:
    """The ``kind: waypoints`` trajectory of a YAML file (local frame, from the take-off point):

        kind: waypoints
        takeoff_alt_m: 3            # optional: a vertical take-off first (else to the first point's height)
        speed_m_s: 2                # optional cruise speed
        waypoints:                  # north_m, east_m, up_m; optional hold_s, yaw_deg
          - {north_m: 4, east_m: 0, up_m: 3, hold_s: 1}
        end: land                   # land (here, default) | rtl (back over the start, then land)
    """
    allowed = {"kind", "takeoff_alt_m", "speed_m_s", "waypoints", "end", "duration_s", "yaw_rad"}
    for k in cfg:
        if k not in allowed:
            raise ConfigError(source, f"{prefix}{k}", "unknown key for kind waypoints; allowed: " + ", ".join(sorted(allowed)))
    lim = MissionLimits()
    wps = cfg.get("waypoints")
    if not isinstance(wps, list) or not wps:
        raise ConfigError(source, f"{prefix}waypoints", "must be a non-empty list of {north_m, east_m, up_m}")
    items: list[LocalItem] = []
    seq = 0
    if cfg.get("speed_m_s") is not None:
        sp = cfg["speed_m_s"]
        if not (_num(sp) and 0.1 <= sp <= lim.max_speed_m_s):
            raise ConfigError(source, f"{prefix}speed_m_s", f"must be in [0.1, {lim.max_speed_m_s:g}] m/s, got {sp!r}")
        items.append(LocalItem(seq, "speed", speed_kind=1, speed_m_s=float(sp)))
        seq += 1
    if cfg.get("takeoff_alt_m") is not None:
        alt = cfg["takeoff_alt_m"]
        if not (_num(alt) and lim.min_alt_m <= alt <= lim.max_alt_m):
            raise ConfigError(source, f"{prefix}takeoff_alt_m", f"must be in [{lim.min_alt_m:g}, {lim.max_alt_m:g}] m, "
                                                                f"got {alt!r}")
        items.append(LocalItem(seq, "takeoff", up=float(alt)))
        seq += 1
    for i, w in enumerate(wps):
        key = f"{prefix}waypoints[{i}]"
        if not isinstance(w, dict):
            raise ConfigError(source, key, "must be a mapping {north_m, east_m, up_m[, hold_s, yaw_deg]}")
        extra = set(w) - {"north_m", "east_m", "up_m", "hold_s", "yaw_deg"}
        if extra:
            raise ConfigError(source, f"{key}.{sorted(extra)[0]}", "unknown key; allowed: north_m, east_m, up_m, hold_s, yaw_deg")
        vals = {}
        for k, lo, hi in (("north_m", lim.box_min_ne_m[0], lim.box_max_ne_m[0]),
                          ("east_m", lim.box_min_ne_m[1], lim.box_max_ne_m[1]),
                          ("up_m", lim.min_alt_m, lim.max_alt_m), ("hold_s", 0.0, lim.max_hold_s),
                          ("yaw_deg", -180.0, 360.0)):
            v = w.get(k, 0.0 if k == "hold_s" else None)
            if v is None and k == "yaw_deg":
                vals[k] = None
                continue
            if v is None:
                raise ConfigError(source, f"{key}.{k}", "is required")
            if not (_num(v) and math.isfinite(v) and lo <= v <= hi):
                raise ConfigError(source, f"{key}.{k}", f"must be in [{lo:g}, {hi:g}], got {v!r}")
            vals[k] = float(v)
        items.append(LocalItem(seq, "waypoint", n=vals["north_m"], e=vals["east_m"], up=vals["up_m"], hold_s=vals["hold_s"],
                               yaw_rad=None if vals["yaw_deg"] is None else math.radians(vals["yaw_deg"])))
        seq += 1
    end = cfg.get("end", "land")
    if end not in ("land", "rtl"):
        raise ConfigError(source, f"{prefix}end", f"{end!r} is not allowed; one of 'land', 'rtl'")
    items.append(LocalItem(seq, end, n=0.0 if end == "rtl" else math.nan, e=0.0 if end == "rtl" else math.nan))
    yaw0 = cfg.get("yaw_rad", 0.0) or 0.0
    return MissionTrajectory(items, lim.check(), len(items), float(yaw0), f"waypoints {source}", source)


# ------------------------------------------------------------------------------------- progress
@dataclass
class MissionProgress:
    """PX4's mission progress for a reference flown by the companion: the current item (the one
    being flown to, MISSION_CURRENT.seq), the items reached (MISSION_ITEM_REACHED), and the
    reference's clock, as PX4's navigator decides them: a position item is reached when the
    vehicle is within its acceptance radius (param2, else NAV_ACC_RAD) horizontally and
    NAV_MC_ALT_RAD vertically while it is the current item; commands without a position are
    reached as the reference passes them; LAND and RTL when the vehicle has landed.

    The reference waits at a position item until it is reached (PX4 does not go on to the next
    item before, and its hold time, param1, starts then): once the reference has arrived, its
    clock stops (``t_ref``) until the vehicle is within the acceptance. Unlike PX4, which waits
    for ever, it waits at most ``reach_timeout_s`` (a companion flight must end); then the item
    is reported missed (never "reached") and the reference goes on."""

    marks: list[Mark]
    total: int
    offset_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)   # trajectory frame → local frame
    reach_timeout_s: float = 30.0
    k: int = 0
    reached: list[int] = field(default_factory=list)
    missed: list[tuple[int, float]] = field(default_factory=list)
    closest_m: float = math.inf
    finished: bool = False
    #: the reference's time (the trajectory's clock less the waits at items not yet reached)
    t_ref: float = 0.0
    #: the total time the reference has waited so far [s]
    waited_s: float = 0.0
    _waited_here_s: float = 0.0
    _hit: set = field(default_factory=set)

    def __post_init__(self):
        if not (math.isfinite(self.reach_timeout_s) and self.reach_timeout_s >= 0.0):
            raise ValueError(f"reach_timeout_s must be finite and >= 0, got {self.reach_timeout_s!r}")

    @property
    def current_seq(self) -> int:
        if self.k < len(self.marks):
            return self.marks[self.k].seq
        return self.marks[-1].seq if self.marks else 0

    def update(self, t_traj: float, pos_ned_m, landed: bool = False) -> list[tuple[str, int, Any]]:
        """Advance on the trajectory's clock (seconds since it started) and the measured position
        (local NED); sets ``t_ref``, the time to sample the reference at, and returns the events:
        ("reached", seq, None), ("missed", seq, closest distance), ("current", seq, None)."""
        ev = []
        t = t_traj - self.waited_s
        while self.k < len(self.marks):
            m = self.marks[self.k]
            if m.kind == "speed":
                if t < m.t_arrive:
                    break
                ev += self._reach(m)
                continue
            if m.kind in ("land", "rtl"):
                if landed:
                    ev += self._reach(m)
                    self.finished = True
                break
            p = tuple(m.pos_ned_m[i] + self.offset_ned_m[i] for i in range(3))
            dh = math.hypot(pos_ned_m[0] - p[0], pos_ned_m[1] - p[1])
            dz = abs(pos_ned_m[2] - p[2])
            within = dh <= m.acceptance_m and dz <= m.alt_acceptance_m
            self.closest_m = min(self.closest_m, math.hypot(dh, dz))
            if within and t >= m.t_arrive - 5.0 and m.seq not in self._hit:
                ev.append(("reached", m.seq, None))
                self.reached.append(m.seq)
                self._hit.add(m.seq)       # the hold goes on until t_leave
                if t > m.t_arrive and self._waited_here_s > 0.0:
                    # reached while the reference waited: its hold (param1) starts now
                    self.waited_s += t - m.t_arrive
                    t = m.t_arrive
            if m.seq not in self._hit and t > m.t_arrive and math.isfinite(t_traj):
                wait = min(t - m.t_arrive, self.reach_timeout_s - self._waited_here_s)
                if wait > 0.0:
                    self._waited_here_s += wait
                    self.waited_s += wait
                    t -= wait
            if t >= m.t_leave and (m.seq in self._hit or self._waited_here_s >= self.reach_timeout_s
                                   or not math.isfinite(t_traj)):
                if m.seq not in self._hit:
                    ev.append(("missed", m.seq, self.closest_m))
                    self.missed.append((m.seq, self.closest_m))
                self._advance()
                ev.append(("current", self.current_seq, None))
                continue
            break
        if self.k >= len(self.marks):
            self.finished = True
        self.t_ref = t
        return ev

    def _reach(self, m: Mark):
        self.reached.append(m.seq)
        self._advance()
        return [("reached", m.seq, None), ("current", self.current_seq, None)]

    def _advance(self) -> None:
        self.k += 1
        self.closest_m = math.inf
        self._waited_here_s = 0.0

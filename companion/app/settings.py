"""The companion's configuration (configs/companion.yaml): schema, loading, CLI overrides.

Every value is checked before anything connects; a bad value is a :class:`ConfigError`
naming the file, the key and the allowed range, and ``companion fly`` exits 2.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

from ..config import ConfigError, Field, Schema, load_yaml, repo_root, resolve_config_path

OUTPUT_MODES = ("attitude", "rates", "actuators", "thrust_torque", "motors")

LINK_SCHEMA = Schema(
    {
        "url": Field("str", default="udpin://0.0.0.0:14540",
                     doc="connection string: udpin://, udpout://, tcpin://, tcpout://, serial:///dev/ttyX:BAUD"),
        "source_system": Field("int", default=1, min=1, max=255,
                               doc="our MAVLink system id (a companion shares the vehicle's)"),
        "source_component": Field("int", default=191, min=1, max=255,
                                  doc="our component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER)"),
        "target_system": Field("int", default=0, min=0, max=255, doc="0 = the first PX4 autopilot heard"),
        "heartbeat_timeout_s": Field("float", default=10.0, min=0.1, max=600.0),
        "command_timeout_s": Field("float", default=1.0, min=0.01, max=30.0,
                                   doc="wait for a COMMAND_ACK before retrying"),
        "command_retries": Field("int", default=3, min=0, max=20),
        "heartbeat_rate_hz": Field("float", default=1.0, min=0.1, max=10.0,
                                   doc="rate of our own HEARTBEAT (PX4 tracks onboard components by it)"),
        "signing_key_file": Field("str", default=None, doc="32-byte MAVLink 2 signing key (raw or hex), optional"),
        "tlog": Field("bool", default=True, doc="record the MAVLink traffic as <log>/flight.tlog"),
        "tlog_control_rate_hz": Field("float", default=10.0, min=0.0, max=1000.0,
                                      doc="the control-rate streams (those asked faster, and the setpoints) "
                                          "kept in the .tlog at about this rate (1 frame in round(rate / "
                                          "this)); every frame of the rest; their values at the full rate "
                                          "are in signals.mcap; 0 = every frame"),
    }
)

# Stream rates (Hz) asked with SET_MESSAGE_INTERVAL. 0 = leave the autopilot's default.
STREAM_SCHEMA = Schema(
    {
        "ATTITUDE": Field("float", default=250.0, min=0.0, max=1000.0),
        "HIGHRES_IMU": Field("float", default=250.0, min=0.0, max=1000.0),
        "LOCAL_POSITION_NED": Field("float", default=250.0, min=0.0, max=1000.0),
        "EXTENDED_SYS_STATE": Field("float", default=10.0, min=0.0, max=100.0),
        "HEARTBEAT": Field("float", default=10.0, min=0.0, max=100.0,
                           doc="faster heartbeats make a pilot's mode change visible sooner"),
        "SYS_STATUS": Field("float", default=2.0, min=0.0, max=100.0),
        "BATTERY_STATUS": Field("float", default=1.0, min=0.0, max=100.0),
    }
)

LOOP_SCHEMA = Schema(
    {
        "trigger": Field("str", default="attitude", choices=("attitude", "timer"),
                         doc="run a cycle on each new ATTITUDE, or on a fixed-rate timer"),
        "rate_hz": Field("float", default=250.0, min=1.0, max=1000.0),
        "sync_inputs": Field("str", default="auto", choices=("auto", "on", "off"),
                             doc="with trigger attitude, wait until IMU and position of the attitude's "
                                 "instant are in; auto = on for the HIL bridge (one clock per instant), "
                                 "off for PX4, whose streams are not sampled together"),
        "sync_grace_s": Field("float", default=0.02, min=0.0, max=0.1,
                              doc="how long a cycle waits for the rest of its instant's data"),
        "stream_check_s": Field("float", default=1.0, min=0.1, max=30.0,
                                doc="vehicle-time window over which stream rates are verified"),
        "stream_rate_tolerance": Field("float", default=0.5, min=0.0, max=1.0,
                                       doc="a stream below (1 - tolerance) x min(asked rate, the rate its "
                                           "source updates at on the autopilot) is flown with a warning"),
        "stream_min_hz": Field(Schema({
            "ATTITUDE": Field("float", default=100.0, min=0.0, max=1000.0),
            "HIGHRES_IMU": Field("float", default=100.0, min=0.0, max=1000.0),
            "LOCAL_POSITION_NED": Field("float", default=50.0, min=0.0, max=1000.0),
        }), doc="what the controller needs, whatever the autopilot can give: slower is refused"),
        "prestream_s": Field("float", default=1.5, min=0.1, max=30.0,
                             doc="vehicle seconds of setpoints streamed before asking for OFFBOARD"),
        "status_period_s": Field("float", default=1.0, min=0.05, max=60.0),
    }
)

GEOFENCE_SCHEMA = Schema(
    {
        "min_ned_m": Field("vec", default=(-30.0, -30.0, -20.0), length=3, min=-1e4, max=1e4),
        "max_ned_m": Field("vec", default=(30.0, 30.0, 1.0), length=3, min=-1e4, max=1e4),
    },
    check=lambda d, src, prefix: _check_box(d, src, prefix),
)


def _check_box(d: dict, src: Any, prefix: str) -> None:
    for i, axis in enumerate("xyz"):
        if d["min_ned_m"][i] >= d["max_ned_m"][i]:
            raise ConfigError(src, f"{prefix}min_ned_m[{i}]",
                              f"{axis}: min {d['min_ned_m'][i]} must be below max {d['max_ned_m'][i]}")


SAFETY_SCHEMA = Schema(
    {
        "input_max_age_s": Field("float", default=0.1, min=0.001, max=5.0,
                                 doc="attitude, IMU or position older than this triggers the safe action"),
        "max_tilt_deg": Field("float", default=45.0, min=5.0, max=89.0),
        "geofence": Field(GEOFENCE_SCHEMA),
        "observer_unhealthy_max_s": Field("float", default=0.5, min=0.0, max=60.0,
                                          doc="how long the observer may stay on its fallback before the safe action"),
        "action": Field("str", default="hold", choices=("hold", "land"),
                        doc="safe action: ask PX4 to hold (AUTO_LOITER) or land (AUTO_LAND)"),
        "autopilot_params": Field("str", default="check", choices=("check", "accept"),
                                  doc="check: before arming, read the PX4 parameters the companion's model depends "
                                      "on and refuse (exit 4) if they do not fit the vehicle "
                                      "(companion.autopilot_fit); accept: fly anyway, each misfit logged as a "
                                      "warning (fly --accept-autopilot-params)"),
        "start_tolerance_m": Field("float", default=1.0, min=0.0, max=100.0,
                                   doc="refuse to take off if the vehicle moved more than this during the "
                                       "pre-take-off checks, or the trajectory starts higher than this"),
        "start_tilt_max_deg": Field("float", default=20.0, min=1.0, max=45.0,
                                    doc="refuse to take off if the vehicle stands tilted more than this (on "
                                        "its side, on a slope): arming it would flip it"),
    }
)

FLIGHT_SCHEMA = Schema(
    {
        "arming": Field("str", default="auto", choices=("auto", "pilot"),
                        doc="auto: the companion asks OFFBOARD and arms; pilot: wait for the pilot to do both"),
        "scenario": Field("str", default="nominal", doc="scenario name/path whose trajectory and duration are flown"),
        "trajectory": Field("str", default=None, doc="trajectory YAML (overrides the scenario's)"),
        "mission": Field("str", default=None,
                         doc="fly a mission: 'vehicle' (downloaded from the autopilot) or a QGroundControl .plan "
                             "(overrides trajectory and scenario; docs/companion.md, Missions)"),
        "duration_s": Field("float", default=None, min=0.0, min_exclusive=True, max=3600.0,
                            doc="time on the trajectory before landing (default: the trajectory's)"),
        "anchor_heading": Field("bool", default=True,
                                doc="offset the reference yaw by the vehicle's heading at take-off (the "
                                    "trajectory's position is always anchored at the take-off point)"),
        "takeoff": Field("str", default="auto", choices=("auto", "none", "climb"),
                         doc="climb (= auto, the default, on PX4 and on the bridge alike): a take-off phase "
                             "first (companion.takeoff): a vertical minimum-jerk climb of takeoff_height_m "
                             "over takeoff_time_s to the trajectory's first point, a hold until settled "
                             "there, then the trajectory's clock starts (event trajectory_start) and it is "
                             "flown that much higher; none: the trajectory starts on the ground at once and "
                             "its reference runs away while the vehicle lifts off"),
        "takeoff_height_m": Field("float", default=1.0, min=0.0, max=100.0),
        "takeoff_time_s": Field("float", default=3.0, min=0.5, max=120.0),
        "takeoff_settle_radius_m": Field("float", default=0.15, min=0.01, max=10.0,
                                         doc="settled: low-passed position within this of the first point "
                                             "(and speed < 0.2 m/s) for 1 s"),
        "takeoff_timeout_s": Field("float", default=15.0, min=0.0, max=600.0,
                                   doc="after the climb: start the trajectory even if not settled"),
        "land_detector": Field("str", default="auto", choices=("auto", "autopilot", "heuristic"),
                               doc="on the ground or in the air, for the controller's take-off rules: the "
                                   "autopilot's landed state (EXTENDED_SYS_STATE), the controller's own "
                                   "heuristic, or auto = the autopilot's on PX4, the heuristic on the bridge"),
        "pilot_wait_s": Field("float", default=120.0, min=0.0, max=3600.0),
        "land_speed_m_s": Field("float", default=0.7, min=0.05, max=3.0),
        "landed_hold_s": Field("float", default=0.5, min=0.0, max=10.0,
                               doc="keep idle setpoints this long after touchdown before disarming"),
        "land_timeout_s": Field("float", default=30.0, min=1.0, max=600.0),
        "end_wait_s": Field("float", default=5.0, min=0.0, max=600.0,
                            doc="after a takeover or safe action, keep monitoring this long (vehicle s)"),
    }
)

# How a mission becomes a reference (companion.mission.MissionLimits; the horizontal box and the
# ceiling are the geofence's)
MISSION_SCHEMA = Schema(
    {
        "cruise_speed_m_s": Field("float", default=3.0, min=0.1, max=15.0, doc="horizontal speed between waypoints"),
        "max_speed_m_s": Field("float", default=8.0, min=0.1, max=15.0, doc="a DO_CHANGE_SPEED above is refused"),
        "up_speed_m_s": Field("float", default=1.5, min=0.1, max=5.0),
        "down_speed_m_s": Field("float", default=1.0, min=0.1, max=3.0),
        "acc_hor_m_s2": Field("float", default=2.0, min=0.1, max=8.0),
        "acc_vert_m_s2": Field("float", default=1.5, min=0.1, max=5.0),
        "jerk_m_s3": Field("float", default=4.0, min=0.1, max=50.0),
        "max_tilt_deg": Field("float", default=25.0, min=1.0, max=60.0,
                              doc="the reference's tilt; acc_hor_m_s2 must fit within it"),
        "yaw_rate_deg_s": Field("float", default=45.0, min=1.0, max=360.0),
        "min_alt_m": Field("float", default=0.5, min=0.1, max=100.0, doc="lowest item altitude above home"),
        "acceptance_radius_m": Field("float", default=2.0, min=0.05, max=100.0,
                                     doc="NAV_ACC_RAD: an item reached within this (param2 = 0)"),
        "alt_acceptance_m": Field("float", default=0.8, min=0.05, max=100.0, doc="NAV_MC_ALT_RAD"),
        "reach_timeout_s": Field("float", default=30.0, min=0.0, max=600.0,
                                 doc="the reference waits this long at an item not yet reached, then it is missed"),
        "max_home_offset_m": Field("float", default=5.0, min=0.0, max=1000.0,
                                   doc="the vehicle must stand this close to home (altitudes are above home)"),
    }
)

CONTROLLER_SCHEMA = Schema(
    {
        "name": Field("str", default="ndi_ftsmc", doc="a name in companion.control.registry.CONTROLLERS"),
        "output": Field("str", default="rates", choices=OUTPUT_MODES),
        "gains": Field("str", default=None, doc="gains file (name in configs/gains or path); default: the controller's"),
        "vehicle": Field("str", default="f450", doc="vehicle model the controller uses (configs/vehicle)"),
    }
)

COMPANION_SCHEMA = Schema(
    {
        "link": Field(LINK_SCHEMA),
        "streams": Field(STREAM_SCHEMA),
        "loop": Field(LOOP_SCHEMA),
        "controller": Field(CONTROLLER_SCHEMA),
        "flight": Field(FLIGHT_SCHEMA),
        "safety": Field(SAFETY_SCHEMA),
        "mission": Field(MISSION_SCHEMA),
        "log": Field(Schema({
            "dir": Field("str", default="logs/companion/{time}",
                         doc="log directory; {time} becomes the UTC start time"),
            "truth": Field("str", default=None,
                           doc="the bridge's truth log (sim-bridge run --log) for the honest metric"),
            "plots": Field("bool", default=True),
            "evaluate": Field("bool", default=True,
                              doc="score the log (metrics.json, flight.npz) after the landing; off for long "
                                  "flights on a small computer (an hour's log needs ~1 GB): companion plot LOGDIR later"),
        })),
    }
)

DEFAULT_CONFIG = repo_root() / "configs" / "companion.yaml"


def load_settings(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Load companion.yaml (or the defaults), apply dotted-key overrides, validate."""
    if path is None:
        path = DEFAULT_CONFIG
    path = Path(path)
    if not path.exists() and path.parent == Path(".") and not path.suffix:
        path = repo_root() / "configs" / f"{path.name}.yaml"     # a bare name: configs/<name>.yaml
    data = load_yaml(path)
    data = copy.deepcopy(data)
    for dotted, value in (overrides or {}).items():
        if value is None:
            continue
        node = data
        parts = dotted.split(".")
        for p in parts[:-1]:
            if node.get(p) is None:
                node[p] = {}
            if not isinstance(node[p], dict):
                raise ConfigError(path, p, "must be a mapping")
            node = node[p]
        node[parts[-1]] = value
    return COMPANION_SCHEMA.validate(data, source=path)


def load_link_file(path: str | Path) -> dict[str, Any]:
    """A configs/links/*.yaml file: a partial ``link:`` section (plus optional ``streams:``, and
    ``loop:`` for a link whose rates set the loop's, as PX4's uXRCE-DDS bridge does)."""
    p = resolve_config_path(path, "links")
    data = load_yaml(p)
    extra = [k for k in data if k not in ("link", "streams", "loop")]
    if extra:
        raise ConfigError(p, extra[0], "unknown key; a link file has 'link' and optionally 'streams' and 'loop'")
    LINK_SCHEMA.validate(data.get("link") or {}, source=p, prefix="link.")
    STREAM_SCHEMA.validate(data.get("streams") or {}, source=p, prefix="streams.")
    LOOP_SCHEMA.validate(data.get("loop") or {}, source=p, prefix="loop.")
    return data

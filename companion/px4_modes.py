"""PX4's flight modes as MAVLink carries them (PX4 v1.15 ``px4_custom_mode.h``): one place
for the companion and the bridge. These are PX4's own values, not in MAVLink's dialect.

custom_mode = main_mode << 16 | sub_mode << 24; OFFBOARD = 6 << 16 = 393216. A HEARTBEAT
carries it with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED; MAV_CMD_DO_SET_MODE takes (main, sub) as
param2 / param3.
"""

from __future__ import annotations

MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED, MAIN_RATTITUDE = \
    1, 2, 3, 4, 5, 6, 7, 8
SUB_AUTO_READY, SUB_AUTO_TAKEOFF, SUB_AUTO_LOITER, SUB_AUTO_MISSION, SUB_AUTO_RTL, SUB_AUTO_LAND = 1, 2, 3, 4, 5, 6
SUB_AUTO_RTGS, SUB_AUTO_FOLLOW_TARGET, SUB_AUTO_PRECLAND = 7, 8, 9

MAIN_NAMES = {MAIN_MANUAL: "MANUAL", MAIN_ALTCTL: "ALTCTL", MAIN_POSCTL: "POSCTL", MAIN_AUTO: "AUTO",
              MAIN_ACRO: "ACRO", MAIN_OFFBOARD: "OFFBOARD", MAIN_STABILIZED: "STABILIZED",
              MAIN_RATTITUDE: "RATTITUDE"}
AUTO_SUB_NAMES = {SUB_AUTO_READY: "READY", SUB_AUTO_TAKEOFF: "TAKEOFF", SUB_AUTO_LOITER: "LOITER",
                  SUB_AUTO_MISSION: "MISSION", SUB_AUTO_RTL: "RTL", SUB_AUTO_LAND: "LAND", SUB_AUTO_RTGS: "RTGS",
                  SUB_AUTO_FOLLOW_TARGET: "FOLLOW_TARGET", SUB_AUTO_PRECLAND: "PRECLAND"}

#: mode name → (main, sub)
MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (MAIN_MANUAL, 0),
    "ALTCTL": (MAIN_ALTCTL, 0),
    "POSCTL": (MAIN_POSCTL, 0),
    "AUTO_READY": (MAIN_AUTO, SUB_AUTO_READY),
    "AUTO_TAKEOFF": (MAIN_AUTO, SUB_AUTO_TAKEOFF),
    "AUTO_LOITER": (MAIN_AUTO, SUB_AUTO_LOITER),
    "AUTO_MISSION": (MAIN_AUTO, SUB_AUTO_MISSION),
    "AUTO_RTL": (MAIN_AUTO, SUB_AUTO_RTL),
    "AUTO_LAND": (MAIN_AUTO, SUB_AUTO_LAND),
    "ACRO": (MAIN_ACRO, 0),
    "OFFBOARD": (MAIN_OFFBOARD, 0),
    "STABILIZED": (MAIN_STABILIZED, 0),
}
_BY_PAIR = {v: k for k, v in MODES.items()}

#: PX4 names users see in QGC
DISPLAY = {"MANUAL": "Manual", "ALTCTL": "Altitude", "POSCTL": "Position", "AUTO_READY": "Ready",
           "AUTO_TAKEOFF": "Takeoff", "AUTO_LOITER": "Hold", "AUTO_MISSION": "Mission", "AUTO_RTL": "Return",
           "AUTO_LAND": "Land", "ACRO": "Acro", "OFFBOARD": "Offboard", "STABILIZED": "Stabilized"}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def custom_mode(name: str) -> int:
    main, sub = MODES[name]
    return px4_custom_mode(main, sub)


def mode_from_custom(custom: int) -> str | None:
    return _BY_PAIR.get(((custom >> 16) & 0xFF, (custom >> 24) & 0xFF))


def px4_mode_name(custom: int) -> str:
    """A readable name for any custom_mode ("AUTO_LOITER", "OFFBOARD", "MAIN9" ...)."""
    main = (custom >> 16) & 0xFF
    sub = (custom >> 24) & 0xFF
    name = MAIN_NAMES.get(main, f"MAIN{main}")
    if main == MAIN_AUTO:
        name += "_" + AUTO_SUB_NAMES.get(sub, f"SUB{sub}")
    return name


def is_offboard(custom: int) -> bool:
    return ((custom >> 16) & 0xFF) == MAIN_OFFBOARD


def mode_from_command(main: int, sub: int) -> str | None:
    """DO_SET_MODE's param2/param3. AUTO with sub 0 is PX4's "auto" → Hold (loiter)."""
    if main == MAIN_AUTO and sub == 0:
        return "AUTO_LOITER"
    if main != MAIN_AUTO:
        sub = 0
    return _BY_PAIR.get((main, sub))


#: PX4's vehicle_status.nav_state → the custom_mode its MAVLink HEARTBEAT shows (PX4 v1.15
#: ``get_px4_custom_mode`` in commander/px4_custom_mode.h); what the DDS link reports
_NAV_STATE_MODE = {
    0: (MAIN_MANUAL, 0), 1: (MAIN_ALTCTL, 0), 2: (MAIN_POSCTL, 0), 3: (MAIN_AUTO, SUB_AUTO_MISSION),
    4: (MAIN_AUTO, SUB_AUTO_LOITER), 5: (MAIN_AUTO, SUB_AUTO_RTL), 6: (MAIN_POSCTL, 2), 10: (MAIN_ACRO, 0),
    12: (MAIN_AUTO, SUB_AUTO_LAND), 13: (MAIN_MANUAL, 0), 14: (MAIN_OFFBOARD, 0), 15: (MAIN_STABILIZED, 0),
    17: (MAIN_AUTO, SUB_AUTO_TAKEOFF), 18: (MAIN_AUTO, SUB_AUTO_LAND), 19: (MAIN_AUTO, SUB_AUTO_FOLLOW_TARGET),
    20: (MAIN_AUTO, SUB_AUTO_PRECLAND), 21: (MAIN_POSCTL, 1),
}


def nav_state_custom_mode(nav_state: int) -> int:
    """The HEARTBEAT custom_mode of PX4's nav_state (an unknown one: MAIN<n + 100>, named so
    that px4_mode_name shows it is not a mode we know)."""
    main, sub = _NAV_STATE_MODE.get(int(nav_state), (100 + int(nav_state) & 0xFF, 0))
    return px4_custom_mode(main, sub)

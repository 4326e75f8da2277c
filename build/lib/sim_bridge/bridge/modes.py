"""PX4's custom modes as the HEARTBEAT carries them (px4_custom_mode.h).

custom_mode = main_mode << 16 | sub_mode << 24; OFFBOARD = 6 << 16 = 393216.
"""

from __future__ import annotations

MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
SUB_AUTO_READY, SUB_AUTO_TAKEOFF, SUB_AUTO_LOITER, SUB_AUTO_MISSION, SUB_AUTO_RTL, SUB_AUTO_LAND = 1, 2, 3, 4, 5, 6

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

#: modes the bridge flies (the others are refused: no RC, no mission in a HIL session)
FLOWN = frozenset({"ALTCTL", "POSCTL", "AUTO_TAKEOFF", "AUTO_LOITER", "AUTO_RTL", "AUTO_LAND", "OFFBOARD",
                   "STABILIZED"})

#: PX4 names users see in QGC
DISPLAY = {"MANUAL": "Manual", "ALTCTL": "Altitude", "POSCTL": "Position", "AUTO_READY": "Ready",
           "AUTO_TAKEOFF": "Takeoff", "AUTO_LOITER": "Hold", "AUTO_MISSION": "Mission", "AUTO_RTL": "Return",
           "AUTO_LAND": "Land", "ACRO": "Acro", "OFFBOARD": "Offboard", "STABILIZED": "Stabilized"}

#: COM_OBL_RC_ACT value → mode (6 Terminate and 7 Disarm are actions, not modes)
OFFBOARD_LOSS_ACTIONS = {0: "POSCTL", 1: "ALTCTL", 2: "STABILIZED", 3: "AUTO_RTL", 4: "AUTO_LAND", 5: "AUTO_LOITER"}


def custom_mode(name: str) -> int:
    main, sub = MODES[name]
    return (main << 16) | (sub << 24)


def mode_from_custom(custom: int) -> str | None:
    main = (custom >> 16) & 0xFF
    sub = (custom >> 24) & 0xFF
    return _BY_PAIR.get((main, sub))


def mode_from_command(main: int, sub: int) -> str | None:
    """DO_SET_MODE's param2/param3. AUTO with sub 0 is PX4's "auto" → Hold (loiter)."""
    if main == MAIN_AUTO and sub == 0:
        return "AUTO_LOITER"
    if main != MAIN_AUTO:
        sub = 0
    return _BY_PAIR.get((main, sub))

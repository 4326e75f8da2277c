"""The bridge's view of PX4's modes: which it flies and what an offboard loss switches to.
The encoding itself (px4_custom_mode.h) is companion.px4_modes, shared with the companion.
"""

from __future__ import annotations

from companion.px4_modes import (  # noqa: F401  (the bridge's modules import them from here)
    DISPLAY,
    MAIN_ACRO,
    MAIN_ALTCTL,
    MAIN_AUTO,
    MAIN_MANUAL,
    MAIN_OFFBOARD,
    MAIN_POSCTL,
    MAIN_STABILIZED,
    MODES,
    SUB_AUTO_LAND,
    SUB_AUTO_LOITER,
    SUB_AUTO_MISSION,
    SUB_AUTO_READY,
    SUB_AUTO_RTL,
    SUB_AUTO_TAKEOFF,
    custom_mode,
    mode_from_command,
    mode_from_custom,
)

#: modes the bridge flies (the others are refused: no RC in a HIL session)
FLOWN = frozenset({"ALTCTL", "POSCTL", "AUTO_TAKEOFF", "AUTO_LOITER", "AUTO_MISSION", "AUTO_RTL", "AUTO_LAND", "OFFBOARD",
                   "STABILIZED"})

#: modes PX4 does not arm in (mode_util's mode_req_prevent_arming, v1.15: Return, Land,
#: Descend, Termination, Follow, Precision land, Orbit) and those that intend a take-off: asked
#: for by the user they do not become the mode PX4 returns to once disarmed
#: (UserModeIntention::_nav_state_after_disarming); the failsafes never change that mode
NOT_KEPT_AFTER_DISARM = frozenset({"AUTO_RTL", "AUTO_LAND", "DESCEND", "TERMINATION", "AUTO_FOLLOW_TARGET",
                                   "AUTO_PRECLAND", "ORBIT", "AUTO_TAKEOFF", "AUTO_VTOL_TAKEOFF"})

#: COM_OBL_RC_ACT value → mode (6 Terminate and 7 Disarm are actions, not modes)
OFFBOARD_LOSS_ACTIONS = {0: "POSCTL", 1: "ALTCTL", 2: "STABILIZED", 3: "AUTO_RTL", 4: "AUTO_LAND", 5: "AUTO_LOITER"}


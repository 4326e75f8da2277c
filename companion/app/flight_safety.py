"""Who has the vehicle: the pilot's or the autopilot's takeover, a stop request, the safe action
after a safety trip.
"""

from __future__ import annotations

from .flight_defs import (
    COMMANDING,
    EXIT_ENDED_BY_TAKEOVER_OR_SAFETY,
    EXIT_OK,
    FLYING,
    MAV_RESULT_NAMES,
)
from .telemetry import MAIN_AUTO, MAV_LANDED_STATE_ON_GROUND, SUB_LAND, SUB_LOITER


class TakeoverAndSafety:
    """Who has the vehicle."""

    def _check_takeover(self) -> None:
        t = self.telem
        ph = self.phase
        if ph == "LAND" and not t.armed and (t.landed_state == MAV_LANDED_STATE_ON_GROUND
                                             or self._autopilot_disarmed_on_landing()):
            # PX4 auto-disarmed on its own touchdown verdict before our rule saw it: the touchdown
            # is still a touchdown in the log (LANDED), then the flight is done
            by = ("PX4's land detector (landed_state on ground)" if t.landed_state == MAV_LANDED_STATE_ON_GROUND
                  else f"PX4's auto-disarm on landing ({getattr(self.link, 'disarm_reason', '')})")
            self.event("landed", f"touchdown declared by {by}, before the companion's own touchdown rule")
            self.set_phase("LANDED")
            self._finish_landed()
        elif ph in FLYING:
            if not t.offboard:
                self._taken_over(f"mode changed to {t.mode_name} (pilot or autopilot took over)")
            elif not t.armed:
                why = getattr(self.link, "disarm_reason", "")
                self._taken_over("vehicle disarmed by the pilot or the autopilot"
                                 + (f" (PX4's disarm reason: {why})" if why else ""))
        elif ph == "LANDED":
            if not t.armed:
                self._finish_landed()
            elif not t.offboard:
                self._taken_over(f"mode changed to {t.mode_name} after touchdown")
        elif ph == "ARMING" and not t.offboard:
            self._taken_over(f"mode changed to {t.mode_name} before arming")

    def _autopilot_disarmed_on_landing(self) -> bool:
        """On a link without PX4's land detector (uXRCE-DDS, PX4 v1.15) PX4 says why it
        disarmed: its auto-disarm on its own touchdown verdict (COM_DISARM_LAND) is a landing,
        not a takeover."""
        return bool(getattr(self.link, "disarmed_on_landing", False))

    def request_stop(self, why: str = "signal") -> None:
        """SIGINT/SIGTERM: in the air, hand the vehicle to PX4's safe action; else just end."""
        first = not self._stop_requested
        self._stop_requested = True
        self.event("stop", f"{why} received")
        if first and self.phase in FLYING | {"LANDED", "ARMING"} and self.telem.armed:
            self._safe_action(f"stopped by {why}")
            return
        self.end_reason = self.end_reason or f"stopped by {why}"
        if self.exit_code == EXIT_OK:
            self.exit_code = EXIT_ENDED_BY_TAKEOVER_OR_SAFETY
        if self.phase in COMMANDING or self.phase in ("TAKEN_OVER", "HELD"):
            self.set_phase("DONE")
            self._wakeup("stop")
        elif self._main_task is not None:
            self._main_task.cancel()

    def _taken_over(self, why: str) -> None:
        # Synchronous, inside the receive callback: no setpoint can leave after this.
        self.set_phase("TAKEN_OVER")
        self.end_reason = why
        self.exit_code = EXIT_ENDED_BY_TAKEOVER_OR_SAFETY
        self.event("takeover", why + "; companion stopped commanding and will not take control back")

    def _safe_action(self, reason: str, force: str | None = None) -> None:
        # while landing, "hold" would park the vehicle in the air: PX4 finishes the landing
        action = force or ("land" if self.phase == "LAND" else self.cfg["safety"]["action"])
        self.safety.count(reason)
        self.set_phase("HELD")
        self.end_reason = f"safety: {reason}"
        self.exit_code = EXIT_ENDED_BY_TAKEOVER_OR_SAFETY
        main, sub, name = (MAIN_AUTO, SUB_LOITER, "HOLD (AUTO_LOITER)") if action == "hold" else \
            (MAIN_AUTO, SUB_LAND, "LAND (AUTO_LAND)")
        self.event("safety", f"{reason}; asking PX4 for {name}; companion stopped commanding",
                   action=action)
        self._spawn(self._safe_mode(main, sub, name))

    async def _safe_mode(self, main: int, sub: int, name: str) -> None:
        # the watch after the hand-over lasts at least until this is answered (or its retries
        # are spent): over a link that was just lost, the retry is what gets through
        self._safe_mode_pending = True
        try:
            res = await self.set_mode(main, sub)
        finally:
            self._safe_mode_pending = False
        self.event("safety", f"{name} request: {MAV_RESULT_NAMES.get(res, 'no answer')}")

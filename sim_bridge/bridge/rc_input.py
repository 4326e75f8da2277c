"""The pilot's RC as PX4 v1.15 takes it: a receiver (a stick script or a recorded stick file),
RC_CHANNELS_OVERRIDE over MAVLink, and what PX4's ``rc_update``, ``manual_control`` and
``commander`` make of them.

* Receiver: ``rc_track`` (companion.rc.StickTrack: vehicle time since the bridge started, or
  since the vehicle first armed with ``time_from: armed``) gives the PWM channels every control
  period, as a receiver on the Pixhawk's RC port.
* RC_CHANNELS_OVERRIDE (mavlink_receiver ``handle_message_rc_channels_override``): target
  system ours or 0; a channel of UINT16_MAX (and, for channels 9-18, 0) is ignored and reads
  0 µs, as in PX4. While overrides keep coming (within COM_RC_LOSS_T) they are the RC input;
  then the receiver again. (PX4 has both as input_rc publishers; one source here.)
* COM_RC_IN_MODE 0, 2, 3 use RC input; 1 (joystick only) and 4 (none, the bridge's default)
  ignore it. The sticks need RC_MAP_ROLL/PITCH/YAW/THROTTLE set, and RC_CHAN_CNT > 0 (rc_update
  marks manual_control_input valid only then, ``_rc_calibrated``; QGC's calibration writes it):
  without it PX4 has no manual control at all (measured on PX4 v1.15.3 SITL: input_rc and
  manual_control_switches follow the receiver, manual_control_setpoint is never published, the
  mode switch does nothing), but the kill switch still blocks arming (health_and_arming_checks
  reads manual_control_switches: "Preflight Fail: Kill switch engaged").
* Mode switch (manual_control ``processSwitches``): the slot (RC_MAP_FLTMODE, 6 slots) asks
  for COM_FLTMODE<slot> when it *changes*; before the first switch state and while disarmed
  the current slot is applied; -1 = unassigned. The request goes through the commander's rules
  (an armed switch to Offboard without a setpoint stream is refused).
* Kill switch (RC_MAP_KILL_SW, RC_KILLSWITCH_TH): on → motors off at once (commander's
  manual lockdown, "Kill-switch engaged"), off → back; after COM_KILL_DISARM s on, disarmed.
  Arming is refused while it is on.
* Stick gestures (MAN_ARM_GESTURE): throttle < −0.8 and yaw > 0.9 (disarm: yaw < −0.9) with
  the right stick centred (|roll|, |pitch| < 0.1) held COM_RC_ARM_HYST ms.
* Stabilized flies the sticks as PX4's (companion.rc.StabilizedReference).
* RC_CHANNELS telemetry (the stream PX4 sends from input_rc): the channels as received.

Not emulated: RC loss failsafe (NAV_RCL_ACT), the arm switch, stick override of auto modes
(COM_RC_OVERRIDE), MANUAL_CONTROL (joystick).
"""

from __future__ import annotations

from companion.rc import (
    FLTMODE_MODES,
    StabilizedReference,
    rc_map_from_params,
    stabilized_params_from,
    sticks_from_pwm,
    sticks_mapped,
)

from .px4_defs import M

UINT16_MAX = 65535
RSSI_MAX = 255


class RcInput:
    """PX4's RC input path (a mixin of EmulatedPx4)."""

    def _rc_setup(self, track=None) -> None:
        self.rc_track = track
        self.rc_pwm: list[int] | None = None       # the channels PX4 has now (None: no RC)
        self.rc_sticks = None                       # companion.rc.Sticks, when used
        self.rc_switch_kill = False                 # the kill switch as rc_update reads it (even unused)
        self._rc_armed_at_us = None                 # when the vehicle first armed (time_from: armed)
        self.rc_source: str | None = None           # "receiver" | "override" | None
        self.killed = False
        self._kill_since_us = 0
        self._override: tuple[list[int], int] | None = None   # (channels, vehicle time)
        self._rc_prev = None                        # (slot, kill) of the last switch state
        self._gesture = {"arm": None, "disarm": None}
        self._rc_map = None
        self._stab = None
        self._stab_mode_prev = None
        self.rc_counters = {"overrides": 0, "overrides_ignored": 0, "mode_switches": 0, "kills": 0}
        self.params.on_change.append(self._rc_param_changed)

    def _rc_param_changed(self, name: str, value) -> None:
        if name.startswith(("RC", "MPC_MAN", "MPC_THR")):
            self._rc_map = None
            self._stab = None

    # -------------------------------------------------------------- incoming
    def _on_rc_channels_override(self, link, msg):
        if msg.target_system not in (0, self.sysid):
            self.rc_counters["overrides_ignored"] += 1
            return None
        vals = []
        for i in range(18):
            v = int(getattr(msg, f"chan{i + 1}_raw", UINT16_MAX))
            vals.append(0 if v == UINT16_MAX or (i > 7 and v == 0) else v)
        n = 18
        while n > 0 and vals[n - 1] == 0:
            n -= 1
        self._override = (vals[:max(n, 1)], self.t_us)
        self.rc_counters["overrides"] += 1
        return None

    # -------------------------------------------------------------- each period
    def _rc_update(self) -> None:
        """Before the period is flown: the channels PX4 has, the switches, the gestures."""
        p = self.params
        now = self.t_us
        pwm, src = None, None
        ov = self._override
        if ov is not None and now - ov[1] <= p["COM_RC_LOSS_T"] * 1e6:
            pwm, src = ov[0], "override"
        elif self.rc_track is not None:
            if self.armed and self._rc_armed_at_us is None:
                self._rc_armed_at_us = now
            armed_at = self._rc_armed_at_us * 1e-6 if self._rc_armed_at_us is not None else None
            pwm, src = self.rc_track.pwm_at(self.rc_track.track_time(now * 1e-6, armed_at)), "receiver"
        self.rc_pwm, self.rc_source = pwm, src
        if self._rc_map is None:
            self._rc_map = rc_map_from_params(lambda n: p[n] if n in p else None)
        rc_map = self._rc_map
        self.rc_switch_kill = bool(pwm is not None and rc_map.kill and sticks_from_pwm(pwm, rc_map).kill)
        used = pwm is not None and int(p["COM_RC_IN_MODE"]) in (0, 2, 3) and sticks_mapped(rc_map) \
            and int(p["RC_CHAN_CNT"]) > 0
        if not used:
            self.rc_sticks = None
            self._rc_prev = None          # PX4: no reaction to switch changes while RC is not in use
            self._gesture = {"arm": None, "disarm": None}
            self._kill_timer(now)
            return
        s = sticks_from_pwm(pwm, rc_map)
        self.rc_sticks = s
        slot = s.mode_slot if rc_map.mode else None
        kill = s.kill if rc_map.kill else False
        prev = self._rc_prev
        if prev is not None:
            if slot != prev[0]:
                self._mode_slot(slot)
            if kill != prev[1]:
                self._kill(kill)
        elif not self.armed:
            self._mode_slot(slot)         # "directly initialize mode using RC switch but only before arming"
        self._rc_prev = (slot, kill)
        if int(p["MAN_ARM_GESTURE"]):
            self._gestures(s, now)
        self._kill_timer(now)

    def _mode_slot(self, slot) -> None:
        if slot is None:
            return
        mode = FLTMODE_MODES.get(int(self.params[f"COM_FLTMODE{slot}"]))
        if mode is None or mode == self.mode:
            return
        self.rc_counters["mode_switches"] += 1
        self._request_mode(mode)

    def _kill(self, on: bool) -> None:
        if on == self.killed:
            return
        self.killed = on
        if on:
            self.rc_counters["kills"] += 1
            self._kill_since_us = self.t_us
            self.statustext("Kill-switch engaged", M.MAV_SEVERITY_CRITICAL)
        else:
            self.statustext("Kill-switch disengaged", M.MAV_SEVERITY_INFO)

    def _kill_timer(self, now: int) -> None:
        if self.killed and self.armed and now - self._kill_since_us >= self.params["COM_KILL_DISARM"] * 1e6:
            self._disarm("Disarmed by kill switch")

    def _gestures(self, s, now: int) -> None:
        centred = abs(s.roll) < 0.1 and abs(s.pitch) < 0.1
        for name, on in (("arm", s.throttle < -0.8 and s.yaw > 0.9 and centred),
                         ("disarm", s.throttle < -0.8 and s.yaw < -0.9 and centred)):
            since = self._gesture[name]
            if not on:
                self._gesture[name] = None
                continue
            if since is None:
                self._gesture[name] = since = now
            if since >= 0 and now - since >= int(self.params["COM_RC_ARM_HYST"]) * 1000:
                self._gesture[name] = -1      # once per gesture
                if name == "arm" and not self.armed:
                    reason = self.arm_check()
                    if reason is not None:
                        self.statustext(reason, M.MAV_SEVERITY_CRITICAL)
                    else:
                        self._arm()
                elif name == "disarm" and self.armed:
                    # PX4: in the air only in a mode whose thrust is the pilot's (Stabilized)
                    if self.landed or self.mode == "STABILIZED":
                        self._disarm("Disarmed by stick gesture")
                    else:
                        self.statustext("Disarming denied: not landed", M.MAV_SEVERITY_CRITICAL)

    # -------------------------------------------------------------- Stabilized on the sticks
    def _stabilized_from_sticks(self, meas):
        """The attitude setpoint PX4's Stabilized makes of the sticks, or None (no RC)."""
        if self.rc_sticks is None:
            self._stab_mode_prev = None
            return None
        from companion.messages import AttitudeTarget

        if self._stab is None:
            p = self.params
            self._stab = StabilizedReference(stabilized_params_from(lambda n: p[n] if n in p else None),
                                             meas.euler_rad[2])
        if self._stab_mode_prev != self._mode_t0_us:
            self._stab.reset(meas.euler_rad[2])       # the heading setpoint starts where the vehicle points
            self._stab_mode_prev = self._mode_t0_us
        q, thrust, yaw_rate = self._stab.update(self.rc_sticks, self.period_us * 1e-6, meas.euler_rad[2])
        return AttitudeTarget(q=q, thrust_norm=thrust, yaw_rate_ff_rad_s=yaw_rate)

    # -------------------------------------------------------------- telemetry
    def _rc_channels_message(self):
        pwm = self.rc_pwm
        if pwm is None:
            return False       # PX4 sends RC_CHANNELS only while it has RC input
        ch = [UINT16_MAX] * 18
        for i, v in enumerate(pwm[:18]):
            ch[i] = max(0, min(UINT16_MAX, int(v)))
        return M.MAVLink_rc_channels_message(self.time_boot_ms, len(pwm), *ch, RSSI_MAX - 1)

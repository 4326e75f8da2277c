"""On the ground: the pre-stream, OFFBOARD and arming (or the pilot's), the start checks, the
anchor and the start of the flight.
"""

from __future__ import annotations

import math

from ..frames import tilt_rad
from ..messages import Measurement, TrajectoryPoint
from ..takeoff import Takeoff, TakeoffSettings
from ..trajectories import Anchor, AnchoredTrajectory
from .flight_defs import (
    CLOCK_RATE_TOLERANCE,
    CLOCK_SETTLE_MAX_S,
    COMMANDING,
    EXIT_REFUSED,
    FLYING,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    PRESTREAM_SLACK_S,
    FlightRefused,
)
from .telemetry import MAIN_OFFBOARD, MAV_LANDED_STATE_ON_GROUND


class GroundPhases:
    """On the ground."""

    # ---------------------------------------------------------- on the ground
    def _ground_cycle(self, meas: Measurement, now: float, age: float, tb_ms: int) -> None:
        self._ground_step(meas)
        if self.phase in FLYING:
            # take-off: the controller's first cycle is on the measurement it was reset with
            # (trajectory time 0), as in the in-process runner
            self._fly_cycle(meas, now, age, tb_ms)
        elif self.phase in COMMANDING:
            if self.phase == "PRESTREAM":
                # answers to new instants only (not the watchdog's repeats), so that the
                # pre-stream is the same length in vehicle time however the machine is loaded
                self._prestream_sent += 1
            self._send(self._idle, tb_ms)
            self._log_row(meas, None, None, self._idle, now, age, sent=True)

    def _link_clock_unsettled(self, waited_s: float) -> bool:
        """Whether the pre-stream waits on: the link's vehicle clock (a link with a
        clock_rate_error: uXRCE-DDS) runs off the local clock by more than CLOCK_RATE_TOLERANCE,
        for at most CLOCK_SETTLE_MAX_S. The stream checks count samples in vehicle time; PX4's
        DDS stamps slewing while its time sync converges again read 75 Hz for 100 and refused a
        flight on PX4 SITL (tests/test_px4_companion.py, the motors flight)."""
        rate_error = getattr(self.link, "clock_rate_error", None)
        err = rate_error() if rate_error is not None else None
        if err is None or err <= CLOCK_RATE_TOLERANCE:
            if self._clock_wait_said:
                self.event("streams", f"the autopilot's sample times settled after {waited_s:.1f} s"
                           + (f" ({err:.1%} off the local clock)" if err is not None else ""))
                self._clock_wait_said = False
            return False
        if waited_s >= CLOCK_SETTLE_MAX_S:
            self.event("warning", f"the autopilot's sample times still run {err:.0%} off the local clock "
                                  f"after {waited_s:.1f} s: the stream checks judge them as they are")
            self._clock_wait_said = False
            return False
        if not self._clock_wait_said:
            self.event("streams", f"the autopilot's sample times run {err:.0%} off the local clock (PX4's "
                                  f"uXRCE-DDS time sync converging again): pre-streaming on until they "
                                  f"settle, at most {CLOCK_SETTLE_MAX_S:g} s")
            self._clock_wait_said = True
        return True

    def _ground_step(self, meas: Measurement) -> None:
        t = self.telem
        phase = self.phase
        if self._phase_t0_vehicle is None:
            self._phase_t0_vehicle = meas.t_s
        elapsed = meas.t_s - self._phase_t0_vehicle
        if phase == "PRESTREAM":
            # counted in answered instants and ended at a vehicle time (below), never in
            # wall time, so a lockstep start is the same whichever process started first
            need = max(self.cfg["loop"]["prestream_s"], self.cfg["loop"]["stream_check_s"])
            if self._prestream_end_s is None:
                # At least need − PRESTREAM_SLACK_S of streaming, and not before vehicle time
                # `need`: a lockstep simulator that starts at 0 may have taken a step or two
                # before our first answer (its t = 0 samples lost before we listened, a kick),
                # and this ends the pre-stream at the same instant whatever those were, so
                # the flight meets the same seeded noise every time.
                self._prestream_end_s = max(need, meas.t_s + need - PRESTREAM_SLACK_S)
            if (self._prestream_sent >= math.ceil((need - PRESTREAM_SLACK_S) * self.cfg["loop"]["rate_hz"])
                    and meas.t_s >= self._prestream_end_s - 1e-6):
                if self._link_clock_unsettled(meas.t_s - self._prestream_end_s):
                    return
                try:
                    self._verify_streams()
                    self._check_start(meas)
                except FlightRefused as exc:
                    self.end_reason = str(exc)
                    self.exit_code = EXIT_REFUSED
                    self.event("refused", str(exc))
                    self.set_phase("DONE")
                    return
                if t.armed and t.offboard:
                    self._start_flight(meas)
                elif self.cfg["flight"]["arming"] == "auto":
                    if t.armed:
                        self._refuse("the vehicle is already armed and not in OFFBOARD; the companion "
                                     "will not take control of an armed vehicle by itself")
                        return
                    self.set_phase("OFFBOARD_REQ")
                    self._seq_send(MAV_CMD_DO_SET_MODE, 1.0, float(MAIN_OFFBOARD), 0.0)
                else:
                    self.set_phase("WAIT_PILOT")
                    self.event("info", "waiting for the pilot to arm and switch to OFFBOARD")
        elif phase == "WAIT_PILOT":
            if t.armed and t.offboard:
                try:
                    self._check_start(meas)     # the pilot may hand over anywhere
                except FlightRefused as exc:
                    self._safe_action(f"handed over away from the trajectory's start: {exc}")
                    return
                self._start_flight(meas)
            elif elapsed > self.cfg["flight"]["pilot_wait_s"]:
                self._refuse(f"the pilot did not arm and switch to OFFBOARD within "
                             f"{self.cfg['flight']['pilot_wait_s']:g} s")
        elif phase == "OFFBOARD_REQ":
            # Decisions are taken here, in the cycle, on what the messages say (not on when a
            # task wakes up), so a lockstep flight is the same every time.
            if t.offboard:
                self.set_phase("ARMING")
                self._seq_send(MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            else:
                self._seq_check("OFFBOARD")
        elif phase == "ARMING":
            if t.armed and t.offboard:
                self._start_flight(meas)
            else:
                self._seq_check("arming")
        elif phase == "LANDED":
            if not t.armed:
                self._finish_landed()
            elif elapsed >= self.cfg["flight"]["landed_hold_s"]:
                if self._seq_cmd is None:
                    self._seq_send(MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
                else:
                    self._seq_check("disarm", fatal=False)

    def _check_start(self, meas: Measurement) -> None:
        """The vehicle must stand still and level where the pre-take-off checks found it, and
        the trajectory must start on the ground. Not the EKF origin: the trajectory is anchored
        at the take-off point (:class:`~companion.trajectories.Anchor`)."""
        tol = self.cfg["safety"]["start_tolerance_m"]
        p0 = self.base_trajectory.sample(0.0).pos_ned_m
        if abs(p0[2]) > tol:
            raise FlightRefused(f"the trajectory starts {-p0[2]:.2f} m above the ground (its down = "
                                f"{p0[2]:g} m at t = 0; the take-off is from the ground, limit "
                                f"safety.start_tolerance_m = {tol:g} m)")
        roll, pitch = meas.euler_rad[0], meas.euler_rad[1]
        tilt = math.degrees(tilt_rad(roll, pitch))
        tilt_max = self.cfg["safety"]["start_tilt_max_deg"]
        if not tilt <= tilt_max:                   # NaN too
            # a vehicle on its side (PX4 SIH's F450, dropped by a landing, lay at 59 deg; PX4
            # armed it when asked) flips when its motors spin up
            raise FlightRefused(f"the vehicle stands tilted {tilt:.1f} deg (roll {math.degrees(roll):.1f}, pitch "
                                f"{math.degrees(pitch):.1f} deg; limit safety.start_tilt_max_deg = {tilt_max:g}): "
                                f"it must stand upright and level to take off")
        s, p = self._prestream_pos, self._pos_filtered
        if s is None or p is None:
            raise FlightRefused("no position before take-off")
        d = math.dist(s, p)
        if d > tol:
            raise FlightRefused(f"the vehicle moved {d:.2f} m since the pre-take-off checks began "
                                f"(NED {tuple(round(v, 2) for v in s)} -> {tuple(round(v, 2) for v in p)} m, "
                                f"filtered; limit safety.start_tolerance_m = {tol:g} m): it must stand "
                                f"still on the ground to take off")

    def _start_flight(self, meas: Measurement) -> None:
        self.controller.reset(meas)
        self.safety.reset()
        lift = self._takeoff_lift_m
        # a take-off phase first (flight.takeoff, companion.takeoff: a vertical climb to the
        # trajectory's first point lifted `lift`, a hold until settled), then the trajectory's
        # clock starts (event "trajectory_start"; until then t_traj_s counts from the climb's end)
        fl = self.cfg["flight"]
        self._takeoff_t0 = meas.t_s
        self._t0 = meas.t_s + (fl["takeoff_time_s"] if lift > 0.0 else 0.0)
        self._z_ground = self._z_filtered     # averaged over the pre-stream on the ground
        # The take-off point: north/east and heading as measured now, the position the
        # controller flies on (PX4's EKF wanders by 0.1-0.2 m on the ground, so a filtered
        # point would start the flight with that error, anchored at a place the estimate has
        # already left); the ground height the mean measured height of the last 0.5 s (noise
        # on the height, as the paper's σ 0.14 m, is averaged out). On the bridge's exact,
        # noise-free start this is that point to the bit: the reference is then the configured
        # trajectory unchanged.
        zs = [z for _, z in self._z_window] or [meas.pos_ned_m[2]]
        # (equal samples give that value exactly, which a float sum divided back need not)
        z_anchor = zs[0] if min(zs) == max(zs) else math.fsum(zs) / len(zs)
        self.anchor = Anchor(meas.pos_ned_m[0], meas.pos_ned_m[1], z_anchor, meas.euler_rad[2],
                             self.base_trajectory.sample(0.0), keep_heading=self.cfg["flight"]["anchor_heading"],
                             lift_m=lift)
        self.trajectory = AnchoredTrajectory(self.base_trajectory, self.anchor)
        self.safety.set_origin(self.anchor.north_m, self.anchor.east_m, self.anchor.ground_down_m)
        a = self.anchor
        self.event("anchor", f"trajectory anchored at the take-off point NED ({a.north_m:.3f}, {a.east_m:.3f}, "
                             f"{a.ground_down_m:.3f}) m, heading {math.degrees(a.yaw_rad):.2f} deg: reference = "
                             f"trajectory + ({a.offset_ned_m[0]:.3f}, {a.offset_ned_m[1]:.3f}, "
                             f"{a.offset_ned_m[2]:.3f}) m, yaw + {math.degrees(a.yaw_offset_rad):.2f} deg"
                             + (f", after a {lift:g} m vertical take-off" if lift > 0.0 else ""),
                   **a.as_dict())
        self._seq_cmd = None
        if lift > 0.0:
            self._takeoff = Takeoff(self.trajectory.sample(0.0), a.ground_down_m, meas.t_s,
                                    TakeoffSettings(height_m=lift, climb_time_s=fl["takeoff_time_s"],
                                                    settle_radius_m=fl["takeoff_settle_radius_m"],
                                                    timeout_s=fl["takeoff_timeout_s"]))
        self.set_phase("TAKEOFF" if lift > 0.0 else "FLY")
        self.event("flight", f"flying {getattr(self.trajectory, 'name', type(self.trajectory).__name__)} "
                             f"for {self.duration_s:g} s with {self.controller.name} ({self.output})")

    def _stalled_on_ground(self, meas: Measurement, ref: TrajectoryPoint) -> bool:
        """With the autopilot's land detector (PX4): PX4 says it is on the ground, or, landing,
        the reference descends at the full land speed 0.2 m below the vehicle and the vehicle
        does not descend (in the air it follows at that speed; at the start of the descent the
        reference is slower, so a vehicle lagging there is not taken for one on the ground: it
        was, once, and the idle setpoints dropped it from 1 m). Why: PX4 SIH's EKF height
        drifted 0.2-0.3 m over a 20 s flight and kept drifting on the ground, so "back at the
        take-off height" never came, the landing was not seen and the observer, outside its
        free-flight model in ground contact, tripped the safety before PX4's detector spoke."""
        if not self._use_autopilot_landed or ref is None:
            return False
        if self.telem.landed_state == MAV_LANDED_STATE_ON_GROUND:
            return True
        # "does not descend": v_down < 0.25 m/s; SIH's EKF has also shown a vehicle sitting on
        # the ground at minimum thrust "rising" at 0.4 m/s
        return (ref.vel_ned_m_s[2] >= 0.9 * self.cfg["flight"]["land_speed_m_s"]
                and ref.pos_ned_m[2] - meas.pos_ned_m[2] > 0.2 and meas.vel_ned_m_s[2] < 0.25)

"""In the air: the reference (take-off climb, the trajectory, the landing), the flying cycle,
estimator heading resets, touchdown and the end on the ground.
"""

from __future__ import annotations

import math
import time

from ..messages import Measurement, TrajectoryPoint, elapsed_s
from .flight_defs import GROUND_HOLD_M, HEADING_RESET_DEG, LAND_BELOW_M, LAND_CREEP_M_S
from .safety import observer_healthy
from .telemetry import MAV_LANDED_STATE_ON_GROUND


class AirbornePhases:
    """In the air."""

    # ---------------------------------------------------------- in the air
    def _reference(self, meas: Measurement) -> TrajectoryPoint:
        if self.phase == "TAKEOFF":
            to = self._takeoff
            if not to.update(meas):
                return to.reference(meas.t_s)
            # airborne and settled at the trajectory's first point: its clock starts now
            self._t0 = to.trajectory_start_s
            rep = to.report()
            self.event("trajectory_start",
                       f"trajectory started {rep['trajectory_start_s']:.2f} s after the take-off began"
                       + (" (not settled: take-off timeout)" if rep["timed_out"] else ", settled at its first point")
                       + (f"; lift-off after {rep['liftoff_s']:.2f} s" if rep["liftoff_s"] is not None else "")
                       + f", overshoot {rep['overshoot_m']:.3f} m, peak tilt {rep['peak_tilt_deg']:.1f} deg "
                         "(as measured)", **rep)
            self.set_phase("FLY")
        t_traj = elapsed_s(meas.t_s, self._t0)
        if self.phase == "FLY":
            # --mission: the reference waits at a waypoint until PX4's acceptance test passes
            t_traj = self._mission_clock(meas, t_traj)
        if self.phase == "FLY" and t_traj >= self.duration_s:
            self._land_from = self.trajectory.sample(self.duration_s)
            self._land_t0 = meas.t_s
            self._land_creep_tau = None
            self.set_phase("LAND")
        if self.phase == "FLY":
            return self.trajectory.sample(t_traj)
        return self._land_reference(elapsed_s(meas.t_s, self._land_t0), t_traj)

    def _land_reference(self, tau: float, t_traj: float) -> TrajectoryPoint:
        """LAND: from the trajectory's last point, brake to rest and go down at land_speed to
        LAND_BELOW_M below the take-off height, then on down at LAND_CREEP_M_S until the
        touchdown is seen (so the vehicle settles with the thrust reduced and the landed
        detection takes over, and a vehicle whose height estimate has drifted low, still in the
        air there, goes on down to the ground instead of hovering over it: _check_landed).
        Braking and the descent are smoothstep blends (3u² − 2u³ of the velocity), so the
        reference's velocity and acceleration have no steps — a step at 5 m would be a jolt the
        controller answers with a tilt: braking peaks at 1 m/s² over at least 1.5 s, the
        descent speed comes in over 2 s."""
        lf = self._land_from
        v_land = self.cfg["flight"]["land_speed_m_s"]
        (px, py, pz), (vx, vy, vz0) = lf.pos_ned_m, lf.vel_ned_m_s
        T = max(1.5, 1.5 * math.hypot(vx, vy) / 1.0)
        u = min(1.0, tau / T)
        k_pos = T * (u - u ** 3 + 0.5 * u ** 4)            # ∫ (1 − s) dτ
        k_vel = 1.0 - (3 * u * u - 2 * u ** 3)
        k_acc = -6 * u * (1 - u) / T
        Tr = 2.0
        w = min(1.0, tau / Tr)
        dv = v_land - vz0
        if tau < Tr:
            z = pz + vz0 * tau + dv * Tr * (w ** 3 - 0.5 * w ** 4)
            vz = vz0 + dv * (3 * w * w - 2 * w ** 3)
            az = dv * 6 * w * (1 - w) / Tr
        else:
            z = pz + vz0 * Tr + dv * Tr * 0.5 + v_land * (tau - Tr)
            vz, az = v_land, 0.0
        z_end = self._z_ground + LAND_BELOW_M
        if z >= z_end:
            if self._land_creep_tau is None:
                self._land_creep_tau = tau
            z, vz, az = z_end + LAND_CREEP_M_S * (tau - self._land_creep_tau), LAND_CREEP_M_S, 0.0
        return TrajectoryPoint(t_s=t_traj, pos_ned_m=(px + vx * k_pos, py + vy * k_pos, z),
                               vel_ned_m_s=(vx * k_vel, vy * k_vel, vz),
                               acc_ned_m_s2=(vx * k_acc, vy * k_acc, az), yaw_rate_rad_s=0.0,
                               yaw_rad=lf.yaw_rad)

    def _fly_cycle(self, meas: Measurement, now: float, age: float, tb_ms: int) -> None:
        ref = self._reference(meas)
        if self._fault.due("runaway", meas.t_s - self._takeoff_t0):   # --test-fault only
            if self._fault.announce():
                self._fault_event()
            self._send(self._fault.runaway_setpoint(), tb_ms)
            self.guard.cycle(meas, None)
            return
        bad = self.safety.check_measurement(meas)
        if bad:
            self._safe_action(bad)
            return
        if self._use_autopilot_landed and self.telem.landed_state:
            # PX4's land detector, not the controller's heuristic: on PX4 SIH the EKF's
            # velocity on the ground is 0.1-0.3 m/s of noise, which the heuristic (|v| > 0.1
            # m/s = airborne) took for a lift-off at t = 0, so the controller banked the
            # vehicle on the ground (docs/companion.md, "PX4 SIH").
            set_landed = getattr(self.controller, "set_landed", None)
            if set_landed is not None:
                set_landed(self.telem.landed_state == MAV_LANDED_STATE_ON_GROUND)
        try:
            out = self.controller.update(meas, ref)
        except Exception as exc:   # noqa: BLE001 - the numerical core must not take the process down
            self._safe_action(f"controller raised {type(exc).__name__}: {exc}")
            return
        touchdown = self.phase == "LAND" and (self._z_filtered > self._z_ground - 0.5
                                              or self._stalled_on_ground(meas, ref))
        healthy = observer_healthy(out)
        reason = "" if healthy else self._observer_reason()
        if self._healthy and not healthy:
            self.event("observer", f"observer unhealthy: {reason}")
        self._healthy = healthy
        bad = self.safety.check_output(out, meas.t_s, check_observer=not touchdown, observer_reason=reason)
        if bad:
            self._safe_action(bad)
            return
        self._send(out.setpoint, tb_ms)
        self.guard.cycle(meas, out)
        sent = time.perf_counter()
        st = self.stats
        st.commanded += 1
        st.cycle_us.append((sent - now) * 1e6)
        st.latency_us.append((sent - self._pending_att_local) * 1e6)
        self._last_ref, self._last_out = ref, out
        self._track_err_m = math.dist(ref.pos_ned_m, meas.pos_ned_m)
        self._log_row(meas, ref, out, out.setpoint, now, age, sent=True, cycle_us=(sent - now) * 1e6,
                      latency_us=(sent - self._pending_att_local) * 1e6)
        self._mission_cycle(meas, ref)             # --mission: MISSION_CURRENT / ITEM_REACHED (flight_mission.py)
        if self.phase == "LAND":
            self._check_landed(meas)

    def _observer_reason(self) -> str:
        """The observer's health monitor's reason for its trip, "" if it has none."""
        return str(getattr(getattr(self.controller, "observer", None), "reason", "") or "no reason given")

    def _check_heading_reset(self, prev: Measurement, meas: Measurement, dt: float) -> None:
        """An estimator heading reset: the measured yaw steps by more than HEADING_RESET_DEG
        beyond what the gyro turned in one sample (PX4 SIH's EKF2 realigned its heading by
        10 deg, in one 4 ms sample, about 1 m after take-off). Shift the reference's heading
        by the same step, as PX4's own position control applies the EKF's heading-reset delta
        to its yaw setpoint, instead of yawing the vehicle back to the old heading."""
        a = self.anchor
        if a is None or not self.cfg["flight"]["anchor_heading"]:
            return
        d_meas = math.remainder(meas.euler_rad[2] - prev.euler_rad[2], 2.0 * math.pi)
        # yaw rate from the body rates (ψ̇ = (q sφ + r cφ)/cθ), over the sample
        phi, th = meas.euler_rad[0], meas.euler_rad[1]
        g = meas.gyro_frd_rad_s
        c_th = math.cos(th)
        if not (math.isfinite(d_meas) and all(math.isfinite(v) for v in g)) or abs(c_th) < 0.2:
            return
        step = d_meas - (g[1] * math.sin(phi) + g[2] * math.cos(phi)) / c_th * dt
        if abs(step) <= math.radians(HEADING_RESET_DEG):
            return
        a.yaw_offset_rad = math.remainder(a.yaw_offset_rad + step, 2.0 * math.pi)
        if self._land_from is not None:
            lf = self._land_from
            self._land_from = TrajectoryPoint(t_s=lf.t_s, pos_ned_m=lf.pos_ned_m, vel_ned_m_s=lf.vel_ned_m_s,
                                              acc_ned_m_s2=lf.acc_ned_m_s2, jerk_ned_m_s3=lf.jerk_ned_m_s3,
                                              yaw_rad=math.remainder(lf.yaw_rad + step, 2.0 * math.pi),
                                              yaw_rate_rad_s=lf.yaw_rate_rad_s)
        to = self._takeoff
        if self.phase == "TAKEOFF" and to is not None and not to.done:
            # the take-off's hold heading too: without it a reset in the climb (PX4 SIH: -12.5 deg
            # 4.6 s in) was yawed back during the climb and again, the other way, when the
            # trajectory (shifted) started: a 15 deg yaw error over serial
            to.shift_heading(step)
        obs = getattr(self.controller, "observer", None)
        if obs is not None:
            obs.shift_heading(step)       # nor is it a yaw rate to the rate observer
        self.heading_resets.append((meas.t_s, step))
        self.event("heading_reset", f"the autopilot's heading stepped by {math.degrees(step):.2f} deg in one "
                                    f"sample (an estimator reset, not a turn): reference yaw shifted with it",
                   step_rad=step, yaw_offset_rad=a.yaw_offset_rad)

    def _check_landed(self, meas: Measurement) -> None:
        t = self.telem
        fl = self.cfg["flight"]
        z = self._z_filtered
        low = z > self._z_ground - 0.15
        # held up: at rest with the reference (which goes on down, _land_reference) at least
        # GROUND_HOLD_M below it. The height alone is no touchdown: PX4 SIH's EKF2 drifted 0.85 m
        # in one DDS flight, reading the take-off height with the vehicle 0.6 m up, and "contact"
        # cut the motors there (the vehicle fell and lay at 59 deg for the next flight)
        ref = self._last_ref
        held = (ref is not None and ref.pos_ned_m[2] - z > GROUND_HOLD_M
                and abs(meas.vel_ned_m_s[2]) < 0.25)
        near = (low and held) or self._stalled_on_ground(meas, ref)
        # PX4's own verdict is the authority on PX4 (it disarms on it); on the bridge it must
        # agree with the height
        px4_landed = t.landed_state == MAV_LANDED_STATE_ON_GROUND and (low or self._use_autopilot_landed)
        # On the ground the controller only winds up against it (its reference is below the
        # ground); with actuator setpoints the mixer's desaturation can even lift the vehicle
        # off again. So contact (within 5 cm of the take-off height, held up) ends the descent at once.
        contact = z > self._z_ground - 0.05 and held
        if px4_landed or near or contact:
            if self._landed_since is None:
                self._landed_since = meas.t_s
            if px4_landed or contact or meas.t_s - self._landed_since >= fl["landed_hold_s"]:
                self.event("landed", f"touchdown at NED z {z:.2f} m, filtered (measured "
                                     f"{meas.pos_ned_m[2]:.2f} m, landed_state {t.landed_state})")
                self._seq_cmd = None
                self.set_phase("LANDED")
                return
        else:
            self._landed_since = None
        if meas.t_s - self._land_t0 > fl["land_timeout_s"]:
            self._safe_action(f"not landed after {fl['land_timeout_s']:g} s", force="land")

    def _finish_landed(self) -> None:
        self.set_phase("DONE")
        self.end_reason = "landed and disarmed"
        self._wakeup("done")

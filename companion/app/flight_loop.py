"""The control loop: what wakes a cycle (ATTITUDE and the rest of its instant, the grace timer,
the watchdog, a timer), the cycle itself, the setpoint it sends and the row it logs.
"""

from __future__ import annotations

import asyncio
import gc
import math
import time
from typing import Any

from ..messages import elapsed_s, stamp_ms
from .flight_defs import ANCHOR_HEIGHT_WINDOW_S, COMMANDING, FLYING
from .setpoints import send_setpoint, setpoint_fields


class ControlLoop:
    """The control loop."""

    def _maybe_trigger(self) -> None:
        if self.cfg["loop"]["trigger"] != "attitude":
            return
        t = self._pending_att_t
        if t <= self._last_cycle_att_t:
            return
        if self._instant_incomplete():
            self._arm_grace()
            return
        self._wakeup("attitude")

    def _instant_incomplete(self) -> bool:
        """A new ATTITUDE has come but the synced streams (IMU, position) of its instant not yet."""
        t = self._pending_att_t
        if t <= self._last_cycle_att_t:
            return False
        tol = 0.0011   # time_boot_ms has 1 ms resolution
        return bool((self._sync_imu and self.telem.imu.t_vehicle_s < t - tol)
                    or (self._sync_pos and self.telem.position.t_vehicle_s < t - tol))

    def _arm_grace(self) -> None:
        # the rest of this instant's data is probably in the next datagram; don't wait long
        if self._grace_handle is None and self._loop is not None:
            self._grace_handle = self._loop.call_later(self._sync_grace_s, self._grace_hop, 4)

    def _grace_hop(self, hops: int) -> None:
        # Timers run after the I/O of their loop iteration, and a datagram transport reads one
        # datagram per iteration: give datagrams already waiting in the socket a few
        # iterations to come in before the cycle runs without them.
        if hops > 0 and self._loop is not None:
            self._grace_handle = self._loop.call_soon(self._grace_hop, hops - 1)
            return
        self._wakeup("grace")

    def _wakeup(self, reason: str) -> None:
        w = self._wake
        if w is not None and not w.done():
            self._wake_reason = reason
            w.set_result(None)

    # ------------------------------------------------------------------ the loop
    async def _control_loop(self) -> None:
        self.set_phase("PRESTREAM")
        # Everything built so far (modules, controller, observer weights) is long-lived: move it
        # out of the collector's sight so a collection in the 250 Hz loop has little to walk.
        gc.collect()
        gc.freeze()
        self._cycles_feed_watchdog = True
        loop = self._loop
        timer = self.cfg["loop"]["trigger"] == "timer"
        next_tick = time.perf_counter()
        self._end_deadline_local = math.inf
        while self.phase not in ("DONE",):
            self._wake = loop.create_future()
            if timer:
                next_tick += self.period_s
                delay = next_tick - time.perf_counter()
                if delay < -self.period_s:
                    self.stats.misses += 1
                    next_tick = time.perf_counter()
                    delay = 0.0
                h = loop.call_later(max(0.0, delay), self._wakeup, "timer")
            else:
                # watchdog: wake even without new attitude, to check input ages
                h = loop.call_later(1.5 * self.period_s, self._wakeup, "timeout")
            await self._wake
            h.cancel()
            if self._wake_reason == "timeout" and self._grace_handle is not None and self._instant_incomplete():
                # The rest of this instant (IMU, position) is on its way and the grace timer
                # is running: the watchdog must not run the cycle on the previous instant's
                # data (it would command on a position one step old).
                continue
            if self._grace_handle is not None:
                self._grace_handle.cancel()
                self._grace_handle = None
            self._cycle(self._wake_reason)
            t_air = self.telem.attitude.t_vehicle_s - self._takeoff_t0 if self.phase in FLYING else -math.inf
            if self._fault.due("block", t_air) and self._fault.announce():     # --test-fault only
                self._fault_event()
                self._fault.block()
            if self._fault.due("slow", t_air):                                 # --test-fault only
                if self._fault.announce():
                    self._fault_event()
                self._fault.slow()
            self.notifier.loop_alive()
            if self._fault.due("hang", t_air) and self._fault.announce():      # --test-fault only
                self._fault_event()
                await asyncio.Event().wait()     # never set: the loop stops, the other tasks go on
            if self.phase in ("TAKEN_OVER", "HELD") and self._monitor_done():
                break

    def _monitor_done(self) -> bool:
        # After handing control back we only watch: until disarmed, or end_wait_s passed
        # (vehicle time, or the same in wall time if the vehicle's clock stopped).
        t = self.telem
        wait = self.cfg["flight"]["end_wait_s"]
        if getattr(self, "_safe_mode_pending", False):
            return False
        if not t.armed:
            return True
        if self._phase_t0_vehicle is not None and t.attitude.t_vehicle_s - self._phase_t0_vehicle >= wait:
            return True
        return time.perf_counter() - self._phase_t0_local >= wait

    def _cycle(self, reason: str) -> None:
        now = time.perf_counter()
        t = self.telem
        st = self.stats
        phase = self.phase
        new_data = t.attitude.t_vehicle_s > self._last_cycle_att_t
        if reason in ("timeout", "grace") and not new_data:
            st.timeouts += 1
        elif reason == "grace":
            st.grace_cycles += 1
        if phase not in COMMANDING:
            return
        if not t.have_all():
            if phase == "PRESTREAM":
                # also starts a lockstep bridge; stamped with the latest instant seen, so
                # that a lockstep bridge steps once for it however many kicks go out
                self._send(self._idle, stamp_ms(t.attitude.t_vehicle_s) if t.attitude.count else 0)
            return
        age, which = t.max_input_age_s(now)
        if phase in FLYING:
            bad = self.safety.check_inputs(age, which)
            if bad:
                self._safe_action(bad + self._link_diagnosis(now))
                return
        if not new_data and phase in FLYING:
            # Nothing new to act on: a repeated command would add a lockstep step, and with the
            # timer trigger the controller would step on a repeated measurement (its dt clamped
            # to 0.1 ms: the observer and the integrators advanced on nothing new). At 1 kHz on a
            # loaded machine 35 % of the timer's ticks did, and the flight diverged to the tilt
            # limit (docs/performance.md). The tick is counted and skipped.
            if self.cfg["loop"]["trigger"] == "timer":
                st.stale_ticks += 1
            return
        if not new_data and self.cfg["loop"]["trigger"] == "attitude":
            self._send(self._idle, stamp_ms(t.attitude.t_vehicle_s))
            return
        # one cycle on fresh data
        if self._last_cycle_local is not None:
            iv = now - self._last_cycle_local
            st.intervals_s.append(iv)
            if iv > 1.5 * self.period_s and phase in FLYING and self.cfg["loop"]["trigger"] == "timer":
                st.misses += 1
        self._last_cycle_local = now
        self._last_cycle_att_t = t.attitude.t_vehicle_s
        st.cycles += 1
        meas = t.measurement()
        if phase in FLYING and self._fault.due("heightdrift", meas.t_s - self._takeoff_t0):   # --test-fault only
            if self._fault.announce():
                self._fault_event()
            meas = self._fault.drifted(meas, meas.t_s - self._takeoff_t0)
        prev = self._last_meas
        self._last_meas = meas
        dt = elapsed_s(meas.t_s, prev.t_s) if prev is not None else 0.0
        if not 0.0 <= dt <= 0.1:
            self._height_filter.reset()
            dt = 0.0
        self._pos_filtered = self._height_filter.update(meas.pos_ned_m, meas.vel_ned_m_s, dt)
        self._z_filtered = self._pos_filtered[2]
        if phase == "PRESTREAM" and self._prestream_pos is None:
            self._prestream_pos = self._pos_filtered
        if phase not in FLYING:
            # the measured heights of the last ANCHOR_HEIGHT_WINDOW_S, for the anchor's ground
            zw = self._z_window
            zw.append((meas.t_s, meas.pos_ned_m[2]))
            while zw and meas.t_s - zw[0][0] > ANCHOR_HEIGHT_WINDOW_S:
                zw.popleft()
        tb_ms = stamp_ms(meas.t_s)
        if phase in FLYING:
            if prev is not None and dt > 0.0:
                self._check_heading_reset(prev, meas, dt)
            self._fly_cycle(meas, now, age, tb_ms)
        else:
            self._ground_cycle(meas, now, age, tb_ms)

    def _send(self, sp, time_boot_ms: int) -> None:
        if not self.guard.allows_setpoint():
            return          # the guard has taken over (its own thread): never command again
        send_setpoint(self.link, sp, time_boot_ms, self.telem.target_system, self.telem.target_component)

    # ---------------------------------------------------------- logging and status
    def _log_row(self, meas, ref, out, sp, now, age, sent, cycle_us=math.nan, latency_us=math.nan) -> None:
        nan = math.nan
        row: dict[str, Any] = {
            "t_s": meas.t_s, "t_traj_s": elapsed_s(meas.t_s, self._t0) if self.phase in FLYING else nan,
            "t_local_s": now, "phase": self.phase,
            "meas_x": meas.pos_ned_m[0], "meas_y": meas.pos_ned_m[1], "meas_z": meas.pos_ned_m[2],
            "meas_vx": meas.vel_ned_m_s[0], "meas_vy": meas.vel_ned_m_s[1], "meas_vz": meas.vel_ned_m_s[2],
            "meas_phi": meas.euler_rad[0], "meas_theta": meas.euler_rad[1], "meas_psi": meas.euler_rad[2],
            "meas_p": meas.gyro_frd_rad_s[0], "meas_q": meas.gyro_frd_rad_s[1], "meas_r": meas.gyro_frd_rad_s[2],
            "input_age_ms": age * 1e3, "cycle_us": cycle_us, "latency_us": latency_us, "sent": int(sent),
            "landed_state": self.telem.landed_state,
        }
        if ref is not None:
            row.update(ref_x=ref.pos_ned_m[0], ref_y=ref.pos_ned_m[1], ref_z=ref.pos_ned_m[2],
                       ref_vx=ref.vel_ned_m_s[0], ref_vy=ref.vel_ned_m_s[1], ref_vz=ref.vel_ned_m_s[2],
                       ref_yaw=ref.yaw_rad)
        est = out.estimate if out is not None else None
        if est is not None:
            row.update(est_x=est.pos_ned_m[0], est_y=est.pos_ned_m[1], est_z=est.pos_ned_m[2],
                       est_vx=est.vel_ned_m_s[0], est_vy=est.vel_ned_m_s[1], est_vz=est.vel_ned_m_s[2],
                       est_phi=est.euler_rad[0], est_theta=est.euler_rad[1], est_psi=est.euler_rad[2],
                       est_p=est.rates_frd_rad_s[0], est_q=est.rates_frd_rad_s[1], est_r=est.rates_frd_rad_s[2],
                       est_healthy=int(est.healthy))
        row.update(setpoint_fields(sp))
        self.signals.append(row, out.signals if out is not None else {})

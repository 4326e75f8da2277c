"""The independent guard: a second, simple line of defence beside the control loop (in the
spirit of Agilicious' guard).

The flight's own checks (``safety.py``) run inside the control cycle: a cycle that hangs,
blocks the event loop, or whose checks are broken checks nothing. The guard runs on a thread
of its own, every ``PERIOD_S`` of wall time, while the companion commands the vehicle in the
air, and looks only at plain data the receive path and the cycle leave for it:

* the loop's liveness: no completed cycle for ``STALL_S`` (the event loop blocked, a hung
  cycle; the measured input-age limit is 0.1 s, so this is the backstop, not the first line);
* the measured tilt beyond ``max_tilt_deg`` + ``TILT_MARGIN_DEG``;
* the measured position outside the geofence box grown by ``BOX_MARGIN_M``;
* estimator divergence: the controller's estimate of position or attitude farther than
  ``EST_POS_M`` / ``EST_ANGLE_DEG`` from the measurement for ``EST_HOLD_S``;
* the controller's output: non-finite, thrust outside 0..1 or body rates beyond
  ``RATE_MAX_RAD_S``.

On a trip it sends the safe action itself (DO_SET_MODE hold or land, ``REPEATS`` times, with
an encoder of its own: MAVLink 2 signing link id 1, so its signed frames are a stream of their
own), blocks every further setpoint of the main loop (:meth:`allows_setpoint`) and tells the
flight, which says so and ends as after a safety trip. It never acts on the ground and never
after the flight has handed the vehicle back.

Its tests break the main loop on purpose with ``companion fly --test-mode --test-fault`` (the
event loop blocked, a runaway controller whose checks are skipped: fault_injection.py).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Callable

from ..frames import tilt_rad

PERIOD_S = 0.01
STALL_S = 0.3
#: the stall limit where the companion's setpoints are torques or motor commands (outputs
#: thrust_torque, motors over uXRCE-DDS): PX4 then holds its last motor outputs open-loop until
#: a setpoint or its offboard-loss failsafe comes, and on PX4 SIH the F450 was inverted
#: (126-167 deg) 1 s after its companion died, 24-41 deg after 0.4 s, 6-18 deg after 0.2 s
#: (2026-12-24, 5 flights; docs/companion.md, "The torque path when the companion stops")
TORQUE_PATH_STALL_S = 0.1
TILT_MARGIN_DEG = 10.0
BOX_MARGIN_M = 2.0
EST_POS_M = 2.0
EST_ANGLE_DEG = 25.0
EST_HOLD_S = 0.2
RATE_MAX_RAD_S = 2 * math.pi      # 360 deg/s (PX4's MC_*RATE_MAX are 220-200 deg/s)
REPEATS = 3


class Guard:
    def __init__(self, safety_cfg: dict, telem, send: Callable[[str], None], on_trip: Callable[[str], None],
                 clock: Callable[[], float] = time.perf_counter, torque_path: bool = False):
        """``torque_path``: the companion's setpoints are torques or motor commands, which PX4
        holds open-loop when they stop: the stall limit is TORQUE_PATH_STALL_S."""
        self.max_tilt_rad = math.radians(safety_cfg["max_tilt_deg"] + TILT_MARGIN_DEG)
        #: the backstop of the loop's input-age check: 3x its limit, at least STALL_S (in
        #: lockstep, where the limit is raised for a starved simulator, so is this)
        self.stall_s = TORQUE_PATH_STALL_S if torque_path else max(STALL_S, 3.0 * safety_cfg["input_max_age_s"])
        self.box_min = [v - BOX_MARGIN_M for v in safety_cfg["geofence"]["min_ned_m"]]
        self.box_max = [v + BOX_MARGIN_M for v in safety_cfg["geofence"]["max_ned_m"]]
        self.action = safety_cfg["action"]
        self.telem = telem
        self._send = send          # send(action): the safe action, callable from this thread
        self._on_trip = on_trip    # on_trip(reason): tells the flight (thread-safe)
        self._clock = clock
        self._origin_fn: Callable[[], tuple] = lambda: (0.0, 0.0, 0.0)
        self.active = False
        self.tripped: str | None = None
        self._last_cycle = None          # (local t, meas, estimate, setpoint) of the last cycle
        self._diverged_since: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.checks = 0

    # ------------------------------------------------------------ from the flight
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="companion guard", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)

    def engage(self, origin_ned_m: Callable[[], tuple]) -> None:
        """In the air and commanding (take-off): watch from now on; the geofence box is
        around ``origin_ned_m()`` (the take-off point, read at each check)."""
        self._origin_fn = origin_ned_m
        self._last_cycle = (self._clock(), None, None, None)
        self.active = True

    def release(self) -> None:
        """The flight handed the vehicle back (takeover, safety action, landed): stop watching."""
        self.active = False

    def cycle(self, meas, out) -> None:
        """One completed cycle of the main loop (called from it)."""
        self._last_cycle = (self._clock(), meas, out.estimate if out is not None else None,
                            out.setpoint if out is not None else None)

    def allows_setpoint(self) -> bool:
        return self.tripped is None

    # ------------------------------------------------------------ the thread
    def _run(self) -> None:
        while not self._stop.wait(PERIOD_S):
            if not self.active or self.tripped is not None:
                continue
            try:
                why = self.check(self._clock())
            except Exception as exc:   # noqa: BLE001 - the guard itself must not die
                why = f"guard check failed: {type(exc).__name__}: {exc}"
            if why is not None and self.active and self.tripped is None:
                self.trip(why)

    def check(self, now: float) -> str | None:
        """The reason to take over now, or None. Plain arithmetic on the latest data."""
        self.checks += 1
        t_cycle, meas, est, sp = self._last_cycle
        if now - t_cycle > self.stall_s:
            return f"main loop stalled: no control cycle for {(now - t_cycle) * 1e3:.0f} ms"
        att = self.telem.attitude.value
        if att:
            tilt = tilt_rad(att[0], att[1])
            if not tilt <= self.max_tilt_rad:          # NaN too
                return f"tilt {math.degrees(tilt):.1f} deg beyond {math.degrees(self.max_tilt_rad):.0f} deg"
        pos = self.telem.position.value
        if pos:
            origin = self._origin_fn()
            for i, axis in enumerate("NED"):
                v = pos[i] - origin[i]
                if not (self.box_min[i] <= v <= self.box_max[i]):
                    return (f"geofence: {axis} = {v:.2f} m from the take-off point, outside "
                            f"[{self.box_min[i]:g}, {self.box_max[i]:g}] m")
        if sp is not None:
            why = _bad_output(sp)
            if why:
                return why
        if meas is not None and est is not None:
            dp = math.dist(est.pos_ned_m, meas.pos_ned_m)
            da = max(abs(math.remainder(a - b, 2 * math.pi)) for a, b in zip(est.euler_rad, meas.euler_rad))
            if not (dp <= EST_POS_M and da <= math.radians(EST_ANGLE_DEG)):
                if self._diverged_since is None:
                    self._diverged_since = now
                elif now - self._diverged_since >= EST_HOLD_S:
                    return (f"estimator diverged: estimate {dp:.2f} m / {math.degrees(da):.1f} deg from the "
                            f"measurement for {(now - self._diverged_since) * 1e3:.0f} ms")
            else:
                self._diverged_since = None
        return None

    def trip(self, why: str) -> None:
        self.tripped = why
        for _ in range(REPEATS):
            try:
                self._send(self.action)
            except Exception:   # noqa: BLE001
                pass
            if self._stop.wait(0.05):
                break
        self._on_trip(why)


def _bad_output(sp) -> str | None:
    vals = []
    for name in ("thrust_norm", "q", "rates_frd_rad_s", "torque_norm", "yaw_rate_ff_rad_s"):
        v = getattr(sp, name, None)
        if v is None:
            continue
        vals.extend(v if isinstance(v, tuple) else (v,))
    if not all(math.isfinite(x) for x in vals):
        return "controller output not finite"
    thrust = getattr(sp, "thrust_norm", 0.0)
    if not 0.0 <= thrust <= 1.0:
        return f"controller thrust {thrust:.3f} outside 0..1"
    rates = getattr(sp, "rates_frd_rad_s", None)
    if rates is not None and max(abs(r) for r in rates) > RATE_MAX_RAD_S:
        return f"controller body rate {max(abs(r) for r in rates):.2f} rad/s beyond {RATE_MAX_RAD_S:.2f}"
    return None

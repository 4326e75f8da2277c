"""Faults injected on purpose, for the tests of the guard and of systemd's watchdog: the one
hook that breaks a flight, and the only way to arm one (no environment variable, no config key).

    companion fly ... --test-mode --test-fault KIND@T

Both options are left out of ``companion fly --help``; ``--test-fault`` without
``--test-mode`` is a configuration error (exit 2, nothing runs), so one stray option never
arms a fault. T is in vehicle seconds after the take-off began; the fault acts from then on,
in the air only (the TAKEOFF, FLY and LAND phases):

* ``block@T``   blocks the event loop for ``BLOCK_S`` once (a cycle stuck in a computation):
                nothing of the main process runs, no cycle, no receive path, no heartbeat; the
                guard's thread does (tests/test_companion_guard.py);
* ``runaway@T`` replaces the controller's output by a roll at ``RUNAWAY_ROLL_RATE_RAD_S`` and
                skips the loop's own checks (a controller gone wrong with its safety broken;
                tests/test_companion_guard.py);
* ``hang@T``    the control loop stops completing cycles for good, while the rest of the
                process, its heartbeats included, runs on (tests/test_companion_watchdog.py);
* ``slow@T``    every cycle from then on takes ``SLOW_S`` longer (a busy CPU: measured 3-5 ms
                a cycle through PX4 on the shared machine, against 4 ms between ATTITUDEs): the
                loop must act on the newest data, not fall behind the vehicle
                (tests/test_companion_flight.py);
* ``heightdrift@T`` the measured height drifts low from then on, HEIGHT_DRIFT_M_S down to
                HEIGHT_DRIFT_MAX_M (an EKF's height drifting, as PX4 SIH's did by 0.85 m in one
                flight): the landing must end on the ground, not where the height says it is
                (tests/test_companion_flight.py).

An armed fault is logged when the flight starts (event ``test_mode``) and when it acts
(event ``fault``).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

from ..config import ConfigError
from ..messages import RatesTarget

KINDS = ("block", "runaway", "hang", "slow", "heightdrift")
#: how long ``block`` stops the event loop [s]: past the guard's stall limit and PX4's
#: offboard-loss time, so that the guard's hold is what the test sees
BLOCK_S = 4.5
RUNAWAY_ROLL_RATE_RAD_S = 3.0
#: how much longer ``slow`` makes each cycle [s]: beyond the 4 ms between PX4's ATTITUDEs
SLOW_S = 0.006
#: ``heightdrift``: the measured down position's drift [m/s] and its end [m] (the vehicle reads
#: lower than it is: on the take-off height with it 0.6 m up)
HEIGHT_DRIFT_M_S = 0.1
HEIGHT_DRIFT_MAX_M = 0.6
OPTION = "--test-fault"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(OPTION, default=None, metavar="KIND@T", help=argparse.SUPPRESS)
    p.add_argument("--test-mode", action="store_true", help=argparse.SUPPRESS)


def from_args(args: argparse.Namespace) -> "InjectedFault":
    """The fault the command line arms (none without ``--test-fault``); ConfigError if it is
    not allowed or not understood."""
    text = getattr(args, "test_fault", None)
    if text is None:
        return InjectedFault()
    if not getattr(args, "test_mode", False):
        raise ConfigError("command line", OPTION, "a fault injected for tests; refused without --test-mode")
    return InjectedFault.parse(text)


class InjectedFault:
    """``kind`` None: no fault (what every real flight has)."""

    def __init__(self, kind: str | None = None, t_s: float = math.inf):
        self.kind = kind
        self.t_s = t_s
        self._acted = False

    @classmethod
    def parse(cls, text: str) -> "InjectedFault":
        kind, at, t = text.partition("@")
        try:
            t_s = float(t)
        except ValueError:
            t_s = math.nan
        if kind not in KINDS or not at or not (math.isfinite(t_s) and t_s >= 0.0):
            raise ConfigError("command line", OPTION, f"{text!r}: give KIND@T with KIND one of {', '.join(KINDS)} "
                                                      "and T >= 0 vehicle seconds after the take-off")
        return cls(kind, t_s)

    def __str__(self) -> str:
        return "none" if self.kind is None else f"{self.kind}@{self.t_s:g}"

    def due(self, kind: str, t_since_takeoff_s: float) -> bool:
        return self.kind == kind and t_since_takeoff_s >= self.t_s

    def announce(self) -> bool:
        """True the first time only: the fault's event is logged once, ``block`` blocks once."""
        first, self._acted = not self._acted, True
        return first

    def what(self) -> str:
        return {"block": f"the event loop blocks for {BLOCK_S:g} s",
                "runaway": f"the controller's output is a {RUNAWAY_ROLL_RATE_RAD_S:g} rad/s roll, its checks skipped",
                "hang": "the control loop hangs",
                "slow": f"every cycle takes {SLOW_S * 1e3:g} ms longer",
                "heightdrift": f"the measured height drifts {HEIGHT_DRIFT_M_S:g} m/s low, to "
                               f"{HEIGHT_DRIFT_MAX_M:g} m"}.get(self.kind, "no fault")

    @staticmethod
    def block() -> None:
        time.sleep(BLOCK_S)      # on purpose in the event loop: nothing else of it runs

    @staticmethod
    def slow() -> None:
        end = time.perf_counter() + SLOW_S      # busy, as a cycle on a starved CPU
        while time.perf_counter() < end:
            pass

    def drifted(self, meas, t_since_takeoff_s: float):
        """``meas`` with its down position moved by the drift at this time (``heightdrift``)."""
        dz = min(HEIGHT_DRIFT_MAX_M, HEIGHT_DRIFT_M_S * (t_since_takeoff_s - self.t_s))
        x, y, z = meas.pos_ned_m
        return dataclasses.replace(meas, pos_ned_m=(x, y, z + dz))

    @staticmethod
    def runaway_setpoint(hover_thrust: float = 0.35) -> RatesTarget:
        return RatesTarget(rates_frd_rad_s=(RUNAWAY_ROLL_RATE_RAD_S, 0.0, 0.0), thrust_norm=hover_thrust)

"""The progress line of ``sim-bridge px4-session`` (and ``bin/demo --px4``): simulated seconds
of the session, done/expected, elapsed, ETA, on a terminal only (companion/progress.py).

The simulated time is the bridge's (``sim-bridge hil --status-interval 1``: a JSON status
line a wall second on its stdout), read by :class:`BridgeLines` in a thread, which also keeps
every line for the session's summary. A session is PX4's EKF alignment, then the flight: the
line counts both, against an estimate of both (:func:`expected_session_s`), so the ETA is an
estimate too; past it the line shows 100 % and the seconds go on counting.
"""

from __future__ import annotations

import json
import sys
import threading
from typing import IO, Callable

from companion.progress import Progress

#: simulated seconds PX4 SITL's EKF2 takes to align on the bridge (start to the session's
#: "EKF aligned": 2 s in a nominal session, 2026-12-23), and what a flight adds to its
#: trajectory: the companion's take-off (1 m, settle) and the landing until PX4 disarms.
#: Estimates, for the ETA only.
EKF_ALIGN_S = 5.0
TAKEOFF_AND_LANDING_S = 20.0


def expected_session_s(flight: str, trajectory_s: float | None, hold_s: float = 10.0,
                       step_north_m: float = 0.0, roll_rate_step: float = 0.0) -> float:
    """About how many simulated seconds the session will take (the progress line's total)."""
    if flight == "px4":          # PX4's own modes: take off, hold, (reposition and hold), land
        fly = TAKEOFF_AND_LANDING_S + hold_s * (2 if step_north_m else 1) + (5.0 if roll_rate_step else 0.0)
    else:
        fly = TAKEOFF_AND_LANDING_S + (trajectory_s or 100.0)
    return EKF_ALIGN_S + fly


class BridgeLines:
    """Reads the bridge's stdout (JSON lines) in a thread: the latest simulated time, and all
    lines for :meth:`finish` (the bridge's pipe is read as it is written, never fills up)."""

    def __init__(self, stream: IO[str]):
        self.stream = stream
        self.lines: list[str] = []
        self.sim_time_s = 0.0
        self._thread = threading.Thread(target=self._read, name="bridge-stdout", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.stream:
            self.lines.append(line)
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            if isinstance(msg, dict) and isinstance(msg.get("sim_time_s"), (int, float)):
                self.sim_time_s = float(msg["sim_time_s"])

    def finish(self, timeout_s: float = 10.0) -> list[str]:
        """After the bridge has exited: the rest read, every line."""
        self._thread.join(timeout_s)
        return list(self.lines)


class SessionProgress:
    """``with SessionProgress(lambda: session.sim_time_s, total_s) as bar:`` a thread redraws the
    line twice a wall second; ``bar.say(text)`` prints a line of the session's output above it."""

    def __init__(self, sim_time_s: Callable[[], float], total_s: float, label: str = "px4-session",
                 stream: IO[str] | None = None):
        self._sim_time_s = sim_time_s
        self.bar = Progress(total_s, label, unit="s simulated", stream=stream, fmt="{:.0f}")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._tick, name="session-progress", daemon=True)

    @property
    def active(self) -> bool:
        return self.bar.active

    def _tick(self) -> None:
        while not self._stop.wait(0.5):
            self.bar.set(self._sim_time_s())

    def say(self, text: str, file: IO[str] | None = None) -> None:
        if self.bar.active:
            self.bar.write(text, file=file)
        else:
            print(text, file=file or sys.stdout, flush=True)

    def __enter__(self) -> "SessionProgress":
        if self.bar.active:
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self.bar.close()

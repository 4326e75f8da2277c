"""A progress line for the long commands: "done/total, elapsed, ETA", on a terminal only.

    with Progress(len(jobs), "evaluate", unit="flights") as bar:
        for job in jobs:
            bar.write(f"flew {job}")   # a line of output: the bar steps aside for it
            bar.update()

It draws on stderr, rewritten in place, only when stderr is a terminal and ``CI`` is not set;
anywhere else (a pipe, a log file, the journal, CI) it prints nothing at all, so that logs keep
only the commands' own lines. No dependency (tqdm would draw into logs unless told not to,
and is not a dependency of the flight stack); used by ``sim-bridge evaluate``, ``tune``,
``train-observer``, ``px4-session`` and the fault matrix.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from typing import IO, Callable

#: redraws at most this often (a flight a millisecond must not cost a write each)
MIN_INTERVAL_S = 0.1


def on_terminal(stream: IO[str] | None = None) -> bool:
    """Would a progress line be drawn on ``stream`` (default stderr)? A TTY, and not CI."""
    stream = sys.stderr if stream is None else stream
    if os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no"):
        return False
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):     # no isatty, or a closed stream
        return False


def format_duration(s: float) -> str:
    """1:05, 12:40, 1:02:03."""
    if not math.isfinite(s) or s < 0:
        return "--:--"
    s = int(round(s))
    h, rest = divmod(s, 3600)
    m, sec = divmod(rest, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


class Progress:
    """One progress line; ``enabled=False`` (e.g. ``--no-progress``) silences it even on a terminal.

    The ETA is linear in what was done since the bar started (``initial`` counts as done
    before it: a resumed study's trials are not time this run spent)."""

    def __init__(self, total: float, label: str, unit: str = "", initial: float = 0.0, enabled: bool = True,
                 stream: IO[str] | None = None, clock: Callable[[], float] = time.monotonic,
                 fmt: str = "{:g}"):
        self.stream = sys.stderr if stream is None else stream
        self.active = bool(enabled) and on_terminal(self.stream)
        self.total = float(total)
        self.label = label
        self.unit = unit
        self.initial = float(initial)
        self.done = float(initial)
        self.note = ""
        self.fmt = fmt
        self._clock = clock
        self._t0 = clock()
        self._last_draw = -math.inf
        self._drawn = False
        # a session's bar is redrawn by a thread while the main thread writes lines through it
        self._lock = threading.RLock()

    # -- what the caller does -------------------------------------------------------------
    def update(self, n: float = 1.0) -> None:
        self.set(self.done + n)

    def set(self, done: float, note: str | None = None) -> None:
        self.done = float(done)
        if note is not None:
            self.note = note
        self.refresh(force=self.done >= self.total)

    def set_note(self, note: str) -> None:
        self.note = note
        self.refresh()

    def write(self, text: str, file: IO[str] | None = None) -> None:
        """Print ``text`` (a line of the command's output, stdout by default) without the bar
        over it: the bar is cleared first and drawn again after."""
        file = sys.stdout if file is None else file
        with self._lock:
            self._clear()
            print(text, file=file, flush=True)
            self.refresh(force=True)

    def close(self) -> None:
        """Clear the line (the command prints its own result after)."""
        with self._lock:
            self._clear()
            self.active = False

    def __enter__(self) -> "Progress":
        self.refresh(force=True)
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- drawing --------------------------------------------------------------------------
    def line(self) -> str:
        """The text drawn (also what a test reads)."""
        elapsed = self._clock() - self._t0
        did = self.done - self.initial
        left = self.total - self.done
        eta = left * elapsed / did if did > 0 and left > 0 else (0.0 if left <= 0 else math.nan)
        pct = f" {100.0 * min(self.done / self.total, 1.0):.0f}%" if self.total > 0 else ""
        unit = f" {self.unit}" if self.unit else ""
        text = (f"{self.label}: {self.fmt.format(self.done)}/{self.fmt.format(self.total)}{unit}{pct}, "
                f"elapsed {format_duration(elapsed)}, ETA {format_duration(eta)}")
        return text + (f", {self.note}" if self.note else "")

    def refresh(self, force: bool = False) -> None:
        with self._lock:
            if not self.active:
                return
            now = self._clock()
            if not force and now - self._last_draw < MIN_INTERVAL_S:
                return
            self._last_draw = now
            try:
                self.stream.write("\r\x1b[2K" + self.line())
                self.stream.flush()
            except (OSError, ValueError):    # the terminal went away: the command goes on
                self.active = False
                return
            self._drawn = True

    def _clear(self) -> None:
        if self._drawn:
            try:
                self.stream.write("\r\x1b[2K")
                self.stream.flush()
            except (OSError, ValueError):
                self.active = False
            self._drawn = False

"""Live status in the terminal: one refreshing line on a TTY, plain periodic lines otherwise.

Events (phase changes, takeovers, safety trips, refusals) are always printed on their own
line so they stay in the scrollback and in captured output.
"""

from __future__ import annotations

import math
import sys
from typing import IO, Any


def format_status(s: dict[str, Any]) -> str:
    err = s.get("track_err_m")
    err_txt = f"{err:5.2f} m" if isinstance(err, float) and math.isfinite(err) else "  -   "
    tt = s.get("t_traj_s")
    t_txt = f"t {tt:6.1f} s" if tt is not None else f"T {s.get('t_vehicle_s', 0.0):6.1f} s"
    return (f"[{s.get('phase', '?'):<12}] {t_txt}  mode {s.get('mode', '?'):<13} "
            f"{'ARMED' if s.get('armed') else 'disarmed':<8}  loop {s.get('loop_hz', 0.0):5.0f} Hz "
            f"miss {s.get('misses', 0)}  err {err_txt}  observer {'ok' if s.get('observer_healthy') else 'FALLBACK'}"
            f"  link {s.get('link', '?')} rx {s.get('rx', 0)}")


class StatusView:
    def __init__(self, stream: IO[str] | None = None, quiet: bool = False):
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.quiet = quiet
        self._line_open = False

    def __call__(self, s: dict[str, Any]) -> None:
        if "event" in s:
            self._event(s["event"], s["message"])
        elif not self.quiet:
            self._status(format_status(s))

    def _event(self, kind: str, message: str) -> None:
        if self.quiet and kind not in ("flight", "landed", "takeover", "safety", "refused", "warning", "stop"):
            return
        self._clear()
        print(f"companion: {kind}: {message}", file=self.stream, flush=True)

    def _status(self, line: str) -> None:
        if self.tty:
            self.stream.write("\r\x1b[2K" + line)
            self.stream.flush()
            self._line_open = True
        else:
            print(line, file=self.stream, flush=True)

    def _clear(self) -> None:
        if self._line_open:
            self.stream.write("\r\x1b[2K")
            self._line_open = False

    def close(self) -> None:
        self._clear()
        self.stream.flush()

"""systemd's notify protocol (sd_notify(3)), without a dependency: one datagram per state.

Under a ``Type=notify`` unit systemd sets ``$NOTIFY_SOCKET`` (a path, or ``@name`` for the
abstract namespace) and, with ``WatchdogSec=``, ``$WATCHDOG_USEC`` (and ``$WATCHDOG_PID``).
The process sends ``READY=1`` once it is up, ``STATUS=...`` lines for ``systemctl status``,
``WATCHDOG=1`` at least every ``WATCHDOG_USEC`` (we aim for half), and ``STOPPING=1`` when it
shuts down. Without ``$NOTIFY_SOCKET`` (not under systemd) every call is a no-op.

The watchdog is fed by the flight's control loop itself (:meth:`Notifier.loop_alive`, called
once per completed cycle), never by a timer of its own: a loop that hangs stops the
heartbeats and systemd restarts the service; a slow cycle is logged by the loop's own
statistics (docs/companion.md).
"""

from __future__ import annotations

import os
import socket
import time


class Notifier:
    def __init__(self, environ: dict[str, str] | None = None, clock=time.monotonic):
        env = os.environ if environ is None else environ
        self.address = env.get("NOTIFY_SOCKET") or None
        self.clock = clock
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        try:
            watchdog_s = int(usec) * 1e-6 if usec else None
        except ValueError:
            watchdog_s = None
        if pid and pid.isdigit() and int(pid) != os.getpid():
            watchdog_s = None            # the watchdog is meant for another process
        self.watchdog_s = watchdog_s if watchdog_s and watchdog_s > 0 else None
        self._next_feed = 0.0
        self.sent = 0
        self.errors = 0
        self._sock: socket.socket | None = None
        if self.address:
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            except OSError:
                self._sock = None
                self.errors += 1

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *states: str) -> bool:
        """Send ``states`` (e.g. ``"READY=1"``, ``"STATUS=flying"``) as one datagram; never raises."""
        if self._sock is None:
            return False
        addr = self.address
        if addr.startswith("@"):
            addr = "\0" + addr[1:]
        try:
            self._sock.sendto("\n".join(states).encode("utf-8", "replace"), addr)
        except OSError:
            self.errors += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> None:
        self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> None:
        self.notify(f"STATUS={text}")

    def loop_alive(self) -> None:
        """The control loop completed a cycle: feed the watchdog (at most twice a period)."""
        if self.watchdog_s is None or self._sock is None:
            return
        now = self.clock()
        if now >= self._next_feed:
            self._next_feed = now + self.watchdog_s / 2.0
            self.notify("WATCHDOG=1")

    def stopping(self, status: str = "") -> None:
        self.notify("STOPPING=1", *([f"STATUS={status}"] if status else []))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

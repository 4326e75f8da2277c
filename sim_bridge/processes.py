"""Child processes of the simulator's tools (the demo, px4-session, the bridge harness, the
fault matrix): a free local port to give one, and stopping one by its PID."""

from __future__ import annotations

import os
import signal
import socket
import subprocess


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_process(proc: subprocess.Popen, timeout_s: float = 10.0) -> int | None:
    """SIGINT, then SIGTERM, then SIGKILL, by PID; the exit code."""
    for sig, wait in ((signal.SIGINT, timeout_s), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
        if proc.poll() is not None:
            break
        try:
            os.kill(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(wait)
        except subprocess.TimeoutExpired:
            continue
    return proc.poll()

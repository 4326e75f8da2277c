"""systemd's notify protocol (companion.app.sdnotify) against a real AF_UNIX datagram socket."""

from __future__ import annotations

import os
import socket

import pytest

from companion.app.sdnotify import Notifier


@pytest.fixture
def notify_socket(tmp_path):
    path = tmp_path / "notify"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(2.0)
    yield str(path), s
    s.close()


def test_ready_status_watchdog_and_stopping(notify_socket):
    path, s = notify_socket
    t = [0.0]
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"}, clock=lambda: t[0])
    assert n.enabled and n.watchdog_s == 2.0
    n.ready("connected")
    assert s.recv(1024) == b"READY=1\nSTATUS=connected"
    n.loop_alive()
    assert s.recv(1024) == b"WATCHDOG=1"
    for k in range(1, 100):          # 250 Hz cycles for ~0.4 s: no second feed before half the period
        t[0] = k * 0.004
        n.loop_alive()
    t[0] = 1.0
    n.loop_alive()
    assert s.recv(1024) == b"WATCHDOG=1"
    n.stopping("landed")
    assert s.recv(1024) == b"STOPPING=1\nSTATUS=landed"
    s.settimeout(0.05)
    with pytest.raises(socket.timeout):
        s.recv(1024)


def test_abstract_socket_and_no_systemd():
    name = f"companion-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(2.0)
    try:
        Notifier({"NOTIFY_SOCKET": "@" + name}).ready()
        assert s.recv(64) == b"READY=1"
    finally:
        s.close()
    n = Notifier({})
    assert not n.enabled
    n.ready()
    n.loop_alive()                    # no-ops, never raise
    assert n.sent == 0


def test_watchdog_meant_for_another_pid_is_not_fed(notify_socket):
    path, s = notify_socket
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid() + 1)})
    assert n.watchdog_s is None
    n.loop_alive()
    assert n.sent == 0


def test_a_vanished_socket_is_counted_not_raised(tmp_path):
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone")})
    n.ready()
    assert n.errors == 1 and n.sent == 0

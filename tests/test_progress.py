"""companion/progress.py: "done/total, elapsed, ETA" drawn on a terminal (a pty here), nothing
anywhere else (a pipe, a file, CI); and `sim-bridge evaluate` draws it only on a terminal."""

from __future__ import annotations

import io
import os
import pty
import select
import subprocess
import sys
from pathlib import Path

import pytest

from companion.progress import Progress, format_duration, on_terminal

ROOT = Path(__file__).resolve().parents[1]


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _read_all(fd: int) -> str:
    """What the pty has for us now: read while select says there is more (no sleeping)."""
    chunks = []
    while select.select([fd], [], [], 0.5)[0]:
        try:
            data = os.read(fd, 65536)
        except OSError:          # EIO: the other end closed
            break
        if not data:
            break
        chunks.append(data)
    return b"".join(chunks).decode(errors="replace")


@pytest.fixture
def terminal(monkeypatch):
    """A stream whose isatty() is true (the slave end of a pty) and the master end to read it."""
    monkeypatch.delenv("CI", raising=False)
    master, slave = pty.openpty()
    stream = os.fdopen(slave, "w", buffering=1)
    yield stream, master
    stream.close()
    os.close(master)


def test_on_a_terminal_it_draws_done_total_elapsed_and_eta(terminal):
    stream, master = terminal
    clock = FakeClock()
    bar = Progress(10, "evaluate", unit="flights", stream=stream, clock=clock)
    assert bar.active
    clock.t += 3.0
    bar.set(3, note="best 0.5")
    text = _read_all(master)
    assert "evaluate: 3/10 flights 30%, elapsed 0:03, ETA 0:07, best 0.5" in text, repr(text)
    assert text.startswith("\r\x1b[2K")          # rewritten in place, not a new line each time
    bar.write("a line of output", file=stream)   # the bar steps aside for it and comes back
    clock.t += 7.0
    bar.set(10)
    bar.close()
    text = _read_all(master)
    assert "a line of output" in text and "10/10 flights 100%, elapsed 0:10, ETA 0:00" in text, repr(text)
    assert text.endswith("\r\x1b[2K")            # closed: the line is cleared for what follows


def test_a_resumed_count_is_not_this_run_s_speed(terminal):
    stream, master = terminal
    clock = FakeClock()
    bar = Progress(100, "tune s", unit="trials", initial=40, stream=stream, clock=clock)
    clock.t += 60.0
    bar.set(50)                      # 10 trials in 60 s: 50 left take 300 s
    assert "50/100 trials" in _read_all(master) and "ETA 5:00" in bar.line()
    fresh = Progress(5, "x", stream=stream, clock=clock)
    assert "ETA --:--" in fresh.line()           # nothing done yet: no estimate


@pytest.mark.parametrize("why", ["pipe", "ci", "disabled"])
def test_nothing_is_printed_off_a_terminal(why, terminal, monkeypatch):
    stream, master = terminal
    if why == "pipe":
        stream = io.StringIO()
    elif why == "ci":
        monkeypatch.setenv("CI", "true")
    bar = Progress(3, "x", stream=stream, enabled=why != "disabled")
    assert not bar.active
    with bar:
        for _ in range(3):
            bar.update()
        bar.set_note("n")
    bar.close()
    if why == "pipe":
        assert stream.getvalue() == ""
    else:
        stream.write("end")          # a marker: the terminal got this and nothing before it
        stream.flush()
        assert _read_all(master) == "end"


def test_on_terminal_and_durations(monkeypatch):
    monkeypatch.setenv("CI", "1")
    assert not on_terminal(sys.stderr)
    monkeypatch.setenv("CI", "0")            # CI=0 / false: not CI
    assert not on_terminal(io.StringIO())
    assert format_duration(65) == "1:05" and format_duration(3723) == "1:02:03"
    assert format_duration(float("nan")) == "--:--"


def _evaluate_on_a_pty(tmp_path: Path, env: dict) -> tuple[int, str, str]:
    """`sim-bridge evaluate` (two short hover flights) with stderr on a pty, stdout on a pipe."""
    master, slave = pty.openpty()
    cmd = [sys.executable, "-m", "sim_bridge.cli", "evaluate", "--scenario", "hover", "--duration", "1",
           "--controller", "ndi_ftsmc", "--seeds", "1", "--no-plots", "--no-takeoff", "--out", str(tmp_path)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=slave, text=True)
    os.close(slave)
    chunks = []
    while True:                      # read the pty until the process closes it (EIO), no sleeping
        try:
            data = os.read(master, 65536)
        except OSError:
            break
        if not data:
            break
        chunks.append(data)
    out = proc.stdout.read()
    rc = proc.wait(timeout=120)
    os.close(master)
    return rc, out, b"".join(chunks).decode(errors="replace")


def test_evaluate_draws_progress_on_a_terminal_and_none_in_ci(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    rc, out, term = _evaluate_on_a_pty(tmp_path / "tty", env)
    assert rc == 0, term[-2000:]
    assert "evaluate: 1/1 flights 100%" in term and "ETA" in term, repr(term[-2000:])
    assert "flew hover / ndi_ftsmc" in out and "ETA" not in out     # stdout (the log) stays clean
    rc, out, term = _evaluate_on_a_pty(tmp_path / "ci", dict(env, CI="true"))
    assert rc == 0, term[-2000:]
    assert "ETA" not in term and "ETA" not in out, repr(term[-2000:])


def test_the_session_reads_the_bridge_s_simulated_time_and_keeps_its_lines():
    """px4-session's progress: `sim-bridge hil --status-interval` prints JSON status lines, which
    BridgeLines reads in a thread (the pipe never fills); its summary line is kept for the session."""
    import json
    import signal
    import socket

    from sim_bridge.session_progress import BridgeLines, SessionProgress, expected_session_s

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.cli", "hil", "--scenario", "hover", "--speed", "1",
                             "--link", f"tcpin://127.0.0.1:{port}", "--status-interval", "0.2"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert json.loads(proc.stdout.readline())["event"] == "ready"
        status = json.loads(proc.stdout.readline())      # the next line: a status, 0.2 s later
        assert status["event"] == "status" and status["sim_time_s"] >= 0.0
        lines = BridgeLines(proc.stdout)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    events = [json.loads(line)["event"] for line in lines.finish()]
    assert events[-1] == "summary" and set(events[:-1]) <= {"status"}
    assert lines.sim_time_s == json.loads(lines.lines[-1])["sim_time_s"]
    # off a terminal the session's lines are printed as they are, and no bar is drawn
    out = io.StringIO()
    with SessionProgress(lambda: lines.sim_time_s, expected_session_s("companion", 100.0), stream=out) as bar:
        assert not bar.active
        bar.say("px4-session: a line", file=out)
    assert out.getvalue() == "px4-session: a line\n"
    assert expected_session_s("companion", 100.0) > 100.0 and expected_session_s("px4", None, 10.0) > 10.0


def test_the_session_line_is_drawn_by_its_thread_on_a_terminal(terminal):
    from sim_bridge.session_progress import SessionProgress

    stream, master = terminal
    seen = ""
    with SessionProgress(lambda: 42.0, 130.0, stream=stream) as bar:
        assert bar.active
        for _ in range(20):          # until the thread's first redraw shows up (at most ~10 s)
            seen += _read_all(master)
            if "42/130 s simulated" in seen:
                break
        bar.say("px4-session: a line", file=stream)
    seen += _read_all(master)
    assert "px4-session: 42/130 s simulated 32%" in seen and "px4-session: a line" in seen, repr(seen)

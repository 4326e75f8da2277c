"""sim_bridge.xrce_agent.XrceAgent's start: it returns once the agent listens, and an agent that
ends first (its launcher could not install its libraries: inside a network namespace without
the network, a new machine's first DDS tests waited 60 s each for PX4 and said nothing of it) is
an error carrying the agent's own output."""

import socket
import stat

import pytest

from sim_bridge.xrce_agent import XrceAgent, XrceAgentError


def _script(tmp_path, body: str):
    p = tmp_path / "xrce-agent"
    p.write_text("#!/usr/bin/env bash\n" + body)
    p.chmod(p.stat().st_mode | stat.S_IXUSR)
    return p


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_agent_that_ends_at_start_is_an_error_with_its_output(tmp_path, monkeypatch):
    monkeypatch.setenv("XRCE_AGENT", str(_script(tmp_path, 'echo "xrce-agent: could not install libfastcdr1" >&2\nexit 1\n')))
    with pytest.raises(XrceAgentError, match="(?s)ended \\(exit 1\\).*could not install libfastcdr1"):
        XrceAgent(port=_free_udp_port(), log_path=tmp_path / "agent.log").start()


def test_start_returns_once_the_agent_listens_on_its_port(tmp_path, monkeypatch):
    # a stand-in agent that binds its UDP port after a moment, as the real one does after loading
    port = _free_udp_port()
    monkeypatch.setenv("XRCE_AGENT", str(_script(
        tmp_path, 'sleep 0.3\nexec python3 -c "import socket,sys,time; s=socket.socket(socket.AF_INET, '
                  'socket.SOCK_DGRAM); s.bind((\'127.0.0.1\', int(sys.argv[3]))); time.sleep(60)" "$@"\n')))
    agent = XrceAgent(port=port).start(timeout_s=20)
    try:
        assert agent.alive()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s, pytest.raises(OSError):
            s.bind(("127.0.0.1", port))          # taken: start returned after the bind
    finally:
        agent.stop()
    assert not agent.alive()


def test_an_agent_that_never_listens_times_out_and_is_stopped(tmp_path, monkeypatch):
    monkeypatch.setenv("XRCE_AGENT", str(_script(tmp_path, 'echo "waiting"\nexec sleep 60\n')))
    agent = XrceAgent(port=_free_udp_port(), log_path=tmp_path / "agent.log")
    with pytest.raises(XrceAgentError, match="(?s)did not listen on UDP .* within 0.5 s.*waiting"):
        agent.start(timeout_s=0.5)
    assert agent.proc is None


def test_the_agent_runs_at_its_deployed_real_time_priority_where_permitted(tmp_path, monkeypatch):
    """The agent forwards the samples and setpoints of the torque path: as deployed
    (systemd/xrce-agent.service's CPUSchedulingPolicy/Priority) it runs SCHED_FIFO at
    AGENT_RT_PRIORITY where this process may; without rt_priority, this process's own
    scheduling (the suite's workers run SCHED_IDLE)."""
    import configparser
    import os
    from pathlib import Path

    from sim_bridge.processes import AGENT_RT_PRIORITY, rt_permitted

    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.read(Path(__file__).resolve().parents[1] / "systemd" / "xrce-agent.service")
    assert unit["Service"]["CPUSchedulingPolicy"] == "fifo"
    assert int(unit["Service"]["CPUSchedulingPriority"]) == AGENT_RT_PRIORITY
    if not rt_permitted():
        pytest.skip("SCHED_FIFO is not permitted to this process (root or CAP_SYS_NICE)")
    port = _free_udp_port()
    monkeypatch.setenv("XRCE_AGENT", str(_script(
        tmp_path, 'exec python3 -c "import socket,sys,time; s=socket.socket(socket.AF_INET, '
                  'socket.SOCK_DGRAM); s.bind((\'127.0.0.1\', int(sys.argv[3]))); time.sleep(60)" "$@"\n')))
    for prio, policy in ((AGENT_RT_PRIORITY, os.SCHED_FIFO), (None, os.sched_getscheduler(0))):
        agent = XrceAgent(port=port, rt_priority=prio).start(timeout_s=20)
        try:
            assert os.sched_getscheduler(agent.proc.pid) == policy
            if prio is not None:
                assert os.sched_getparam(agent.proc.pid).sched_priority == prio
        finally:
            agent.stop()

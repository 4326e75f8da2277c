"""eProsima's Micro XRCE-DDS Agent as a bench peer: the DDS side of PX4's uXRCE-DDS bridge.

The agent is ``$XRCE_AGENT`` if set (it must exist), else the launcher shipped beside the
checkout (``<repo>/../shared/xrce-agent/xrce-agent``). PX4 SITL's ``uxrce_dds_client``
connects to UDP 127.0.0.1:8888 by itself and retries until an agent answers, so the agent may
start before or after PX4; the agent then publishes PX4's topics in DDS domain 0.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

PX4_SITL_AGENT_PORT = 8888      # PX4 SITL's UXRCE_DDS_PRT default


def find_agent() -> Path | None:
    """``$XRCE_AGENT``, else ``../shared/xrce-agent/xrce-agent`` beside the checkout; None if neither."""
    from .processes import find_shared_tool

    return find_shared_tool("XRCE_AGENT", "xrce-agent", "xrce-agent")


def skip_reason() -> str | None:
    """None if the agent can be run here, else why not (for a test's skip)."""
    try:
        agent = find_agent()
    except FileNotFoundError as exc:
        return str(exc)
    if agent is None:
        return "no Micro XRCE-DDS Agent ($XRCE_AGENT, or ../shared/xrce-agent/xrce-agent beside the checkout)"
    from companion.dds.link import dds_link_available

    return dds_link_available()


class XrceAgentError(RuntimeError):
    """The agent did not start (its output in the message)."""


def _listens_udp(pid: int, port: int) -> bool:
    """Whether a UDP socket on ``port`` is bound in the network namespace of process ``pid``."""
    for table in ("udp", "udp6"):
        try:
            lines = Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]
        except OSError:
            return False
        if any(int(line.split()[1].rsplit(":", 1)[1], 16) == port for line in lines):
            return True
    return False


class XrceAgent:
    """The agent on UDP ``port``, started by :meth:`start`, stopped by its PID."""

    def __init__(self, port: int = PX4_SITL_AGENT_PORT, log_path: str | Path | None = None,
                 rt_priority: int | None = None):
        """``rt_priority``: run it under SCHED_FIFO at that priority where this process may
        (sim_bridge.processes.AGENT_RT_PRIORITY, as deployed); else default scheduling."""
        self.port = port
        self.log_path = Path(log_path) if log_path else None
        self.rt_priority = rt_priority
        self.proc: subprocess.Popen | None = None
        self._temp_log: Path | None = None     # the output's file when no log_path was given

    def start(self, timeout_s: float = 120.0) -> "XrceAgent":
        """Start the agent and return once it listens on its UDP port (in the network namespace
        it runs in); XrceAgentError with its output if it ends first (the launcher installs
        its Debian libraries on first use: inside a network namespace of its own, without the
        network, that fails) or does not listen within ``timeout_s``."""
        import tempfile
        import time

        agent = find_agent()
        if agent is None:
            raise FileNotFoundError(skip_reason())
        log = self.log_path or Path(tempfile.mkstemp(prefix="xrce-agent.", suffix=".log")[1])
        self._temp_log = None if self.log_path else log
        from .processes import fifo_preexec, rt_permitted

        rt = self.rt_priority is not None and rt_permitted()
        # its own session: stop() ends the launcher and the agent it execs, and nothing else
        with open(log, "wb") as out:
            self.proc = subprocess.Popen(["bash", str(agent), "udp4", "-p", str(self.port)], stdout=out,
                                         stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                                         preexec_fn=fifo_preexec(self.rt_priority) if rt else None)
        deadline = time.monotonic() + timeout_s
        while not _listens_udp(self.proc.pid, self.port):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                what = (f"ended (exit {self.proc.returncode})" if self.proc.returncode is not None
                        else f"did not listen on UDP {self.port} within {timeout_s:g} s")
                tail = log.read_text(errors="replace")[-2000:]
                self.stop()
                raise XrceAgentError(f"the XRCE agent {agent} {what}; its output ({log}):\n{tail}")
            time.sleep(0.05)           # no event to wait on: the socket appears in /proc
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> None:
        if self.proc is None:
            return
        from .processes import stop_process

        stop_process(self.proc)
        self.proc = None
        if self._temp_log is not None:
            self._temp_log.unlink(missing_ok=True)
            self._temp_log = None

    def __enter__(self) -> "XrceAgent":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def wait_for_px4(timeout_s: float = 60.0, domain: int = 0) -> float:
    """Until PX4's bridge publishes through the agent (a /fmu/out/vehicle_status sample in DDS
    ``domain``): the seconds it took; TimeoutError naming what was awaited. PX4's client
    retries its agent about once a second, so a PX4 started before the agent joins late."""
    import time

    from cyclonedds.core import Policy, Qos, WaitSet, ReadCondition, SampleState, ViewState, InstanceState
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic
    from cyclonedds.util import duration

    from companion.dds.px4_msgs import Px4MessageSet

    msgs = Px4MessageSet()
    dp = DomainParticipant(domain)
    reader = DataReader(dp, Topic(dp, "rt/fmu/out/vehicle_status", msgs.dds_type("VehicleStatus")),
                        qos=Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile))
    ws = WaitSet(dp)
    ws.attach(ReadCondition(reader, SampleState.Any | ViewState.Any | InstanceState.Any))
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        ws.wait(duration(seconds=1))          # an event: data, or a second passed
        if reader.take(N=1):
            return time.monotonic() - t0
    raise TimeoutError(f"no /fmu/out/vehicle_status from PX4 through the XRCE agent in DDS domain {domain} "
                       f"within {timeout_s:g} s (is PX4's uxrce_dds_client started, and the agent on its port?)")

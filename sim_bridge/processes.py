"""Child processes of the simulator's tools (the demo, px4-session, the bridge harness, the
fault matrix): a free local port to give one, stopping one by its PID, and running one under
SCHED_FIFO where this process may."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
from pathlib import Path


#: the companion's scheduling as deployed (systemd/companion.service: CPUSchedulingPolicy=fifo,
#: CPUSchedulingPriority=20)
COMPANION_RT_PRIORITY = 20
#: a relay standing in for the wire between the autopilot and the companion (the fault matrix's
#: and px4-session's noise relay): above the companion, so the wire never queues behind it
RELAY_RT_PRIORITY = 30
#: eProsima's XRCE-DDS agent as deployed (systemd/xrce-agent.service: CPUSchedulingPolicy=fifo,
#: CPUSchedulingPriority=20): over uXRCE-DDS it is the wire, carrying PX4's samples and the
#: companion's setpoints. px4-session and the DDS tests run it at default scheduling, as before
#: 2026-12-25: under this one it did not stop the matrix's guard trips (docs/evaluation.md)
AGENT_RT_PRIORITY = 20
#: the HIL bridge on the wall clock (no lockstep: the simulated world keeps time for PX4 and the
#: companion), below the companion: it fell over a step behind the wall clock in 1.4-5.8 % of
#: its steps under default scheduling (a DDS session beside another, 2026-12-24)
BRIDGE_RT_PRIORITY = 10


def rt_permitted() -> bool:
    """Whether this process may run SCHED_FIFO (root or CAP_SYS_NICE); it is left as it was."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except OSError:
        return False
    os.sched_setscheduler(0, policy, param)
    return True


def fifo_preexec(priority: int):
    """A ``preexec_fn`` that puts the child under SCHED_FIFO ``priority``."""
    return lambda: os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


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


def find_shared_tool(env_var: str, *shared_path: str) -> Path | None:
    """A bench tool: ``$env_var`` if set (FileNotFoundError if it is not a file), else the one
    shipped beside the checkout (``<repo>/../shared/<shared_path>``); None if there is none."""
    env = os.environ.get(env_var)
    if env:
        p = Path(env).expanduser()
        if not p.is_file():
            raise FileNotFoundError(f"${env_var}={env} is not a file")
        return p
    from companion.config import repo_root

    for base in (repo_root(), Path(__file__).resolve().parents[1]):
        p = base.parent.joinpath("shared", *shared_path)
        if p.is_file():
            return p
    return None

"""Start ``sim-bridge run`` as a child process on free local ports, for tests and demos.

    async with BridgeProcess(["--lockstep", "--scenario", "hover"]) as br:
        link = br.client            # a companion.link.MavlinkLink listening where the bridge sends
        ...
    br.summary                      # the bridge's final JSON summary (counters, link stats)

The client link is opened before the bridge starts (udpin on a free 127.0.0.1 port; the
bridge gets ``--link udpout://127.0.0.1:PORT``), so it receives everything from t = 0.
``client_url=None`` starts the bridge with exactly ``args`` and no client (read
``br.ready`` for the links' local ports / pty names). The process is stopped by PID with
SIGTERM (then SIGKILL after a timeout).
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys
from pathlib import Path

from companion.link import MavlinkLink

from ..processes import free_udp_port

REPO = Path(__file__).resolve().parents[2]


class BridgeProcess:
    def __init__(self, args: list[str], *, client: bool = True, client_system: int = 255,
                 client_component: int = 190, signing_key: bytes | None = None, ready_timeout_s: float = 20.0,
                 subcommand: str = "run"):
        self.args = list(args)
        self.subcommand = subcommand
        self.want_client = client
        self.client_system = client_system
        self.client_component = client_component
        self.signing_key = signing_key
        self.ready_timeout_s = ready_timeout_s
        self.proc: asyncio.subprocess.Process | None = None
        self.client: MavlinkLink | None = None
        self.ready: dict | None = None
        self.summary: dict | None = None
        self.lines: list[str] = []
        self.stderr = ""
        self.port: int | None = None

    async def __aenter__(self) -> "BridgeProcess":
        args = list(self.args)
        if self.want_client:
            self.port = free_udp_port()
            self.client = await MavlinkLink.open(f"udpin://127.0.0.1:{self.port}", source_system=self.client_system,
                                                 source_component=self.client_component,
                                                 signing_key=self.signing_key)
            args += ["--link", f"udpout://127.0.0.1:{self.port}"]
        env = dict(os.environ)
        env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "sim_bridge.cli", self.subcommand, *args, cwd=str(REPO), env=env,
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
        try:
            line = await asyncio.wait_for(self.proc.stdout.readline(), self.ready_timeout_s)
        except asyncio.TimeoutError:
            await self._stop()
            raise RuntimeError(f"sim-bridge did not get ready in {self.ready_timeout_s} s: {self.stderr}")
        if not line:
            await self._stop()
            raise RuntimeError(f"sim-bridge exited before ready (rc {self.proc.returncode}): {self.stderr}")
        self.ready = json.loads(line)
        if self.client is not None:
            # The client learns the bridge's address from its first message (udpin answers the
            # last sender); wait for it, and keep it for the test.
            first = await self.client.recv(self.ready_timeout_s)
            if first is None:
                await self._stop()
                raise RuntimeError(f"no message from sim-bridge within {self.ready_timeout_s} s: {self.stderr}")
            self.client._queue.appendleft(first)
        return self

    async def wait_exit(self, timeout_s: float = 30.0) -> int:
        """Wait for the bridge to stop by itself (``--duration``) and collect its output."""
        out, err = await asyncio.wait_for(self.proc.communicate(), timeout_s)
        self._collect(out, err)
        return self.proc.returncode

    def _collect(self, out: bytes, err: bytes) -> None:
        self.stderr += err.decode(errors="replace")
        for line in out.decode(errors="replace").splitlines():
            self.lines.append(line)
            try:
                obj = json.loads(line)
            except ValueError:
                continue
            if obj.get("event") == "summary":
                self.summary = obj

    async def _stop(self) -> None:
        p = self.proc
        if p is None:
            return
        if p.returncode is None:
            try:
                os.kill(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                out, err = await asyncio.wait_for(p.communicate(), 15.0)
            except asyncio.TimeoutError:
                os.kill(p.pid, signal.SIGKILL)
                out, err = await p.communicate()
            self._collect(out, err)

    async def __aexit__(self, *exc) -> None:
        try:
            await self._stop()
        finally:
            if self.client is not None:
                await self.client.close()

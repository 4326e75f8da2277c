"""The systemd units in systemd/ are accepted by `systemd-analyze verify` (their paths moved
to a stand-in install under a temporary directory, since /opt/companion and the agent are not
installed here), the companion's drop-in for the Micro XRCE-DDS Agent too, and the agent unit's
ExecStart is a command line the agent (v2.3.0 beside the checkout) serves PX4's protocol on."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import socket
import struct
import subprocess
import time
from pathlib import Path

import pytest

from sim_bridge.processes import free_udp_port, stop_process
from test_companion_support import ROOT

UNITS = sorted((ROOT / "systemd").glob("*.service"))
DROP_IN = ROOT / "systemd" / "companion.service.d" / "xrce-agent.conf"
AGENT_EXE = "/usr/local/bin/MicroXRCEAgent"
needs_systemd_analyze = pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                                           reason="systemd-analyze not installed (no systemd here)")


def _stand_in(tmp_path: Path, unit: Path) -> Path:
    """The unit copied into tmp_path with its executables replaced by stubs there."""
    prefix = tmp_path / "opt-companion"
    (prefix / ".venv" / "bin").mkdir(parents=True, exist_ok=True)
    for f in (prefix / ".venv" / "bin" / "companion", prefix / ".venv" / "bin" / "sim-bridge",
              tmp_path / "MicroXRCEAgent"):
        f.write_text("#!/bin/sh\n")
        f.chmod(0o755)
    text = unit.read_text().replace("/opt/companion", str(prefix)).replace(AGENT_EXE, str(tmp_path / "MicroXRCEAgent"))
    copy = tmp_path / unit.name
    copy.write_text(text)
    return copy


def _verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["systemd-analyze", "verify", str(path)], capture_output=True, text=True, timeout=60)


@needs_systemd_analyze
@pytest.mark.parametrize("unit", UNITS, ids=lambda p: p.name)
def test_systemd_analyze_verify_accepts_the_unit(tmp_path, unit):
    r = _verify(_stand_in(tmp_path, unit))
    assert r.returncode == 0 and not r.stderr.strip(), r.stderr


@needs_systemd_analyze
def test_systemd_analyze_verify_accepts_the_companion_with_its_agent_drop_in(tmp_path):
    copy = _stand_in(tmp_path, ROOT / "systemd" / "companion.service")
    _stand_in(tmp_path, ROOT / "systemd" / "xrce-agent.service")
    d = tmp_path / "companion.service.d"
    d.mkdir()
    # verify reads the drop-ins beside the unit it is given: a bad key there is reported
    (d / "zz-probe.conf").write_text("[Unit]\nNoSuchKeyHere=1\n")
    assert "NoSuchKeyHere" in _verify(copy).stderr
    (d / "zz-probe.conf").unlink()
    shutil.copy(DROP_IN, d / DROP_IN.name)
    r = _verify(copy)
    assert r.returncode == 0 and not r.stderr.strip(), r.stderr


def test_the_companion_unit_is_a_watched_notify_service():
    text = (ROOT / "systemd" / "companion.service").read_text()
    for line in ("Type=notify", "NotifyAccess=main", "WatchdogSec=", "Restart=on-failure", "User=companion",
                 "NoNewPrivileges=true", "ProtectSystem=strict", "BindsTo=dev-ttyAMA0.device"):
        assert line in text, line


def test_the_agent_is_wanted_by_the_dds_companion_only_and_never_required():
    """companion.service alone flies MAVLink without an agent; the drop-in orders the agent first
    and lets the companion's DDS participant list interfaces (netlink), but an agent that fails
    or restarts must not take the flight process down with it."""
    companion = (ROOT / "systemd" / "companion.service").read_text()
    assert "xrce-agent" not in companion
    drop_in = DROP_IN.read_text()
    for line in ("Wants=xrce-agent.service", "After=xrce-agent.service", "RestrictAddressFamilies=AF_NETLINK"):
        assert re.search(rf"^{re.escape(line)}$", drop_in, re.M), line
    for hard in ("Requires=", "BindsTo=", "Requisite=", "PartOf="):
        assert not re.search(rf"^{hard}", drop_in, re.M), hard
    agent = (ROOT / "systemd" / "xrce-agent.service").read_text()
    for line in ("Type=exec", "DynamicUser=yes", "Restart=on-failure", "NoNewPrivileges=true",
                 "CapabilityBoundingSet=", "DevicePolicy=closed", f"ExecStart={AGENT_EXE} udp4 -p 8888",
                 f"#ExecStart={AGENT_EXE} serial --dev /dev/ttyUSB0 -b 921600", "WantedBy=multi-user.target"):
        assert re.search(rf"^{re.escape(line)}$", agent, re.M), line
    assert "AF_NETLINK" in re.search(r"^RestrictAddressFamilies=(.*)$", agent, re.M).group(1)


def _agent_launcher() -> str | None:
    env = os.environ.get("XRCE_AGENT")
    if env:
        return env
    shipped = ROOT.parent / "shared" / "xrce-agent" / "xrce-agent"
    return str(shipped) if shipped.is_file() else None


def _create_client(port: int, deadline_s: float) -> bytes | None:
    """DDS-XRCE CREATE_CLIENT to 127.0.0.1:port (as PX4's client opens its session), resent
    until the agent answers or the deadline passes; the answer's first submessage."""
    session, key = 0x81, 0x50583421
    rep = b"XRCE" + bytes([1, 0, 0x0F, 0x0F]) + struct.pack(">I", key) + bytes([session, 0]) + struct.pack("<H", 512)
    msg = bytes([0x80, 0]) + struct.pack("<H", 0) + bytes([0x00, 0x01]) + struct.pack("<H", len(rep)) + rep
    end = time.monotonic() + deadline_s
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(0.5)
        while time.monotonic() < end:
            s.sendto(msg, ("127.0.0.1", port))
            try:
                data = s.recv(1024)
            except (socket.timeout, ConnectionRefusedError):
                continue
            if data[0] == session:
                return data[4:]
    return None


def test_the_agent_units_execstart_serves_an_xrce_client(tmp_path):
    """The unit's ExecStart (its executable swapped for the agent beside the checkout, its port
    for a free one) starts an agent that answers CREATE_CLIENT with STATUS_AGENT, result OK."""
    launcher = _agent_launcher()
    if launcher is None:
        pytest.skip("no Micro XRCE-DDS Agent ($XRCE_AGENT or ../shared/xrce-agent/xrce-agent)")
    text = (ROOT / "systemd" / "xrce-agent.service").read_text()
    argv = shlex.split(re.search(r"^ExecStart=(.*)$", text, re.M).group(1))
    assert argv[0] == AGENT_EXE and argv[1:] == ["udp4", "-p", "8888"], argv
    port = free_udp_port()
    argv = [launcher] + [str(port) if a == "8888" else a for a in argv[1:]]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        reply = _create_client(port, deadline_s=30.0)
        assert proc.poll() is None, proc.stderr.read()
    finally:
        stop_process(proc)
    assert reply is not None, "the agent never answered CREATE_CLIENT"
    # STATUS_AGENT (submessage 4), then its ResultStatus: status 0x00 = STATUS_OK
    assert reply[0] == 0x04 and reply[4] == 0x00, reply.hex()

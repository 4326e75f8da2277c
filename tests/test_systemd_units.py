"""The systemd units in systemd/ are accepted by `systemd-analyze verify` (their paths moved
to a stand-in install under a temporary directory, since /opt/companion is not installed here)."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from test_companion_support import ROOT

UNITS = sorted((ROOT / "systemd").glob("*.service"))


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed (no systemd here)")
@pytest.mark.parametrize("unit", UNITS, ids=lambda p: p.name)
def test_systemd_analyze_verify_accepts_the_unit(tmp_path, unit):
    prefix = tmp_path / "opt-companion"
    (prefix / ".venv" / "bin").mkdir(parents=True)
    for exe in ("companion", "sim-bridge"):
        f = prefix / ".venv" / "bin" / exe
        f.write_text("#!/bin/sh\n")
        f.chmod(0o755)
    text = unit.read_text().replace("/opt/companion", str(prefix))
    copy = tmp_path / unit.name
    copy.write_text(text)
    r = subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and not r.stderr.strip(), r.stderr


def test_the_companion_unit_is_a_watched_notify_service():
    text = (ROOT / "systemd" / "companion.service").read_text()
    for line in ("Type=notify", "NotifyAccess=main", "WatchdogSec=", "Restart=on-failure", "User=companion",
                 "NoNewPrivileges=true", "ProtectSystem=strict", "BindsTo=dev-ttyAMA0.device"):
        assert line in text, line

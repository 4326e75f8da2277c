"""`companion params pull|push|diff` against the bridge (always) and against real PX4 SITL
(marker px4): every write verified by read-back; a wrong name, a wrong type or an armed
vehicle refuses the whole push and changes nothing."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import pytest
from pymavlink.dialects.v20 import common as M

from companion.px4params import ParamRow, format_qgc_params, read_qgc_params
from sim_bridge.bridge.harness import BridgeProcess
from sim_bridge.processes import free_udp_port
from test_companion_support import ROOT

FIRMWARE_PARAMS = sorted((ROOT / "firmware_params").glob("*.params"))
#: a Pixhawk 6X's serial-port and DDS parameters, which PX4 SITL does not have
HARDWARE_ONLY = {"MAV_1_CONFIG", "SER_TEL2_BAUD", "SER_TEL3_BAUD", "UXRCE_DDS_CFG"}


def params_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "companion.cli", "params", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


async def _read(link, name: str) -> float | None:
    """A parameter's value as the bridge reports it (a second, independent client)."""
    from companion.px4params import decode_wire

    while link.recv_nowait() is not None:     # the PARAM_VALUEs every PARAM_SET broadcast before
        pass
    link.send(link.mav.param_request_read_encode(1, 1, name.encode(), -1))
    while True:
        m = await link.recv_match("PARAM_VALUE", timeout_s=2.0)
        if m is None:
            return None
        if m.param_id == name:
            return decode_wire(m.param_value, m.param_type)


def _run(coro):
    return asyncio.run(asyncio.wait_for(coro, 300))


def test_pull_push_diff_against_the_bridge(tmp_path):
    async def body():
        port = free_udp_port()
        url = f"udpin://127.0.0.1:{port}"
        async with BridgeProcess(["--scenario", "hover", "--gcs-link", f"udpout://127.0.0.1:{port}",
                                  "--params", str(tmp_path / "bridge.params")]) as br:
            pulled = tmp_path / "pulled.params"
            r = await asyncio.to_thread(params_cli, "pull", str(pulled), "--link", url)
            assert r.returncode == 0, r.stderr
            rows = {p.name: p for p in read_qgc_params(pulled)}
            assert rows["COM_OF_LOSS_T"].value == pytest.approx(1.0) and rows["COM_OF_LOSS_T"].type == 9
            # every shipped file: a dry run writes nothing, the push writes and verifies, then no diff
            for f in FIRMWARE_PARAMS:
                r = await asyncio.to_thread(params_cli, "push", str(f), "--link", url, "--dry-run")
                assert r.returncode == 0 and "nothing written" in r.stdout, r.stdout + r.stderr
                r = await asyncio.to_thread(params_cli, "push", str(f), "--link", url)
                assert r.returncode == 0, r.stdout + r.stderr
                assert "0 failed" in r.stdout and "every write verified by read-back" in r.stdout
                r = await asyncio.to_thread(params_cli, "diff", str(f), "--link", url)
                # rows a later file changed back differ; the last file pushed must not
                if f == FIRMWARE_PARAMS[-1]:
                    assert r.returncode == 0 and "0 differ" in r.stdout, r.stdout
            last = {p.name: p for p in read_qgc_params(FIRMWARE_PARAMS[-1])}
            for name in ("COM_OF_LOSS_T", "MPC_THR_HOVER"):
                if name in last:
                    assert await _read(br.client, name) == pytest.approx(last[name].value, rel=1e-6)
    _run(body())


@pytest.mark.parametrize("row, why", [
    (ParamRow("COM_OF_LOSS_TX", 0.7, 9), "no such parameter"),          # a typo
    (ParamRow("COM_OBL_RC_ACT", 3.0, 9), "the file says REAL32, the vehicle has INT32"),
])
def test_a_wrong_name_or_type_refuses_the_whole_push(tmp_path, row, why):
    bad = tmp_path / "bad.params"
    bad.write_text(format_qgc_params([ParamRow("COM_OF_LOSS_T", 0.3, 9), row]))

    async def body():
        port = free_udp_port()
        async with BridgeProcess(["--scenario", "hover", "--gcs-link", f"udpout://127.0.0.1:{port}"]) as br:
            r = await asyncio.to_thread(params_cli, "push", str(bad), "--link", f"udpin://127.0.0.1:{port}",
                                        "--retries", "2", "--timeout", "0.5")
            assert r.returncode == 4, r.stdout + r.stderr
            assert "nothing written" in r.stderr and why in r.stderr
            assert await _read(br.client, "COM_OF_LOSS_T") == pytest.approx(1.0)   # unchanged
    _run(body())


def test_an_armed_vehicle_refuses_the_push(tmp_path):
    f = tmp_path / "p.params"
    f.write_text(format_qgc_params([ParamRow("COM_OF_LOSS_T", 0.3, 9)]))

    async def body():
        port = free_udp_port()
        async with BridgeProcess(["--scenario", "hover", "--gcs-link", f"udpout://127.0.0.1:{port}"]) as br:
            c = br.client
            c.send(c.mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196, 0, 0, 0, 0, 0))
            while True:
                hb = await c.recv_match("HEARTBEAT", timeout_s=3.0)
                assert hb is not None
                if hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED:
                    break
            r = await asyncio.to_thread(params_cli, "push", str(f), "--link", f"udpin://127.0.0.1:{port}")
            assert r.returncode == 4 and "armed" in r.stderr and "nothing written" in r.stderr, r.stderr
            assert await _read(c, "COM_OF_LOSS_T") == pytest.approx(1.0)
    _run(body())


def test_bad_files_and_arguments_exit_2(tmp_path):
    bad = tmp_path / "bad.params"
    bad.write_text("1\t1\tCOM_OF_LOSS_T\tfast\t9\n")
    r = params_cli("push", str(bad), "--link", "udpin://127.0.0.1:9")
    assert r.returncode == 2 and "line 1" in r.stderr and "not a valid REAL32" in r.stderr
    r = params_cli("push", str(tmp_path / "none.params"), "--link", "udpin://127.0.0.1:9")
    assert r.returncode == 2 and "file not found" in r.stderr
    r = params_cli("pull", str(tmp_path / "x.params"), "--link", "carrier-pigeon://x")
    assert r.returncode == 2 and "--link" in r.stderr

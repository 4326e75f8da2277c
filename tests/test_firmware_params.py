"""The uXRCE-DDS parameter files in firmware_params/ against PX4 v1.15.3's own parameter
metadata (etc/extras/parameters.json.xz of the SITL build beside the checkout): every name
exists with the file's type, every value is inside PX4's range and, for an enum, one of its
values. The few names a SITL build has no port for (UXRCE_DDS_CFG, SER_TEL3_BAUD) are named
here one by one, so a typo in any other name fails; their values are checked against PX4's
serial-port indices (Tools/serial/generate_config.py) instead."""

from __future__ import annotations

import ipaddress
import json
import lzma
import os
import struct
import tarfile
from pathlib import Path

import pytest

from companion.px4params import read_qgc_params
from test_companion_support import ROOT

ETHERNET = ROOT / "firmware_params" / "px4_pixhawk6x_f450_uxrce_dds.params"
TELEM3 = ROOT / "firmware_params" / "px4_pixhawk6x_f450_uxrce_dds_telem3.params"
OFFBOARD = ROOT / "firmware_params" / "px4_pixhawk6x_f450_offboard_telem2.params"

#: generated per board from its serial ports (and Ethernet), so absent from a SITL build
PORT_PARAMS = {"UXRCE_DDS_CFG", "SER_TEL3_BAUD"}
#: PX4's serial-port configuration indices (Tools/serial/generate_config.py)
PORT_INDEX = {"TELEM2": 102, "TELEM3": 103, "Ethernet": 1000}
#: the companion computer's address in the files (PX4's Ethernet setup example network)
COMPANION_IP = "10.41.10.1"
MAV_TYPE = {"Int32": 6, "Float": 9}


def _px4_metadata() -> dict[str, dict]:
    env = os.environ.get("PX4_SITL")
    here = Path(env).resolve().parent if env else ROOT.parent / "shared" / "px4-sitl"
    tars = sorted(here.glob("px4-1.15.*-sitl.tar.xz"))
    if not tars:
        pytest.skip(f"no PX4 v1.15 SITL build in {here} (its parameters.json is the reference)")
    with tarfile.open(tars[-1]) as tar:
        member = next((m for m in tar.getmembers() if m.name.endswith("etc/extras/parameters.json.xz")), None)
        if member is None:
            pytest.fail(f"{tars[-1]} has no etc/extras/parameters.json.xz")
        data = json.loads(lzma.decompress(tar.extractfile(member).read()))
    return {p["name"]: p for p in data["parameters"]}


@pytest.fixture(scope="module")
def px4():
    return _px4_metadata()


@pytest.mark.parametrize("path", [ETHERNET, TELEM3], ids=lambda p: p.name)
def test_every_row_is_a_px4_v1_15_parameter_of_its_type_and_range(px4, path):
    for row in read_qgc_params(path):
        if row.name in PORT_PARAMS:
            assert row.name not in px4, f"{row.name} is in the SITL metadata now: check it there"
            continue
        assert row.name in px4, f"{path.name}: {row.name} is not a PX4 v1.15.3 parameter"
        meta = px4[row.name]
        assert row.type == MAV_TYPE[meta["type"]], f"{row.name}: type {row.type}, PX4 has {meta['type']}"
        if "min" in meta:
            assert meta["min"] <= row.value <= meta["max"], f"{row.name}={row.value} outside PX4's range"
        if "values" in meta:
            assert row.value in {v["value"] for v in meta["values"]}, f"{row.name}={row.value} not one of PX4's"


def test_the_ethernet_file_points_px4_at_the_companions_agent(px4):
    rows = {r.name: r.value for r in read_qgc_params(ETHERNET)}
    assert rows["UXRCE_DDS_CFG"] == PORT_INDEX["Ethernet"]
    # PX4's own encoding, from its parameter description's examples (192.168.1.2, 127.0.0.1)
    for ip, documented in (("192.168.1.2", -1062731518), ("127.0.0.1", 2130706433)):
        assert f"{documented}" in px4["UXRCE_DDS_AG_IP"]["longDesc"] and ip in px4["UXRCE_DDS_AG_IP"]["longDesc"]
        assert struct.unpack("<i", struct.pack("<I", int(ipaddress.IPv4Address(ip))))[0] == documented
    agent_ip = ipaddress.IPv4Address(struct.unpack("<I", struct.pack("<i", rows["UXRCE_DDS_AG_IP"]))[0])
    assert str(agent_ip) == COMPANION_IP
    assert rows["UXRCE_DDS_PRT"] == 8888               # systemd/xrce-agent.service's udp4 -p
    assert "udp4 -p 8888" in (ROOT / "systemd" / "xrce-agent.service").read_text()


def test_the_serial_file_uses_telem3_not_the_mavlink_port():
    rows = {r.name: r.value for r in read_qgc_params(TELEM3)}
    offboard = {r.name: r.value for r in read_qgc_params(OFFBOARD)}
    assert offboard["MAV_1_CONFIG"] == PORT_INDEX["TELEM2"]
    assert rows["UXRCE_DDS_CFG"] == PORT_INDEX["TELEM3"] != offboard["MAV_1_CONFIG"]
    assert rows["SER_TEL3_BAUD"] == 921600
    assert "-b 921600" in (ROOT / "systemd" / "xrce-agent.service").read_text()


@pytest.mark.parametrize("path", [ETHERNET, TELEM3], ids=lambda p: p.name)
def test_the_offboard_failsafe_is_the_torque_paths(path):
    """The same failsafe action as over MAVLink, sooner: over DDS the torque path's setpoints stop
    into PX4's open-loop hold of the last motor outputs (companion.autopilot_fit)."""
    from companion.autopilot_fit import TORQUE_PATH_MAX_OF_LOSS_S

    rows = {r.name: r.value for r in read_qgc_params(path)}
    offboard = {r.name: r.value for r in read_qgc_params(OFFBOARD)}
    assert rows["COM_OBL_RC_ACT"] == offboard["COM_OBL_RC_ACT"]
    assert float(rows["COM_OF_LOSS_T"]) == TORQUE_PATH_MAX_OF_LOSS_S < float(offboard["COM_OF_LOSS_T"])
    # the MAVLink file turns the client off; these must come after it to turn it on
    assert offboard["UXRCE_DDS_CFG"] == 0 and rows["UXRCE_DDS_CFG"] != 0

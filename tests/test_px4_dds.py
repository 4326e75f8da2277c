"""The companion over PX4's uXRCE-DDS bridge, against real PX4 v1.15.3 SITL (SIH, the F450)
and eProsima's Micro XRCE-DDS Agent: PX4's message formats checked at start, and a whole flight
(take-off, the trajectory, landing, PX4's disarm) in ``rates`` over DDS.

Not here: ``thrust_torque`` and ``motors`` (implemented, docs/companion.md "uXRCE-DDS"): PX4
v1.15's bridge carries its topics at 100 Hz, at which the NDI-FTSMC's torque loop, tuned for
250 Hz, does not hold the vehicle (benchmarks/dds_torque_rate.py).
"""

from __future__ import annotations

import json
import shutil
import subprocess

import pytest

from sim_bridge.xrce_agent import XrceAgent, skip_reason
from test_companion_support import ROOT, companion_cmd, events

pytestmark = [pytest.mark.px4, pytest.mark.timeout(600)]

_why = skip_reason()
if _why is not None:
    pytest.skip(_why, allow_module_level=True)


@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    with XrceAgent(log_path=tmp_path_factory.mktemp("agent") / "agent.log") as a:
        yield a


def _fly(tmp_path, name: str, *extra: str, timeout_s: float = 180.0):
    log_dir = tmp_path / name
    r = subprocess.run(companion_cmd("dds_sitl", log_dir, *extra), cwd=ROOT, capture_output=True, text=True,
                       timeout=timeout_s, stdin=subprocess.DEVNULL)
    return r, log_dir


def test_a_message_set_that_is_not_px4s_is_refused_naming_the_topic(agent, px4_sih, tmp_path):
    """One field added to VehicleCommand in the companion's copy of PX4's messages: PX4's own
    hash of /fmu/in/vehicle_command (MessageFormatResponse) differs, and the link refuses before
    anything is sent (exit 4), naming the topic and the folder."""
    from companion.dds.px4_msgs import BUNDLED_DIR

    msgs = tmp_path / "px4_msgs"
    shutil.copytree(BUNDLED_DIR, msgs)
    f = msgs / "msg" / "VehicleCommand.msg"
    f.write_text(f.read_text() + "\nuint8 one_more_field\n")
    r, log_dir = _fly(tmp_path, "refused", "--link", f"dds://0?px4_msgs={msgs}", "--output", "rates",
                      "--duration", "5", timeout_s=90)
    assert r.returncode == 4, r.stdout[-2000:] + r.stderr[-2000:]
    assert "/fmu/in/vehicle_command: message hash ours" in r.stdout + r.stderr
    assert "/fmu/out/vehicle_odometry" not in (r.stdout + r.stderr).split("differ from the companion's")[-1]


def test_a_rates_flight_over_dds_takes_off_flies_lands_and_is_disarmed(agent, px4_sih_fresh, tmp_path):
    r, log_dir = _fly(tmp_path, "rates", "--output", "rates", "--duration", "10")
    out = r.stdout[-3000:] + r.stderr[-3000:]
    assert r.returncode == 0, out
    s = json.loads((log_dir / "summary.json").read_text())
    assert s["end_reason"] == "landed and disarmed", out
    assert s["link"].startswith("dds://"), s["link"]
    # PX4 v1.15's bridge: vehicle_odometry at EKF2's 100 Hz, sensor_combined capped to it
    # (measured 99.8-100.2 Hz in 4 flights, 2026-12-24)
    for name, hz in s["stream_rates_hz"].items():
        assert 90.0 <= hz <= 110.0, (name, hz)
    ev = events(log_dir)
    checked = [e["message"] for e in ev if "topics' formats confirmed" in e.get("message", "")]
    assert checked and checked[0].startswith("PX4 over uXRCE-DDS: 11 of 11 topics' formats confirmed"), checked
    assert not s["safety_trips"], s["safety_trips"]
    assert "OFFBOARD" in [b for _, b in s["mode_changes"]], s["mode_changes"]

"""Every JSON the commands write is strict (RFC 8259: missing numbers are null, never NaN)
and says its format."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from companion import jsonio


def test_non_finite_numbers_become_null_and_numpy_becomes_plain():
    doc = {"a": math.nan, "b": [1.0, math.inf, -math.inf], "c": np.float32(2.5), "d": np.arange(3),
           "e": (np.int64(4), None), "f": {"g": np.nan}}
    text = jsonio.dumps(doc)
    assert jsonio.loads_strict(text) == {"a": None, "b": [1.0, None, None], "c": 2.5, "d": [0, 1, 2],
                                         "e": [4, None], "f": {"g": None}}


def test_the_strict_reader_refuses_nan():
    with pytest.raises(ValueError, match="not strict JSON"):
        jsonio.loads_strict(json.dumps({"x": math.nan}))


def test_a_flight_log_without_truth_writes_strict_metrics(tmp_path):
    """A flight scored without a truth log has no 'true' metric: null, not NaN."""
    from companion.app.evaluation import METRICS_FORMAT
    from companion.flightlog import FlightLog

    log = FlightLog({"t": np.zeros(0)}, meta={"x": math.nan})
    log.save(tmp_path / "l.npz")
    assert FlightLog.load(tmp_path / "l.npz").meta["x"] is None
    assert METRICS_FORMAT.endswith("v1")


def _strict_lines(text: str) -> list[dict]:
    return [jsonio.loads_strict(line) for line in text.splitlines() if line.startswith("{")]


def test_every_json_the_bridge_prints_is_strict_and_says_its_format():
    import subprocess
    import sys

    from test_companion_support import ROOT, free_udp_port

    r = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "run", "--scenario", "hover", "--duration", "0.5",
                        "--status-interval", "0.1", "--link", f"udpout://127.0.0.1:{free_udp_port()}"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    lines = _strict_lines(r.stdout)
    assert {d["event"] for d in lines} >= {"ready", "status", "summary"}
    assert all(d["format"] == "sim-bridge event v1" for d in lines)


def test_every_file_and_line_a_flight_writes_is_strict_and_says_its_format(tmp_path):
    from test_companion_support import Processes, companion_cmd, free_udp_port, start_bridge

    import subprocess

    from test_companion_support import ROOT

    port = free_udp_port()
    log = tmp_path / "log"
    comp = subprocess.Popen(companion_cmd(f"udpin://127.0.0.1:{port}", log, "--scenario", "hover", "--duration", "1",
                                          "--output", "rates", "--input-max-age", "1.0"), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    bridge, _ = start_bridge([f"udpout://127.0.0.1:{port}"], None, scenario="hover")
    with Processes(comp, bridge) as pr:
        _, err = comp.communicate(timeout=120)
    assert comp.returncode == 0, err[-2000:]
    for name, fmt in (("summary.json", "companion flight summary v1"), ("config.json", "companion flight config v1"),
                      ("metrics.json", "companion flight metrics v1")):
        doc = jsonio.loads_strict((log / name).read_text())
        assert doc["format"] == fmt, name
    # no truth log given: the true-state metric is missing, as null (never NaN)
    assert all(v is None for v in jsonio.loads_strict((log / "metrics.json").read_text())["mse"]["true"].values())
    events = [jsonio.loads_strict(line) for line in (log / "events.jsonl").read_text().splitlines()]
    assert events and all(e["format"] == "companion event v1" for e in events)
    assert all(d["format"] == "sim-bridge event v1" for d in _strict_lines(pr.bridge_out))

"""The README's first command: `bin/demo` (``sim-bridge demo``) flies the paper's circle through
the bridge over UDP MAVLink in lockstep and prints the MSE table; the figures README quotes for
it are what it flies.

The flight is lockstep and seeded (the nominal scenario), so it repeats run to run: measured
the same to every printed digit on 2026-12-17 (fresh clone at 569b1cd) and 2026-12-23 (3 runs,
load 1-9, 7.306e-4, 3.520e-5, 2.171e-6 m²). The bound, 1e-3 relative, is for another machine's
last digits carried through MAVLink's float32 fields and a 100 s closed loop (measured 1.1e-10
between the compiled and the numpy reference backends on the same lockstep flights,
tests/test_bridge_mission.py), and the observer's RMSE is quoted to 4 decimals (±5e-5 rad/s).
A break it catches (2026-12-23): the PX4-mode outer loop's north k_p 1 % low (2.5 → 2.475)
moves y to 3.538e-5 (+5e-3 relative) and fails.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from test_companion_support import ROOT

#: README's demo row: true-state MSE x, y, z (m²) over the trajectory, rates; observer rate RMSE
DEMO_TRUE_MSE = {"x": 7.306e-4, "y": 3.520e-5, "z": 2.171e-6}
DEMO_OBSERVER_RMSE = {"p": 0.0146, "q": 0.0029, "r": 0.0035}
REL = 1e-3


def test_the_demo_flies_the_circle_and_its_quoted_figures(tmp_path):
    log = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "demo", "--log", str(log), "--quiet"], cwd=ROOT,
                       capture_output=True, text=True, timeout=280, stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert "MSE (eq. 43) over the trajectory, ndi_ftsmc / rates, 25000 cycles" in r.stdout, r.stdout[-2000:]
    m = json.loads((log / "companion" / "metrics.json").read_text())
    assert m["flight"]["exit_code"] == 0 and m["flight"]["end_reason"] == "landed and disarmed"
    mse = m["mse"]
    assert mse["samples"] == 25000 and mse["window_s"] == [0.0, 100.0]
    for a, v in DEMO_TRUE_MSE.items():       # quoted to 4 digits: within 6.8e-5 of REL
        assert mse["true"][a] == pytest.approx(v, rel=REL), (a, mse["true"])
    for a, v in DEMO_OBSERVER_RMSE.items():
        assert abs(mse["rate_rmse"]["observer"][a] - v) <= 5e-5 + REL * v, (a, mse["rate_rmse"])

"""Golden traces: closed-loop flights recorded before issue 21 made each piece of flight math one
implementation (controller, observer, plant, PX4's loops, mixer, wind, noise), reproduced by
whatever the code is now.

The flights (``FLIGHTS``), each through the in-process runner (sim_bridge.runner: the plant,
wind, gusts, sensor noise, the emulated PX4 inner loops, the MLNN observer, the NDI-FTSMC):

* ``case_c_<mode>``: Case C (parameter variation, wind, gusts, noise) from the ground with the
  take-off phase, 12 s, in each output mode (actuators; rates and attitude through the
  emulated PX4 loops);
* ``step``: the step scenario of tests/test_ndi_ftsmc.py (a 1 m north step at 10 s), 17 s, on
  the gyro (no observer);
* ``batch``: a batch of 4 vehicles (Case C, seeds 0–3, the MLNN observer, take-off phase), 6 s:
  the tuner's simulator.

Stored (tests/golden/<flight>.npz): every ``DECIMATE``-th row of the log's columns and
signals (the batch: its true state every 25th cycle and its scores). Compared: every stored
value to ``REL`` relative, |a − b| ≤ REL·max(1, |a|) (NaN equals NaN). Why 1e-9: on one machine
the code reproduces these to the bit; across machines the last digits of long float
computations differ (the machine spread of the 10-seed tables was measured at 2e-14,
issue 20), while a real change of the math moves them far more (a 1e-4 relative change of one
gain moves Case C's position by ~1e-7, issue 20's measurement).

Record anew only for an intended change of behaviour, and say so in the commit:

    .venv/bin/python tests/test_golden_traces.py --record
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

GOLDEN = Path(__file__).resolve().parent / "golden"
REL = 1e-9
DECIMATE = 10
FLIGHTS = ("case_c_actuators", "case_c_rates", "case_c_attitude", "step", "batch")


def _fly(name: str) -> dict[str, np.ndarray]:
    from companion.control.registry import make_controller
    from companion.takeoff import TakeoffSettings
    from sim_bridge.runner import run_closed_loop
    from sim_bridge.scenario import load_scenario

    if name == "batch":
        return _fly_batch()
    if name == "step":
        sc = load_scenario("step").with_duration(17.0)
        from companion.control.ndi_ftsmc import NdiFtsmc
        from companion.control.gains import load_gains

        vehicle = sc.nominal_vehicle()
        ctrl = NdiFtsmc(vehicle, load_gains(None))
        log = run_closed_loop(sc, ctrl, vehicle)
    else:
        mode = name.removeprefix("case_c_")
        sc = load_scenario("case_c").with_duration(12.0)
        vehicle = sc.nominal_vehicle()
        ctrl = make_controller("ndi_ftsmc", vehicle, None, mode)
        log = run_closed_loop(sc, ctrl, vehicle, takeoff=TakeoffSettings())
    out = {f"col/{k}": np.asarray(log[k], dtype=float)[::DECIMATE] for k in sorted(log.data)}
    for k in sorted(log.signals):
        out[f"sig/{k}"] = np.asarray(log.signals[k], dtype=float)[::DECIMATE]
    return out


def _fly_batch() -> dict[str, np.ndarray]:
    from companion.takeoff import TakeoffSettings
    from sim_bridge.batch import BatchedSimulation
    from sim_bridge.scenario import load_scenario

    scs = [load_scenario("case_c").with_duration(6.0).with_seed(s) for s in range(4)]
    res = BatchedSimulation(scs, None, observer="mlnn", takeoff=TakeoffSettings()).run(record=True)
    out = {"states": res.states[::25], "final_state": res.final_state, "mse_true_ned_m2": res.mse_true_ned_m2}
    for k in ("mse_true_att_rad2", "effort_n2m2", "saturation_fraction", "window_cycles", "trajectory_start_s"):
        out[k] = np.asarray(getattr(res, k), dtype=float)
    return out


def _rel(a: np.ndarray, b: np.ndarray) -> tuple[float, tuple]:
    with np.errstate(invalid="ignore"):
        same = (a == b) | (np.isnan(a) & np.isnan(b))
        d = np.where(same, 0.0, np.abs(a - b) / np.maximum(1.0, np.abs(a)))
    d = np.where(np.isnan(d), np.inf, d)        # NaN on one side only
    i = np.unravel_index(int(np.argmax(d)), d.shape) if d.size else ()
    return (float(d[i]) if d.size else 0.0), i


@pytest.mark.parametrize("name", FLIGHTS)
def test_the_flight_reproduces_its_golden_trace(name):
    path = GOLDEN / f"{name}.npz"
    stored = dict(np.load(path))
    now = _fly(name)
    assert sorted(now) == sorted(stored), (sorted(set(now) ^ set(stored)), "keys differ")
    for k in sorted(stored):
        a, b = stored[k], now[k]
        assert a.shape == b.shape, f"{name} {k}: shape {b.shape}, stored {a.shape}"
        worst, at = _rel(a, b)
        assert worst <= REL, f"{name} {k}{list(at)}: {b[at]!r} against the stored {a[at]!r} ({worst:.3g} relative)"


def _record(names) -> None:
    GOLDEN.mkdir(exist_ok=True)
    for name in names:
        np.savez_compressed(GOLDEN / f"{name}.npz", **_fly(name))
        print("recorded", GOLDEN / f"{name}.npz")


if __name__ == "__main__":
    if sys.argv[1:2] != ["--record"]:
        sys.exit(__doc__)
    _record(sys.argv[2:] or FLIGHTS)

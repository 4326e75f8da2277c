"""The compiled NDI-FTSMC (companion.control.ndi_ftsmc_compiled) gives the reference's numbers
(companion.control.ndi_ftsmc.NdiFtsmc, interpreted: the specification).

Tolerance (docs/performance.md, "Control cycle"): the setpoint, the estimate and every log
signal agree to 1e-9 relative (|a − b| ≤ 1e-9·max(1, |a|)) over closed-loop Case C flights of
2000 cycles in each output mode, and in the edge cases (saturation, landed and the external
land detector, update_attitude, resets, bad input, an observer trip); the fault messages and
counters are equal. Measured: equal to the bit everywhere (the kernels are the reference's
scalar code in the same order)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.control import ndi_ftsmc_compiled as C
from companion.control.ndi_ftsmc import NdiFtsmc, make_ndi_ftsmc
from companion.messages import Measurement, TrajectoryPoint

pytestmark = pytest.mark.skipif(not C.compiled_available(), reason="numba does not import here")

TOL = 1e-9
NAN, INF = math.nan, math.inf


def _numbers(out) -> tuple[np.ndarray, list[str]]:
    sp = out.setpoint
    vals = [float(v) for f in ("q", "rates_frd_rad_s", "torque_norm") if hasattr(sp, f) for v in getattr(sp, f)]
    vals += [sp.thrust_norm, getattr(sp, "yaw_rate_ff_rad_s", 0.0)]
    e = out.estimate
    if e is not None:
        vals += [e.t_s, *e.pos_ned_m, *e.vel_ned_m_s, *e.euler_rad, *e.rates_frd_rad_s, float(e.healthy)]
    sig = dict(out.signals)
    return np.array(vals + [sig[k] for k in sorted(sig)], dtype=float), [type(sp).__name__, e is None, *sorted(sig)]


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    with np.errstate(invalid="ignore"):
        d = np.where((a == b) | (np.isnan(a) & np.isnan(b)), 0.0, np.abs(a - b) / np.maximum(1.0, np.abs(a)))
    return float(np.max(d, initial=0.0))


def _pair(output: str, variant: str = "mlnn", params=None):
    from companion.vehicle import load_vehicle

    params = params or load_vehicle("f450")
    ref = make_ndi_ftsmc(params, None, output, variant, backend="reference")
    fast = make_ndi_ftsmc(params, None, output, variant, backend="compiled")
    assert type(ref) is NdiFtsmc and type(fast) is C.CompiledNdiFtsmc
    return ref, fast


def _flight(output: str, n: int):
    """A Case C closed-loop flight (take-off from the ground, the circle's start) with the
    compiled controller: the recorded (measurement, reference) of each cycle and its outputs."""
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulation import SimulatedVehicle

    sc = load_scenario("case_c")
    params = sc.nominal_vehicle()
    traj = sc.make_trajectory()
    sim = SimulatedVehicle(sc, params)
    ref, fast = _pair(output, params=params)
    meas = sim.measurement
    fast.reset(meas)
    rows, outs = [], []
    for _ in range(n):
        r = traj.sample(meas.t_s)
        out = fast.update(meas, r)
        rows.append((meas, r))
        outs.append(out)
        _, meas = sim.advance(out.setpoint)
    return ref, rows, outs


@pytest.mark.parametrize("output", ["actuators", "rates", "attitude"])
def test_a_closed_loop_case_c_flight_gives_the_references_numbers(output):
    ref, rows, outs = _flight(output, 2000)       # 8 s: on the ground, take-off, the circle's start
    ref.reset(rows[0][0])
    worst = 0.0
    landed = set()
    for (meas, r), out in zip(rows, outs):
        a, ka = _numbers(ref.update(meas, r))
        b, kb = _numbers(out)
        assert ka == kb
        worst = max(worst, _rel(a, b))
        landed.add(out.signals["landed"])
    assert worst <= TOL, worst
    assert landed == {0.0, 1.0}                  # both sides of the land detector were flown
    assert ref.last_fault == "" and outs[-1].signals["healthy"] == 1.0


def _meas(t, pos=(0.0, 0.0, -1.0), vel=(0.0, 0.0, 0.0), eul=(0.01, -0.02, 0.3), gyro=(0.01, 0.0, -0.01), quat=None):
    return Measurement(t, eul, gyro, pos, vel, None, quat)


def _tp(pos=(0.0, 0.0, -1.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), yaw=0.3, yaw_rate=0.0):
    return TrajectoryPoint(t_s=0.0, pos_ned_m=pos, vel_ned_m_s=vel, acc_ned_m_s2=acc, yaw_rad=yaw, yaw_rate_rad_s=yaw_rate)


def _script(k: int):
    """A cycle of the edge-case script: (call, args, landed override or "keep")."""
    t = 0.004 * k
    hover = _meas(t, pos=(0.1, -0.1, -1.0 - 0.001 * k), vel=(0.2, 0.0, -0.1))
    if k < 40:         # on the ground, then a far reference: tilt, thrust and torque limits
        return "update", (_meas(t, pos=(0.0, 0.0, 0.0)), _tp(pos=(30.0, -40.0, -20.0), vel=(3.0, 0.0, -2.0))), "keep"
    if k < 80:         # in the air, saturating: a 60 m step, a fast yaw, a large attitude error
        return "update", (_meas(t, pos=(0.0, 0.0, -2.0), vel=(1.0, -2.0, 0.5), eul=(0.6, -0.5, 3.1),
                                gyro=(2.0, -3.0, 4.0)), _tp(pos=(60.0, 0.0, -5.0), yaw=-3.0, yaw_rate=2.0)), "keep"
    if k == 80:
        return "set_landed", (True,), None
    if k < 100:        # an external detector: on the ground, a measured descent ignored
        return "update", (_meas(t, pos=(0.0, 0.0, -0.01), vel=(0.0, 0.0, 0.3)), _tp()), "keep"
    if k == 100:
        return "set_landed", (False,), None
    if k < 120:        # its "in air", within the lift-off clearance, then clear of it
        return "update", (_meas(t, pos=(0.0, 0.0, -0.02 * (k - 100)), vel=(0.0, 0.0, -0.5)), _tp(pos=(0.0, 0.0, -2.0))), "keep"
    if k == 120:
        return "set_landed", (None,), None
    bad = {
        121: _meas(t, pos=(NAN, 0.0, -1.0)),                    # non-finite input
        123: _meas(t, gyro=None),                               # no gyro: observer on the angles
        125: _meas(t, gyro=(NAN, 0.0, 0.0)),
        127: _meas(t, gyro=(0.1, 0.2)),                         # malformed vectors
        129: _meas(t, vel=None),
        131: _meas(t, eul=(0.0, INF, 0.0)),
        133: _meas(t - 0.01),                                   # the clock gone back
        135: _meas(t + 0.2),                                    # a gap: dt clamped
    }
    if k in bad:
        return "update", (bad[k], _tp()), "keep"
    if k == 137:
        return "update", (hover, _tp(pos=(NAN, 0.0, 0.0))), "keep"
    if k == 139:
        return "update", (hover, _tp(yaw_rate=INF)), "keep"
    if 140 <= k < 160:  # the test rig's call, saturating and not
        return "update_attitude", (hover, 0.3 * (k - 150), -0.2, 2.0, 0.5, 0.2 + 0.05 * (k - 150)), "keep"
    if k == 160:
        return "update_attitude", (hover, NAN, 0.0, 0.0, 0.0, 0.5), "keep"
    if k == 161:
        return "reset", (hover,), None
    if k == 170:
        return "trip", (), None                                  # NaN weights: the observer trips
    return "update", (hover, _tp(pos=(0.5, -0.5, -1.5), vel=(0.3, 0.0, 0.0))), "keep"


def _run(ctrl, n: int = 200):
    rows = []
    for k in range(n):
        call, args, _ = _script(k)
        if call == "set_landed":
            ctrl.set_landed(*args)
        elif call == "reset":
            ctrl.reset(*args)
        elif call == "trip":
            if ctrl.observer is not None:
                ctrl.observer.net.Wa[0][0, 0] = NAN
        else:
            out = getattr(ctrl, call)(*args)
            rows.append((k, _numbers(out), ctrl.last_fault, ctrl._n_nonfinite, dict(out.signals)))
    return rows


@pytest.mark.parametrize("output", ["actuators", "rates", "attitude"])
@pytest.mark.parametrize("variant", ["mlnn", "none"])
def test_edge_cases_give_the_references_numbers_faults_and_counts(output, variant):
    ref, fast = _pair(output, variant)
    for c in (ref, fast):
        c.reset(_meas(0.0, pos=(0.0, 0.0, 0.0)))
    if variant == "none":
        ref.observer = fast.observer = None
    a_rows, b_rows = _run(ref), _run(fast)
    faults = set()
    for (k, (a, ka), fa, na, _), (_, (b, kb), fb, nb, _) in zip(a_rows, b_rows):
        assert ka == kb, k
        assert _rel(a, b) <= TOL, (k, _rel(a, b))
        assert (fa, na) == (fb, nb), k
        faults.add(fa)
    # the script reached the fault paths: bad input (and without an observer a bad gyro)
    assert faults >= {"non-finite input"} | ({"non-finite gyro"} if variant == "none" else set()), faults
    assert max(r[3] for r in b_rows) >= 6        # counted alike (the reset at k = 161 clears it)
    limited = {n: max(r[4][n] for r in b_rows) for n in ("tilt_limited", "thrust_limited", "torque_limited")}
    assert limited == {"tilt_limited": 1.0, "thrust_limited": 1.0, "torque_limited": 1.0}
    if variant == "mlnn":                            # the NaN weight tripped the observer alike
        assert b_rows[-1][4]["obs_healthy"] == 0.0 and b_rows[-1][4]["observer_healthy"] == 0.0


def test_the_signals_are_a_mapping_of_the_cycles_own_values():
    ref, fast = _pair("rates")
    for c in (ref, fast):
        c.reset(_meas(0.0))
    outs = [fast.update(_meas(0.004 * k), _tp(pos=(0.1 * k, 0.0, -1.0))) for k in range(1, 4)]
    first = dict(outs[0].signals)
    r = ref.update(_meas(0.004), _tp(pos=(0.1, 0.0, -1.0)))
    assert first == r.signals and outs[0].signals == r.signals           # the first cycle's, after two more
    s = outs[-1].signals
    assert isinstance(s, C.CycleSignals) and len(s) == len(r.signals) and "s_x" in s and "nope" not in s
    assert s.get("nope", 7.0) == 7.0 and sorted(s) == sorted(r.signals) and s["healthy"] == 1.0
    s["t_traj_s"] = 1.0                                                  # writable, as a dict
    assert s["t_traj_s"] == 1.0 and s.copy()["t_traj_s"] == 1.0


def test_the_factory_builds_the_compiled_controller_and_the_reference_on_request(monkeypatch):
    from companion.control.registry import make_controller
    from companion.vehicle import load_vehicle

    v = load_vehicle("f450")
    assert make_controller("ndi_ftsmc", v, None, "rates").backend == "compiled"
    assert C.controller_class() is C.CompiledNdiFtsmc
    monkeypatch.setenv("COMPANION_CONTROLLER_BACKEND", "reference")
    assert make_controller("ndi_ftsmc", v, None, "rates").backend == "reference"
    monkeypatch.delenv("COMPANION_CONTROLLER_BACKEND")
    monkeypatch.setattr(C, "compiled_available", lambda: False)     # where numba does not import
    assert C.controller_class() is NdiFtsmc
    with pytest.raises(RuntimeError):
        C.controller_class("compiled")
    with pytest.raises(ValueError):
        C.controller_class("fast")

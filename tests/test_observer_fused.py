"""The fused observer kernel (companion.estimation.fused) gives the reference's numbers
(companion.estimation.observer.NNObserver, numpy: the specification).

Tolerances (docs/performance.md, "Control cycle"): one step from the same state and weights
agrees to 1e-12 relative (measured: a few 1e-16, BLAS's other summation order); a free-running
flight of 2000 steps to 1e-9 (measured ~1e-12 relative on the estimates); the NDI-FTSMC's
outputs over a Case C flight with either observer inside to 1e-9; trips at the same step with
the same message; bad inputs counted alike."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.estimation import OBSERVER_PRESETS, load_model
from companion.estimation.fused import FusedNNObserver, fused_available
from companion.estimation.model_io import (
    build_observer,
    observer_class,
    resolve_model_path,
)
from companion.estimation.observer import NNObserver
from companion.estimation.synthetic import simulate
from companion.vehicle import load_vehicle

pytestmark = pytest.mark.skipif(not fused_available(), reason="numba does not import here")

P = load_vehicle("f450")
DT = 0.004
FAST = dict(OBSERVER_PRESETS["fast"], learning_rate_hidden=1000.0, bias_learning_rate_hidden=1000.0)
CONFIGS = {
    "default": FAST,                                        # configs/gains/default.yaml's
    "paper": {},                                            # Table 2
    "normalised": dict(FAST, adaptation_normalisation="layer_input"),
    "no_adapt": dict(FAST, adapt=False),
}


def _pair(model: str, cfg: dict):
    net, variant, lag, _ = load_model(resolve_model_path(model))
    kw = {"variant": variant, "torque_lag_s": lag, "hover_thrust_n": P.weight_n}
    return NNObserver(net.copy(), cfg, **kw), FusedNNObserver(net.copy(), cfg, **kw)


def _vec(est) -> np.ndarray:
    return np.array(est.euler_rad + est.rates_frd_rad_s)


def _rel(a: np.ndarray, b: np.ndarray, floor: float = 1e-3) -> float:
    return float(np.max(np.abs(a - b) / np.maximum(floor, np.abs(a))))


def _sync(ref: NNObserver, fus: FusedNNObserver) -> None:
    """Put the reference's whole state (weights included) into the fused observer."""
    from companion.estimation import fused as F

    st = fus._st
    st[F.S_ANG:F.S_ANG + 3] = ref._ang
    st[F.S_W:F.S_W + 3] = ref._w
    st[F.S_YPREV:F.S_YPREV + 3] = ref._y_prev
    st[F.S_TAUF:F.S_TAUF + 3] = ref._tau_f
    st[F.S_THRF] = ref._thr_f
    st[F.S_G:F.S_G + 3] = ref._g
    st[F.S_ENORM] = ref._e_norm
    st[F.S_FBPREV_OK] = ref._fb_prev_ang is not None
    if ref._fb_prev_ang is not None:
        st[F.S_FBPREV:F.S_FBPREV + 3] = ref._fb_prev_ang
    st[F.S_FBRATES:F.S_FBRATES + 3] = ref._fb_rates
    st[F.S_GYROLP_OK] = ref._gyro_lp is not None
    if ref._gyro_lp is not None:
        st[F.S_GYROLP:F.S_GYROLP + 3] = ref._gyro_lp
    st[F.S_DEVCOUNT] = ref._dev_count
    for a, b in zip(fus.net.Wa, ref.net.Wa):
        a[:] = b


FLIGHT = simulate(P, 8.0, seed=3, gyro_noise_rad_s=0.14, angle_noise_rad=0.002)


def _inputs(k: int):
    return (DT, tuple(FLIGHT.euler_meas[k]), tuple(FLIGHT.gyro_meas[k]), tuple(FLIGHT.torque_cmd[k - 1]))


def test_the_factories_build_the_fused_observer_and_the_reference_on_request(monkeypatch):
    assert observer_class() is FusedNNObserver
    assert observer_class("reference") is NNObserver
    assert build_observer({"model": "mlnn_f450"}, P).backend == "fused"
    monkeypatch.setenv("COMPANION_OBSERVER_BACKEND", "reference")
    assert build_observer({"model": "mlnn_f450"}, P).backend == "reference"


@pytest.mark.parametrize("model,cfg", [("mlnn_f450", c) for c in CONFIGS] + [("slnn_f450", "default")])
def test_a_free_running_flight_gives_the_references_numbers(model, cfg):
    ref, fus = _pair(model, CONFIGS[cfg])
    ref.reset(tuple(FLIGHT.euler_meas[0]))
    fus.reset(tuple(FLIGHT.euler_meas[0]))
    worst = 0.0
    for k in range(1, len(FLIGHT.t_s)):
        landed = k < 100                       # the first 0.4 s on the ground
        thrust = None if k % 7 == 0 else 13.7 + 0.01 * (k % 50)
        a = ref.update(*_inputs(k), landed=landed, thrust_n=thrust)
        b = fus.update(*_inputs(k), landed=landed, thrust_n=thrust)
        worst = max(worst, _rel(_vec(a), _vec(b)))
        assert a.healthy == b.healthy
    assert ref.healthy and fus.healthy
    assert worst < 1e-9, worst
    for wa, wb in zip(ref.net.Wa, fus.net.Wa):
        assert np.max(np.abs(wa - wb)) <= 1e-9 * max(1.0, float(np.max(np.abs(wa))))
    sa, sb = ref.signals(), fus.signals()
    assert sa.keys() == sb.keys()
    assert all(abs(sa[k] - sb[k]) <= 1e-9 * max(1.0, abs(sa[k])) for k in sa)


@pytest.mark.parametrize("model", ["mlnn_f450", "slnn_f450"])
def test_one_step_from_the_same_state_agrees_to_1e_12(model):
    ref, fus = _pair(model, FAST)
    ref.reset(tuple(FLIGHT.euler_meas[0]))
    fus.reset(tuple(FLIGHT.euler_meas[0]))
    worst_est = worst_w = 0.0
    for k in range(1, 1500):
        if k % 10 == 0:
            _sync(ref, fus)
            a = ref.update(*_inputs(k), thrust_n=13.9)
            b = fus.update(*_inputs(k), thrust_n=13.9)
            worst_est = max(worst_est, _rel(_vec(a), _vec(b), 1e-6))
            worst_w = max(worst_w, max(float(np.max(np.abs(x - y))) for x, y in zip(ref.net.Wa, fus.net.Wa)))
        else:
            ref.update(*_inputs(k), thrust_n=13.9)
    assert worst_est < 1e-12 and worst_w < 1e-12, (worst_est, worst_w)


def test_trips_bad_inputs_and_recovery_are_the_references():
    cfg = dict(FAST, health={"gyro_deviation_rad_s": 1.0, "gyro_deviation_samples": 5})
    ref, fus = _pair("mlnn_f450", cfg)
    for o in (ref, fus):
        o.reset((0.0, 0.0, 0.0), (0.5, 0.0, 0.0))
    nan = math.nan
    script = []
    for k in range(1, 400):
        phi = 0.5 * k * DT
        gyro = (0.5, 0.0, 0.0) if not 150 <= k < 170 else (4.0, 0.0, 0.0)   # a gyro that disagrees
        args = [DT, (phi, 0.0, 0.1), gyro, (0.01, -0.02, 0.0)]
        if k == 20:
            args[1] = (nan, 0.0, 0.0)            # rejected
        if k == 21:
            args[0] = 0.0                        # rejected
        if k == 22:
            args[3] = (nan, 0.0, 0.0)            # torque zeroed, counted
        if k == 23:
            args[2] = (nan, 0.0, 0.0)            # gyro treated as absent
        if k in (24, 25):
            args[2] = None
        if k == 26:
            args[0] = 0.0021                     # another dt
        script.append(args)
    for k, args in enumerate(script, start=1):
        if k == 250:
            ref.recover()
            fus.recover()
        a, b = ref.update(*args), fus.update(*args)
        assert a.healthy == b.healthy and a.reason == b.reason, (k, a.reason, b.reason)
        assert _rel(_vec(a), _vec(b)) < 1e-9, k
        assert (ref.trips, ref.rejected) == (fus.trips, fus.rejected), k
    assert ref.trips == 1 and ref.rejected == 3 and ref.healthy


def test_nan_weights_and_a_weight_norm_trip_with_the_references_message():
    for poison in ("nan", "norm"):
        ref, fus = _pair("mlnn_f450", dict(FAST, health={"weight_norm_max": 60.0}))
        for o in (ref, fus):
            o.reset((0.0, 0.0, 0.0))
            o.update(DT, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
            if poison == "nan":
                o.net.Wa[2][0, 0] = math.nan
            else:
                o.net.Wa[1] *= 10.0
        a = ref.update(DT, (0.001, 0.0, 0.0), (0.1, 0.0, 0.0), (0.0, 0.0, 0.0))
        b = fus.update(DT, (0.001, 0.0, 0.0), (0.1, 0.0, 0.0), (0.0, 0.0, 0.0))
        assert not a.healthy and (a.reason, a.healthy) == (b.reason, b.healthy), (a.reason, b.reason)
        assert _rel(_vec(a), _vec(b)) < 1e-12


def _flight(output: str, n: int):
    """A Case C closed-loop flight with the fused observer: the recorded (measurement,
    reference) of each cycle and the controller's outputs."""
    from companion.control.ndi_ftsmc import make_ndi_ftsmc
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulation import SimulatedVehicle

    sc = load_scenario("case_c")
    params = sc.nominal_vehicle()
    traj = sc.make_trajectory()
    sim = SimulatedVehicle(sc, params)
    ctrl = make_ndi_ftsmc(params, None, output)
    assert ctrl.observer.backend == "fused"
    meas = sim.measurement
    ctrl.reset(meas)
    rows, outs = [], []
    for _ in range(n):
        ref = traj.sample(meas.t_s)
        out = ctrl.update(meas, ref)
        rows.append((meas, ref))
        outs.append(out)
        _, meas = sim.advance(out.setpoint)
    return params, rows, outs


def _numbers(out) -> np.ndarray:
    sp = out.setpoint
    fields = [getattr(sp, f) for f in ("q", "rates_frd_rad_s", "torque_norm") if hasattr(sp, f)]
    vals = [v for f in fields for v in f] + [sp.thrust_norm]
    vals += [out.signals[k] for k in sorted(out.signals)]
    return np.array(vals, dtype=float)


@pytest.mark.parametrize("output", ["rates", "actuators"])
def test_the_controllers_outputs_over_a_flight_are_the_same_with_either_observer(output, monkeypatch):
    from companion.control.ndi_ftsmc import make_ndi_ftsmc

    params, rows, outs = _flight(output, 2000)        # 8 s: take-off and the circle's start
    monkeypatch.setenv("COMPANION_OBSERVER_BACKEND", "reference")
    ctrl = make_ndi_ftsmc(params, None, output)
    assert ctrl.observer.backend == "reference"
    ctrl.reset(rows[0][0])
    worst = 0.0
    for (meas, ref), out in zip(rows, outs):
        a = _numbers(ctrl.update(meas, ref))
        worst = max(worst, float(np.max(np.abs(a - _numbers(out)) / np.maximum(1.0, np.abs(a)))))
    assert worst < 1e-9, worst


def test_the_fused_observers_estimate_is_a_plain_rate_estimate():
    from dataclasses import FrozenInstanceError, asdict

    from companion.estimation.observer import RateEstimate

    ref, fus = _pair("mlnn_f450", FAST)
    for o in (ref, fus):
        o.reset((0.1, 0.0, 0.0))
    a, b = ref.update(*_inputs(1)), fus.update(*_inputs(1))
    assert type(b) is RateEstimate and asdict(a).keys() == asdict(b).keys() and b.reason == "" and b.healthy
    assert b == RateEstimate(b.euler_rad, b.rates_frd_rad_s, True) and hash(b) == hash(RateEstimate(*asdict(b).values()))
    with pytest.raises(FrozenInstanceError):
        b.healthy = False

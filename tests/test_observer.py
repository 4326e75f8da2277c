"""The MLNN / single-layer observer: structure, discretisation, adaptation, e-modification,
convergence on a known system. (Health monitor, model files, training: the other
test_observer_*.py files.)"""

import math

import numpy as np
import pytest

from companion.estimation import OBSERVER_PRESETS, Mlp, load_observer
from companion.estimation.observer import discretise, error_matrices, output_sensitivity
from companion.estimation.synthetic import simulate
from companion.frames import wrap_pi
from companion.vehicle import load_vehicle

P = load_vehicle("f450")
DT = 0.004


@pytest.fixture(scope="module")
def flight():
    # 6 s of the rotational rigid body, noise-free angles, noisy gyro (Case-like variance 0.02)
    return simulate(P, 6.0, seed=11, gyro_noise_rad_s=math.sqrt(0.02))


def run(obs, f, rates0=(0.0, 0.0, 0.0), angle_noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    obs.reset(tuple(f.euler_meas[0]), rates0)
    est = np.zeros_like(f.rates_true)
    est[0] = rates0
    for k in range(1, len(f.t_s)):
        y = f.euler_meas[k] + (rng.normal(0.0, angle_noise, 3) if angle_noise else 0.0)
        e = obs.update(DT, tuple(y), tuple(f.gyro_meas[k]), tuple(f.torque_cmd[k - 1]))
        est[k] = e.rates_frd_rad_s
    return est


def rmse(a, b):
    return np.sqrt(np.mean((a - b) ** 2, axis=0))


@pytest.mark.parametrize("preset", ["paper", "fast"])
def test_output_sensitivity_is_minus_identity_over_beta(preset):
    g, b = OBSERVER_PRESETS[preset]["gamma"], OBSERVER_PRESETS[preset]["beta"]
    h, bm, c = error_matrices(g, b)
    num = c @ np.linalg.solve(h, bm)
    assert np.allclose(num, output_sensitivity(g, b) * np.eye(3), rtol=1e-12, atol=1e-15)
    # and the error poles are those of s² + γ s + β
    poles = np.sort(np.linalg.eigvals(h).real)
    expect = np.sort(np.roots([1.0, g, b]).real)
    assert np.allclose(np.unique(poles.round(6)), np.unique(expect.round(6)))


@pytest.mark.parametrize("gamma, beta, dt", [(238.0, 205.0, 0.004), (80.0, 1600.0, 0.004), (2000.0, 205.0, 0.004)])
def test_exact_discretisation_matches_fine_integration_and_is_stable(gamma, beta, dt):
    phi, psi, q = discretise(gamma, beta, dt)
    assert max(abs(np.linalg.eigvals(phi))) < 1.0          # stable at any gain
    h = np.array([[-gamma, 1.0], [-beta, 0.0]])
    z0 = np.array([0.3, -1.2])
    u0, du = np.array([2.0, -5.0]), np.array([0.7, 3.0])
    z, n = z0.copy(), 40000
    for i in range(n):                                     # RK2 with the ramp input
        s = i * dt / n
        f1 = h @ z + u0 + du * s / dt
        zm = z + 0.5 * dt / n * f1
        z = z + dt / n * (h @ zm + u0 + du * (s + 0.5 * dt / n) / dt)
    assert np.allclose(phi @ z0 + psi @ u0 + q @ du, z, rtol=1e-6, atol=1e-9)
    # the explicit Euler map the exact step replaces: marginal for the paper gain, unstable past it
    euler = np.eye(2) + dt * h
    if gamma * dt > 2.0:
        assert max(abs(np.linalg.eigvals(euler))) > 1.0


def test_backprop_update_is_the_gradient_step():
    net = Mlp(4, (5, 6), 3, rng=np.random.default_rng(3), in_scale=[2.0] * 4, out_scale=[3.0, 1.0, 0.5])
    x = np.array([0.3, -0.2, 0.5, 1.0])
    delta = np.array([0.4, -1.0, 0.25])
    rate = 1e-3
    w0 = [w.copy() for w in net.Wa]

    def j(wa_list):
        trial = net.copy()
        for t, w in zip(trial.Wa, wa_list):
            t[:] = w
        return float(delta @ trial.forward(x))

    grads = []
    for li, w in enumerate(w0):
        g = np.zeros_like(w)
        for idx in np.ndindex(w.shape):
            wp = [v.copy() for v in w0]
            wm = [v.copy() for v in w0]
            wp[li][idx] += 1e-6
            wm[li][idx] -= 1e-6
            g[idx] = (j(wp) - j(wm)) / 2e-6
        grads.append(g)
    net.forward(x)
    net.adapt(delta, [np.full(n + 1, rate) for n in net.sizes[:-1]], 1.0)
    for w_new, w_old, g in zip(net.Wa, w0, grads):
        assert np.allclose(w_new - w_old, rate * g, rtol=1e-5, atol=1e-10)


def test_mlnn_and_slnn_share_one_code_path():
    a = load_observer("mlnn", P)
    b = load_observer("slnn", P)
    assert type(a) is type(b) and type(a.net) is type(b.net)
    assert a.net.hidden == (10, 12, 12, 20) and b.net.hidden == (20,)
    assert a.variant == "mlnn" and b.variant == "slnn"


@pytest.mark.parametrize("model", ["mlnn", "slnn"])
def test_observer_tracks_a_known_system(flight, model):
    late = slice(int(1.0 / DT), None)
    gyro = rmse(flight.gyro_meas[late], flight.rates_true[late])
    fast = load_observer(model, P, OBSERVER_PRESETS["fast"])
    err = rmse(run(fast, flight)[late], flight.rates_true[late])
    assert fast.healthy, fast.reason
    assert np.all(err < 0.05) and np.all(err < 0.3 * gyro), (err, gyro)
    # the network is what makes it work: with Ĝ = 0 the same gains lag far behind
    untrained = rmse(run(load_observer(f"random:{model}", P, OBSERVER_PRESETS["fast"]), flight)[late],
                     flight.rates_true[late])
    assert np.all(err < 0.3 * untrained), (err, untrained)
    # the paper's gains: healthy but much looser — its slow error pole (−0.86 rad/s) turns
    # every error of Ĝ into a rate error (docs/observer.md); here about the gyro's noise
    paper = load_observer(model, P)
    err_p = rmse(run(paper, flight)[late], flight.rates_true[late])
    assert paper.healthy and np.all(err_p < 0.25) and np.all(err_p > err), (err_p, err)


@pytest.mark.parametrize("preset, settle_s, bound", [("fast", 0.5, 0.1), ("paper", 5.0, 0.25)])
def test_observer_converges_from_a_wrong_start(flight, preset, settle_s, bound):
    # 1 rad/s off on every axis. The paper's γ = 238, β = 205 leave a slow error pole at
    # −0.86 rad/s (s² + γ s + β), so it needs seconds; the fast preset's double pole at −40 does not.
    long = simulate(P, settle_s + 1.0, seed=12) if settle_s > 5.0 else flight
    obs = load_observer("mlnn", P, OBSERVER_PRESETS[preset])
    est = run(obs, long, rates0=(1.0, -1.0, 0.8))
    late = slice(int(settle_s / DT), None)
    err = rmse(est[late], long.rates_true[late])
    assert np.all(err < bound), err
    assert np.all(np.abs(est[1] - long.rates_true[1]) > 0.5)       # it did start off


def test_fast_preset_tracks_tighter(flight):
    late = slice(int(2.0 / DT), None)
    paper = rmse(run(load_observer("mlnn", P), flight)[late], flight.rates_true[late])
    fast = rmse(run(load_observer("mlnn", P, OBSERVER_PRESETS["fast"]), flight)[late], flight.rates_true[late])
    assert np.all(fast < paper)


def test_weights_stay_bounded_under_noise(flight):
    obs = load_observer("mlnn", P)
    n0 = np.array(obs.weight_norms)
    run(obs, flight, angle_noise=0.003, seed=5)
    n1 = np.array(obs.weight_norms)
    assert obs.healthy and np.isfinite(n1).all()
    assert np.all(n1 < 1.5 * n0 + 1.0), (n0, n1)


def _spin_up(upsilon: float, seconds: float = 4.0) -> list[float]:
    """A persistent error the network is not allowed to remove: the body spins up in yaw at
    20 rad/s² while Ĝ is clipped at 2 rad/s², so e_y stays ≈ 0.085 rad for good. The gradient
    law integrates that error into the weights; the e-modification −Υ‖e‖Ŵ bounds them."""
    cfg = {"upsilon": upsilon, "g_max_rad_s2": 2.0,
           "health": {"weight_norm_max": 1e9, "gyro_deviation_rad_s": 1e3}}
    obs = load_observer("random:mlnn", P, cfg)
    obs.reset((0.0, 0.0, 0.0))
    norms = []
    n = int(seconds / DT)
    for k in range(1, n + 1):
        t = k * DT
        obs.update(DT, (0.0, 0.0, wrap_pi(0.5 * 20.0 * t * t)), None, (0.0, 0.0, 0.0))
        if k % (n // 4) == 0:
            norms.append(max(obs.weight_norms))
    assert obs.healthy
    return norms


def test_e_modification_bounds_the_weights():
    without = _spin_up(0.0)
    with_emod = _spin_up(20.0)
    assert without[-1] > 150.0, without                  # grows past any reasonable bound ...
    assert without[-1] > 1.4 * without[-2]                 # ... and is still growing
    assert with_emod[-1] < 60.0, with_emod                 # bounded ...
    assert with_emod[-1] < 1.1 * with_emod[-2]             # ... and levelled off


def test_yaw_wraps_without_a_glitch():
    obs = load_observer("mlnn", P, OBSERVER_PRESETS["fast"])
    r = 2.0
    psi0 = math.pi - 0.5
    obs.reset((0.0, 0.0, psi0), (0.0, 0.0, r))
    worst = 0.0
    for k in range(1, 250):
        e = obs.update(DT, (0.0, 0.0, wrap_pi(psi0 + r * k * DT)), None, (0.0, 0.0, 0.0))
        worst = max(worst, abs(e.rates_frd_rad_s[2] - r), abs(wrap_pi(e.euler_rad[2] - (psi0 + r * k * DT))))
    assert worst < 0.2
    assert -math.pi <= e.euler_rad[2] < math.pi


def _plain_step(net, x, delta, rates):
    """The unnormalised law written out: W_i += δ_i ⊗ (rate_i ⊙ [h_{i−1}; 1])."""
    ref = net.copy()
    ref.forward(x)
    a = [v.copy() for v in ref._a]
    d = delta * ref.out_scale
    deltas = [None] * ref.n_layers
    for i in range(ref.n_layers - 1, -1, -1):
        deltas[i] = d
        if i > 0:
            h = a[i][:-1]
            d = (ref.Wa[i][:, :-1].T @ d) * h * (1.0 - h)
    return [w + np.outer(dl, r * ai) for w, dl, r, ai in zip(ref.Wa, deltas, rates, a)], deltas, a


def test_adaptation_normalisation_off_is_the_plain_law_and_on_is_bounded():
    net = Mlp(4, (5, 6), 3, rng=np.random.default_rng(5), in_scale=[2.0] * 4, out_scale=[3.0, 1.0, 0.5])
    net.Wa[0][:, :-1] *= 1e-4          # so that the huge input below does not saturate the sigmoids
    delta = np.array([0.4, -1.0, 0.25])
    rates = [np.full(n + 1, 0.2) for n in net.sizes[:-1]]
    for x in (np.array([3e3, -2e3, 5e3, 1e4]) * 1e-4, np.array([3e3, -2e3, 5e3, 1e4])):   # ordinary, huge
        expected, deltas, a = _plain_step(net, x, delta, rates)
        off = net.copy()
        off.forward(x)
        off.adapt(delta, rates, 1.0)                           # default: disabled
        off2 = net.copy()
        off2.forward(x)
        off2.adapt(delta, rates, 1.0, normalise=False)
        for w, w2, e in zip(off.Wa, off2.Wa, expected):
            assert np.array_equal(w, w2) and np.allclose(w, e, rtol=1e-12, atol=1e-15)
        on = net.copy()
        on.forward(x)
        on.adapt(delta, rates, 1.0, normalise=True)
        for i, (w_new, w_old) in enumerate(zip(on.Wa, net.Wa)):
            step = np.linalg.norm(w_new - w_old)
            # ‖δ ⊗ ϑa/(1 + ‖a‖²)‖ = ϑ‖δ‖‖a‖/(1 + ‖a‖²) ≤ ϑ‖δ‖/2 whatever the input
            assert step <= 0.2 * np.linalg.norm(deltas[i]) / 2.0 + 1e-15
            plain = np.linalg.norm(expected[i] - w_old)
            assert np.isclose(step, plain / (1.0 + a[i] @ a[i]), rtol=1e-10)
    # with the huge input the plain first-layer step is not bounded that way (the test can fail)
    assert np.linalg.norm(expected[0] - net.Wa[0]) > 100 * 0.2 * np.linalg.norm(deltas[0])


def test_adaptation_normalisation_option():
    from companion.config import ConfigError
    from companion.estimation.config import observer_config

    assert observer_config({})["adaptation_normalisation"] == "none"
    with pytest.raises(ConfigError) as exc:
        observer_config({"adaptation_normalisation": "l2"}, "gains.yaml")
    assert exc.value.key == "observer.adaptation_normalisation" and "layer_input" in str(exc.value)
    f = simulate(P, 1.0, seed=3, gyro_noise_rad_s=0.05)
    base = run(load_observer("mlnn", P, OBSERVER_PRESETS["fast"]), f)
    same = run(load_observer("mlnn", P, {**OBSERVER_PRESETS["fast"], "adaptation_normalisation": "none"}), f)
    norm = load_observer("mlnn", P, {**OBSERVER_PRESETS["fast"], "adaptation_normalisation": "layer_input"})
    other = run(norm, f)
    assert np.array_equal(base, same)
    assert norm.healthy and not np.array_equal(base, other)


# --- one implementation: the owners and the backends ------------------------------------------
def test_the_factories_build_the_one_observer_compiled_unless_told(monkeypatch):
    from companion.estimation import build_observer
    from companion.estimation.observer import NNObserver

    monkeypatch.delenv("COMPANION_KERNELS", raising=False)
    obs = build_observer({"model": "mlnn_f450"}, P)
    assert type(obs) is NNObserver and obs.backend == "compiled"
    assert load_observer("slnn", P, backend="interpreted").backend == "interpreted"
    monkeypatch.setenv("COMPANION_KERNELS", "interpreted")
    assert build_observer(None, P).backend == "interpreted"
    assert build_observer(None, P, backend="compiled").backend == "compiled"     # explicit beats the environment
    with pytest.raises(ValueError, match="kernel backend 'fused'"):
        build_observer(None, P, backend="fused")


def test_the_estimate_is_a_plain_rate_estimate():
    from dataclasses import FrozenInstanceError

    from companion.estimation.observer import RateEstimate

    obs = load_observer("mlnn", P, OBSERVER_PRESETS["fast"])
    obs.reset((0.1, 0.0, 0.0))
    b = obs.update(DT, (0.1, 0.001, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert type(b) is RateEstimate and b.reason == "" and b.healthy
    assert b == RateEstimate(b.euler_rad, b.rates_frd_rad_s, True) and hash(b) == hash(RateEstimate(
        b.euler_rad, b.rates_frd_rad_s, True, ""))
    assert all(type(v) is float for v in b.euler_rad + b.rates_frd_rad_s)
    with pytest.raises(FrozenInstanceError):
        b.healthy = False


FLIGHT = simulate(P, 3.0, seed=3, gyro_noise_rad_s=0.14, angle_noise_rad=0.002)
FAST_HIDDEN = dict(OBSERVER_PRESETS["fast"], learning_rate_hidden=1000.0, bias_learning_rate_hidden=1000.0)


def _vehicle_inputs(k: int, i: int) -> tuple:
    """Vehicle i's inputs at step k: the flight's, shifted per vehicle, with row-specific events:
    vehicle 0 on the ground for the first 40 steps, vehicle 1 a gyro 4 rad/s off for steps 150–180
    (its tight health bound trips it) and a NaN angle at step 30 (rejected), vehicle 2 a NaN
    torque at step 60 (zeroed, counted) and no thrust (NaN: the hover thrust) every 7th step."""
    j = 1 + (k + 37 * i) % (len(FLIGHT.t_s) - 1)
    eul = FLIGHT.euler_meas[j].copy()
    gyro = FLIGHT.gyro_meas[j].copy()
    tau = FLIGHT.torque_cmd[j - 1].copy()
    thrust = 13.7 + 0.01 * ((k + i) % 50)
    if i == 1 and 150 <= k < 180:
        gyro[0] += 4.0
    if i == 1 and k == 30:
        eul[0] = math.nan
    if i == 2 and k == 60:
        tau[1] = math.nan
    if i == 2 and k % 7 == 0:
        thrust = math.nan
    return eul, gyro, tau, thrust, (i == 0 and k < 40)


def _rows(variant: str):
    """Three observers of one network shape, each its own weights and configuration."""
    from companion.estimation import load_model
    from companion.estimation.model_io import resolve_model_path
    from companion.estimation.observer import NNObserver

    net, var, lag, _ = load_model(resolve_model_path(f"{variant}_f450"))
    cfgs = [FAST_HIDDEN, dict(FAST_HIDDEN, health={"gyro_deviation_rad_s": 1.0, "gyro_deviation_samples": 5}),
            dict(OBSERVER_PRESETS["paper"], adaptation_normalisation="layer_input")]
    out = []
    for i, cfg in enumerate(cfgs):
        n = net.copy()
        for w in n.Wa:
            w *= 1.0 + 0.01 * i
        out.append(NNObserver(n, cfg, variant=var, torque_lag_s=lag, hover_thrust_n=P.weight_n))
    return out


@pytest.mark.parametrize("variant", ["mlnn", "slnn"])
def test_row_i_of_a_batch_is_the_single_observer_to_the_bit(variant):
    """A batch of three (different weights, gains, normalisation, starting states; one row
    landed, one tripped, one with bad inputs) against the three observers stepped one by one."""
    from companion.estimation.observer_batch import BatchedNNObserver

    singles = _rows(variant)
    batch = BatchedNNObserver(_rows(variant))
    rng = np.random.default_rng(4)
    eul0, rates0 = rng.normal(0, 0.1, (3, 3)), rng.normal(0, 0.5, (3, 3))
    batch.reset(eul0, rates0)
    for i, o in enumerate(singles):
        o.reset(tuple(eul0[:, i]), tuple(rates0[:, i]))
    for k in range(1, 301):
        ins = [_vehicle_inputs(k, i) for i in range(3)]
        ang, rates = batch.update(DT, *(np.array([v[c] for v in ins]).T for c in range(3)),
                                  np.array([v[4] for v in ins]), np.array([v[3] for v in ins]))
        for i, o in enumerate(singles):
            eul, gyro, tau, thrust, landed = ins[i]
            e = o.update(DT, tuple(eul), tuple(gyro), tuple(tau), landed, thrust)
            assert ang[:, i].tolist() == list(e.euler_rad) and rates[:, i].tolist() == list(e.rates_frd_rad_s), (k, i)
            assert (bool(batch.healthy[i]), int(batch.trips[i]), int(batch.rejected[i])) == (
                e.healthy, o.trips, o.rejected), (k, i)
    assert [o.healthy for o in singles] == [True, False, True] and batch.reasons()[1] == singles[1].reason
    assert "from the gyro" in singles[1].reason and batch.reasons()[0] == batch.reasons()[2] == ""
    assert [o.rejected for o in singles] == [0, 1, 1]
    for i, o in enumerate(singles):
        for wb, ws in zip(batch.W, o.net.Wa):
            assert np.array_equal(wb[i], ws)
        assert not np.array_equal(o.net.Wa[-1], o._pretrained.Wa[-1])      # it did adapt


def test_the_interpreted_kernels_give_the_compiled_numbers():
    """The same source run by CPython (companion.jit's "interpreted" backend, the inner kernels
    interpreted too) against the compiled kernels: 300 steps with a trip and a recovery, to
    1e-12 relative (measured: equal)."""
    from companion.estimation.observer_batch import BatchedNNObserver

    cfg = dict(FAST_HIDDEN, health={"gyro_deviation_rad_s": 1.0, "gyro_deviation_samples": 5})
    a = load_observer("mlnn", P, cfg, backend="compiled")
    b = load_observer("mlnn", P, cfg, backend="interpreted")
    worst = 0.0
    for o in (a, b):
        o.reset(tuple(FLIGHT.euler_meas[0]))
    for k in range(1, 301):
        eul, gyro, tau, thrust, landed = _vehicle_inputs(k, 1)
        if k == 250:
            a.recover()
            b.recover()
        ea = a.update(DT, tuple(eul), tuple(gyro), tuple(tau), k < 20, thrust)
        eb = b.update(DT, tuple(eul), tuple(gyro), tuple(tau), k < 20, thrust)
        va, vb = np.array(ea.euler_rad + ea.rates_frd_rad_s), np.array(eb.euler_rad + eb.rates_frd_rad_s)
        worst = max(worst, float(np.max(np.abs(va - vb) / np.maximum(1e-3, np.abs(va)))))
        assert (ea.healthy, ea.reason, a.trips, a.rejected) == (eb.healthy, eb.reason, b.trips, b.rejected), k
    assert a.trips == 1 and a.healthy
    assert worst <= 1e-12, worst
    for wa, wb in zip(a.net.Wa, b.net.Wa):
        assert np.max(np.abs(wa - wb)) <= 1e-12 * np.max(np.abs(wa))
    # the batch's loop over the rows, interpreted
    bc = BatchedNNObserver([a, a], backend="compiled")
    bi = BatchedNNObserver([a, a], backend="interpreted")
    for k in range(1, 21):
        ins = [_vehicle_inputs(k, i) for i in range(2)]
        args = [*(np.array([v[c] for v in ins]).T for c in range(3)), np.array([v[4] for v in ins]),
                np.array([v[3] for v in ins])]
        for x, y in zip(bc.update(DT, *args), bi.update(DT, *args)):
            assert np.allclose(x, y, rtol=1e-12, atol=0.0)

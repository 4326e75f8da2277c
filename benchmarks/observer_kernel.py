"""The effective gain of the observer's online law, per net (docs/observer.md, "MLNN vs
single layer").

One step of the modified back-propagation changes Ĝ by dt·K(x)·e_y/β, K = Σ_l ϑ_l ‖a_{l−1}‖²
B_l B_lᵀ (B_l = ∂Ĝ/∂z_l, a_{l−1} = [h; 1] the layer's input): with the same ϑ, two nets get
different gains. Linearised, the adaptation is an integral action Ĝ̇ = (K/β) e_y and the
angle-error dynamics per axis become s³ + γ s² + β s + K/β (stable only for K/β < γ β).

Flies the Case C circle with the NDI-FTSMC + MLNN (as `sim-bridge evaluate` does), replays
it through each shipped model and prints K/β averaged over the flight (every 20th step)::

    .venv/bin/python benchmarks/observer_kernel.py [--scenario case_c] [--hidden-lr 50] \
        [--normalise --lr-scale 10] \
        [--gamma 80 --beta 1600 --output-lr 1000]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_bridge.training.dataset import commanded_wrench  # noqa: E402
from companion.estimation.model_io import load_observer  # noqa: E402
from companion.vehicle import load_vehicle  # noqa: E402


def kernels(net, lrs, normalise: bool = False) -> list[np.ndarray]:
    """Per-layer 3×3 kernels for the input last given to net.forward() (``normalise``: the
    ``layer_input`` law, each layer's step divided by 1 + ‖a_{l−1}‖²)."""
    b = np.diag(net.out_scale)
    out = []
    for layer in range(net.n_layers - 1, -1, -1):
        a = net._a[layer]
        a2 = float(a @ a)
        out.append(lrs[layer] * (a2 / (1.0 + a2) if normalise else a2) * (b @ b.T))
        if layer > 0:
            h = net._a[layer][:-1]
            b = (b @ net.Wa[layer][:, :-1]) * (h * (1.0 - h))[None, :]
    return out[::-1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="case_c")
    ap.add_argument("--hidden-lr", type=float, default=None, help="ϑ = μ of the sigmoid layers (default: the gains file's)")
    ap.add_argument("--normalise", action="store_true", help="observer.adaptation_normalisation: layer_input")
    ap.add_argument("--gamma", type=float, default=None, help="observer γ (default: the gains file's)")
    ap.add_argument("--beta", type=float, default=None, help="observer β (default: the gains file's)")
    ap.add_argument("--output-lr", type=float, default=1000.0, help="ϑ = μ of the output layer")
    ap.add_argument("--lr-scale", type=float, default=1.0, help="multiply every ϑ, μ by this (after --hidden-lr)")
    args = ap.parse_args()
    from companion.control.registry import make_controller
    from sim_bridge.runner import run_closed_loop
    from sim_bridge.scenario import load_scenario

    v = load_vehicle("f450")
    sc = load_scenario(args.scenario)
    log = run_closed_loop(sc, make_controller("ndi_ftsmc", v, None, "actuators"), v)
    dt = 1.0 / sc.control_rate_hz
    thrust, tau = commanded_wrench(log.motor_cmd, v)
    start = int(np.flatnonzero(~log.on_ground.astype(bool))[0]) + 50
    hid = 50.0 if args.hidden_lr is None else args.hidden_lr
    cfg = {"learning_rate_hidden": hid * args.lr_scale, "bias_learning_rate_hidden": hid * args.lr_scale,
           "learning_rate_output": args.output_lr * args.lr_scale,
           "bias_learning_rate_output": args.output_lr * args.lr_scale,
           "adaptation_normalisation": "layer_input" if args.normalise else "none"}
    cfg.update({k: v for k, v in (("gamma", args.gamma), ("beta", args.beta)) if v is not None})
    for model in ("mlnn_f450", "slnn_f450"):
        obs = load_observer(model, v, cfg)
        obs.reset(tuple(log.meas_euler[start]), tuple(log.meas_gyro[start]))
        acc, n, h2 = None, 0, 0.0
        for k in range(start + 1, len(log)):
            obs.update(dt, tuple(log.meas_euler[k]), tuple(log.meas_gyro[k]), tuple(tau[k - 1]),
                       thrust_n=float(thrust[k - 1]))
            if k % 20 == 0:
                ks = kernels(obs.net, obs._lr_w, obs.adapt_normalise)
                acc = ks if acc is None else [a + x for a, x in zip(acc, ks)]
                h = obs.net._a[-1][:-1]
                h2 += float(h @ h)
                n += 1
        per = [a / n / obs.beta for a in acc]
        tot = sum(per)
        print(f"{model} ({args.scenario}, rates {obs._lr_w}): last hidden ‖h‖² {h2 / n:.2f}")
        for i, p in enumerate(per):
            print(f"  layer {i}: diag K/β {np.round(np.diag(p), 0)}")
        print(f"  total K/β [1/s³] (rows p, q, r):\n{np.round(tot, 0)}")
        for ax, kk in zip("pqr", np.diag(tot)):
            r = np.roots([1.0, obs.gamma, obs.beta, kk])
            c = r[np.argmax(r.imag)]
            print(f"  {ax}: s³+γs²+βs+{kk:.0f}: slow pair {c.real:.3f}±{abs(c.imag):.3f}j "
                  f"(ζ {-c.real / abs(c):.3f}, {abs(c) / 2 / np.pi:.2f} Hz); bound γβ = {obs.gamma * obs.beta:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

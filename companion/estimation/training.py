"""Offline pre-training of the observer network with torch (only this module imports torch).

Data: rows of (network input as the run time forms it, true angular acceleration ω̇).
The run-time input uses the observer's rate estimate; offline we use the true rates plus
the gyro-like noise of the flight, which is what a converged observer delivers.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from .model_io import VARIANTS
from .network import Mlp
from .observer import INPUT_NAMES


@dataclass
class Dataset:
    x: np.ndarray               # (n, len(INPUT_NAMES))
    y: np.ndarray               # (n, 3) rad/s²
    sources: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.x.shape[0])

    @staticmethod
    def concat(parts: Sequence["Dataset"]) -> "Dataset":
        return Dataset(np.vstack([p.x for p in parts]), np.vstack([p.y for p in parts]),
                       [s for p in parts for s in p.sources])


def torque_inputs(torque_cmd: np.ndarray, dt_s: float, lag_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The observer's torque preprocessing for each step k (command ``torque_cmd[k]`` held
    over [t_k, t_k+1]): (acting torque at mid-step, command − that), the same recursion as
    NNObserver.update, starting from the first command (the observer starts from the
    hover thrust and zero torque; the first ``skip`` rows of make_dataset cover that)."""
    n = len(torque_cmd)
    mid = np.zeros_like(torque_cmd)
    kf = 1.0 - math.exp(-dt_s / lag_s) if lag_s > 0 else 1.0
    kh = 1.0 - math.exp(-0.5 * dt_s / lag_s) if lag_s > 0 else 1.0
    f = np.array(torque_cmd[0], dtype=float) if n else np.zeros(3)
    for i in range(n):
        c = torque_cmd[i]
        mid[i] = f + kh * (c - f)
        f = f + kf * (c - f)
    return mid, torque_cmd - mid


def make_dataset(euler_meas: np.ndarray, rates: np.ndarray, torque_cmd: np.ndarray, thrust_cmd: np.ndarray,
                 rates_true: np.ndarray, dt_s: float, lag_s: float, source: str, valid: np.ndarray | None = None,
                 skip: int = 5) -> Dataset:
    """Rows as the run-time network sees them (INPUT_NAMES order) for each step k, with the
    target the mean angular acceleration over the step, (ω_{k+1} − ω_k)/dt from the true
    rates. ``rates`` is what the network is fed (true rates, possibly with noise);
    ``thrust_cmd`` (n,) the collective thrust commanded with ``torque_cmd``;
    ``valid[k]`` false drops step k; ``skip`` drops the first steps (filter warm-up)."""
    mid, dtau = torque_inputs(torque_cmd, dt_s, lag_s)
    thr = np.repeat(np.asarray(thrust_cmd, dtype=float).reshape(-1, 1), 3, axis=1)
    tmid, dthr = torque_inputs(thr, dt_s, lag_s)
    x = np.column_stack([euler_meas[:, 0], euler_meas[:, 1], rates, mid, dtau, tmid[:, 0], dthr[:, 0]])[:-1]
    assert x.shape[1] == len(INPUT_NAMES)
    y = (rates_true[1:] - rates_true[:-1]) / dt_s
    ok = np.isfinite(x).all(axis=1) & np.isfinite(y).all(axis=1)
    if valid is not None:
        ok &= valid[:-1] & valid[1:]
    ok[:skip] = False
    return Dataset(x[ok], y[ok], [source])


def train_network(data: Dataset, variant: str, *, epochs: int = 30, seed: int = 0, lr: float = 3e-3,
                  batch_size: int = 256, threads: int = 1, val_fraction: float = 0.1,
                  progress: Callable[[int, int, float, float], None] | None = None) -> tuple[Mlp, dict[str, Any]]:
    """Fit the network (MSE on normalised outputs, Adam) → (Mlp, training report).
    ``progress(epoch, epochs, train_loss, val_loss)`` after each epoch (epoch counts from 1)."""
    import torch

    if variant not in VARIANTS:
        raise ValueError(f"variant {variant!r} is not one of {', '.join(VARIANTS)}")
    if len(data) < 10:
        raise ValueError(f"only {len(data)} training rows")
    torch.set_num_threads(max(1, int(threads)))
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    x, y = data.x.astype(np.float64), data.y.astype(np.float64)
    in_mean, in_scale = x.mean(axis=0), x.std(axis=0)
    out_mean, out_scale = y.mean(axis=0), y.std(axis=0)
    # A nearly constant input (e.g. a torque that never moved) must not blow up its scale.
    in_scale = np.maximum(in_scale, 1e-3 * np.maximum(1.0, np.abs(x).max(axis=0)))
    in_scale = np.maximum(in_scale, 1e-6)
    out_scale = np.maximum(out_scale, 1e-3)
    xn = (x - in_mean) / in_scale
    yn = (y - out_mean) / out_scale
    idx = rng.permutation(len(xn))
    n_val = max(1, int(len(xn) * val_fraction))
    val, tr = idx[:n_val], idx[n_val:]
    xt = torch.tensor(xn[tr], dtype=torch.float32)
    yt = torch.tensor(yn[tr], dtype=torch.float32)
    xv = torch.tensor(xn[val], dtype=torch.float32)
    yv = torch.tensor(yn[val], dtype=torch.float32)

    sizes = (x.shape[1],) + VARIANTS[variant] + (3,)
    layers: list[torch.nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(torch.nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(torch.nn.Sigmoid())
    model = torch.nn.Sequential(*layers)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs))
    gen = torch.Generator().manual_seed(seed)
    loss_fn = torch.nn.MSELoss()
    t0 = time.monotonic()
    history = []
    for ep in range(epochs):
        model.train()
        perm = torch.randperm(len(xt), generator=gen)
        total = 0.0
        for start in range(0, len(xt), batch_size):
            b = perm[start:start + batch_size]
            opt.zero_grad()
            loss = loss_fn(model(xt[b]), yt[b])
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(b)
        sched.step()
        model.eval()
        with torch.no_grad():
            v = float(loss_fn(model(xv), yv))
        history.append((total / len(xt), v))
        if progress is not None:
            progress(ep + 1, epochs, total / len(xt), v)
    lin = [m for m in model if isinstance(m, torch.nn.Linear)]
    weights = [m.weight.detach().double().numpy().copy() for m in lin]
    biases = [m.bias.detach().double().numpy().copy() for m in lin]
    net = Mlp(sizes[0], sizes[1:-1], 3, weights, biases, in_mean, in_scale, out_mean, out_scale)
    # Physical-unit validation error of the float64 net the run time will use.
    pred = np.array([net.forward(r).copy() for r in x[val[:2000]]])
    rmse = np.sqrt(np.mean((pred - y[val[:2000]]) ** 2, axis=0))
    report = {
        "variant": variant, "epochs": epochs, "seed": seed, "lr": lr, "batch_size": batch_size,
        "rows": len(data), "train_loss": history[-1][0] if history else None,
        "val_loss": history[-1][1] if history else None,
        "val_rmse_rad_s2": [float(v) for v in rmse],
        "target_std_rad_s2": [float(v) for v in y.std(axis=0)],
        "seconds": round(time.monotonic() - t0, 2),
    }
    return net, report

"""Saving and strictly loading observer networks (.npz, no pickle), and building observers.

File format (``FORMAT_VERSION`` 2; version 1 had no thrust inputs), all numpy arrays:

=================  =====================================================================
key                content
=================  =====================================================================
format_version     int, must equal FORMAT_VERSION
variant            str, "mlnn" or "slnn"
sizes              int[L+1]: n_in, hidden…, n_out
W0 … W{L−1}        float64 (fan_out, fan_in)
b0 … b{L−1}        float64 (fan_out,)
in_mean, in_scale  float64 (n_in,)   input normalisation (scale > 0)
out_mean, out_scale float64 (n_out,) output de-normalisation (scale > 0)
input_names        str[n_in], must equal observer.INPUT_NAMES
torque_lag_s       float, the actuator lag applied to the torque input (trainer = run time)
metadata_json      str, JSON: training scenarios, seeds, epochs, losses, date, …
=================  =====================================================================

Any missing key, wrong version, wrong shape or non-finite value is a
:class:`ModelFileError` naming the file and the key.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..config import ConfigError, repo_root
from ..vehicle import VehicleParams
from .config import observer_config
from .network import Mlp
from .observer import INPUT_NAMES, NNObserver

FORMAT_VERSION = 2   # 2: 13 inputs (thrust added)
VARIANTS = {"mlnn": (10, 12, 12, 20), "slnn": (20,)}


class ModelFileError(ConfigError):
    """A model file is missing, of another format version, or inconsistent."""


def models_dir() -> Path:
    return repo_root() / "models"


def save_model(path: str | Path, net: Mlp, variant: str, torque_lag_s: float, metadata: dict[str, Any]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, Any] = {
        "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
        "variant": np.array(variant),
        "sizes": np.array(net.sizes, dtype=np.int64),
        "in_mean": net.in_mean, "in_scale": net.in_scale,
        "out_mean": net.out_mean, "out_scale": net.out_scale,
        "input_names": np.array(INPUT_NAMES),
        "torque_lag_s": np.array(float(torque_lag_s)),
        "metadata_json": np.array(json.dumps(metadata, sort_keys=True)),
    }
    for i, (w, b) in enumerate(zip(net.weights(), net.biases())):
        arrays[f"W{i}"] = w
        arrays[f"b{i}"] = b
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)
    return path


def resolve_model_path(name_or_path: str | Path) -> Path:
    """A path, or a bare name looked up in models/ (``mlnn_f450`` → models/mlnn_f450.npz)."""
    p = Path(name_or_path)
    if p.exists():
        return p
    candidate = models_dir() / (p.name if p.suffix == ".npz" else p.name + ".npz")
    return candidate if candidate.exists() else p


def load_model(path: str | Path) -> tuple[Mlp, str, float, dict[str, Any]]:
    """Load strictly → (net, variant, torque_lag_s, metadata)."""
    path = Path(path)
    if not path.exists():
        raise ModelFileError(path, None, "model file not found")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:  # zipfile/format errors: not an npz
        raise ModelFileError(path, None, f"not a readable .npz file: {exc}") from None
    with data:
        keys = set(data.files)

        def get(key: str) -> np.ndarray:
            if key not in keys:
                raise ModelFileError(path, key, "missing key")
            return data[key]

        version = get("format_version")
        if version.shape != () or int(version) != FORMAT_VERSION:
            raise ModelFileError(path, "format_version",
                                 f"is {version.tolist()!r}; this program reads version {FORMAT_VERSION} "
                                 "(retrain with `sim-bridge train-observer`)")
        variant = str(get("variant"))
        if variant not in VARIANTS:
            raise ModelFileError(path, "variant", f"{variant!r} is not one of {', '.join(VARIANTS)}")
        sizes = get("sizes")
        if sizes.ndim != 1 or sizes.size < 3 or np.any(sizes < 1):
            raise ModelFileError(path, "sizes", f"must list n_in, hidden sizes, n_out; got {sizes.tolist()}")
        sizes = [int(s) for s in sizes]
        if sizes[0] != len(INPUT_NAMES) or sizes[-1] != 3:
            raise ModelFileError(path, "sizes", f"{sizes}: the observer needs {len(INPUT_NAMES)} inputs and 3 outputs")
        if tuple(sizes[1:-1]) != VARIANTS[variant]:
            raise ModelFileError(path, "sizes", f"hidden layers {sizes[1:-1]} do not match variant {variant!r} "
                                                f"({list(VARIANTS[variant])})")
        names = [str(v) for v in get("input_names").tolist()]
        if tuple(names) != INPUT_NAMES:
            raise ModelFileError(path, "input_names", f"{names} differ from the observer's {list(INPUT_NAMES)}")
        weights, biases = [], []
        for i in range(len(sizes) - 1):
            w = _finite(path, f"W{i}", get(f"W{i}"), (sizes[i + 1], sizes[i]))
            b = _finite(path, f"b{i}", get(f"b{i}"), (sizes[i + 1],))
            weights.append(w)
            biases.append(b)
        extra = sorted(k for k in keys if k.startswith(("W", "b")) and k[1:].isdigit() and int(k[1:]) >= len(sizes) - 1)
        if extra:
            raise ModelFileError(path, extra[0], f"layer beyond the {len(sizes) - 1} that sizes declares")
        norm = {}
        for key, n in (("in_mean", sizes[0]), ("in_scale", sizes[0]), ("out_mean", 3), ("out_scale", 3)):
            norm[key] = _finite(path, key, get(key), (n,))
            if key.endswith("scale") and np.any(norm[key] <= 0):
                raise ModelFileError(path, key, "scales must be positive")
        lag = get("torque_lag_s")
        if lag.shape != () or not math.isfinite(float(lag)) or float(lag) < 0:
            raise ModelFileError(path, "torque_lag_s", f"must be a finite number >= 0, got {lag.tolist()!r}")
        try:
            meta = json.loads(str(get("metadata_json")))
        except json.JSONDecodeError as exc:
            raise ModelFileError(path, "metadata_json", f"not valid JSON: {exc}") from None
    net = Mlp(sizes[0], sizes[1:-1], sizes[-1], weights, biases, **norm)
    return net, variant, float(lag), meta


def _finite(path: Path, key: str, a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    if a.shape != shape:
        raise ModelFileError(path, key, f"shape {a.shape}, expected {shape}")
    if a.dtype.kind not in "fi":
        raise ModelFileError(path, key, f"dtype {a.dtype} is not numeric")
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        raise ModelFileError(path, key, "contains non-finite values")
    return a


def random_network(variant: str, params: VehicleParams, seed: int = 0) -> Mlp:
    """An untrained network with physically sensible normalisation (inputs: tilt ±0.5 rad,
    rates ±3 rad/s, torques ±the vehicle's maximum; outputs: ±τ_max/I) and Ĝ = 0."""
    if variant not in VARIANTS:
        raise ValueError(f"variant {variant!r} is not one of {', '.join(VARIANTS)}")
    from ..mixer import Mixer
    tmax = Mixer(params).torque_max_nm
    in_scale = [0.5, 0.5, 3.0, 3.0, 3.0, *tmax, *tmax, params.weight_n, params.weight_n]
    in_mean = [0.0] * 11 + [params.weight_n, 0.0]
    out_scale = [t / i for t, i in zip(tmax, params.inertia_kg_m2)]
    net = Mlp(len(INPUT_NAMES), VARIANTS[variant], 3, in_mean=in_mean, in_scale=in_scale, out_scale=out_scale,
              rng=np.random.default_rng(seed))
    net.Wa[-1][:] = 0.0     # Ĝ = 0 to start with: an untrained net must not invent accelerations
    return net


def build_observer(config: dict[str, Any] | None, params: VehicleParams, source: Any = None,
                   backend: str | None = None) -> NNObserver:
    """The factory: an observer from an ``observer:`` config section (see config.py); its
    kernels ``backend`` "compiled" or "interpreted" (companion.jit.resolve_backend)."""
    cfg = observer_config(config, source)
    model = cfg["model"]
    if model.startswith("random:"):
        variant = model.split(":", 1)[1]
        if variant not in VARIANTS:
            raise ConfigError(source, "observer.model", f"{model!r}: after random: give one of {', '.join(VARIANTS)}")
        net = random_network(variant, params)
        return NNObserver(net, cfg, variant=variant, torque_lag_s=params.motor_time_constant_s,
                          hover_thrust_n=params.weight_n, source=str(source or model), model_info={"model": model},
                          backend=backend)
    path = resolve_model_path(model)
    net, variant, lag, meta = load_model(path)
    return NNObserver(net, cfg, variant=variant, torque_lag_s=lag, hover_thrust_n=params.weight_n, source=str(path),
                      model_info={"model": str(path), **{k: meta[k] for k in ("created_utc", "scenarios") if k in meta}},
                      backend=backend)


def load_observer(path_or_preset: str | Path, params: VehicleParams, config: dict[str, Any] | None = None,
                  backend: str | None = None) -> NNObserver:
    """The brief's entry point: ``path_or_preset`` is an .npz path, a name in models/
    (``mlnn_f450``, ``slnn_f450``), the variant names ``mlnn`` / ``slnn`` (→ their shipped
    ``*_f450`` model), or ``random:mlnn`` / ``random:slnn``. ``config`` is an optional
    ``observer:`` section for the gains and bounds (its ``model`` key is overridden)."""
    name = str(path_or_preset)
    if name in VARIANTS:
        name = f"{name}_f450"
    cfg = dict(config or {})
    cfg["model"] = name
    return build_observer(cfg, params, backend=backend)

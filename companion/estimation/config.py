"""The observer's configuration: ``OBSERVER_SCHEMA``, the ``observer:`` section that a gains
file (configs/gains/*.yaml, owned by the controller) embeds, or that stands alone.

Example (all keys optional; the defaults are the paper preset, γ = 238, β = 205, Υ = 0.008)::

    observer:
      model: mlnn_f450          # models/mlnn_f450.npz, a path to an .npz, or "random:mlnn"
      gamma: 238.0              # L_M = [γ I; β I]: angle-error poles of s² + γ s + β
      beta: 205.0
      upsilon: 0.008            # e-modification Υ
      learning_rate_hidden: 50.0  # ϑ of the sigmoid layers (normalised units)
      learning_rate_output: 1000.0 # ϑ of the linear output layer
      bias_learning_rate_hidden: 50.0   # μ, likewise
      bias_learning_rate_output: 1000.0
      learning_rates: []        # optional: ϑ per layer, first hidden … output (overrides)
      bias_learning_rates: []   # optional: μ per layer
      adapt: true               # online weight update on/off
      adaptation_normalisation: none  # or layer_input: step / (1 + ‖layer input‖²)
      g_max_rad_s2: 400.0       # clip of Ĝ (a physical bound on angular acceleration)
      health: {...}             # see HEALTH_SCHEMA
      fallback: {...}           # see FALLBACK_SCHEMA
"""

from __future__ import annotations

from typing import Any

from ..config import ConfigError, Field, Schema

HEALTH_SCHEMA = Schema(
    {
        "weight_norm_max": Field("float", default=200.0, min=0.0, min_exclusive=True, max=1e9,
                                 doc="trip when any layer's Frobenius norm ‖[W|b]‖ exceeds this"),
        "gyro_deviation_rad_s": Field("float", default=1.5, min=0.0, min_exclusive=True, max=1e3,
                                      doc="trip when ‖ω̂ − low-passed gyro‖ exceeds this ..."),
        "gyro_deviation_samples": Field("int", default=25, min=1, max=100000,
                                        doc="... for this many consecutive updates"),
        "tilt_max_rad": Field("float", default=1.3, min=0.1, max=1.55,
                              doc="trip when |θ̂| comes near the Euler singularity"),
    }
)

FALLBACK_SCHEMA = Schema(
    {
        "cutoff_hz": Field("float", default=30.0, min=0.1, max=1000.0,
                           doc="first-order low-pass cut-off on the blended rate"),
        "gyro_weight": Field("float", default=0.8, min=0.0, max=1.0,
                             doc="blend: w·gyro + (1 − w)·R_W⁻¹·(d/dt angles); 0 when no gyro"),
    }
)


def _check(d: dict[str, Any], src: Any, prefix: str) -> None:
    for key in ("learning_rates", "bias_learning_rates"):
        v = d[key]
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not (0.0 <= float(x) < 1e9):
                raise ConfigError(src, f"{prefix}{key}[{i}]", f"must be a number in [0, 1e9), got {x!r}")
        d[key] = [float(x) for x in v]


#: ``observer.adaptation_normalisation`` values (docs/observer.md, "MLNN vs single layer").
ADAPTATION_NORMALISATIONS = ("none", "layer_input")

OBSERVER_SCHEMA = Schema(
    {
        "model": Field("str", default="mlnn_f450",
                       doc="pre-trained network: a name in models/, a path to .npz, or random:mlnn / random:slnn"),
        "gamma": Field("float", default=238.0, min=0.0, min_exclusive=True, max=1e4,
                       doc="γ of L_M = [γ I; β I]"),
        "beta": Field("float", default=205.0, min=0.0, min_exclusive=True, max=1e6,
                      doc="β of L_M = [γ I; β I]"),
        "upsilon": Field("float", default=0.008, min=0.0, max=1e3, doc="e-modification constant Υ"),
        "learning_rate_hidden": Field("float", default=50.0, min=0.0, max=1e9,
                                      doc="ϑ of every sigmoid layer's weights (normalised units)"),
        "learning_rate_output": Field("float", default=1000.0, min=0.0, max=1e9,
                                      doc="ϑ of the linear output layer's weights"),
        "bias_learning_rate_hidden": Field("float", default=50.0, min=0.0, max=1e9, doc="μ, sigmoid layers"),
        "bias_learning_rate_output": Field("float", default=1000.0, min=0.0, max=1e9, doc="μ, output layer"),
        "learning_rates": Field("list", default=[],
                                doc="optional ϑ per layer (first hidden … output); overrides the two above"),
        "bias_learning_rates": Field("list", default=[], doc="optional μ per layer; overrides the two above"),
        "adapt": Field("bool", default=True, doc="online weight adaptation"),
        "adaptation_normalisation": Field("str", default="none", choices=ADAPTATION_NORMALISATIONS,
                                          doc="none: the plain law; layer_input: each layer's step "
                                              "divided by 1 + ‖[h; 1]‖² of its input (normalised gradient)"),
        "g_max_rad_s2": Field("float", default=400.0, min=0.0, min_exclusive=True, max=1e6,
                              doc="|Ĝ| clip per axis"),
        "health": Field(HEALTH_SCHEMA),
        "fallback": Field(FALLBACK_SCHEMA),
    },
    check=_check,
)

#: Named gain sets for code and docs (a config file states its values explicitly).
#: "paper": Table 2's γ, β, Υ. "fast": a critically damped pair (double pole at −40 rad/s)
#: that does not lean on Ĝ as heavily; see docs/observer.md.
OBSERVER_PRESETS: dict[str, dict[str, Any]] = {
    "paper": {"gamma": 238.0, "beta": 205.0, "upsilon": 0.008},
    "fast": {"gamma": 80.0, "beta": 1600.0, "upsilon": 0.008},
}


def observer_config(data: dict[str, Any] | None = None, source: Any = None, prefix: str = "observer.") -> dict[str, Any]:
    """Validate an ``observer:`` section (None → all defaults, i.e. the paper preset)."""
    return OBSERVER_SCHEMA.validate(dict(data or {}), source, prefix)


def per_layer(values: list[float], n_layers: int, source: Any, key: str,
              hidden: float = 0.0, output: float = 0.0) -> list[float]:
    """Per-layer rates: ``values`` if given (one per layer, or one for all), else
    ``hidden`` for the sigmoid layers and ``output`` for the linear one."""
    if not values:
        return [hidden] * (n_layers - 1) + [output]
    if len(values) == 1:
        return values * n_layers
    if len(values) != n_layers:
        raise ConfigError(source, key, f"has {len(values)} values; the network has {n_layers} layers "
                                       f"(give {n_layers} values, or one for all)")
    return list(values)

"""Gains of the NDI fast terminal sliding-mode controller: schema, loading, typed access.

A gains file (``configs/gains/*.yaml``) has one section per loop plus limits, model
options and the observer section (whose schema belongs to ``companion.estimation``).
Position gains are given per NED axis ``[north, east, down]``; attitude gains per
``[roll, pitch, yaw]``. The derivation of every gain's role is in ``docs/control.md``.
Bad files raise :class:`companion.config.ConfigError` naming the file, the key and the
allowed range.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..config import ConfigError, Field, Schema, load_config, resolve_config_path


def _loop_schema(unit_e: str, unit_s: str, integral_unit: str) -> Schema:
    return Schema(
        {
            "k_p": Field("vec", required=True, length=3, min=0.0, min_exclusive=True, max=1.0e3,
                         doc=f"1/s: proportional term of the surface s = de + k_p e + k_i int(e) + lambda sig(e)^alpha"),
            "k_i": Field("vec", default=(0.0, 0.0, 0.0), length=3, min=0.0, max=1.0e3,
                         doc="1/s^2: integral term of the surface (integral action)"),
            "K_f": Field("vec", required=True, length=3, min=0.0, min_exclusive=True, max=1.0e4,
                         doc=f"{unit_s}/s: reaching-law gain of the saturated term"),
            "eta_f": Field("vec", default=(0.0, 0.0, 0.0), length=3, min=0.0, max=1.0e4,
                           doc="reaching-law gain of the fast terminal term eta sig(s)^beta"),
            "lambda_f": Field("vec", default=(0.0, 0.0, 0.0), length=3, min=0.0, max=1.0e3,
                              doc="gain of the terminal term of the surface"),
            "alpha_f": Field("float", default=0.6, min=0.0, max=1.0, min_exclusive=True,
                             doc="exponent of the terminal term of the surface, 0 < alpha <= 1"),
            "beta_f": Field("float", default=0.5, min=0.0, max=1.0, min_exclusive=True,
                            doc="exponent of the terminal reaching term, 0 < beta <= 1"),
            "boundary_layer": Field("vec", required=True, length=3, min=0.0, min_exclusive=True, max=100.0,
                                    doc=f"{unit_s}: width Phi of sat(s/Phi) replacing sign(s)"),
            "terminal_eps": Field("float", default=0.01, min=0.0, min_exclusive=True, max=10.0,
                                  doc=f"{unit_e}: below |e| < eps sig(e)^alpha is replaced by a C1 quadratic "
                                      "(bounded derivative, no singularity at e = 0)"),
            "integral_band": Field("vec", default=(1.0e3, 1.0e3, 1.0e3), length=3, min=0.0, min_exclusive=True,
                                   max=1.0e3,
                                   doc=f"{unit_e}: the integral runs only while |e| is below this (anti-windup)"),
            "integral_limit": Field("vec", default=(1.0, 1.0, 1.0), length=3, min=0.0, max=1.0e3,
                                    doc=f"{integral_unit}: anti-windup clamp of |int(e)|"),
        }
    )


POSITION_SCHEMA = _loop_schema("m", "m/s", "m s")
ATTITUDE_SCHEMA = _loop_schema("rad", "rad/s", "rad s")

LIMITS_SCHEMA = Schema(
    {
        "tilt_max_deg": Field("float", default=35.0, min=1.0, max=80.0, doc="tilt limit of the commanded attitude"),
        "tilt_max_takeoff_deg": Field("float", default=12.0, min=0.0, max=80.0,
                                      doc="tilt limit at lift-off, raised to tilt_max_deg at 0.2 rad/s "
                                          "(as PX4's MPC_TILTMAX_LND and its slew); level while landed"),
        "thrust_min_norm": Field("float", default=0.08, min=0.0, max=1.0, doc="as PX4's MPC_THR_MIN"),
        "thrust_max_norm": Field("float", default=0.95, min=0.0, max=1.0, min_exclusive=True, doc="as PX4's MPC_THR_MAX"),
        "speed_max_xy_m_s": Field("float", default=8.0, min=0.1, max=50.0,
                                  doc="bound on the horizontal velocity command k_p e + k_i int(e) + lambda sig(e)^alpha "
                                      "(as MPC_XY_VEL_MAX)"),
        "speed_max_z_m_s": Field("float", default=3.0, min=0.1, max=50.0,
                                 doc="bound on the vertical velocity command (as MPC_Z_VEL_MAX_UP/DN)"),
        "accel_max_m_s2": Field("float", default=15.0, min=0.1, max=100.0, doc="bound on each virtual acceleration"),
        "rate_max_deg_s": Field("vec", default=(220.0, 220.0, 200.0), length=3, min=1.0, max=2000.0,
                                doc="bound on the body-rate command (rates mode and the inner loop)"),
        "torque_max_fraction": Field("float", default=1.0, min=0.05, max=1.0,
                                     doc="fraction of the mixer's torque authority the controller may use"),
        "angular_accel_max_rad_s2": Field("float", default=200.0, min=1.0, max=1.0e4,
                                          doc="bound on each virtual angular acceleration"),
    },
    check=lambda d, src, prefix: _check_limits(d, src, prefix),
)


def _check_limits(d: dict, src: Any, prefix: str) -> None:
    if d["thrust_min_norm"] >= d["thrust_max_norm"]:
        raise ConfigError(src, prefix + "thrust_min_norm",
                          f"{d['thrust_min_norm']} must be below thrust_max_norm ({d['thrust_max_norm']})")


MODEL_SCHEMA = Schema(
    {
        "cancel_drag": Field("bool", default=True, doc="NDI cancels the modelled drag at the ground velocity"),
        "gyroscopic": Field("bool", default=True, doc="NDI cancels the rotors' gyroscopic torque (from the last command)"),
        "rotational_damping": Field("bool", default=True, doc="NDI cancels the modelled rotational damping"),
        "attitude_ff_time_constant_s": Field("float", default=0.03, min=0.0, max=1.0,
                                             doc="low-pass of the numerical derivative of the commanded angles "
                                                 "(feed-forward d/dt Theta_d); 0 disables the feed-forward"),
        "attitude_ff_second_derivative": Field("bool", default=False,
                                               doc="also feed forward d2/dt2 Theta_d (the same filter once more)"),
        "position_filter_gain_1_s": Field("float", default=0.0, min=0.0, max=1.0e3,
                                          doc="complementary filter of the measured position with the measured "
                                              "velocity, gain L [1/s] (bandwidth of the position noise); 0 = off"),
        "observer_torque": Field("str", default="px4_model", choices=("px4_model", "ndi"),
                                 doc="torque fed to the observer in attitude/rates mode: a model of PX4's "
                                     "attitude P + rate PID (PX4 default gains), or the NDI's own command"),
    }
)


def _observer_schema() -> Schema | None:
    """H3's observer schema, embedded as it is, if the estimation package provides one."""
    try:
        from ..estimation import config as est_config  # type: ignore[attr-defined]
    except ImportError:
        return None
    for name in ("OBSERVER_SCHEMA", "SCHEMA"):
        sch = getattr(est_config, name, None)
        if isinstance(sch, Schema):
            return sch
    return None


def gains_schema() -> Schema:
    obs = _observer_schema()
    return Schema(
        {
            "name": Field("str", default="gains"),
            "description": Field("str", default=""),
            "position": Field(POSITION_SCHEMA, required=True),
            "attitude": Field(ATTITUDE_SCHEMA, required=True),
            "limits": Field(LIMITS_SCHEMA),
            "model": Field(MODEL_SCHEMA),
            # The observer section is validated by the estimation package's own schema.
            "observer": Field(obs if obs is not None else "list", default=None),
        }
    )


GAINS_SCHEMA = gains_schema()


@dataclass(frozen=True)
class LoopGains:
    k_p: tuple[float, float, float]
    k_i: tuple[float, float, float]
    K_f: tuple[float, float, float]
    eta_f: tuple[float, float, float]
    lambda_f: tuple[float, float, float]
    alpha_f: float
    beta_f: float
    boundary_layer: tuple[float, float, float]
    terminal_eps: float
    integral_band: tuple[float, float, float]
    integral_limit: tuple[float, float, float]


@dataclass(frozen=True)
class Gains:
    name: str
    position: LoopGains
    position_px4_modes: LoopGains
    attitude: LoopGains
    attitude_px4_modes: LoopGains
    limits: dict
    model: dict
    observer: dict | None
    source: str = "<dict>"


#: Optional section: position-loop gains for the attitude and rates output modes, where PX4's
#: (slower) attitude and rate loops sit inside the outer loop; absent = the ``position`` gains.
PX4_MODES_KEY = "position_px4_modes"
#: Optional section: attitude-loop gains for the same modes (in ``rates`` the companion's angle
#: loop commands PX4's rate loop, which is slower than the NDI's torque; with a link delay the
#: actuator-tuned angle loop oscillates); absent = the ``attitude`` gains.
ATT_PX4_MODES_KEY = "attitude_px4_modes"


def gains_from_dict(data: dict, source: str | Path | None = None) -> Gains:
    """Validate a gains mapping (as read from YAML) and return typed gains."""
    px4_modes = None
    att_px4_modes = None
    if isinstance(data, dict) and PX4_MODES_KEY in data:
        data = dict(data)
        raw = data.pop(PX4_MODES_KEY)
        if raw is not None:
            px4_modes = LoopGains(**POSITION_SCHEMA.validate(raw, source, PX4_MODES_KEY + "."))
    if isinstance(data, dict) and ATT_PX4_MODES_KEY in data:
        data = dict(data)
        raw = data.pop(ATT_PX4_MODES_KEY)
        if raw is not None:
            att_px4_modes = LoopGains(**ATTITUDE_SCHEMA.validate(raw, source, ATT_PX4_MODES_KEY + "."))
    schema = gains_schema()
    if isinstance(data, dict) and data.get("observer") is not None and not isinstance(
        schema.fields["observer"].kind, Schema
    ):
        if not isinstance(data["observer"], dict):
            raise ConfigError(source, "observer", f"must be a mapping, got {type(data['observer']).__name__}")
        data = dict(data)
        obs = data.pop("observer")
        d = schema.validate(data, source)
        d["observer"] = dict(obs)
    else:
        d = schema.validate(data, source)
    position = LoopGains(**d["position"])
    attitude = LoopGains(**d["attitude"])
    return Gains(
        name=d["name"],
        position=position,
        position_px4_modes=px4_modes if px4_modes is not None else position,
        attitude=attitude,
        attitude_px4_modes=att_px4_modes if att_px4_modes is not None else attitude,
        limits=d["limits"],
        model=d["model"],
        observer=d["observer"],
        source=str(source) if source is not None else "<dict>",
    )


def load_gains(path_or_name: str | Path | None = "default") -> Gains:
    """Load a gains file: a path, or a name in ``configs/gains/`` (``paper``, ``default``)."""
    if path_or_name is None:
        path_or_name = "default"
    p = resolve_config_path(path_or_name, "gains")
    from ..config import load_yaml

    return gains_from_dict(load_yaml(p), p)

"""Estimators: the MLNN Luenberger observer, its single-layer baseline, fallback and health.

Public API (import from ``companion.estimation``)::

    obs = load_observer("mlnn", params)            # or "slnn", "models/x.npz", "random:mlnn"
    obs = load_observer("mlnn", params, config)    # config: an ``observer:`` section (OBSERVER_SCHEMA)
    obs = build_observer(config, params)           # the same, model named in config["model"]
    #   backend="interpreted" (or $COMPANION_KERNELS): the same kernels run by CPython (companion.jit)
    obs.reset(euler_rad, rates_rad_s=(0, 0, 0))
    est = obs.update(dt_s, euler_meas_rad, gyro_rad_s_or_None, torque_nm, landed=False, thrust_n=None)
    #   -> RateEstimate(euler_rad, rates_frd_rad_s, healthy, reason); tuples of floats
    obs.healthy, obs.reason, obs.trips, obs.rejected
    obs.recover()                                  # explicit, after a trip
    obs.shift_heading(step_rad)                    # the attitude estimate's heading reset (not a turn)
    obs.signals()                                  # dict[str, float] for the log (Ĝ, weight norms, ‖e_y‖)

``torque_nm`` is the body torque (FRD, N m) the controller applied over the last step
as the mixer realises it: ``realised_wrench(Mixer(params), thrust_n, torque_cmd_nm)``
(PX4's desaturation gives way on yaw first; the training data use the same). The estimate's rates are body rates p, q, r (FRD, rad/s).
``landed=True`` while the vehicle sits on the ground: the observer's free-body model does
not hold there (the ground takes the torque), so it is held at the measurement instead of
drifting into a health trip at take-off. A trip is never undone by the observer itself:
the caller decides when to ``recover()``.

The math is written once, in :mod:`companion.estimation.kernels`; ``NNObserver`` owns one
vehicle's buffers, ``observer_batch.BatchedNNObserver`` N vehicles' (the batched simulator).
"""

from .config import OBSERVER_PRESETS, OBSERVER_SCHEMA, observer_config
from .model_io import (FORMAT_VERSION, ModelFileError, build_observer, load_model, load_observer,
                       random_network, save_model)
from .network import Mlp
from .observer import INPUT_NAMES, NNObserver, RateEstimate, realised_wrench

RateObserver = NNObserver

__all__ = [
    "OBSERVER_PRESETS", "OBSERVER_SCHEMA", "observer_config", "FORMAT_VERSION", "ModelFileError",
    "build_observer", "load_model", "load_observer", "random_network", "save_model", "Mlp",
    "INPUT_NAMES", "NNObserver", "RateEstimate", "RateObserver", "realised_wrench",
]

"""``sim-bridge tune``: the NDI-FTSMC gains tuned with Optuna (docs/tuning.md). One module per idea:

* :mod:`.space`     the space file (schema, checks) and the gains of a trial
* :mod:`.objective` a trial's flights, flown and scored, and a trial's value
* :mod:`.study`     the study at run time: storage, workers, the batch worker, stopping
* :mod:`.report`    the comparison flights, the figures, ``report.md``
* :mod:`.cli`       the command

The names below are the package's API (tests, benchmarks and the docs use them from here).
"""

from .objective import FlightJob, fly, fly_batch, score_batch, score_flight, trial_flights, trial_value
from .report import compare_gains, format_comparison, write_report
from .space import (
    AGGREGATES,
    SIMULATORS,
    SPACE_SCHEMA,
    TUNABLE_CONTROLLERS,
    TUNABLE_SECTIONS,
    Objective,
    ParamSpec,
    TuningSpace,
    apply_values,
    base_values,
    load_space,
    round_sig,
    trial_values,
    write_gains,
)
from .study import STOP, StopRequest, TuningInterrupted, make_storage, open_study, optimise, run_worker

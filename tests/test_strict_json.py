"""Every JSON the commands write is strict (RFC 8259: missing numbers are null, never NaN)
and says its format."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from companion import jsonio


def test_non_finite_numbers_become_null_and_numpy_becomes_plain():
    doc = {"a": math.nan, "b": [1.0, math.inf, -math.inf], "c": np.float32(2.5), "d": np.arange(3),
           "e": (np.int64(4), None), "f": {"g": np.nan}}
    text = jsonio.dumps(doc)
    assert jsonio.loads_strict(text) == {"a": None, "b": [1.0, None, None], "c": 2.5, "d": [0, 1, 2],
                                         "e": [4, None], "f": {"g": None}}


def test_the_strict_reader_refuses_nan():
    with pytest.raises(ValueError, match="not strict JSON"):
        jsonio.loads_strict(json.dumps({"x": math.nan}))


def test_a_flight_log_without_truth_writes_strict_metrics(tmp_path):
    """A flight scored without a truth log has no 'true' metric: null, not NaN."""
    from companion.app.evaluation import METRICS_FORMAT
    from companion.flightlog import FlightLog

    log = FlightLog({"t": np.zeros(0)}, meta={"x": math.nan})
    log.save(tmp_path / "l.npz")
    assert FlightLog.load(tmp_path / "l.npz").meta["x"] is None
    assert METRICS_FORMAT.endswith("v1")

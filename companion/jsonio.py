"""Strict JSON for every file and JSON line the commands write (RFC 8259: no NaN, no
infinities). Missing or non-finite numbers become ``null``; numpy scalars and arrays become
numbers and lists, tuples lists, anything else unknown its ``str``. Each document or line
the project writes carries a ``format`` key (``"<what> v<N>"``) that says how to read it."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np


def to_json_value(o: Any) -> Any:
    """``o`` made of JSON types only, non-finite floats as None."""
    if isinstance(o, bool) or o is None or isinstance(o, str):
        return o
    if isinstance(o, int):
        return o
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, np.generic):
        return to_json_value(o.item())
    if isinstance(o, np.ndarray):
        return [to_json_value(v) for v in o.tolist()]
    if isinstance(o, dict):
        return {str(k): to_json_value(v) for k, v in o.items()}
    if isinstance(o, (list, tuple, set, frozenset)):
        return [to_json_value(v) for v in o]
    if isinstance(o, Path):
        return str(o)
    return str(o)


def dumps(obj: Any, **kwargs) -> str:
    """json.dumps of ``to_json_value(obj)``; raises if anything non-strict were left."""
    return json.dumps(to_json_value(obj), allow_nan=False, **kwargs)


def loads_strict(text: str) -> Any:
    """json.loads that refuses NaN / Infinity (for tests and readers that want RFC 8259)."""
    def bad(name):
        raise ValueError(f"not strict JSON: {name}")
    return json.loads(text, parse_constant=bad)

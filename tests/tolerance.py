"""Comparing results of long float computations against stored ones.

A closed-loop flight of 100 s is ~10^5 RK4 steps and 2.5·10^4 controller and observer cycles:
the same code on another CPU, another numpy/OpenBLAS or numba build (FMA contraction, SIMD
reduction order, libm) rounds differently in the last bit, and the chaos of a closed loop
carries that to the 12th-14th significant digit of the flight's metrics (measured: x MSE
0.0010412953429138102 against ...137892 on two machines, 2e-14 relative). Bit-for-bit is
therefore only asked within one process run; against a stored file the comparison is relative.

REL_STORED = 1e-9 sits more than four orders of magnitude above that spread and well below a
real change: the outer loop's north k_p moved by 1e-4 relative (5.117 → 5.1175) moves the
Case C flight's x MSE by 1.2e-7 relative, 120× the tolerance (measured 2026-12-23,
tests/test_evaluate_tables.py::test_two_shipped_flights_are_what_the_code_flies fails on it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

REL_STORED = 1e-9


def assert_close_to_stored(got, stored, rel: float = REL_STORED, path: str = "") -> None:
    """``got`` equals ``stored`` in structure, in every string, bool, None and integer exactly,
    and in every float to ``rel`` relative (exact for 0 and non-finite values). The failure
    names the key path."""
    where = path or "<root>"
    if isinstance(stored, Mapping):
        assert isinstance(got, Mapping), f"{where}: a mapping is stored, got {type(got).__name__}"
        assert set(got) == set(stored), f"{where}: keys {sorted(got)} != stored {sorted(stored)}"
        for k in stored:
            assert_close_to_stored(got[k], stored[k], rel, f"{path}.{k}" if path else str(k))
    elif isinstance(stored, Sequence) and not isinstance(stored, str):
        assert isinstance(got, Sequence) and not isinstance(got, str), f"{where}: a list is stored, got {got!r}"
        assert len(got) == len(stored), f"{where}: length {len(got)} != stored {len(stored)}"
        for i, (g, s) in enumerate(zip(got, stored)):
            assert_close_to_stored(g, s, rel, f"{where}[{i}]")
    elif isinstance(stored, float) and not isinstance(got, bool) and isinstance(got, (int, float)):
        if math.isfinite(stored) and stored != 0.0:
            assert math.isclose(got, stored, rel_tol=rel, abs_tol=0.0), \
                f"{where}: {got!r} differs from the stored {stored!r} by {abs(got / stored - 1):.2e} relative (> {rel:g})"
        else:
            assert got == stored or (math.isnan(got) and math.isnan(stored)), f"{where}: {got!r} != stored {stored!r}"
    else:
        assert type(got) is type(stored) and got == stored, f"{where}: {got!r} != stored {stored!r}"

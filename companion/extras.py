"""The optional parts of the install (pyproject.toml's extras) and the one-line error when one is missing.

``pip install mlnn-ftsmc-flightstack`` (or ``pip install .``) is the flight stack and what it
and ``sim-bridge run`` need to fly; the rest comes with an extra:

    [plot]   matplotlib: the end-of-flight figures (companion fly, companion plot)
    [sim]    what sim-bridge's other commands need beyond that (evaluate's, demo's and the
             px4-session's figures)
    [tune]   sim-bridge tune: optuna, psycopg (a PostgreSQL study), matplotlib (its plots)
    [train]  sim-bridge train-observer: torch (the CPU build, pinned)
    [dev]    the test suite: all of the above and the test tools
    [bench]  benchmarks/batched_sim.py: rotorpy and what its batched path needs

A command that needs a missing extra stops before it does anything, with one line naming the
extra (:class:`MissingExtra`, caught by companion.cli.run_cli: exit code 2), not a traceback
from an import deep inside it.
"""

from __future__ import annotations

import importlib.util

DISTRIBUTION = "mlnn-ftsmc-flightstack"


class MissingExtra(RuntimeError):
    """A command needs a package of an extra that is not installed."""

    def __init__(self, what: str, module: str, extra: str, hint: str = ""):
        self.what, self.module, self.extra = what, module, extra
        super().__init__(f"{what} needs {module}, which is not installed: "
                         f"pip install '{DISTRIBUTION}[{extra}]' (from a checkout: pip install '.[{extra}]')"
                         + (f"; {hint}" if hint else ""))


def have(module: str) -> bool:
    """Is ``module`` importable here (without importing it: matplotlib takes ~0.5 s)?"""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def require(what: str, extra: str, *modules: str, hint: str = "") -> None:
    """Raise :class:`MissingExtra` for the first of ``modules`` that is not importable; ``what``
    is what needs it ("the tuner", "plotting"), the message reads "WHAT needs MODULE ..."."""
    for m in modules:
        if not have(m):
            raise MissingExtra(what, m, extra, hint)

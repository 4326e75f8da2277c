"""The numba decorator the compiled kernels use (companion/estimation/fused.py,
companion/control/px4_allocation.py): ``@njit(signature, cache=True)`` where numba imports,
None where it does not (the callers then keep their interpreted reference).

``cache=True`` writes the machine code next to the source (``__pycache__``) or into
``$NUMBA_CACHE_DIR``. Where neither is writable — the systemd unit runs with
ProtectSystem=strict and ProtectHome, so /opt/companion and $HOME are read-only — numba refuses
to decorate a cached function at all (RuntimeError "no locator available"); then the kernel is
compiled in the process instead (a few seconds at start-up, before the flight connects), and
the unit sets NUMBA_CACHE_DIR to its state directory so that this happens once.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

try:
    import numba as _numba
except ImportError:  # pragma: no cover - exercised only where numba is missing
    _numba = None

_log = logging.getLogger(__name__)


def available() -> bool:
    return _numba is not None


def njit_cached(signature: str, **options) -> Callable[[Callable], Callable]:
    """``numba.njit(signature, cache=True, **options)``, or without the cache where numba has
    nowhere to write it. Raises RuntimeError if numba is not importable (check available())."""
    if _numba is None:
        raise RuntimeError("numba is not importable")

    def decorate(fn: Callable) -> Callable:
        try:
            return _numba.njit(signature, cache=True, **options)(fn)
        except RuntimeError as exc:     # "cannot cache function ...: no locator available"
            _log.warning("numba cannot cache %s (%s): compiling it in this process; set "
                         "NUMBA_CACHE_DIR to a writable directory", fn.__name__, exc)
            return _numba.njit(signature, **options)(fn)
    return decorate

"""The compiled kernels' decorator and the one switch between compiled and interpreted.

Every piece of flight math (controller, observer, plant, PX4's loops, the mixer, wind, noise) is
written once, as plain scalar Python over float64 arrays, and compiled by numba (a core
dependency). The classes the rest of the code uses own the arrays and call the kernels.

The switch (the only one): ``backend`` is ``"compiled"`` (machine code, the default) or
``"interpreted"`` (the very same source run by CPython, for stepping through with a debugger or
for checking a suspected compiler problem). :func:`resolve_backend` decides it in one place: an
explicit argument beats ``$COMPANION_KERNELS``, which beats the default. :func:`select` gives
the callable for a backend: the numba dispatcher or its ``py_func``. (numba's own
``NUMBA_DISABLE_JIT=1`` interprets every kernel at once, the inner calls included; the result is
the same numbers, only slower.)

``cache=True`` writes the machine code next to the source (``__pycache__``) or into
``$NUMBA_CACHE_DIR``. Where neither is writable — the systemd unit runs with
ProtectSystem=strict and ProtectHome, so /opt/companion and $HOME are read-only — numba refuses
to decorate a cached function at all (RuntimeError "no locator available"); then the kernel is
compiled in the process instead (a few seconds at start-up, before the flight connects), and
the unit sets NUMBA_CACHE_DIR to its state directory so that this happens once.
"""

from __future__ import annotations

import logging
import os
import types
from collections.abc import Callable
from typing import Any

import numba as _numba

_log = logging.getLogger(__name__)

#: the kernels' backends; see the module docstring
BACKENDS = ("compiled", "interpreted")
#: the environment variable read when no backend is given explicitly
BACKEND_ENV = "COMPANION_KERNELS"


def resolve_backend(backend: str | None = None) -> str:
    """The backend to use: ``backend`` if given, else ``$COMPANION_KERNELS``, else "compiled".
    Raises ValueError naming the source of a value that is not one of BACKENDS."""
    if backend is None:
        value = os.environ.get(BACKEND_ENV, "").strip()
        if not value:
            return "compiled"
        if value not in BACKENDS:
            raise ValueError(f"${BACKEND_ENV}={value!r}: one of {', '.join(BACKENDS)}")
        return value
    if backend not in BACKENDS:
        raise ValueError(f"kernel backend {backend!r}: one of {', '.join(BACKENDS)}")
    return backend


def select(kernel: Any, backend: str | None = None) -> Callable:
    """``kernel`` (a numba dispatcher) for the compiled backend, its Python source
    (``kernel.py_func``) for the interpreted one."""
    if resolve_backend(backend) == "compiled":
        return kernel
    return getattr(kernel, "py_func", kernel)


def njit_cached(signature: str | None = None, **options) -> Callable[[Callable], Callable]:
    """``numba.njit(signature, cache=True, **options)`` (lazy typing without a signature), or
    without the cache where numba has nowhere to write it."""

    def decorate(fn: Callable) -> Callable:
        args = () if signature is None else (signature,)
        try:
            return _numba.njit(*args, cache=True, **options)(fn)
        except RuntimeError as exc:     # "cannot cache function ...: no locator available"
            _log.warning("numba cannot cache %s (%s): compiling it in this process; set "
                         "NUMBA_CACHE_DIR to a writable directory", fn.__name__, exc)
            return _numba.njit(*args, **options)(fn)
    return decorate


_PARALLEL: dict[Any, Callable] = {}


def parallel(kernel: Any) -> Callable:
    """``kernel`` (a numba dispatcher) compiled with ``parallel=True``: its ``prange`` loop over
    the vehicles spread over numba's threads (``numba.set_num_threads``). A batch kernel's rows
    are independent, so every row gets the serial kernel's numbers to the bit; the serial kernel
    (``prange`` is ``range`` there) stays the default. Compiled lazily on first use and cached
    apart from the serial one (its own qualified name)."""
    f = kernel.py_func
    got = _PARALLEL.get(f)
    if got is None:
        g = types.FunctionType(f.__code__, f.__globals__, f.__name__, f.__defaults__, f.__closure__)
        g.__qualname__ = f.__qualname__ + "__parallel"
        g.__module__, g.__doc__ = f.__module__, f.__doc__
        got = _PARALLEL[f] = njit_cached(parallel=True)(g)
    return got


def available() -> bool:
    """numba is a core dependency: always True (kept for callers not yet moved off it)."""
    return True

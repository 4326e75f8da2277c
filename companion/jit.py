"""The compiled kernels' decorator and the one switch between compiled and interpreted.

Every piece of flight math (controller, observer, plant, PX4's loops, the mixer, wind, noise) is
written once, as plain scalar Python over float64 arrays, and compiled by numba (a core
dependency). The classes the rest of the code uses own the arrays and call the kernels.

The switch (the only one): ``backend`` is ``"compiled"`` (machine code, the default) or
``"interpreted"`` (the very same source run by CPython, for stepping through with a debugger or
for checking a suspected compiler problem). :func:`resolve_backend` decides it in one place: an
explicit argument beats ``$COMPANION_KERNELS``, which beats the default. :func:`select` gives
the callable for a backend: the numba dispatcher, or its source with every kernel it calls by
name interpreted too (so a breakpoint anywhere in the call graph is hit; the numbers are the
same, only ~100× slower). numba's own ``NUMBA_DISABLE_JIT=1`` interprets every kernel of the
process at once, from import.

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
    """``kernel`` (a numba dispatcher) for the compiled backend; for the interpreted one its
    Python source, in which the kernels it calls through its module's globals are interpreted
    too (recursively, each module's once)."""
    if resolve_backend(backend) == "compiled":
        return kernel
    return _interpreted(kernel)


#: per module (its globals' id): a copy of its globals with every kernel replaced by its source
_ENVS: dict[int, dict[str, Any]] = {}
_FUNCS: dict[tuple[int, str], Callable] = {}


def _interpreted(kernel: Any) -> Callable:
    py = getattr(kernel, "py_func", None)
    if py is None or not isinstance(kernel, _Dispatcher):
        return kernel
    env = _env(py.__globals__)
    key = (id(py.__globals__), py.__qualname__)
    fn = _FUNCS.get(key)
    if fn is None:
        fn = _FUNCS[key] = types.FunctionType(py.__code__, env, py.__name__, py.__defaults__, py.__closure__)
    return fn


def _env(g: dict[str, Any]) -> dict[str, Any]:
    """A module's globals with its kernels, and the kernels of the project's modules it calls
    as attributes (``L.allocate``), interpreted."""
    env = _ENVS.get(id(g))
    if env is None:
        env = _ENVS[id(g)] = dict(g)     # registered first: a module's kernels call each other
        for name, value in g.items():
            if isinstance(value, _Dispatcher):
                env[name] = _interpreted(value)
            elif isinstance(value, types.ModuleType) and value.__name__.split(".")[0] in _OWN:
                env[name] = types.SimpleNamespace(**_env(vars(value)))
    return env


_Dispatcher = _numba.core.registry.CPUDispatcher
_OWN = ("companion", "sim_bridge")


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

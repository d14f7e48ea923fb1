"""Optional numba: the simulator's per-tick kernels are compiled when numba is installed (the
ground-station extras) and run as the same Python otherwise (the device's light install)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])


def _identity(fn: F) -> F:
    return fn


try:
    from numba import njit as _njit
    from numba import typeof as _typeof

    # The GIL is kept: the kernel takes about a microsecond, and releasing it would let another
    # thread take the interpreter and make the control loop wait to get it back.
    jit: Callable[[F], F] = _njit(cache=True, nogil=False)  # type: ignore[assignment]
    JIT = True
except ImportError:
    jit = _identity
    JIT = False


def compiled(fn: F, *example_args: Any) -> F:
    """``fn`` compiled for the types of ``example_args`` (compiled or loaded from the cache now,
    by one call on them): its entry point, which skips the dispatcher's per-call type resolution —
    about 4 µs of a 500 Hz tick when the CPU's caches are cold (docs/benchmarks.md, per-tick work).
    Later calls must pass arguments of exactly these types. Without numba: ``fn`` itself."""
    fn(*example_args)
    if not JIT or not hasattr(fn, "get_overload"):
        return fn
    entry: F = fn.get_overload(tuple(_typeof(a) for a in example_args))  # type: ignore[no-untyped-call]
    return entry

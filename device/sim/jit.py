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

    # The GIL is kept: the kernel takes about a microsecond, and releasing it would let another
    # thread take the interpreter and make the control loop wait to get it back.
    jit: Callable[[F], F] = _njit(cache=True, nogil=False)  # type: ignore[assignment]
    JIT = True
except ImportError:
    jit = _identity
    JIT = False

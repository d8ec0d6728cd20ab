"""Typed entry point to numba for the per-packet kernels (tracker, solver, MCAP chunks).

``jit`` compiles a function in nopython mode with an on-disk cache (numba writes it beside the
source, or in the user's cache directory when that is read-only; ``NUMBA_CACHE_DIR`` overrides)
and releases the GIL while it runs, so the CAN reader and recorder threads keep going. The
decorator keeps the function's type for mypy. Where no cache location is writable (a service
user without a home, a read-only install), the kernels are compiled in memory at each start
instead (logged once): slower to start, same results.

The first process after an install or an upgrade compiles (25-40 s on a 2-core x86 VM, more
on a Pi); later processes load the cache in well under a second. ``uwb-companion warm-up``
does it once, and the daemon loads the kernels before it reports READY, so no packet waits on
the compiler.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba

__all__ = ["jit", "jit_numpy_errors"]

_logger = logging.getLogger(__name__)

F = TypeVar("F", bound=Callable[..., object])


@functools.cache
def _warn_no_cache(reason: str) -> None:
    _logger.warning(
        "numba cannot cache the compiled kernels (%s): they are compiled at each start; set "
        "NUMBA_CACHE_DIR to a writable directory",
        reason,
    )


def _njit(fn: F, **options: Any) -> F:
    try:
        return cast(F, numba.njit(cache=True, nogil=True, **options)(fn))
    except RuntimeError as exc:  # "cannot cache function ...: no locator available"
        _warn_no_cache(str(exc).split(":")[-1].strip())
        return cast(F, numba.njit(cache=False, nogil=True, **options)(fn))


def jit(fn: F) -> F:
    """``numba.njit(cache=True, nogil=True)``, typed (in-memory if nothing can be cached)."""
    return _njit(fn)


def jit_numpy_errors(fn: F) -> F:
    """As :func:`jit`, with numpy's float error model: ``x / 0.0`` gives ``inf``/NaN instead of
    raising ``ZeroDivisionError`` (the solver: a garbage row must never raise)."""
    return _njit(fn, error_model="numpy")

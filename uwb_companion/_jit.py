"""Typed entry point to numba for the per-packet kernels (tracker, small solver batches).

``jit`` compiles a function in nopython mode with an on-disk cache (numba writes it beside the
source, or in the user's cache directory when that is read-only; ``NUMBA_CACHE_DIR`` overrides)
and releases the GIL while it runs, so the CAN reader and recorder threads keep going. The
decorator keeps the function's type for mypy.

The first call in a fresh install compiles (a few seconds); later processes load the cache.
The daemon calls each module's ``warm_up()`` before it reports READY, so no packet waits on the
compiler.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar, cast

import numba

__all__ = ["jit"]

F = TypeVar("F", bound=Callable[..., object])


def jit(fn: F) -> F:
    """``numba.njit(cache=True, nogil=True)``, typed."""
    return cast(F, numba.njit(cache=True, nogil=True)(fn))

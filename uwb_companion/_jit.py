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

Memory (docs/deployment.md §7): a long-running process that only *runs* the kernels brackets
its warm-up with :func:`init_target` and :func:`release_compile_memory`. numba keeps, for
every kernel it loads from the cache, the kernel's LLVM IR parsed in memory (only needed to
link it into a kernel compiled later) and LLVM's compiler pages mapped, though after the
warm-up nothing compiles; and its first kernel imports scipy.linalg (13 MB) to find a BLAS
that no kernel of ours calls. Same kernels, same machine code, same results: only what
compiling needs is released, and comes back (slower) if something compiles after all.
"""

from __future__ import annotations

import ctypes
import functools
import gc
import logging
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any, Final, TypeVar, cast, overload

import numba

__all__ = [
    "CompileMemoryReleased",
    "dispatchers",
    "init_target",
    "jit",
    "jit_numpy_errors",
    "release_compile_memory",
]

_logger = logging.getLogger(__name__)

F = TypeVar("F", bound=Callable[..., object])

_BLAS_MODULE: Final = "scipy.linalg.cython_blas"
_MADV_DONTNEED: Final = 4  # <sys/mman.h>, the same value on every Linux architecture
_LLVM_LIBRARY_PREFIX: Final = "libllvmlite"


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


@overload
def jit(fn: F, /) -> F: ...


@overload
def jit(*, inline: bool = ...) -> Callable[[F], F]: ...


def jit(fn: F | None = None, /, *, inline: bool = False) -> F | Callable[[F], F]:
    """``numba.njit(cache=True, nogil=True)``, typed (in-memory if nothing can be cached).

    ``@jit(inline=True)``: also ``inline="always"``, the function's IR inlined into every
    kernel that calls it (and compiled with it), for the small helpers called per component:
    no call, so no atomic reference counts of the arrays passed to it (docs/tracker.md,
    "Cost"). As with any callee, a caller's cached code does not see an edit of it: clear
    numba's cache (``*.nbi``/``*.nbc``) after editing a kernel.
    """
    wrap = _njit_inline if inline else _njit
    return wrap if fn is None else wrap(fn)


def _njit_inline(fn: F) -> F:
    return _njit(fn, inline="always")


def jit_numpy_errors(fn: F) -> F:
    """As :func:`jit`, with numpy's float error model: ``x / 0.0`` gives ``inf``/NaN instead of
    raising ``ZeroDivisionError`` (the solver: a garbage row must never raise)."""
    return _njit(fn, error_model="numpy")


def dispatchers() -> Iterator[Any]:
    """Every numba kernel (dispatcher) of the package's imported modules, once each."""
    from numba.core.dispatcher import Dispatcher

    seen: set[int] = set()
    for name, module in list(sys.modules.items()):
        if not (name == "uwb_companion" or name.startswith("uwb_companion.")):
            continue
        # getattr: a None entry in sys.modules (an import hidden on purpose) has no __dict__
        for value in list(getattr(module, "__dict__", {}).values()):
            if isinstance(value, Dispatcher) and id(value) not in seen:
                seen.add(id(value))
                yield value


def init_target() -> None:
    """Initialise numba's CPU target (its runtime and every typing and lowering registry), as
    the first kernel loaded or compiled would, but without scipy's BLAS.

    numba's ``numba.np.arraymath`` imports ``scipy.linalg.cython_blas`` when the target first
    initialises, to know whether ``np.dot`` and friends can call a BLAS: that imports all of
    ``scipy.linalg`` (43 modules, ~13 MB of RSS). No kernel of this package calls a BLAS
    (numba's own loops serve ``np.correlate``/``np.convolve``; ``np.dot`` or ``np.linalg``
    in a kernel would then fail to compile, loudly, naming scipy), so the import is hidden
    while the target initialises. Call it before the first kernel runs; afterwards (the target
    already initialised, or scipy.linalg already imported) it changes nothing.
    """
    from numba.core.registry import cpu_target

    hide = _BLAS_MODULE not in sys.modules and "numba.np.arraymath" not in sys.modules
    if hide:
        # a None entry makes ``import scipy.linalg.cython_blas`` raise ImportError at once,
        # without importing scipy.linalg
        sys.modules[_BLAS_MODULE] = None  # type: ignore[assignment]
    try:
        cpu_target.target_context.refresh()
    finally:
        if hide and sys.modules.get(_BLAS_MODULE, 0) is None:
            del sys.modules[_BLAS_MODULE]


@dataclass(frozen=True, slots=True, kw_only=True)
class CompileMemoryReleased:
    """What :func:`release_compile_memory` released."""

    linking_modules: int  # cached kernels whose in-memory LLVM IR was dropped
    linking_bitcode_bytes: int  # the bitcode kept instead, to re-parse if something links
    heap_trimmed: bool  # glibc's malloc_trim gave the freed heap back to the system
    llvm_pages_bytes: int  # LLVM library pages dropped from this process's page tables


def release_compile_memory() -> CompileMemoryReleased:
    """Release, once the kernels are loaded, the memory only compiling needs (15-20 MB of heap,
    ~65 MB of mapped LLVM code pages); the kernels run the same machine code.

    1. A kernel loaded from numba's cache keeps its LLVM IR parsed (``_shared_module``), only
       to link it into a kernel compiled later that calls it. The IR is replaced by its
       bitcode (a few times smaller) and parsed again if that ever happens.
    2. ``gc.collect`` and glibc's ``malloc_trim`` return the freed heap to the system.
    3. LLVM's library (``libllvmlite.so``) is only executed to compile; its read-only pages
       (machine code and constants: clean, never written, ``Anonymous: 0`` in smaps) are
       dropped from the process's page tables with ``madvise(MADV_DONTNEED)``. They stay in
       the page cache (reclaimable, shared) and fault back in if LLVM runs again. Pages it
       wrote (relocated data, its heap) are never touched.
    """
    modules = bitcode = 0
    for dispatcher in dispatchers():
        for cres in list(dispatcher.overloads.values()):
            size = _relink_lazily(cres.library)
            if size:
                modules += 1
                bitcode += size
    llvm_pages = _drop_llvm_pages()
    gc.collect()
    trimmed = _malloc_trim()  # last: what the steps above freed goes back too
    return CompileMemoryReleased(
        linking_modules=modules,
        linking_bitcode_bytes=bitcode,
        heap_trimmed=trimmed,
        llvm_pages_bytes=llvm_pages,
    )


def _relink_lazily(library: Any) -> int:
    """Replace a cache-loaded library's parsed linking module by its bitcode; its size (0 when
    there was nothing to release: compiled in this process, or already released)."""
    module = getattr(library, "_shared_module", None)
    if module is None or module is getattr(library, "_final_module", None):
        return 0  # compiled here (the final module is its IR, still needed) or released
    import llvmlite.binding as ll  # type: ignore[import-untyped]

    data: bytes = module.as_bitcode()
    library._shared_module = None  # noqa: SLF001
    original = library._get_module_for_linking  # noqa: SLF001

    def module_for_linking() -> Any:
        # numba's CPUCodeLibrary._get_module_for_linking returns _shared_module when set
        if library._shared_module is None:  # noqa: SLF001
            library._shared_module = ll.parse_bitcode(data)  # noqa: SLF001
        return original()

    library._get_module_for_linking = module_for_linking  # noqa: SLF001
    return len(data)


def _libc() -> ctypes.CDLL:
    """The C library the interpreter runs on: the process's own symbols (``dlopen(NULL)``),
    not ``ctypes.util.find_library``, which runs ``ldconfig`` in a subprocess."""
    return ctypes.CDLL(None)


def _malloc_trim() -> bool:
    """glibc's ``malloc_trim(0)``: free heap pages back to the system (False elsewhere)."""
    try:
        trim = _libc().malloc_trim
    except (OSError, AttributeError):  # not glibc (musl has no malloc_trim)
        return False
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return bool(trim(0))


def _llvm_read_only_mappings(smaps: Iterable[str]) -> list[tuple[int, int]]:
    """(start, length) of the mappings of LLVM's library that are read-only and hold no
    anonymous (written, copy-on-write) page, from the lines of ``/proc/<pid>/smaps``."""
    found: list[tuple[int, int]] = []
    current: tuple[int, int] | None = None
    for line in smaps:
        fields = line.split(maxsplit=5)  # a header's path may hold spaces
        if not fields:
            continue
        if "-" in fields[0] and not fields[0].endswith(":"):  # a mapping's header line
            current = None
            path = fields[5].strip() if len(fields) == 6 else ""
            if os.path.basename(path).startswith(_LLVM_LIBRARY_PREFIX):
                perms = fields[1]
                if "w" not in perms:
                    lo, hi = (int(x, 16) for x in fields[0].split("-"))
                    current = (lo, hi - lo)
        elif fields[0] == "Anonymous:" and current is not None:
            if int(fields[1]) == 0:
                found.append(current)
            current = None
    return found


def _drop_llvm_pages() -> int:
    """madvise(MADV_DONTNEED) LLVM's read-only, never-written mappings; bytes advised (0 where
    there is no /proc or no libc madvise)."""
    try:
        with open("/proc/self/smaps", encoding="ascii", errors="replace") as f:
            mappings = _llvm_read_only_mappings(f)  # line by line: ~1 MB of text
    except OSError:
        return 0
    if not mappings:
        return 0
    try:
        madvise = _libc().madvise
    except (OSError, AttributeError):
        return 0
    madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    madvise.restype = ctypes.c_int
    done = 0
    for start, length in mappings:
        if madvise(start, length, _MADV_DONTNEED) == 0:
            done += length
    return done

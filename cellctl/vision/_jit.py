"""Compiled kernels of the vision hot loops: the numba decorator with a cache fallback, and `warm_up`.

The per-frame work (on/off difference, Fig. 7 mask, peaks, centroids, shake registration, the matching's pair
loops) is thousands of small numpy calls per frame in its reference form; numba compiles the same loops. Kernels
are compiled with `cache=True` (the machine code is kept next to the module, in `__pycache__`, or where
`NUMBA_CACHE_DIR` says). Where no cache directory is writable (a systemd unit with `ProtectSystem=strict` and no
`NUMBA_CACHE_DIR`), numba refuses `cache=True` at decoration time; the kernels are then compiled without a cache
(same code, compiled once per process), so the import never fails for want of a writable directory.

Compilation costs seconds per kernel on the first call. `warm_up()` compiles (or loads from the cache) every
kernel on tiny inputs, so that cost lands at boot and not on the first scan.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, TypeVar

import numba

__all__ = ["CACHED", "njit", "warm_up"]

F = TypeVar("F", bound=Callable[..., Any])

# Kernel name -> whether its machine code is cached on disk (False: compiled per process).
CACHED: dict[str, bool] = {}


def njit(fn: F) -> F:
    """`numba.njit(cache=True, nogil=True)` (numpy's division semantics), or without the cache when no cache
    directory is writable."""
    # error_model="numpy": a division by zero gives inf/NaN as in the numpy reference, instead of raising.
    try:
        out = numba.njit(cache=True, nogil=True, error_model="numpy")(fn)
        CACHED[fn.__qualname__] = True
    except RuntimeError:  # "cannot cache function ...: no locator available" (read-only tree, no cache dir)
        out = numba.njit(cache=False, nogil=True, error_model="numpy")(fn)
        CACHED[fn.__qualname__] = False
    return out  # type: ignore[return-value]


def warm_up() -> dict[str, float]:
    """Compile (or load from the cache) every vision kernel on tiny inputs; returns seconds per module.

    Call once at boot, off the event loop (compilation holds the GIL for seconds without a cache): afterwards
    the first scan runs at full speed. Safe to call again (then it costs microseconds).
    """
    from cellctl.vision import laser, matching, shake

    out: dict[str, float] = {}
    for name, mod in (("laser", laser), ("shake", shake), ("matching", matching)):
        t0 = time.perf_counter()
        mod._warm_up()
        out[name] = time.perf_counter() - t0
    return out

"""Compiled kernels of the vision hot loops: the numba decorator with a cache fallback, and `warm_up`.

The per-frame work (on/off difference, Fig. 7 mask, peaks, centroids, shake registration, the matching's pair
loops) is thousands of small numpy calls per frame in its reference form; numba compiles the same loops. Kernels
are `numba.njit(cache=True, nogil=True)`: the machine code is cached where numba finds a writable place
(NUMBA_CACHE_DIR, else `__pycache__` beside the module, else the user's cache directory). When none is writable
(a read-only install under systemd with ProtectSystem=strict and ProtectHome=yes) numba refuses `cache=True` at
decoration time; the cache then goes to `$STATE_DIRECTORY/numba-cache` if systemd gave the unit a state
directory (as `cellctl.vision.workspace_kernels` does), else the kernels compile in memory only. The import never
fails for want of a writable directory; `CACHED` says where each kernel's code is kept.

Compilation costs seconds per kernel on the first call (about a minute of CPU for all vision kernels).
`warm_up()` compiles them, or loads them from the cache, on tiny inputs, so that the cost lands at boot and not
on the first scan.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numba
from numba.core import config as _config

__all__ = ["CACHED", "njit", "warm_up"]

F = TypeVar("F", bound=Callable[..., Any])

# Kernel name -> where its machine code is cached: "numba" (numba's own choice), a directory, or None (memory).
CACHED: dict[str, str | None] = {}
_numba_config: Any = _config  # numba's settings are module attributes, read when a kernel is decorated


def _state_cache_dir() -> str | None:
    """`$STATE_DIRECTORY/numba-cache` if systemd set a state directory and it is writable, else None."""
    state = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    if not state:
        return None
    path = os.path.join(state, "numba-cache")
    try:
        os.makedirs(path, exist_ok=True)
        probe = os.path.join(path, f".probe-{os.getpid()}")
        with open(probe, "w"):
            pass
        os.remove(probe)
    except OSError:
        return None
    return path


def njit(fn: F) -> F:
    """`numba.njit(cache=True, nogil=True)` with numpy's division semantics (inf/NaN, as the numpy reference),
    the cache in the state directory or in memory when numba finds no writable place."""
    opts: dict[str, Any] = {"nogil": True, "error_model": "numpy"}
    name = fn.__qualname__
    try:
        out = numba.njit(cache=True, **opts)(fn)
        CACHED[name] = "numba"
        return out  # type: ignore[return-value]
    except RuntimeError:  # "cannot cache function ...: no locator available" (nowhere writable)
        pass
    state = _state_cache_dir()
    if state is not None:
        # numba reads its cache directory when a kernel is decorated (UserProvidedCacheLocator): point it at the
        # state directory for this kernel only, then put the process-wide setting back.
        saved = _numba_config.CACHE_DIR
        _numba_config.CACHE_DIR = state
        try:
            out = numba.njit(cache=True, **opts)(fn)
            CACHED[name] = state
            return out  # type: ignore[return-value]
        except RuntimeError:
            pass
        finally:
            _numba_config.CACHE_DIR = saved
    CACHED[name] = None
    return numba.njit(cache=False, **opts)(fn)  # type: ignore[return-value]


def warm_up() -> dict[str, float]:
    """Compile (or load from the cache) every vision kernel on tiny inputs; returns seconds per module.

    Call once at boot, off the event loop (compilation holds the GIL for seconds without a cache): afterwards
    the first scan runs at full speed. Safe to call again (then it costs microseconds).
    """
    from cellctl.csm import view_params
    from cellctl.vision import laser, matching, shake

    out: dict[str, float] = {}
    # (The CSM fits' residuals too: `matching.linearise` pays a fit per aim point of a scan.)
    for name, mod in (("laser", laser), ("shake", shake), ("matching", matching), ("csm", view_params)):
        t0 = time.perf_counter()
        mod._warm_up()
        out[name] = time.perf_counter() - t0
    return out

"""Compiled vision kernels: the cache fallback for read-only trees, and the warm-up the daemon's boot calls."""

from __future__ import annotations

import numpy as np
import pytest
from numba.core import caching

from cellctl.vision import _jit, laser, matching, shake


def test_kernels_compile_without_a_writable_cache(monkeypatch: pytest.MonkeyPatch) -> None:
    # As under systemd with ProtectSystem=strict and no NUMBA_CACHE_DIR: numba finds no cache locator and refuses
    # cache=True at decoration time; the kernel is then compiled without a cache, and works.
    monkeypatch.setattr(caching.CacheImpl, "_locator_classes", [])

    def _twice_sum(a: np.ndarray) -> float:
        s = 0.0
        for v in a:
            s += 2.0 * v
        return s

    k = _jit.njit(_twice_sum)
    assert _jit.CACHED[_twice_sum.__qualname__] is False
    assert k(np.arange(4.0)) == 12.0


def test_kernels_are_cached_where_they_can_be() -> None:
    # This tree is writable: every vision kernel keeps its machine code.
    names = ["_k_detect", "_k_photometry", "_gauss_newton_kernel", "_lanczos_row", "_k_pair_candidates", "_k_select"]
    assert all(_jit.CACHED[n] for n in names)


def test_warm_up_compiles_every_module() -> None:
    out = _jit.warm_up()
    assert set(out) == {"laser", "shake", "matching"}
    assert all(v >= 0 for v in out.values())
    # Afterwards every kernel has a compiled signature: the first scan compiles nothing.
    kernels = [laser._k_detect, laser._k_photometry, shake._gauss_newton_kernel, matching._k_select]
    assert all(k.signatures for k in kernels)

"""Work spread over this machine's cores, and the BLAS held to one thread while it runs.

All numpy (threadpoolctl for the BLAS). numpy releases the GIL in its loops and LAPACK
calls, so threads run side by side; a LAPACK routine that does not scale with the BLAS's
own threads (``eigh``'s reduction to tridiagonal form) then runs faster as one call a core
with one BLAS thread each (FIGURES.md, 2026-12-21 from 14:02: eight ``eigh`` of 640² 413-498
against 623-712 ms).
"""

from __future__ import annotations

import contextlib
import os
from concurrent.futures import ThreadPoolExecutor

_controllers = None              # threadpoolctl's BLAS controllers, found on first use


def _blas_controllers() -> list:
    global _controllers
    if _controllers is None:
        try:
            from threadpoolctl import ThreadpoolController

            _controllers = ThreadpoolController().select(user_api="blas").lib_controllers
        except ImportError:  # pragma: no cover - bundled with the extension
            _controllers = []
    return _controllers


@contextlib.contextmanager
def one_blas_thread():
    """Context: the BLAS on one thread (the controllers directly: threadpoolctl's
    ``threadpool_limits()`` costs about 20 us a call, a live recolour of 2k vertices about
    100)."""
    libs = _blas_controllers()
    before = [lib.get_num_threads() for lib in libs]
    for lib in libs:
        lib.set_num_threads(1)
    try:
        yield
    finally:
        for lib, n in zip(libs, before):
            lib.set_num_threads(n)


def map_on_cores(fn, items, one_blas: bool = False) -> list:
    """``[fn(item) for item in items]``, one thread a core; with ``one_blas`` the BLAS on
    one thread meanwhile (for items that each call LAPACK or BLAS)."""
    items = list(items)
    cores = os.cpu_count() or 1
    if len(items) < 2 or cores < 2:
        return [fn(item) for item in items]
    with one_blas_thread() if one_blas else contextlib.nullcontext():
        with ThreadPoolExecutor(max_workers=min(len(items), cores)) as pool:
            return list(pool.map(fn, items))

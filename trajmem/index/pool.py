"""The library's shared worker pool and its BLAS limiter (used by the canonical re-score)."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from threading import Lock

from threadpoolctl import ThreadpoolController

_POOL: ThreadPoolExecutor | None = None
#: The names of the shared pool's threads begin with this.
POOL_PREFIX = "trajmem"


_POOL_LOCK = Lock()


def thread_pool() -> ThreadPoolExecutor:
    """The library's shared worker pool (one thread per core), created on first use."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=os.cpu_count() or 1, thread_name_prefix=POOL_PREFIX)
        return _POOL


_BLAS_LOCK = Lock()


_BLAS_STATE: dict = {"users": 0, "limiter": None, "controller": None}


@contextmanager
def one_blas_thread():
    """numpy's BLAS on one thread while any caller is inside (reference-counted, so that
    concurrent searches restore the user's setting only when the last of them leaves): without
    the compiled kernel the grouped pass runs small matrix products on every core at once, and
    OpenBLAS threading each of them as well made them serialise. (Process-wide while it lasts:
    threadpoolctl has no per-thread limit.)"""
    with _BLAS_LOCK:
        if _BLAS_STATE["users"] == 0:
            if _BLAS_STATE["controller"] is None:
                _BLAS_STATE["controller"] = ThreadpoolController()
            _BLAS_STATE["limiter"] = _BLAS_STATE["controller"].limit(limits=1, user_api="blas")
        _BLAS_STATE["users"] += 1
    try:
        yield
    finally:
        with _BLAS_LOCK:
            _BLAS_STATE["users"] -= 1
            if _BLAS_STATE["users"] == 0:
                _BLAS_STATE["limiter"].restore_original_limits()
                _BLAS_STATE["limiter"] = None


def each(items: list, work, n_threads: int) -> None:
    """``work(item)`` for every item, on ``n_threads`` workers of the pool that each take the
    next item as they finish one (items differ in cost by 20× within a batch), or in this
    thread when one suffices."""
    if n_threads <= 1 or len(items) <= 1:
        for item in items:
            work(item)
        return
    queue = iter(items)
    lock = Lock()

    def worker(_: int) -> None:
        while True:
            with lock:
                item = next(queue, None)
            if item is None:
                return
            work(item)

    list(thread_pool().map(worker, range(min(n_threads, len(items)))))

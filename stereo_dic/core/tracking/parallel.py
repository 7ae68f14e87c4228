"""The worker threads of the tracking kernels.

The numba kernels release the GIL (``nogil=True``); ``run_parallel`` runs one kernel over
pieces of the points on a persistent pool of ``NUMBA_NUM_THREADS`` threads. A pool of Python
threads rather than numba's ``prange``: two trackers (the two cameras composed in one process,
or the parallel offline bus) call the kernels at the same time, which numba's default
threading layer does not allow, and ``prange`` triples the compile time.

``serial()``: the kernels of the calling thread run on that thread alone, in one piece. For
a few hundred points (the fast gauges' nodes) the pool's hand-off costs more than it gains,
and a small job must not wait in the pool's queue behind a full-field frame's pieces.
"""
from __future__ import annotations

import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import numba
import numpy as np

_POOL: ThreadPoolExecutor | None = None
_POOL_NICE = 0
_LOCAL = threading.local()


def threads() -> int:
    """Worker threads for the nogil kernels (numba's thread count, i.e. NUMBA_NUM_THREADS)."""
    return max(1, numba.config.NUMBA_NUM_THREADS)


def set_pool_priority(nice: int) -> None:
    """Run the pool's threads at niceness ``nice`` (Linux: per thread; elsewhere nothing),
    e.g. below a thread of the same process that must answer first (the fast gauges' thread of a
    tracker node, whose kernels run ``serial``)."""
    global _POOL, _POOL_NICE
    _POOL_NICE = int(nice)
    if _POOL is not None:
        _POOL.shutdown(wait=True)
        _POOL = None


def set_thread_priority(nice: int) -> None:
    """The calling thread at niceness ``nice`` under the normal scheduler, where the system
    allows it (below 0 needs the privilege; threads it starts later inherit it)."""
    import os
    leave_realtime()
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except (AttributeError, OSError):
        pass  # not Linux, or not allowed: the default priority


def set_thread_realtime(priority: int) -> bool:
    """The calling thread under the real-time FIFO scheduler at ``priority`` (1-99) where the
    system allows it (root, CAP_SYS_NICE or an ``rtprio`` limit:
    docs/gauges.md#real-time-scheduling); True if it is. Such a thread runs as soon as it is
    ready, before every normal thread: only for short, bounded work that must answer at once
    (the fast gauges). Threads it starts inherit it unless they call ``leave_realtime`` or
    ``set_thread_priority``."""
    import os
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError):
        return False  # not Linux, or not allowed: the normal scheduler
    return True


def leave_realtime() -> None:
    """The calling thread back under the normal scheduler if it inherited a real-time one
    (its niceness unchanged): the long work of a process whose answering threads are
    real-time (the full field beside the fast gauges)."""
    import os
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass


def _serial() -> bool:
    return getattr(_LOCAL, "serial", False)


@contextmanager
def serial() -> Iterator[None]:
    """The calling thread's kernels on this thread only, while inside (module docstring)."""
    before = getattr(_LOCAL, "serial", False)
    _LOCAL.serial = True
    try:
        yield
    finally:
        _LOCAL.serial = before


def run_parallel(fn, jobs: list[tuple]) -> None:
    """Run nogil kernel ``fn`` once per argument tuple on the worker threads."""
    global _POOL
    if len(jobs) <= 1 or threads() == 1 or _serial():
        for args in jobs:
            fn(*args)
        return
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=threads(), thread_name_prefix="stereo_dic_dic",
                                   initializer=set_thread_priority, initargs=(_POOL_NICE,))
    for f in [_POOL.submit(fn, *args) for args in jobs]:
        f.result()


def chunks(idx: np.ndarray, n: int | None = None) -> list[np.ndarray]:
    """Contiguous pieces of ``idx`` (row-major neighbours stay together, so overlapping
    subsets share the cache; interleaving was ~2x slower per iteration on 5 MP images)."""
    if n is None:
        n = 1 if _serial() else 4 * threads()
    n = max(1, min(n, idx.size))
    return [np.ascontiguousarray(part) for part in np.array_split(idx, n)]

"""Run a GIL-free compiled range kernel over ``[0, n)`` on Python threads.

The verifier's batch kernels are plain ``@numba.njit(cache=True, nogil=True)``
functions ``kernel(start, stop, *args)`` that loop ``for i in range(start, stop)`` and
write only the outputs of index ``i`` (random draws are counter-based, keyed on ``i``).
:func:`run_ranges` splits ``[0, n)`` into contiguous chunks and runs them on the calling
thread and the helper threads of a shared :class:`concurrent.futures.ThreadPoolExecutor`;
because each index is computed by the same compiled code whatever chunk it falls in, the
results are bit-identical to one sequential call ``kernel(0, n, *args)`` for any thread
count or schedule.

Why not ``numba.prange``: numba's parfor lowering of a ``parallel=True`` kernel costs
seconds of compile time per kernel; a ``nogil`` loop compiles like any other function.

The thread count is ``numba.config.NUMBA_NUM_THREADS`` (from the environment variable of
that name, default: the number of cores), the same count a ``parallel=True`` kernel
would use; the sweep runner sets it to 1 in its worker processes, and then every kernel
runs inline on the calling thread.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait
from typing import Any

__all__ = ["CHUNKS_PER_THREAD", "MIN_CHUNK", "num_threads", "run_ranges"]

#: chunks per thread: each thread takes the next chunk when done, so an uneven
#: per-index cost (rollouts that stop early, rejected samples) still spreads evenly
CHUNKS_PER_THREAD = 4
#: fewest indices in a chunk (below ``2 * MIN_CHUNK`` indices a call runs inline)
MIN_CHUNK = 16

_POOL: ThreadPoolExecutor | None = None
_POOL_SIZE = 0
_POOL_LOCK = threading.Lock()


def num_threads() -> int:
    """The number of threads a kernel may use: ``numba.config.NUMBA_NUM_THREADS`` (the
    environment variable of that name; default, the cores). ``numba.set_num_threads``
    does not change it: that sets the threads of numba's own parallel loops, which cdqp
    does not use.

    Returns
    -------
    int
        At least 1.
    """
    import numba

    cfg: Any = numba.config  # (settings created at runtime: invisible to a type checker)
    return max(1, int(cfg.NUMBA_NUM_THREADS))


def _pool(helpers: int) -> ThreadPoolExecutor:
    """The shared pool, with at least ``helpers`` threads (created on first use, and
    again, larger, when a call needs more; the calling thread is the last one)."""
    global _POOL, _POOL_SIZE
    with _POOL_LOCK:
        if _POOL is None or _POOL_SIZE < helpers:
            if _POOL is not None:
                _POOL.shutdown(wait=False)  # (its threads end once idle)
            _POOL = ThreadPoolExecutor(max_workers=helpers,
                                       thread_name_prefix="cdqp-ranges")
            _POOL_SIZE = helpers
        return _POOL


def run_ranges(kernel: Callable[..., Any], n: int, *args: Any,
               min_chunk: int = MIN_CHUNK) -> list[Any]:
    """Run ``kernel(start, stop, *args)`` over contiguous chunks covering ``[0, n)``.

    Parameters
    ----------
    kernel : callable
        A compiled ``@numba.njit(nogil=True)`` function (or any callable) that processes
        the indices ``start <= i < stop`` and writes only per-index outputs; ``start``
        and ``stop`` are passed as Python ``int`` (numba: ``int64``, one signature).
        Without ``nogil`` the threads serialise on the GIL (correct, not faster).
    n : int
        Number of indices (``>= 0``). ``n = 0`` still calls ``kernel(0, 0, *args)``
        once (inline), as a loop over an empty range would.
    *args
        Passed to every call unchanged (arrays are shared, not copied or converted).
    min_chunk : int
        Fewest indices per chunk (default :data:`MIN_CHUNK`).

    Returns
    -------
    list
        The kernel's return values, one per chunk, in index order (a single element when
        the call ran inline).

    Raises
    ------
    Exception
        The exception of the first chunk (in index order) that raised, once every chunk
        started has finished (no kernel still writes to the outputs when it
        propagates; chunks not started yet are skipped).

    Notes
    -----
    Threads: :func:`num_threads`, capped by ``n`` and by the number of chunks: the
    calling thread and up to ``num_threads() - 1`` helpers of a shared
    :class:`~concurrent.futures.ThreadPoolExecutor`, each taking the next chunk in
    index order until none is left. Chunks: about :data:`CHUNKS_PER_THREAD` per
    thread, each of at least ``min_chunk`` indices, their sizes differing by at most
    one. With one thread or fewer than two chunks the call runs inline. A nested call
    (``kernel`` calling :func:`run_ranges`, or a call from a helper thread) cannot
    deadlock: the calling thread works through the chunks itself, and a helper still
    queued when they are all taken is cancelled.
    """
    n = int(n)
    threads = min(num_threads(), n)
    chunks = min(CHUNKS_PER_THREAD * threads, n // max(1, int(min_chunk)))
    if threads <= 1 or chunks <= 1:
        return [kernel(0, n, *args)]
    edges = [k * n // chunks for k in range(chunks + 1)]
    results: list[Any] = [None] * chunks
    errors: list[BaseException | None] = [None] * chunks
    claim = iter(range(chunks))
    lock = threading.Lock()
    failed = False

    def work() -> None:
        nonlocal failed
        while True:
            with lock:
                k = None if failed else next(claim, None)
            if k is None:
                return
            try:
                results[k] = kernel(edges[k], edges[k + 1], *args)
            except BaseException as exc:  # re-raised by the calling thread
                errors[k] = exc
                with lock:
                    failed = True

    n_helpers = min(threads, chunks) - 1
    pool = _pool(n_helpers)
    helpers = [pool.submit(work) for _ in range(n_helpers)]
    try:
        work()
    finally:
        # no chunk starts after this (on the normal path every chunk is taken already;
        # after an interrupt of the calling thread, the helpers finish the chunk they
        # run and stop); a helper that has not started is not needed
        with lock:
            failed = True
        wait([f for f in helpers if not f.cancel()])
    for exc in errors:
        if exc is not None:
            raise exc
    return results

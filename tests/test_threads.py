"""``cdqp._infra.threads.run_ranges``: every index exactly once, results in index order,
the first failing chunk's error, inline with one thread; and a real compiled kernel run
on threads equals one sequential call bit for bit."""

from __future__ import annotations

import itertools
import threading

import numpy as np
import pytest

from cdqp._infra import threads as T


def _recording():
    calls: list[tuple[int, int, str]] = []
    lock = threading.Lock()

    def kernel(start, stop, out):
        with lock:
            calls.append((start, stop, threading.current_thread().name))
        out[start:stop] += 1
        return start

    return calls, kernel


@pytest.mark.parametrize("n", [0, 1, 31, 32, 33, 100, 1000, 4097])
def test_chunks_cover_every_index_once_in_order(monkeypatch, n):
    monkeypatch.setattr(T, "num_threads", lambda: 2)
    calls, kernel = _recording()
    out = np.zeros(n, np.int64)
    res = T.run_ranges(kernel, n, out)
    assert out.tolist() == [1] * n
    spans = sorted((a, b) for a, b, _ in calls)
    assert spans[0][0] == 0 and spans[-1][1] == n
    assert all(b == a2 for (_, b), (a2, _) in itertools.pairwise(spans))
    assert res == [a for a, _ in spans]  # one result per chunk, in index order
    if n >= 2 * T.MIN_CHUNK:
        sizes = [b - a for a, b in spans]
        assert len(spans) > 1 and max(sizes) - min(sizes) <= 1
        assert min(sizes) >= T.MIN_CHUNK
    else:
        assert spans == [(0, n)]  # too small to split: inline


def test_one_thread_runs_inline(monkeypatch):
    monkeypatch.setattr(T, "num_threads", lambda: 1)
    calls, kernel = _recording()
    T.run_ranges(kernel, 10_000, np.zeros(10_000, np.int64))
    assert [(a, b) for a, b, _ in calls] == [(0, 10_000)]
    assert calls[0][2] == threading.current_thread().name


def test_num_threads_follows_numba_config(monkeypatch):
    import numba

    monkeypatch.setattr(numba.config, "NUMBA_NUM_THREADS", 3)
    assert T.num_threads() == 3
    monkeypatch.setattr(numba.config, "NUMBA_NUM_THREADS", 0)
    assert T.num_threads() == 1


def test_the_first_failing_chunk_in_index_order_is_raised(monkeypatch):
    """Chunks are claimed in index order, so the first one runs whoever takes it."""
    monkeypatch.setattr(T, "num_threads", lambda: 2)
    running = []

    def kernel(start, stop, bad):
        running.append(start)
        if any(start <= b < stop for b in bad):
            raise ValueError(f"chunk at {start}")

    with pytest.raises(ValueError, match=r"chunk at 0$"):
        T.run_ranges(kernel, 1000, (5, 900))
    # nothing raises for a clean run, and the pool is reusable after a failure
    assert T.run_ranges(lambda a, b: b - a, 1000) != []


def test_a_compiled_kernel_on_threads_is_the_sequential_call():
    """The verifier's backup rollout (GIL-free) on threads and in one call: the same
    bytes."""
    from cdqp.verify import rss as VR

    rng = np.random.default_rng(7)
    n = 4000
    v = rng.uniform(0.0, 35.0, n)
    gap = rng.uniform(2.0, 120.0, n)
    vf = rng.uniform(0.0, 35.0, n)
    brake = rng.uniform(2.0, 8.0, n)
    brake_ahead = rng.uniform(2.0, 10.0, n)
    dt = rng.uniform(0.05, 1.0, n)
    delta = np.full(n, 2.5)
    threaded = VR.backup_min_margin(v, gap, vf, brake, brake_ahead, dt, delta)
    one = np.empty(n)
    VR._backup_min_margin_range(0, n, v, gap, vf, brake, brake_ahead, dt, delta, one)
    assert threaded.tobytes() == one.tobytes()


def test_the_pool_grows_when_more_threads_are_allowed():
    """A call allowed more threads than the pool has gets them (the pool is made again,
    larger), so a first call with few threads does not cap the later ones."""
    small = T._pool(1)
    assert T._POOL_SIZE >= 1 and T._pool(1) is small  # (reused while large enough)
    big = T._pool(T._POOL_SIZE + 2)
    assert big is not small and T._POOL_SIZE >= 3 and T._pool(2) is big
    assert big.submit(lambda: 7).result() == 7

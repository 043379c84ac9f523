"""Eval's large array work in blocks, on threads.

numpy's temporaries of a block of a few thousand rows stay in the CPU's cache: the pair IoU of
467k box pairs measured 3.2x faster in blocks of 4k-16k than in one pass (2026-12-24, this 2-core
VM). numpy releases the GIL in its loops, so blocks also run side by side on threads (a further
1.8x on 2 cores). Results are concatenated in block order: the same, bit for bit, whatever the
number of threads.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")

#: Environment variable capping eval's threads (default: the CPUs this process may run on, at most 8).
THREADS_ENV = "CONQUER_EVAL_THREADS"


def eval_threads() -> int:
    """Threads for eval's blocks: ``CONQUER_EVAL_THREADS``, else the usable CPUs (at most 8)."""
    value = os.environ.get(THREADS_ENV, "").strip()
    if value.isdigit() and int(value) > 0:
        return int(value)
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(cpus, 8))


def map_blocks(fn: Callable[[T], R], items: Iterable[T]) -> list[R]:
    """``[fn(item) for item in items]``, on :func:`eval_threads` threads, in order."""
    items = list(items)
    threads = min(eval_threads(), len(items))
    if threads <= 1:
        return [fn(item) for item in items]
    with ThreadPoolExecutor(threads) as pool:
        return list(pool.map(fn, items))

"""The eval process's memory: freed memory handed back to the system between phases, and Arrow's
allocations on the C heap.

The eval's large temporaries (float64 box copies, pair blocks on threads) are freed at the end of
each phase, but glibc keeps freed heap memory in its per-thread arenas for reuse, so the resident
size only grows: at WOD-val scale a peak of ~850 MiB where the live data never exceeds ~700. Trimming
after each phase (~10 ms) keeps the peak at what a phase needs.

Memory the system hands out afresh costs a page fault and zeroing per page, on a VM often much more
(here ~2.5 ms per MiB where the host must back it again): at WOD-val scale the eval spent a third of
its time in the kernel. Arrow's default pool (mimalloc) returns freed pages to the system within
milliseconds and faults them in again on the next table; on the C heap Arrow reuses what numpy freed.
"""

from __future__ import annotations

import ctypes
import sys

import pyarrow as pa


def _trim():
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(None).malloc_trim  # glibc's; absent under musl
    except (OSError, AttributeError):
        return None


_MALLOC_TRIM = _trim()


def release_freed_memory() -> None:
    """Return the memory pyarrow's pool and the C heap hold unused to the system."""
    pa.default_memory_pool().release_unused()
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


def use_system_allocator() -> None:
    """Arrow's default memory pool: the C heap (``malloc``), for the rest of the process."""
    pa.set_memory_pool(pa.system_memory_pool())

"""Handing freed memory back to the system between the eval's phases.

The eval's large temporaries (float64 box copies, pair blocks on threads) are freed at the end of
each phase, but glibc keeps freed heap memory in its per-thread arenas for reuse, so the resident
size only grows: at WOD-val scale a peak of ~850 MiB where the live data never exceeds ~700. Trimming
after each phase (~10 ms) keeps the peak at what a phase needs.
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

"""Every index of many ranges at once: the pair lists of the eval's candidate search and of NMS are
ranges of a sorted array (found by ``searchsorted``), expanded here without a Python loop.
Written against the array API (numpy or torch)."""

from __future__ import annotations

from typing import Any

from array_api_compat import array_namespace, device


def expand_ranges(lo: Any, counts: Any) -> tuple[Any, Any]:
    """For ranges ``[lo[r], lo[r] + counts[r])`` [R]: the range of each element and the element
    ([T] each, T = sum(counts)), range by range, in order."""
    xp = array_namespace(lo, counts)
    dev = device(lo)
    row = xp.repeat(xp.arange(counts.shape[0], device=dev), counts)
    total = int(xp.sum(counts))
    within = xp.arange(total, device=dev) - xp.repeat(xp.cumulative_sum(counts) - counts, counts)
    return row, xp.repeat(lo, counts) + within

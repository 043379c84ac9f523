"""spconv on CPU: make sparse convolutions correct and differentiable without CUDA.

Two problems of spconv 2.3's CPU path, both fixed here by patching names inside
``spconv.pytorch`` (nothing changes where CUDA tensors are used):

1. Backward asks ``torch.cuda.current_stream()`` for a stream handle even for CPU
   tensors, which raises on a CPU-only torch build. The handle only reaches CUDA
   kernels, so 0 (the default stream) is right whenever CUDA is unavailable.
2. ``SpconvOps.scatter_add_cpu`` (the scatter of gather-mm-scatter) races when torch
   runs more than one thread: measured here, 26 of 200 scatters of unique indices wrong
   with 2 threads, and ~1% wrong sparse-conv outputs. It is replaced by
   ``torch.index_add_`` on views of the same memory, which is thread safe.

Applied by :mod:`conquer.ops.sparse_backend` when spconv is the sparse backend (import the
API from there); spconv-triton needs none of them. ``tests/ops/test_spconv_compat.py`` checks
forward and gradients against dense ``conv3d``.
"""

from __future__ import annotations

import numpy as np
import torch

_patched = False


def _stream_or_zero() -> int:
    if torch.cuda.is_available():
        return torch.cuda.current_stream().cuda_stream
    return 0


class _ThreadSafeSpconvOps:
    """``SpconvOps`` with a thread-safe CPU scatter-add; every other attribute is the original."""

    def __init__(self, real):
        self._real = real

    def __getattr__(self, name):
        return getattr(self._real, name)

    @staticmethod
    def scatter_add_cpu(out, buffer, indices) -> None:
        """``out[indices[i]] += buffer[i]`` for the first ``len(indices)`` rows of ``buffer``."""
        idx = torch.from_numpy(np.asarray(indices.numpy_view())).long()
        dst = torch.from_numpy(out.numpy_view())
        src = torch.from_numpy(buffer.numpy_view())[: len(idx)]
        dst.index_add_(0, idx, src)


def patch_spconv() -> bool:
    """Apply the patches once; returns True when running without CUDA."""
    global _patched
    if not _patched:
        import spconv.pytorch.cppcore as cppcore
        import spconv.pytorch.ops as ops

        cppcore.get_current_stream = _stream_or_zero
        ops.get_current_stream = _stream_or_zero
        ops.SpconvOps = _ThreadSafeSpconvOps(ops.SpconvOps)
        _patched = True
    return not torch.cuda.is_available()


patch_spconv()

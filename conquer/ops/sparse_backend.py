"""The sparse-convolution backend: spconv (CPU and CUDA) or spconv-triton (CUDA and ROCm GPUs).

Both packages give the spconv 2.x API (``SparseConvTensor``, ``SubMConv3d``, ``SparseConv3d``,
``SparseSequential``, ``.dense()``) with the same parameter layout (a conv's ``weight`` is
``[out, *kernel, in]``), so the model code and its checkpoints are the same under either
(``tests/ops/test_sparse_backend.py`` checks the layout, ``tests/cuda/test_sparse_parity.py`` the
numbers against golden spconv CPU outputs).

The backend is chosen once per process, when this module is imported, by ``CONQUER_SPARSE_BACKEND``:

* ``auto`` (the default): with a CUDA device visible, spconv's CUDA build if installed, else
  spconv-triton, else spconv (its CPU build: CPU work only); without one, spconv (spconv-triton
  has no CPU path), else spconv-triton (which then refuses the CPU in one line).
* ``spconv`` or ``spconv-triton``: that package, or one line saying how to install it.

An environment variable, not a config key: which package serves the sparse convolutions is a fact
of the machine's install, not of the experiment (a checkpoint trained under one loads under the
other, and a config must mean the same run on every machine); and the model's classes derive from
the backend's when :mod:`conquer.models.sparse_resnet` is imported, before any config is read.

spconv's CPU fixes (:mod:`conquer.ops.spconv_compat`) are applied only when spconv is the backend.
"""

from __future__ import annotations

import importlib
import os
import types
from dataclasses import dataclass

import torch

from conquer.errors import ConquerError

#: The environment variable naming the backend.
BACKEND_ENV = "CONQUER_SPARSE_BACKEND"
#: The backends, by the name the variable takes (their PyPI names).
BACKENDS = ("spconv", "spconv-triton")
#: What to do without either package.
INSTALL_HINT = ("pip install -e '.[cpu]' (CPU) or '.[cu126]' (CUDA 12.6) or '.[triton]' (CUDA / ROCm GPUs); "
                "see docs/install.md, GPU install")


class SpconvMissingError(ConquerError):
    """No sparse-convolution package (the backbone's convolutions) is installed, or not the one asked for."""


class SparseBackendError(ConquerError):
    """The sparse backend cannot serve the device, or the setting names no backend."""


@dataclass(frozen=True)
class SparseBackend:
    """The chosen package: its name (one of :data:`BACKENDS`), its ``spconv.pytorch``-like API module,
    its version, and whether it computes on the CPU / on CUDA (and ROCm) devices."""

    name: str
    module: types.ModuleType
    version: str
    cpu: bool
    cuda: bool

    def serves(self, device: torch.device | str) -> bool:
        """Whether this backend computes on ``device`` (ROCm builds of torch call their GPUs ``cuda``)."""
        kind = torch.device(device).type
        return (kind == "cpu" and self.cpu) or (kind == "cuda" and self.cuda)

    def check_device(self, device: torch.device | str) -> None:
        """One clear :class:`SparseBackendError` when this backend cannot compute on ``device``."""
        if self.serves(device):
            return
        kind = torch.device(device).type
        if self.name == "spconv-triton":
            raise SparseBackendError(
                f"the sparse backend spconv-triton runs on CUDA / ROCm GPUs only, not on {kind!r}: "
                f"set {BACKEND_ENV}=spconv with spconv installed (pip install -e '.[cpu]') for the CPU")
        raise SparseBackendError(
            f"the sparse backend spconv {self.version} is its CPU-only build and cannot run on {kind!r}: "
            f"install a CUDA build (pip install -e '.[cu126]') or spconv-triton (pip install -e '.[triton]'), "
            f"see docs/install.md, GPU install")


def _requested() -> str:
    value = os.environ.get(BACKEND_ENV, "").strip().lower() or "auto"
    if value not in ("auto", *BACKENDS):
        raise SparseBackendError(f"{BACKEND_ENV}={value!r}: expected auto, spconv or spconv-triton")
    return value


def _load(name: str) -> SparseBackend | None:
    """The backend ``name``, or None when its package is not installed."""
    package = name.replace("-", "_")
    try:
        module = importlib.import_module(f"{package}.pytorch")
    except ModuleNotFoundError as exc:
        missing = (exc.name or "").split(".")[0]
        if missing == package:
            return None
        if name == "spconv-triton" and missing == "triton":
            raise SparseBackendError(
                f"spconv-triton is installed but Triton is not: torch's CUDA and ROCm builds bring it "
                f"(this torch {torch.__version__} has none); on the CPU set {BACKEND_ENV}=spconv") from None
        raise  # a broken install (a dependency of the package missing) keeps its own message
    version = getattr(importlib.import_module(package), "__version__", "?")
    if name == "spconv":
        from spconv.cppconstants import CPU_ONLY_BUILD
        return SparseBackend(name, module, version, cpu=True, cuda=not CPU_ONLY_BUILD)
    return SparseBackend(name, module, version, cpu=False, cuda=True)


def select_backend(requested: str | None = None, cuda_visible: bool | None = None) -> SparseBackend:
    """The backend for ``requested`` (default: the environment's setting, see the module docstring)."""
    requested = _requested() if requested is None else requested
    if requested != "auto":
        backend = _load(requested)
        if backend is None:
            how = "'.[triton]'" if requested == "spconv-triton" else "'.[cpu]' (CPU) or '.[cu126]' (CUDA 12.6)"
            raise SpconvMissingError(f"{BACKEND_ENV}={requested} but {requested} is not installed: "
                                     f"pip install -e {how}; see docs/install.md, GPU install")
        return backend
    cuda_visible = torch.cuda.is_available() if cuda_visible is None else cuda_visible
    spconv = _load("spconv")
    if spconv is not None and (spconv.cuda or not cuda_visible):
        return spconv
    try:
        triton = _load("spconv-triton")
    except SparseBackendError:
        triton = None  # spconv-triton without Triton: spconv's CPU build still serves the CPU
    chosen = triton or spconv
    if chosen is None:
        raise SpconvMissingError(f"spconv is not installed: {INSTALL_HINT}")
    return chosen


BACKEND = select_backend()
if BACKEND.name == "spconv":
    from conquer.ops import spconv_compat  # noqa: F401  (the CPU fixes, applied on import)

#: The chosen backend's ``spconv.pytorch`` API; import it from here (``from conquer.ops.sparse_backend import spconv``).
spconv = BACKEND.module

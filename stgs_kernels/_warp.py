"""Warp runtime glue shared by every kernel family: init, devices, streams, launches.

Kernel modules never import torch; op modules never touch Warp except through these helpers.
"""

from __future__ import annotations

import os

import torch
import warp as wp

from ._overloads import concrete

_ready = False
# quiet by default; set before any kernel module touches Warp
if os.environ.get("STGS_WARP_VERBOSE", "0") != "1":
    wp.config.quiet = True
    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = wp.LOG_WARNING


def ensure_init() -> None:
    """Initialise Warp once, quietly unless ``STGS_WARP_VERBOSE=1``."""
    global _ready
    if not _ready:
        wp.init()
        _ready = True


def device_of(t: torch.Tensor):
    ensure_init()
    return wp.device_from_torch(t.device)


def warp_array(t: torch.Tensor):
    """Zero-copy Warp array descriptor of a torch tensor (any non-zero strides), for concrete kernels.

    A descriptor (``return_ctype=True``) costs a fraction of a ``wp.array`` to build; it does not keep ``t``
    alive, so the caller holds the tensor until the launch is queued."""
    if t.numel() > 0 and 0 in t.stride():
        raise AssertionError("internal: broadcast tensor passed to a kernel; call dense() first")
    ensure_init()
    return wp.from_torch(t, requires_grad=False, return_ctype=True)


def dense(t: torch.Tensor) -> torch.Tensor:
    """``t`` itself, or a compact copy when it has broadcast (zero) strides, as autograd's gradients may."""
    if t.numel() > 0 and 0 in t.stride():
        return t.contiguous()
    return t


def scalar(dtype: torch.dtype, value: float):
    """A Warp scalar of the kernel precision matching ``dtype``."""
    return wp.float64(value) if dtype == torch.float64 else wp.float32(value)


def concrete_kernel(kernel, dtype: torch.dtype):
    """The float32 or float64 instance (matching ``dtype``) of a generic kernel."""
    return concrete(kernel, wp.float64 if dtype == torch.float64 else wp.float32)


def grid_stride_threads(t: torch.Tensor) -> int:
    """How many threads a grid-stride launch uses: enough to fill a GPU, one on the (serial) CPU."""
    dev = device_of(t)
    if dev.is_cpu:
        return 1
    return int(dev.sm_count) * 1024


def launch(kernel, dim: int, inputs: list, like: torch.Tensor, adjoint: bool = False, **kwargs) -> None:
    """Launch ``kernel`` on ``like``'s device, on torch's current stream for CUDA tensors."""
    dev = device_of(like)
    if dim <= 0:
        return
    stream = wp.stream_from_torch(like.device) if dev.is_cuda else None
    wp.launch(kernel, dim=dim, inputs=inputs, device=dev, stream=stream, adjoint=adjoint, **kwargs)

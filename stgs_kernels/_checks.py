"""Checks, results and shape-keyed caches shared by the op families' public functions (torch only, no Warp)."""

from __future__ import annotations

import math

import torch


def check_float(name: str, t) -> None:
    """``t`` must be a floating-point torch tensor: ``TypeError`` naming ``name`` otherwise."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if not t.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {t.dtype}")


def compute_dtype(*tensors) -> torch.dtype:
    """The precision the kernels compute in: float64 if any input is float64, else float32 (half-precision
    inputs are computed in float32). ``None`` entries are skipped."""
    return torch.float64 if any(t is not None and t.dtype == torch.float64 for t in tensors) else torch.float32


HALF = (torch.float16, torch.bfloat16)


def result_dtype(payload: torch.Tensor, compute: torch.dtype) -> torch.dtype:
    """The dtype of an op's outputs: the payload's (the features an op sums) where it is float16 / bfloat16 and
    the op computes in float32 (sums in float32, rounded once at the end: torch's convention for half inputs),
    else the compute dtype."""
    return payload.dtype if payload.dtype in HALF and compute == torch.float32 else compute


def as_dtype(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``t.to(dtype)``: ``t`` itself where it already has that dtype (as ``.to`` returns it then), without the cost
    of the call, which a public function pays for each of its inputs on every call."""
    return t if t.dtype == dtype else t.to(dtype)


def empty_sum(shape, dtype: torch.dtype, *inputs: torch.Tensor) -> torch.Tensor:
    """Zeros of ``shape``: the value of a sum over no terms, with a gradient of zeros to every input.

    Each input enters through the sum of its empty slice, which is exactly 0 whatever the input holds
    (NaN included), so ``backward()`` works and gives every input a zero gradient."""
    device = inputs[0].device
    out = torch.zeros(shape, dtype=dtype, device=device)
    for t in inputs:
        if t is not None and t.requires_grad:
            out = out + t.flatten()[:0].sum().to(dtype)
    return out


def check_depth_eps(depth_eps) -> float:
    """``depth_eps`` as a float: a finite number >= 0 (a negative one would count points behind a camera)."""
    if isinstance(depth_eps, bool) or not isinstance(depth_eps, (int, float)) or not math.isfinite(depth_eps) \
            or depth_eps < 0:
        raise ValueError(f"depth_eps must be a finite number >= 0, got {depth_eps!r}")
    return float(depth_eps)


CACHE_ENTRIES = 64


def bounded_cache(table: dict, key, make):
    """``table[key]``, made by ``make()`` on first use; a table that reaches ``CACHE_ENTRIES`` entries is
    emptied first, so that a process cycling through many shapes or devices cannot grow it without end."""
    value = table.get(key)
    if value is None:
        if len(table) >= CACHE_ENTRIES:
            table.clear()
        value = table[key] = make()
    return value


def check_image_size(image_size) -> tuple[int, int]:
    """``image_size`` as ``(H, W)``: two whole positive numbers of pixels (``ValueError`` otherwise; a fractional
    size is refused rather than cut)."""
    try:
        values = [float(v) for v in image_size]
    except (TypeError, ValueError):
        raise ValueError(f"image_size must be (H, W), got {image_size!r}") from None
    if len(values) != 2 or not all(math.isfinite(v) and v == int(v) for v in values):
        raise ValueError(f"image_size must be (H, W), two whole numbers of pixels, got {image_size!r}")
    H, W = (int(v) for v in values)
    if H <= 0 or W <= 0:
        raise ValueError(f"image_size must be positive, got {image_size!r}")
    return H, W

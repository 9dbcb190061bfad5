"""Checks, results and caches shared by the op families' public functions (torch only, no Warp)."""

from __future__ import annotations

import math

import torch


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

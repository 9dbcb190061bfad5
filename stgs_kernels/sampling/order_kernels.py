"""Warp kernel of the query order of the sampling ops: the sort key of every query row, one thread per row.

A key is ``batch << 30`` plus a Z-order curve index of where the row lies, on a grid of 1,024 cells a side: the
10 bits of the cell along axis a go to every third bit, starting at bit a. Sorting the keys (``op.query_order``)
puts rows that read neighbouring pixels next to each other; each thread writes a row's whole key, so the keys
cost one launch. Layouts:
  centres [R, 3]      a query row's mean point, finite;  lo, span [B, 3]  its batch's box (span > 0)
  keys    [R] int64
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register

CURVE_CELLS = 1024
BATCH_SHIFT = 30  # above the 3 x 10 bits of a 3D curve index


@wp.func
def spread_bits(x: wp.int64):
    """The 10 low bits of ``x`` spread to every third bit: bit k -> bit 3k."""
    x = x & wp.int64(0x3FF)
    x = (x | (x << wp.int64(16))) & wp.int64(0x30000FF)
    x = (x | (x << wp.int64(8))) & wp.int64(0x300F00F)
    x = (x | (x << wp.int64(4))) & wp.int64(0x30C30C3)
    return (x | (x << wp.int64(2))) & wp.int64(0x9249249)


@wp.func
def curve_cell(t: Any):
    """The curve cell ``trunc(t * 1023)`` of a coordinate ``t`` in [0, 1], clamped to 0 .. 1023 (not finite: 0)."""
    v = t * type(t)(float(CURVE_CELLS - 1))
    if not (wp.isfinite(v) and v > type(t)(0.0)):
        return wp.int64(0)
    return wp.int64(int(wp.min(v, type(t)(float(CURVE_CELLS - 1)))))


@wp.kernel(enable_backward=False)
def query_keys_kernel(
    centres: wp.array2d(dtype=Any),
    lo: wp.array2d(dtype=Any),
    span: wp.array2d(dtype=Any),
    rows_per_batch: int,
    keys: wp.array(dtype=wp.int64),
):
    """keys[r] = batch << 30 + the 3D curve index of ``(centres[r] - lo[b]) / span[b]``."""
    r = wp.tid()
    b = r / rows_per_batch
    key = wp.int64(b) << wp.int64(BATCH_SHIFT)
    for a in range(3):
        cell = curve_cell((centres[r, a] - lo[b, a]) / span[b, a])
        key = key + (spread_bits(cell) << wp.int64(a))
    keys[r] = key


def _register_overloads() -> None:
    """Instantiate every generic kernel for float32 and float64 (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a2 = wp.array2d(dtype=scalar)
        register(query_keys_kernel, scalar, {"centres": a2, "lo": a2, "span": a2})


_register_overloads()

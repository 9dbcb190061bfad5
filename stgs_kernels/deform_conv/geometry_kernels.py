"""Warp kernel of the channels-last path's offset and mask gradients (``DeformConvPlan.channels_last``): one block
per tap, its lanes over the tap's channels, a tile reduction for the sums.

Layouts as in ``channels_last_kernels.py``. Lane ``l`` of a block of ``wp.block_dim()`` lanes (32 on the GPU: a
warp reading neighbouring channels of one tap's corners and columns' gradient in one line each; on the CPU one lane
for all channels) takes channels l, l + lanes, ... of the tap's offset group; the block adds the lanes' shares
with a tile reduction (a warp shuffle on the GPU) and lane 0 writes them, so no atomics are needed.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register
from .channels_last_kernels import column
from .kernels import Taps, corner_support, geometry_terms, tap_bilinear

LAUNCH_BLOCK_DIM = 32  # lanes of a tap's block on the GPU


@wp.func
def block_tap(t: Taps, tap: int):
    """The tap of a tiled launch's block ``tap`` (kernel positions fastest, then offset groups, output pixels and
    images): (image in the chunk, offset group, kernel position, pixel in the chunk)."""
    K = t.kh * t.kw
    k = tap % K
    rest = tap / K
    g = rest % t.offset_groups
    rest = rest / t.offset_groups
    return rest / t.n, g, k, rest % t.n


@wp.func
def store_geometry_grad(t: Taps, lane: int, b: int, g: int, k: int, oh: int, ow: int, m: Any, gy: Any, gx: Any,
                        gm: Any, grad_offset: wp.array4d(dtype=Any), grad_mask: wp.array4d(dtype=Any),
                        has_mask: int):
    """Sums the block's lanes' shares (gy, gx, gm) of a tap's dL/dy / m, dL/dx / m and dL/dmask with a tile
    reduction (every lane of the block must call it); lane 0 stores dL/doffset and, with ``has_mask``, dL/dmask."""
    total = wp.tile_extract(wp.tile_sum(wp.tile(wp.vector(gy, gx, gm), preserve_type=True)), 0)
    if lane == 0:
        c = 2 * (g * (t.kh * t.kw) + k)
        grad_offset[b, c, oh, ow] = total[0] * m
        grad_offset[b, c + 1, oh, ow] = total[1] * m
        if has_mask != 0:
            grad_mask[b, g * (t.kh * t.kw) + k, oh, ow] = total[2]


@wp.kernel(enable_backward=False)
def geometry_grad_kernel(
    xl: wp.array4d(dtype=Any),
    offset: wp.array4d(dtype=Any),
    mask: wp.array4d(dtype=Any),
    grad_cols: wp.array3d(dtype=Any),
    t: Taps,
    conv_channels: int,
    first: int,
    grad_offset: wp.array4d(dtype=Any),
    grad_mask: wp.array4d(dtype=Any),
):
    """From dL/dcols of the chunk: the taps' dL/doffset and dL/dmask (only where there is a mask), each stored by
    lane 0 of its tap's block. Launched tiled, one block per (image in the chunk, output pixel, offset group,
    kernel position), kernel positions fastest; block i is ``wp.tid()``'s block + ``first``."""
    block, lane = wp.tid()
    lanes = wp.block_dim()
    bi, g, k, q = block_tap(t, block + first)
    b = t.b0 + bi
    H = xl.shape[1]
    W = xl.shape[2]
    oh, ow, w00, w01, w10, w11, m, ya, yb, xa, xb, y0, x0, ly, lx = tap_bilinear(t, offset, mask, b, g, k, q, H, W)
    top, bottom, left, right = corner_support(y0, x0, H, W, type(m)(1.0))
    gy = type(m)(0.0)
    gx = type(m)(0.0)
    gm = type(m)(0.0)
    for cg in range(lane, t.group_channels, lanes):
        c = g * t.group_channels + cg
        dm, dy, dx = geometry_terms(
            type(m)(grad_cols[bi, q, column(t, c, k, conv_channels)]), type(m)(xl[b, ya, xa, c]) * top * left,
            type(m)(xl[b, ya, xb, c]) * top * right, type(m)(xl[b, yb, xa, c]) * bottom * left,
            type(m)(xl[b, yb, xb, c]) * bottom * right, w00, w01, w10, w11, ly, lx)
        gm += dm
        gy += dy
        gx += dx
    store_geometry_grad(t, lane, b, g, k, oh, ow, m, gy, gx, gm, grad_offset, grad_mask, mask.shape[0])


def _register_overloads() -> None:
    """Instantiate the kernel for float32 and float64, and for float32 arithmetic on float16 / bfloat16 storage of
    the input and the columns' gradient (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a3 = wp.array3d(dtype=scalar)
        a4 = wp.array4d(dtype=scalar)
        register(geometry_grad_kernel, scalar,
                 {"xl": a4, "offset": a4, "mask": a4, "grad_cols": a3, "grad_offset": a4, "grad_mask": a4},
                 half_storage=("xl", "grad_cols"))


_register_overloads()

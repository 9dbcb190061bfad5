"""Warp kernel of the submanifold convolution's products with a thread per (8 pairs, 8 output channels): the
CUDA products for channel counts that are multiples of 4, without shared-memory tiles.

Same work as ``gemm_kernels.pair_products_kernel`` (``dst[scatter[p]] += src[gather[p]] @ W[o(p)]`` over the
rulebook's pair tiles, each of one offset, ``tile_offset[t]``), split otherwise: a thread holds the 8 x 8 sums
of 8 neighbouring pairs of one tile and two groups of 4 output channels in registers, and walks the input
channels 4 at a time, each step one 4-vector load of each of its 8 source rows and 8 of the weight's for 256
multiply-adds. Its two channel groups are ``g`` and ``g + H`` of the weight's ``2 H`` 4-vector columns, so that
the neighbouring threads of a warp (neighbouring ``g``, the same pairs) read neighbouring weight vectors and one
broadcast of each source row. The sums are added to the destination rows atomically (other offsets' pairs hit
the same rows). How many tiles are listed is read on the device; the threads stride over the (pairs, channels)
work items of the listed tiles. Launched in blocks of ``LAUNCH_BLOCK_DIM`` threads: at the registers a thread
holds, a multiprocessor fits more warps in blocks of 128 than of 256.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register
from .gemm_kernels import PAIR_TILE, listed_tiles

PAIRS_PER_THREAD = 8
CHANNELS_PER_THREAD = 8  # two 4-vectors: the weight's columns come padded to a multiple of 8
LAUNCH_BLOCK_DIM = 128

_TP = wp.constant(PAIR_TILE)
_GROUPS = wp.constant(PAIR_TILE // PAIRS_PER_THREAD)  # pair groups of a tile


@wp.kernel(enable_backward=False)
def pair_products_rows_kernel(
    src: wp.array2d(dtype=Any),
    gather: wp.array(dtype=wp.int32),
    scatter: wp.array(dtype=wp.int32),
    tile_offset: wp.array(dtype=wp.int32),
    pair_first: wp.array(dtype=wp.int32),
    weight: wp.array2d(dtype=Any),
    threads: int,
    dst: wp.array2d(dtype=Any),
):
    """dst[scatter[p], :] += src[gather[p], :] @ W[o] for the pairs p of every listed tile, o its offset.

    ``src`` ``[N_src, C_src]`` read as 4-vectors (C_src a multiple of 4); ``weight`` ``[k^3 * C_src, 2 H]``
    4-vectors (offset o's ``[C_src, C_dst]`` block at rows ``o * C_src``, the columns zero-padded to ``8 H >=
    C_dst``); ``dst`` ``[N_dst, C_dst]`` scalars. The listed tiles are ``pair_first[k^3] / PAIR_TILE``. Work item
    u (thread ``wp.tid()``, then every ``threads`` on) is channel groups ``u % H`` and ``u % H + H`` of pair group
    ``(u / H) % (PAIR_TILE / 8)`` of tile ``u / (H PAIR_TILE / 8)``. A pair whose rows are not both in range (the
    padding's -1) is not added; a tile whose offset is out of range is skipped."""
    tid = wp.tid()
    quads = src.shape[1]
    half = weight.shape[1] / 2
    c_dst = dst.shape[1]
    per_tile = _GROUPS * half
    items = listed_tiles(pair_first, tile_offset, gather, scatter) * per_tile
    offsets = weight.shape[0] / (quads * 4)
    last = src.shape[0] - 1
    zero = type(dst[0, 0])(0.0)
    for u in range(tid, items, threads):
        t = u / per_tile
        rest = u - t * per_tile
        pg = rest / half
        g = rest - pg * half
        p = t * _TP + pg * PAIRS_PER_THREAD
        o = tile_offset[t]
        if o < 0 or o >= offsets:
            continue
        row0 = o * quads * 4
        # rows clamped into src (a -1 of the padding, or an entry changed after the build, reads a real row;
        # only pairs whose rows are both in range are added below)
        r0 = wp.clamp(gather[p], 0, last)
        r1 = wp.clamp(gather[p + 1], 0, last)
        r2 = wp.clamp(gather[p + 2], 0, last)
        r3 = wp.clamp(gather[p + 3], 0, last)
        r4 = wp.clamp(gather[p + 4], 0, last)
        r5 = wp.clamp(gather[p + 5], 0, last)
        r6 = wp.clamp(gather[p + 6], 0, last)
        r7 = wp.clamp(gather[p + 7], 0, last)
        acc_a = wp.outer(wp.vector(zero, zero, zero, zero, zero, zero, zero, zero), wp.vector(zero, zero, zero, zero))
        acc_b = wp.outer(wp.vector(zero, zero, zero, zero, zero, zero, zero, zero), wp.vector(zero, zero, zero, zero))
        for q in range(quads):
            x0 = src[r0, q]
            x1 = src[r1, q]
            x2 = src[r2, q]
            x3 = src[r3, q]
            x4 = src[r4, q]
            x5 = src[r5, q]
            x6 = src[r6, q]
            x7 = src[r7, q]
            k = row0 + 4 * q
            for m in range(4):
                x = wp.vector(x0[m], x1[m], x2[m], x3[m], x4[m], x5[m], x6[m], x7[m])
                acc_a += wp.outer(x, weight[k + m, g])
                acc_b += wp.outer(x, weight[k + m, g + half])
        for j in range(PAIRS_PER_THREAD):
            i = scatter[p + j]
            if i >= 0 and i < dst.shape[0] and gather[p + j] >= 0 and gather[p + j] <= last:
                for m in range(4):
                    c = g * 4 + m
                    if c < c_dst:
                        wp.atomic_add(dst, i, c, acc_a[j, m])
                    c = (g + half) * 4 + m
                    if c < c_dst:
                        wp.atomic_add(dst, i, c, acc_b[j, m])


def _register_overloads() -> None:
    """Instantiate the generic kernel for float32 and float64 (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        v4 = wp.array2d(dtype=wp.types.vector(4, scalar))
        register(pair_products_rows_kernel, scalar, {"src": v4, "weight": v4, "dst": wp.array2d(dtype=scalar)})


_register_overloads()

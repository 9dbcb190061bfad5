"""Warp tile kernels of the submanifold convolution's products: GEMM tiles on gathered pair rows.

The rulebook (``rulebook.gaussian_neighbours``) groups the pairs (output row, input row) by kernel offset and pads
each offset's group to a multiple of ``PAIR_TILE`` with -1, so pair tile ``t`` (pairs ``t * PAIR_TILE ...``)
belongs to one offset, ``tile_offset[t]``. How many tiles there are is read on the device (the rulebook's
tables are sized for the most pairs its Gaussians could have, so that its build never waits for the GPU), so
a launch starts a fixed number of blocks (``ConvPlan.blocks_per_sm`` per multiprocessor) and each block loops over
work items. For each, a block of ``GEMM_THREADS`` threads

- gathers its tile's input rows (``wp.tile_load_indexed``: a -1 row, or a column past the array, reads 0),
- multiplies them with slices of that offset's weight (``wp.tile_matmul``: cuBLASDx on CUDA, a scalar GEMM
  on the CPU), and
- adds the product into the output rows (``wp.tile_atomic_add_indexed``: -1 rows and columns past the array
  are skipped; rows of other offsets' tiles hit the same outputs, hence atomics).

Weights come padded to ``[k^3 * K_pad, N_pad]`` (``K_pad``, ``N_pad`` multiples of ``CHANNEL_TILE_K`` /
``CHANNEL_TILE_N``, zeros in the padding), so that a weight tile never reaches into the next offset's rows.
Rows and weights in float16 or bfloat16 are multiplied as stored into float32 tiles (the half instances: tensor cores
on CUDA), so a half convolution reads half the bytes and rounds once, at the end. All of the convolution's products
are one launch each, whatever the number of offsets: the forward
(``out += table[in] @ W[o]``), the transposed product of the backward (``grad_table += grad_out[out] @
W[o]^T``, the same kernel with the roles of the rows swapped) and the weight gradient.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register

PAIR_TILE = 64  # pair rows of a tile (each offset's pairs are padded to a multiple of it)
CHANNEL_TILE_K = 32  # input channels of one weight slice
CHANNEL_TILE_N = 64  # output channels of a tile
WEIGHT_GRAD_TILE_K = 64  # input channels of a weight-gradient tile
WEIGHT_GRAD_PAIRS = 1024  # pairs one weight-gradient block sums before its atomic add
GEMM_THREADS = 128  # threads of a block (cuBLASDx's thread count on CUDA)
LAUNCH_BLOCK_DIM = GEMM_THREADS

_TP = wp.constant(PAIR_TILE)
_TK = wp.constant(CHANNEL_TILE_K)
_TN = wp.constant(CHANNEL_TILE_N)
_TKW = wp.constant(WEIGHT_GRAD_TILE_K)


@wp.func
def listed_tiles(pair_first: wp.array(dtype=wp.int32), tile_offset: wp.array(dtype=wp.int32),
                 gather: wp.array(dtype=wp.int32), scatter: wp.array(dtype=wp.int32)):
    """The pair tiles a product walks: ``pair_first[k^3] / PAIR_TILE``, at most as many as every table it reads
    holds (a rulebook changed after its build must not send a kernel past their ends)."""
    n = wp.min(pair_first[pair_first.shape[0] - 1] / _TP, tile_offset.shape[0])
    return wp.min(n, wp.min(gather.shape[0], scatter.shape[0]) / _TP)


@wp.kernel(enable_backward=False)
def pair_products_kernel(
    src: wp.array2d(dtype=Any),
    gather: wp.array(dtype=wp.int32),
    scatter: wp.array(dtype=wp.int32),
    tile_offset: wp.array(dtype=wp.int32),
    pair_first: wp.array(dtype=wp.int32),
    weight: wp.array2d(dtype=Any),
    k_pad: int,
    n_tiles: int,
    blocks: int,
    dst: wp.array2d(dtype=Any),
):
    """dst[scatter[p], :] += src[gather[p], :] @ W[o] for every pair p of every tile, o its tile's offset.

    ``weight`` is ``[k^3 * k_pad, n_tiles * CHANNEL_TILE_N]`` (offset o's ``[C_src, C_dst]`` block at rows
    ``o * k_pad``, zero-padded). The pairs listed are ``pair_first[k^3]`` (read here, on the device), so
    tiles ``0 .. pair_first[k^3] / PAIR_TILE``; the tables may be longer. Each of the ``blocks`` blocks
    takes work items ``block, block + blocks, ...``: item v is pair tile ``v / n_tiles`` times output-channel
    tile ``v % n_tiles``."""
    block, _lane = wp.tid()
    items = listed_tiles(pair_first, tile_offset, gather, scatter) * n_tiles
    for v in range(block, items, blocks):
        t = v / n_tiles
        n0 = (v - t * n_tiles) * _TN
        row0 = tile_offset[t] * k_pad  # (a row outside the weight loads zeros: tile loads are bounds-checked)
        rows_src = wp.tile_load(gather, shape=_TP, offset=t * _TP)
        rows_dst = wp.tile_load(scatter, shape=_TP, offset=t * _TP)
        acc = wp.tile_zeros(shape=(_TP, _TN), dtype=dst.dtype, storage="shared")
        for k in range(k_pad / _TK):
            x = wp.tile_load_indexed(src, indices=rows_src, shape=(_TP, _TK), offset=(0, k * _TK), axis=0)
            w = wp.tile_load(weight, shape=(_TK, _TN), offset=(row0 + k * _TK, n0))
            wp.tile_matmul(x, w, acc)
        wp.tile_atomic_add_indexed(dst, indices=rows_dst, t=acc, offset=(0, n0), axis=0)


@wp.kernel(enable_backward=False)
def pair_weight_grad_kernel(
    x: wp.array2d(dtype=Any),
    gy: wp.array2d(dtype=Any),
    pair_in: wp.array(dtype=wp.int32),
    pair_out: wp.array(dtype=wp.int32),
    chunks: wp.array2d(dtype=wp.int32),
    chunk_first: wp.array(dtype=wp.int32),
    k_tiles: int,
    n_tiles: int,
    blocks: int,
    grad_weight: wp.array2d(dtype=Any),
):
    """grad_weight[o] += x[pair_in[p]]^T gy[pair_out[p]] summed over the pairs p of a chunk (all of offset o).

    ``grad_weight`` is ``[k^3 * k_tiles * WEIGHT_GRAD_TILE_K, n_tiles * CHANNEL_TILE_N]`` (zero-padded).
    ``chunks`` ``[3, n]`` (first pair, end pair, offset) are runs of whole pair tiles of one offset (multiples
    of ``PAIR_TILE``, at most ``WEIGHT_GRAD_PAIRS`` pairs); the first ``chunk_first[k^3]`` of them are the
    rulebook's (read here, on the device). Each of the ``blocks`` blocks takes work items ``block, block +
    blocks, ...``: item v is chunk ``v / (k_tiles * n_tiles)`` for one (input, output) channel tile, whose
    pair tiles the block sums before one atomic add."""
    block, _lane = wp.tid()
    per_chunk = k_tiles * n_tiles
    items = wp.min(chunk_first[chunk_first.shape[0] - 1], chunks.shape[1]) * per_chunk
    for v in range(block, items, blocks):
        c = v / per_chunk
        rest = v - c * per_chunk
        kt = rest / n_tiles
        k0 = kt * _TKW
        n0 = (rest - kt * n_tiles) * _TN
        acc = wp.tile_zeros(shape=(_TKW, _TN), dtype=grad_weight.dtype, storage="shared")
        for p0 in range(chunks[0, c], chunks[1, c], _TP):
            rows_in = wp.tile_load(pair_in, shape=_TP, offset=p0)
            rows_out = wp.tile_load(pair_out, shape=_TP, offset=p0)
            xt = wp.tile_load_indexed(x, indices=rows_in, shape=(_TP, _TKW), offset=(0, k0), axis=0)
            g = wp.tile_load_indexed(gy, indices=rows_out, shape=(_TP, _TN), offset=(0, n0), axis=0)
            wp.tile_matmul(wp.tile_transpose(xt), g, acc)
        wp.tile_atomic_add(grad_weight, acc, offset=(chunks[2, c] * k_tiles * _TKW + k0, n0))


def _register_overloads() -> None:
    """Instantiate every generic kernel for float32 and float64, and for float16 / bfloat16 rows and weights summed
    into float32 (tensor cores on CUDA; see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a2 = wp.array2d(dtype=scalar)
        register(pair_products_kernel, scalar, {"src": a2, "weight": a2, "dst": a2}, half_storage=("src", "weight"))
        register(pair_weight_grad_kernel, scalar, {"x": a2, "gy": a2, "grad_weight": a2}, half_storage=("x", "gy"))


_register_overloads()

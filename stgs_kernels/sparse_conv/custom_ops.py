"""The registered torch custom ops of the submanifold convolution (``stgs::submanifold_conv`` and its backward)
with their fake tensors and autograd, and the row gathers, scatters and products they are made of (Warp
kernels in ``kernels.py``, the tile GEMMs in ``gemm_kernels.py``, torch matmuls per offset). The rulebook
arrives as built by ``op.gaussian_neighbours``.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import torch

from .. import _warp
from .._dispatch import registered_op
from . import gemm_kernels, kernels, pair_rows_kernels
from .plan import GEMM, IMPLICIT, ConvPlan

PAIRS_PER_CHUNK = 256  # weight-gradient work item of the implicit path

_dense = _warp.dense


def _launch_rows(kernels: tuple, rows: int, cols: int, inputs: list, like: torch.Tensor, plan: ConvPlan,
                 summed: tuple = (), storage=None) -> None:
    """``kernels`` = (a thread per (row, channel), a thread per row: ``plan.whole_rows``); on the CPU ranges of the
    threads run on every core (``summed``: the output threads of several ranges add to). ``storage``: the half
    dtype of the inputs the kernel's half instance reads (``like`` then float32)."""
    if rows * cols > 0:
        whole = plan.whole_rows
        _warp.launch(_warp.concrete_kernel(kernels[whole], like.dtype, storage), rows if whole else rows * cols,
                     inputs, like=like, split="first", summed=summed)


def _storage(t: torch.Tensor) -> tuple:
    """(the half dtype ``t`` is stored in, or None; the dtype sums of it are made in: float32 for half ``t``, which
    the kernels' half instances read as stored, else its own)."""
    half = t.dtype in _warp.HALF_DTYPES
    return (t.dtype, torch.float32) if half else (None, t.dtype)


def _scatter_rows(src: torch.Tensor, index: torch.Tensor, num_rows: int, plan: ConvPlan) -> torch.Tensor:
    """``dst[index[r]] += src[r]`` into zeros of ``num_rows`` rows, float32 ones for a half ``src``."""
    storage, sums = _storage(src)
    dst = src.new_zeros(num_rows, src.shape[1], dtype=sums)
    # rows of several ranges may add to one output row (pairs of one voxel, Gaussians sharing a voxel)
    _launch_rows((kernels.scatter_rows_kernel, kernels.scatter_whole_rows_kernel), src.shape[0], src.shape[1],
                 [src, index, 0, dst], dst, plan, summed=("dst",), storage=storage)
    return dst


def _gather_rows(src: torch.Tensor, index: torch.Tensor, plan: ConvPlan) -> torch.Tensor:
    dst = src.new_empty(index.shape[0], src.shape[1])
    _launch_rows((kernels.gather_rows_kernel, kernels.gather_whole_rows_kernel), index.shape[0], src.shape[1],
                 [src, index, 0, dst], src, plan)
    return dst


def _implicit(table, nbr, rows, weight, flip: bool) -> torch.Tensor:
    out = table.new_empty(rows.shape[0], weight.shape[2])
    threads = kernels.tile_threads(rows.shape[0], weight.shape[2])
    if threads > 0:
        _warp.launch(_warp.concrete_kernel(kernels.implicit_conv_kernel, table.dtype), threads,
                     [table, nbr, rows, weight, int(flip), out], like=table)
    return out


def _per_offset_products(x: torch.Tensor, weight: torch.Tensor, bounds: Sequence[int], transpose: bool) -> torch.Tensor:
    """Row block o of ``x`` (pairs of offset o) times weight[o] (or its transpose)."""
    y = x.new_zeros(x.shape[0], weight.shape[1] if transpose else weight.shape[2])
    for o in range(weight.shape[0]):
        a, b = bounds[o], bounds[o + 1]
        if b > a:
            w = weight[o].t() if transpose else weight[o]
            torch.mm(x[a:b], w, out=y[a:b])
    return y


def _padded_weight(weight: torch.Tensor, transpose: bool) -> tuple[torch.Tensor, int, int]:
    """weight [k3, C_in, C_out] (or its per-offset transpose) zero-padded to whole channel tiles, as the
    ``[k3 * K_pad, N_pad]`` table of ``gemm_kernels``; returns it, K_pad and the number of output tiles."""
    w = weight.transpose(1, 2) if transpose else weight
    k3, c_src, c_dst = w.shape
    k_pad = -(-c_src // gemm_kernels.CHANNEL_TILE_K) * gemm_kernels.CHANNEL_TILE_K
    n_tiles = -(-c_dst // gemm_kernels.CHANNEL_TILE_N)
    if k_pad == c_src and n_tiles * gemm_kernels.CHANNEL_TILE_N == c_dst:  # whole tiles already (e.g. 128 channels)
        return w.contiguous().reshape(k3 * k_pad, c_dst), k_pad, n_tiles
    padded = w.new_zeros(k3, k_pad, n_tiles * gemm_kernels.CHANNEL_TILE_N)
    padded[:, :c_src, :c_dst] = w
    return padded.reshape(k3 * k_pad, -1), k_pad, n_tiles


def _blocks(like: torch.Tensor, items: int, plan: ConvPlan) -> int:
    """Blocks of a GEMM launch over at most ``items`` work items: on CUDA ``plan.blocks_per_sm`` per multiprocessor
    (each loops over items), on the CPU one per item (the tables there hold exactly the rulebook's items)."""
    if like.device.type == "cpu":
        return items
    return min(items, plan.blocks_per_sm * int(_warp.device_of(like).sm_count))


def _pair_products(src: torch.Tensor, gather: torch.Tensor, scatter: torch.Tensor, r: "Rulebook",
                   weight: torch.Tensor, transpose: bool, num_rows: int, plan: ConvPlan) -> torch.Tensor:
    """``out[scatter[p]] += src[gather[p]] @ weight[o(p)]`` (or ``weight[o]^T``) over the padded pair tiles:
    one launch of ``pair_rows_kernels.pair_products_rows_kernel`` (``plan.row_products``, where the source rows
    are whole 4-vectors) or ``gemm_kernels.pair_products_kernel``; returns ``[num_rows, C_dst]``. Half ``src``
    and ``weight`` (one dtype) are multiplied as stored by the tile GEMMs into a float32 ``out``."""
    storage, sums = _storage(src)
    out = src.new_zeros(num_rows, weight.shape[1] if transpose else weight.shape[2], dtype=sums)
    if plan.row_products and storage is None and src.shape[1] % 4 == 0:
        w = weight.transpose(1, 2) if transpose else weight
        k3, c_src, c_dst = w.shape
        if c_dst % pair_rows_kernels.CHANNELS_PER_THREAD:
            w = torch.nn.functional.pad(w, (0, -c_dst % pair_rows_kernels.CHANNELS_PER_THREAD))
        w = w.contiguous().reshape(k3 * c_src, -1)
        per_tile = gemm_kernels.PAIR_TILE // pair_rows_kernels.PAIRS_PER_THREAD
        threads = min(_warp.grid_stride_threads(src),
                      r.tile_offset.shape[0] * per_tile * (w.shape[1] // pair_rows_kernels.CHANNELS_PER_THREAD))
        if threads > 0:
            _warp.launch(_warp.concrete_kernel(pair_rows_kernels.pair_products_rows_kernel, src.dtype), threads,
                         [src, gather, scatter, r.tile_offset, r.firsts[0], w, threads, out], like=src)
        return out
    w2, k_pad, n_tiles = _padded_weight(weight, transpose)
    blocks = _blocks(src, r.tile_offset.shape[0] * n_tiles, plan)
    if blocks > 0:
        _warp.launch(_warp.concrete_kernel(gemm_kernels.pair_products_kernel, out.dtype, storage), blocks,
                     [src, gather, scatter, r.tile_offset, r.firsts[0], w2, k_pad, n_tiles, blocks, out], like=src,
                     block_dim=gemm_kernels.GEMM_THREADS)
    return out


def _pair_weight_grad(table: torch.Tensor, grad_out: torch.Tensor, r: "Rulebook", weight: torch.Tensor,
                      plan: ConvPlan) -> torch.Tensor:
    """``grad_weight[o] = sum over pairs p of offset o of table[pair_in[p]]^T grad_out[pair_out[p]]``, one
    launch of ``gemm_kernels.pair_weight_grad_kernel`` over the rulebook's ``gemm_chunks``; returns
    ``[k3, C_in, C_out]`` (float32 for a half ``table`` and ``grad_out``, one dtype, multiplied as stored)."""
    k3, c_in, c_out = weight.shape
    k_tiles = -(-c_in // gemm_kernels.WEIGHT_GRAD_TILE_K)
    n_tiles = -(-c_out // gemm_kernels.CHANNEL_TILE_N)
    storage, sums = _storage(table)
    grad = table.new_zeros(k3 * k_tiles * gemm_kernels.WEIGHT_GRAD_TILE_K, n_tiles * gemm_kernels.CHANNEL_TILE_N,
                           dtype=sums)
    blocks = _blocks(table, r.gemm_chunks.shape[1] * k_tiles * n_tiles, plan)
    if blocks > 0:
        _warp.launch(_warp.concrete_kernel(gemm_kernels.pair_weight_grad_kernel, grad.dtype, storage), blocks,
                     [table, grad_out, r.pair_in, r.pair_out, r.gemm_chunks, r.firsts[2], k_tiles, n_tiles, blocks,
                      grad], like=table, block_dim=gemm_kernels.GEMM_THREADS)
    grad = grad.reshape(k3, k_tiles * gemm_kernels.WEIGHT_GRAD_TILE_K, -1)
    return grad if tuple(grad.shape) == (k3, c_in, c_out) else grad[:, :c_in, :c_out].contiguous()


class Rulebook(NamedTuple):
    """The rulebook tensors the custom ops take, as one ``Tensor[]`` argument (fields of
    :class:`GaussianNeighbours`, same names). The pair lists and the tile and run tables may be longer than
    what they hold (``firsts`` says how much: see ``rulebook.py``)."""

    slot: torch.Tensor
    nbr: torch.Tensor
    rows: torch.Tensor
    representative: torch.Tensor
    pair_out: torch.Tensor
    pair_in: torch.Tensor
    tile_offset: torch.Tensor
    chunks: torch.Tensor
    gemm_chunks: torch.Tensor
    firsts: torch.Tensor
    counts: torch.Tensor


def _listed(r: Rulebook, bounds: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """The listed part of the pair lists, ``bounds[-1]`` pairs (the paths that gather pair rows)."""
    return r.pair_out[:bounds[-1]], r.pair_in[:bounds[-1]]


def _chunk_count(bounds: Sequence[int]) -> int:
    """How many runs of at most ``PAIRS_PER_CHUNK`` pairs the rulebook's ``chunks`` list (from the host bounds)."""
    return sum(-(-(b - a) // PAIRS_PER_CHUNK) for a, b in zip(bounds, bounds[1:]))


@registered_op("stgs::submanifold_conv")
def _subm_conv(features: torch.Tensor, weight: torch.Tensor, rulebook: list[torch.Tensor], bounds: Sequence[int],
               plan: Sequence[int]) -> torch.Tensor:
    """features [N, C_in], weight [k3, C_in, C_out] -> [N, C_out] (no bias). Takes the whole rulebook
    (``Rulebook`` order) so that autograd hands it to the backward; ``bounds``, the rulebook's host
    ``offset_bounds``, only for the paths that slice the pairs on the host (empty for ``GEMM``); ``plan``: the
    :class:`~.plan.ConvPlan` as its ``args()``. Half features with ``plan.half_products`` give a float32
    output (see :func:`_half_operands`); otherwise features and weight come in one dtype, the output's."""
    plan = ConvPlan.from_args(plan)
    algorithm = plan.algorithm
    r = Rulebook(*rulebook)
    weight = weight.contiguous()  # torch.mm reads per-offset slices
    N = features.shape[0]
    if reads_half(features, plan):
        table, weight = _half_operands(features, weight, r, plan)
        return _pair_products(table, r.pair_in, r.pair_out, r, weight, transpose=False, num_rows=N, plan=plan)
    table = _scatter_rows(features, r.slot, N, plan)  # voxel sums, one row per slot
    if algorithm == IMPLICIT:
        return _implicit(table, r.nbr, r.rows, weight, flip=False)
    if algorithm == GEMM:
        return _pair_products(table, r.pair_in, r.pair_out, r, weight, transpose=False, num_rows=N, plan=plan)
    pair_out, pair_in = _listed(r, bounds)
    y = _per_offset_products(_gather_rows(table, pair_in, plan), weight, bounds, transpose=False)
    return _scatter_rows(y, pair_out, N, plan)


def reads_half(features: torch.Tensor, plan: ConvPlan) -> bool:
    """Whether a call of ``plan`` reads half ``features`` as stored (``ConvPlan.half_products``)."""
    return plan.half_products and plan.algorithm == GEMM and features.dtype in _warp.HALF_DTYPES


def _half_operands(features: torch.Tensor, weight: torch.Tensor, r: "Rulebook", plan: ConvPlan):
    """The tile GEMMs' operands of half ``features``: their voxel sums (summed in float32, rounded once to the
    features' dtype) and the weight rounded to that dtype."""
    table = _scatter_rows(features, r.slot, features.shape[0], plan).to(features.dtype)
    return table, weight.to(features.dtype)


@_subm_conv.register_fake
def _(features, weight, rulebook, bounds, plan):
    half = reads_half(features, ConvPlan.from_args(plan))
    return features.new_empty(features.shape[0], weight.shape[2], dtype=torch.float32 if half else None)


@registered_op("stgs::submanifold_conv_backward")
def _subm_conv_backward(grad_out: torch.Tensor, features: torch.Tensor, weight: torch.Tensor,
                        rulebook: list[torch.Tensor], bounds: Sequence[int],
                        plan: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """The gradients of :func:`_subm_conv` with respect to features and weight, each in its input's dtype."""
    plan = ConvPlan.from_args(plan)
    algorithm = plan.algorithm
    r = Rulebook(*rulebook)
    grad_out = _dense(grad_out)  # read by several kernels: compact a broadcast gradient once
    weight = weight.contiguous()
    N = features.shape[0]
    if reads_half(features, plan):  # the products of the half operands, summed in float32
        table, w = _half_operands(features, weight, r, plan)
        gy = grad_out.to(features.dtype)
        grad_table = _pair_products(gy, r.pair_out, r.pair_in, r, w, transpose=True, num_rows=N, plan=plan)
        grad_weight = _pair_weight_grad(table, gy, r, w, plan)
        return _gather_rows(grad_table, r.slot, plan).to(features.dtype), grad_weight.to(weight.dtype)
    table = _scatter_rows(features, r.slot, N, plan)
    if algorithm == GEMM:
        grad_table = _pair_products(grad_out, r.pair_out, r.pair_in, r, weight, transpose=True, num_rows=N,
                                    plan=plan)
        grad_weight = _pair_weight_grad(table, grad_out, r, weight, plan)
        return _gather_rows(grad_table, r.slot, plan), grad_weight
    pair_out, pair_in = _listed(r, bounds)
    x = _gather_rows(table, pair_in, plan)  # [P, C_in]
    gy = _gather_rows(grad_out, pair_out, plan)  # [P, C_out]
    if algorithm == IMPLICIT:
        grad_table = _implicit(_scatter_rows(grad_out, r.slot, N, plan), r.nbr, r.representative,
                               weight.transpose(1, 2).contiguous(), flip=True)
        grad_weight = torch.zeros_like(weight)
        _warp.launch(_warp.concrete_kernel(kernels.weight_grad_kernel, x.dtype),
                     kernels.tile_threads(_chunk_count(bounds), weight.shape[1], weight.shape[2]),
                     [x, gy, r.chunks, grad_weight], like=x)
    else:
        grad_table = _scatter_rows(_per_offset_products(gy, weight, bounds, transpose=True), pair_in, N, plan)
        grad_weight = torch.zeros_like(weight)
        for o in range(weight.shape[0]):
            a, b = bounds[o], bounds[o + 1]
            if b > a:
                torch.mm(x[a:b].t(), gy[a:b], out=grad_weight[o])
    return _gather_rows(grad_table, r.slot, plan), grad_weight


@_subm_conv_backward.register_fake
def _(grad_out, features, weight, rulebook, bounds, plan):
    return torch.empty_like(features), torch.empty_like(weight)


def _subm_setup(ctx, inputs, output):
    features, weight, rulebook, bounds, plan = inputs
    ctx.save_for_backward(features, weight, *rulebook)
    ctx.bounds, ctx.plan = bounds, plan


def _subm_grad(ctx, grad_out):
    features, weight, *rulebook = ctx.saved_tensors
    gf, gw = _subm_conv_backward(grad_out, features, weight, rulebook, ctx.bounds, ctx.plan)
    return (gf, gw, [None] * len(rulebook),  # rulebook
            None if ctx.bounds else [],  # bounds: torch takes an int list as one input, an empty one as a list
            None)  # plan


_subm_conv.register_autograd(_subm_grad, setup_context=_subm_setup)

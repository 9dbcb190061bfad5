"""The registered torch custom ops of splatting (``stgs::splat_gaussians_grid``, ``stgs::splat_grid``,
``stgs::splat_grid_query``, ``stgs::sqrt_det``, ``stgs::finite_rows`` and their backward ops) with their fake tensors
and autograd: each only sizes its outputs and launches the Warp kernels of the ``*_kernels.py`` modules beside it
(covariance, weights, support boxes, scatter, gather, finish, query). ``stgs::splat_grid`` is the whole splat, its
steps (the functions ``_gaussian_weights``, ``_splat_support``, ``_splat_forward``, ``_probabilistic_finish`` and
their backward functions) in one op each way: a call costs one autograd node and one dispatch, however many kernels
it launches; ``stgs::splat_gaussians_grid`` adds the covariances from scales and rotations, ``stgs::splat_grid_query``
the read of the results at query points. Inputs arrive checked and in the compute dtype from the public functions
(``op.py``).
"""

from __future__ import annotations

import functools
from typing import Optional, Sequence

import torch

from .. import _warp
from .._checks import bounded_cache
from .._dispatch import registered_op
from . import (
    backward_kernels,
    covariance_kernels,
    finish_kernels,
    gather_kernels,
    query_kernels,
    scatter_kernels,
    support_kernels,
    weight_kernels,
)
from .plan import SplatPlan, gather_blocks, num_tiles, weight_width

_scalar = _warp.scalar
_dense = _warp.dense


_grid_arg = _warp.grid_arg


# ----------------------------------------------------------------------------------------------------
# inverse covariance from (scale, rotation)


def gaussian_covariance(means: torch.Tensor, scales: torch.Tensor, rotations: torch.Tensor, min_scale: float,
                        probabilistic: bool, cube: bool) -> tuple[torch.Tensor, ...]:
    """``means [N, 3]``, ``scales [N, 3]``, ``rotations [N, 4]`` -> ``valid [N]`` bool (every value of the Gaussian's
    mean, scales and rotation finite), the inverse covariances' entries ``[N, 6]``, with ``probabilistic`` the
    normaliser ``|Sigma|^-1/2`` ``[N]`` and with ``cube`` the cube support's radius ``[N, 3]`` (each empty
    otherwise): one launch of ``covariance_kernels.gaussian_covariance_kernel``, scales clamped to
    ``[min_scale, MAX_SCALE]``. Its gradient: :func:`gaussian_covariance_backward`."""
    n = means.shape[0]
    valid = _empty_index(means, torch.bool, n)
    inv_cov = _empty(scales, n, 6)
    norm = _empty(scales, n if probabilistic else 0)
    radius = _empty(scales, n if cube else 0, 3)
    if n > 0:
        _warp.launch(_warp.concrete_kernel(covariance_kernels.gaussian_covariance_kernel, scales.dtype), n,
                     [means, scales, rotations, valid[:0], _scalar(scales.dtype, min_scale), inv_cov, norm, radius,
                      valid], like=scales)
    return valid, inv_cov, norm, radius


def gaussian_covariance_backward(grad_inv_cov: torch.Tensor, grad_norm: torch.Tensor, means: torch.Tensor,
                                 scales: torch.Tensor, rotations: torch.Tensor, valid: torch.Tensor,
                                 min_scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradients of the scales and rotations (``[N, 3]``, ``[N, 4]``) from those of :func:`gaussian_covariance`'s
    inverse covariances ``[N, 6]`` and normalisers ``[N]`` (empty: none), through the clamp and the quaternion
    normalisation; zero for a Gaussian whose ``valid`` (the one the splat used) is False. The kernel's adjoint."""
    n = scales.shape[0]
    grad_scales = torch.zeros_like(scales)
    grad_rotations = torch.zeros_like(rotations)
    if n > 0:
        dt = scales.dtype
        norm = _empty(scales, grad_norm.shape[0])
        _warp.launch(_warp.concrete_kernel(covariance_kernels.gaussian_covariance_kernel, dt), n,
                     [means, scales, rotations, valid, _scalar(dt, min_scale), _empty(scales, n, 6), norm,
                      _empty(scales, 0, 3), valid[:0]], like=scales, adjoint=True,
                     adj_inputs=[None, grad_scales, grad_rotations, None, _scalar(dt, 0.0), _dense(grad_inv_cov),
                                 _dense(grad_norm), None, None])
    return grad_scales, grad_rotations


# ----------------------------------------------------------------------------------------------------
# |A|^1/2 of an inverse covariance (the probabilistic mode's normaliser)


@registered_op("stgs::sqrt_det")
def _sqrt_det(inv_cov: torch.Tensor) -> torch.Tensor:
    """``[N, 6]`` entries -> ``[N]`` ``sqrt(max(det A, tiny))``, tiny the dtype's smallest normal number."""
    return _sqrt_det_rows(inv_cov)


def _sqrt_det_rows(inv_cov: torch.Tensor) -> torch.Tensor:
    """:func:`_sqrt_det`'s result, inside an op."""
    n = inv_cov.shape[0]
    out = _empty(inv_cov, n)
    if n > 0:
        dt = inv_cov.dtype
        _warp.launch(_warp.concrete_kernel(covariance_kernels.sqrt_det_kernel, dt), n,
                     [inv_cov, _scalar(dt, torch.finfo(dt).tiny), out], like=inv_cov)
    return out


@_sqrt_det.register_fake
def _(inv_cov):
    return inv_cov.new_empty(inv_cov.shape[0])


@registered_op("stgs::sqrt_det_backward")
def _sqrt_det_backward(grad: torch.Tensor, inv_cov: torch.Tensor) -> torch.Tensor:
    """The gradient ``[N, 6]`` of :func:`_sqrt_det`'s entries from that of its output ``[N]``."""
    return _sqrt_det_backward_rows(grad, inv_cov)


def _sqrt_det_backward_rows(grad: torch.Tensor, inv_cov: torch.Tensor) -> torch.Tensor:
    """:func:`_sqrt_det_backward`'s result, inside an op."""
    n = inv_cov.shape[0]
    out = _empty(inv_cov, *inv_cov.shape)
    if n > 0:
        dt = inv_cov.dtype
        _warp.launch(_warp.concrete_kernel(covariance_kernels.sqrt_det_backward_kernel, dt), n,
                     [inv_cov, _scalar(dt, torch.finfo(dt).tiny), _dense(grad), out], like=inv_cov)
    return out


@_sqrt_det_backward.register_fake
def _(grad, inv_cov):
    return torch.empty_like(inv_cov)


def _sqrt_det_setup(ctx, inputs, output):
    ctx.save_for_backward(inputs[0])


def _sqrt_det_grad(ctx, grad):
    (inv_cov,) = ctx.saved_tensors
    return _sqrt_det_backward(grad, inv_cov)


_sqrt_det.register_autograd(_sqrt_det_grad, setup_context=_sqrt_det_setup)


# ----------------------------------------------------------------------------------------------------
# which Gaussians count, and the weights they splat (weight_kernels.py)

MAX_FINITE_ROWS = 5  # tensors finite_rows checks in one launch


@registered_op("stgs::finite_rows")
def _finite_rows(rows: list[torch.Tensor]) -> torch.Tensor:
    """``[N]`` bool: True where row n of every tensor of ``rows`` (1 to 5 tensors ``[N, w]`` of one float dtype)
    is finite. Not differentiable."""
    if not 1 <= len(rows) <= MAX_FINITE_ROWS:
        raise ValueError(f"finite_rows takes 1 to {MAX_FINITE_ROWS} tensors, got {len(rows)}")
    n = rows[0].shape[0]
    valid = _empty_index(rows[0], torch.bool, n)
    if n > 0:
        slots = list(rows) + [rows[0].new_empty(n, 0)] * (MAX_FINITE_ROWS - len(rows))
        _warp.launch(_warp.concrete_kernel(weight_kernels.finite_rows_kernel, rows[0].dtype), n, [*slots, valid],
                     like=rows[0])
    return valid


@_finite_rows.register_fake
def _(rows):
    return rows[0].new_empty(rows[0].shape[0], dtype=torch.bool)


MAX_MORE_ROWS = 3  # tensors gaussian_weights also checks for finiteness


def _gaussian_weights(opacities: torch.Tensor, features: torch.Tensor, norm: torch.Tensor, flags: torch.Tensor,
                      more: list[torch.Tensor], probabilistic: bool,
                      opacity_in_geometry: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``weights [N, P]``, ``geo [N]`` and ``valid [N]`` bool of ``weight_kernels.gaussian_weights_kernel`` from
    ``opacities [N]``, ``features [N, C]`` (of the opacities' dtype, or float16 / bfloat16 beside float32 ones),
    ``norm [N]`` (probabilistic; else empty), ``flags [N]`` bool (or empty: none) and up to 3 tensors ``more``
    (``[N, w]``, read for their finiteness only), every element stored, in the opacities' dtype. The weights' first
    C channels (C + 2 probabilistic) are followed by zeros up to ``P = weight_width(C or C + 2)``, the whole blocks
    the gathering kernel reads. Its gradient: :func:`_gaussian_weights_backward`."""
    if len(more) > MAX_MORE_ROWS:
        raise ValueError(f"gaussian_weights checks at most {MAX_MORE_ROWS} more tensors, got {len(more)}")
    n, channels = features.shape
    weights = _empty(opacities, n, weight_width(channels + (2 if probabilistic else 0)))
    geo = _empty(opacities, n)
    valid = _empty_index(opacities, torch.bool, n)
    if n > 0:
        slots = list(more) + [opacities.new_empty(n, 0)] * (MAX_MORE_ROWS - len(more))
        _warp.launch(_warp.concrete_kernel(weight_kernels.gaussian_weights_kernel, opacities.dtype, features.dtype),
                     n, [opacities, features, norm, flags, *slots, int(probabilistic), int(opacity_in_geometry),
                      weights, geo, valid], like=features)
    return weights, geo, valid


def _channel_block_threads(rows: int, width: int, per_thread: int) -> int:
    """Threads of a launch over ``rows`` rows of ``width`` channels cut into blocks of ``per_thread`` (at least one
    block a row), as ``finish_kernels.channel_block`` splits them."""
    return rows * max(-(-width // per_thread), 1)


def _gaussian_weights_backward(grad_weights: torch.Tensor, grad_geo: torch.Tensor, opacities: torch.Tensor,
                               features: torch.Tensor, norm: torch.Tensor, valid: torch.Tensor, probabilistic: bool,
                               opacity_in_geometry: bool,
                               row_channels: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients of opacities, features and norm (zeros where not probabilistic) from those of
    :func:`_gaussian_weights`' weights and geometry opacities, ``row_channels`` channels a thread (0: a row's
    all; :class:`~.plan.SplatPlan`); the features' gradient in their dtype."""
    n = features.shape[0]
    grad_opacities = _empty(opacities, n)
    grad_features = _empty(features, *features.shape)
    grad_norm = _empty(norm, norm.shape[0]) if probabilistic else torch.zeros_like(norm)
    if n > 0:
        channels = features.shape[1]  # at least one (the public functions check)
        per_thread = row_channels or channels
        _warp.launch(_warp.concrete_kernel(weight_kernels.gaussian_weights_backward_kernel, opacities.dtype,
                                           features.dtype),
                     _channel_block_threads(n, channels, per_thread),
                     [opacities, features, norm, valid, int(probabilistic), int(opacity_in_geometry), per_thread,
                      _dense(grad_weights), _dense(grad_geo), grad_opacities, grad_features, grad_norm],
                     like=features)
    return grad_opacities, grad_features, grad_norm


# ----------------------------------------------------------------------------------------------------
# support boxes


def _splat_support(
    means: torch.Tensor,
    inv_cov: torch.Tensor,
    cube_radius: torch.Tensor,
    valid: torch.Tensor,
    support: int,
    sigma: float,
    min_cube_voxels: int,
    origin: Sequence[float],
    voxel: float,
    shape: Sequence[int],
    chunk_size: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``box [N, 6]`` int32 (each Gaussian's box of voxels: first cell, extent) and ``chunks [N]`` int64 (its work
    items of ``chunk_size`` voxels; 0 for a dropped Gaussian or one outside the grid) from ``support_kernel``; the
    chunks' prefix sum, which the scattering and backward kernels walk, is taken where the forward needs it
    (:func:`_splat_forward`)."""
    n = means.shape[0]
    box = _empty_index(means, torch.int32, n, 6)
    chunks = _empty_index(means, torch.int64, n)
    if n > 0:
        dt = means.dtype
        _warp.launch(
            _warp.concrete_kernel(support_kernels.support_kernel, means.dtype),
            n,
            [
                means,
                inv_cov,
                cube_radius,
                valid,
                int(support),
                _scalar(dt, sigma),
                int(min_cube_voxels),
                _grid_arg(origin, voxel, shape, dt),
                int(chunk_size),
                box,
                chunks,
            ],
            like=means,
        )
    return box, chunks


# ----------------------------------------------------------------------------------------------------
# scatter and its gradient


def _splat_forward(
    means: torch.Tensor,
    inv_cov: torch.Tensor,
    feats: torch.Tensor,
    geo_opacity: torch.Tensor,
    box: torch.Tensor,
    chunks: torch.Tensor,
    batch: int,
    origin: Sequence[float],
    voxel: float,
    shape: Sequence[int],
    plan: SplatPlan,
    with_log: bool,
    channels: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``lin [batch, X*Y*Z, channels]``, ``log_t [batch, X*Y*Z]`` and the prefix sum ``chunk_end [N]`` of the chunk
    counts ``chunks`` (:func:`_splat_support`) from the weights ``feats [N, P]`` (their first ``channels`` channels;
    :func:`weight_width`). ``plan.tile`` 0: every Gaussian scattered with atomics
    (``scatter_kernels.splat_forward_kernel``); ``plan.tile`` > 0: gathered per voxel from tiles of ``plan.tile`` voxels
    per axis, Gaussians meeting more than ``plan.max_tiles`` tiles scattered on top (``gather_kernels.py``)."""
    chunk_size = plan.chunk_size
    n = feats.shape[0]
    num_voxels = shape[0] * shape[1] * shape[2]
    if n == 0:
        return (feats.new_zeros(batch, num_voxels, channels), feats.new_zeros(batch, num_voxels),
                torch.cumsum(chunks, 0))
    grid = _grid_arg(origin, voxel, shape, feats.dtype)
    if plan.tile > 0:
        lin, log_t, chunk_end, scatter_end = _gather(means, inv_cov, feats, geo_opacity, box, chunks, batch, grid,
                                                     shape, with_log, plan.tile, plan.max_tiles, channels)
    else:
        chunk_end = scatter_end = torch.cumsum(chunks, 0)
        lin = feats.new_zeros(batch, num_voxels, channels)
        log_t = feats.new_zeros(batch, num_voxels)
    groups = min(plan.scatter_groups, channels)
    threads = _scatter_threads(feats, scatter_end, chunk_size, batch * num_voxels)
    _warp.launch(
        _warp.concrete_kernel(scatter_kernels.splat_forward_kernel, means.dtype),
        threads,
        [
            means,
            inv_cov,
            feats,
            geo_opacity,
            box,
            scatter_end,
            n // batch,
            grid,
            int(chunk_size),
            groups,
            int(with_log),
            threads,
            0,
            lin,
            log_t,
        ],
        like=feats,
        split="first",
        summed=("lin", "log_t"),
    )
    return lin, log_t, chunk_end


def _scatter_threads(feats: torch.Tensor, scatter_end: torch.Tensor, chunk_size: int, voxels: int) -> int:
    """Grid-stride threads of the scattering forward: the GPU's count; on the CPU (where the chunk count is read
    without a sync) one per core that has enough to do, 0 for no chunk. Every CPU thread but the first adds into
    its own zeroed copy of the whole grid (``voxels`` rows), which costs about as much as visiting twice as many
    voxels: a core is added per ``2 * voxels`` voxel visits, so the gather's few large Gaussians stay on one
    core and a scatter of many chunks takes every core."""
    if feats.device.type != "cpu":
        return _warp.grid_stride_threads(feats)
    visits = int(scatter_end[-1]) * int(chunk_size)  # at most: a Gaussian's last chunk may be shorter
    if visits == 0:
        return 0
    return max(1, min(_warp.grid_stride_threads(feats, split=True), visits // (2 * max(1, voxels))))


def _empty(like: torch.Tensor, *shape: int) -> torch.Tensor:
    """An uninitialised float output its kernel writes whole (the tests fill it with NaN to check that)."""
    return like.new_empty(*shape)


def _empty_index(like: torch.Tensor, dtype: torch.dtype, *shape: int) -> torch.Tensor:
    """An uninitialised integer output its kernel writes whole (the tests fill it with -7 to check that)."""
    return torch.empty(*shape, dtype=dtype, device=like.device)


def _gather(means, inv_cov, feats, geo_opacity, box, chunks, batch, grid, shape, with_log, tile, max_tiles,
            channels):
    """The gathering forward (``gather_kernels.py``): bins, lists, sums; returns ``lin`` (``channels`` channels),
    ``log_t`` (every element stored), the prefix sum of the chunk counts ``chunks`` and that of the Gaussians left
    to the scatter. Both prefix sums are taken after the summing kernel is queued: the binning reads the counts
    themselves, so the kernels that fill most of the forward's GPU time do not wait for them."""
    n = feats.shape[0]
    n_tiles = num_tiles(shape, tile, batch)
    dev = feats.device
    counters = torch.zeros(2, n_tiles, dtype=torch.int32, device=dev)
    tile_count, cursor = counters[0], counters[1]
    large_chunks = torch.empty(n, dtype=torch.int64, device=dev)
    lists = torch.empty(n * max_tiles, dtype=torch.int32, device=dev)
    bins = _warp.concrete_kernel(gather_kernels.tile_bins_kernel, means.dtype)
    binning = [box, chunks, n // batch, grid, int(tile), int(max_tiles)]
    _warp.launch(bins, n, [*binning, 0, tile_count, tile_count, cursor, large_chunks, lists], like=feats)
    tile_end = torch.cumsum(tile_count, 0, dtype=torch.int32)
    _warp.launch(bins, n, [*binning, 1, tile_count, tile_end, cursor, large_chunks, lists], like=feats)
    num_voxels = shape[0] * shape[1] * shape[2]
    lin = _empty(feats, batch, num_voxels, channels)
    log_t = _empty(feats, batch, num_voxels)
    _warp.launch(
        _warp.concrete_kernel(gather_kernels.SUMMING_KERNELS[gather_kernels.gather_block(channels)], means.dtype),
        n_tiles * tile ** 3 * gather_blocks(channels),
        [means, inv_cov, feats, geo_opacity, box, lists, tile_count, tile_end, grid, int(tile), int(with_log), 0,
         lin, log_t],
        like=feats,
        split="first",  # every output element stored by one thread: on the CPU, ranges of voxels on every core
    )
    return lin, log_t, torch.cumsum(chunks, 0), torch.cumsum(large_chunks, 0)


# ----------------------------------------------------------------------------------------------------
# the probabilistic mode's outputs from its sums


def _probabilistic_finish(lin: torch.Tensor, log_t: torch.Tensor, eps: float, fallback: torch.Tensor,
                          plan: SplatPlan) -> tuple[torch.Tensor, torch.Tensor]:
    """``lin [V, C + 2]`` (per voxel ``sum p c``, ``sum p``, ``sum g``), ``log_t [V]`` -> ``occupancy [V]``,
    ``semantics [V, C]`` (``finish_kernels.probabilistic_finish_kernel``; ``fallback [C]`` where ``sum p <= eps``, or
    empty for ``1 / C``), every element stored. Its gradient: :func:`_probabilistic_finish_backward` (none flows to
    ``fallback``)."""
    v, channels = lin.shape[0], lin.shape[1] - 2
    occupancy = _empty(lin, v)
    semantics = _empty(lin, v, channels)
    if v > 0:
        dt = lin.dtype
        per_thread = plan.row_channels or channels
        _warp.launch(_warp.concrete_kernel(finish_kernels.probabilistic_finish_kernel, dt),
                     _channel_block_threads(v, channels, per_thread),
                     [lin, log_t, _scalar(dt, eps), fallback, per_thread, 0, occupancy, semantics], like=lin,
                     split="first")  # each voxel's elements stored by its threads: on the CPU, on every core
    return occupancy, semantics


def _probabilistic_finish_backward(grad_occupancy: torch.Tensor, grad_semantics: torch.Tensor, lin: torch.Tensor,
                                   log_t: torch.Tensor, eps: float, grad_sums: torch.Tensor, width: int,
                                   plan: SplatPlan) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradients ``[V, width]`` of the sums ``lin [V, C + 2]`` (``width >= C + 2``: the channels past the sums are
    zeros, the splat backward's padded rows) and ``[V]`` of ``log_t`` from those of :func:`_probabilistic_finish`'s
    outputs, plus ``grad_sums [V, C + 2]`` (the sums' own gradient as outputs) where it is not empty."""
    grad_lin = _empty(lin, lin.shape[0], width)
    grad_log_t = _empty(log_t, log_t.shape[0])
    if lin.shape[0] > 0:
        dt = lin.dtype
        per_thread = plan.row_channels or width
        _warp.launch(_warp.concrete_kernel(finish_kernels.probabilistic_finish_backward_kernel, dt),
                     _channel_block_threads(lin.shape[0], width, per_thread),
                     [lin, log_t, _scalar(dt, eps), _dense(grad_occupancy), _warp.dense_rows(grad_semantics),
                      _warp.dense_rows(grad_sums), per_thread, 0, grad_lin, grad_log_t], like=lin, split="first")
    return grad_lin, grad_log_t


def _splat_backward(
    grad_lin: torch.Tensor,
    grad_log: torch.Tensor,
    means: torch.Tensor,
    inv_cov: torch.Tensor,
    feats: torch.Tensor,
    geo_opacity: torch.Tensor,
    box: torch.Tensor,
    chunk_end: torch.Tensor,
    batch: int,
    origin: Sequence[float],
    voxel: float,
    shape: Sequence[int],
    plan: SplatPlan,
    with_log: bool,
    channels: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients of means, inverse covariances, weights ``feats [N, P]`` (zero past the ``channels`` real ones) and
    geometry opacities from ``grad_lin [batch, X*Y*Z, C]`` (``C`` = ``channels``, or ``P`` with zeros past them:
    then no padded copy is made) and ``grad_log [batch, X*Y*Z]`` (unread, and may be empty, without
    ``with_log``). The kernels add into them, so they start as zeros, made as two zeroed buffers
    cut into contiguous parts: ``geometry [9 N]``, the means' gradient (``[N, 3]``, first) and the inverse
    covariances' (``[N, 6]``), and another for the other two. Returns the four gradients, then ``geometry``."""
    n = means.shape[0]
    chunk_size = plan.chunk_size
    in_kernel = plan.backward_inputs_in_kernel
    # the sums the kernels add into: zeroed by backward_inputs_kernel (so made uninitialised), or here
    make = functools.partial(_empty, means) if in_kernel else means.new_zeros
    geometry = make(9 * n)
    grad_means, grad_inv_cov = geometry[:3 * n].view(n, 3), geometry[3 * n:].view(n, 6)
    rows = make(n * (feats.shape[1] + 1))
    grad_feats, grad_geo = rows[:n * feats.shape[1]].view(n, feats.shape[1]), rows[n * feats.shape[1]:]
    if n == 0:
        return grad_means, grad_inv_cov, grad_feats, grad_geo, geometry
    grad_log = _dense(grad_log)
    grid = _grid_arg(origin, voxel, shape, feats.dtype)
    threads = _warp.grid_stride_threads(feats, split=True)
    # on the CPU the threads run at once (one per core), and chunks of one Gaussian meet in different threads
    summed = ("grad_means", "grad_inv_cov", "grad_feats", "grad_geo_opacity")
    walk = [box, chunk_end]
    scalars = [n // batch, grid, int(chunk_size), int(with_log)]
    outputs = [grad_means, grad_inv_cov, grad_feats, grad_geo]
    width = feats.shape[1]  # the weights' channels, padded to whole blocks
    if width in backward_kernels.ROW_KERNELS and plan.wide_backward:
        # the output gradient's rows padded with zeros to the kernel's vector width, as the weights are, and read as
        # 4-vectors, so contiguous (a [B, C, X, Y, Z]-laid-out or broadcast gradient is neither): rows that wide
        # already and contiguous (as the probabilistic finish's backward writes them) are read as they are
        if in_kernel:
            copy = width > grad_lin.shape[-1] or not grad_lin.is_contiguous()
            padded = _empty(grad_lin, *grad_lin.shape[:2], width) if copy else grad_lin
            _backward_inputs(grad_lin, padded if copy else None, geometry, rows)
        else:
            padded = (torch.nn.functional.pad(grad_lin, (0, width - grad_lin.shape[-1]))
                      if width > grad_lin.shape[-1] else grad_lin.contiguous())
        _warp.launch(
            _warp.concrete_kernel(backward_kernels.ROW_KERNELS[width], means.dtype), threads,
            [means, inv_cov, feats, geo_opacity, *walk, padded, grad_log, *scalars, channels, threads, 0, *outputs],
            like=feats, split="first", summed=summed,
        )
        return grad_means, grad_inv_cov, grad_feats, grad_geo, geometry
    # read by two kernels: compact a broadcast or channel-strided gradient once here rather than in each launch
    grad_lin = _warp.dense_rows(grad_lin)
    if in_kernel:
        _backward_inputs(grad_lin, None, geometry, rows)
    fused = plan.fused_feature_grad
    _warp.launch(
        _warp.concrete_kernel(scatter_kernels.splat_backward_geometry_kernel, means.dtype), threads,
        [means, inv_cov, feats, geo_opacity, *walk, grad_lin, grad_log, *scalars, int(fused), threads, 0, *outputs],
        like=feats, split="first", summed=summed,
    )
    if not fused:
        _warp.launch(
            _warp.concrete_kernel(scatter_kernels.splat_backward_feature_kernel, means.dtype),
            threads,
            [means, inv_cov, *walk, grad_lin, n // batch, grid, int(chunk_size), threads, 0, grad_feats],
            like=feats,
            split="first",
            summed=summed[2:3],
        )
    return grad_means, grad_inv_cov, grad_feats, grad_geo, geometry


# the most elements backward_inputs_kernel stores per output (a thread each, 32-bit indices); more go through torch
MAX_INPUT_ELEMENTS = 2 ** 31 - 1


def _backward_inputs(grad_lin: torch.Tensor, rows: Optional[torch.Tensor], zeros_a: torch.Tensor,
                     zeros_b: torch.Tensor) -> None:
    """``grad_lin [B, V, C]`` written into ``rows [B, V, P]`` (contiguous, ``P`` a multiple of 4 and ``>= C``),
    padded with zeros (None: no rows), and the flat ``zeros_a``, ``zeros_b`` zeroed: by
    ``backward_kernels.backward_inputs_kernel``, or by torch where an output has more elements than it takes."""
    rows = grad_lin.new_empty(0, 4) if rows is None else rows.view(-1, rows.shape[-1])
    total = max(rows.numel() // 4, zeros_a.numel(), zeros_b.numel())
    if total > MAX_INPUT_ELEMENTS:
        if rows.numel():
            rows.view(grad_lin.shape[:2] + (-1,)).zero_()[..., :grad_lin.shape[-1]].copy_(grad_lin)
        zeros_a.zero_()
        zeros_b.zero_()
    elif total > 0:
        _warp.launch(_warp.concrete_kernel(backward_kernels.backward_inputs_kernel, grad_lin.dtype), total,
                     [grad_lin, rows, zeros_a, zeros_b], like=grad_lin)


# ----------------------------------------------------------------------------------------------------
# the whole splat, one op each way


SPLAT_OUTPUTS = 9  # outputs of stgs::splat_grid: the three results, then six that its backward reads
SplatOutputs = tuple[(torch.Tensor,) * SPLAT_OUTPUTS]
QueryOutputs = tuple[(torch.Tensor,) * (SPLAT_OUTPUTS + 3)]  # stgs::splat_grid_query's
GaussianSplatOutputs = tuple[(torch.Tensor,) * (SPLAT_OUTPUTS + 2)]  # stgs::splat_gaussians_grid's


@registered_op("stgs::splat_grid")
def _splat_grid(
    means: torch.Tensor,
    inv_cov: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    norm: torch.Tensor,
    cube_radius: torch.Tensor,
    flags: torch.Tensor,
    more: list[torch.Tensor],
    fallback: torch.Tensor,
    probabilistic: bool,
    opacity_in_geometry: bool,
    support: int,
    sigma: float,
    min_cube_voxels: int,
    origin: Sequence[float],
    voxel: float,
    shape: Sequence[int],
    plan: Sequence[int],
    eps: float,
) -> SplatOutputs:
    """Splat ``means [B, K, 3]``, ``inv_cov [B, K, 6]`` (or ``[B K, 6]``), ``opacities [B, K]`` and ``features [B, K,
    C]`` into the grid (``origin``, ``voxel``, ``shape`` = (X, Y, Z), V = X Y Z voxels): the weights
    (:func:`_gaussian_weights`, ``norm`` the probabilistic normaliser, ``B K`` values of any shape, or empty; ``flags
    [B, K]`` bool or empty; ``more`` up to 3 tensors ``[B K, w]`` checked for finiteness), the support boxes
    (:func:`_splat_support`; ``cube_radius [B K, 1]`` or ``[B K, 3]`` for cube support, else empty) and the sums
    (:func:`_splat_forward`; ``plan``: the :class:`~.plan.SplatPlan` as its ``args()``), then in the probabilistic
    mode the outputs (:func:`_probabilistic_finish`, ``fallback [C]`` or empty, ``eps``).

    One op for all of it, so that a call costs one autograd node and one dispatch however many kernels it runs.
    Returns ``SPLAT_OUTPUTS`` tensors: ``out`` (additive: ``[B, V, C]`` sums; probabilistic: ``semantics [B, V, C]``),
    ``occupancy [B, V]`` and ``sums [B, V, C + 2]`` (probabilistic; else empty), then what the backward reads:
    ``log_t [B, V]`` (probabilistic; else empty), the weights, geometry opacities and validity flags, the boxes and
    the chunk prefix sum.
    Differentiable with respect to means, inverse covariances, opacities, features and norm."""
    return _splat_rows(means, inv_cov, opacities, features, norm, cube_radius, flags, more, fallback, probabilistic,
                       opacity_in_geometry, support, sigma, min_cube_voxels, origin, voxel, shape,
                       SplatPlan.from_args(plan), eps)


def _splat_rows(means, inv_cov, opacities, features, norm, cube_radius, flags, more, fallback, probabilistic: bool,
                opacity_in_geometry: bool, support: int, sigma: float, min_cube_voxels: int, origin, voxel, shape,
                plan: SplatPlan, eps: float) -> SplatOutputs:
    """:func:`_splat_grid`'s outputs from its arguments (``plan`` the :class:`~.plan.SplatPlan` itself), inside an
    op."""
    B, K, C = features.shape
    n = B * K
    m = means.reshape(n, 3).contiguous()
    a = inv_cov.reshape(n, 6).contiguous()
    weights, geo, valid = _gaussian_weights(opacities.reshape(n), features.reshape(n, C), norm.reshape(-1),
                                            flags.reshape(-1), more, probabilistic,
                                            probabilistic and opacity_in_geometry)
    box, chunks = _splat_support(m, a, cube_radius, valid, support, sigma, min_cube_voxels, origin, voxel, shape,
                                 plan.chunk_size)
    width = C + 2 if probabilistic else C
    lin, log_t, chunk_end = _splat_forward(m, a, weights, geo, box, chunks, B, origin, voxel, shape, plan,
                                           probabilistic, width)
    if not probabilistic:  # (no log-transmittance: its buffer is not kept)
        return (lin, lin.new_empty(0), lin.new_empty(0), lin.new_empty(0), weights, geo, valid, box, chunk_end)
    saved = (log_t, weights, geo, valid, box, chunk_end)
    occupancy, semantics = _probabilistic_finish(lin.reshape(-1, width), log_t.reshape(-1), eps, fallback, plan)
    return (semantics.reshape(B, -1, C), occupancy.reshape(B, -1), lin, *saved)


@_splat_grid.register_fake
def _splat_grid_fake(means, inv_cov, opacities, features, norm, cube_radius, flags, more, fallback, probabilistic,
                     opacity_in_geometry, support, sigma, min_cube_voxels, origin, voxel, shape, plan, eps):
    B, K, C = features.shape
    n, v = B * K, shape[0] * shape[1] * shape[2]
    new = features.new_empty
    aux = (new(B, v, C + 2), new(B, v)) if probabilistic else (new(0), new(0))
    log_t = new(B, v) if probabilistic else new(0)
    return (new(B, v, C), aux[1], aux[0], log_t, new(n, weight_width(C + (2 if probabilistic else 0))),
            new(n), new(n, dtype=torch.bool), new(n, 6, dtype=torch.int32), new(n, dtype=torch.int64))


@registered_op("stgs::splat_grid_backward")
def _splat_grid_backward(
    grad_out: torch.Tensor,
    grad_occupancy: torch.Tensor,
    grad_sums: torch.Tensor,
    means: torch.Tensor,
    inv_cov: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    norm: torch.Tensor,
    saved: list[torch.Tensor],
    probabilistic: bool,
    opacity_in_geometry: bool,
    origin: Sequence[float],
    voxel: float,
    shape: Sequence[int],
    plan: Sequence[int],
    eps: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients of :func:`_splat_grid`'s differentiable inputs from those of its three results (an empty
    gradient: none), given its inputs and ``saved``, the sums (probabilistic; else empty) and the six outputs after
    them: ``geometry [9 B K]``, the means' gradient (the first ``3 B K``, ``[B K, 3]``) and the inverse
    covariances' (``[B K, 6]``) in one tensor (:func:`_splat_backward`), then the opacities', the features' and
    the norm's, each shaped as its input."""
    return _splat_rows_backward(grad_out, grad_occupancy, grad_sums, means, inv_cov, opacities, features, norm, saved,
                                probabilistic, opacity_in_geometry, origin, voxel, shape, SplatPlan.from_args(plan),
                                eps)


def _splat_rows_backward(grad_out, grad_occupancy, grad_sums, means, inv_cov, opacities, features, norm, saved,
                         probabilistic: bool, opacity_in_geometry: bool, origin, voxel, shape, plan: SplatPlan,
                         eps: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`_splat_grid_backward`'s gradients (``plan`` the :class:`~.plan.SplatPlan` itself), inside an op."""
    sums, log_t, weights, geo, valid, box, chunk_end = saved
    B, K, C = features.shape
    n, v = B * K, shape[0] * shape[1] * shape[2]
    m = means.reshape(n, 3).contiguous()
    a = inv_cov.reshape(n, 6).contiguous()
    op = opacities.reshape(n)
    f = features.reshape(n, C)
    if probabilistic:
        grad_occupancy = grad_occupancy if grad_occupancy.numel() else log_t.new_zeros(B * v)
        grad_semantics = grad_out if grad_out.numel() else sums.new_zeros(B * v, C)
        # the sums' gradient in the weights' padded width, the sums' own gradient added in the same kernel
        extra = grad_sums.reshape(-1, C + 2) if grad_sums.numel() else sums.new_empty(0, 0)
        grad_lin, grad_log = _probabilistic_finish_backward(grad_occupancy.reshape(-1), grad_semantics.reshape(-1, C),
                                                            sums.reshape(-1, C + 2), log_t.reshape(-1), eps, extra,
                                                            weights.shape[1], plan)
        grad_lin = grad_lin.view(B, v, -1)
        grad_log = grad_log.view(B, v)
    else:
        grad_lin = grad_out if grad_out.numel() else means.new_zeros(B, v, C)
        grad_log = log_t.new_empty(0, 0)  # unread without the log-transmittance
    *_, gw, gg, geometry = _splat_backward(grad_lin, grad_log, m, a, weights, geo, box, chunk_end, B, origin, voxel,
                                           shape, plan, probabilistic, C + 2 if probabilistic else C)
    go, gf, gn = _gaussian_weights_backward(gw, gg, op, f, norm.reshape(-1), valid, probabilistic,
                                            probabilistic and opacity_in_geometry, plan.row_channels)
    return geometry, go.view(opacities.shape), gf.view(features.shape), gn.view(norm.shape)


@_splat_grid_backward.register_fake
def _(grad_out, grad_occupancy, grad_sums, means, inv_cov, opacities, features, norm, saved, probabilistic,
      opacity_in_geometry, origin, voxel, shape, plan, eps):
    return (means.new_empty(9 * features.shape[0] * features.shape[1]), torch.empty_like(opacities),
            torch.empty_like(features), torch.empty_like(norm))


def _splat_grid_setup(ctx, inputs, output):
    (means, inv_cov, opacities, features, norm, _radius, _flags, _more, _fallback, probabilistic, opacity_in_geometry,
     _support, _sigma, _min_cube, origin, voxel, shape, plan, eps) = inputs
    ctx.save_for_backward(means, inv_cov, opacities, features, norm, *output[2:])
    # what only the backward reads: without gradients of their own they come back from the saved tensors with no
    # autograd history, so the backward op's tensor list takes them as they are
    ctx.mark_non_differentiable(*output[3:])
    ctx.args = (probabilistic, opacity_in_geometry, origin, voxel, shape, plan, eps)
    ctx.num_more = len(_more)
    ctx.set_materialize_grads(False)  # the unread outputs' gradients stay None, not zeros


def _splat_grid_grad(ctx, grad_out, grad_occupancy, grad_sums, *_saved_grads):
    means, inv_cov, opacities, features, norm, sums, *saved = ctx.saved_tensors
    # the sums come back with their autograd history (the others have none, see _splat_grid_setup), which the
    # backward does not differentiate
    saved = [sums.detach(), *saved]
    none = means.new_empty(0)
    geometry, go, gf, gn = _splat_grid_backward(
        none if grad_out is None else grad_out, none if grad_occupancy is None else grad_occupancy,
        none if grad_sums is None else grad_sums, means, inv_cov, opacities, features, norm, saved, *ctx.args)
    n3 = means.numel()
    gm, ga = geometry[:n3].view(means.shape), geometry[n3:].view(inv_cov.shape)
    return (gm, ga, go, gf, gn, None, None, [None] * ctx.num_more,  # cube_radius, flags, more
            *([None] * 11))  # fallback and the 10 settings


_splat_grid.register_autograd(_splat_grid_grad, setup_context=_splat_grid_setup)


# ----------------------------------------------------------------------------------------------------
# the grid read at query points (the compat aggregators')


UPPER_ENTRIES = (0, 1, 2, 4, 5, 8)  # the upper triangle of a flattened 3 x 3 matrix, in the entries' order
_UPPER_INDEX: dict = {}


def _entries(inv_cov: torch.Tensor, n: int) -> torch.Tensor:
    """``[n, 6]`` inverse covariance entries from ``n`` rows of 6 entries or of 9 (a 3 x 3 matrix whose upper
    triangle is taken), contiguous, inside an op."""
    a = inv_cov.reshape(n, -1)
    if a.shape[1] == 9:
        index = bounded_cache(_UPPER_INDEX, a.device, lambda: torch.tensor(UPPER_ENTRIES, device=a.device))
        a = a.index_select(1, index)
    return a.contiguous()


def _point_rows(pts: torch.Tensor, voxels: int, points: int, grid) -> torch.Tensor:
    """The grid row of each of ``pts [B N, 3]`` (N = ``points``, V = ``voxels``): ``b V + voxel`` of the voxel
    holding it, -1 outside the grid -> ``[B N]`` int32, inside an op."""
    batch = pts.shape[0] // max(points, 1)
    if batch * voxels >= 2 ** 31:
        raise ValueError(f"{batch} grids of {voxels:,} voxels exceed the query's 32-bit rows (2^31): query fewer "
                         f"batch entries at a time")
    cells = _empty_index(pts, torch.int32, pts.shape[0])
    if cells.numel() > 0:
        _warp.launch(_warp.concrete_kernel(query_kernels.point_rows_kernel, pts.dtype), cells.numel(),
                     [pts, voxels, points, grid, cells], like=pts)
    return cells


def _query(rows: torch.Tensor, cells: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``rows [B V, C]`` (any strides) read at ``cells [B N]`` (:func:`_point_rows`) -> ``[B N, C]`` of ``like``'s
    dtype (the rows' own, or float16 / bfloat16 beside float32 rows; zeros where a cell is -1), inside an op."""
    out = _empty(like, cells.shape[0], rows.shape[1])
    if out.numel() >= 2 ** 31:  # a thread per element, indexed in 32 bits
        raise ValueError(f"{cells.shape[0]:,} query points x {rows.shape[1]} channels exceed one launch (2^31 "
                         f"elements): query fewer points at a time")
    if out.numel() > 0:
        _warp.launch(_warp.concrete_kernel(query_kernels.voxel_rows_kernel, rows.dtype, out.dtype), out.numel(),
                     [rows, cells, out], like=rows)
    return out


def _query_backward(grad: torch.Tensor, cells: torch.Tensor, grad_rows: torch.Tensor) -> None:
    """Adds ``grad [B N, C]`` (the gradient of :func:`_query`'s output, in its dtype) into ``grad_rows [B V, C]``
    (any strides)."""
    if grad.numel() > 0:
        _warp.launch(_warp.concrete_kernel(query_kernels.voxel_rows_backward_kernel, grad_rows.dtype, grad.dtype),
                     grad.numel(), [_dense(grad), cells, grad_rows], like=grad)


# ----------------------------------------------------------------------------------------------------
# the splat read at query points, one op each way (the compat aggregators')


@registered_op("stgs::splat_grid_query")
def _splat_grid_query(
    means: torch.Tensor,
    inv_cov: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    cube_radius: torch.Tensor,
    more: list[torch.Tensor],
    fallback: torch.Tensor,
    pts: torch.Tensor,
    probabilistic: bool,
    support: int,
    sigma: float,
    min_cube_voxels: int,
    origin: Sequence[float],
    voxel: float,
    shape: Sequence[int],
    plan: Sequence[int],
    eps: float,
) -> QueryOutputs:
    """:func:`_splat_grid` (no flags, the opacity left out of the geometry term; in the probabilistic mode the
    normaliser ``|A|^1/2`` computed from ``inv_cov`` inside: ``[B, K, 6]`` entries, or ``[B, K, 3, 3]`` matrices of
    which the upper triangle is read and checked for finiteness, GaussianFormer's convention, with up to two
    tensors in ``more`` then) read at the voxels holding the query points
    ``pts [B, N, 3]`` (of the means' dtype), zeros at a point outside the grid; ``features`` may be float16 /
    bfloat16 beside float32 geometry, read as stored, and the results at the points then come in their dtype
    (float32 sums, rounded once). Returns ``SPLAT_OUTPUTS`` + 3 tensors: additive the sums ``[B, N, C]``, then two
    empty ones; probabilistic ``semantics [B, N, C]``, ``occupancy [B, N]`` and ``density [B, N]`` (``sum g``);
    then what the backward reads: the sums ``[B, V, C + 2]`` (probabilistic; else empty), the log-transmittance,
    the weights, geometry opacities, validity flags, boxes, the chunk prefix sum, the normaliser (probabilistic;
    else empty) and the grid row of each point ``[B N]`` int32 (:func:`_point_rows`). One op for what would
    otherwise be the splat, the normaliser and a read of each result. Differentiable with respect to means,
    inverse covariances, opacities and features."""
    B, K, C = features.shape
    n, v = B * K, shape[0] * shape[1] * shape[2]
    a = _entries(inv_cov, n)
    if inv_cov.numel() == 9 * n:  # the upper triangle of matrices is checked for finiteness here, not by the caller
        more = [*more, a]
    norm = _sqrt_det_rows(a) if probabilistic else a.new_empty(0)
    out, occupancy, sums, log_t, *saved = _splat_rows(
        means, a, opacities, features, norm, cube_radius, means.new_empty(0, dtype=torch.bool), more, fallback,
        probabilistic, False, support, sigma, min_cube_voxels, origin, voxel, shape, SplatPlan.from_args(plan), eps)
    N = pts.shape[1]
    cells = _point_rows(pts.reshape(-1, 3), v, N, _grid_arg(origin, voxel, shape, means.dtype))
    # the results at the points in the features' dtype (half features: float32 sums rounded once, here)
    rows = _query(out.reshape(B * v, C), cells, features).view(B, N, C)
    if not probabilistic:  # (occupancy, sums and log_t are empty, each a tensor of its own)
        return (rows, occupancy, means.new_empty(0), sums, log_t, *saved, norm, cells)
    occ = _query(occupancy.reshape(B * v, 1), cells, features).view(B, N)
    density = _query(sums.reshape(B * v, C + 2)[:, C + 1:], cells, features).view(B, N)
    return (rows, occ, density, sums, log_t, *saved, norm, cells)


# ----------------------------------------------------------------------------------------------------
# the whole splat of Gaussians given by (mean, scale, rotation), covariance included, one op each way

CUBE_SUPPORT = 1  # the cube support's number in the ops' ``support`` argument (its index in ``op.SUPPORTS``)


@registered_op("stgs::splat_gaussians_grid")
def _splat_gaussians_grid(
    means: torch.Tensor,
    scales: torch.Tensor,
    rotations: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    fallback: torch.Tensor,
    min_scale: float,
    probabilistic: bool,
    opacity_in_geometry: bool,
    support: int,
    sigma: float,
    min_cube_voxels: int,
    origin: Sequence[float],
    voxel: float,
    shape: Sequence[int],
    plan: Sequence[int],
    eps: float,
) -> GaussianSplatOutputs:
    """:func:`_splat_grid` of Gaussians given by ``means [B, K, 3]``, ``scales [B, K, 3]`` and ``rotations [B, K,
    4]``: a Gaussian with a non-finite mean, scale or rotation is dropped, the inverse covariance is made from
    the scales clamped to ``[min_scale, MAX_SCALE]`` (``covariance_kernels``), the cube support's radius is those
    scales and the probabilistic normaliser ``|Sigma|^-1/2`` their product's inverse, exactly. Returns
    :func:`_splat_grid`'s outputs, then the inverse covariances ``[B K, 6]`` and the normalisers ``[B K]``
    (probabilistic; else empty), which the backward reads.
    Differentiable with respect to means, scales, rotations, opacities and features."""
    n = means.shape[0] * means.shape[1]
    valid, inv_cov, norm, radius = gaussian_covariance(means.reshape(n, 3), scales.reshape(n, 3),
                                                       rotations.reshape(n, 4), min_scale, probabilistic,
                                                       support == CUBE_SUPPORT)
    outputs = _splat_rows(means, inv_cov, opacities, features, norm, radius, valid, [], fallback, probabilistic,
                          opacity_in_geometry, support, sigma, min_cube_voxels, origin, voxel, shape,
                          SplatPlan.from_args(plan), eps)
    return (*outputs, inv_cov, norm)


@_splat_gaussians_grid.register_fake
def _(means, scales, rotations, opacities, features, fallback, min_scale, probabilistic, opacity_in_geometry,
      support, sigma, min_cube_voxels, origin, voxel, shape, plan, eps):
    outputs = _splat_grid_fake(means, means, opacities, features, means, means, means, [], fallback, probabilistic,
                               opacity_in_geometry, support, sigma, min_cube_voxels, origin, voxel, shape, plan, eps)
    n = means.shape[0] * means.shape[1]
    return (*outputs, means.new_empty(n, 6), means.new_empty(n if probabilistic else 0))


@registered_op("stgs::splat_gaussians_grid_backward")
def _splat_gaussians_grid_backward(
    grad_out: torch.Tensor,
    grad_occupancy: torch.Tensor,
    grad_sums: torch.Tensor,
    means: torch.Tensor,
    scales: torch.Tensor,
    rotations: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    saved: list[torch.Tensor],
    min_scale: float,
    probabilistic: bool,
    opacity_in_geometry: bool,
    origin: Sequence[float],
    voxel: float,
    shape: Sequence[int],
    plan: Sequence[int],
    eps: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients of :func:`_splat_gaussians_grid`'s means, scales, rotations, opacities and features from those of
    its three results (an empty gradient: none), given its inputs and ``saved``: its outputs from the sums on
    (the inverse covariances and the normalisers last)."""
    *splat_saved, inv_cov, norm = saved
    valid = splat_saved[4]
    n = means.shape[0] * means.shape[1]
    geometry, go, gf, gn = _splat_rows_backward(grad_out, grad_occupancy, grad_sums, means, inv_cov, opacities,
                                                features, norm, splat_saved, probabilistic, opacity_in_geometry,
                                                origin, voxel, shape, SplatPlan.from_args(plan), eps)
    gs, gr = gaussian_covariance_backward(geometry[3 * n:].view(n, 6), gn.reshape(-1), means.reshape(n, 3),
                                          scales.reshape(n, 3), rotations.reshape(n, 4), valid, min_scale)
    return geometry[:3 * n].view(means.shape), gs.view(scales.shape), gr.view(rotations.shape), go, gf


@_splat_gaussians_grid_backward.register_fake
def _(grad_out, grad_occupancy, grad_sums, means, scales, rotations, opacities, features, saved, min_scale,
      probabilistic, opacity_in_geometry, origin, voxel, shape, plan, eps):
    return (torch.empty_like(means), torch.empty_like(scales), torch.empty_like(rotations),
            torch.empty_like(opacities), torch.empty_like(features))


def _splat_gaussians_setup(ctx, inputs, output):
    (means, scales, rotations, opacities, features, _fallback, min_scale, probabilistic, opacity_in_geometry,
     _support, _sigma, _min_cube, origin, voxel, shape, plan, eps) = inputs
    ctx.save_for_backward(means, scales, rotations, opacities, features, *output[2:])
    ctx.mark_non_differentiable(*output[3:])  # as in _splat_grid_setup
    ctx.args = (min_scale, probabilistic, opacity_in_geometry, origin, voxel, shape, plan, eps)
    ctx.set_materialize_grads(False)


def _splat_gaussians_grad(ctx, grad_out, grad_occupancy, grad_sums, *_saved_grads):
    means, scales, rotations, opacities, features, sums, *saved = ctx.saved_tensors
    none = means.new_empty(0)
    grads = _splat_gaussians_grid_backward(
        none if grad_out is None else grad_out, none if grad_occupancy is None else grad_occupancy,
        none if grad_sums is None else grad_sums, means, scales, rotations, opacities, features,
        [sums.detach(), *saved], *ctx.args)
    return (*grads, None,  # fallback
            *([None] * 11))  # the 11 settings


_splat_gaussians_grid.register_autograd(_splat_gaussians_grad, setup_context=_splat_gaussians_setup)


@_splat_grid_query.register_fake
def _(means, inv_cov, opacities, features, cube_radius, more, fallback, pts, probabilistic, support, sigma,
      min_cube_voxels, origin, voxel, shape, plan, eps):
    B, K, C = features.shape
    N = pts.shape[1]
    new = features.new_empty
    computed = means.new_empty(B, K, C)  # the grid's outputs are in the compute dtype, whatever the features'
    grid_outputs = _splat_grid_fake(means, inv_cov, opacities, computed, means, cube_radius, means, more, fallback,
                                    probabilistic, False, support, sigma, min_cube_voxels, origin, voxel, shape, plan,
                                    eps)
    heads = (new(B, N, C), new(B, N), new(B, N)) if probabilistic else (new(B, N, C), new(0), new(0))
    return (*heads, *grid_outputs[2:], means.new_empty(B * K if probabilistic else 0),
            means.new_empty(B * N, dtype=torch.int32))


@registered_op("stgs::splat_grid_query_backward")
def _splat_grid_query_backward(
    grad_rows: torch.Tensor,
    grad_occupancy: torch.Tensor,
    grad_density: torch.Tensor,
    means: torch.Tensor,
    inv_cov: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    saved: list[torch.Tensor],
    probabilistic: bool,
    origin: Sequence[float],
    voxel: float,
    shape: Sequence[int],
    plan: Sequence[int],
    eps: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients of :func:`_splat_grid_query`'s differentiable inputs from those of its three results at the points
    (an empty gradient: none), given its inputs and ``saved``, its outputs from the sums on (the points' grid rows
    last): ``geometry [9 B K]`` (the means' gradient, the first ``3 B K``, then the inverse covariances'), the
    opacities' and the features' (in their dtype)."""
    sums, log_t, weights, geo, valid, box, chunk_end, norm, cells = saved
    B, K, C = features.shape
    n, v = B * K, shape[0] * shape[1] * shape[2]
    a = _entries(inv_cov, n)
    none = means.new_empty(0)

    def to_grid(grad, rows):
        # a result's gradient at the points added into its grid rows (zeros elsewhere)
        _query_backward(grad.reshape(cells.shape[0], -1), cells, rows)
        return rows

    grad_out = grad_occ = grad_sums = none
    if grad_rows.numel():
        if probabilistic:
            grad_out = to_grid(grad_rows, means.new_zeros(B * v, C))
        else:
            # straight into rows as wide as the weights, zeros past the C channels: the backward reads them as
            # they are, with no padded copy
            padded = means.new_zeros(B, v, weights.shape[1])
            to_grid(grad_rows, padded.view(B * v, -1)[:, :C])
            grad_out = padded
    if grad_occupancy.numel():
        grad_occ = to_grid(grad_occupancy, means.new_zeros(B * v, 1))
    if grad_density.numel():
        grad_sums = means.new_zeros(B * v, C + 2)
        to_grid(grad_density, grad_sums[:, C + 1:])
    geometry, go, gf, gn = _splat_rows_backward(
        grad_out, grad_occ.reshape(-1), grad_sums, means, a, opacities, features, norm,
        [sums, log_t, weights, geo, valid, box, chunk_end], probabilistic, False, origin, voxel, shape,
        SplatPlan.from_args(plan), eps)
    if probabilistic:
        geometry[3 * n:].view(n, 6).add_(_sqrt_det_backward_rows(gn, a))
    return geometry, go.view(opacities.shape), gf.view(features.shape)


@_splat_grid_query_backward.register_fake
def _(grad_rows, grad_occupancy, grad_density, means, inv_cov, opacities, features, saved, probabilistic,
      origin, voxel, shape, plan, eps):
    return (means.new_empty(9 * features.shape[0] * features.shape[1]), torch.empty_like(opacities),
            torch.empty_like(features))


def _splat_grid_query_setup(ctx, inputs, output):
    (means, inv_cov, opacities, features, _radius, more, _fallback, _pts, probabilistic, _support, _sigma,
     _min_cube, origin, voxel, shape, plan, eps) = inputs
    ctx.save_for_backward(means, inv_cov, opacities, features, *output[3:])
    ctx.mark_non_differentiable(*output[3:])  # what only the backward reads
    ctx.args = (probabilistic, origin, voxel, shape, plan, eps)
    ctx.num_more = len(more)
    ctx.set_materialize_grads(False)  # the unread results' gradients stay None, not zeros


def _splat_grid_query_grad(ctx, grad_rows, grad_occupancy, grad_density, *_saved_grads):
    means, inv_cov, opacities, features, *saved = ctx.saved_tensors
    none = means.new_empty(0)
    geometry, go, gf = _splat_grid_query_backward(
        none if grad_rows is None else grad_rows, none if grad_occupancy is None else grad_occupancy,
        none if grad_density is None else grad_density, means, inv_cov, opacities, features, saved, *ctx.args)
    n3 = means.numel()
    grad_inv_cov = geometry[n3:]
    if inv_cov.numel() != grad_inv_cov.numel():  # 3 x 3 matrices: the gradient in their upper triangle, zeros below
        n = grad_inv_cov.numel() // 6
        index = bounded_cache(_UPPER_INDEX, means.device, lambda: torch.tensor(UPPER_ENTRIES, device=means.device))
        grad_inv_cov = grad_inv_cov.new_zeros(n, 9).index_copy_(1, index, grad_inv_cov.view(n, 6))
    return (geometry[:n3].view(means.shape), grad_inv_cov.view(inv_cov.shape), go, gf, None,  # cube_radius
            [None] * ctx.num_more, None, None,  # more, fallback, pts
            *([None] * 9))  # the 9 settings


_splat_grid_query.register_autograd(_splat_grid_query_grad, setup_context=_splat_grid_query_setup)

"""The registered torch custom ops of splatting (``stgs::inverse_covariance``, ``stgs::sqrt_det``,
``stgs::finite_rows``, ``stgs::gaussian_weights``, ``stgs::splat_support``, ``stgs::splat_forward``,
``stgs::probabilistic_finish`` and their backward ops) with their fake tensors and autograd: each only sizes its
outputs and launches the Warp kernels of the ``*_kernels.py`` modules beside it (covariance, weights, support
boxes, scatter, gather, finish).
Inputs arrive checked, flattened and in the compute dtype from the public functions (``op.py``).
"""

from __future__ import annotations

from typing import Sequence

import torch

from .. import _warp
from .._dispatch import registered_op
from . import backward_kernels as R
from . import covariance_kernels as C
from . import finish_kernels as F
from . import gather_kernels as G
from . import scatter_kernels as K
from . import support_kernels as S
from . import weight_kernels as W


_scalar = _warp.scalar
_dense = _warp.dense


_grid_arg = _warp.grid_arg


# ----------------------------------------------------------------------------------------------------
# inverse covariance from (scale, rotation)


@registered_op("stgs::inverse_covariance")
def _inverse_covariance(scales: torch.Tensor, rotations: torch.Tensor, min_scale: float) -> torch.Tensor:
    out = _empty(scales, scales.shape[0], 6)
    if scales.shape[0] > 0:
        _warp.launch(
            _warp.concrete_kernel(C.inverse_covariance_kernel, scales.dtype),
            scales.shape[0],
            [scales, rotations, _scalar(scales.dtype, min_scale), out],
            like=scales,
        )
    return out


@_inverse_covariance.register_fake
def _(scales, rotations, min_scale):
    return scales.new_empty(scales.shape[0], 6)


@registered_op("stgs::inverse_covariance_backward")
def _inverse_covariance_backward(
    grad: torch.Tensor, scales: torch.Tensor, rotations: torch.Tensor, min_scale: float
) -> tuple[torch.Tensor, torch.Tensor]:
    grad_scales = torch.zeros_like(scales)
    grad_rotations = torch.zeros_like(rotations)
    n = scales.shape[0]
    if n > 0:
        out = scales.new_empty(n, 6)
        ms = _scalar(scales.dtype, min_scale)
        _warp.launch(
            _warp.concrete_kernel(C.inverse_covariance_kernel, scales.dtype),
            n,
            [scales, rotations, ms, out],
            like=scales,
            adjoint=True,
            adj_inputs=[grad_scales, grad_rotations, _scalar(scales.dtype, 0.0), grad],
        )
    return grad_scales, grad_rotations


@_inverse_covariance_backward.register_fake
def _(grad, scales, rotations, min_scale):
    return torch.empty_like(scales), torch.empty_like(rotations)


def _inverse_covariance_setup(ctx, inputs, output):
    scales, rotations, min_scale = inputs
    ctx.save_for_backward(scales, rotations)
    ctx.min_scale = min_scale


def _inverse_covariance_grad(ctx, grad):
    scales, rotations = ctx.saved_tensors
    gs, gr = _inverse_covariance_backward(grad, scales, rotations, ctx.min_scale)
    return gs, gr, None  # min_scale


_inverse_covariance.register_autograd(_inverse_covariance_grad, setup_context=_inverse_covariance_setup)


# ----------------------------------------------------------------------------------------------------
# |A|^1/2 of an inverse covariance (the probabilistic mode's normaliser)


@registered_op("stgs::sqrt_det")
def _sqrt_det(inv_cov: torch.Tensor) -> torch.Tensor:
    """``[N, 6]`` entries -> ``[N]`` ``sqrt(max(det A, tiny))``, tiny the dtype's smallest normal number."""
    n = inv_cov.shape[0]
    out = _empty(inv_cov, n)
    if n > 0:
        dt = inv_cov.dtype
        _warp.launch(_warp.concrete_kernel(C.sqrt_det_kernel, dt), n,
                     [inv_cov, _scalar(dt, torch.finfo(dt).tiny), out], like=inv_cov)
    return out


@_sqrt_det.register_fake
def _(inv_cov):
    return inv_cov.new_empty(inv_cov.shape[0])


@registered_op("stgs::sqrt_det_backward")
def _sqrt_det_backward(grad: torch.Tensor, inv_cov: torch.Tensor) -> torch.Tensor:
    n = inv_cov.shape[0]
    out = _empty(inv_cov, *inv_cov.shape)
    if n > 0:
        dt = inv_cov.dtype
        _warp.launch(_warp.concrete_kernel(C.sqrt_det_backward_kernel, dt), n,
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
        _warp.launch(_warp.concrete_kernel(W.finite_rows_kernel, rows[0].dtype), n, [*slots, valid], like=rows[0])
    return valid


@_finite_rows.register_fake
def _(rows):
    return rows[0].new_empty(rows[0].shape[0], dtype=torch.bool)


MAX_MORE_ROWS = 3  # tensors gaussian_weights also checks for finiteness


@registered_op("stgs::gaussian_weights")
def _gaussian_weights(opacities: torch.Tensor, features: torch.Tensor, norm: torch.Tensor, flags: torch.Tensor,
                      more: list[torch.Tensor], probabilistic: bool,
                      opacity_in_geometry: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``weights [N, P]``, ``geo [N]`` and ``valid [N]`` bool of ``weight_kernels.gaussian_weights_kernel`` from
    ``opacities [N]``, ``features [N, C]``, ``norm [N]`` (probabilistic; else empty), ``flags [N]`` bool (or empty:
    none) and up to 3 tensors ``more`` (``[N, w]``, read for their finiteness only), every element stored. The
    weights' first C channels (C + 2 probabilistic) are followed by zeros up to ``P = weight_width(C or C + 2)``, the
    whole blocks the gathering kernel reads. Differentiable with respect to opacities, features and norm."""
    if len(more) > MAX_MORE_ROWS:
        raise ValueError(f"gaussian_weights checks at most {MAX_MORE_ROWS} more tensors, got {len(more)}")
    n, channels = features.shape
    weights = _empty(features, n, weight_width(channels + (2 if probabilistic else 0)))
    geo = _empty(features, n)
    valid = _empty_index(features, torch.bool, n)
    if n > 0:
        slots = list(more) + [features.new_empty(n, 0)] * (MAX_MORE_ROWS - len(more))
        _warp.launch(_warp.concrete_kernel(W.gaussian_weights_kernel, features.dtype), n,
                     [opacities, features, norm, flags, *slots, int(probabilistic), int(opacity_in_geometry),
                      weights, geo, valid], like=features)
    return weights, geo, valid


@_gaussian_weights.register_fake
def _(opacities, features, norm, flags, more, probabilistic, opacity_in_geometry):
    n, channels = features.shape
    return (features.new_empty(n, weight_width(channels + (2 if probabilistic else 0))), features.new_empty(n),
            features.new_empty(n, dtype=torch.bool))


@registered_op("stgs::gaussian_weights_backward")
def _gaussian_weights_backward(grad_weights: torch.Tensor, grad_geo: torch.Tensor, opacities: torch.Tensor,
                               features: torch.Tensor, norm: torch.Tensor, valid: torch.Tensor, probabilistic: bool,
                               opacity_in_geometry: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    n = features.shape[0]
    grad_opacities = _empty(opacities, n)
    grad_features = _empty(features, *features.shape)
    grad_norm = _empty(norm, norm.shape[0]) if probabilistic else torch.zeros_like(norm)
    if n > 0:
        _warp.launch(_warp.concrete_kernel(W.gaussian_weights_backward_kernel, features.dtype), n,
                     [opacities, features, norm, valid, int(probabilistic), int(opacity_in_geometry),
                      _dense(grad_weights), _dense(grad_geo), grad_opacities, grad_features, grad_norm],
                     like=features)
    return grad_opacities, grad_features, grad_norm


@_gaussian_weights_backward.register_fake
def _(grad_weights, grad_geo, opacities, features, norm, valid, probabilistic, opacity_in_geometry):
    return torch.empty_like(opacities), torch.empty_like(features), torch.empty_like(norm)


def _gaussian_weights_setup(ctx, inputs, output):
    opacities, features, norm, flags, more, probabilistic, opacity_in_geometry = inputs
    ctx.save_for_backward(opacities, features, norm, output[2])
    ctx.modes = (probabilistic, opacity_in_geometry)
    ctx.num_more = len(more)


def _gaussian_weights_grad(ctx, grad_weights, grad_geo, grad_valid):
    opacities, features, norm, valid = ctx.saved_tensors
    probabilistic, opacity_in_geometry = ctx.modes
    if grad_weights is None:
        grad_weights = features.new_zeros(features.shape[0],
                                          weight_width(features.shape[1] + (2 if probabilistic else 0)))
    if grad_geo is None:
        grad_geo = opacities.new_zeros(opacities.shape)
    go, gf, gn = _gaussian_weights_backward(grad_weights, grad_geo, opacities, features, norm, valid, probabilistic,
                                            opacity_in_geometry)
    return go, gf, gn, None, [None] * ctx.num_more, None, None  # flags, more, probabilistic, opacity_in_geometry


_gaussian_weights.register_autograd(_gaussian_weights_grad, setup_context=_gaussian_weights_setup)


# ----------------------------------------------------------------------------------------------------
# support boxes


@registered_op("stgs::splat_support")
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
    n = means.shape[0]
    box = _empty_index(means, torch.int32, n, 6)
    chunks = _empty_index(means, torch.int64, n)
    if n > 0:
        dt = means.dtype
        _warp.launch(
            _warp.concrete_kernel(S.support_kernel, means.dtype),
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
    return box, torch.cumsum(chunks, 0)


@_splat_support.register_fake
def _(means, inv_cov, cube_radius, valid, support, sigma, min_cube_voxels, origin, voxel, shape, chunk_size):
    n = means.shape[0]
    return (
        means.new_empty(n, 6, dtype=torch.int32),
        means.new_empty(n, dtype=torch.int64),
    )


# ----------------------------------------------------------------------------------------------------
# scatter and its gradient


def _channel_groups(t: torch.Tensor, channels: int) -> int:
    """Threads per chunk of the scatter: one per channel on the GPU (up to 32: neighbouring threads write
    neighbouring channels), one for all channels on the serial CPU."""
    return 1 if t.device.type == "cpu" else max(1, min(channels, 32))


def _fuses_feature_grad(t: torch.Tensor) -> bool:
    """Whether the geometry backward kernel, where the wide kernel does not run, also adds the feature gradient per
    voxel (the CPU) or leaves it to ``splat_backward_feature_kernel``'s thread per (chunk, channel) (the GPU)."""
    return t.device.type == "cpu"


def _wide_backward(feats: torch.Tensor) -> bool:
    """Whether the backward runs as one pass, ``backward_kernels.py`` summing the feature gradient of up to 24
    channels in registers beside the geometry's, on either device: one walk over the boxes, where CUDA's
    default otherwise takes two (a second pass with a thread per chunk and channel) and the CPU's adds the feature
    gradient per voxel (:func:`_fuses_feature_grad`); more channels take those paths."""
    return True


@registered_op("stgs::splat_forward")
def _splat_forward(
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
    chunk_size: int,
    with_log: bool,
    tile: int,
    max_tiles: int,
    channels: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``lin [batch, X*Y*Z, channels]`` and ``log_t [batch, X*Y*Z]`` from the weights ``feats [N, P]`` (their first
    ``channels`` channels; :func:`weight_width`). ``tile`` 0: every Gaussian scattered with atomics
    (``scatter_kernels.splat_forward_kernel``); ``tile`` > 0: gathered per voxel from tiles of ``tile`` voxels per axis,
    Gaussians meeting more than ``max_tiles`` tiles scattered on top (``gather_kernels.py``)."""
    n = feats.shape[0]
    num_voxels = shape[0] * shape[1] * shape[2]
    if n == 0:
        return feats.new_zeros(batch, num_voxels, channels), feats.new_zeros(batch, num_voxels)
    grid = _grid_arg(origin, voxel, shape, feats.dtype)
    scatter_end = chunk_end
    if tile > 0:
        lin, log_t, scatter_end = _gather(means, inv_cov, feats, geo_opacity, box, chunk_end, batch, grid, shape,
                                          with_log, tile, max_tiles, channels)
    else:
        lin = feats.new_zeros(batch, num_voxels, channels)
        log_t = feats.new_zeros(batch, num_voxels)
    groups = _channel_groups(feats, channels)
    threads = _scatter_threads(feats, scatter_end, chunk_size, batch * num_voxels)
    _warp.launch(
        _warp.concrete_kernel(K.splat_forward_kernel, means.dtype),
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
    return lin, log_t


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


def num_tiles(shape: Sequence[int], tile: int, batch: int) -> int:
    """Tiles of ``tile`` voxels per axis covering ``batch`` grids of ``shape`` (``gather_kernels.tiles_per_axis``)."""
    return batch * (-(-int(shape[0]) // tile)) * (-(-int(shape[1]) // tile)) * (-(-int(shape[2]) // tile))


def gather_blocks(channels: int) -> int:
    """Channel blocks the gathering kernel runs per voxel (``gather_kernels.gather_block`` channels each)."""
    return -(-int(channels) // G.gather_block(channels))


def weight_width(channels: int) -> int:
    """Channels of the weights tensor for ``channels`` weight channels: whole blocks of the gathering kernel."""
    return gather_blocks(channels) * G.gather_block(channels)


def _gather(means, inv_cov, feats, geo_opacity, box, chunk_end, batch, grid, shape, with_log, tile, max_tiles,
            channels):
    """The gathering forward (``gather_kernels.py``): bins, lists, sums; returns ``lin`` (``channels`` channels),
    ``log_t`` (every element stored) and the chunk prefix sum of the Gaussians left to the scatter."""
    n = feats.shape[0]
    n_tiles = num_tiles(shape, tile, batch)
    dev = feats.device
    counters = torch.zeros(2, n_tiles, dtype=torch.int32, device=dev)
    tile_count, cursor = counters[0], counters[1]
    large_chunks = torch.empty(n, dtype=torch.int64, device=dev)
    lists = torch.empty(n * max_tiles, dtype=torch.int32, device=dev)
    bins = _warp.concrete_kernel(G.tile_bins_kernel, means.dtype)
    binning = [box, chunk_end, n // batch, grid, int(tile), int(max_tiles)]
    _warp.launch(bins, n, [*binning, 0, tile_count, tile_count, cursor, large_chunks, lists], like=feats)
    tile_end = torch.cumsum(tile_count, 0, dtype=torch.int32)
    _warp.launch(bins, n, [*binning, 1, tile_count, tile_end, cursor, large_chunks, lists], like=feats)
    num_voxels = shape[0] * shape[1] * shape[2]
    lin = _empty(feats, batch, num_voxels, channels)
    log_t = _empty(feats, batch, num_voxels)
    _warp.launch(
        _warp.concrete_kernel(G.SUMMING_KERNELS[G.gather_block(channels)], means.dtype),
        n_tiles * tile ** 3 * gather_blocks(channels),
        [means, inv_cov, feats, geo_opacity, box, lists, tile_count, tile_end, grid, int(tile), int(with_log), 0,
         lin, log_t],
        like=feats,
        split="first",  # every output element stored by one thread: on the CPU, ranges of voxels on every core
    )
    return lin, log_t, torch.cumsum(large_chunks, 0)


@_splat_forward.register_fake
def _(means, inv_cov, feats, geo_opacity, box, chunk_end, batch, origin, voxel, shape, chunk_size, with_log, tile,
      max_tiles, channels):
    num_voxels = shape[0] * shape[1] * shape[2]
    return feats.new_empty(batch, num_voxels, channels), feats.new_empty(batch, num_voxels)


# ----------------------------------------------------------------------------------------------------
# the probabilistic mode's outputs from its sums


def _finish_channels(t: torch.Tensor, channels: int) -> int:
    """Channels per thread of ``probabilistic_finish_kernel``: one on the GPU (its threads then read and write
    a voxel's row side by side), all on the CPU (a thread per voxel, no index arithmetic per channel)."""
    return channels if t.device.type == "cpu" else 1


@registered_op("stgs::probabilistic_finish")
def _probabilistic_finish(lin: torch.Tensor, log_t: torch.Tensor, eps: float,
                          fallback: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``lin [V, C + 2]`` (per voxel ``sum p c``, ``sum p``, ``sum g``), ``log_t [V]`` -> ``occupancy [V]``,
    ``semantics [V, C]`` (``finish_kernels.probabilistic_finish_kernel``; ``fallback [C]`` where ``sum p <= eps``, or
    empty for ``1 / C``), every element stored. No gradient flows to ``fallback``."""
    v, channels = lin.shape[0], lin.shape[1] - 2
    occupancy = _empty(lin, v)
    semantics = _empty(lin, v, channels)
    if v > 0:
        dt = lin.dtype
        per_thread = _finish_channels(lin, channels)
        _warp.launch(_warp.concrete_kernel(F.probabilistic_finish_kernel, dt), v * -(-channels // per_thread),
                     [lin, log_t, _scalar(dt, eps), fallback, per_thread, 0, occupancy, semantics], like=lin,
                     split="first")  # each voxel's elements stored by its threads: on the CPU, on every core
    return occupancy, semantics


@_probabilistic_finish.register_fake
def _(lin, log_t, eps, fallback):
    return lin.new_empty(lin.shape[0]), lin.new_empty(lin.shape[0], lin.shape[1] - 2)


@registered_op("stgs::probabilistic_finish_backward")
def _probabilistic_finish_backward(grad_occupancy: torch.Tensor, grad_semantics: torch.Tensor, lin: torch.Tensor,
                                   log_t: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor]:
    grad_lin = _empty(lin, *lin.shape)
    grad_log_t = _empty(log_t, log_t.shape[0])
    if lin.shape[0] > 0:
        dt = lin.dtype
        _warp.launch(_warp.concrete_kernel(F.probabilistic_finish_backward_kernel, dt), lin.shape[0],
                     [lin, log_t, _scalar(dt, eps), _dense(grad_occupancy), _warp.dense_rows(grad_semantics), 0,
                      grad_lin, grad_log_t], like=lin, split="first")
    return grad_lin, grad_log_t


@_probabilistic_finish_backward.register_fake
def _(grad_occupancy, grad_semantics, lin, log_t, eps):
    return torch.empty_like(lin), torch.empty_like(log_t)


def _probabilistic_finish_setup(ctx, inputs, output):
    lin, log_t, eps, fallback = inputs
    ctx.save_for_backward(lin, log_t)
    ctx.eps = eps


def _probabilistic_finish_grad(ctx, grad_occupancy, grad_semantics):
    lin, log_t = ctx.saved_tensors
    if grad_occupancy is None:
        grad_occupancy = log_t.new_zeros(log_t.shape)
    if grad_semantics is None:
        grad_semantics = lin.new_zeros(lin.shape[0], lin.shape[1] - 2)
    grad_lin, grad_log_t = _probabilistic_finish_backward(grad_occupancy, grad_semantics, lin, log_t, ctx.eps)
    return grad_lin, grad_log_t, None, None  # eps, fallback


_probabilistic_finish.register_autograd(_probabilistic_finish_grad, setup_context=_probabilistic_finish_setup)


@registered_op("stgs::splat_backward")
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
    chunk_size: int,
    with_log: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients of means, inverse covariances, weights ``feats [N, P]`` (zero past ``grad_lin``'s C channels) and
    geometry opacities from ``grad_lin [batch, X*Y*Z, C]`` and ``grad_log [batch, X*Y*Z]``."""
    n = means.shape[0]
    channels = grad_lin.shape[-1]
    grad_means = torch.zeros_like(means)
    grad_inv_cov = torch.zeros_like(inv_cov)
    grad_feats = torch.zeros_like(feats)
    grad_geo = torch.zeros_like(geo_opacity)
    if n == 0:
        return grad_means, grad_inv_cov, grad_feats, grad_geo
    grad_log = _dense(grad_log)
    grid = _grid_arg(origin, voxel, shape, feats.dtype)
    threads = _warp.grid_stride_threads(feats, split=True)
    # on the CPU the threads run at once (one per core), and chunks of one Gaussian meet in different threads
    summed = ("grad_means", "grad_inv_cov", "grad_feats", "grad_geo_opacity")
    walk = [box, chunk_end]
    scalars = [n // batch, grid, int(chunk_size), int(with_log)]
    outputs = [grad_means, grad_inv_cov, grad_feats, grad_geo]
    width = feats.shape[1]  # the weights' channels, padded to whole blocks
    if width in R.ROW_KERNELS and _wide_backward(feats):
        # the output gradient's rows padded with zeros to the kernel's vector width, as the weights are, and read as
        # 4-vectors, so contiguous (a [B, C, X, Y, Z]-laid-out or broadcast gradient is neither): padding makes a
        # contiguous copy, and with no padding to add, contiguous() copies only such a gradient
        padded = (torch.nn.functional.pad(grad_lin, (0, width - channels)) if width > channels
                  else grad_lin.contiguous())
        _warp.launch(
            _warp.concrete_kernel(R.ROW_KERNELS[width], means.dtype), threads,
            [means, inv_cov, feats, geo_opacity, *walk, padded, grad_log, *scalars, channels, threads, 0, *outputs],
            like=feats, split="first", summed=summed,
        )
        return grad_means, grad_inv_cov, grad_feats, grad_geo
    # read by two kernels: compact a broadcast or channel-strided gradient once here rather than in each launch
    grad_lin = _warp.dense_rows(grad_lin)
    fused = _fuses_feature_grad(feats)
    _warp.launch(
        _warp.concrete_kernel(K.splat_backward_geometry_kernel, means.dtype), threads,
        [means, inv_cov, feats, geo_opacity, *walk, grad_lin, grad_log, *scalars, int(fused), threads, 0, *outputs],
        like=feats, split="first", summed=summed,
    )
    if not fused:
        _warp.launch(
            _warp.concrete_kernel(K.splat_backward_feature_kernel, means.dtype),
            threads,
            [means, inv_cov, *walk, grad_lin, n // batch, grid, int(chunk_size), threads, 0, grad_feats],
            like=feats,
            split="first",
            summed=summed[2:3],
        )
    return grad_means, grad_inv_cov, grad_feats, grad_geo


@_splat_backward.register_fake
def _(grad_lin, grad_log, means, inv_cov, feats, geo_opacity, box, chunk_end, batch, origin, voxel, shape,
      chunk_size, with_log):
    return torch.empty_like(means), torch.empty_like(inv_cov), torch.empty_like(feats), torch.empty_like(geo_opacity)


def _splat_forward_setup(ctx, inputs, output):
    means, inv_cov, feats, geo_opacity, box, chunk_end, batch, origin, voxel, shape, chunk_size, with_log = inputs[:12]
    ctx.save_for_backward(means, inv_cov, feats, geo_opacity, box, chunk_end)
    ctx.args = (batch, origin, voxel, shape, chunk_size, with_log)
    ctx.channels = inputs[-1]


def _splat_forward_grad(ctx, grad_lin, grad_log):
    means, inv_cov, feats, geo_opacity, box, chunk_end = ctx.saved_tensors
    batch, origin, voxel, shape, chunk_size, with_log = ctx.args
    num_voxels = shape[0] * shape[1] * shape[2]
    if grad_lin is None:
        grad_lin = feats.new_zeros(batch, num_voxels, ctx.channels)
    if grad_log is None or not with_log:
        grad_log = feats.new_zeros(batch, num_voxels)
    gm, ga, gf, go = _splat_backward(
        grad_lin, grad_log, means, inv_cov, feats, geo_opacity, box, chunk_end, batch, origin, voxel, shape,
        chunk_size, with_log,
    )
    return (gm, ga, gf, go, None,  # box
            None,  # chunk_end
            None,  # batch
            None,  # origin
            None,  # voxel
            None,  # shape
            None,  # chunk_size
            None,  # with_log
            None,  # tile
            None,  # max_tiles
            None)  # channels


_splat_forward.register_autograd(_splat_forward_grad, setup_context=_splat_forward_setup)

"""The registered torch custom ops of the deformable sampling (``stgs::sample_forward``,
``stgs::sample_backward``, ``stgs::project_points``, ``stgs::project_points_backward``, and the query rows' sort
keys ``stgs::query_keys``) with their fake tensors and autograd: each sizes its outputs and launches the Warp
kernels (the forward in ``kernels.py``, the projection in ``projection_kernels.py``, the backward in
``backward_kernels.py`` or ``vector_backward_kernels.py``, the gathered feature gradient in
``feature_grad_kernels.py``, the keys in ``order_kernels.py``).
Inputs arrive checked, flattened and in the compute dtype from the public functions (``op.py``).
"""

from __future__ import annotations

from typing import Sequence

import torch

from .. import _warp
from .._dispatch import registered_op
from ..constants import LOCATE_GIVEN
from . import (
    backward_kernels,
    feature_grad_kernels,
    kernels,
    order_kernels,
    projection_kernels,
    vector_backward_kernels,
)
from .plan import SamplePlan

_dense = _warp.dense
_scalar = _warp.scalar


def _vector_channels(t: torch.Tensor, channels: int, group_size: int) -> bool:
    """Whether ``t`` may be read as 4-vectors of neighbouring channels: float32 / float64 with contiguous
    channels, C and the groups' sizes multiples of 4. The rows need not be 16-byte aligned (a view sliced out of
    a wider tensor): Warp 1.20's CUDA array loads check each address and read a misaligned 4-vector as 4 scalars
    (1.19 reads every 4-vector so), so alignment only decides the speed."""
    return (t.dtype in (torch.float32, torch.float64) and channels % 4 == 0 and group_size % 4 == 0
            and t.stride(-1) == 1)


def _half_vector_channels(t: torch.Tensor, channels: int, group_size: int) -> bool:
    """Whether half ``t`` may be read as 8-vectors of neighbouring channels (16 bytes, one load where aligned):
    float16 / bfloat16 with contiguous channels, C and the groups' sizes multiples of 8."""
    return (t.dtype in _warp.HALF_DTYPES and channels % 8 == 0 and group_size % 8 == 0 and t.stride(-1) == 1)


def _channel_layout(t: torch.Tensor, channels: int, group_size: int, plan: SamplePlan) -> tuple:
    """(forward kernel, channels per thread, threads per query row).

    ``plan.block_forward`` (the serial CPU's): ``sample_forward_block_kernel``, all channels in one thread, so
    that projection and taps are computed once per sample. Otherwise ``sample_forward_vector_kernel`` where
    ``plan.vector_forward`` and :func:`_vector_channels` allow (a thread per 4 neighbouring channels, one 16-byte
    load per tap; ``sample_forward_half_vector_kernel``, 8 channels a thread, for half features where
    :func:`_half_vector_channels` allows), else ``sample_forward_kernel``, 4 channels a thread, strided by
    ceil(C / 4); all sum in registers, and each projection serves 4 (8) channels."""
    if plan.block_forward:
        return kernels.sample_forward_block_kernel, channels, 1
    if plan.vector_forward and _half_vector_channels(t, channels, group_size):
        return kernels.sample_forward_half_vector_kernel, 8, channels // 8
    if plan.vector_forward and _vector_channels(t, channels, group_size):
        return kernels.sample_forward_vector_kernel, 4, channels // 4
    return kernels.sample_forward_kernel, 4, (channels + 3) // 4


BACKWARD_LANES = backward_kernels.LAUNCH_BLOCK_DIM
VECTOR_BACKWARD_LANES = 32  # threads of a point in the vector backward on CUDA: a warp (vector_backward_kernels)


def _backward_kernel(plan: SamplePlan, scatter: bool, group_size: int):
    """The backward kernel: with the feature-gradient scatter, or (the feature gradient gathered, or not
    needed) the geometry alone, a lane per channel of each group where ``plan.lane_channels`` says so and the
    groups fit a block's lanes; the untiled one-lane kernels with ``plan.serial_backward``."""
    if plan.serial_backward:
        if scatter:
            return backward_kernels.sample_backward_serial_kernel
        return backward_kernels.sample_geometry_backward_serial_kernel
    if scatter:
        return backward_kernels.sample_backward_kernel
    if plan.lane_channels and group_size <= BACKWARD_LANES:
        return backward_kernels.sample_geometry_lane_backward_kernel
    return backward_kernels.sample_geometry_backward_kernel


def _vector_backward(plan: SamplePlan, feats: torch.Tensor, channels: int, group_size: int, scatter: bool,
                     threads: int):
    """The kernel of ``plan.vector_backward`` for these features, or None where it does not apply: C and the
    groups' sizes multiples of the vector (4 channels, 8 of half features), a group's vectors a power of two
    or at least 32 (the lanes of a group must be an aligned segment of a warp, or the whole warp), and the
    ``threads`` of its launch (a warp per query row on CUDA) within int32."""
    if not plan.vector_backward or threads >= 2 ** 31:
        return None
    half = _half_vector_channels(feats, channels, group_size)
    if not half and not _vector_channels(feats, channels, group_size):
        return None
    runs = group_size // (8 if half else 4)
    if runs < 32 and runs & (runs - 1):
        return None
    k = vector_backward_kernels
    if half:
        return k.sample_half_vector_backward_kernel if scatter else k.sample_half_vector_geometry_backward_kernel
    return k.sample_vector_backward_kernel if scatter else k.sample_vector_geometry_backward_kernel


def _point_slices(plan: SamplePlan, points_per_query: int, rows: int, threads_per_slice: int) -> int:
    """Threads (forward) and blocks (backward) per query row: ``plan.point_slices`` at most (0: one per point;
    the forward then adds the points' sums atomically), and one wherever the thread count would leave int32."""
    if plan.point_slices == 1 or rows * points_per_query * threads_per_slice >= 2 ** 31:
        return 1
    return max(1, min(int(points_per_query), plan.point_slices or int(points_per_query)))


def _gathered_feature_grad(grad_out, feats, shapes, start, mode, points, cams, locs, weights, num_queries: int,
                           points_per_query: int, num_cams: int, num_groups: int, image_size, depth_eps: float,
                           plan: SamplePlan):
    """dL/dfeats ``[B * N, S, C]`` with one integer atomic per tap instead of one float atomic per tap and
    channel (see ``feature_grad_kernels``): taps counted per pixel, sorted into per-pixel runs, summed in
    chunks of the sorted taps. No sync; the run buffers are sized for every tap of every sample (12 bytes each
    with float32: the number of visible ones is only known on the device)."""
    n_img, n_pix, C = feats.shape
    n_samples = weights.shape[0]
    n_levels = shapes.shape[0]
    n_taps = 4 * n_samples * n_levels
    if n_img * n_pix >= 2 ** 31 - 1 or n_taps >= 2 ** 31:
        raise ValueError("the gathered feature gradient needs fewer than 2^31 pixels and taps")
    dt = weights.dtype  # the gradient is summed in the compute type (feats may be stored in half precision)
    dev = feats.device
    geometry = [shapes, start, int(mode), points, cams, locs, int(num_queries), int(points_per_query),
                int(num_cams), int(n_pix), _scalar(dt, 1.0 / image_size[1]), _scalar(dt, 1.0 / image_size[0]),
                _scalar(dt, depth_eps)]
    kernel = _warp.concrete_kernel(feature_grad_kernels.tap_runs_kernel, dt)
    counts = torch.zeros(n_img * n_pix, dtype=torch.int32, device=dev)
    none = torch.empty(0, dtype=torch.int32, device=dev)
    _warp.launch(kernel, n_samples * n_levels, [*geometry, 0, counts, none, none, weights.new_empty(0)], like=feats)
    runs = torch.zeros(n_img * n_pix + 1, dtype=torch.int32, device=dev)
    torch.cumsum(counts, 0, out=runs[1:])
    cursor = runs[:-1].clone()
    entry_id = torch.empty(n_taps, dtype=torch.int32, device=dev)
    entry_pixel = torch.empty(n_taps, dtype=torch.int32, device=dev)
    entry_weight = weights.new_empty(n_taps)
    _warp.launch(kernel, n_samples * n_levels, [*geometry, 1, cursor, entry_id, entry_pixel, entry_weight],
                 like=feats)
    # zeroed: pixels no tap touches keep 0, runs spanning chunks are added into; contiguous, as the kernels
    # write a pixel's channels side by side
    grad_feats = torch.zeros(feats.shape, dtype=dt, device=dev)
    chunk = plan.gather_chunk
    if plan.vector_feature_grad and _vector_channels(grad_out, C, C // max(1, num_groups)):
        kernel, per_chunk = feature_grad_kernels.feature_grad_gather_vector_kernel, C // 4
    else:
        kernel, per_chunk = feature_grad_kernels.feature_grad_gather_kernel, (C + 3) // 4
    _warp.launch(_warp.concrete_kernel(kernel, dt), -(-n_taps // chunk) * per_chunk,
                 [runs, entry_id, entry_pixel, entry_weight, weights, grad_out, int(points_per_query * num_cams),
                  int(n_levels), int(num_groups), chunk, grad_feats], like=feats)
    return grad_feats


def _geometry_grads(points, locs, weights, need: bool, mode: int):
    """Output buffers of the point, location and weight gradients (empty 2D where not computed; the point
    gradient only with projected points, the location gradient only with given ones)."""
    def buf(t, used):
        # separate tensors: a custom op's outputs must not alias each other
        return torch.empty_like(t) if need and used else t.new_empty(0, t.shape[1])
    return buf(points, mode != LOCATE_GIVEN), buf(locs, mode == LOCATE_GIVEN), buf(weights, True)


# ----------------------------------------------------------------------------------------------------
# sampling


@registered_op("stgs::sample_forward")
def _sample_forward(
    feats: torch.Tensor,
    shapes: torch.Tensor,
    start: torch.Tensor,
    mode: int,
    points: torch.Tensor,
    cams: torch.Tensor,
    locs: torch.Tensor,
    weights: torch.Tensor,
    order: torch.Tensor,
    num_queries: int,
    points_per_query: int,
    num_cams: int,
    num_groups: int,
    image_size: Sequence[float],
    depth_eps: float,
    plan: Sequence[int],
) -> torch.Tensor:
    """feats [B*N, S, C], shapes [L, 2] int32, start [L] int32, points [R, 3], cams [B*N, 16], locs [R*N, 2],
    weights [R*N, L*G], order [B*Q] int32 (a permutation of the rows, or empty) -> out [B*Q, C]
    (B*Q = R / points_per_query); ``plan``: the :class:`~.plan.SamplePlan` as its ``args()``."""
    plan = SamplePlan.from_args(plan)
    C = feats.shape[-1]
    rows = weights.shape[0] // max(1, num_cams * points_per_query)
    dt = weights.dtype  # the compute type; feats may be stored in float16 / bfloat16
    kernel, cpt, per_row = _channel_layout(feats, C, C // max(1, num_groups), plan)
    gpu_layout = kernel is not kernels.sample_forward_block_kernel
    slices = _point_slices(plan, points_per_query, rows, per_row) if gpu_layout else 1
    # with several slices per row the kernel adds into out; otherwise it stores every element
    out = feats.new_zeros(rows, C, dtype=dt) if slices > 1 else feats.new_empty(rows, C, dtype=dt)
    if rows > 0:
        _warp.launch(
            _warp.concrete_kernel(kernel, dt, feats.dtype),
            rows * slices * per_row,
            [feats, shapes, start, int(mode), points, cams, locs, weights, order,
             int(num_queries), int(points_per_query), slices, int(num_cams), int(num_groups), cpt,
             _scalar(dt, 1.0 / image_size[1]), _scalar(dt, 1.0 / image_size[0]), _scalar(dt, depth_eps), 0, out],
            like=feats,
            # on the CPU ranges of rows run on every core; a thread owns its outputs unless a row's points are
            # sliced over threads (the GPU's layouts), whose sums are added
            split="first",
            summed=("out",) if slices > 1 else (),
        )
    return out


@_sample_forward.register_fake
def _(feats, shapes, start, mode, points, cams, locs, weights, order, num_queries, points_per_query, num_cams,
      num_groups, image_size, depth_eps, plan):
    rows = weights.shape[0] // max(1, num_cams * points_per_query)
    return feats.new_empty(rows, feats.shape[-1], dtype=weights.dtype)


@registered_op("stgs::sample_backward")
def _sample_backward(
    grad_out: torch.Tensor,
    feats: torch.Tensor,
    shapes: torch.Tensor,
    start: torch.Tensor,
    mode: int,
    points: torch.Tensor,
    cams: torch.Tensor,
    locs: torch.Tensor,
    weights: torch.Tensor,
    order: torch.Tensor,
    num_queries: int,
    points_per_query: int,
    num_cams: int,
    num_groups: int,
    image_size: Sequence[float],
    depth_eps: float,
    plan: Sequence[int],
    need_feats: bool,
    need_geometry: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients of (feats, points, locs, weights) of ``stgs::sample_forward``. Only what is asked for is
    computed: without ``need_feats`` the feature gradient is an empty tensor (no scatter, no feature-sized
    buffer: the model's history frames come from the backbone without gradient); without ``need_geometry``
    the point, location and weight gradients are empty."""
    grad_out = _dense(grad_out)  # compact a broadcast gradient once
    # gradients not asked for are empty arrays of the kernel's ranks; every element of the geometry
    # gradients is written by the kernel, the feature gradient is added to
    dt = weights.dtype  # the compute type; feats may be stored in float16 / bfloat16, their gradient is
    # summed in dt and rounded to feats' dtype at the end
    plan = SamplePlan.from_args(plan)
    scatter = need_feats and not (plan.gather_feature_grad and feats.numel() > 0)
    if need_feats and not scatter:
        grad_feats = _gathered_feature_grad(grad_out, feats, shapes, start, mode, points, cams, locs, weights,
                                            num_queries, points_per_query, num_cams, num_groups, image_size,
                                            depth_eps, plan)
    else:
        # contiguous: the vector backward adds 16-byte runs of 4 channels, which must be aligned
        grad_feats = torch.zeros(feats.shape, dtype=dt, device=feats.device) if scatter else \
            feats.new_empty(0, 0, 0, dtype=dt)
    grad_points, grad_locs, grad_weights = _geometry_grads(points, locs, weights, need_geometry, mode)
    rows, C = grad_out.shape
    if rows > 0 and (scatter or need_geometry):
        # the vector backward (a warp per (row, slice) on CUDA, a thread on the CPU; untiled, split on the CPU),
        # else the tiled kernels (a block per (row, slice); the CPU's serial ones split), or the serial ones
        lanes = 1 if feats.device.type == "cpu" else VECTOR_BACKWARD_LANES  # threads a (row, slice) takes
        kernel = _vector_backward(plan, feats, C, C // max(1, num_groups), scatter, rows * lanes)
        per_slice, block_dim, split = lanes, 0, True
        if kernel is None:
            kernel = _backward_kernel(plan, scatter, C // max(1, num_groups))
            lanes, per_slice, split = 1, BACKWARD_LANES, plan.serial_backward
            block_dim = 0 if plan.serial_backward else BACKWARD_LANES
        slices = _point_slices(plan, points_per_query, rows, per_slice)
        _warp.launch(
            _warp.concrete_kernel(kernel, dt, feats.dtype),
            rows * slices * lanes,
            [feats, shapes, start, int(mode), points, cams, locs, weights, grad_out, order,
             int(num_queries), int(points_per_query), slices, int(num_cams), int(num_groups),
             int(need_geometry), _scalar(dt, 1.0 / image_size[1]), _scalar(dt, 1.0 / image_size[0]),
             _scalar(dt, depth_eps), 0, grad_feats, grad_weights, grad_points, grad_locs],
            like=feats,
            block_dim=block_dim,
            # on the CPU ranges of rows on every core; rows of several ranges scatter into the same pixels
            split="first" if split else None,
            summed=("grad_feats",) if scatter else (),
        )
    elif need_geometry:
        for t in (grad_points, grad_locs, grad_weights):
            t.zero_()
    return grad_feats.to(feats.dtype), grad_points, grad_locs, grad_weights


@_sample_backward.register_fake
def _(grad_out, feats, shapes, start, mode, points, cams, locs, weights, order, num_queries, points_per_query,
      num_cams, num_groups, image_size, depth_eps, plan, need_feats, need_geometry):
    return ((torch.empty_like(feats) if need_feats else feats.new_empty(0, 0, 0)),
            *_geometry_grads(points, locs, weights, need_geometry, mode))


def _sample_setup(ctx, inputs, output):
    feats, shapes, start, mode, points, cams, locs, weights, order, *rest = inputs
    ctx.save_for_backward(feats, shapes, start, points, cams, locs, weights, order)
    ctx.mode = mode
    ctx.rest = rest


def _sample_grad(ctx, grad_out):
    feats, shapes, start, points, cams, locs, weights, order = ctx.saved_tensors
    need = ctx.needs_input_grad
    need_feats, need_geometry = bool(need[0]), bool(need[4] or need[6] or need[7])
    gf, gp, gl, gw = _sample_backward(grad_out, feats, shapes, start, ctx.mode, points, cams, locs, weights, order,
                                      *ctx.rest, need_feats, need_geometry)
    if not need_feats:
        gf = None
    if not need_geometry:
        gp = gl = gw = None
    no_grad_rest = [None] * len(ctx.rest)  # num_queries ... plan
    return (gf, None,  # shapes
            None,  # start
            None,  # mode
            gp, None,  # cams
            gl, gw, None,  # order
            *no_grad_rest)


_sample_forward.register_autograd(_sample_grad, setup_context=_sample_setup)


# ----------------------------------------------------------------------------------------------------
# projection


@registered_op("stgs::project_points")
def _project(points: torch.Tensor, cams: torch.Tensor, num_cams: int, image_size: Sequence[float],
             depth_eps: float) -> tuple[torch.Tensor, torch.Tensor]:
    """points [R, 3], cams [B*N, 16] -> pixels [R, N, 2], visible [R, N] (uint8)."""
    R = points.shape[0]
    pixels = points.new_empty(R, num_cams, 2)
    visible = torch.empty(R, num_cams, dtype=torch.uint8, device=points.device)
    if R > 0:
        dt = points.dtype
        batch = cams.shape[0] // num_cams
        _warp.launch(
            _warp.concrete_kernel(projection_kernels.project_kernel, dt),
            R * num_cams,
            [points, cams, R // batch, int(num_cams), _scalar(dt, 1.0 / image_size[1]),
             _scalar(dt, 1.0 / image_size[0]), _scalar(dt, depth_eps), 0, pixels, visible],
            like=points,
            split="first",  # each (row, camera) stored by its thread: on the CPU, on every core
        )
    return pixels, visible


@_project.register_fake
def _(points, cams, num_cams, image_size, depth_eps):
    R = points.shape[0]
    return points.new_empty(R, num_cams, 2), torch.empty(R, num_cams, dtype=torch.uint8, device=points.device)


@registered_op("stgs::project_points_backward")
def _project_backward(grad_pixels: torch.Tensor, points: torch.Tensor, cams: torch.Tensor, num_cams: int,
                      depth_eps: float) -> torch.Tensor:
    grad_points = torch.zeros_like(points)
    R = points.shape[0]
    if R > 0:
        dt = points.dtype
        batch = cams.shape[0] // num_cams
        _warp.launch(
            _warp.concrete_kernel(projection_kernels.project_backward_kernel, dt),
            R,
            [points, cams, grad_pixels, R // batch, int(num_cams), _scalar(dt, depth_eps), 0,
             grad_points],
            like=points,
            split="first",  # each row's gradient stored by its thread
        )
    return grad_points


@_project_backward.register_fake
def _(grad_pixels, points, cams, num_cams, depth_eps):
    return torch.empty_like(points)


def _project_setup(ctx, inputs, output):
    points, cams, num_cams, image_size, depth_eps = inputs
    ctx.save_for_backward(points, cams)
    ctx.args = (num_cams, depth_eps)


def _project_grad(ctx, grad_pixels, grad_visible):
    points, cams = ctx.saved_tensors
    if grad_pixels is None:
        grad_points = None
    else:
        grad_points = _project_backward(grad_pixels, points, cams, *ctx.args)
    return (grad_points, None,  # cams
            None,  # num_cams
            None,  # image_size
            None)  # depth_eps


_project.register_autograd(_project_grad, setup_context=_project_setup)


# ----------------------------------------------------------------------------------------------------
# the sort keys of the row orders (order_kernels.py)


@registered_op("stgs::query_keys")
def _query_keys(centres: torch.Tensor, lo: torch.Tensor, span: torch.Tensor) -> torch.Tensor:
    """``[R]`` int64 sort keys of query rows from their mean points ``centres [R, 3]`` (finite) and the box
    ``lo, span [B, 3]`` (span > 0) of each batch entry's R / B rows (``order_kernels.query_keys_kernel``)."""
    R = centres.shape[0]
    keys = torch.empty(R, dtype=torch.int64, device=centres.device)
    if R > 0:
        _warp.launch(_warp.concrete_kernel(order_kernels.query_keys_kernel, centres.dtype), R,
                     [centres, lo, span, R // lo.shape[0], keys], like=centres)
    return keys


@_query_keys.register_fake
def _(centres, lo, span):
    return torch.empty(centres.shape[0], dtype=torch.int64, device=centres.device)

"""Torch ops of multi-camera multi-scale deformable sampling (Warp kernels in ``kernels.py``, the backward in
``backward_kernels.py``, the gathered feature gradient in ``feature_grad_kernels.py``).

Public: :func:`project_points` and :func:`sample_multiview`. The custom ops ``stgs::sample_forward`` /
``stgs::sample_backward`` take either 3D points with cameras (projection fused into the kernels) or given
normalised locations (Sparse4D's interface, used by ``stgs_kernels.compat.sparse4d``). Their ``feature_grad``
argument chooses how the backward forms the feature gradient (gathered per pixel on CUDA, scattered on the CPU).
"""

from __future__ import annotations

from typing import Optional, Sequence, Union

import torch

from .. import _warp
from ..constants import DEPTH_EPS, LOCATE_GIVEN, LOCATE_PROJECT
from .._checks import bounded_cache, check_depth_eps, check_float, compute_dtype, empty_sum
from . import backward_kernels as BK
from . import feature_grad_kernels as FK
from . import kernels as K


_dense = _warp.dense
_scalar = _warp.scalar


def _channel_layout(t: torch.Tensor, channels: int) -> tuple[int, int, int]:
    """(layout, channels per thread, threads per query row) of the forward kernel.

    GPU: 4 channels a thread, strided by ceil(C / 4), summed in registers (neighbouring threads read
    neighbouring channels of a tap; each projection serves 4 channels). Serial CPU: all channels in one
    thread, so that projection and taps are computed once per sample."""
    if t.device.type == "cpu":
        return int(K.LAYOUT_BLOCK), channels, 1
    return int(K.LAYOUT_STRIDED), 4, (channels + 3) // 4


BACKWARD_LANES = BK.LAUNCH_BLOCK_DIM

# how the backward forms the feature gradient: "scatter" (one float atomic per sample, level, tap and channel,
# in the backward kernel) or "gather" (taps counting-sorted by pixel with one integer atomic each, then one
# plain store per pixel and channel: feature_grad_kernels.py). Same sums, up to float summation order.
# "auto": gather on CUDA, where float atomics on the same pixels serialise; scatter on the serial CPU, where
# atomics cost nothing and the sort is extra work.
FEATURE_GRADS = ("auto", "scatter", "gather")


def _check_feature_grad(feature_grad) -> str:
    if feature_grad not in FEATURE_GRADS:
        raise ValueError(f"feature_grad must be one of {FEATURE_GRADS}, got {feature_grad!r}")
    return feature_grad


def _gathers_feature_grad(feats: torch.Tensor, feature_grad: str) -> bool:
    if feature_grad == "auto":
        feature_grad = "scatter" if feats.device.type == "cpu" else "gather"
    return feature_grad == "gather" and feats.numel() > 0


def _gathered_feature_grad(grad_out, feats, shapes, start, mode, points, cams, locs, weights, num_queries: int,
                           points_per_query: int, num_cams: int, num_groups: int, image_size, depth_eps: float):
    """dL/dfeats ``[B * N, S, C]`` with one integer atomic per tap instead of one float atomic per tap and
    channel (see ``feature_grad_kernels``): taps counted per pixel, sorted into per-pixel runs, summed per
    pixel. No sync; the run buffers are sized for every tap of every sample (8 bytes each with float32: the
    number of visible ones is only known on the device)."""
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
    kernel = _warp.concrete_kernel(FK.tap_runs_kernel, dt)
    counts = torch.zeros(n_img * n_pix, dtype=torch.int32, device=dev)
    none = torch.empty(0, dtype=torch.int32, device=dev)
    _warp.launch(kernel, n_samples * n_levels, [*geometry, 0, counts, none, weights.new_empty(0)], like=feats)
    runs = torch.zeros(n_img * n_pix + 1, dtype=torch.int32, device=dev)
    torch.cumsum(counts, 0, out=runs[1:])
    cursor = runs[:-1].clone()
    entry_id = torch.empty(n_taps, dtype=torch.int32, device=dev)
    entry_weight = weights.new_empty(n_taps)
    _warp.launch(kernel, n_samples * n_levels, [*geometry, 1, cursor, entry_id, entry_weight], like=feats)
    grad_feats = torch.empty_like(feats, dtype=dt)
    _warp.launch(_warp.concrete_kernel(FK.feature_grad_gather_kernel, dt), n_img * n_pix * C,
                 [runs, entry_id, entry_weight, weights, grad_out, int(points_per_query * num_cams), int(n_levels),
                  int(num_groups), grad_feats], like=feats)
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


@torch.library.custom_op("stgs::sample_forward", mutates_args=())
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
    feature_grad: str,
) -> torch.Tensor:
    """feats [B*N, S, C], shapes [L, 2] int32, start [L] int32, points [R, 3], cams [B*N, 16], locs [R*N, 2],
    weights [R*N, L*G], order [B*Q] int32 (a permutation of the rows, or empty) -> out [B*Q, C]
    (B*Q = R / points_per_query)."""
    C = feats.shape[-1]
    rows = weights.shape[0] // max(1, num_cams * points_per_query)
    dt = weights.dtype  # the compute type; feats may be stored in float16 / bfloat16
    out = feats.new_empty(rows, C, dtype=dt)
    if rows > 0:
        layout, cpt, per_row = _channel_layout(feats, C)
        _warp.launch(
            _warp.concrete_kernel(K.sample_forward_kernel, dt, feats.dtype),
            rows * per_row,
            [feats, shapes, start, int(mode), points, cams, locs, weights, order,
             int(num_queries), int(points_per_query), int(num_cams), int(num_groups), layout, cpt,
             _scalar(dt, 1.0 / image_size[1]), _scalar(dt, 1.0 / image_size[0]), _scalar(dt, depth_eps), out],
            like=feats,
        )
    return out


@_sample_forward.register_fake
def _(feats, shapes, start, mode, points, cams, locs, weights, order, num_queries, points_per_query, num_cams,
      num_groups, image_size, depth_eps, feature_grad):
    rows = weights.shape[0] // max(1, num_cams * points_per_query)
    return feats.new_empty(rows, feats.shape[-1], dtype=weights.dtype)


@torch.library.custom_op("stgs::sample_backward", mutates_args=())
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
    feature_grad: str,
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
    scatter = need_feats and not _gathers_feature_grad(feats, feature_grad)
    if need_feats and not scatter:
        grad_feats = _gathered_feature_grad(grad_out, feats, shapes, start, mode, points, cams, locs, weights,
                                            num_queries, points_per_query, num_cams, num_groups, image_size,
                                            depth_eps)
    else:
        grad_feats = torch.zeros_like(feats, dtype=dt) if scatter else feats.new_empty(0, 0, 0, dtype=dt)
    grad_points, grad_locs, grad_weights = _geometry_grads(points, locs, weights, need_geometry, mode)
    rows, C = grad_out.shape
    if rows > 0 and (scatter or need_geometry):
        # without the scatter, the kernel with the feature gradient compiled out does the geometry
        kernel = BK.sample_backward_kernel if scatter else BK.sample_geometry_backward_kernel
        _warp.launch(
            _warp.concrete_kernel(kernel, dt, feats.dtype),
            rows,
            [feats, shapes, start, int(mode), points, cams, locs, weights, grad_out, order,
             int(num_queries), int(points_per_query), int(num_cams), int(num_groups),
             int(need_geometry), _scalar(dt, 1.0 / image_size[1]), _scalar(dt, 1.0 / image_size[0]),
             _scalar(dt, depth_eps), grad_feats, grad_weights, grad_points, grad_locs],
            like=feats,
            block_dim=BACKWARD_LANES,
        )
    elif need_geometry:
        for t in (grad_points, grad_locs, grad_weights):
            t.zero_()
    return grad_feats.to(feats.dtype), grad_points, grad_locs, grad_weights


@_sample_backward.register_fake
def _(grad_out, feats, shapes, start, mode, points, cams, locs, weights, order, num_queries, points_per_query,
      num_cams, num_groups, image_size, depth_eps, feature_grad, need_feats, need_geometry):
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
    no_grad_rest = [None] * len(ctx.rest)  # num_queries ... feature_grad
    return (gf, None,  # shapes
            None,  # start
            None,  # mode
            gp, None,  # cams
            gl, gw, None,  # order
            *no_grad_rest)


_sample_forward.register_autograd(_sample_grad, setup_context=_sample_setup)


# ----------------------------------------------------------------------------------------------------
# projection


@torch.library.custom_op("stgs::project_points", mutates_args=())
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
            _warp.concrete_kernel(K.project_kernel, dt),
            R * num_cams,
            [points, cams, R // batch, int(num_cams), _scalar(dt, 1.0 / image_size[1]),
             _scalar(dt, 1.0 / image_size[0]), _scalar(dt, depth_eps), pixels, visible],
            like=points,
        )
    return pixels, visible


@_project.register_fake
def _(points, cams, num_cams, image_size, depth_eps):
    R = points.shape[0]
    return points.new_empty(R, num_cams, 2), torch.empty(R, num_cams, dtype=torch.uint8, device=points.device)


@torch.library.custom_op("stgs::project_points_backward", mutates_args=())
def _project_backward(grad_pixels: torch.Tensor, points: torch.Tensor, cams: torch.Tensor, num_cams: int,
                      depth_eps: float) -> torch.Tensor:
    grad_points = torch.zeros_like(points)
    R = points.shape[0]
    if R > 0:
        dt = points.dtype
        batch = cams.shape[0] // num_cams
        _warp.launch(
            _warp.concrete_kernel(K.project_backward_kernel, dt),
            R,
            [points, cams, grad_pixels, R // batch, int(num_cams), _scalar(dt, depth_eps),
             grad_points],
            like=points,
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
# the order in which the kernels take the query rows

# below this many query rows the kernels take them as they come (sorting would cost more than it saves)
ORDER_MIN_ROWS = 1024


def _spread_bits(x: torch.Tensor) -> torch.Tensor:
    """The 10 low bits of ``x`` (int64) spread to every third bit (bit k -> bit 3k), for a 3D Z-order key."""
    x = x & 0x3FF
    x = (x | (x << 16)) & 0x30000FF
    x = (x | (x << 8)) & 0x300F00F
    x = (x | (x << 4)) & 0x30C30C3
    return (x | (x << 2)) & 0x9249249


def query_order(points: torch.Tensor) -> torch.Tensor:
    """``points [B, Q, P, 3]`` -> int32 ``[B * Q]``: the query rows sorted by batch, then along a 3D Z-order
    curve of the queries' mean points (1,024 cells a side over the batch's bounding box); empty below
    :data:`ORDER_MIN_ROWS` rows. The kernels take rows in this order, so that the rows one block and its
    neighbours walk lie close together and read neighbouring pixels: queries come in random order (the
    model's Gaussians do), and without it almost every tap misses the caches. It changes which thread
    computes a row, not the result (up to float summation order in the feature gradient). No sync."""
    B, Q, P, _ = points.shape
    if B * Q < ORDER_MIN_ROWS or P == 0:
        return torch.empty(0, dtype=torch.int32, device=points.device)
    dev = points.device
    c = torch.nan_to_num(points.detach().mean(2), nan=0.0, posinf=0.0, neginf=0.0)  # [B, Q, 3]
    lo = c.amin(1, keepdim=True)
    span = (c.amax(1, keepdim=True) - lo).clamp_min(1e-6)
    cell = ((c - lo) / span * 1023).long().clamp(0, 1023)
    # each axis's bits spread through a cached table [1024, 3] (column a: spread and shifted by a), summed (the
    # bits never overlap): one gather and one sum, not the ~60 tiny launches of spreading bit by bit
    spread = _spread_table(dev)
    key = spread.gather(0, cell.reshape(B * Q, 3)).sum(-1).reshape(B, Q)
    key = key + (torch.arange(B, device=dev)[:, None] << 30)
    return key.flatten().argsort().to(torch.int32)


_SPREAD_TABLES: dict = {}


def _spread_table(device: torch.device) -> torch.Tensor:
    """``[1024, 3]`` int64 on ``device``: ``_spread_bits(0 .. 1023) << (0, 1, 2)``, one copy per device."""
    return bounded_cache(_SPREAD_TABLES, str(device),
                         lambda: (_spread_bits(torch.arange(1024))[:, None] << torch.arange(3)).to(device))


# ----------------------------------------------------------------------------------------------------
# input checks and layout


def _check_image_size(image_size) -> tuple[int, int]:
    try:
        H, W = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise ValueError(f"image_size must be (H, W), got {image_size!r}") from None
    if H <= 0 or W <= 0:
        raise ValueError(f"image_size must be positive, got {image_size!r}")
    return H, W


def _check_points_and_cameras(points, lidar2img, validate: bool) -> tuple[int, int, int, int]:
    check_float("points", points)
    check_float("lidar2img", lidar2img)
    if points.dim() != 4 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape [B, Q, P, 3], got {tuple(points.shape)}")
    if lidar2img.dim() != 4 or tuple(lidar2img.shape[-2:]) != (4, 4):
        raise ValueError(f"lidar2img must have shape [B, N, 4, 4], got {tuple(lidar2img.shape)}")
    B, Q, P, _ = points.shape
    if lidar2img.shape[0] != B:
        raise ValueError(f"lidar2img has batch size {lidar2img.shape[0]} but points has {B}")
    if lidar2img.shape[1] < 1:
        raise ValueError("lidar2img must hold at least one camera (N >= 1)")
    if lidar2img.device != points.device:
        raise ValueError(f"lidar2img is on {lidar2img.device} but points is on {points.device}")
    if validate and lidar2img.numel() > 0:
        check_cameras(lidar2img)
    return B, Q, P, lidar2img.shape[1]


def check_cameras(lidar2img: torch.Tensor) -> None:
    """Raise ``ValueError`` for non-finite or singular ``lidar2img [..., 4, 4]`` (one GPU sync). The ops call
    this unless given ``check_cameras=False``; a model can call it once per batch and switch theirs off."""
    if lidar2img.is_cuda and torch.cuda.is_current_stream_capturing():
        raise RuntimeError("check_cameras reads a flag back from the GPU, which a CUDA graph capture forbids: "
                           "call check_cameras(lidar2img) before capturing and pass check_cameras=False")
    m = lidar2img.detach().double()
    a = m[..., :3, :3]
    det = (a[..., 0, 0] * (a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1])
           - a[..., 0, 1] * (a[..., 1, 0] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 0])
           + a[..., 0, 2] * (a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0]))
    scale = a.norm(dim=-1).prod(-1)
    finite = torch.isfinite(m).flatten(-2).all(-1)
    singular = ~(det.abs() > 1e-12 * scale)
    # one device-to-host transfer for both checks (this is the op's only synchronisation)
    bad = torch.stack([~finite.all(), singular.any()]).tolist()
    if bad[0]:
        raise ValueError("lidar2img holds non-finite values")
    if bad[1]:
        raise ValueError("lidar2img is singular (its 3x3 block has zero determinant) for some camera")


_LEVEL_TABLES: dict = {}


def _level_table(shapes: Sequence[Sequence[int]], device: torch.device):
    """Device tables (shapes [L, 2], starts [L], int32) of a level list; cached (see ``bounded_cache``), so
    no host-to-device copy per call."""
    key = (tuple((int(h), int(w)) for h, w in shapes), str(device))

    def make():
        table = torch.tensor(key[0], dtype=torch.int32).reshape(-1, 2)
        sizes = table[:, 0] * table[:, 1]
        return table.to(device), (sizes.cumsum(0) - sizes).to(device=device, dtype=torch.int32)
    return bounded_cache(_LEVEL_TABLES, key, make)


def flatten_levels(levels: Sequence[torch.Tensor]) -> tuple[torch.Tensor, list[tuple[int, int]]]:
    """One ``[B, N, C, H_l, W_l]`` per level -> ``([B, N, sum H_l W_l, C], [(H_l, W_l), ...])``."""
    flat = torch.cat([f.flatten(3) for f in levels], dim=-1).transpose(-1, -2)
    return flat, [tuple(f.shape[-2:]) for f in levels]


def unflatten_levels(flat: torch.Tensor, spatial_shapes) -> list[torch.Tensor]:
    """Inverse of :func:`flatten_levels`: ``[B, N, sum H_l W_l, C]`` -> one ``[B, N, C, H_l, W_l]`` per level."""
    shapes = [(int(h), int(w)) for h, w in torch.as_tensor(spatial_shapes).tolist()]
    B, N, _, C = flat.shape
    parts = flat.split([h * w for h, w in shapes], dim=2)
    return [t.transpose(-1, -2).reshape(B, N, C, h, w) for t, (h, w) in zip(parts, shapes)]


def _features_layout(features, spatial_shapes, level_start_index):
    """(flat [B, N, S, C], shapes table [L, 2] int32, starts [L] int32, L) for either accepted layout."""
    if isinstance(features, (list, tuple)):
        if len(features) == 0:
            raise ValueError("features must hold at least one level")
        for i, f in enumerate(features):
            check_float(f"features[{i}]", f)
            if f.dim() != 5:
                raise ValueError(f"features[{i}] must have shape [B, N, C, H, W], got {tuple(f.shape)}")
            if tuple(f.shape[:3]) != tuple(features[0].shape[:3]):
                raise ValueError(f"features[{i}] has leading dims {tuple(f.shape[:3])}, level 0 has "
                                 f"{tuple(features[0].shape[:3])} (B, N, C must agree)")
            if f.device != features[0].device:
                raise ValueError(f"features[{i}] is on {f.device} but features[0] is on {features[0].device}")
            if f.shape[3] < 1 or f.shape[4] < 1:
                raise ValueError(f"features[{i}] has an empty level (H, W) = {tuple(f.shape[3:])}: every level "
                                 "needs H >= 1 and W >= 1")
        if spatial_shapes is not None or level_start_index is not None:
            raise ValueError("spatial_shapes / level_start_index are for the flattened [B, N, S, C] layout only")
        flat, shapes = flatten_levels(features)
        table, start = _level_table(shapes, flat.device)
        return flat, table, start, len(shapes)
    check_float("features", features)
    if features.dim() != 4:
        raise ValueError("features must be a list of [B, N, C, H_l, W_l] tensors or one [B, N, sum(H_l W_l), C] "
                         f"tensor, got shape {tuple(features.shape)}")
    if spatial_shapes is None:
        raise ValueError("spatial_shapes [L, 2] is required with the flattened features layout")
    shapes_t = torch.as_tensor(spatial_shapes)
    if shapes_t.dim() != 2 or shapes_t.shape[-1] != 2 or shapes_t.shape[0] < 1:
        raise ValueError(f"spatial_shapes must have shape [L, 2], got {tuple(shapes_t.shape)}")
    L = shapes_t.shape[0]
    if shapes_t.device.type == "cpu":
        shapes = [tuple(int(v) for v in hw) for hw in shapes_t.tolist()]
        if any(h <= 0 or w <= 0 for h, w in shapes):
            raise ValueError(f"spatial_shapes must be positive, got {shapes}")
        total = sum(h * w for h, w in shapes)
        if total != features.shape[2]:
            raise ValueError(f"spatial_shapes cover {total} pixels but features has {features.shape[2]} per camera")
        table, start = _level_table(shapes, features.device)
        if level_start_index is not None:
            given = torch.as_tensor(level_start_index)
            if given.device.type == "cpu" and given.tolist() != start.cpu().tolist():
                raise ValueError(f"level_start_index {given.tolist()} does not match spatial_shapes "
                                 f"(expected {start.cpu().tolist()})")
        return features, table, start, L
    # device tables are used as given (reading them would synchronise); the kernels bound every tap by S
    table = shapes_t.to(device=features.device, dtype=torch.int32).contiguous()
    if level_start_index is None:
        sizes = table[:, 0] * table[:, 1]
        start = (sizes.cumsum(0) - sizes).to(torch.int32)
    else:
        start = torch.as_tensor(level_start_index).to(device=features.device, dtype=torch.int32).contiguous()
    return features, table, start, L


def _check_weights(weights, B, Q, P, N, L, C, device) -> int:
    check_float("weights", weights)
    if weights.dim() != 6 or tuple(weights.shape[:5]) != (B, Q, P, N, L):
        raise ValueError(f"weights must have shape [B, Q, P, N, L, G] = [{B}, {Q}, {P}, {N}, {L}, G], "
                         f"got {tuple(weights.shape)}")
    G = weights.shape[-1]
    if G < 1 or C % G != 0:
        raise ValueError(f"the {C} feature channels must split into G = {G} equal groups")
    if weights.device != device:
        raise ValueError(f"weights is on {weights.device} but the features are on {device}")
    return G


def _feature_storage(flat: torch.Tensor, dt: torch.dtype) -> torch.dtype:
    """The dtype the kernels read the features in: float16 / bfloat16 features stay so (half the bytes, no
    copy per call; summed in float32) unless the op computes in float64; anything else is read in ``dt``."""
    return flat.dtype if flat.dtype in _warp.HALF_DTYPES and dt == torch.float32 else dt


# ----------------------------------------------------------------------------------------------------
# public functions


def project_points(points: torch.Tensor, lidar2img: torch.Tensor, image_size: Sequence[int], *,
                   depth_eps: float = DEPTH_EPS, check_cameras: bool = True):
    """Project 3D points into every camera.

    Args:
        points: ``[B, Q, P, 3]`` points in the LiDAR frame (metres).
        lidar2img: ``[B, N, 4, 4]`` intrinsics @ extrinsics (after image augmentation).
        image_size: ``(H, W)`` of the images, pixels.
        depth_eps: smallest depth that counts as in front of a camera (GaussianFormer's 1e-5).
        check_cameras: raise ``ValueError`` for non-finite or singular ``lidar2img`` (costs one GPU sync).

    Returns:
        ``pixels [B, Q, P, N, 2]``: ``(u, v) = (p_0, p_1) / max(p_2, depth_eps)`` with
        ``p = lidar2img @ (x, y, z, 1)``, differentiable with respect to ``points``;
        ``visible [B, Q, P, N]`` bool: ``p_2 > depth_eps`` and ``0 < u / W < 1`` and ``0 < v / H < 1``
        (strictly, as Sparse4D and GaussianFormer), and the point finite. This is exactly the visibility
        that :func:`sample_multiview` uses, so a softmax masked with it weighs exactly the samples read.
        Non-finite points give non-finite pixels and ``visible = False``.
    """
    B, Q, P, N = _check_points_and_cameras(points, lidar2img, check_cameras)
    H, W = _check_image_size(image_size)
    depth_eps = check_depth_eps(depth_eps)
    dt = compute_dtype(points, lidar2img)
    pts = points.to(dt).reshape(B * Q * P, 3)
    cams = lidar2img.detach().to(dt).reshape(B * N, 16)
    pixels, visible = _project(pts, cams, N, [float(H), float(W)], float(depth_eps))
    return pixels.reshape(B, Q, P, N, 2), visible.reshape(B, Q, P, N).bool()


def sample_multiview(
    features: Union[Sequence[torch.Tensor], torch.Tensor],
    points: torch.Tensor,
    lidar2img: torch.Tensor,
    image_size: Sequence[int],
    weights: torch.Tensor,
    *,
    spatial_shapes: Optional[Union[torch.Tensor, Sequence[Sequence[int]]]] = None,
    level_start_index: Optional[torch.Tensor] = None,
    depth_eps: float = DEPTH_EPS,
    check_cameras: bool = True,
    feature_grad: str = "auto",
) -> torch.Tensor:
    """Lift multi-camera multi-scale image features onto 3D query points (projection fused in).

    ``out[b, q, c] = sum over p, visible n, l of weights[b, q, p, n, l, c // (C / G)] *
    bilinear(features[l][b, n, c], pixel of point (b, q, p) in camera n)``.

    Args:
        features: the FPN output, one ``[B, N, C, H_l, W_l]`` tensor per level (each level spans the whole
            image), or the flattened ``[B, N, sum(H_l W_l), C]`` with ``spatial_shapes``.
        points: ``[B, Q, P, 3]`` P reference points per query, LiDAR frame.
        lidar2img: ``[B, N, 4, 4]``; image_size: ``(H, W)`` pixels.
        weights: ``[B, Q, P, N, L, G]`` per (point, camera, level, channel group); group g owns channels
            ``g * C / G ... (g + 1) * C / G - 1``. Weights of invisible samples are ignored (and get zero
            gradient), so mask your softmax with :func:`project_points`'s ``visible``.
        spatial_shapes: ``[L, 2]`` (H_l, W_l) of the flattened layout; level_start_index ``[L]`` optional.
            Given as a CUDA tensor they are used without reading them back (no sync); every tap is still
            bounded by the features' pixel count.
        depth_eps, check_cameras: as in :func:`project_points`.
        feature_grad: how the backward forms the features' gradient: ``"scatter"`` (float atomics per tap and
            channel), ``"gather"`` (taps sorted by pixel, then one sum per pixel and channel) or ``"auto"``
            (gather on CUDA, scatter on the CPU). The same sums up to float summation order.

    Sampling is bilinear with align_corners=False (pixel centres at +0.5) and zeros outside a level, as
    ``grid_sample``. Visibility is :func:`project_points`'s. Points behind every camera, outside every
    image or non-finite contribute nothing and get zero gradient; Q = 0 gives ``[B, 0, C]``.

    Returns:
        ``[B, Q, C]`` (float32; float64 if any input is). Differentiable with respect to features,
        points (through the projection) and weights; not with respect to lidar2img. float16 / bfloat16
        features (autocast's FPN output) are read as stored, without a float32 copy, and summed in float32;
        their gradient is summed in float32 and returned in their dtype.
    """
    flat, table, start, L = _features_layout(features, spatial_shapes, level_start_index)
    B, Q, P, N = _check_points_and_cameras(points, lidar2img, check_cameras)
    H, W = _check_image_size(image_size)
    depth_eps = check_depth_eps(depth_eps)
    _check_feature_grad(feature_grad)
    if tuple(flat.shape[:2]) != (B, N):
        raise ValueError(f"features have (B, N) = {tuple(flat.shape[:2])} but points/lidar2img give {(B, N)}")
    if flat.device != points.device:
        raise ValueError(f"features are on {flat.device} but points is on {points.device}")
    C = flat.shape[-1]
    G = _check_weights(weights, B, Q, P, N, L, C, flat.device)
    dt = compute_dtype(flat, points, lidar2img, weights)
    if B * Q * P * C == 0:  # no query, no point or no channel: a sum over nothing
        return empty_sum((B, Q, C), dt, flat, points, weights)
    S = flat.shape[2]
    out = _sample_forward(
        flat.to(_feature_storage(flat, dt)).reshape(B * N, S, C), table, start, LOCATE_PROJECT,
        points.to(dt).reshape(B * Q * P, 3), lidar2img.detach().to(dt).reshape(B * N, 16),
        flat.new_empty(0, 2, dtype=dt), weights.to(dt).reshape(B * Q * P * N, L * G), query_order(points),
        Q, P, N, G, [float(H), float(W)], float(depth_eps), feature_grad,
    )
    return out.reshape(B, Q, C)


def sample_locations(
    features: torch.Tensor,
    spatial_shapes,
    level_start_index,
    locations: torch.Tensor,
    weights: torch.Tensor,
    *,
    feature_grad: str = "auto",
) -> torch.Tensor:
    """Sparse4D's deformable aggregation: ``features [B, N, S, C]``, ``locations [B, P, N, 2]`` normalised
    ``(u / W, v / H)``, ``weights [B, P, N, L, G]`` -> ``[B, P, C]``; a (point, camera) counts only where
    ``0 < u < 1`` and ``0 < v < 1`` (non-finite locations never count). Differentiable with respect to
    features, locations and weights; ``feature_grad`` as in :func:`sample_multiview`."""
    _check_feature_grad(feature_grad)
    flat, table, start, L = _features_layout(features, spatial_shapes, level_start_index)
    check_float("sampling_location", locations)
    B, N, S, C = flat.shape
    if locations.dim() != 4 or locations.shape[0] != B or locations.shape[2] != N or locations.shape[3] != 2:
        raise ValueError(f"sampling_location must have shape [bs, num_pts, {N}, 2] (bs = {B}), "
                         f"got {tuple(locations.shape)}")
    P = locations.shape[1]
    if locations.device != flat.device:
        raise ValueError(f"sampling_location is on {locations.device} but the features are on {flat.device}")
    if weights.dim() != 5:
        raise ValueError(f"weights must have shape [bs, num_pts, N, L, G], got {tuple(weights.shape)}")
    G = _check_weights(weights[:, :, None], B, P, 1, N, L, C, flat.device)
    dt = compute_dtype(flat, locations, weights)
    if B * P * N * C == 0:  # no point, camera or channel: a sum over nothing
        return empty_sum((B, P, C), dt, flat, locations, weights)
    out = _sample_forward(
        flat.to(_feature_storage(flat, dt)).reshape(B * N, S, C), table, start, LOCATE_GIVEN,
        flat.new_empty(0, 3, dtype=dt), flat.new_empty(0, 16, dtype=dt),
        locations.to(dt).reshape(B * P * N, 2), weights.to(dt).reshape(B * P * N, L * G),
        torch.empty(0, dtype=torch.int32, device=flat.device), P, 1, N, G, [1.0, 1.0], 0.0, feature_grad,
    )
    return out.reshape(B, P, C)


__all__ = ["project_points", "sample_multiview", "sample_locations", "flatten_levels", "unflatten_levels",
           "check_cameras", "DEPTH_EPS"]

"""Multi-camera multi-scale deformable sampling: the public functions, their input checks and the query order,
around the registered ops of ``custom_ops.py``.

Public: :func:`project_points` and :func:`sample_multiview`. The custom ops ``stgs::sample_forward`` /
``stgs::sample_backward`` take either 3D points with cameras (projection fused into the kernels) or given
normalised locations (Sparse4D's interface, used by ``stgs_kernels.compat.sparse4d``). Their ``feature_grad``
argument chooses how the backward forms the feature gradient (gathered per pixel on CUDA, scattered on the CPU).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence, Union

import torch

from .._checks import (
    as_dtype,
    bounded_cache,
    check_depth_eps,
    check_float,
    check_image_size,
    compute_dtype,
    empty_sum,
    result_dtype,
)
from ..constants import DEPTH_EPS, LOCATE_GIVEN, LOCATE_PROJECT
from . import custom_ops as ops
from .plan import ORDER_MIN_ROWS, SamplePlan, check_feature_grad, plan_sample


def _plan_of(plan: Optional[SamplePlan], device: torch.device, feature_grad: str) -> SamplePlan:
    """The call's plan: ``plan`` as given (then ``feature_grad`` must be left at ``"auto"``: the plan holds it),
    or :func:`~.plan.plan_sample`'s for the device and ``feature_grad``."""
    check_feature_grad(feature_grad)
    if plan is None:
        return plan_sample(device.type, feature_grad)
    if not isinstance(plan, SamplePlan):
        raise TypeError(f"plan must be a SamplePlan (stgs_kernels.sampling.plan_sample), got {type(plan).__name__}")
    if feature_grad != "auto":
        raise ValueError("a call given a plan takes its feature_grad from the plan: leave feature_grad out")
    return plan


# ----------------------------------------------------------------------------------------------------
# the order in which the kernels take the query rows


def query_order(points: torch.Tensor, min_rows: int = ORDER_MIN_ROWS) -> torch.Tensor:
    """``points [B, Q, P, 3]`` -> int32 ``[B * Q]``: the query rows sorted by batch, then along a 3D Z-order
    curve of the queries' mean points (1,024 cells a side over the batch's bounding box); empty below
    ``min_rows`` rows (a plan's ``order_min_rows``). The kernels take rows in this order, so that the rows one
    block and its neighbours walk lie close together and read neighbouring pixels: queries come in random order (the
    model's Gaussians do), and without it almost every tap misses the caches. It changes which thread
    computes a row, not the result (up to float summation order in the feature gradient). No sync: the keys
    are one kernel (``stgs::query_keys``), then one sort."""
    B, Q, P, _ = points.shape
    if B * Q < min_rows or P == 0:
        return torch.empty(0, dtype=torch.int32, device=points.device)
    dt = compute_dtype(points)
    c = torch.nan_to_num(as_dtype(points.detach(), dt).mean(2), nan=0.0, posinf=0.0, neginf=0.0)  # [B, Q, 3]
    lo, hi = torch.aminmax(c, dim=1)
    span = (hi - lo).clamp_min(1e-6)
    return ops._query_keys(c.reshape(B * Q, 3), lo, span).argsort().to(torch.int32)


# ----------------------------------------------------------------------------------------------------
# input checks and layout


def _check_points_and_cameras(points, lidar2img, validate: Optional[bool]) -> tuple[int, int, int, int]:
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
    if validate is None:  # checked where that costs no wait for a GPU
        validate = lidar2img.device.type == "cpu"
    if validate and lidar2img.numel() > 0:
        check_cameras(lidar2img)
    return B, Q, P, lidar2img.shape[1]


def check_cameras(lidar2img: torch.Tensor) -> None:
    """Raise ``ValueError`` for non-finite or singular ``lidar2img [..., 4, 4]`` (on CUDA, one GPU sync). The ops
    call this on every CPU call, and on CUDA calls given ``check_cameras=True``; a model can call it once per
    batch. Unchecked, the kernels stay safe: a point that a non-finite camera projects is not visible in it."""
    if lidar2img.is_meta:
        return  # a meta tensor has no values to check (shape inference)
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
    """One ``[B, N, C, H_l, W_l]`` per level -> ``([B, N, sum H_l W_l, C], [(H_l, W_l), ...])``, the flat tensor
    contiguous (one copy, the concatenation's): a tap's channels lie side by side, which is how the kernels read
    them fastest on both devices."""
    flat = torch.cat([f.flatten(3).transpose(-1, -2) for f in levels], dim=2)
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
        values = shapes_t.tolist()
        if not all(math.isfinite(v) and float(v).is_integer() for hw in values for v in hw):
            raise ValueError(f"spatial_shapes must hold whole numbers of pixels, got {values}")
        shapes = [tuple(int(v) for v in hw) for hw in values]
        if any(h <= 0 or w <= 0 for h, w in shapes):
            raise ValueError(f"spatial_shapes must be positive, got {shapes}")
        total = sum(h * w for h, w in shapes)
        if total != features.shape[2]:
            raise ValueError(f"spatial_shapes cover {total} pixels but features has {features.shape[2]} per camera")
        table, start = _level_table(shapes, features.device)
        if level_start_index is not None:
            given = torch.as_tensor(level_start_index)
            # expected starts from the host's shapes: reading ``start`` back from the device would synchronise
            expected = [sum(h * w for h, w in shapes[:i]) for i in range(L)]
            if given.device.type == "cpu" and given.tolist() != expected:
                raise ValueError(f"level_start_index {given.tolist()} does not match spatial_shapes "
                                 f"(expected {expected})")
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


def _feature_rows(flat: torch.Tensor, dt: torch.dtype) -> torch.Tensor:
    """``[B, N, S, C]`` -> the kernels' ``[B * N, S, C]`` in the storage dtype, copied
    where the channels are not contiguous (a transposed ``[B, N, C, S]`` view, say): the kernels read a tap's
    channels together, and one copy costs less than reading each of them from another cache line."""
    B, N, S, C = flat.shape
    # half features stay so (half the bytes, no copy per call; summed in float32), the outputs' dtype rule
    t = flat.to(result_dtype(flat, dt))
    if t.stride(-1) != 1 and C > 1:
        t = t.contiguous()
    return t.reshape(B * N, S, C)


# ----------------------------------------------------------------------------------------------------
# public functions


def project_points(points: torch.Tensor, lidar2img: torch.Tensor, image_size: Sequence[int], *,
                   depth_eps: float = DEPTH_EPS, check_cameras: Optional[bool] = None):
    """Project 3D points into every camera.

    Args:
        points: ``[B, Q, P, 3]`` points in the LiDAR frame (metres).
        lidar2img: ``[B, N, 4, 4]`` intrinsics @ extrinsics (after image augmentation).
        image_size: ``(H, W)`` of the images, pixels.
        depth_eps: smallest depth that counts as in front of a camera (GaussianFormer's 1e-5).
        check_cameras: raise ``ValueError`` for non-finite or singular ``lidar2img``. None (default): on the CPU
            (where it costs nothing), not on CUDA (it would wait for the GPU, and a CUDA graph capture forbids
            that): there a point is not visible through a non-finite camera. True: on either device (on CUDA
            one sync). False: never.

    Returns:
        ``pixels [B, Q, P, N, 2]``: ``(u, v) = (p_0, p_1) / max(p_2, depth_eps)`` with
        ``p = lidar2img @ (x, y, z, 1)``, differentiable with respect to ``points``;
        ``visible [B, Q, P, N]`` bool: ``p_2 > depth_eps`` and ``0 < u / W < 1`` and ``0 < v / H < 1``
        (strictly, as Sparse4D and GaussianFormer), and the point finite. This is exactly the visibility
        that :func:`sample_multiview` uses, so a softmax masked with it weighs exactly the samples read.
        Non-finite points give non-finite pixels and ``visible = False``.
    """
    B, Q, P, N = _check_points_and_cameras(points, lidar2img, check_cameras)
    H, W = check_image_size(image_size)
    depth_eps = check_depth_eps(depth_eps)
    dt = compute_dtype(points, lidar2img)
    pts = as_dtype(points, dt).reshape(B * Q * P, 3)
    cams = as_dtype(lidar2img.detach(), dt).reshape(B * N, 16)
    pixels, visible = ops._project(pts, cams, N, [float(H), float(W)], float(depth_eps))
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
    check_cameras: Optional[bool] = None,
    feature_grad: str = "auto",
    plan: Optional[SamplePlan] = None,
) -> torch.Tensor:
    """Lift multi-camera multi-scale image features onto 3D query points (projection fused in).

    ``out[b, q, c] = sum over p, visible n, l of weights[b, q, p, n, l, c // (C / G)] *
    bilinear(features[l][b, n, c], pixel of point (b, q, p) in camera n)``.

    Args:
        features: the FPN output, one ``[B, N, C, H_l, W_l]`` tensor per level (each level spans the whole
            image), or the flattened ``[B, N, sum(H_l W_l), C]`` with ``spatial_shapes``.
        points: ``[B, Q, P, 3]`` P reference points per query, LiDAR frame.
        lidar2img: ``[B, N, 4, 4]``.
        image_size: ``(H, W)`` pixels.
        weights: ``[B, Q, P, N, L, G]`` per (point, camera, level, channel group); group g owns channels
            ``g * C / G ... (g + 1) * C / G - 1``. Weights of invisible samples are ignored (and get zero
            gradient), so mask your softmax with :func:`project_points`'s ``visible``.
        spatial_shapes: ``[L, 2]`` (H_l, W_l) of the flattened layout. Given as a CUDA tensor it is used
            without reading it back (no sync); every tap is still bounded by the features' pixel count.
        level_start_index: ``[L]``, optional, with ``spatial_shapes``: the first pixel of each level.
        depth_eps: as in :func:`project_points`.
        check_cameras: as in :func:`project_points`.
        feature_grad: how the backward forms the features' gradient: ``"scatter"`` (float atomics per tap and
            channel), ``"gather"`` (taps sorted by pixel, then summed per pixel and channel) or ``"auto"``
            (gather on CUDA, scatter on the CPU). The same sums up to float summation order.
        plan: a :class:`~stgs_kernels.sampling.SamplePlan` to run the call with (then without ``feature_grad``,
            which it holds); default: :func:`~stgs_kernels.sampling.plan_sample`'s for the device and
            ``feature_grad``.

    Sampling is bilinear with align_corners=False (pixel centres at +0.5) and zeros outside a level, as
    ``grid_sample``. Visibility is :func:`project_points`'s. Points behind every camera, outside every
    image or non-finite contribute nothing and get zero gradient; Q = 0 gives ``[B, 0, C]``.

    Returns:
        ``[B, Q, C]`` in the features' dtype: float32 or float64 (float64 if any input is); for float16 /
        bfloat16 features (autocast's FPN output) the same half dtype, the features read as stored (no float32
        copy) and every sum run in float32, rounded once. Points, cameras and weights are used in float32 then
        (geometry is ill-conditioned in half). Differentiable with respect to features, points (through the
        projection) and weights, each gradient summed in float32 and returned in its input's dtype; not with
        respect to lidar2img.
    """
    flat, table, start, L = _features_layout(features, spatial_shapes, level_start_index)
    B, Q, P, N = _check_points_and_cameras(points, lidar2img, check_cameras)
    H, W = check_image_size(image_size)
    depth_eps = check_depth_eps(depth_eps)
    plan = _plan_of(plan, points.device, feature_grad)
    if tuple(flat.shape[:2]) != (B, N):
        raise ValueError(f"features have (B, N) = {tuple(flat.shape[:2])} but points/lidar2img give {(B, N)}")
    if flat.device != points.device:
        raise ValueError(f"features are on {flat.device} but points is on {points.device}")
    C = flat.shape[-1]
    G = _check_weights(weights, B, Q, P, N, L, C, flat.device)
    dt = compute_dtype(flat, points, lidar2img, weights)
    if B * Q * P * C == 0:  # no query, no point or no channel: a sum over nothing
        return empty_sum((B, Q, C), result_dtype(flat, dt), flat, points, weights)
    out = ops._sample_forward(
        _feature_rows(flat, dt), table, start, LOCATE_PROJECT,
        as_dtype(points, dt).reshape(B * Q * P, 3), as_dtype(lidar2img.detach(), dt).reshape(B * N, 16),
        flat.new_empty(0, 2, dtype=dt), as_dtype(weights, dt).reshape(B * Q * P * N, L * G),
        query_order(points, plan.order_min_rows), Q, P, N, G, [float(H), float(W)], float(depth_eps), plan.args(),
    )
    return as_dtype(out.reshape(B, Q, C), result_dtype(flat, dt))


def sample_locations(
    features: torch.Tensor,
    spatial_shapes,
    level_start_index,
    locations: torch.Tensor,
    weights: torch.Tensor,
    *,
    feature_grad: str = "auto",
    plan: Optional[SamplePlan] = None,
) -> torch.Tensor:
    """Sparse4D's deformable aggregation: ``features [B, N, S, C]``, ``locations [B, P, N, 2]`` normalised
    ``(u / W, v / H)``, ``weights [B, P, N, L, G]`` -> ``[B, P, C]``; a (point, camera) counts only where
    ``0 < u < 1`` and ``0 < v < 1`` (non-finite locations never count). Differentiable with respect to
    features, locations and weights; dtypes, ``feature_grad`` and ``plan`` as in :func:`sample_multiview`."""
    flat, table, start, L = _features_layout(features, spatial_shapes, level_start_index)
    plan = _plan_of(plan, flat.device, feature_grad)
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
        return empty_sum((B, P, C), result_dtype(flat, dt), flat, locations, weights)
    out = ops._sample_forward(
        _feature_rows(flat, dt), table, start, LOCATE_GIVEN,
        flat.new_empty(0, 3, dtype=dt), flat.new_empty(0, 16, dtype=dt),
        as_dtype(locations, dt).reshape(B * P * N, 2), as_dtype(weights, dt).reshape(B * P * N, L * G),
        flat.new_empty(0, dtype=torch.int32), P, 1, N, G, [1.0, 1.0], 0.0, plan.args(),
    )
    return as_dtype(out.reshape(B, P, C), result_dtype(flat, dt))


__all__ = ["project_points", "sample_multiview", "sample_locations", "flatten_levels", "unflatten_levels",
           "check_cameras", "DEPTH_EPS"]

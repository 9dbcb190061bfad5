"""Gaussian-to-voxel splatting as torch custom ops (autograd, ``torch.compile``, current CUDA stream).

Two public entries:

* :func:`splat_gaussians` takes Gaussians as (mean, scale, rotation) and builds the inverse covariance
  itself (a Warp kernel, differentiable through the quaternion normalisation);
* :func:`splat_gaussians_cov` takes a precomputed inverse covariance.

Both end in the same core: a support pass (box and chunk count per Gaussian), a scatter pass and, for
gradients, gather passes (see ``kernels.py``).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch

from .. import _warp
from .._checks import check_float, compute_dtype
from ..constants import MAX_SCALE, MIN_SCALE, PROB_EPS
from ..grid import GridSpec
from . import kernels as K

MODES = ("additive", "probabilistic")
SUPPORTS = ("ellipsoid", "cube")
CHUNK_CPU = 256
CHUNK_CUDA = 32


_scalar = _warp.scalar
_dense = _warp.dense


def _grid_args(origin: Sequence[float], voxel: float, dtype: torch.dtype) -> list:
    return [_scalar(dtype, origin[0]), _scalar(dtype, origin[1]), _scalar(dtype, origin[2]), _scalar(dtype, voxel)]


# ----------------------------------------------------------------------------------------------------
# inverse covariance from (scale, rotation)


@torch.library.custom_op("stgs::inverse_covariance", mutates_args=())
def _inverse_covariance(scales: torch.Tensor, rotations: torch.Tensor, min_scale: float) -> torch.Tensor:
    out = scales.new_full((scales.shape[0], 6), float("nan"))
    if scales.shape[0] > 0:
        _warp.launch(
            _warp.concrete_kernel(K.inverse_covariance_kernel, scales.dtype),
            scales.shape[0],
            [scales, rotations, _scalar(scales.dtype, min_scale), out],
            like=scales,
        )
    return out


@_inverse_covariance.register_fake
def _(scales, rotations, min_scale):
    return scales.new_empty(scales.shape[0], 6)


@torch.library.custom_op("stgs::inverse_covariance_backward", mutates_args=())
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
            _warp.concrete_kernel(K.inverse_covariance_kernel, scales.dtype),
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
# support boxes


@torch.library.custom_op("stgs::splat_support", mutates_args=())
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
    # filled with -1 so that a row the kernel failed to write is visible, never silently reused
    box = torch.full((n, 6), -1, dtype=torch.int32, device=means.device)
    chunks = torch.full((n,), -1, dtype=torch.int64, device=means.device)
    if n > 0:
        dt = means.dtype
        _warp.launch(
            _warp.concrete_kernel(K.support_kernel, means.dtype),
            n,
            [
                means,
                inv_cov,
                cube_radius,
                valid,
                int(support),
                _scalar(dt, sigma),
                int(min_cube_voxels),
                *_grid_args(origin, voxel, dt),
                int(shape[0]),
                int(shape[1]),
                int(shape[2]),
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
    return 1 if t.device.type == "cpu" else max(1, min(channels, 32))


@torch.library.custom_op("stgs::splat_forward", mutates_args=())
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
) -> tuple[torch.Tensor, torch.Tensor]:
    n, channels = feats.shape
    num_voxels = shape[0] * shape[1] * shape[2]
    lin = feats.new_zeros(batch, num_voxels, channels)
    log_t = feats.new_zeros(batch, num_voxels)
    if n > 0:
        groups = _channel_groups(feats, channels)
        threads = _warp.grid_stride_threads(feats)
        _warp.launch(
            _warp.concrete_kernel(K.splat_forward_kernel, means.dtype),
            threads,
            [
                means,
                inv_cov,
                feats,
                geo_opacity,
                box,
                chunk_end,
                n // batch,
                *_grid_args(origin, voxel, feats.dtype),
                int(shape[1]),
                int(shape[2]),
                int(chunk_size),
                groups,
                int(with_log),
                threads,
                lin,
                log_t,
            ],
            like=feats,
        )
    return lin, log_t


@_splat_forward.register_fake
def _(means, inv_cov, feats, geo_opacity, box, chunk_end, batch, origin, voxel, shape, chunk_size, with_log):
    num_voxels = shape[0] * shape[1] * shape[2]
    return feats.new_empty(batch, num_voxels, feats.shape[1]), feats.new_empty(batch, num_voxels)


@torch.library.custom_op("stgs::splat_backward", mutates_args=())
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
    # read by two kernels: compact a broadcast gradient once here rather than in each launch
    grad_lin, grad_log = _dense(grad_lin), _dense(grad_log)
    n = means.shape[0]
    grad_means = torch.zeros_like(means)
    grad_inv_cov = torch.zeros_like(inv_cov)
    grad_feats = torch.zeros_like(feats)
    grad_geo = torch.zeros_like(geo_opacity)
    if n == 0:
        return grad_means, grad_inv_cov, grad_feats, grad_geo
    on_cpu = feats.device.type == "cpu"
    threads = _warp.grid_stride_threads(feats)
    grid = _grid_args(origin, voxel, feats.dtype)
    common = [means, inv_cov]
    _warp.launch(
        _warp.concrete_kernel(K.splat_backward_geometry_kernel, means.dtype),
        threads,
        [
            *common,
            feats,
            geo_opacity,
            box,
            chunk_end,
            grad_lin,
            grad_log,
            n // batch,
            *grid,
            int(shape[1]),
            int(shape[2]),
            int(chunk_size),
            int(with_log),
            int(on_cpu),
            threads,
            grad_means,
            grad_inv_cov,
            grad_feats,
            grad_geo,
        ],
        like=feats,
    )
    if not on_cpu:
        _warp.launch(
            _warp.concrete_kernel(K.splat_backward_feature_kernel, means.dtype),
            threads,
            [*common, box, chunk_end, grad_lin, n // batch, *grid, int(shape[1]), int(shape[2]),
             int(chunk_size), threads, grad_feats],
            like=feats,
        )
    return grad_means, grad_inv_cov, grad_feats, grad_geo


@_splat_backward.register_fake
def _(grad_lin, grad_log, means, inv_cov, feats, geo_opacity, box, chunk_end, batch, origin, voxel, shape,
      chunk_size, with_log):
    return torch.empty_like(means), torch.empty_like(inv_cov), torch.empty_like(feats), torch.empty_like(geo_opacity)


def _splat_forward_setup(ctx, inputs, output):
    means, inv_cov, feats, geo_opacity, box, chunk_end, batch, origin, voxel, shape, chunk_size, with_log = inputs
    ctx.save_for_backward(means, inv_cov, feats, geo_opacity, box, chunk_end)
    ctx.args = (batch, origin, voxel, shape, chunk_size, with_log)


def _splat_forward_grad(ctx, grad_lin, grad_log):
    means, inv_cov, feats, geo_opacity, box, chunk_end = ctx.saved_tensors
    batch, origin, voxel, shape, chunk_size, with_log = ctx.args
    num_voxels = shape[0] * shape[1] * shape[2]
    if grad_lin is None:
        grad_lin = feats.new_zeros(batch, num_voxels, feats.shape[1])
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
            None)  # with_log


_splat_forward.register_autograd(_splat_forward_grad, setup_context=_splat_forward_setup)


# ----------------------------------------------------------------------------------------------------
# input checks


def _check_tensor(name: str, t, rank: int, last: Optional[int] = None) -> None:
    check_float(name, t)
    if t.dim() != rank or (last is not None and t.shape[-1] != last):
        want = "[" + ", ".join(["B", "K", "C"][: rank - (last is not None)] + ([str(last)] if last else [])) + "]"
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")


def _check_common(
    means, opacities, features, grid, mode, support, sigma, others: dict
) -> tuple[int, int, int, torch.dtype]:
    _check_tensor("means", means, 3, 3)
    if isinstance(opacities, torch.Tensor) and opacities.dim() == 3 and opacities.shape[-1] == 1:
        opacities = opacities[..., 0]
    _check_tensor("opacities", opacities, 2)
    _check_tensor("features", features, 3)
    B, K_, _ = means.shape
    C = features.shape[-1]
    if C < 1:
        raise ValueError(f"features must have at least one channel, got shape {tuple(features.shape)}")
    if B < 1:
        raise ValueError(f"means must have a batch dimension B >= 1, got shape {tuple(means.shape)}")
    tensors = {"opacities": opacities, "features": features, **others}
    for name, t in tensors.items():
        if tuple(t.shape[:2]) != (B, K_):
            raise ValueError(f"{name} has leading dimensions {tuple(t.shape[:2])}, expected (B, K) = {(B, K_)} of means")
        if t.device != means.device:
            raise ValueError(f"{name} is on {t.device} but means is on {means.device}")
    if not isinstance(grid, GridSpec):
        raise TypeError(f"grid must be a GridSpec, got {type(grid).__name__}")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if support not in SUPPORTS:
        raise ValueError(f"support must be one of {SUPPORTS}, got {support!r}")
    if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a positive finite number, got {sigma!r}")
    dtype = compute_dtype(means, opacities, features, *others.values())
    return B, K_, C, dtype


def _check_min_cube_radius(r) -> None:
    if isinstance(r, bool) or not isinstance(r, int) or r < 0:
        raise ValueError(f"min_cube_radius must be an integer >= 0, got {r!r}")


def _finite_rows(*tensors: torch.Tensor) -> torch.Tensor:
    """``[B, K]``: True where every value of Gaussian (b, k) in every tensor ``[B, K, ...]`` is finite."""
    rows = [t.flatten(2) if t.dim() > 2 else t[..., None] for t in tensors]
    return torch.isfinite(torch.cat(rows, dim=-1)).all(-1)


def _where_valid(t: torch.Tensor, valid: torch.Tensor, fill: float) -> torch.Tensor:
    """Replace rows of dropped Gaussians by ``fill`` so that their (zero) gradients stay finite.

    ``fill`` is a Python number on purpose: a tensor fill would be copied from the host, which makes
    torch wait for the GPU on every call."""
    mask = valid.reshape(valid.shape + (1,) * (t.dim() - valid.dim()))
    return torch.where(mask, t, fill)


def _chunk_size(t: torch.Tensor, chunk_size: Optional[int]) -> int:
    if chunk_size is None:
        return CHUNK_CPU if t.device.type == "cpu" else CHUNK_CUDA
    if int(chunk_size) < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    return int(chunk_size)


def inverse_covariance_6(inv_cov_3x3: torch.Tensor) -> torch.Tensor:
    """``[..., 3, 3]`` -> the 6 unique entries ``(xx, xy, xz, yy, yz, zz)`` of its symmetric part."""
    a = 0.5 * (inv_cov_3x3 + inv_cov_3x3.transpose(-1, -2))
    return torch.stack([a[..., 0, 0], a[..., 0, 1], a[..., 0, 2], a[..., 1, 1], a[..., 1, 2], a[..., 2, 2]], -1)


def _det6(a: torch.Tensor) -> torch.Tensor:
    a00, a01, a02, a11, a12, a22 = a.unbind(-1)
    return a00 * (a11 * a22 - a12 * a12) - a01 * (a01 * a22 - a12 * a02) + a02 * (a01 * a12 - a11 * a02)


def _splat_core(means, inv_cov, opacities, features, valid, cube_radius, grid, mode, support, sigma,
                opacity_in_geometry, extras, chunk_size, min_cube_radius, sqrt_det=None):
    """``sqrt_det`` ``[B, K]``: ``|Sigma|^-1/2`` of each Gaussian where the caller knows it exactly (from the
    scales); otherwise it is computed from ``inv_cov``."""
    B, K_, C = features.shape
    N = B * K_
    dt = features.dtype
    m = means.reshape(N, 3).contiguous()
    a = inv_cov.reshape(N, 6).contiguous()
    op = opacities.reshape(N)
    f = features.reshape(N, C)
    cs = _chunk_size(features, chunk_size)
    # the support kernel reads the cube radius only for cube support
    radius = m.new_empty(0) if cube_radius is None else cube_radius.reshape(N).detach().to(dt).contiguous()
    box, chunk_end = _splat_support(
        m.detach(), a.detach(), radius,
        valid.reshape(N).to(torch.int32).contiguous(), SUPPORTS.index(support), float(sigma),
        int(min_cube_radius), list(grid.origin), grid.voxel_size, list(grid.shape), cs,
    )
    X, Y, Z = grid.shape
    args = (box, chunk_end, B, list(grid.origin), grid.voxel_size, list(grid.shape), cs)
    if mode == "additive":
        F = (op[:, None] * f).contiguous()
        lin, _ = _splat_forward(m, a, F, op.detach().new_ones(N), *args, False)
        return lin.reshape(B, X, Y, Z, C).permute(0, 4, 1, 2, 3)
    # probabilistic: lin channels = (sum p c, sum p, sum g) with p = a g (2 pi)^-3/2 |A|^1/2
    if sqrt_det is None:
        # in float64: the determinant of a thin Gaussian's inverse covariance cancels (float32 would put
        # errors of cond(Sigma) * 6e-8 into the normaliser, and so into every mixture it takes part in)
        sqrt_det = torch.sqrt(_det6(a.double()).clamp_min(torch.finfo(dt).tiny)).to(dt)
    norm = (2.0 * math.pi) ** -1.5 * sqrt_det.reshape(N)
    p = op * norm
    F = torch.cat([p[:, None] * f, p[:, None], torch.ones_like(p)[:, None]], dim=1).contiguous()
    geo = op if opacity_in_geometry else op.detach().new_ones(N)
    lin, log_t = _splat_forward(m, a, F, geo.contiguous(), *args, True)
    occupancy = (1.0 - torch.exp(log_t)).reshape(B, X, Y, Z)
    num, den, density = lin[..., :C], lin[..., C], lin[..., C + 1]
    semantics = torch.where((den > PROB_EPS)[..., None], num / den.clamp_min(PROB_EPS)[..., None],
                            torch.full_like(num, 1.0 / C))
    semantics = semantics.reshape(B, X, Y, Z, C).permute(0, 4, 1, 2, 3)
    if extras:
        return occupancy, semantics, density.reshape(B, X, Y, Z), den.reshape(B, X, Y, Z)
    return occupancy, semantics


_COMMON_DOC = """
    Args (shared):
        opacities: ``[B, K]`` (or ``[B, K, 1]``) opacity a of each Gaussian.
        features: ``[B, K, C]`` per-Gaussian features c (any C >= 1, e.g. semantic logits).
        grid: the :class:`~stgs_kernels.GridSpec` rendered into.
        mode: ``"additive"`` (paper eq. 1, GaussianFormer): ``O_c(x) = sum_i a_i g_i(x) c_ic``, returned as
            ``[B, C, X, Y, Z]``. ``"probabilistic"`` (GaussianFormer-2): returns ``(occupancy [B, X, Y, Z],
            semantics [B, C, X, Y, Z])`` with ``occupancy = 1 - prod_i (1 - o_i g_i)`` and ``semantics =
            sum_i p_i c_i / sum_i p_i``, ``p_i = a_i g_i (2 pi)^-3/2 |Sigma_i|^-1/2``. ``o_i = 1`` by default
            (as GaussianFormer-2's code, which leaves a_i out of the geometry term); ``o_i = a_i`` with
            ``opacity_in_geometry=True``. Voxels with ``sum_i p_i <= 1e-9`` get uniform semantics ``1/C``.
            Each factor ``1 - o_i g_i`` is clamped to at least 1e-6 so the log-space product stays finite.
        support: ``"ellipsoid"``: a Gaussian touches the voxels whose centres lie in the axis-aligned box of
            its ``sigma``-sigma ellipsoid (half-extent ``sigma * sqrt(Sigma_jj)`` along axis j).
            ``"cube"``: GaussianFormer's cube, the voxel holding the mean (``floor((m - origin) / voxel)``)
            +- ``ceil(max(sigma * max(s), min_cube_radius * voxel) / voxel)`` voxels per axis
            (``min_cube_radius`` defaults to 1, GaussianFormer-2's ``radii_min``).
        sigma: support size in standard deviations (GaussianFormer's ``scale_multiplier``), default 3.
        opacity_in_geometry: see ``mode``; probabilistic only.
        extras: probabilistic only: also return ``density = sum_i g_i`` and ``probability = sum_i p_i``, both
            ``[B, X, Y, Z]`` (GaussianFormer-2's ``density`` and normaliser).
        chunk_size: voxels per work item (tuning only).

    Outputs are float32 (float64 if any input is float64; half inputs are computed in float32) and the
    ``[B, C, X, Y, Z]`` tensors are channels-last views (memory ``[B, X, Y, Z, C]``); call
    ``.contiguous()`` if you need the other layout. Outputs are differentiable with respect to means, the
    covariance parameters, opacities and features (first order).

    Bad values: a Gaussian with any non-finite parameter, or (cov entry) an inverse covariance that is not
    positive definite, is dropped: it contributes nothing and gets zero gradient. Gaussians partly or
    wholly outside the grid contribute exactly the part inside. Work and memory do not grow with the
    Gaussians' box volumes beyond the output grid.
"""


def splat_gaussians(
    means: torch.Tensor,
    scales: torch.Tensor,
    rotations: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    grid: GridSpec,
    mode: str = "additive",
    support: str = "ellipsoid",
    sigma: float = 3.0,
    *,
    opacity_in_geometry: bool = False,
    extras: bool = False,
    min_scale: float = MIN_SCALE,
    min_cube_radius: int = 1,
    chunk_size: Optional[int] = None,
):
    """Render 3D Gaussians into a dense voxel grid.

    ``g_i(x) = exp(-1/2 (x - m_i)^T Sigma_i^-1 (x - m_i))`` at every voxel centre x, with
    ``Sigma_i = R_i diag(s_i)^2 R_i^T`` and ``R_i`` from the normalised quaternion ``r_i``.

    Args:
        means: ``[B, K, 3]`` centres m in metres (grid frame).
        scales: ``[B, K, 3]`` standard deviations s along the Gaussian's axes, metres. Values below
            ``min_scale`` (default 1e-4 m, negative ones included) are clamped to it, values above 1e6 m
            (``constants.MAX_SCALE``) to that, with zero gradient there.
        rotations: ``[B, K, 4]`` quaternions ``(w, x, y, z)``, normalised inside (gradients flow through the
            normalisation); a quaternion of norm below 1e-12 counts as the identity.
    """ + _COMMON_DOC
    _check_tensor("scales", scales, 3, 3)
    _check_tensor("rotations", rotations, 3, 4)
    B, K_, C, dt = _check_common(means, opacities, features, grid, mode, support, sigma,
                                 {"scales": scales, "rotations": rotations})
    _check_min_cube_radius(min_cube_radius)
    if not (math.isfinite(min_scale) and min_scale > 0):
        raise ValueError(f"min_scale must be a positive finite number, got {min_scale!r}")
    means, scales, rotations, features = (t.to(dt) for t in (means, scales, rotations, features))
    opacities = opacities.reshape(B, K_).to(dt)
    valid = _finite_rows(means, scales, rotations, opacities, features)
    # means need no filling: dropped rows are never read by the kernels, and their gradient is the
    # kernels' zero; scales, rotations, opacities and features feed products whose gradients would be NaN
    scales = _where_valid(scales, valid, 1.0)
    rotations = _where_valid(rotations, valid, 0.0)  # the zero quaternion counts as the identity
    opacities = _where_valid(opacities, valid, 0.0)
    features = _where_valid(features, valid, 0.0)
    N = B * K_
    inv_cov = _inverse_covariance(scales.reshape(N, 3).contiguous(), rotations.reshape(N, 4).contiguous(),
                                  float(min_scale))
    clamped = scales.clamp(min_scale, MAX_SCALE)  # as the inverse covariance kernel clamps them
    cube_radius = clamped.detach().amax(-1) if support == "cube" else None
    sqrt_det = 1.0 / clamped.prod(-1) if mode == "probabilistic" else None  # |Sigma|^-1/2, exact
    return _splat_core(means, inv_cov, opacities, features, valid, cube_radius, grid, mode, support, sigma,
                       opacity_in_geometry, extras, chunk_size, min_cube_radius, sqrt_det)


def splat_gaussians_cov(
    means: torch.Tensor,
    inv_cov: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    grid: GridSpec,
    mode: str = "additive",
    support: str = "ellipsoid",
    sigma: float = 3.0,
    *,
    max_scales: Optional[torch.Tensor] = None,
    opacity_in_geometry: bool = False,
    extras: bool = False,
    min_cube_radius: int = 1,
    chunk_size: Optional[int] = None,
):
    """:func:`splat_gaussians` for pipelines that already have the inverse covariance.

    Args:
        means: ``[B, K, 3]``.
        inv_cov: ``[B, K, 3, 3]`` inverse covariance (its symmetric part is used), or ``[B, K, 6]`` holding
            its unique entries in the order ``(xx, xy, xz, yy, yz, zz)``. Gradients come back in the same
            layout.
        max_scales: ``[B, K]`` largest standard deviation of each Gaussian, used by ``support="cube"``; when
            omitted it is computed from the smallest eigenvalue of ``inv_cov``. A Gaussian whose entry is not
            finite is dropped.
    """ + _COMMON_DOC
    if not isinstance(inv_cov, torch.Tensor):
        raise TypeError(f"inv_cov must be a torch.Tensor, got {type(inv_cov).__name__}")
    if inv_cov.dim() == 4:
        if tuple(inv_cov.shape[-2:]) != (3, 3):
            raise ValueError(f"inv_cov must have shape [B, K, 3, 3] or [B, K, 6], got {tuple(inv_cov.shape)}")
        _check_tensor("inv_cov", inv_cov.flatten(2), 3, 9)
        inv6 = inverse_covariance_6(inv_cov)
    else:
        _check_tensor("inv_cov", inv_cov, 3, 6)
        inv6 = inv_cov
    others = {"inv_cov": inv6}
    if max_scales is not None:
        _check_tensor("max_scales", max_scales, 2)
        others["max_scales"] = max_scales
    B, K_, C, dt = _check_common(means, opacities, features, grid, mode, support, sigma, others)
    _check_min_cube_radius(min_cube_radius)
    means, inv6, features = (t.to(dt) for t in (means, inv6, features))
    opacities = opacities.reshape(B, K_).to(dt)
    valid = _finite_rows(means, inv6, opacities, features, *([max_scales.to(dt)] if max_scales is not None else []))
    inv6 = _where_valid(inv6, valid, 0.0)  # dropped by the support kernel (not positive definite)
    opacities = _where_valid(opacities, valid, 0.0)
    features = _where_valid(features, valid, 0.0)
    if support == "cube":
        if max_scales is None:
            a = inv6.detach()
            full = torch.stack([a[..., [0, 1, 2]], a[..., [1, 3, 4]], a[..., [2, 4, 5]]], dim=-2)
            lam_min = torch.linalg.eigvalsh(full)[..., 0]
            max_scales = lam_min.clamp_min(torch.finfo(dt).tiny).rsqrt()
        cube_radius = _where_valid(max_scales.detach().to(dt), valid, 0.0)
    else:
        cube_radius = None
    return _splat_core(means, inv6, opacities, features, valid, cube_radius, grid, mode, support, sigma,
                       opacity_in_geometry, extras, chunk_size, min_cube_radius)

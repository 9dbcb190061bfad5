"""Pure-torch splatting: slow, written to be obviously right; the tests' ground truth.

Same contract as :mod:`stgs_kernels.splat.op` (see :func:`stgs_kernels.splat_gaussians`). Gaussians are
processed in groups so that the pairs (Gaussian, voxel of its box) held at once stay bounded.
"""

from __future__ import annotations

import math

import torch

from ..constants import LOG_CLAMP, MAX_SCALE, PROB_EPS
from ..grid import GridSpec

PAIRS_PER_GROUP = 1 << 20


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """The rotation matrices ``[..., 3, 3]`` of quaternions ``q [..., 4]`` ``(w, x, y, z)``, normalised here (a
    quaternion of norm below 1e-12 counts as the identity), differentiable."""
    big = q.abs().amax(-1, keepdim=True)  # divided by first: squares that cannot overflow in float32
    q = q / torch.where(big > 0, big, torch.ones_like(big))
    norm = q.norm(dim=-1, keepdim=True)
    ok = (norm * big > 1e-12) & (big > 0)
    identity = torch.eye(1, 4, dtype=q.dtype, device=q.device)[0]  # made on q's device: no host-to-device copy
    q = torch.where(ok, q / torch.where(ok, norm, torch.ones_like(norm)), identity)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, -1).reshape(q.shape[:-1] + (3, 3))


def inverse_covariance(scales: torch.Tensor, rotations: torch.Tensor, min_scale: float = 1e-4) -> torch.Tensor:
    """``Sigma^-1 = R diag(s)^-2 R^T`` as 6 entries ``(xx, xy, xz, yy, yz, zz)``."""
    R = quaternion_to_matrix(rotations)
    s = scales.clamp(min_scale, MAX_SCALE)
    A = R @ torch.diag_embed(s.pow(-2)) @ R.transpose(-1, -2)
    return torch.stack([A[..., 0, 0], A[..., 0, 1], A[..., 0, 2], A[..., 1, 1], A[..., 1, 2], A[..., 2, 2]], -1)


def full_matrix(a6: torch.Tensor) -> torch.Tensor:
    """``[..., 6]`` entries ``(xx, xy, xz, yy, yz, zz)`` -> the symmetric ``[..., 3, 3]``."""
    return torch.stack([a6[..., [0, 1, 2]], a6[..., [1, 3, 4]], a6[..., [2, 4, 5]]], dim=-2)


def support_boxes(means, inv_cov6, cube_radius, grid: GridSpec, support: str, sigma: float, min_cube_radius=1):
    """First voxel index and box size per axis, ``[N, 3]`` each (size 0 where empty)."""
    shape = torch.tensor(grid.shape, device=means.device)
    origin = torch.tensor(grid.origin, dtype=means.dtype, device=means.device)
    v = grid.voxel_size
    if support == "cube":
        centre = torch.floor((means - origin) / v)
        r = torch.ceil(torch.clamp_min(cube_radius * sigma, min_cube_radius * v) / v)[:, None]
        lo, hi = centre - r, centre + r
    else:
        sigma_diag = torch.diagonal(torch.linalg.inv(full_matrix(inv_cov6)), dim1=-2, dim2=-1)
        half = sigma * torch.sqrt(sigma_diag)
        lo = torch.ceil((means - half - origin) / v - 0.5)
        hi = torch.floor((means + half - origin) / v - 0.5)
    lo = torch.maximum(lo, torch.zeros_like(lo))
    hi = torch.minimum(hi, (shape - 1).to(hi.dtype))
    size = (hi - lo + 1).clamp_min(0)
    return lo.long(), size.long()


def _positive_definite(a6: torch.Tensor) -> torch.Tensor:
    A = full_matrix(a6)
    ok = torch.isfinite(A).flatten(-2).all(-1)
    A = torch.where(ok[..., None, None], A, torch.eye(3, dtype=A.dtype, device=A.device))
    return ok & (A[..., 0, 0] > 0) & (torch.det(A[..., :2, :2]) > 0) & (torch.det(A) > 0)


def splat_core(means, inv_cov6, feats, geo_opacity, valid, cube_radius, grid: GridSpec, support, sigma, with_log,
               min_cube_radius=1):
    """``lin [B, V, C] = sum_i g_i F_i`` and ``log_t [B, V] = sum_i log(max(1 - o_i g_i, 1e-6))``.

    ``means [B, K, 3]``, ``inv_cov6 [B, K, 6]``, ``feats [B, K, C]``, ``geo_opacity [B, K]``, ``valid [B, K]``.
    """
    B, K, C = feats.shape
    V = grid.num_voxels
    X, Y, Z = grid.shape
    n = B * K
    m = means.reshape(n, 3)
    a = inv_cov6.reshape(n, 6)
    f = feats.reshape(n, C)
    o = geo_opacity.reshape(n)
    batch = torch.arange(n, device=m.device) // max(K, 1)
    keep = valid.reshape(n) & _positive_definite(a) & torch.isfinite(m).all(-1)
    lin = feats.new_zeros(B * V, C)
    log_t = feats.new_zeros(B * V)
    if n == 0:
        return lin.reshape(B, V, C), log_t.reshape(B, V)
    lo, size = support_boxes(m.detach(), a.detach(), cube_radius.reshape(n).detach(), grid, support, sigma,
                             min_cube_radius)
    count = size.prod(-1) * keep
    origin = torch.tensor(grid.origin, dtype=m.dtype, device=m.device)
    A = full_matrix(a)
    start = 0
    order = torch.nonzero(count > 0).flatten().tolist()
    counts = count.tolist()
    while start < len(order):
        # grow a group while its padded pairs stay under the budget
        end, widest = start, 0
        while end < len(order):
            widest_next = max(widest, counts[order[end]])
            if end > start and widest_next * (end - start + 1) > PAIRS_PER_GROUP:
                break
            widest, end = widest_next, end + 1
        idx = torch.tensor(order[start:end], device=m.device)
        start = end
        k = torch.arange(widest, device=m.device)[None, :]
        sz = size[idx]
        inside = k < count[idx][:, None]
        iz = k % sz[:, 2:3]
        iy = (k // sz[:, 2:3]) % sz[:, 1:2]
        ix = k // (sz[:, 2:3] * sz[:, 1:2])
        cell = torch.stack([ix, iy, iz], -1) + lo[idx][:, None, :]
        centre = origin + (cell.to(m.dtype) + 0.5) * grid.voxel_size
        d = centre - m[idx][:, None, :]
        q = torch.einsum("gpi,gij,gpj->gp", d, A[idx], d)
        g = torch.exp(-0.5 * q)
        flat = batch[idx][:, None] * V + (cell[..., 0] * Y + cell[..., 1]) * Z + cell[..., 2]
        flat, g_in = flat[inside], g[inside]
        owner = torch.nonzero(inside)[:, 0]
        lin = lin.index_add(0, flat, g_in[:, None] * f[idx][owner])
        if with_log:
            t = torch.clamp_min(1.0 - o[idx][owner] * g_in, LOG_CLAMP)
            log_t = log_t.index_add(0, flat, torch.log(t))
    return lin.reshape(B, V, C), log_t.reshape(B, V)


def _finalise(means, inv6, opacities, features, valid, cube_radius, grid, mode, support, sigma,
              opacity_in_geometry, extras, min_cube_radius, fallback_semantics):
    B, K, C = features.shape
    X, Y, Z = grid.shape
    zero = torch.zeros((), dtype=features.dtype, device=features.device)
    features = torch.where(valid[..., None], features, zero)
    opacities = torch.where(valid, opacities, zero)
    if mode == "additive":
        lin, _ = splat_core(means, inv6, opacities[..., None] * features, torch.ones_like(opacities), valid,
                            cube_radius, grid, support, sigma, False, min_cube_radius)
        return lin.reshape(B, X, Y, Z, C).permute(0, 4, 1, 2, 3)
    det = torch.det(full_matrix(inv6)).clamp_min(torch.finfo(inv6.dtype).tiny)
    p = opacities * (2 * math.pi) ** -1.5 * torch.sqrt(det)
    F = torch.cat([p[..., None] * features, p[..., None], torch.ones_like(p)[..., None]], -1)
    geo = opacities if opacity_in_geometry else torch.ones_like(opacities)
    lin, log_t = splat_core(means, inv6, F, geo, valid, cube_radius, grid, support, sigma, True, min_cube_radius)
    occupancy = (1 - torch.exp(log_t)).reshape(B, X, Y, Z)
    num, den, density = lin[..., :C], lin[..., C], lin[..., C + 1]
    fallback = torch.full_like(num, 1.0 / C) if fallback_semantics is None else fallback_semantics.to(num).detach()
    sem = torch.where((den > PROB_EPS)[..., None], num / den.clamp_min(PROB_EPS)[..., None], fallback)
    sem = sem.reshape(B, X, Y, Z, C).permute(0, 4, 1, 2, 3)
    if extras:
        return occupancy, sem, density.reshape(B, X, Y, Z), den.reshape(B, X, Y, Z)
    return occupancy, sem


def _rows_finite(*ts):
    ok = None
    for t in ts:
        f = torch.isfinite(t).flatten(2).all(-1) if t.dim() > 2 else torch.isfinite(t)
        ok = f if ok is None else ok & f
    return ok


def splat_gaussians(means, scales, rotations, opacities, features, grid, mode="additive", support="ellipsoid",
                    sigma=3.0, *, opacity_in_geometry=False, extras=False, fallback_semantics=None, min_scale=1e-4,
                    min_cube_radius=1):
    """Reference twin of :func:`stgs_kernels.splat_gaussians`."""
    opacities = opacities.reshape(means.shape[:2])
    valid = _rows_finite(means, scales, rotations, opacities, features)
    eye_q = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=rotations.dtype, device=rotations.device)
    scales = torch.where(valid[..., None], scales, torch.ones_like(scales))
    rotations = torch.where(valid[..., None], rotations, eye_q)
    means = torch.where(valid[..., None], means, torch.zeros_like(means))
    inv6 = inverse_covariance(scales, rotations, min_scale)
    cube_radius = scales.detach().clamp(min_scale, MAX_SCALE).amax(-1)
    return _finalise(means, inv6, opacities, features, valid, cube_radius, grid, mode, support, sigma,
                     opacity_in_geometry, extras, min_cube_radius, fallback_semantics)


def splat_gaussians_cov(means, inv_cov, opacities, features, grid, mode="additive", support="ellipsoid",
                        sigma=3.0, *, max_scales=None, opacity_in_geometry=False, extras=False,
                        fallback_semantics=None, min_cube_radius=1):
    """Reference twin of :func:`stgs_kernels.splat_gaussians_cov`."""
    if inv_cov.dim() == 4:
        A = 0.5 * (inv_cov + inv_cov.transpose(-1, -2))
        inv6 = torch.stack([A[..., 0, 0], A[..., 0, 1], A[..., 0, 2], A[..., 1, 1], A[..., 1, 2], A[..., 2, 2]], -1)
    else:
        inv6 = inv_cov
    opacities = opacities.reshape(means.shape[:2])
    valid = _rows_finite(means, inv6, opacities, features, *([max_scales] if max_scales is not None else []))
    eye6 = torch.tensor([1.0, 0, 0, 1.0, 0, 1.0], dtype=inv6.dtype, device=inv6.device)
    inv6 = torch.where(valid[..., None], inv6, eye6)
    means = torch.where(valid[..., None], means, torch.zeros_like(means))
    if max_scales is None:
        lam = torch.linalg.eigvalsh(full_matrix(inv6.detach()))[..., 0]
        max_scales = lam.clamp_min(torch.finfo(inv6.dtype).tiny).rsqrt()
    max_scales = torch.where(valid, max_scales, torch.zeros_like(max_scales))
    return _finalise(means, inv6, opacities, features, valid, max_scales, grid, mode, support, sigma,
                     opacity_in_geometry, extras, min_cube_radius, fallback_semantics)
